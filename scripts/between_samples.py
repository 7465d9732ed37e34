"""How much of the lung's volume the sampled net flow carries, on the independent reference simulator's
noise-free truth (SYNTHETIC recordings; docs/validation.md, issue 12's targets).

For each null recording (single compartment, no effect) the alveolar volume the reference integrated
at its fine step is compared, at the sample instants, with the integral of its sampled net flow under
several joins between samples: linear (ventctl's ``flow_sampling="linear"``), a cubic spline, Akima and
PCHIP, the reference's own valve law (each interval the response of a first-order lag of time
constant tau to a command held over the interval, matched to both samples), and the linear join with
the exhalation onsets weighted as the fit estimates them (``Replay.flow_join``, at the reference's own
median onset weight, measured from its fine-step volume). Each breath is integrated from its own first
sample; the error is shown as pressure through the elastance, cmH2O.

    python scripts/between_samples.py
"""

import numpy as np
from scipy.interpolate import Akima1DInterpolator, CubicSpline, PchipInterpolator

from ventctl.testing.reference import Config, Lung, Protocol, Sensors, simulate

CASES = [(5.0, 10.0, 0.010), (20.0, 20.0, 0.010), (5.0, 10.0, 0.033), (20.0, 20.0, 0.033)]  # R, C, dt
LAGS_S = (0.005, 0.010, 0.015, 0.020)   # the reference's inhale valve lag is 15 ms
ML_PER_L = 1e3


def lag_hold_volume(q: np.ndarray, dt: float, tau: float) -> np.ndarray:
    """Cumulative integral (L) of a flow that, within each interval, is a first-order lag (tau, s)
    responding to a held level chosen so that it joins the samples ``q`` (L/s)."""
    a = np.exp(-dt / tau)
    u = (q[1:] - q[:-1] * a) / (1 - a)
    return np.concatenate([[0.0], np.cumsum(u * dt + (q[:-1] - u) * tau * (1 - a))])


def per_breath_error(v: np.ndarray, truth: np.ndarray, breath_id: np.ndarray, c_ml: float) -> float:
    """Mean |volume error| / C, cmH2O, each breath's integral started at its first sample."""
    e = (v - truth) * ML_PER_L / c_ml
    return float(np.mean(np.abs(np.concatenate([e[breath_id == b] - e[breath_id == b][0]
                                                 for b in np.unique(breath_id)]))))


for R, C, dt in CASES:
    rec = simulate(Config(lung=Lung(R=R, C=C), sensors=Sensors(pressure_noise=0.0, flow_noise=0.0),
                          protocol=Protocol(dt=dt, duration=15.0), seed=3))
    q, V = np.asarray(rec.truth["flow"]), np.asarray(rec.truth["V1"])
    t, bid = np.arange(len(q)) * dt, np.asarray(rec.replay.breath_id)
    joins = {"linear": np.concatenate([[0.0], np.cumsum(0.5 * dt * (q[1:] + q[:-1]))])}
    for name, interp in (("cubic", CubicSpline), ("akima", Akima1DInterpolator), ("pchip", PchipInterpolator)):
        F = interp(t, q).antiderivative()
        joins[name] = F(t) - F(t[0])
    for tau in LAGS_S:
        joins[f"lag {tau * 1e3:.0f} ms"] = lag_hold_volume(q, dt, tau)
    k = rec.replay.exhale_onsets()
    w = float(np.median((np.diff(V)[k] / dt - q[k]) / (q[k + 1] - q[k])))
    ew = rec.replay.flow_join(w)
    joins[f"onset w {w:.2f}"] = np.concatenate([[0.0], np.cumsum(dt * (q[:-1] + ew[:-1] * np.diff(q)))])
    row = ", ".join(f"{k} {per_breath_error(v + V[0], V, bid, C):.4f}" for k, v in joins.items())
    print(f"R{R:g}/C{C:g} dt {dt * 1e3:.0f} ms: {row} cmH2O")
