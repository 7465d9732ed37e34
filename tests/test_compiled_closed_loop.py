"""The compiled PID closed loop (ventctl.sim.compiled) gives the numpy driver's trajectories to 1e-9:
saturation, both phases, derivative and bias, feed-forward through the valve inverse, a two-state lung,
a sensor delay, per-loop PEEP, divergence; and numba stays out of import/CLI start-up."""

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import ventctl.sim.closed_loop as cl
import ventctl.sim.compiled as vc
from ventctl.control.pid import PID
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.sim.waveform import target_batch

DT = 0.03
TOL = 1e-9
#: relative part of the tolerance: the compiled loop sums in another order, and a derivative gain
#: amplifies that rounding by kd/dt each step (kd 1 %·s/cmH2O at dt 30 ms: 33x; measured up to 1.6e-9
#: relative on a 28 % command after 66 steps)
RTOL = 1e-8
ROOT = Path(__file__).resolve().parent.parent
SIGNALS = ("pressure", "measured", "flow", "u_in", "u_out")


def _both(monkeypatch, lung, pid, tg, uo, compiled=True, **kw):
    ran = []
    real = vc.pid_closed_loop
    monkeypatch.setattr(cl, "pid_closed_loop", lambda *a: ran.append(real(*a)) or ran[-1])
    monkeypatch.setattr(vc, "worth_compiling", lambda n: True)
    fast = cl.simulate_closed_loop(lung, pid, tg, uo, DT, **kw)
    assert (len(ran) == 1 and ran[0] is not None) == compiled
    monkeypatch.setattr(vc, "worth_compiling", lambda n: False)
    ref = cl.simulate_closed_loop(lung, pid, tg, uo, DT, **kw)
    return fast, ref


def _assert_same(fast, ref):
    for k in SIGNALS:
        a, b = getattr(fast, k), getattr(ref, k)
        assert a.shape == b.shape
        np.testing.assert_array_equal(np.isnan(a), np.isnan(b), err_msg=k)
        np.testing.assert_allclose(np.nan_to_num(a), np.nan_to_num(b), rtol=RTOL, atol=TOL, err_msg=k)
    np.testing.assert_array_equal(fast.stable, ref.stable)


def _batch(pips, n_steps=100, ti=1.0, ramp=0.0, peep=5.0):
    return target_batch(peep, np.asarray(pips, float), ti, ramp, n_steps, DT)


VISCO = LungModel("viscoelastic", (), {"R": 10.0, "C": 30.0, "P0": 5.0, "R2": 15.0, "C2": 20.0})
DELAYED = LungModel("single_compartment", ("sensor_delay",), {"R": 20.0, "C": 20.0, "P0": 5.0, "delay": 0.045})
LEAKY = LungModel("single_compartment", ("leak",), {"R": 15.0, "C": 25.0, "P0": 5.0, "G": 0.02})


@pytest.mark.parametrize("lung", [SingleCompartment(20.0, 20.0, P0=5.0), VISCO, DELAYED, LEAKY],
                         ids=["single", "viscoelastic", "fractional_delay", "leak"])
def test_pid_loop_equals_numpy_driver(monkeypatch, lung):
    n = 12
    rng = np.random.default_rng(1)
    tg, uo = _batch(np.linspace(12.0, 40.0, n), ramp=0.1)
    pid = PID(kp=rng.uniform(0, 30, n), ki=rng.uniform(0, 40, n), kd=rng.uniform(0, 0.5, n), dt=DT,
              bias=rng.uniform(0, 30, n), b=0.8, tf=0.05)
    fast, ref = _both(monkeypatch, lung, pid, tg, uo, peep=rng.uniform(3.0, 8.0, n))
    # both ends of the command range are reached (saturation and a closed valve)
    assert (fast.u_in[uo < 0.5] >= 100.0).any() and (fast.u_in[uo < 0.5] <= 0.0).any()
    _assert_same(fast, ref)


