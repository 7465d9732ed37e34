"""Where a fitted model fails: residual views a control engineer would look at, as data.

Every view is computed from the replay and a fit's residual (measured minus fitted pressure, cmH2O):

- **where in the breath**: residual against time since the breath start, mean and spread over breaths;
- residual against flow (L/s), volume (L), dQ/dt (L/s²) and pressure (cmH2O), binned (mean, spread);
- per-breath MAE;
- residual autocorrelation and its cross-correlation with flow at lags (s): a peak away from lag 0
  points at a delay, a slow decay at unmodelled dynamics.

And the noise floor: the white part of the residual estimated from robust second differences (a smooth
model error barely changes second differences; white noise of standard deviation σ gives second
differences of standard deviation √6 σ). Reported as the MAE a perfect model would reach, σ √(2/π).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ventctl.identify.fit import breath_volume
from ventctl.physics.lung import flow_derivative
from ventctl.physics.valve import TanhValve, flow_sequence
from ventctl.replay import Replay
from ventctl.sim.openloop import R_EXHALE_DEFAULT

#: bins of the "where in the breath" view and of the residual-against-signal views
N_PHASE_BINS, N_SIGNAL_BINS = 40, 20
#: longest lag of the correlation views, s
MAX_LAG_S = 0.5
#: MAD -> standard deviation of a Gaussian
MAD_TO_STD = 1.4826
#: standard deviation of the second difference of unit white noise
SECOND_DIFF_STD = np.sqrt(6.0)
#: mean absolute value of a unit Gaussian
GAUSS_MAE = np.sqrt(2.0 / np.pi)


def noise_sigma(residual: np.ndarray, breath_index: np.ndarray | None = None) -> float:
    """Standard deviation (cmH2O) of the white part of a residual, from robust second differences
    (median absolute deviation), not crossing breath boundaries."""
    r = np.asarray(residual, dtype=float)
    d2 = r[2:] - 2.0 * r[1:-1] + r[:-2]
    if breath_index is not None:
        b = np.asarray(breath_index)
        d2 = d2[(b[2:] == b[1:-1]) & (b[1:-1] == b[:-2])]
    if d2.size == 0:
        return float("nan")
    return float(MAD_TO_STD * np.median(np.abs(d2 - np.median(d2))) / SECOND_DIFF_STD)


def noise_floor(residual: np.ndarray, breath_index: np.ndarray | None = None) -> float:
    """MAE (cmH2O) a model reaches when only white measurement noise is left: ``σ √(2/π)``."""
    return GAUSS_MAE * noise_sigma(residual, breath_index)


@dataclass(frozen=True)
class Binned:
    """A residual binned against a signal: bin centres (signal unit), mean and standard deviation of
    the residual in each bin (cmH2O), samples per bin."""

    x: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    count: np.ndarray


def binned(x: np.ndarray, r: np.ndarray, bins: int | np.ndarray = N_SIGNAL_BINS) -> Binned:
    """Residual ``r`` binned against ``x`` (equal-width bins over the 1st-99th percentile range)."""
    x = np.asarray(x, float)
    if np.isscalar(bins):
        lo, hi = np.percentile(x, [1, 99])
        if hi <= lo:
            lo, hi = lo - 0.5, hi + 0.5
        edges = np.linspace(lo, hi, int(bins) + 1)
    else:
        edges = np.asarray(bins, float)
    k = np.clip(np.digitize(x, edges) - 1, 0, len(edges) - 2)
    n = np.bincount(k, minlength=len(edges) - 1).astype(float)
    s = np.bincount(k, weights=r, minlength=len(edges) - 1)
    s2 = np.bincount(k, weights=r * r, minlength=len(edges) - 1)
    with np.errstate(invalid="ignore", divide="ignore"):
        mean = s / n
        std = np.sqrt(np.maximum(s2 / n - mean ** 2, 0.0))
    return Binned(0.5 * (edges[1:] + edges[:-1]), mean, std, n.astype(int))


def correlation(a: np.ndarray, b: np.ndarray, max_lag: int) -> tuple[np.ndarray, np.ndarray]:
    """Normalised cross-correlation ``corr(a[t], b[t - lag])`` for lags -max_lag..max_lag (samples)."""
    a = np.asarray(a, float) - np.mean(a)
    b = np.asarray(b, float) - np.mean(b)
    n = len(a)
    den = np.sqrt((a @ a) * (b @ b)) or 1.0
    lags = np.arange(-max_lag, max_lag + 1)
    full = np.correlate(a, b, mode="full")      # index n-1 is lag 0
    return lags, full[n - 1 + lags] / den


def flow_signal(replay: Replay, valve=None, r_exhale: float = R_EXHALE_DEFAULT) -> np.ndarray:
    """Flow into the patient, L/s: measured when the replay has it, else estimated from the valve
    command and the exhalation limb, ``Q_valve(u_in) - u_out (P - PEEP)/r_exhale``."""
    if replay.mode == "flow":
        return replay.flow_or_derived()
    if replay.u_in is None:
        return np.zeros(len(replay))
    u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
    return flow_sequence(valve or TanhValve(), replay.u_in, replay.dt) - u_out * (replay.pressure - replay.peep()) / r_exhale


@dataclass(frozen=True)
class ResidualViews:
    """The residual views of one fit (see the module docstring). Times in s, residuals in cmH2O."""

    model: str
    phase_t: np.ndarray
    phase_mean: np.ndarray
    phase_std: np.ndarray
    vs_flow: Binned
    vs_volume: Binned
    vs_dqdt: Binned
    vs_pressure: Binned
    breath_mae: np.ndarray
    lags_s: np.ndarray
    autocorrelation: np.ndarray
    cross_flow: np.ndarray
    noise_floor: float
    mae: float

    def to_dict(self) -> dict:
        """JSON-ready (lists instead of arrays)."""
        def clean(v):
            if isinstance(v, np.ndarray):
                return [None if not np.isfinite(x) else float(x) for x in v.ravel()]
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            return v
        return clean(asdict(self))


def residual_views(replay: Replay, result, max_lag_s: float = MAX_LAG_S) -> ResidualViews:
    """All residual views of ``result`` (a :class:`~ventctl.identify.fit.FitResult`) on ``replay``."""
    r = np.asarray(result.residual, float)
    dt = replay.dt
    bidx = replay.breath_index()
    starts = replay.breath_starts()
    t_in = (np.arange(len(r)) - starts[bidx]) * dt
    edges = np.linspace(0.0, float(np.percentile(t_in, 99)) + dt, N_PHASE_BINS + 1)
    ph = binned(t_in, r, edges)
    q = flow_signal(replay)
    v = breath_volume(replay, q)
    dq = flow_derivative(q, dt)
    lag = max(1, int(round(max_lag_s / dt)))
    lags, acf = correlation(r, r, lag)
    _, ccf = correlation(r, q, lag)
    return ResidualViews(model=result.model.name, phase_t=ph.x, phase_mean=ph.mean, phase_std=ph.std,
                         vs_flow=binned(q, r), vs_volume=binned(v, r), vs_dqdt=binned(dq, r),
                         vs_pressure=binned(replay.pressure, r), breath_mae=np.asarray(result.breath_mae),
                         lags_s=lags * dt, autocorrelation=acf, cross_flow=ccf,
                         noise_floor=noise_floor(r, bidx), mae=float(result.mae))
