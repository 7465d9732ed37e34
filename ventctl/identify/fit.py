"""Fitting any lung model (base + effects) to a replay, flow-driven or command-driven.

Two stages:

1. **Linear least squares** wherever the model is linear in its parameters: the regressors of the
   base (``P = R Q + V/C + P0`` of the single compartment, which also starts the other bases) and of
   every component that has a regression form (:meth:`Component.regressors`, e.g. ``K2 Q|Q|``) in one
   bounded solve (:func:`linear_fit`); each component turns the coefficients back into its parameters
   (:meth:`Component.from_regression`). Volume is the integral of measured flow from the start of each
   breath, and every breath gets its own pressure offset (real flow sensors drift and integrated flow
   wanders); the offsets are eliminated by demeaning each breath, so the solve stays a few columns wide
   whatever the number of breaths. A component that delays the measured pressure asks for a scan of
   whole-sample delays with stage 1 (``delay_scan_max_s``).
2. **Nonlinear least squares** (``scipy.optimize.least_squares``, trust-region reflective, within the
   parameters' physical bounds) on the simulation error unless every component's regression is exact
   (``exact_regression``) and the fit is flow-driven, started from stage 1 and each component's
   :meth:`Component.guess`. The simulation is the model's own CasADi RK4 over the breath batch, its
   sub-steps chosen from the current parameters at every evaluation (:func:`substeps`); the step's
   forward sensitivities give the exact Jacobian, and the step runs compiled
   (:mod:`ventctl.identify.nonlinear`). A flow-driven structure that is affine in its state and flow
   takes the exact path instead (its zero-order-hold discretisation: no sub-steps).

The fit names no effect: it loops over the model's components (:mod:`ventctl.physics.effects`).

Flow-driven: the measured flow drives the model; each breath starts at rest at P0 and keeps its own
offset (``criterion="offsets"``, the default). Command-driven: the recorded valve command drives the valve (default
:class:`~ventctl.physics.valve.TanhValve`) and the exhalation limb (``r_exhale``); each breath starts at
rest at PEEP (where the open exhalation limb drives the lung; a breath that starts before the lung has
emptied is a model error the residual shows); stage 1 runs on the flow estimated from the valve.

``criterion="thesis"`` (the thesis's open-loop test, Nadeem 2021, Table 3): every breath starts in the
model's physical state at its first measured sample (:meth:`LungModel.state_at_output` of the first
pressure and flow, as :func:`ventctl.sim.openloop.simulate_flow_driven` starts it), with no offsets,
so the free run from the first sample is what the nonlinear stage minimises (it always runs). The
criterion is an MAE, so that stage uses a robust loss (``THESIS_LOSS``: soft L1, quadratic below
``THESIS_F_SCALE`` times stage 1's MAE and linear above it). Whatever the criterion, every result
reports that free run's MAE (``mae_thesis``).

Standard errors come from ``(J'J)^-1`` with the residual variance (white-noise assumption: optimistic
when residuals are correlated). A parameter whose relative standard error exceeds
``POOR_EXCITATION_RSE`` (or that sits on a bound) is reported in ``warnings``; base parameters the data
cannot determine at all raise :class:`FitError`.
"""

from __future__ import annotations

import contextlib
import functools
import os
from dataclasses import asdict, dataclass, field

import numpy as np

from ventctl.errors import FitError, ModelError
from ventctl.identify.linear import linear_fit
from ventctl.identify.nonlinear import has_exact_path, simulate, simulate_with_jacobian
from ventctl.lazy import lazy_module
from ventctl.metrics import prediction_errors
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, flow_derivative, flow_slope, flow_rate
from ventctl.physics.valve import TanhValve, flow_sequence
from ventctl.replay import Replay
from ventctl.sim.delay import curve_rate, delay_weights, shift_delay
from ventctl.sim.openloop import (R_EXHALE_DEFAULT, batch_breaths, exhalation_convention, flow_before_start,
                                  simulate_command_driven, simulate_flow_driven)

scipy_optimize = lazy_module("scipy.optimize")
scipy_linalg = lazy_module("scipy.linalg")
threadpoolctl = lazy_module("threadpoolctl")
numpy_config, scipy_config = lazy_module("numpy.__config__"), lazy_module("scipy.__config__")

#: fewest breaths a fit accepts
MIN_BREATHS = 2
#: a parameter whose standard error exceeds this fraction of its value is flagged as poorly excited
POOR_EXCITATION_RSE = 0.5
#: iterations (function evaluations) of the nonlinear stage
MAX_NFEV = 30
#: evaluations (residual, Jacobian) a fit keeps, by parameter vector
EVALUATIONS_KEPT = 8
#: nonlinear stage stops when the cost changes by less than this fraction
FTOL = 1e-5
#: nonlinear stage stops when the step changes the parameters by less than this fraction (a fit ends in
#: a run of rejected trial steps, the trust region shrinking 4x each, every one a whole simulation: a
#: tighter tolerance buys more of them; 1e-6 leaves the reference suite's diagnoses as 1e-8 did, with
#: candidate MAEs within 1e-4, while 1e-5 stopped a fit that was still moving)
XTOL = 1e-6
#: most RK4 sub-steps per sample: sub-steps follow the current parameters at every evaluation; a start
#: stiffer than this is refused (not crawled through), and a trial step beyond it is integrated with it
MAX_SUBSTEPS = 256
#: ridge of each breath's start estimate (offset and initial state, columns of unit norm): a state whose
#: response is the offset's adds nothing instead of a singular system
START_RIDGE = 1e-8
#: the exhalation onsets' join (:attr:`FitResult.onset_weight`): its stage-1 column, its bounds (the
#: flow's mean over the onset interval lies between its two samples) and the step of its derivative
ONSET = "onset_weight"
ONSET_BOUNDS = (0.0, 1.0)
ONSET_STEP = 1e-3
#: a fractional sensor delay's start: the whole-sample scan's delay plus these fractions of a sample,
#: the one with the lowest residual (:func:`_nonlinear`)
DELAY_START_FRACTIONS = (0.0, -0.5, -0.25, 0.25, 0.5)
#: a start direction counts as a parameter (in the BIC) when its singular value exceeds this share of
#: the largest of its breath
START_RANK_TOL = 1e-3
#: below this the pressure (cmH2O) or flow (L/s) range counts as no excitation at all
MIN_PRESSURE_RANGE, MIN_FLOW_RANGE = 1e-3, 1e-4
#: what a fit minimises: ``"offsets"`` (every breath from rest with its own pressure offset) or
#: ``"thesis"`` (every breath free-run from its first measured sample)
CRITERIA = ("offsets", "thesis")
#: loss of the nonlinear stage with ``criterion="thesis"`` (``scipy.optimize.least_squares``' loss)
THESIS_LOSS = "soft_l1"
#: the soft-L1 loss is quadratic below this fraction of stage 1's MAE (cmH2O) and linear above it
THESIS_F_SCALE = 0.2
#: BLAS threads while a fit runs: its matrices are a few states and parameters wide, and numpy's and
#: scipy's two OpenBLAS copies waking their threads for them cost milliseconds per call (scipy's expm,
#: 104 calls in the bench diagnosis, took 6 ms each instead of 0.02 ms)
FIT_BLAS_THREADS = 1