def test_pid_behind_the_valve_inverse(monkeypatch):
    valve = TanhValve()
    n = 6
    tg, uo = _batch(np.linspace(15.0, 35.0, n))
    pid = PID(kp=0.05 * np.arange(1, n + 1), ki=np.full(n, 1.0), kd=0.0, dt=DT, valve=valve)
    fast, ref = _both(monkeypatch, SingleCompartment(20.0, 20.0, P0=5.0), pid, tg, uo, valve=valve)
    _assert_same(fast, ref)


def test_divergence_is_marked_and_reset_as_in_the_numpy_driver(monkeypatch):
    """A low divergence bound (cmH2O) makes the high PIPs 'diverge': NaN samples, lung back at rest."""
    monkeypatch.setattr(cl, "DIVERGENCE_LIMIT_CMH2O", 20.0)
    n = 4
    tg, uo = _batch([15.0, 18.0, 30.0, 40.0], n_steps=200, ti=1.0)
    tg, uo = np.hstack([tg, tg]), np.hstack([uo, uo])        # two breaths: recovery in expiration
    pid = PID(kp=np.full(n, 1.0), ki=np.full(n, 2.0), kd=0.0, dt=DT)
    fast, ref = _both(monkeypatch, SingleCompartment(20.0, 20.0, P0=5.0), pid, tg, uo)
    assert fast.stable.any() and not fast.stable.all()
    bad = ~fast.stable
    assert np.isnan(fast.pressure[bad]).any() and np.isfinite(fast.pressure[bad, -1]).all()
    _assert_same(fast, ref)


def test_other_cases_take_the_numpy_driver(monkeypatch):
    tg, uo = _batch([20.0, 30.0])
    pid = PID(kp=1.0, ki=1.0, kd=0.0, dt=DT)
    rng = np.random.default_rng(0)
    # sensor noise: not the compiled loop's case
    _both(monkeypatch, SingleCompartment(20.0, 20.0, P0=5.0), pid, tg, uo, compiled=False, noise_std=0.1, rng=rng)
    # a nonlinear lung (RK4 backend)
    _both(monkeypatch, LungModel("single_compartment", ("rohrer_resistance",)), pid, tg, uo, compiled=False)


def test_plateau_reaches_the_target(monkeypatch):
    """Zero steady-state error of the PI on a long plateau against a leak (the integral's job), compiled."""
    monkeypatch.setattr(vc, "worth_compiling", lambda n: True)
    tg, uo = _batch([15.0, 25.0], n_steps=400, ti=10.0)
    res = cl.simulate_closed_loop(LEAKY, PID(kp=1.0, ki=10.0, kd=0.0, dt=DT), tg, uo, DT, peep=5.0)
    last_insp = int(np.flatnonzero(uo[0] < 0.5)[-1])
    np.testing.assert_allclose(res.pressure[:, last_insp], [15.0, 25.0], atol=1e-3)


@settings(max_examples=25, deadline=None, derandomize=True)
@given(kp=st.floats(0.0, 50.0), ki=st.floats(0.0, 60.0), kd=st.floats(0.0, 1.0), pip=st.floats(8.0, 45.0),
       R=st.floats(3.0, 40.0), C=st.floats(5.0, 80.0), ti=st.floats(0.2, 2.5))
def test_pid_loop_equals_numpy_driver_hypothesis(kp, ki, kd, pip, R, C, ti):
    lung = SingleCompartment(R, C, P0=5.0)
    tg, uo = _batch([pip, 0.5 * (pip + 5.0)], ti=ti)
    pid = PID(kp=kp, ki=ki, kd=kd, dt=DT)
    keep = vc.worth_compiling
    try:
        vc.worth_compiling = lambda n: True
        fast = cl.simulate_closed_loop(lung, pid, tg, uo, DT)
        vc.worth_compiling = lambda n: False
        ref = cl.simulate_closed_loop(lung, pid, tg, uo, DT)
    finally:
        vc.worth_compiling = keep
    _assert_same(fast, ref)


def test_numba_is_not_imported_at_start_up():
    code = ("import sys; import ventctl.sim.closed_loop, ventctl.sim.openloop, ventctl.control.search; "
            "from ventctl.cli import main\ntry:\n    main(['--help'])\nexcept SystemExit:\n    pass\n"
            "print('NUMBA', 'numba' in sys.modules)")
    p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert "NUMBA False" in p.stdout, p.stdout + p.stderr
