"""Actuator models (ventctl.physics.actuators) and their identification (ventctl.twin.actuators)."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ventctl.errors import FitError, ModelError
from ventctl.physics.actuators import (ExhalePinchValve, InhalePinchValve, VentilatorActuators, backlash, lag)
from ventctl.twin.actuators import ValveData, fit_valve, identify_actuators

DT = 0.01
INHALE = InhalePinchValve(knots=(0.05, 0.5, 1.0), opening=(0.01, 0.08, 0.2), supply_cmh2o=50.0, tau_s=0.02,
                          delay_steps=2, hysteresis=0.04)
EXHALE = ExhalePinchValve(knots=(0.05, 0.3, 0.6), opening=(0.05, 0.1, 0.17), exponent=0.5, tau_s=0.01,
                          delay_steps=1, hysteresis=0.0)


@settings(max_examples=60, deadline=None)
@given(st.lists(st.floats(0, 1), min_size=2, max_size=60), st.floats(0, 0.3))
def test_backlash_stays_within_half_its_width_and_holds_inside_the_band(u, width):
    u = np.array(u)
    y = backlash(u, width)
    assert np.all(np.abs(y - u) <= width / 2 + 1e-12)
    moved = np.abs(np.diff(y)) > 0
    # the output moves only when the input pushes the band's edge
    assert np.all(np.isclose(np.abs(y[1:] - u[1:])[moved], width / 2) | (width == 0))
    np.testing.assert_allclose(backlash(np.vstack([u, u]), width)[1], y)  # batch = one by one


def test_lag_is_a_first_order_step_response_with_unit_dc_gain():
    u = np.r_[np.zeros(5), np.ones(200)]
    y = lag(u, 0.05, DT)
    k = np.arange(200)
    np.testing.assert_allclose(y[5:], 1 - np.exp(-(k + 1) * DT / 0.05), atol=1e-12)
    np.testing.assert_allclose(lag(u, 0.05, DT, delay_steps=3)[3:], y[:-3])
    np.testing.assert_allclose(lag(u, 0.0, DT), u)


def test_static_flows_are_orifice_laws():
    # inhale: no flow at or above the supply pressure; sqrt of the pressure drop below it
    np.testing.assert_allclose(INHALE.flow(1.0, [50.0, 60.0]), 0.0)
    np.testing.assert_allclose(INHALE.flow(1.0, 14.0) / INHALE.flow(1.0, 41.0), 2.0)
    # exhale: q ∝ sqrt(P), odd in P; chord conductance q/P
    np.testing.assert_allclose(EXHALE.flow(0.3, 16.0) / EXHALE.flow(0.3, 4.0), 2.0)
    np.testing.assert_allclose(EXHALE.flow(0.3, -4.0), -EXHALE.flow(0.3, 4.0))
    np.testing.assert_allclose(EXHALE.conductance(0.3, 9.0), EXHALE.flow(0.3, 9.0) / 9.0)
    assert np.all(np.diff(INHALE.g(np.linspace(0, 1, 50))) >= 0)  # monotone opening
    with pytest.raises(ModelError, match="non-decreasing"):
        InhalePinchValve(knots=(0.0, 1.0), opening=(0.2, 0.1))


def test_stepping_the_bundle_equals_the_sequence_model():
    act = VentilatorActuators(INHALE, EXHALE, dt=DT)
    rng = np.random.default_rng(1)
    n, m = 3, 300
    u_in = np.clip(np.cumsum(rng.normal(0, 0.05, (n, m)), axis=1) + 0.4, 0.05, 1)
    u_ex = 0.6 - 0.55 * (u_in - 0.05)
    p = 5 + 20 * rng.random((n, m))
    s = act.init(n, u_in0=u_in[:, 0], u_ex0=u_ex[:, 0])
    q = np.array([act.step(s, u_in[:, k], u_ex[:, k], p[:, k]) for k in range(m)])  # (m, 2, n)
    for j in range(n):
        np.testing.assert_allclose(q[:, 0, j], INHALE.flow_sequence(u_in[j], p[j], DT), atol=1e-12)
        np.testing.assert_allclose(q[:, 1, j], EXHALE.flow_sequence(u_ex[j], p[j], DT), atol=1e-12)
    back = VentilatorActuators.from_dict(act.to_dict())
    assert back == act


def _synthetic(seed: int, m: int = 1500) -> ValveData:
    """SYNTHETIC recording made with the known valves above (commands of a PI-like loop, noisy flows)."""
    rng = np.random.default_rng(seed)
    t = np.arange(m) * DT
    u_in = np.clip(0.45 + 0.4 * np.sin(2 * np.pi * t / 3.0) + 0.1 * np.sign(np.sin(2 * np.pi * t / 0.7))
                   + rng.normal(0, 0.02, m), 0.05, 1.0)
    u_ex = 0.6 - 0.55 * (u_in - 0.05)
    p = 5 + 25 * (0.5 + 0.5 * np.sin(2 * np.pi * t / 2.3 + seed))
    q_in = INHALE.flow_sequence(u_in, p, DT) + rng.normal(0, 0.005, m)
    q_ex = EXHALE.flow_sequence(u_ex, p, DT) + rng.normal(0, 0.005, m)
    return ValveData(f"synthetic-{seed}", DT, u_in, u_ex, p, q_in, q_ex)


def test_identification_recovers_known_synthetic_valves():
    data = [_synthetic(s) for s in (0, 1, 2)]
    fi = fit_valve("inhale", data, delays=(1, 2, 3))
    assert fi.valve.delay_steps == 2
    assert fi.params["supply_cmh2o"] == pytest.approx(50.0, rel=0.05)
    assert fi.params["tau_s"] == pytest.approx(0.02, abs=0.006)
    assert fi.params["hysteresis"] == pytest.approx(0.04, abs=0.01)
    np.testing.assert_allclose(fi.valve.g([0.05, 0.5, 1.0]), INHALE.opening, rtol=0.1, atol=0.003)
    assert 0 < fi.stderr["supply_cmh2o"] < 2.0
    fe = fit_valve("exhale", data, delays=(0, 1, 2))
    assert fe.params["exponent"] == pytest.approx(0.5, abs=0.03)
    assert fe.params["hysteresis"] < 0.01
    assert fe.mae < 0.006  # the noise level (0.005 L/s sd -> 0.004 MAE)


def test_identification_needs_commands_and_flows():
    from ventctl.replay import Replay, ReplayMeta

    r = Replay(time=np.arange(5) * DT, pressure=np.ones(5), meta=ReplayMeta(dt=DT))
    with pytest.raises(FitError, match="cmd_inh_valve"):
        identify_actuators([r])


@pytest.fixture(scope="module")
def control_tests(respiraworks):
    from ventctl.io import read_replay

    return [read_replay(respiraworks / "2020-07-01-Control-Tests-AIR" / f"covent_pc_{n}.dat") for n in range(1, 9)]


def test_leave_one_test_out_on_the_real_valves(control_tests):
    ident = identify_actuators(control_tests)
    assert len(ident.cv) == 8
    q_scale = {k: np.mean([np.mean(np.abs(getattr(ValveData.from_replay(r), k))) for r in control_tests])
               for k in ("q_in", "q_ex")}
    for row in ident.cv:
        # a held-out test's flows are predicted to well under a fifth of their mean magnitude
        assert row["inhale_mae"] < 0.2 * q_scale["q_in"], row
        assert row["exhale_mae"] < 0.2 * q_scale["q_ex"], row
    act = ident.actuators
    # physics: the blower supplies more than the highest PIP; the exhale valve is close to an orifice
    assert 36 < act.inhale.supply_cmh2o < 150
    assert 0.3 < act.exhale.exponent < 0.8
    assert all(np.isfinite(v) and v > 0 for k, v in ident.inhale.stderr.items() if k == "supply_cmh2o")
    assert set(ident.jackknife_stderr["inhale"]) == set(ident.inhale.params)
