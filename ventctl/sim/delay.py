"""The delay line: a signal delayed by ``delay`` seconds at sample time ``dt``.

``delay / dt = n + f`` samples: whole samples are shifted exactly, a fractional remainder ``f``
interpolates linearly between the two neighbouring samples, ``y_d[t] = (1 - f) y[t - n] + f y[t - n - 1]``;
before the start the first sample is held. One definition (:func:`delay_split`) serves the array form
(:func:`shift_delay`, :func:`delay_indices`: open-loop replay, fit, valve dead time), the sample-by-sample
form (:class:`DelayLine`: the closed loop) and the transfer function (:func:`ventctl.physics.lung.delay_tf`).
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


def shift_delay(y: np.ndarray, delay: float, dt: float, axis: int = -1) -> np.ndarray:
    """Signals ``y`` delayed by ``delay`` s along ``axis`` (the time axis; see the module docstring)."""
    if delay <= 0.0:
        return y
    y = np.asarray(y)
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
