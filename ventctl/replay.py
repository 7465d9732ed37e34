"""The :class:`Replay`: one recording (real or synthetic) of a ventilator driving a lung.

A replay holds uniformly sampled signals in ventctl's units and the metadata that labels them.
Readers for every file format (:mod:`ventctl.io`) produce one; models, fits and metrics consume it.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

#: signal columns a replay may carry besides ``time`` and ``pressure``, with their units
OPTIONAL_SIGNALS = {
    "flow": "L/s",
    "volume": "L",
    "target": "cmH2O",
    "u_in": "%",
    "u_out": "0/1",
}


@dataclass(frozen=True)
class ReplayMeta:
    """Labels of a recording.

    Attributes
    ----------
    R : float or None
        Labelled airway resistance, cmH2O/(L/s) (e.g. the QuickLung setting).
    C : float or None
        Labelled compliance, mL/cmH2O.
    PEEP : float or None
        Positive end-expiratory pressure target, cmH2O.
    PIP : float or None
        Peak inspiratory pressure target, cmH2O.
    dt : float
        Sample period, s.
    source : str
        Free text: where the recording comes from.
    extra : dict
        Any other metadata keys found in the file, kept verbatim (strings).
    """

    dt: float
    R: float | None = None
    C: float | None = None
    PEEP: float | None = None
    PIP: float | None = None
    source: str = ""
    extra: dict = field(default_factory=dict)


#: metadata key of how a recording's flow behaves between its samples, and its values: ``"linear"``
#: (instantaneous samples of a continuous flow, joined linearly: what a flow sensor records, the
#: default) or ``"held"`` (constant over each sample period: the zero-order hold of ventctl's own
#: simulators, which :mod:`ventctl.synth` writes as ``# flow_sampling: held``)
FLOW_SAMPLING_KEY = "flow_sampling"
FLOW_SAMPLINGS = ("linear", "held")
#: an exhalation onset (:meth:`Replay.exhale_onsets`) is one interval that carries at least this share
#: of the flow's swing out of the lung, over ``ONSET_SPAN`` samples on either side
ONSET_SHARE = 0.5
ONSET_SPAN = 3
#: the valve lag (:meth:`Replay.valve_lag`) is read from inspiratory samples this long after the breath's
#: start (the exhalation valve's closing transient left behind), s, with the command above this, %
VALVE_LAG_SKIP_S = 0.06
VALVE_LAG_MIN_COMMAND = 10.0
#: and only when the first-order regression explains at least this share of the flow's variance there
#: and pins its pole: standard error below this share of its distance to 0 and to 1 (a command held
#: over the breath, as in volume control, leaves the pole to the noise)
VALVE_LAG_MIN_R2 = 0.9
VALVE_LAG_MAX_SE_SHARE = 0.1
#: the exhale limb (:meth:`Replay.exhale_limb`): range of its time constant searched, s, and the share
#: of the expiratory flow's sample-to-sample change its model must explain
EXHALE_LIMB_TAU_RANGE_S = (1e-3, 1.0)
EXHALE_LIMB_MIN_R2 = 0.9
#: and the largest relative standard error of its time constant (from the residual's curvature in
#: ``log tau``): a lag short against the sample period leaves it to the noise
EXHALE_LIMB_MAX_TAU_SE = 0.05
#: and the pressure must carry the flow: the conductance times the pressure's spread at least this share
#: of the flow's spread (a flow that decays on its own, the lung emptying, is not the limb's law)
EXHALE_LIMB_MIN_PRESSURE_SHARE = 0.5


@dataclass(frozen=True)
class ExhaleLimb:
    """The measured flow's first-order response to the airway pressure while the exhalation valve is
    open (:meth:`Replay.exhale_limb`): ``tau dQ/dt = offset - conductance P - Q``.

    Attributes
    ----------
    tau : float
        Time constant of the exhalation valve and limb, s.
    conductance : float
        Outflow per unit of airway pressure at steady state, (L/s)/cmH2O (1 / the limb's resistance).
    offset : float
        Steady-state flow at zero pressure, L/s (the PEEP valve's setting times the conductance, and any
        bias flow).
    r2 : float
        Share of the expiratory flow's sample-to-sample change the model explains.
    """

    tau: float
    conductance: float
    offset: float
    r2: float

    def slope(self, pressure, flow) -> np.ndarray:
        """dQ/dt, L/s², at airway pressures ``pressure`` (cmH2O) and flows ``flow`` (L/s)."""
        return (self.offset - self.conductance * np.asarray(pressure) - np.asarray(flow)) / self.tau


@dataclass(frozen=True)
class Breath:
    """One breath of a replay: indices ``start:stop`` into the replay's arrays."""

    index: int
    start: int
    stop: int

    @property
    def slice(self) -> slice:
        return slice(self.start, self.stop)

    def __len__(self) -> int:
        return self.stop - self.start


@dataclass(frozen=True, eq=False)
class Replay:
    """A uniformly sampled recording of airway pressure and whatever else was measured.

    Attributes
    ----------
    time : ndarray
        Sample times, s (strictly increasing, uniform step ``meta.dt``).
    pressure : ndarray
        Airway pressure, cmH2O.
    flow : ndarray or None
        Net flow into the patient measured at the ventilator, L/s.
    volume : ndarray or None
        Volume delivered, L (offset arbitrary: sensors drift).
    target : ndarray or None
        Target (set-point) pressure, cmH2O.
    u_in : ndarray or None
        Inspiratory valve command, % (0-100).
    u_out : ndarray or None
        Expiratory valve state, 0 closed / 1 open.
    breath_id : ndarray or None
        Integer breath label per sample; when absent, breaths are segmented from ``u_out`` or
        ``target`` (see :meth:`breaths`).
    extra_columns : dict
        Other columns found in the file (name -> ndarray), kept and otherwise ignored.
    meta : ReplayMeta
        Labels (R, C, PEEP, dt, source, ...).
    path : str
        File the replay was read from ("" when made in memory).
    format : str
        Name of the file format it came from.
    """

    time: np.ndarray
    pressure: np.ndarray
    meta: ReplayMeta
    flow: np.ndarray | None = None
    volume: np.ndarray | None = None
    target: np.ndarray | None = None
    u_in: np.ndarray | None = None
    u_out: np.ndarray | None = None
    breath_id: np.ndarray | None = None
    extra_columns: dict = field(default_factory=dict)
    path: str = ""
    format: str = "memory"

    # ------------------------------------------------------------------ basics
    def __len__(self) -> int:
        return len(self.time)

    @property
    def dt(self) -> float:
        """Sample period, s."""
        return self.meta.dt

    @property
    def duration(self) -> float:
        """Length of the recording, s."""
        return float(len(self.time) * self.dt)

    @property
    def mode(self) -> str:
        """``"flow"`` when flow or volume is measured (the lung can be identified directly),
        ``"command"`` when only the valve command is (the valve model is part of the model)."""
        return "flow" if (self.flow is not None or self.volume is not None) else "command"

    def columns(self) -> list[str]:
        """Names of the signals present."""
        cols = ["time", "pressure"]
        cols += [c for c in ("flow", "volume", "target", "u_in", "u_out", "breath_id") if getattr(self, c) is not None]
        return cols

    def with_(self, **changes) -> "Replay":
        """A copy with some fields replaced (``meta`` fields may be given as ``meta=...``)."""
        return replace(self, **changes)

    @property
    def flow_sampling(self) -> str:
        """How the flow behaves between samples (``meta.extra["flow_sampling"]``): ``"linear"`` (the
        default: a sensor's instantaneous samples) or ``"held"`` (a zero-order hold, ventctl's own
        synthetic data). The fit and the flow-driven simulators integrate the flow accordingly
        (:func:`ventctl.physics.lung.flow_slope`).

        Raises
        ------
        ValueError
            When the metadata names another convention.
        """
        v = self.meta.extra.get(FLOW_SAMPLING_KEY, FLOW_SAMPLINGS[0])
        if v not in FLOW_SAMPLINGS:
            raise ValueError(f"metadata {FLOW_SAMPLING_KEY} is {v!r}: expected one of {', '.join(FLOW_SAMPLINGS)}")
        return v

    # ------------------------------------------------------------ derived signals
    def flow_or_derived(self) -> np.ndarray:
        """Flow, L/s: measured, else the central difference of volume.

        Raises
        ------
        ValueError
            When the replay has neither flow nor volume.
        """
        if self.flow is not None:
            return self.flow
        if self.volume is not None:
            return np.gradient(self.volume, self.dt)
        raise ValueError("replay has neither flow nor volume")

    def inspiration(self) -> np.ndarray:
        """Boolean mask of the inspiratory phase.

        From ``u_out == 0`` when ``u_out`` exists, else from the target above the midpoint between its
        lowest and highest values, else from breath onsets to the pressure peak (last resort).
        """
        if self.u_out is not None:
            return self.u_out < 0.5
        if self.target is not None:
            lo, hi = np.min(self.target), np.max(self.target)
            if hi - lo > 1e-9:
                return self.target > 0.5 * (lo + hi)
        return self.pressure > 0.5 * (np.min(self.pressure) + np.max(self.pressure))

    def exhale_onsets(self) -> np.ndarray:
        """Index ``k`` of the sample interval ``[t_k, t_k+1]`` in which an exhalation's flow swings out
        of the lung within one sample period.

        The exhalation valve opens between two samples; when the flow swings from its inspiratory to
        its expiratory value within a fraction of the period, the linear join misses part of that
        interval's volume (:meth:`flow_join`). Of the interval that starts at the first expiratory
        sample (:meth:`inspiration` switching off) and its two neighbours, the one where the flow falls
        most, kept when that one interval carries at least ``ONSET_SHARE`` of the whole swing (from the
        highest of the ``ONSET_SPAN`` samples up to its start to the lowest of the ``ONSET_SPAN`` after
        it): a swing spread over several samples is what the samples themselves show. Empty without
        flow or volume.
        """
        if self.mode != "flow" or len(self) < 3:
            return np.zeros(0, dtype=int)
        exp = ~self.inspiration()
        first = np.flatnonzero(exp[1:] & ~exp[:-1]) + 1
        if not len(first):
            return first
        q = self.flow_or_derived()
        dq = np.diff(q)
        n = len(dq)
        cand = np.clip(first[:, None] + np.arange(-1, 2), 0, n - 1)
        k = cand[np.arange(len(first)), np.argmin(dq[cand], axis=1)]
        before = q[np.clip(k[:, None] + np.arange(1 - ONSET_SPAN, 1), 0, n)].max(axis=1)
        after = q[np.clip(k[:, None] + np.arange(1, ONSET_SPAN + 1), 0, n)].min(axis=1)
        swing = before - after
        return k[(swing > 0) & (-dq[k] >= ONSET_SHARE * swing)]

    def valve_lag(self) -> float | None:
        """Time constant (s) of the measured flow's first-order response to the valve command within
        each sample period, from the recording itself: the regression ``Q_k+1 = a Q_k + b u_k + c`` over
        inspiratory samples (from ``VALVE_LAG_SKIP_S`` after the breath's start, command above
        ``VALVE_LAG_MIN_COMMAND`` %), ``-dt / ln a``. The slope of such a flow at a sample is not its
        backward difference (:func:`ventctl.physics.lung.flow_derivative` takes the lag).

        None without a command or a measured flow, for a held flow (ventctl's own synthetic data), or
        when the regression does not hold or does not pin the lag (``a`` outside (0, 1), less than
        ``VALVE_LAG_MIN_R2`` of the flow's variance explained, or a standard error of ``a`` above
        ``VALVE_LAG_MAX_SE_SHARE`` of its distance to 0 or 1).
        """
        if self.u_in is None or self.flow is None or self.flow_sampling != "linear" or len(self) < 10:
            return None
        q, u = self.flow, self.u_in
        age = (np.arange(len(q)) - self.breath_starts()[self.breath_index()]) * self.dt
        ins = self.inspiration()
        k = np.flatnonzero(ins[:-1] & ins[1:] & (age[:-1] >= VALVE_LAG_SKIP_S) & (u[:-1] > VALVE_LAG_MIN_COMMAND))
        if len(k) < 10:
            return None
        X = np.column_stack([q[k], u[k], np.ones(len(k))])
        coef, *_ = np.linalg.lstsq(X, q[k + 1], rcond=None)
        res = q[k + 1] - X @ coef
        a = float(coef[0])
        if not 0.0 < a < 1.0 or res @ res > (1.0 - VALVE_LAG_MIN_R2) * np.sum((q[k + 1] - q[k + 1].mean()) ** 2):
            return None
        se = np.sqrt(res @ res / (len(k) - 3) * np.linalg.pinv(X.T @ X)[0, 0])
        if se > VALVE_LAG_MAX_SE_SHARE * min(a, 1.0 - a):
            return None
        return -self.dt / np.log(a)

    def exhale_limb(self) -> ExhaleLimb | None:
        """The measured flow's first-order response to the airway pressure while the exhalation valve
        is open, from the recording itself (:class:`ExhaleLimb`).

        With the valve open, the flow out of the lung follows its pressure through the exhale limb with
        the valve's lag, ``tau dQ/dt = offset - conductance P - Q``: right after the exhalation onset the
        flow turns within a sample period, so its slope at a sample is not its backward difference
        (:func:`ventctl.physics.lung.flow_rate`). Estimated over expiratory intervals from the second
        sample after each expiration's first one on, the pressure joined linearly between samples: for
        each ``tau`` the step response is exact and the rest is linear least squares; ``tau`` minimises
        the residual (:func:`scipy.optimize.minimize_scalar` over ``EXHALE_LIMB_TAU_RANGE_S``).

        None without a measured flow, for a held flow (ventctl's own synthetic data), with fewer than 10
        such intervals, or when the model does not hold or does not pin its lag: ``tau`` at an end of its
        range, a conductance that is not positive or whose pressure term carries less than
        ``EXHALE_LIMB_MIN_PRESSURE_SHARE`` of the flow's spread, less than ``EXHALE_LIMB_MIN_R2`` of the
        flow's change explained, or a relative standard error of ``tau`` above ``EXHALE_LIMB_MAX_TAU_SE``
        (a lag short against the sample period: the expiratory samples then show the lung, not the
        valve).
        """
        if self.flow is None or self.flow_sampling != "linear" or len(self) < 10:
            return None
        q, p = self.flow, self.pressure
        exp = ~self.inspiration()
        i = np.arange(len(q))
        first = np.zeros(len(q), dtype=bool)
        first[1:] = exp[1:] & ~exp[:-1]
        last = np.maximum.accumulate(np.where(first, i, -1))     # the latest expiration's first sample
        k = np.flatnonzero(exp[:-1] & exp[1:] & (last[:-1] >= 0) & (i[:-1] - last[:-1] >= 2))
        if len(k) < 10:
            return None
        dq = q[k + 1] - q[k]
        lo, hi = np.log(EXHALE_LIMB_TAU_RANGE_S)

        def solve(log_tau):
            x = self.dt / np.exp(log_tau)
            phi = np.exp(-x)
            g1 = 1.0 - (1.0 - phi) / x          # weight of the interval's end pressure (linear join)
            g0 = (1.0 - phi) - g1
            X = np.column_stack([-(g0 * p[k] + g1 * p[k + 1]), np.full(len(k), 1.0 - phi)])
            y = q[k + 1] - phi * q[k]
            coef, *_ = np.linalg.lstsq(X, y, rcond=None)
            res = y - X @ coef
            return float(res @ res), coef

        import scipy.optimize   # here, not at import: the CLI starts without scipy
        opt = scipy.optimize.minimize_scalar(lambda lt: solve(lt)[0], bounds=(lo, hi), method="bounded",
                                             options={"xatol": 1e-4})
        sse, (g, c) = solve(opt.x)
        r2 = 1.0 - sse / float(np.sum((dq - dq.mean()) ** 2))
        edge = 1e-3 * (hi - lo)
        if (not (lo + edge < opt.x < hi - edge) or g <= 0 or r2 < EXHALE_LIMB_MIN_R2
                or g * np.std(p[k]) < EXHALE_LIMB_MIN_PRESSURE_SHARE * np.std(q[k])):
            return None
        h = 0.05                                # step in log tau of the curvature's central difference
        curv = (solve(opt.x + h)[0] - 2.0 * sse + solve(opt.x - h)[0]) / h ** 2
        if not curv > 0 or 2.0 * sse / (len(k) - 3) / curv > EXHALE_LIMB_MAX_TAU_SE ** 2:
            return None
        return ExhaleLimb(tau=float(np.exp(opt.x)), conductance=float(g), offset=float(c), r2=float(r2))

    def flow_join(self, onset_weight: float | None = None) -> np.ndarray:
        """Per sample interval, the weight of its end sample in the flow's mean over it (the interval
        ``[t_k, t_k+1]`` carries ``(1 - w_k) Q_k + w_k Q_k+1``; the last sample has no interval, 0).

        :attr:`flow_sampling` ``"linear"``: 0.5 (the samples joined linearly), except on the exhalation
        onsets (:meth:`exhale_onsets`), which take ``onset_weight`` when it is given (0 to 1: the
        fraction of the interval the flow spends at its expiratory value; the fit estimates it,
        :attr:`ventctl.identify.fit.FitResult.onset_weight`). ``"held"``: 0 (each sample held over its
        period, ``onset_weight`` ignored).
        """
        w = np.full(len(self), 0.5 if self.flow_sampling == "linear" else 0.0)
        if onset_weight is not None and self.flow_sampling == "linear":
            w[self.exhale_onsets()] = onset_weight
        w[-1:] = 0.0
        return w

    def flow_shape(self, onset_weight: float) -> np.ndarray:
        """Per sample, the rate of the first-order curve the flow follows over the interval that ends
        there (:func:`ventctl.sim.delay.progress`; 0: the straight line): what a sensor delay reads
        between the samples (:func:`ventctl.sim.delay.shift_delay`).

        Behind a valve that answers a command held over the period with a first-order lag
        (:meth:`valve_lag`, time constant ``tau``), the inspiratory flow, and the pressure it drives
        through the airway, follow ``1 - e^(-t/tau)`` within each period: rate ``dt / tau``. Over an
        exhalation onset the flow swings out as the exhalation valve opens: the curve whose mean over
        the interval is the ``onset_weight`` ``w`` (:meth:`flow_join`,
        :func:`ventctl.sim.delay.curve_rate`). Elsewhere,
        and for a held flow, 0. The fit reads these curves where it estimates the onsets' join, and
        the straight line everywhere where it joins them linearly (``fit(..., onset=False)``).
        """
        # here, not at import: the independent reference simulator packages its output as a Replay and
        # imports nothing of ventctl.sim (tests/test_reference_sim.py)
        from ventctl.sim.delay import CURVE_MAX_RATE, curve_rate

        rates = np.zeros(len(self))
        if self.flow_sampling != "linear" or len(self) < 2:
            return rates
        lag = self.valve_lag()
        if lag is not None:
            ins = self.inspiration()
            rates[1:][ins[:-1] & ins[1:]] = min(self.dt / lag, CURVE_MAX_RATE)
        k = self.exhale_onsets()
        rates[k[k + 1 < len(self)] + 1] = curve_rate(onset_weight)
        return rates

    def peep(self) -> float:
        """PEEP, cmH2O: the label, else the lowest target, else the 5th percentile of pressure."""
        if self.meta.PEEP is not None:
            return float(self.meta.PEEP)
        if self.target is not None:
            return float(np.min(self.target))
        return float(np.percentile(self.pressure, 5))

    # --------------------------------------------------------------- breaths
    def breath_starts(self) -> np.ndarray:
        """Indices where breaths start.

        From changes of ``breath_id`` when present; else the inspiration onsets (the expiratory valve
        closing, ``u_out`` 1 -> 0, or the target rising above its midpoint). Samples before the first
        onset form breath 0 only when there are none before it (a recording that starts mid-breath
        keeps its partial first breath as breath 0).
        """
        n = len(self.time)
        if self.breath_id is not None:
            starts = np.flatnonzero(np.diff(self.breath_id) != 0) + 1
        else:
            insp = self.inspiration().astype(np.int8)
            starts = np.flatnonzero(np.diff(insp) == 1) + 1
        return np.concatenate([[0], starts[starts > 0]]).astype(int) if n else np.zeros(0, int)

    def breaths(self) -> list[Breath]:
        """The breaths, in order, as index ranges."""
        starts = self.breath_starts()
        stops = np.append(starts[1:], len(self.time))
        return [Breath(i, int(a), int(b)) for i, (a, b) in enumerate(zip(starts, stops))]

    def breath_index(self) -> np.ndarray:
        """Integer breath number (0, 1, ...) of every sample."""
        idx = np.zeros(len(self.time), dtype=int)
        starts = self.breath_starts()
        idx[starts[1:]] = 1
        return np.cumsum(idx)

    def complete_breaths(self) -> list[Breath]:
        """Breaths known to be whole.

        With an explicit ``breath_id`` every breath counts. When breaths are segmented from phases, the
        samples before the first inspiration onset and the last breath (which the recording may cut)
        are dropped.
        """
        b = self.breaths()
        return b if self.breath_id is not None else b[1:-1]
