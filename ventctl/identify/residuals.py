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
from ventctl.physics.lung import flow_rate
from ventctl.physics.valve import TanhValve, flow_sequence
from ventctl.replay import Replay
from ventctl.sim.openloop import R_EXHALE_DEFAULT
from ventctl.units import ML_PER_L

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


def effective_samples(residual: np.ndarray, breath_index: np.ndarray) -> float:
    """Effective number of independent samples of a residual: ``n (1 - ρ)/(1 + ρ)`` with ρ its lag-one
    autocorrelation within breaths (an AR(1) residual), at least one per breath."""
    r = np.asarray(residual, float)
    b = np.asarray(breath_index)
    counts = np.bincount(b).astype(float)
    r = r - (np.bincount(b, weights=r) / counts)[b]
    same = b[1:] == b[:-1]
    den = float(r @ r)
    rho = float(np.sum(r[1:][same] * r[:-1][same]) / den) if den > 0 else 0.0
    rho = min(max(rho, 0.0), 0.999)
    return float(max(len(r) * (1.0 - rho) / (1.0 + rho), len(counts)))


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
    dq = flow_rate(replay, q)
    lag = max(1, int(round(max_lag_s / dt)))
    lags, acf = correlation(r, r, lag)
    _, ccf = correlation(r, q, lag)
    return ResidualViews(model=result.model.name, phase_t=ph.x, phase_mean=ph.mean, phase_std=ph.std,
                         vs_flow=binned(q, r), vs_volume=binned(v, r), vs_dqdt=binned(dq, r),
                         vs_pressure=binned(replay.pressure, r), breath_mae=np.asarray(result.breath_mae),
                         lags_s=lags * dt, autocorrelation=acf, cross_flow=ccf,
                         noise_floor=noise_floor(r, bidx), mae=float(result.mae))


# ================================================================================ measurement artefacts
#: clipping: at least this many samples within this many noise standard deviations of the recording's
#: extreme, in runs of at least this many (a saturated sensor reads its limit with less than its noise)
CLIP_MIN_SAMPLES, CLIP_BAND_SIGMA, CLIP_MIN_RUN = 50, 1.0, 3
#: drift: the end-expiratory pressure trends by more than this (cmH2O) over the record, at a t-statistic above
DRIFT_MIN_CMH2O, DRIFT_MIN_T = 0.2, 5.0
#: end-expiratory window: the last share of each breath
END_EXP_SHARE = 0.2
#: flow offset: the net volume of a breath exceeds this share of its inspired volume, with the same sign on
#: at least this share of the breaths
OFFSET_MIN_SHARE, OFFSET_SIGN_SHARE = 0.1, 0.8
#: ... at a steady rate: the spread of the per-breath offset rate at most this share of its mean (a lung
#: that does not empty between breaths fills unevenly)
OFFSET_MAX_CV = 0.5


@dataclass(frozen=True)
class Artefact:
    """A measurement artefact found in a recording (not lung physics).

    Attributes
    ----------
    kind : {"clipping", "pressure_drift", "flow_offset"}
    evidence : str
        What was found, in numbers and units.
    size : float
        Clipped samples; drift over the record, cmH2O; flow offset, L/s.
    """

    kind: str
    evidence: str
    size: float

    def to_dict(self) -> dict:
        return {"kind": self.kind, "evidence": self.evidence, "size": float(self.size)}


def _longest_run(mask: np.ndarray) -> int:
    if not mask.any():
        return 0
    d = np.diff(np.concatenate([[0], mask.astype(np.int8), [0]]))
    return int(np.max(np.flatnonzero(d == -1) - np.flatnonzero(d == 1)))


def clipping(pressure: np.ndarray, breath_index: np.ndarray | None = None) -> list[Artefact]:
    """Pressure piled up at the recording's highest (or lowest) value: many samples within one noise
    standard deviation (:func:`noise_sigma`) of the extreme, where a signal with that noise would put one
    or two. A sensor or converter at the end of its range. (On noise-free data a flat plateau counts.)"""
    p = np.asarray(pressure, float)
    band = CLIP_BAND_SIGMA * noise_sigma(p, breath_index)
    band = band if np.isfinite(band) else 0.0
    out = []
    for side, ext in (("highest", np.max(p)), ("lowest", np.min(p))):
        on = np.abs(p - ext) <= band
        n, run = int(on.sum()), _longest_run(on)
        if n >= CLIP_MIN_SAMPLES and run >= CLIP_MIN_RUN:
            out.append(Artefact("clipping", f"pressure piles up at its {side} value {ext:.4g} cmH2O: {n} samples "
                                f"within {band:.2g} cmH2O (one noise standard deviation) of it, runs up to {run}: "
                                f"the sensor saturates there and the fit treats those samples as measured", n))
    return out