@dataclass(frozen=True)
class FitResult:
    """A fitted model and how well it explains the replay it was fitted to.

    Attributes
    ----------
    model : LungModel
        The fitted lung model.
    params : dict
        Parameters in user units (R cmH2O/(L/s), C mL/cmH2O, P0 cmH2O, K1, K2, E2, I, R2, C2, Ct, G, delay).
    stderr : dict
        Standard errors of the fitted ``params``, same units (nan for a parameter held fixed).
    mode : str
        ``"flow"`` (measured flow drives the model) or ``"command"`` (valve command drives it).
    prediction : ndarray
        Fitted pressure, cmH2O.
    residual : ndarray
        Measured minus fitted pressure, cmH2O.
    mae, rmse, mae_inspiration : float
        Errors over the whole record and over inspiration, cmH2O.
    breath_mae : ndarray
        MAE per breath, cmH2O.
    aic, bic : float
        Gaussian information criteria, ``n ln(RSS/n) + 2k`` and ``n ln(RSS/n) + k ln n``.
    n_params : int
        Parameters counted in the criteria (including per-breath offsets).
    condition : float
        Condition number of the column-scaled regressor matrix / Jacobian.
    warnings : list of str
        Parameters the data barely excite, bounds that are active, ...
    stage : str
        ``"linear"`` or ``"nonlinear"`` (which stage produced the result).
    nfev : int
        Simulations run by the nonlinear stage (0 for a linear fit).
    free : tuple of str
        Names of the fitted parameters.
    criterion : str
        What the fit minimised: ``"offsets"`` or ``"thesis"`` (see :func:`fit`).
    source : tuple
        ``(replay, valve, r_exhale)`` the model was fitted to (what :attr:`mae_thesis` simulates).
    onset_weight : float
        The measured flow's join over each exhalation onset, estimated with the model
        (:meth:`Replay.flow_join`: the fraction of the onset interval the flow spends at its expiratory
        value, 0 to 1; 0.5 is the linear join of every other interval). The exhalation valve opens
        between two samples and the flow swings within a fraction of the period, which the samples do
        not show (``docs/models.md``). NaN when not estimated (command-driven, a held flow, no onset);
        counted in ``n_params``.
    """

    model: object
    params: dict
    stderr: dict
    mode: str
    prediction: np.ndarray
    residual: np.ndarray
    mae: float
    rmse: float
    mae_inspiration: float
    breath_mae: np.ndarray
    aic: float
    bic: float
    n_params: int
    condition: float
    warnings: list = field(default_factory=list)
    stage: str = "linear"
    nfev: int = 0
    free: tuple = ()
    criterion: str = "offsets"
    source: tuple | None = field(default=None, repr=False, compare=False)
    onset_weight: float = float("nan")

    @functools.cached_property
    def mae_thesis(self) -> float:
        """MAE (cmH2O) of the fitted model's free run from each breath's first measured sample (the
        thesis's open-loop test, :func:`thesis_mae`), whatever the criterion; simulated on first use. NaN
        when the model has no state that reads a breath's first pressure (:meth:`LungModel.state_at_output`
        raises :class:`ModelError`)."""
        if self.source is None:
            return float("nan")
        replay, valve, r_exhale = self.source
        try:
            return thesis_mae(self.model, replay, self.mode, valve, r_exhale,
                              None if np.isnan(self.onset_weight) else self.onset_weight)
        except ModelError:
            return float("nan")

    @functools.cached_property
    def valve_dynamics(self) -> dict:
        """The recording's valve dynamics as the fit reads them from its measured flow (docs/models.md):
        ``valve_lag_s`` (s, :meth:`Replay.valve_lag`: the flow's slope in inspiration, the curve a sensor
        delay reads there) and ``exhale_limb`` (:meth:`Replay.exhale_limb` as a dict: ``tau`` s,
        ``conductance`` (L/s)/cmH2O, ``offset`` L/s, ``r2``; the flow's slope in expiration); each None
        where the recording does not pin it down, and both for a command-driven fit."""
        if self.source is None or self.mode != "flow":
            return {"valve_lag_s": None, "exhale_limb": None}
        replay = self.source[0]
        limb = replay.exhale_limb()
        return {"valve_lag_s": replay.valve_lag(), "exhale_limb": None if limb is None else asdict(limb)}

    def to_dict(self) -> dict:
        """The CLI's JSON form: model, mode, params, mae, rmse, mae_inspiration, mae_thesis, criterion (+
        stderr, warnings, onset_weight, valve_lag_s, exhale_limb)."""
        return {"model": self.model.name, "mode": self.mode, "params": {k: float(v) for k, v in self.params.items()},
                "mae": self.mae, "rmse": self.rmse, "mae_inspiration": self.mae_inspiration,
                "mae_thesis": _finite(self.mae_thesis), "criterion": self.criterion,
                "stderr": {k: _finite(v) for k, v in self.stderr.items()}, "aic": self.aic, "bic": self.bic,
                "onset_weight": _finite(self.onset_weight), **self.valve_dynamics, "warnings": list(self.warnings)}


def _finite(x):
    x = float(x)
    return x if np.isfinite(x) else None


# ================================================================================ signals
def breath_volume(replay: Replay, flow: np.ndarray | None = None) -> np.ndarray:
    """Volume (L) delivered since the start of each breath, reset at every breath start.

    The replay's :attr:`~ventctl.replay.Replay.flow_sampling`, as the simulators integrate it: a
    sensor's samples joined linearly, ``V[t] = dt * sum((Q[k] + Q[k+1])/2 for k < t)`` (trapezoid), or
    held over each period, ``V[t] = dt * sum(Q[k] for k < t)`` (``control.c2d(..., method="zoh")``).
    """
    q = replay.flow_or_derived() if flow is None else flow
    return _breath_integral(replay, q)


