"""The RespiraWorks PI law as a ventctl controller, and its reconstruction of the recorded commands."""

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from ventctl.control.respiraworks import (BLOWER_MAPPING, ControllerSettingsError, RespiraWorksPI,
                                          reconstruct_commands, scheduled_ki)
from ventctl.io import read_replay
from ventctl.units import CMH2O_PER_KPA

ON = np.ones(1, bool)


def test_ki_schedule_is_the_firmware_clamp():
    np.testing.assert_allclose(scheduled_ki([15, 25, 30, 35, 20], [5, 10, 5, 10, 5]), [10, 10, 20, 20, 10])
    assert RespiraWorksPI.for_settings(27, 10).ki == pytest.approx(12.0)
    with pytest.raises(ControllerSettingsError):
        RespiraWorksPI.for_settings(5, 10)


def test_first_step_is_proportional_then_integrates_in_kpa():
    c = RespiraWorksPI(ki=10.0)
    s = c.init(1)
    e_cm = 2 * CMH2O_PER_KPA  # 2 kPa of error
    u0 = c.step(s, np.array([e_cm]), np.array([0.0]), ON)
    # first call after a reset: dt = 0, out = kp e = 0.08, inhale = out + 0.05
    assert u0[0] == pytest.approx(100 * (0.04 * 2 + 0.05))
    assert s.exhale[0] == pytest.approx(1 - 0.55 * 0.08 - 0.4)
    u1 = c.step(s, np.array([e_cm]), np.array([0.0]), ON)
    assert s.integral[0] == pytest.approx(10 * 2 * 0.01)  # ki e dt
    assert u1[0] == pytest.approx(100 * (0.2 + 0.08 + 0.05))


def test_integrator_clamps_and_off_resets():
    c = RespiraWorksPI(ki=20.0)
    s = c.init(2)
    r, y = np.array([40.0, 0.0]), np.array([0.0, 40.0])
    for _ in range(500):
        u = c.step(s, r, y, np.ones(2, bool))
    # saturated: integrator at its clamps, not beyond (recovers at once when the error turns)
    np.testing.assert_allclose(s.integral, [1.0, 0.0])
    np.testing.assert_allclose(u, [100.0, 5.0])  # clamp(1 + 0.05) and the 0.05 floor
    np.testing.assert_allclose(s.exhale, [0.6 - 0.55, 0.6])
    u = c.step(s, r, y, np.zeros(2, bool))
    np.testing.assert_allclose(u, 0.0)
    np.testing.assert_allclose(s.integral, 0.0)
    np.testing.assert_allclose(s.exhale, 1.0)
    assert s.fresh.all()


@settings(max_examples=50, deadline=None)
@given(st.lists(st.floats(-50, 50), min_size=2, max_size=40), st.floats(10, 20))
def test_commands_stay_in_range_and_exhale_tracks_inhale(errors, ki):
    c = RespiraWorksPI(ki=ki)
    s = c.init(1)
    for e in errors:
        u = c.step(s, np.array([e]), np.array([0.0]), ON)
        assert 5.0 - 1e-9 <= u[0] <= 100.0
        out = u[0] / 100 - 0.05
        if u[0] < 100:  # unclamped: the exhale command is the coupled law of the same output
            assert s.exhale[0] == pytest.approx(BLOWER_MAPPING.exhale(out))


def test_batch_equals_loops_run_one_by_one():
    rng = np.random.default_rng(0)
    r, y = rng.uniform(5, 35, (50, 3)), rng.uniform(5, 35, (50, 3))
    ki = np.array([10.0, 15.0, 20.0])
    batch = RespiraWorksPI(ki=ki)
    sb = batch.init(3)
    ub = np.array([batch.step(sb, r[k], y[k], np.ones(3, bool)) for k in range(50)])
    for j in range(3):
        c = RespiraWorksPI(ki=float(ki[j]))
        s = c.init(1)
        uj = [c.step(s, r[k, j:j + 1], y[k, j:j + 1], ON)[0] for k in range(50)]
        np.testing.assert_allclose(ub[:, j], uj)


@pytest.mark.parametrize("test", range(1, 9))
def test_reconstructs_the_recorded_commands(respiraworks, test):
    r = read_replay(respiraworks / "2020-07-01-Control-Tests-AIR" / f"covent_pc_{test}.dat")
    rec = reconstruct_commands(r)
    assert rec.median_abs_error <= 0.02 and rec.median_abs_error_exhale <= 0.02, rec.to_dict()
    # the law with the error taken in cmH2O (gains 10x too large) does not reproduce them
    wrong = RespiraWorksPI(ki=rec.ki * CMH2O_PER_KPA, kp=0.04 * CMH2O_PER_KPA, dt=r.dt)
    assert reconstruct_commands(r, wrong).median_abs_error > 2 * rec.median_abs_error + 0.005


def test_reconstruction_needs_the_commands():
    from ventctl.replay import Replay, ReplayMeta

    t = np.arange(10) * 0.01
    r = Replay(time=t, pressure=np.ones(10), target=np.ones(10), meta=ReplayMeta(dt=0.01))
    with pytest.raises(ControllerSettingsError, match="cmd_inh_valve"):
        reconstruct_commands(r)
