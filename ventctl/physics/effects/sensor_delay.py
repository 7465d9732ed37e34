"""Pure delay of the measured pressure."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import Effect, Param

#: longest sensor delay the start-value scan tries, s
SCAN_MAX_S = 0.3
#: a fitted delay below this share of a sample is no delay (shorter ones are within the jitter of the
#: sampling instant); above it a sub-sample delay counts when the data determine it (the diagnosis
#: checks its standard error on the effective number of samples)
MIN_DELAY_SAMPLES = 0.1


class SensorDelay(Effect):
    """Pure delay of the measured pressure (transport in the sensing line, filtering, sampling).

    ``P_meas(t) = P(t - delay)``. Exact in discrete time: a shift by ``delay/dt`` samples (a fractional
    remainder interpolates linearly between the two neighbouring samples). In continuous time,
    :meth:`LungModel.to_ss` uses a Padé approximation (``control.pade``). It only changes what is
    *measured*: the exhalation path and the lung see the true pressure.

    Linear part: ``exp(-s·delay)`` (Padé in continuous time).
    """

    name = "sensor_delay"
    params = (Param("delay", "s", 0.02, 0.0, 0.5, "pure delay of the measured pressure"),)
    slot = "sensor"
    physics = "P_meas(t) = P(t - delay)"
    linear_part = "exp(-s·delay), Padé in continuous time, exact shift in discrete time"
    meaning = "the measured pressure lags the lung (transport in the sensing line, filtering)"
    vanishing = {"delay": 0.0}
    near_vanishing = {"delay": 0.0}
    delay_scan_max_s = SCAN_MAX_S

    @staticmethod
    def output_delay(values):
        return float(values["delay"])

    @classmethod
    def guess(cls, start, data):
        return {"delay": data.shift_s}

    @classmethod
    def plausibility(cls, params, model, data):
        if params["delay"] < MIN_DELAY_SAMPLES * data.dt:
            return [f"delay {params['delay'] * 1000:.3g} ms is below {MIN_DELAY_SAMPLES:g} of a sample"]
        return []

    @staticmethod
    def signature(sig):
        return -np.gradient(sig["prediction"], sig["dt"])
