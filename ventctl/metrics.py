"""Per-breath step-response metrics of pressure-control breaths, for measured and simulated traces alike.

Every metric is relative to the breath's PEEP baseline and PIP target (span ``PIP - PEEP``) and is
measured from the **onset of the step**: the first sample at which the target leaves PEEP. A target
that rises over several samples (a ramp, e.g. RespiraWorks' 3 cmH2O per 10 ms set point) is handled
the same way: the onset is the ramp's first sample, the plateau the samples at PIP. A recording
without a target gets a step target (PIP over inspiration, PEEP elsewhere) from its labels, else from
the pressure itself (see :func:`replay_metrics`).

Definitions (``p`` the pressure, cmH2O; times in s from the onset):

- ``rise_time``: time between the first crossings of ``PEEP + 10 %`` and ``PEEP + 90 %`` of the span,
  linearly interpolated between samples (NaN when 90 % is never reached during inspiration).
- ``t90``: time from the onset to the first crossing of 90 % (interpolated).
- ``overshoot``: ``max(0, max p - PIP) / span`` over inspiration, % of the span.
- ``settling_2`` / ``settling_5``: time from the onset after which ``|p - PIP|`` stays inside the band
  up to the end of the plateau (sample-based, like ``control.step_info``). The band half-width is
  2 % / 5 % of the span, widened to at least ``NOISE_BAND_K`` noise standard deviations so that sensor
  noise alone cannot keep a breath "unsettled". NaN when the last plateau sample is still outside.
- ``sse``: steady-state error ``mean(PIP - p)`` over the last ``SSE_TAIL_FRAC`` of the plateau, cmH2O.
- ringing, after the first peak (the first local maximum at or after the 90 % crossing) and on a
  ``RING_MEDIAN_S``-wide running median of ``p`` (removes single-sample sensor spikes, keeps the
  < 15 Hz oscillations a lung/valve loop can produce):

  * ``ring_crossings``: number of traversals of the band ``PIP ± ring_band`` (a Schmitt trigger: one
    crossing each time the trace goes from above ``PIP + ring_band`` to below ``PIP - ring_band`` or
    back; wandering inside the band counts nothing);
  * ``ring_band = max(RING_BAND_FRAC * span, RING_NOISE_K * noise_std, RING_MIN_CMH2O)``: the
    hysteresis, tied to the breath's noise estimate so that noise is never counted as ringing;
  * ``ring_ptp``: peak-to-peak amplitude of ``p`` on the plateau after the first peak, cmH2O (raw);
  * ``damping``: damping ratio from the logarithmic decrement of the first two positive excursions
    of ``p - PIP`` above ``max(DAMPING_MIN_FRAC * span, RING_NOISE_K * noise_std)``,
    ``delta = ln(a1 / a2)``, ``zeta = delta / sqrt(4 pi^2 + delta^2)`` (negative for a growing
    oscillation; NaN when fewer than two peaks exist);
  * ``rings``: ``ring_crossings >= RING_MIN_CROSSINGS`` (at least one full cycle beyond the band).

- ``noise_std``: robust sensor-noise estimate of the breath, ``1.4826 MAD(d2 p) / sqrt(6)`` over the
  whole breath (second differences cancel smooth signal; the median ignores the minority of samples
  that carry transients or oscillation), cmH2O.
- ``peep_error``: ``mean(p - PEEP)`` over the last ``PEEP_TAIL_FRAC`` of expiration, cmH2O.
- ``l1``: the thesis's loss, time-integrated ``|target - p|`` over inspiration, cmH2O·s.

Differences from ``control.step_info`` (on deviation data ``p - PEEP`` with ``yfinal = PIP - PEEP``):
step_info takes the first *sample* at or above a level, we interpolate between the two samples that
bracket it, so crossing times differ by less than one sample period (rise time by less than one
sample); step_info's settling band is relative to the final value over the whole record and never
widened, ours is relative to the target, ends with the plateau and is widened to the noise floor
(identical on clean data); overshoot is identical.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, fields

import numpy as np

#: levels of the rise time, fraction of the span
RISE_LO_FRAC, RISE_HI_FRAC = 0.1, 0.9
#: settling bands, fraction of the span
SETTLE_BANDS = {"settling_2": 0.02, "settling_5": 0.05}
#: noise standard deviations a settling band is widened to at least
NOISE_BAND_K = 3.0
#: tail of the plateau the steady-state error is averaged over, fraction of the plateau
SSE_TAIL_FRAC = 0.5
#: tail of expiration the PEEP error is averaged over, fraction of expiration
PEEP_TAIL_FRAC = 0.5
#: ringing hysteresis: fraction of the span
RING_BAND_FRAC = 0.10
#: ringing hysteresis: noise standard deviations
RING_NOISE_K = 4.0
#: ringing hysteresis: absolute floor, cmH2O (the ±1 cmH2O class of ventilator pressure sensors)
RING_MIN_CMH2O = 1.0
#: width of the running median applied before ringing detection, s
RING_MEDIAN_S = 0.03
#: smallest excursion used for the log decrement, fraction of the span (noise-free traces)
DAMPING_MIN_FRAC = 0.002
#: band traversals that make a breath "ring"
RING_MIN_CROSSINGS = 2
#: Gaussian MAD -> standard deviation
MAD_TO_STD = 1.4826
#: fewest plateau samples a breath needs for its plateau metrics
MIN_PLATEAU_SAMPLES = 2

#: per-breath float metrics, with units (the order of :class:`BreathMetrics`)
METRIC_UNITS = {
    "peep": "cmH2O", "pip": "cmH2O", "rise_time": "s", "t90": "s", "overshoot": "% of PIP-PEEP",
    "settling_2": "s", "settling_5": "s", "sse": "cmH2O", "ring_crossings": "count", "ring_ptp": "cmH2O",
    "ring_band": "cmH2O", "damping": "1", "noise_std": "cmH2O", "peep_error": "cmH2O", "l1": "cmH2O*s",
    "rings": "bool",
}


@dataclass(frozen=True)
class BreathMetrics:
    """Metrics of one breath (see the module docstring for definitions and units)."""

    peep: float
    pip: float
    rise_time: float
    t90: float
    overshoot: float
    settling_2: float
    settling_5: float
    sse: float
    ring_crossings: int
    ring_ptp: float
    ring_band: float
    damping: float
    noise_std: float
    peep_error: float
    l1: float
    rings: bool

    def to_dict(self) -> dict:
        """Plain dict, NaN -> None (JSON-friendly)."""
        return {k: _jsonable(v) for k, v in asdict(self).items()}


def _jsonable(v):
    if isinstance(v, (bool, np.bool_)):
        return bool(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    v = float(v)
    return None if not np.isfinite(v) else v


@dataclass(frozen=True)
class MetricsBatch:
    """Metrics of a batch of breaths: one array (n_breaths,) per metric (names as in
    :class:`BreathMetrics`), plus ``onset`` (sample index of each breath's onset in its source)."""

    values: dict
    onset: np.ndarray

    def __len__(self) -> int:
        return len(self.onset)

    def __getattr__(self, name):
        try:
            return self.__dict__["values"][name]
        except KeyError:
            raise AttributeError(name) from None

    def breath(self, i: int) -> BreathMetrics:
        """Metrics of breath ``i``."""
        return BreathMetrics(**{f.name: self.values[f.name][i] for f in fields(BreathMetrics)})

    def breaths(self) -> list[BreathMetrics]:
        """Every breath's metrics."""
        return [self.breath(i) for i in range(len(self))]

    def summary(self) -> dict:
        """Across breaths: mean, median, min, max of every float metric (NaNs ignored, and counted
        as ``n_nan``), plus ``n_breaths``, ``n_ringing`` and ``n_settled_2`` / ``n_settled_5``."""
        out = {"n_breaths": len(self), "n_ringing": int(np.sum(self.values["rings"])),
               "n_settled_2": int(np.sum(np.isfinite(self.values["settling_2"]))),
               "n_settled_5": int(np.sum(np.isfinite(self.values["settling_5"])))}
        for k in METRIC_UNITS:
            if k == "rings":
                continue
            v = np.asarray(self.values[k], float)
            ok = v[np.isfinite(v)]
            st = {"unit": METRIC_UNITS[k], "n_nan": int(len(v) - len(ok))}
            for name, fn in (("mean", np.mean), ("median", np.median), ("min", np.min), ("max", np.max)):
                st[name] = float(fn(ok)) if len(ok) else None
            out[k] = st
        return out


# ----------------------------------------------------------------------------- helpers
def _first_crossing(p: np.ndarray, level: np.ndarray, ok: np.ndarray, dt: float) -> np.ndarray:
    """Time (s from column 0) of the first upward crossing of ``level`` (n,) in rows of ``p``,
    interpolated between samples; NaN when never reached inside ``ok``."""
    above = (p >= level[:, None]) & ok
    hit = above.any(axis=1)
    i = np.argmax(above, axis=1)
    rows = np.arange(len(p))
    im1 = np.maximum(i - 1, 0)
    p1, p0 = p[rows, i], p[rows, im1]
    frac = np.where((i > 0) & (p1 > p0), (level - p0) / np.where(p1 > p0, p1 - p0, 1.0), 1.0)
    t = (im1 + np.clip(frac, 0.0, 1.0)) * dt
    t = np.where(i == 0, 0.0, t)
    return np.where(hit, t, np.nan)


def _running_median(p: np.ndarray, width: int) -> np.ndarray:
    """Centred running median over ``width`` (odd) samples along axis 1 (edges: shorter windows by
    edge replication)."""
    if width <= 1:
        return p
    h = width // 2
    pad = np.pad(p, ((0, 0), (h, h)), mode="edge")
    win = np.lib.stride_tricks.sliding_window_view(pad, width, axis=1)
    return np.median(win, axis=-1)


def _schmitt(e: np.ndarray, band: np.ndarray, ok: np.ndarray) -> np.ndarray:
    """Hysteresis state of ``e`` (n, m) against ``±band`` (n,): +1 after the last excursion above
    ``band``, -1 after one below ``-band``, 0 before any, only where ``ok``."""
    raw = np.where(ok & (e > band[:, None]), 1, np.where(ok & (e < -band[:, None]), -1, 0))
    idx = np.where(raw != 0, np.arange(e.shape[1])[None, :], -1)
    last = np.maximum.accumulate(idx, axis=1)
    st = np.take_along_axis(raw, np.maximum(last, 0), axis=1)
    return np.where(last >= 0, st, 0)


def _masked_mean(x: np.ndarray, m: np.ndarray) -> np.ndarray:
    n = m.sum(axis=1)
    return np.where(n > 0, np.where(m, x, 0.0).sum(axis=1) / np.maximum(n, 1), np.nan)


def _tail(mask: np.ndarray, frac: float) -> np.ndarray:
    """The last ``frac`` of the True samples of each row of ``mask``."""
    c = np.cumsum(mask, axis=1)
    n = c[:, -1:]
    return mask & (c > np.floor((1.0 - frac) * n))


# ----------------------------------------------------------------------------- core
def breath_metrics(pressure, target, inspiration, dt: float, valid=None, peep=None, pip=None) -> MetricsBatch:
    """Metrics of a batch of breaths laid out as rows, column 0 = the step onset.

    Parameters
    ----------
    pressure, target : array (n_breaths, n_steps)
        Airway pressure and target, cmH2O (NaN pressure = a diverged loop; its metrics are NaN).
    inspiration : bool array (n_breaths, n_steps)
        Inspiratory phase (expiratory valve closed).
    dt : float
        Sample period, s.
    valid : bool array (n_breaths, n_steps), optional
        Real samples (rows of unequal length are padded); default all.
    peep, pip : array (n_breaths,), optional
        Baseline and plateau target, cmH2O; default the target's minimum over expiration (else over
        the row) and its maximum over inspiration.
    """
    p = np.atleast_2d(np.asarray(pressure, float))
    tg = np.atleast_2d(np.asarray(target, float))
    nb, nt = p.shape
    valid = np.ones((nb, nt), bool) if valid is None else np.atleast_2d(np.asarray(valid, bool))
    insp = np.atleast_2d(np.asarray(inspiration, bool)) & valid
    exp_ = valid & ~insp
    if pip is None:
        pip = np.where(insp.any(axis=1), np.max(np.where(insp, tg, -np.inf), axis=1), np.max(np.where(valid, tg, -np.inf), axis=1))
    if peep is None:
        lo_exp = np.min(np.where(exp_, tg, np.inf), axis=1)
        peep = np.where(np.isfinite(lo_exp), lo_exp, np.min(np.where(valid, tg, np.inf), axis=1))
    pip = np.broadcast_to(np.asarray(pip, float), (nb,)).copy()
    peep = np.broadcast_to(np.asarray(peep, float), (nb,)).copy()
    span = pip - peep
    span_safe = np.where(np.abs(span) > 1e-9, span, np.nan)
    finite = np.isfinite(p) | ~valid
    diverged = ~finite.all(axis=1)
    pf = np.where(np.isfinite(p), p, 0.0)
    tol = 1e-6 * np.abs(span)[:, None] + 1e-9
    plateau = insp & (tg >= pip[:, None] - tol)
    k = np.arange(nt)[None, :]

    # noise: robust std of second differences over the breath
    d2 = np.where(valid[:, 2:] & valid[:, 1:-1] & valid[:, :-2], pf[:, 2:] - 2 * pf[:, 1:-1] + pf[:, :-2], np.nan)
    if nt >= 3:
        with np.errstate(all="ignore"):
            med = np.nanmedian(d2, axis=1, keepdims=True) if np.isfinite(d2).any() else np.zeros((nb, 1))
            noise = MAD_TO_STD * np.nanmedian(np.abs(d2 - med), axis=1) / np.sqrt(6.0)
        noise = np.nan_to_num(noise, nan=0.0)
    else:
        noise = np.zeros(nb)

    # rise
    t10 = _first_crossing(pf, peep + RISE_LO_FRAC * span, insp, dt)
    t90 = _first_crossing(pf, peep + RISE_HI_FRAC * span, insp, dt)
    rise = t90 - t10
    # overshoot
    pmax = np.max(np.where(insp, pf, -np.inf), axis=1)
    overshoot = np.maximum(0.0, pmax - pip) / span_safe * 100.0
    # settling (sample-based, to the end of the plateau)
    err = pf - pip[:, None]
    last_plat = np.where(plateau.any(axis=1), nt - 1 - np.argmax(plateau[:, ::-1], axis=1), -1)
    upto = insp & (k <= last_plat[:, None])
    settle = {}
    for name, frac in SETTLE_BANDS.items():
        band = np.maximum(frac * np.abs(span), NOISE_BAND_K * noise)
        out = upto & (np.abs(err) > band[:, None])
        last_out = np.where(out.any(axis=1), nt - 1 - np.argmax(out[:, ::-1], axis=1), -1)
        ok = (last_plat >= 0) & (last_out < last_plat)
        settle[name] = np.where(ok, (last_out + 1) * dt, np.nan)
    # steady-state error on the plateau tail
    n_plat = plateau.sum(axis=1)
    sse = np.where(n_plat >= MIN_PLATEAU_SAMPLES, _masked_mean(pip[:, None] - pf, _tail(plateau, SSE_TAIL_FRAC)), np.nan)
    # ringing
    width = max(1, int(round(RING_MEDIAN_S / dt)))
    width += (width + 1) % 2
    pm = _running_median(pf, width)
    i90 = np.where(np.isfinite(t90), np.floor(np.nan_to_num(t90) / dt + 1e-9).astype(int), nt)
    is_peak = np.zeros((nb, nt), bool)
    is_peak[:, :-1] = pm[:, :-1] >= pm[:, 1:]
    is_peak &= (k >= i90[:, None]) & insp
    has_peak = is_peak.any(axis=1)
    first_peak = np.where(has_peak, np.argmax(is_peak, axis=1), nt)
    after = plateau & (k >= first_peak[:, None])
    ring_band = np.maximum.reduce([RING_BAND_FRAC * np.abs(span), RING_NOISE_K * noise, np.full(nb, RING_MIN_CMH2O)])
    em = pm - pip[:, None]
    st = _schmitt(em, ring_band, after)
    st_prev = np.concatenate([np.zeros((nb, 1), int), st[:, :-1]], axis=1)
    crossings = ((st * st_prev) == -1).sum(axis=1)
    ptp = np.where(after.any(axis=1), np.max(np.where(after, pf, -np.inf), axis=1) - np.min(np.where(after, pf, np.inf), axis=1), np.nan)
    # damping from the first two positive excursions above a small noise band
    dband = np.maximum(DAMPING_MIN_FRAC * np.abs(span), RING_NOISE_K * noise)
    sd = _schmitt(em, dband, after)
    sd_prev = np.concatenate([np.zeros((nb, 1), int), sd[:, :-1]], axis=1)
    entries = np.cumsum((sd == 1) & (sd_prev != 1), axis=1)
    a1 = np.max(np.where((sd == 1) & (entries == 1) & after, em, -np.inf), axis=1)
    a2 = np.max(np.where((sd == 1) & (entries == 2) & after, em, -np.inf), axis=1)
    two = np.isfinite(a1) & np.isfinite(a2) & (a1 > 0) & (a2 > 0)
    with np.errstate(all="ignore"):
        delta = np.log(np.where(two, a1, 1.0) / np.where(two, a2, 1.0))
    damping = np.where(two, delta / np.sqrt(4 * np.pi ** 2 + delta ** 2), np.nan)
    # PEEP error, L1
    peep_err = _masked_mean(pf - peep[:, None], _tail(exp_, PEEP_TAIL_FRAC))
    l1 = np.where(insp, np.abs(tg - pf), 0.0).sum(axis=1) * dt

    vals = dict(peep=peep, pip=pip, rise_time=rise, t90=t90, overshoot=overshoot, sse=sse,
                ring_crossings=crossings.astype(int), ring_ptp=ptp, ring_band=ring_band, damping=damping,
                noise_std=noise, peep_error=peep_err, l1=l1, **settle)
    for key in list(vals):
        if key in ("peep", "pip"):
            continue
        v = vals[key]
        if key == "ring_crossings":
            vals[key] = np.where(diverged, 0, v)
        else:
            vals[key] = np.where(diverged, np.nan, v).astype(float)
    vals["l1"] = np.where(diverged, np.inf, l1)
    vals["rings"] = (vals["ring_crossings"] >= RING_MIN_CROSSINGS) | diverged
    return MetricsBatch(values=vals, onset=np.zeros(nb, int))


# ----------------------------------------------------------------------------- sources
def plateau_error(sse):
    """The plateau error as users read it: pressure minus PIP (cmH2O, positive above the target), i.e.
    ``-sse``; None (not measurable) stays None. Every table and CLI line prints this one."""
    return None if sse is None else -float(sse)


def closed_loop_metrics(result) -> MetricsBatch:
    """Metrics of every row of a :class:`~ventctl.sim.closed_loop.ClosedLoopResult` (one breath per
    row, onset at column 0; the noise-free pressure is scored). Diverged loops get NaN metrics,
    infinite L1 and ``rings`` True. Breaths are split by the set point's phase (``result.phase``)."""
    insp = np.asarray(result.phase) < 0.5
    return breath_metrics(result.pressure, result.target, insp, result.dt)


def _onsets(replay, insp: np.ndarray, sig: np.ndarray) -> np.ndarray:
    """Breath onsets: each breath start walked back over the rising part of ``sig`` (a target ramp),
    so that the onset is the first sample that left the baseline."""
    starts = replay.breath_starts()
    on = []
    for j, s in enumerate(starts):
        lo = starts[j - 1] if j > 0 else 0
        i = int(s)
        base = float(np.min(sig[lo:i])) if i > lo else float(sig[i])
        while i - 1 > lo and sig[i - 1] > sig[i - 2] + 1e-9 and sig[i - 1] > base + 1e-9:
            i -= 1
        on.append(i)
    return np.asarray(on, int)


def replay_windows(replay):
    """Breath windows of a replay for metrics: ``(onsets, stops, target)``.

    ``target`` is the replay's target, or, without one, a step target made from the PEEP and PIP
    labels (PIP unlabelled: the median pressure over each breath's second half of inspiration),
    high over inspiration. Only complete breaths are kept: those starting at an onset inside the
    record (or at sample 0 when the record starts in inspiration) whose inspiration ends before the
    next onset.
    """
    n = len(replay)
    insp = replay.inspiration()
    if replay.target is not None:
        target = np.asarray(replay.target, float)
    else:
        target = None
    sig = target if target is not None else np.asarray(replay.pressure, float)
    onsets = _onsets(replay, insp, sig)
    stops = np.append(onsets[1:], n)
    keep = []
    for a, b in zip(onsets, stops):
        seg = insp[a:b]
        # the onset may precede the phase's midpoint crossing by a ramp: inspiration starts within it
        # a record that starts mid-inspiration has no onset for its first breath (unless breaths are
        # labelled: a synthetic recording starts at an onset)
        starts_insp = seg.any() and (a > 0 or (bool(insp[0]) and replay.breath_id is not None))
        ends = bool(seg.any() and (~seg[np.argmax(seg):]).any())
        keep.append(bool(starts_insp and ends))
    keep = np.asarray(keep, bool)
    if target is None:
        peep = replay.peep()
        target = np.full(n, peep)
        for a, b in zip(onsets, stops):
            seg = np.flatnonzero(insp[a:b]) + a
            if len(seg) == 0:
                continue
            if replay.meta.PIP is not None:
                level = float(replay.meta.PIP)
            else:
                level = float(np.median(replay.pressure[seg[len(seg) // 2:]]))
            target[a:b] = np.where(insp[a:b], level, peep)
    return onsets[keep], stops[keep], target


def replay_metrics(replay) -> MetricsBatch:
    """Metrics of every complete breath of a :class:`~ventctl.replay.Replay` (see
    :func:`replay_windows`); ``onset`` holds each breath's onset sample index in the replay.

    PEEP and PIP per breath are the target's expiratory and inspiratory levels. The inspiratory
    phase is the replay's (``u_out == 0``, else target above its midpoint) widened back to the onset,
    so a ramped target's first samples count as inspiration.
    """
    onsets, stops, target = replay_windows(replay)
    if len(onsets) == 0:
        from ventctl.errors import VentctlError

        raise VentctlError(f"{replay.path or 'replay'}: no complete breath found (need an inspiration onset "
                           f"and the end of that inspiration inside the record)")
    lengths = stops - onsets
    m = int(lengths.max())
    steps = np.arange(m)
    valid = steps[None, :] < lengths[:, None]
    idx = onsets[:, None] + np.minimum(steps[None, :], lengths[:, None] - 1)
    insp_r = replay.inspiration()[idx] & valid
    # inspiration = from the onset to the last inspiratory sample of the window's first inspiration
    end = np.argmax(~insp_r & (steps[None, :] > np.argmax(insp_r, axis=1)[:, None]), axis=1)
    insp = valid & (steps[None, :] < end[:, None])
    tg = target[idx]
    peep = np.array([np.min(tg[i][valid[i] & ~insp[i]]) if (valid[i] & ~insp[i]).any() else np.min(tg[i]) for i in range(len(onsets))])
    res = breath_metrics(replay.pressure[idx], tg, insp, replay.dt, valid=valid, peep=peep)
    return MetricsBatch(values=res.values, onset=onsets)


# ----------------------------------------------------------------------------- model vs measurement
def prediction_errors(replay, prediction: np.ndarray) -> dict:
    """How far a predicted pressure (cmH2O, one value per sample) is from the replay's measured one:
    ``residual`` (measured - predicted), ``mae``, ``rmse``, ``mae_inspiration`` (NaN without
    inspiration), ``breath_mae`` (per breath), all cmH2O -- the open-loop test's figures."""
    res = replay.pressure - np.asarray(prediction, dtype=float)
    err = np.abs(res)
    insp = replay.inspiration()
    bidx = replay.breath_index()
    return dict(residual=res, mae=float(err.mean()), rmse=float(np.sqrt(np.mean(res * res))),
                mae_inspiration=float(err[insp].mean()) if insp.any() else float("nan"),
                breath_mae=np.bincount(bidx, weights=err) / np.maximum(np.bincount(bidx), 1))

