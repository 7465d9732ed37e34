"""Valves: tanh gain and inverse, the calibrated table valve's hysteresis, first-order dynamics."""

import casadi as ca
import numpy as np
import pytest

from ventctl.errors import ModelError
from ventctl.physics.valve import TableValve, TanhValve, ValveDynamics, flow_sequence


def test_tanh_gain_at_the_steep_point():
    assert float(TanhValve().gain(43.3)) == pytest.approx(0.09, abs=1e-6)


def test_tanh_inverse_of_flow_is_identity_when_unsaturated():
    v = TanhValve()
    u = np.linspace(20.0, 53.0, 200)
    np.testing.assert_allclose(v.inverse(v.flow(u)), u, atol=1e-9)
    h = 1e-6
    np.testing.assert_allclose(v.gain(u), (v.flow(u + h) - v.flow(u - h)) / (2 * h), rtol=1e-6)
    x = ca.SX.sym("u")
    f = ca.Function("f", [x], [v.casadi_flow(x)])
    np.testing.assert_allclose([float(f(ui)) for ui in (10.0, 43.3, 60.0)], v.flow([10.0, 43.3, 60.0]))


@pytest.fixture(scope="module")
def table(data_dir):
    return TableValve.from_csv()


def test_table_valve_has_hysteresis(table):
    u = np.linspace(45.0, 90.0, 10)
    rising, falling = table.flow(u, "rising"), table.flow(u, "falling")
    assert np.all(falling > rising)                   # the falling branch needs less duty for the same flow
    # along a command going up then down, flow at the same command differs by branch
    up, down = np.linspace(0, 95, 60), np.linspace(95, 0, 60)
    q = table.flow_sequence(np.r_[up, down])
    i_up, i_down = np.argmin(np.abs(up - 70)), 60 + np.argmin(np.abs(down - 70))
    assert q[i_down] > q[i_up] + 0.05
    np.testing.assert_allclose(q[i_up], table.flow(up[i_up], "rising"))
    np.testing.assert_allclose(q[i_down], table.flow(down[i_down - 60], "falling"))
    # a small reversal inside the loop holds the flow
    q2 = table.flow_sequence(np.array([0, 70, 68, 66, 68, 70.0]))
    assert np.all(q2[2:5] == q2[1])


def test_table_valve_inverse_and_gain(table):
    u = np.linspace(40, 93, 50)                       # inside both branches' unsaturated range
    for b in ("rising", "falling", "mean"):
        np.testing.assert_allclose(table.inverse(table.flow(u, b), b), u, atol=1e-9)
    g, h = table.gain(70.0), 1e-4
    assert g > 0 and g == pytest.approx((table.flow(70.0 + h) - table.flow(70.0 - h)) / (2 * h), rel=1e-6)
    x = ca.SX.sym("u")
    f = ca.Function("f", [x], [table.casadi_flow(x)])
    np.testing.assert_allclose([float(f(ui)) for ui in u], table.flow(u), atol=1e-12)
    with pytest.raises(ModelError):
        TableValve(table.setpoint_pct, table.duty_rising, table.duty_falling, branch="up")


def test_first_order_valve_dynamics_and_dead_time():
    dt, tau, dead = 0.01, 0.05, 0.03
    v = ValveDynamics(TanhValve(), tau=tau, dead_time=dead)
    u = np.r_[np.full(10, 30.0), np.full(60, 43.3)]
    q = flow_sequence(v, u, dt)
    q_lo, q_hi = TanhValve().flow(30.0), TanhValve().flow(43.3)
    k = np.arange(70)
    n0 = 10 + 3                                       # the step reaches the valve 3 samples late
    expect = np.where(k <= n0, q_lo, q_hi + (q_lo - q_hi) * np.exp(-(k - n0) * dt / tau))
    np.testing.assert_allclose(q, expect, atol=1e-12)
    tf = v.transfer(43.3)
    assert float(np.real(tf(0.0))) == pytest.approx(float(TanhValve().gain(43.3)), rel=1e-12)
    with pytest.raises(ModelError, match="tau"):
        ValveDynamics(TanhValve(), tau=0.0)