def _breath_integral(replay: Replay, x: np.ndarray, breaths: tuple | None = None) -> np.ndarray:
    """Integral (signal × s) of a sampled signal since the start of each breath, by the replay's
    :attr:`~ventctl.replay.Replay.flow_sampling` (trapezoid when linear, rectangle when held:
    :meth:`Replay.flow_join`). ``breaths``: the replay's ``(breath_starts(), breath_index())``, when
    already at hand."""
    w = replay.flow_join()
    inc = np.concatenate([[0.0], (x[:-1] + w[:-1] * np.diff(x)) * replay.dt])
    return _since_breath_start(np.cumsum(inc), breaths or (replay.breath_starts(), replay.breath_index()))


def _since_breath_start(v: np.ndarray, breaths: tuple) -> np.ndarray:
    """A cumulative sum ``v`` less its value at each breath's first sample (``breaths``: the replay's
    ``(breath_starts(), breath_index())``)."""
    starts, bidx = breaths
    return v - v[starts][bidx]


def _onset_volume(replay: Replay, q: np.ndarray, breaths: tuple) -> np.ndarray | None:
    """Volume (L) per unit of onset weight: from each exhalation onset ``k`` on (:meth:`Replay.exhale_onsets`),
    ``dt (Q_k+1 - Q_k)``, within each breath; what :attr:`FitResult.onset_weight` above 0.5 adds to the
    linear join's volume, per 1. None when the flow is held or the record has no onset."""
    k = replay.exhale_onsets()
    if replay.flow_sampling != "linear" or not len(k):
        return None
    inc = np.zeros(len(q))
    inc[k + 1] = (q[k + 1] - q[k]) * replay.dt
    return _since_breath_start(np.cumsum(inc), breaths)


