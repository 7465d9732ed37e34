"""The flow's slope at the samples, read with the recording's valve lag (issue 12: an inertance is read
from dQ/dt at the instant the pressure is sampled).

A valve answers a command held over each sample period with a first-order lag, so within the period the
flow's slope decays: at the next sample it is the backward difference times x e^-x / (1 - e^-x),
x = dt/τ. ``Replay.valve_lag`` reads τ from the recorded command and flow; judged on the independent
reference simulator (SYNTHETIC recordings, 15 ms valve lag)."""

import numpy as np
import pytest

from ventctl.physics.lung import flow_derivative
from ventctl.replay import Replay, ReplayMeta
from ventctl.synth import SynthConfig, synthesize
from ventctl.testing.suite import simulate_cases, suite_cases


def _lagged_flow(tau, dt, n=400, seed=0):
    """Samples of a flow that follows a first-order lag (τ, s) towards a target held over each period,
    and the flow's exact slope at each sample (the left limit, L/s²)."""
    rng = np.random.default_rng(seed)
    target = rng.uniform(0.0, 1.5, n)
    a = np.exp(-dt / tau)
    q = np.zeros(n)
    for k in range(1, n):
        q[k] = target[k - 1] + (q[k - 1] - target[k - 1]) * a
    slope = np.r_[np.nan, (target[:-1] - q[1:]) / tau]
    return q, target, slope


@pytest.mark.parametrize("tau,dt", [(0.015, 0.005), (0.015, 0.01), (0.015, 0.033), (0.05, 0.01)])
def test_the_lag_aware_derivative_is_the_slope_at_the_sample(tau, dt):
    q, _, slope = _lagged_flow(tau, dt)
    np.testing.assert_allclose(flow_derivative(q, dt, lag=tau)[1:], slope[1:], rtol=1e-9, atol=1e-9)
    # the backward difference alone reads the interval's mean slope, too shallow
    bd = flow_derivative(q, dt)[1:]
    assert np.median(np.abs(bd) / np.maximum(np.abs(slope[1:]), 1e-12)) > 1.0


def test_a_long_lag_leaves_the_backward_difference():
    q = np.sin(np.linspace(0, 3, 50))
    np.testing.assert_allclose(flow_derivative(q, 0.01, lag=1e4), flow_derivative(q, 0.01), rtol=1e-6)
    np.testing.assert_array_equal(flow_derivative(q, 0.01, lag=None), flow_derivative(q, 0.01))


def test_valve_lag_reads_the_lag_from_command_and_flow():
    tau, dt = 0.02, 0.01
    q, target, _ = _lagged_flow(tau, dt, n=600)
    u = 10.0 + 60.0 * target                # a command the target follows linearly
    n = len(q)
    r = Replay(time=np.arange(n) * dt, pressure=np.zeros(n), meta=ReplayMeta(dt=dt), flow=q + 1e-4,
               u_in=u, u_out=np.zeros(n), breath_id=np.zeros(n, dtype=int))
    assert r.valve_lag() == pytest.approx(tau, rel=0.02)
    assert r.with_(u_in=None).valve_lag() is None
    held = synthesize(SynthConfig(R=10, C=30, breaths=4, seed=1))       # ventctl's own SYNTHETIC data
    assert held.flow_sampling == "held" and held.valve_lag() is None


def test_the_reference_valve_lag_is_recovered_and_a_held_command_gives_none():
    names = ["inertance I=0.03 R10C20 dt5", "inertance I=0.03 R10C20 dt10", "inertance I=0.03 R10C20 dt33",
             "inertance I=0.03 R10C20 volume-control"]
    recs = simulate_cases([c for c in suite_cases() if c.name in names])
    for name in names[:3]:
        assert recs[name].replay.valve_lag() == pytest.approx(0.015, abs=0.001)    # the reference's 15 ms
    # volume control holds the command over the breath: nothing pins the lag
    assert recs[names[3]].replay.valve_lag() is None


def test_a_bounded_regression_coefficient_never_leaves_its_bounds():
    # on a bound, unscaling the column-normalised solution left a coefficient an ulp outside it, and the
    # model then refused it (an inertance candidate failed in 5 reference-suite diagnoses)
    from ventctl.identify.linear import linear_fit

    rng = np.random.default_rng(0)
    for _ in range(50):
        X = rng.normal(size=(200, 2)) * rng.uniform(1e-3, 1e3, size=2)
        y = X @ np.array([-rng.uniform(0, 1), 1.0]) + rng.normal(0, 0.01, 200)
        lo = float(rng.uniform(1e-5, 1e-3))
        f = linear_fit(X, y, ["a", "b"], lower=[lo, -np.inf], upper=[1.0, np.inf])
        assert lo <= f.coef[0] <= 1.0
