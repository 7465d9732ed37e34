"""The delay line: a signal delayed by ``delay`` seconds at sample time ``dt``.

``delay / dt = n + f`` samples: whole samples are shifted exactly, a fractional remainder ``f``
interpolates linearly between the two neighbouring samples, ``y_d[t] = (1 - f) y[t - n] + f y[t - n - 1]``;
before the start the first sample is held. One definition (:func:`delay_split`) serves the array form
(:func:`shift_delay`, :func:`delay_indices`: open-loop replay, fit, valve dead time), the sample-by-sample
form (:class:`DelayLine`: the closed loop) and the transfer function (:func:`ventctl.physics.lung.delay_tf`).

A recording's signal need not move along a straight line between its samples: behind a valve that
answers a held command with a first-order lag, the flow, and the pressure it drives through the airway,
follow an exponential within the period. The array form then takes per-interval ``rates`` (the rate
``lam`` of the curve the signal follows from the interval's start sample to its end sample,
:func:`progress`; 0: the straight line), and reads the delayed signal along that curve
(:meth:`ventctl.replay.Replay.flow_shape` gives a recording's).
"""

from __future__ import annotations

import numpy as np

#: tolerance below which a fractional delay (in samples) counts as a whole number of samples
_FRACTION_TOL = 1e-9


def delay_split(delay: float, dt: float) -> tuple[int, float]:
    """``(n, f)``: whole samples and fractional remainder of ``delay`` (s) at sample time ``dt`` (s)."""
    m = max(float(delay), 0.0) / dt
    n = int(np.floor(m + _FRACTION_TOL))
    f = m - n if m - n > _FRACTION_TOL else 0.0
    return n, f


def delay_indices(delay: float, dt: float, nt: int) -> tuple[np.ndarray, np.ndarray, float]:
    """``(i0, i1, f)``: sample indices (each (nt,)) and weight with ``y_d = (1 - f) y[i0] + f y[i1]``."""
    n, f = delay_split(delay, dt)
    t = np.arange(nt)
    return np.clip(t - n, 0, nt - 1), np.clip(t - n - 1, 0, nt - 1), f


#: below this |rate| the curve between samples is the straight line (its series to first order)
_RATE_TOL = 1e-6
#: largest |rate| (per interval) of a curve between two samples
CURVE_MAX_RATE = 50.0


def progress(s, rate) -> np.ndarray:
    """Fraction of the way from an interval's start sample to its end sample at the position ``s`` (0-1)
    within it, along a first-order curve of rate ``rate`` (per interval): ``(1 - e^-rate s) / (1 - e^-rate)``
    (the response of a first-order lag of time constant ``dt / rate``); ``s`` for rate 0, front-loaded
    for rate > 0, back-loaded for rate < 0."""
    s, rate = np.asarray(s, dtype=float), np.asarray(rate, dtype=float)
    small = np.abs(rate) < _RATE_TOL
    r = np.where(small, 1.0, rate)
    return np.where(small, s + 0.5 * rate * s * (1.0 - s), np.expm1(-r * s) / np.expm1(-r))


def progress_slope(s, rate) -> np.ndarray:
    """d :func:`progress` / d ``s``."""
    s, rate = np.asarray(s, dtype=float), np.asarray(rate, dtype=float)
    small = np.abs(rate) < _RATE_TOL
    r = np.where(small, 1.0, rate)
    return np.where(small, 1.0 + 0.5 * rate * (1.0 - 2.0 * s), -r * np.exp(-r * s) / np.expm1(-r))


def mean_progress(rate) -> np.ndarray:
    """Mean of :func:`progress` over the interval (the end sample's weight in the signal's mean over it,
    :meth:`ventctl.replay.Replay.flow_join`): ``1 / (1 - e^-rate) - 1 / rate``, 0.5 for rate 0."""
    rate = np.asarray(rate, dtype=float)
    small = np.abs(rate) < _RATE_TOL
    r = np.where(small, 1.0, rate)
    return np.where(small, 0.5 + rate / 12.0, -1.0 / np.expm1(-r) - 1.0 / r)


def curve_rate(mean: float) -> float:
    """The rate whose curve (:func:`progress`) has the mean ``mean`` (0-1) over the interval: 0 for
    0.5, positive above (front-loaded), negative below; within ``CURVE_MAX_RATE``."""
    import scipy.optimize   # here, not at import: the CLI starts without scipy

    lo, hi = float(mean_progress(-CURVE_MAX_RATE)), float(mean_progress(CURVE_MAX_RATE))
    m = min(max(float(mean), lo), hi)
    if abs(m - 0.5) < 1e-12:
        return 0.0
    return float(scipy.optimize.brentq(lambda r: float(mean_progress(r)) - m, -CURVE_MAX_RATE, CURVE_MAX_RATE,
                                       xtol=1e-10))


def delay_weights(delay: float, dt: float, rates: np.ndarray, axis: int = -1):
    """``(i0, i1, w, dw)``: sample indices along ``axis`` with ``y_d = w y[i0] + (1 - w) y[i1]``, the
    weight ``w`` (shape of ``rates``) and ``dw / d delay`` (1/s). ``rates`` (any shape with the time
    along ``axis``): per sample, the rate of the interval that ends there (:func:`progress`)."""
    rates = np.asarray(rates, dtype=float)
    i0, i1, f = delay_indices(delay, dt, rates.shape[axis])
    lam = np.take(rates, i0, axis=axis)       # the interval from i1 to i0 (where i0 = i1, w is moot)
    return i0, i1, progress(1.0 - f, lam), progress_slope(1.0 - f, lam) / -dt


def shift_delay(y: np.ndarray, delay: float, dt: float, axis: int = -1, rates=None) -> np.ndarray:
    """Signals ``y`` delayed by ``delay`` s along ``axis`` (the time axis; see the module docstring),
    read along the curves of ``rates`` between samples when given (same shape as ``y``, or
    broadcastable to it; :func:`delay_weights`)."""
    if delay <= 0.0:
        return y
    y = np.asarray(y)
    if rates is not None:
        i0, i1, w, _ = delay_weights(delay, dt, np.broadcast_to(rates, y.shape), axis)
        return w * np.take(y, i0, axis=axis) + (1.0 - w) * np.take(y, i1, axis=axis)
    i0, i1, f = delay_indices(delay, dt, y.shape[axis])
    a = np.take(y, i0, axis=axis)
    return a if f == 0.0 else (1.0 - f) * a + f * np.take(y, i1, axis=axis)


class DelayLine:
    """Sample-by-sample delay line over a batch of signals (the closed-loop form of :func:`shift_delay`).

    ``push(y_t)`` takes the newest sample (n,) and returns the delayed sample of the same step;
    before the start the first sample is held. Without a delay the sample is returned as it is.
    """

    def __init__(self, delay: float, dt: float):
        self.n, self.f = delay_split(delay, dt)
        self._buf: np.ndarray | None = None
        self._t = 0

    def push(self, y: np.ndarray) -> np.ndarray:
        if self.n == 0 and self.f == 0.0:
            return y
        depth = self.n + 2
        if self._buf is None:
            self._buf = np.repeat(np.asarray(y, dtype=float)[None, :], depth, axis=0)
        self._buf[self._t % depth] = y
        a = self._buf[(self._t - self.n) % depth]
        out = a.copy() if self.f == 0.0 else (1.0 - self.f) * a + self.f * self._buf[(self._t - self.n - 1) % depth]
        self._t += 1
        return out