def _within(x: np.ndarray, bidx: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """Subtract each breath's mean (along the first axis)."""
    if x.ndim == 1:
        return x - (np.bincount(bidx, weights=x) / counts)[bidx]
    return np.column_stack([_within(c, bidx, counts) for c in x.T])


def score(replay: Replay, prediction: np.ndarray, n_params: int) -> dict:
    """MAE, RMSE, inspiratory MAE, per-breath MAE, AIC, BIC of a prediction (cmH2O)."""
    e = prediction_errors(replay, prediction)
    n = len(e["residual"])
    ll = n * np.log(max(e["rmse"] ** 2, 1e-300))
    return dict(e, aic=float(ll + 2 * n_params), bic=float(ll + n_params * np.log(n)))


def thesis_mae(model: LungModel, replay: Replay, mode: str = "flow", valve=None,
               r_exhale: float = R_EXHALE_DEFAULT, onset_weight: float | None = None) -> float:
    """MAE (cmH2O) of the thesis's open-loop test: ``model`` free-run over every breath from its first
    measured sample (:func:`ventctl.sim.openloop.simulate_flow_driven`, with the exhalation onsets'
    join ``onset_weight``, or :func:`~ventctl.sim.openloop.simulate_command_driven` for
    ``mode="command"``)."""
    if mode == "flow":
        return float(simulate_flow_driven(model, replay, onset_weight=onset_weight).mae)
    return float(simulate_command_driven(model, replay, valve or TanhValve(), r_exhale).mae)


def as_model(model) -> LungModel:
    """A :class:`LungModel` from a model, a chain string or a base name."""
    if isinstance(model, LungModel):
        return model
    if isinstance(model, str):
        return LungModel.from_chain(model)
    raise ModelError(f"model must be a LungModel or a chain like 'single_compartment+leak', not {model!r}")


def _name(replay: Replay) -> str:
    return replay.path or replay.meta.source or "replay"


def _check_replay(replay: Replay, mode: str) -> None:
    what = _name(replay)
    if mode == "flow" and replay.mode != "flow":
        raise FitError(f"{what}: a flow-driven fit needs a flow or volume column (use mode='command' with u_in)")
    if mode == "command" and replay.u_in is None:
        raise FitError(f"{what}: a command-driven fit needs the valve command u_in")
    n_b = len(replay.breaths())
    if n_b < MIN_BREATHS:
        raise FitError(f"{what}: {n_b} breath(s) found; a fit needs at least {MIN_BREATHS}")
    if np.ptp(replay.pressure) < MIN_PRESSURE_RANGE:
        raise FitError(f"{what}: the pressure is constant: the recording has no excitation to fit")
    drive = replay.flow_or_derived() if mode == "flow" else replay.u_in
    if np.ptp(drive) < MIN_FLOW_RANGE:
        raise FitError(f"{what}: the {'flow' if mode == 'flow' else 'valve command'} is constant: "
                       f"the recording has no excitation to fit")


# ================================================================================ stage 1
def _components(model: LungModel) -> list:
    return [type(model.base)] + [type(e) for e in model.effects]


def _overrides(model: LungModel, port: str) -> bool:
    """True when a component of ``model`` contributes to ``port`` of the topology."""
    return any(getattr(c, port) is not getattr(fx.Component, port) for c in _components(model))


@dataclass
class _Linear:
    params: dict          # user units, for the regression base + the effects with a regression form
    stderr: dict
    offsets: np.ndarray   # per-breath pressure offset, cmH2O
    prediction: np.ndarray
    condition: float
    rss: float
    n_coef: int
    R: float              # coefficient of the flow column (R, or K1 with a Rohrer resistance), cmH2O/(L/s)
    onset_weight: float | None = None   # the exhalation onsets' join (FitResult.onset_weight), when estimated


class _Signals(dict):
    """The signals :meth:`Component.regressors` read (``Q``, ``V``, ``Qdot``, ``P``, ``intP``,
    ``integral``), each computed on first use; the flow's are shared by the shifts of a delay scan.
    ``onset``: the measured flow's volume per unit of onset weight (:func:`_onset_volume`), when the
    onsets' join is estimated (None for a flow estimated from the valve command, held like the command);
    ``measured``: ``Q`` is the replay's measured flow, whose ``Qdot`` is read with the recording's valve
    dynamics (:func:`ventctl.physics.lung.flow_rate`)."""

    def __init__(self, replay: Replay, q: np.ndarray, onset: bool = True, measured: bool = True):
        super().__init__(Q=q)
        self.replay, self.breaths = replay, (replay.breath_starts(), replay.breath_index())
        self.onset = _onset_volume(replay, q, self.breaths) if onset else None
        self.measured = measured
        self.shift(0)

    def integral(self, x):
        return _breath_integral(self.replay, x, self.breaths)

    def shift(self, k: int) -> "_Signals":
        """The pressure ``k`` samples later (a sensor delay), in place."""
        p = self.replay.pressure
        self["P"] = p[np.minimum(np.arange(len(p)) + k, len(p) - 1)] if k else p
        self.pop("intP", None)
        return self

    def __missing__(self, key):
        make = {"V": lambda: self.integral(self["Q"]),
                "Qdot": lambda: (flow_rate(self.replay) if self.measured
                                 else flow_derivative(self["Q"], self.replay.dt)),
                "intP": lambda: self.integral(self["P"]), "integral": lambda: self.integral}
        if key not in make:
            raise KeyError(key)
        self[key] = make[key]()
        return self[key]


def _linear_stage(replay: Replay, q: np.ndarray, model: LungModel, shift: int = 0,
                  sig: _Signals | None = None, onset: bool = True, measured: bool = True) -> _Linear:
    """Equation-error fit of the regression base (the single compartment) plus the components of
    ``model`` that have a regression form (:meth:`Component.regressors`), and, with ``onset`` (a
    measured flow), the exhalation onsets' join (a column ``E (w - 0.5)`` times :func:`_onset_volume`).

    ``shift`` (samples): fit the pressure ``shift`` samples later (a sensor delay); ``sig``: the
    signals of ``replay`` and ``q`` when already at hand (a delay scan)."""
    what = _name(replay)
    sig = (sig or _Signals(replay, q, onset, measured)).shift(shift)
    bidx = sig.breaths[1]
    counts = np.bincount(bidx).astype(float)
    p = sig["P"]
    replaced = {r for e in model.effects for r in e.replaces}
    reg_base = type(model.base).regression_base()
    cols: dict[str, np.ndarray] = {}
    bounds: dict[str, tuple] = {}
    used = []
    for c in [reg_base] + _components(model)[1:]:
        r = c.regressors(sig)
        if r is None:
            continue
        used.append(c)
        cb = c.coefficient_bounds()
        for n, col in r.items():
            if c is reg_base and n in replaced:
                continue
            cols[n], bounds[n] = col, cb.get(n, (-np.inf, np.inf))
    if sig.onset is not None:
        cols[ONSET], bounds[ONSET] = sig.onset, (-np.inf, np.inf)
    names = list(cols)
    X = np.column_stack([cols[n] for n in names])
    Xw, yw = _within(X, bidx, counts), _within(p, bidx, counts)
    lf = linear_fit(Xw, yw, names, lower=[bounds[n][0] for n in names], upper=[bounds[n][1] for n in names],
                    what=what)
    coef = dict(zip(names, lf.coef))
    dof = len(yw) - len(names)
    se = dict(zip(names, lf.stderr * np.sqrt(dof / max(dof - len(counts), 1))))
    fitted = X @ lf.coef
    offsets = np.bincount(bidx, weights=p - fitted) / counts
    out = {"P0": float(np.median(offsets))}
    err = {"P0": float(np.std(offsets) / np.sqrt(len(offsets)))}
    for c in used:
        o, e = c.from_regression(coef, se)
        out.update(o)
        err.update(e)
    res = yw - Xw @ lf.coef
    r_flow = float(sum(coef[n] for n in names if cols[n] is q))
    onset = 0.5 + coef[ONSET] / coef["E"] if ONSET in coef and coef.get("E", 0) > 0 else None
    return _Linear(out, err, offsets, fitted + offsets[bidx], lf.condition, float(res @ res), len(names), r_flow,
                   onset)


def _delay_scan(replay: Replay, q: np.ndarray, model: LungModel, max_s: float,
                onset: bool = True, measured: bool = True) -> tuple[float, _Linear]:
    """Whole-sample sensor delay (s, up to ``max_s``) that minimises stage 1's residual, and that fit."""
    best = None
    sig = _Signals(replay, q, onset, measured)
    for k in range(0, int(round(max_s / replay.dt)) + 1):
        lin = _linear_stage(replay, q, model, shift=k, sig=sig)
        if best is None or lin.rss < best[1].rss:
            best = (k * replay.dt, lin)
    return best


def fit_data(replay: Replay, flow: np.ndarray | None = None, shift_s: float = 0.0, R: float = np.nan,
             C: float = np.nan) -> fx.FitData:
    """What the components' :meth:`guess` and :meth:`plausibility` see of ``replay``."""
    v = breath_volume(replay, flow)
    return fx.FitData(dt=replay.dt, duration=replay.duration, volume_range=(float(v.min()), float(v.max())),
                      shift_s=shift_s, R=R, C=C)


# ================================================================================ stage 2
def _start_values(model: LungModel, lin: _Linear, data: fx.FitData) -> dict:
    """Start of the nonlinear stage (user units): stage 1 where it applies, then each component's
    :meth:`guess` in chain order."""
    p = dict(model.params)
    p.update({n: v for n, v in lin.params.items() if n in p})
    for c in _components(model):
        p.update({n: v for n, v in c.guess(p, data).items() if n in p})
    info = {q.name: q for q in model.parameters()}
    return {n: float(np.clip(v, info[n].lower, info[n].upper)) for n, v in p.items()}


def substeps(model: LungModel, dt: float, g: float = 0.0) -> int:
    """RK4 sub-steps for ``model`` at its current parameters (:meth:`LungModel.substeps`), rounded up to
    a power of two (few distinct CasADi graphs over a fit) and capped at ``MAX_SUBSTEPS``."""
    n = model.substeps(dt, g)
    return min(MAX_SUBSTEPS, 1 << int(np.ceil(np.log2(max(n, 1)))))


class _Problem:
    """Residuals and Jacobian of one output-error fit (cached per parameter vector)."""

    def __init__(self, model: LungModel, replay: Replay, mode: str, free: tuple, valve, r_exhale: float,
                 criterion: str = "offsets", onset: bool = True):
        self.model, self.replay, self.mode, self.free = model, replay, mode, free
        # per-breath offsets (demeaned residuals) only for the flow-driven offsets criterion
        self.offsets = mode == "flow" and criterion == "offsets"
        self.thesis = criterion == "thesis"
        self.info = {p.name: p for p in model.parameters()}
        self.idx, self.valid = batch_breaths(replay)
        self.meas = replay.pressure[self.idx]
        dt = replay.dt
        self.dt = dt
        nb, nt = self.idx.shape
        self.counts = self.valid.sum(axis=1).astype(float)
        eqs = model.equations
        if mode == "flow":
            q = replay.flow_or_derived()[self.idx]
            qd = flow_rate(replay)[self.idx] if eqs.improper else np.zeros_like(q)
            self.inputs = [q, qd, flow_slope(q, dt, replay.flow_sampling, axis=1)]
            if onset and replay.flow_sampling == "linear":
                # the exhalation onsets' join, estimated with the model (the last entry of theta)
                mask = np.zeros(len(replay), dtype=bool)
                mask[replay.exhale_onsets()] = True
                mask = mask[self.idx] & self.valid
                mask[:, :-1] &= self.valid[:, 1:]      # an interval within the breath
                mask[:, -1] = False
                if mask.any():
                    self.onset, self.slope = mask, flow_slope(q, dt, "linear", axis=1)
                    # the flow's curves between samples, which a sensor delay reads (the onsets' by theta)
                    self.rates = replay.flow_shape(0.5)[self.idx]
            self.sim_mode = "flow"
            self.g_sub = 0.0
            q_first = q[:, 0]
        else:
            peep = replay.peep()
            u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
            qv = flow_sequence(valve, replay.u_in, dt)[self.idx]
            uo = u_out[self.idx]
            qd = flow_derivative(qv, dt, axis=1) if eqs.improper else np.zeros_like(qv)
            self.inputs = [qv, uo / r_exhale, np.full_like(qv, peep), qd]
            conv = exhalation_convention(model, dt, r_exhale, peep)
            self.sim_mode = "command" if conv == "held" else "command_continuous"
            self.g_sub = 1.0 / r_exhale if conv != "held" else 0.0
            # each breath starts at rest at PEEP, the state the open exhalation limb drives the lung to
            self.p_start = np.full(nb, peep)
            q_first = qv[:, 0] - uo[:, 0] * (self.meas[:, 0] - peep) / r_exhale
        if self.thesis:
            # the thesis's open-loop test: each breath from its first measured sample (as the open-loop
            # simulators start it, ventctl.sim.openloop)
            self.p_start, self.q_start = self.meas[:, 0], q_first
            self.q_before = (flow_before_start(replay.flow_or_derived(), self.idx[:, 0], replay.flow_sampling)
                             if mode == "flow" else None)
        n0 = model.substeps(dt, self.g_sub)
        if n0 > MAX_SUBSTEPS:
            raise FitError(f"{_name(replay)}: {model.name} is too stiff to fit at dt = {dt:g} s "
                           f"({n0} RK4 sub-steps per sample, at most {MAX_SUBSTEPS})")
        # the parameter of the component that delays the measured pressure (shifted, not simulated)
        self.delay = next((n for c in _components(model) if c.output_delay is not fx.Component.output_delay
                           for n in c.param_names), None)
        self.exact = has_exact_path(model, self.sim_mode)
        names = list(model.params)
        # the parameters that move the breaths' start: any, for a start at a measured pressure or sample;
        # only P0 for a start at rest at P0 (the flow-driven offsets criterion: at its own P0 every
        # model rests with no volume and no branch state, tests/test_physics_lung.py)
        self.start_moves = {"P0"} if self.offsets else set(free)
        self.cols = [names.index(n) for n in free if n != self.delay]
        self.scale = np.array([self.info[n].scale for n in free if n != self.delay])
        self._kept: dict = {}
        self._basis = None    # the start basis of the last evaluation (the offsets criterion)

    #: onset intervals of the batch (nb, nt) and the linear join's slope; None: no onset weight
    onset = slope = None
    #: the flow's curves between samples per sample (nb, nt, Replay.flow_shape), where the onsets' join
    #: is estimated; None: straight lines
    rates = None

    @property
    def n_theta(self) -> int:
        """Entries of theta: the free parameters, then the onset weight when estimated."""
        return len(self.free) + (self.onset is not None)

    def model_at(self, theta) -> LungModel:
        return self.model.with_params(**dict(zip(self.free, map(float, theta))))

    def _inputs(self, theta, dw: float = 0.0) -> list:
        """The simulation's inputs, the onset intervals' slope set by theta's onset weight (+ ``dw``)."""
        if self.onset is None:
            return self.inputs
        w = float(theta[len(self.free)]) + dw
        return self.inputs[:2] + [np.where(self.onset, 2.0 * w * self.slope, self.slope)]

    def _rates(self, theta, dw: float = 0.0):
        """The curves a sensor delay reads between samples (:meth:`Replay.flow_shape`), the onsets' set
        by theta's onset weight (+ ``dw``)."""
        if self.rates is None:
            return None
        r = self.rates.copy()
        r[:, 1:][self.onset[:, :-1]] = curve_rate(float(theta[len(self.free)]) + dw)
        return r

    def _x0(self, m: LungModel) -> np.ndarray:
        nb = self.idx.shape[0]
        if self.thesis:
            return np.asarray(m.state_at_output(self.p_start, self.q_start, self.q_before), dtype=float)
        if self.mode == "flow":
            return np.broadcast_to(m.state_at_pressure(m.P0), (nb, len(m.state_names))).copy()
        return np.asarray(m.state_at_pressure(self.p_start), dtype=float)

    def evaluate(self, theta, jac: bool = True):
        """``(y, residual, J)`` at ``theta`` (J None when ``jac`` is False). The last ``EVALUATIONS_KEPT``
        are kept: the least-squares solver asks for the Jacobian where it accepts a step, and the fit
        ends at its last accepted point, usually a few rejected trial steps back."""
        jac = jac or self.offsets      # the breath starts are estimated from the initial-state sensitivities
        key = tuple(np.asarray(theta, float))
        hit = self._kept.get(key)
        if hit is None or (jac and hit[0][2] is None):
            hit = self._kept[key] = (self._evaluate(theta, jac), self._basis)
            while len(self._kept) > EVALUATIONS_KEPT:
                self._kept.pop(next(iter(self._kept)))
        out, self._basis = hit
        return out

    def _evaluate(self, theta, jac: bool):
        m = self.model_at(theta)
        x0 = self._x0(m)
        # from the current parameters, at every evaluation (the exact path has no sub-steps)
        n_sub = 1 if self.exact else substeps(m, self.dt, self.g_sub)
        inputs = self._inputs(theta)
        rates = self._rates(theta)
        if not jac:
            y = simulate(m, self.sim_mode, self.dt, n_sub, x0, inputs)
            y = _shift(y, m.delay, self.dt, rates)
            r = y - self.meas
            return y, r[self.valid], None
        y, jp, jx = simulate_with_jacobian(m, self.sim_mode, self.dt, n_sub, x0, inputs)
        J = jp[:, :, self.cols] * self.scale
        # initial states that depend on the parameters (rest at the measured start pressure): chain rule
        # (with offsets the start basis spans this term, but its ridge does not remove all of it)
        dx = []
        for n in (f for f in self.free if f != self.delay):
            if n not in self.start_moves:
                dx.append(np.zeros_like(x0))
                continue
            v = float(theta[self.free.index(n)])
            h = 1e-6 * max(abs(v), 1e-3)
            h = -h if v + h > self.info[n].upper else h
            dx.append((self._x0(m.with_params(**{n: v + h})) - x0) / h)
        if dx:
            J = J + jx @ np.stack(dx, axis=-1)
        if self.onset is not None:
            # the onset weight's column: a forward difference (exact where the model is linear in its
            # flow), of the delayed pressure (the weight also sets the onsets' curve the delay reads)
            h = ONSET_STEP if theta[len(self.free)] + ONSET_STEP <= ONSET_BOUNDS[1] else -ONSET_STEP
            yh = simulate(m, self.sim_mode, self.dt, n_sub, x0, self._inputs(theta, h))
            yh = _shift(yh, m.delay, self.dt, self._rates(theta, h))
        if self.delay in self.free:
            k = self.free.index(self.delay)
            y, J, jd = _delay(y, J, float(theta[k]), self.dt, rates)
            J = np.concatenate([J[..., :k], jd[..., None], J[..., k:]], axis=-1)
        else:
            y = _shift(y, m.delay, self.dt, rates)
            J = _shift(J, m.delay, self.dt, None if rates is None else rates[..., None])
        if self.onset is not None:
            J = np.concatenate([J, ((yh - y) / h)[..., None]], axis=-1)
        r = y - self.meas
        if self.offsets:
            basis = self._start_basis(_shift(jx, m.delay, self.dt, None if rates is None else rates[..., None]))
            r, J = self._project(r, basis), self._project(J, basis)
            self._basis = basis
        return y, r[self.valid], J[self.valid]

    def _start_basis(self, jx):
        """Per breath, the pressure shapes its start can add: a constant (the offset) and the response to
        each initial state (``dy/dx0``, (nb, nt, nx)), on the valid samples, columns scaled to unit norm."""
        A = np.concatenate([np.ones(jx.shape[:2] + (1,)), jx], axis=2) * self.valid[..., None]
        return A / np.maximum(np.linalg.norm(A, axis=1, keepdims=True), 1e-300)

    def _project(self, a, A):
        """``a`` (nb, nt[, m]) less, per breath, its least-squares fit on the start basis ``A``: the
        breath's offset and initial state are estimated, not assumed at rest (ridge ``START_RIDGE``: a
        state whose response is the offset's, as the single compartment's volume, adds nothing)."""
        a3 = (a[..., None] if a.ndim == 2 else a) * self.valid[..., None]
        At = A.transpose(0, 2, 1)          # batched matrix products (BLAS), not einsum's loops
        coef = np.linalg.solve(At @ A + START_RIDGE * np.eye(A.shape[2]), At @ a3)
        out = a3 - A @ coef
        return out[..., 0] if a.ndim == 2 else out

    def start_parameters(self) -> int:
        """Parameters the breath starts cost: per breath the rank of the start basis (1: the offset
        alone; one more per initial state whose response the samples tell from the offset's)."""
        s = np.linalg.svd(self._basis, compute_uv=False)
        return int((s > START_RANK_TOL * s[:, :1]).sum())

    def fun(self, theta):
        # the RK4 path evaluates the residual with its sensitivities: least_squares asks for the Jacobian
        # next wherever it accepts the step, and the rollout with sensitivities costs less than a second
        # rollout (the same pressure, bit for bit); the exact path's plain response is the cheaper one,
        # unless the breath starts are estimated (they need the initial-state sensitivities)
        return self.evaluate(theta, jac=not self.exact or self.offsets)[1]

    def jac(self, theta):
        return self.evaluate(theta)[2]


def _shift(a: np.ndarray, delay: float, dt: float, rates=None) -> np.ndarray:
    """Delay along axis 1 (the delay line, :func:`ventctl.sim.delay.shift_delay`), along the flow's
    curves between samples when ``rates`` (broadcastable to ``a``) are given."""
    return shift_delay(a, delay, dt, axis=1, rates=rates)


def _delay(y, J, delay, dt, rates=None):
    """Delayed ``y`` and ``J`` (along the curves of ``rates``, (nb, nt), when given) and the derivative
    of the delayed ``y`` with respect to the delay."""
    i0, i1, w, dw = delay_weights(delay, dt, np.zeros(y.shape) if rates is None else rates, axis=1)
    a, b = y[:, i0], y[:, i1]
    yd = w * a + (1.0 - w) * b
    Jd = w[..., None] * J[:, i0] + (1.0 - w[..., None]) * J[:, i1]
    return yd, Jd, dw * (a - b)


# ================================================================================ the fit
@functools.lru_cache(maxsize=1)
def _blas_controller():
    """threadpoolctl's controller of the BLAS libraries numpy and scipy loaded (None without it, or when
    both are OpenBLAS and ``OPENBLAS_NUM_THREADS`` is ``FIT_BLAS_THREADS``, as the CLI sets it before
    numpy loads: nothing to limit, and the controller's scan of the loaded libraries is 12 ms; set after
    numpy loaded, the variable has no effect and BLAS keeps its threads)."""
    scipy_linalg.expm                       # scipy's own OpenBLAS is loaded before the controller looks
    if os.environ.get("OPENBLAS_NUM_THREADS") == str(FIT_BLAS_THREADS) and all(
            "openblas" in str(m.CONFIG.get("Build Dependencies", {}).get("blas", {}).get("name", "")).lower()
            for m in (numpy_config, scipy_config)):
        return None
    try:
        return threadpoolctl.ThreadpoolController()
    except ImportError:
        return None


def _few_blas_threads(fn):
    """Run ``fn`` with BLAS limited to ``FIT_BLAS_THREADS`` threads (threadpoolctl; unlimited without it)."""
    @functools.wraps(fn)
    def wrapper(*args, **kwargs):
        ctl = _blas_controller()
        with ctl.limit(limits=FIT_BLAS_THREADS, user_api="blas") if ctl is not None else contextlib.nullcontext():
            return fn(*args, **kwargs)
    return wrapper


@_few_blas_threads
def fit(model, replay: Replay, *, mode: str | None = None, free=None, valve=None,
        r_exhale: float = R_EXHALE_DEFAULT, max_nfev: int = MAX_NFEV, start: dict | None = None,
        criterion: str = "offsets", onset: bool = True) -> FitResult:
    """Fit ``model``'s parameters to ``replay``.

    Parameters
    ----------
    model : LungModel or str
        The structure to fit (its current values are only used where no better start exists), e.g.
        ``"single_compartment+rohrer_resistance"``.
    replay : Replay
        The recording.
    mode : {"flow", "command"}, optional
        Default: ``"flow"`` when the replay carries flow or volume, else ``"command"``.
    free : sequence of str, optional
        Parameters to fit (default: every parameter; P0 is estimated by stage 1 and held in stage 2).
    valve
        Inspiratory valve for the command-driven fit (default :class:`TanhValve`).
    r_exhale : float
        Exhalation-limb resistance of the command-driven fit, cmH2O/(L/s).
    max_nfev : int
        Budget of the nonlinear stage.
    start : dict, optional
        Start values (user units) of the nonlinear stage that override stage 1's.
    criterion : {"offsets", "thesis"}
        What the nonlinear stage minimises. ``"offsets"``: the output error with every breath started at
        rest (flow-driven: at P0, each breath with its own pressure offset). ``"thesis"``: the free run
        of every breath from its first measured sample, no offsets (the thesis's open-loop test; the
        nonlinear stage always runs, with the robust ``THESIS_LOSS``).
    onset : bool
        Flow-driven: estimate the measured flow's join over each exhalation onset with the model
        (:attr:`FitResult.onset_weight`; where the recording has such onsets, :meth:`Replay.exhale_onsets`).
        False: the linear join there too (what :func:`ventctl.identify.diagnose.diagnose` compares
        its candidates under).

    Raises
    ------
    FitError
        Fewer than 2 breaths, no flow / command, no excitation, base parameters the data do not
        determine, or an unknown ``criterion``.
    ModelError
        Unknown model names or parameters.
    """
    model = as_model(model)
    mode = mode or replay.mode
    if mode not in ("flow", "command"):
        raise FitError(f"mode must be 'flow' or 'command', not {mode!r}")
    if criterion not in CRITERIA:
        raise FitError(f"criterion must be one of {', '.join(CRITERIA)}, not {criterion!r}")
    _check_replay(replay, mode)
    valve = valve or TanhValve()
    if mode == "flow":
        q = replay.flow_or_derived()
    else:
        u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
        q = flow_sequence(valve, replay.u_in, replay.dt) - u_out * (replay.pressure - replay.peep()) / r_exhale
    scan = [c.delay_scan_max_s for c in _components(model) if c.delay_scan_max_s is not None]
    if scan:
        delay0, lin = _delay_scan(replay, q, model, max(scan), onset=onset and mode == "flow", measured=mode == "flow")
    else:
        delay0, lin = 0.0, _linear_stage(replay, q, model, onset=onset and mode == "flow", measured=mode == "flow")
    c_par = fx.PARAMS["C"]
    if lin.params["C"] <= c_par.lower * 1.0001 or lin.params["C"] >= c_par.upper * 0.9999:
        raise FitError(f"{_name(replay)}: the data do not determine the compliance (fit on its bound "
                       f"{lin.params['C']:.4g} mL/cmH2O): no volume excitation")
    all_names = tuple(model.params)
    # P0 cancels with the per-breath offsets unless a leak (a shunt at the sensor node) makes the
    # absolute pressure matter; started at the first sample, it also sets the volume a recoil sees
    absolute = _overrides(model, "shunt") or (criterion == "thesis" and _overrides(model, "recoil_extra"))
    free = tuple(n for n in all_names if n != "P0" or absolute) if free is None else tuple(free)
    unknown = [n for n in free if n not in all_names]
    if unknown:
        raise ModelError(f"fit of {model.name}: unknown parameter(s) {', '.join(unknown)}; valid: {', '.join(all_names)}")
    linear_only = (mode == "flow" and criterion == "offsets" and all(c.exact_regression for c in _components(model))
                   and set(free) >= set(all_names) - {"P0"}
                   and (lin.onset_weight is None or ONSET_BOUNDS[0] <= lin.onset_weight <= ONSET_BOUNDS[1]))
    if linear_only:
        params = {n: float(lin.params[n]) for n in all_names}
        fitted = model.with_params(**params)
        stderr = {n: float(lin.stderr.get(n, np.nan)) for n in all_names}
        n_params = lin.n_coef + len(lin.offsets)
        warnings = _warnings(fitted, params, stderr, free)
        return FitResult(model=fitted, params=params, stderr=stderr, mode=mode, prediction=lin.prediction,
                         n_params=n_params, condition=lin.condition, warnings=warnings, stage="linear",
                         nfev=0, free=free, source=(replay, valve, r_exhale),
                         onset_weight=float("nan") if lin.onset_weight is None else lin.onset_weight,
                         **score(replay, lin.prediction, n_params))
    data = fit_data(replay, q, shift_s=delay0, R=lin.R, C=lin.params["C"])
    return _nonlinear(model, replay, mode, free, lin, data, valve, r_exhale, max_nfev, start, criterion, onset)


def _nonlinear(model, replay, mode, free, lin, data, valve, r_exhale, max_nfev, override=None,
               criterion="offsets", onset=True) -> FitResult:
    start = _start_values(model, lin, data)
    info0 = {q.name: q for q in model.parameters()}
    for n, v in (override or {}).items():
        if n in start:
            start[n] = float(np.clip(v, info0[n].lower, info0[n].upper))
    if mode == "command" and (_overrides(model, "shunt") or _overrides(model, "recoil_extra")):
        # the absolute pressure (leak) or volume (recoil) matters: the limb holds the lung at PEEP
        start["P0"] = replay.peep()
    m0 = model.with_params(**start)
    prob = _Problem(m0, replay, mode, free, valve, r_exhale, criterion, onset)
    info = prob.info
    w0 = [] if prob.onset is None else [0.5 if lin.onset_weight is None else lin.onset_weight]
    x0 = np.array([start[n] for n in free] + w0)
    lb = np.array([info[n].lower for n in free] + [ONSET_BOUNDS[0]] * len(w0))
    ub = np.array([info[n].upper for n in free] + [ONSET_BOUNDS[1]] * len(w0))
    # keep the start strictly inside the bounds (trust-region reflective needs an interior point)
    span = ub - lb
    inner = (lb + 1e-6 * np.where(np.isfinite(span), span, 1.0), ub - 1e-6 * np.where(np.isfinite(span), span, 1.0))
    x0 = np.clip(x0, *inner)
    if prob.delay in free:
        # the whole-sample scan's delay, and fractions of a sample about it (with the onset weight at
        # stage 1's and at the linear join's): stage 1 reads whole samples only, and there the onset
        # weight absorbs a fractional delay; read along the flow's curves, a delay just short of a
        # sample moves the pressure little, and the weight runs to its bound first (a local minimum)
        k = free.index(prob.delay)

        def at(d, w):
            x = x0.copy()
            x[k] = d
            if w0:
                x[-1] = np.clip(w, inner[0][-1], inner[1][-1])
            return x

        delays = np.unique(np.clip(x0[k] + replay.dt * np.array(DELAY_START_FRACTIONS), inner[0][k], inner[1][k]))
        x0 = min((at(d, w) for d in delays for w in ({x0[-1], 0.5} if w0 else {None})),
                 key=lambda x: float(np.sum(prob.fun(x) ** 2)))
    # the thesis criterion is an MAE: soft L1, quadratic only within the noise-sized residuals
    loss = dict(loss=THESIS_LOSS, f_scale=THESIS_F_SCALE * float(np.mean(np.abs(replay.pressure - lin.prediction))))\
        if prob.thesis else {}
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            res = scipy_optimize.least_squares(prob.fun, x0, jac=prob.jac, bounds=(lb, ub), x_scale="jac",
                                               ftol=FTOL, xtol=XTOL, max_nfev=max_nfev, method="trf", **loss)
    except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:
        raise FitError(f"{_name(replay)}: the fit of {model.name} failed: {e}") from None
    theta = res.x
    fitted = prob.model_at(theta)
    y, r, J = prob.evaluate(theta)
    pred_b = y
    if prob.offsets:
        off = ((prob.meas - y) * prob.valid).sum(axis=1) / prob.counts
        # the prediction with each breath's estimated start (offset and initial state)
        pred_b = np.where(prob.valid, prob.meas - prob._project(prob.meas - y, prob._basis), y)
        p0 = float(fitted.P0 + np.median(off))
    prediction = np.empty(len(replay))
    prediction[prob.idx[prob.valid]] = pred_b[prob.valid]
    n_offsets = prob.start_parameters() if prob.offsets else 0
    n = r.size
    k = prob.n_theta
    sigma2 = float(r @ r) / max(n - k - n_offsets, 1)
    scale = np.linalg.norm(J, axis=0)
    scale[scale == 0] = 1.0
    Js = J / scale
    sv = np.linalg.svd(Js, compute_uv=False)
    cond = float(sv[0] / sv[-1]) if sv[-1] > 0 else float("inf")
    try:
        cov = np.linalg.pinv(Js.T @ Js) * sigma2
        se = np.sqrt(np.clip(np.diag(cov), 0, None)) / scale
    except np.linalg.LinAlgError:
        se = np.full(k, np.nan)
    params = dict(fitted.params)
    if prob.offsets and "P0" not in free:
        params["P0"] = p0
    stderr = {n: np.nan for n in params}
    stderr.update(dict(zip(free, map(float, se))))        # the onset weight's, last, is not a parameter
    if "P0" not in free:
        stderr["P0"] = lin.stderr.get("P0", np.nan)
    fitted = fitted.with_params(P0=float(np.clip(params["P0"], fx.PARAMS["P0"].lower, fx.PARAMS["P0"].upper)))
    params = {n: float(v) for n, v in fitted.params.items()}
    n_params = k + n_offsets
    warnings = _warnings(fitted, params, stderr, free)
    if not np.isfinite(cond) or cond > 1e8:
        warnings.append(f"the data do not excite all of {', '.join(free)} independently (condition {cond:.3g})")
    return FitResult(model=fitted, params=params, stderr=stderr, mode=mode, prediction=prediction,
                     n_params=n_params, condition=cond, warnings=warnings, stage="nonlinear",
                     nfev=int(res.nfev), free=tuple(free), criterion=criterion,
                     source=(replay, valve, r_exhale),
                     onset_weight=float(theta[len(free)]) if prob.onset is not None else float("nan"),
                     **score(replay, prediction, n_params))


def _warnings(model: LungModel, params: dict, stderr: dict, free) -> list[str]:
    info = {p.name: p for p in model.parameters()}
    out = []
    for n in free:
        v, s, p = params[n], stderr.get(n, np.nan), info[n]
        if np.isclose(v, p.lower, rtol=1e-6, atol=1e-9) or np.isclose(v, p.upper, rtol=1e-6, atol=1e-9):
            out.append(f"{n} sits on its bound ({v:.4g} {p.unit}): the data do not support it")
        elif np.isfinite(s) and abs(v) > 0 and s > POOR_EXCITATION_RSE * abs(v):
            out.append(f"{n} = {v:.4g} ± {s:.2g} {p.unit}: poorly excited by these data")
    return out


def fit_single_compartment(replay: Replay) -> FitResult:
    """Flow-driven fit of ``P = R Q + V/C + P0_b`` (one offset per breath) by linear least squares.

    Bounds: the parameters' physical bounds. Reports P0 as the median breath offset (cmH2O). A thin
    call of :func:`fit`.

    Raises
    ------
    FitError
        Fewer than 2 breaths, no flow or volume, or flow that does not excite R and C independently.
    """
    if replay.mode != "flow":
        raise FitError(f"{_name(replay)}: a flow-driven fit needs a flow or volume column")
    return fit(LungModel("single_compartment"), replay, mode="flow")