def artefacts(replay: Replay, compliance: float | None = None) -> list[Artefact]:
    """Measurement artefacts of ``replay``: pressure clipping, a pressure-sensor drift (the end-expiratory
    pressure trends from breath to breath at one rate), a flow offset (every breath's net volume of one
    sign: a flow-sensor offset, or a leak between the flow sensor and the lung).

    ``compliance`` (mL/cmH2O, the fitted lung's): volume kept in the lung raises its end-expiratory
    pressure by V/C and is not counted as offset (a slow lung filling over the first breaths)."""
    out = clipping(replay.pressure, replay.breath_index())
    breaths = [b for b in replay.complete_breaths() if len(b) >= 5]
    if len(breaths) < 3:
        return out
    # a drift moves the end-expiratory pressure from breath to breath at one rate (within a breath it
    # looks like a leak, and the fit's per-breath offsets take its mean)
    t_end, p_end = [], []
    for b in breaths:
        k = max(2, int(END_EXP_SHARE * len(b)))
        seg = slice(b.stop - k, b.stop)
        t_end.append(float(np.mean(replay.time[seg])))
        p_end.append(float(np.median(replay.pressure[seg])))
    t_end, p_end = np.array(t_end), np.array(p_end)
    A = np.column_stack([t_end - t_end.mean(), np.ones_like(t_end)])
    coef = np.linalg.lstsq(A, p_end, rcond=None)[0]
    s2 = float(np.sum((p_end - A @ coef) ** 2)) / (len(p_end) - 2)
    se = np.sqrt(s2 / float(A[:, 0] @ A[:, 0]))
    total = float(coef[0] * (t_end[-1] - t_end[0]))
    tstat = abs(coef[0]) / se if se > 0 else np.inf
    if abs(total) > DRIFT_MIN_CMH2O and tstat > DRIFT_MIN_T:
        out.append(Artefact("pressure_drift", f"the end-expiratory pressure trends by {total:+.3g} cmH2O over "
                            f"{t_end[-1] - t_end[0]:.3g} s ({coef[0]:+.3g} cmH2O/s, t = {tstat:.1f} over {len(p_end)} "
                            f"breaths): a drifting pressure sensor (or PEEP not held); the fit's per-breath "
                            f"offsets absorb it", total))
    if replay.mode == "flow":
        # volume that stays in the lung raises its pressure by V/C; what the flow sensor counts beyond that
        # did not reach the lung (an offset, or gas lost between the sensor and the lung)
        q = replay.flow_or_derived()
        p = replay.pressure
        c_l = (compliance if compliance is not None and np.isfinite(compliance) else np.inf) / ML_PER_L
        net, vin, dur = [], [], []
        for b in breaths:
            qb = q[b.slice]
            # end-expiratory pressure after the breath minus before it (the breath starts at inspiration onset)
            dp = float(np.median(p[b.stop - 3:b.stop]) - np.median(p[b.start - 3:b.start])) if b.start >= 3 else 0.0
            net.append(float(np.sum(qb)) * replay.dt - (c_l * dp if np.isfinite(c_l) else 0.0))
            vin.append(float(np.sum(np.clip(qb, 0.0, None))) * replay.dt)
            dur.append(len(b) * replay.dt)
        net, vin, dur = np.array(net), np.array(vin), np.array(dur)
        ok = vin > 0
        if ok.sum() >= 3:
            share = np.median(net[ok] / vin[ok])
            same = max(np.mean(net[ok] > 0), np.mean(net[ok] < 0))
            rate = net[ok] / dur[ok]
            steady = np.std(rate) <= OFFSET_MAX_CV * abs(np.mean(rate))
            if abs(share) > OFFSET_MIN_SHARE and same >= OFFSET_SIGN_SHARE and steady:
                off = float(np.median(net[ok] / dur[ok]))
                out.append(Artefact("flow_offset", f"every breath's net volume, beyond what the lung's pressure "
                                    f"shows it kept, is {100 * share:+.0f} % of its inspired volume ({off:+.3g} L/s on "
                                    f"average): a flow-sensor offset, or a leak between the flow sensor and the lung",
                                    off))
    return out
