"""The PID is really one; the feed-forward linearises the valve; the legacy controller is what it was."""

import numpy as np
import pytest

from ventctl.control.pid import PID, InvalidGainsError, LegacyPID
from ventctl.physics.valve import TanhValve

DT = 0.01


def run(ctl, r, y, active=None, steps=100):
    st = ctl.init(len(np.atleast_1d(r)))
    act = np.ones(len(np.atleast_1d(r)), bool) if active is None else active
    us = []
    for _ in range(steps):
        us.append(ctl.step(st, np.atleast_1d(r), np.atleast_1d(y), act))
    return np.array(us), st


def test_true_integral_grows_linearly_with_ki_dt():
    u, st = run(PID(kp=0.0, ki=2.0, kd=0.0, dt=DT), 11.0, 10.0, steps=100)
    # integral of 1 cmH2O over the steps before each one: ki * e * dt * k
    assert np.allclose(u[:, 0], 2.0 * 1.0 * DT * np.arange(100))


def test_conditional_integration_stops_windup():
    pid = PID(kp=50.0, ki=100.0, kd=0.0, dt=DT)
    u, st = run(pid, 30.0, 5.0, steps=200)
    assert np.all(u <= 100.0) and st.integral[0] == 0.0  # kp e alone saturates: nothing integrated


def test_derivative_on_measurement_has_no_setpoint_kick():
    pid = PID(kp=0.0, ki=0.0, kd=5.0, dt=DT)
    st = pid.init(1)
    a = np.ones(1, bool)
    pid.step(st, np.array([5.0]), np.array([5.0]), a)
    u = pid.step(st, np.array([25.0]), np.array([5.0]), a)  # set-point step, measurement flat
    assert u[0] == 0.0
    u = pid.step(st, np.array([25.0]), np.array([6.0]), a)  # measurement rises: D opposes it (clamped at 0)
    assert u[0] == 0.0 and st.y_f[0] > 5.0


def test_reset_off_inspiration():
    pid = PID(kp=1.0, ki=10.0, kd=0.0, dt=DT)
    st = pid.init(1)
    for _ in range(10):
        pid.step(st, np.array([20.0]), np.array([10.0]), np.ones(1, bool))
    u = pid.step(st, np.array([20.0]), np.array([10.0]), np.zeros(1, bool))
    assert u[0] == 0.0 and st.integral[0] == 0.0 and st.fresh[0]


def test_feedforward_through_valve_inverse_delivers_the_flow_demand():
    valve = TanhValve()
    pid = PID(kp=0.05, ki=0.0, kd=0.0, dt=DT, valve=valve)  # (L/s)/cmH2O
    u, _ = run(pid, np.array([15.0, 10.0, 100.0, 5.0]), np.array([10.0, 10.0, 10.0, 10.0]), steps=1)
    q = valve.flow(u[0])
    assert q[0] == pytest.approx(0.25, rel=1e-6)          # 0.05 * 5 cmH2O
    assert u[0][1] == 0.0 and u[0][3] == 0.0             # no (or negative) demand: valve shut
    assert q[2] == pytest.approx(valve.q_max)            # demand beyond q_max is clamped


@pytest.mark.parametrize("bad", [dict(kp=-1.0), dict(ki=np.nan), dict(kd=np.array([0.0, -2.0])), dict(dt=0.0)])
def test_invalid_gains_raise_a_ventctl_error(bad):
    kw = dict(kp=1.0, ki=1.0, kd=0.0, dt=DT)
    kw.update(bad)
    with pytest.raises(InvalidGainsError):
        PID(**kw)


def test_legacy_pid_is_an_ema_not_an_integral():
    dt = 0.03
    leg = LegacyPID(kp=0.0, ki=1.0, kd=0.0, dt=dt)
    assert leg.decay == pytest.approx(dt / (dt + 0.5))
    u, _ = run(leg, 11.0, 10.0, steps=400)
    # the "integral" of a constant error converges to the error itself (1 cmH2O), times ki
    assert u[-1, 0] == pytest.approx(1.0, rel=1e-3)
    k = np.arange(1, 401)
    assert np.allclose(u[:, 0], 1.0 - (1 - leg.decay) ** k)


def test_legacy_derivative_is_not_divided_by_dt():
    leg = LegacyPID(kp=0.0, ki=0.0, kd=1.0, dt=0.03)
    st = leg.init(1)
    a = np.ones(1, bool)
    u1 = leg.step(st, np.array([12.0]), np.array([10.0]), a)  # error 2 from a fresh start: D = decay * 2
    assert u1[0] == pytest.approx(leg.decay * 2.0)
