"""A sensor delay read along the flow's curves between samples (issue 12: a 5 ms delay at dt 10 and 33 ms).

Behind a valve with a first-order lag the flow, and the pressure it drives through the airway, move along
an exponential within each sample period, not a straight line; over an exhalation onset the flow swings
out early in the interval. The delay line reads the pressure a fraction of a sample back along that curve
(``ventctl.sim.delay.progress``, rates from ``Replay.flow_shape``). Checked analytically here; the
recovery of a 5 ms delay is judged on the independent reference simulator in
``tests/test_validation_reference.py``.
"""

import numpy as np
import pytest
import scipy.integrate
from hypothesis import given, settings, strategies as st

from ventctl.sim.delay import (CURVE_MAX_RATE, curve_rate, delay_weights, mean_progress, progress, progress_slope,
                               shift_delay)
from ventctl.testing.suite import simulate_cases, suite_cases


@given(st.floats(-CURVE_MAX_RATE, CURVE_MAX_RATE), st.floats(0.0, 1.0))
def test_progress_runs_from_start_to_end_monotonically(rate, s):
    assert progress(0.0, rate) == pytest.approx(0.0, abs=1e-12)
    assert progress(1.0, rate) == pytest.approx(1.0, abs=1e-12)
    assert 0.0 <= progress(s, rate) <= 1.0 + 1e-12
    assert progress_slope(s, rate) > 0.0
    h = 1e-6
    lo, hi = max(s - h, 0.0), min(s + h, 1.0)
    assert progress_slope(s, rate) == pytest.approx((progress(hi, rate) - progress(lo, rate)) / (hi - lo),
                                                   rel=1e-3, abs=1e-6)


def test_rate_zero_is_the_straight_line_and_the_linear_delay_line():
    s = np.linspace(0.0, 1.0, 11)
    np.testing.assert_allclose(progress(s, 0.0), s, atol=1e-15)
    np.testing.assert_allclose(progress(s, 1e-8), s, atol=1e-8)
    y = np.random.default_rng(0).normal(size=(3, 50))
    for d in (0.003, 0.01, 0.027):
        np.testing.assert_allclose(shift_delay(y, d, 0.01, axis=1, rates=np.zeros_like(y)),
                                   shift_delay(y, d, 0.01, axis=1), atol=1e-15)


@settings(max_examples=50, deadline=None)
@given(st.floats(0.02, 0.98))
def test_the_curve_of_a_mean_has_that_mean(w):
    s = np.linspace(0.0, 1.0, 20001)
    rate = curve_rate(w)
    assert scipy.integrate.trapezoid(progress(s, rate), s) == pytest.approx(w, abs=1e-6)
    assert mean_progress(rate) == pytest.approx(w, abs=1e-9)
    assert mean_progress(1e-8) == pytest.approx(0.5, abs=1e-8)


@pytest.mark.parametrize("tau,dt,delay", [(0.015, 0.01, 0.005), (0.015, 0.033, 0.005), (0.02, 0.01, 0.023)])
def test_a_lagged_signal_is_read_exactly_between_its_samples(tau, dt, delay):
    """A signal that follows a first-order lag (tau) towards a level held over each period: its value a
    fraction of a sample back is the exponential's, which the straight line misses."""
    rng = np.random.default_rng(1)
    n = 200
    target = rng.uniform(0.0, 30.0, n)
    a = np.exp(-dt / tau)
    y = np.zeros(n)
    for k in range(1, n):
        y[k] = target[k - 1] + (y[k - 1] - target[k - 1]) * a
    m, f = divmod(delay / dt, 1.0)
    k = np.arange(int(m) + 1, n)
    j = k - int(m) - 1                        # the interval [j, j + 1] the delayed reading falls in
    s = 1.0 - f                               # its position from sample j
    exact = target[j] + (y[j] - target[j]) * np.exp(-s * dt / tau)
    shaped = shift_delay(y, delay, dt, rates=np.full(n, dt / tau))
    np.testing.assert_allclose(shaped[k], exact, rtol=1e-10, atol=1e-10)
    linear = shift_delay(y, delay, dt)
    assert np.abs(linear[k] - exact).mean() > 100 * np.abs(shaped[k] - exact).mean() + 1e-3


def test_the_delay_derivative_of_the_weights():
    rates = np.random.default_rng(2).uniform(-5.0, 5.0, (2, 30))
    for d in (0.004, 0.017):
        i0, i1, w, dw = delay_weights(d, 0.01, rates, axis=1)
        w2 = delay_weights(d + 1e-7, 0.01, rates, axis=1)[2]
        np.testing.assert_allclose(dw, (w2 - w) / 1e-7, rtol=1e-4, atol=1e-3)


def test_flow_shape_of_a_reference_recording():
    """The reference simulator (SYNTHETIC, 15 ms inspiratory valve lag): inspiratory intervals take the
    valve lag's rate dt/tau, exhalation onsets the onset weight's, the rest the straight line."""
    name = "sensor_delay delay=0.005 R20C20 dt10"
    r = simulate_cases([c for c in suite_cases() if c.name == name])[name].replay
    rates = r.flow_shape(0.66)
    ins = r.inspiration()
    inner = np.r_[False, ins[:-1] & ins[1:]]
    np.testing.assert_allclose(rates[inner], r.dt / r.valve_lag())
    on = r.exhale_onsets() + 1
    np.testing.assert_allclose(rates[on], curve_rate(0.66))
    assert not np.any(rates[~inner & ~np.isin(np.arange(len(r)), on)])
    np.testing.assert_array_equal(r.flow_shape(0.5)[on], 0.0)    # the linear join: the straight line there
