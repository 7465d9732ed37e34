"""Fitting any lung model (base + effects) to a replay, flow-driven or command-driven.

Two stages:

1. **Linear least squares** wherever the model is linear in its parameters. The single-compartment
   equation of motion ``P = R Q + V/C + P0`` and the effects with a regression form
   (:meth:`Component.regressors`: Rohrer ``K1 Q + K2 Q|Q|``, nonlinear elastance ``E2 V|V|``, inertance
   ``I dQ/dt``, leak ``-(R G) P - (E G) ∫P dt``) are one bounded solve (:func:`linear_fit`). Volume is
   the integral of measured flow from the start of each breath, and every breath gets its own pressure
   offset (real flow sensors drift and integrated flow wanders); the offsets are eliminated by
   demeaning each breath, so the solve stays a few columns wide whatever the number of breaths.
2. **Nonlinear least squares** (``scipy.optimize.least_squares``, trust-region reflective, within the
   parameters' physical bounds) on the simulation error where the model is not linear in its
   parameters (circuit compliance, viscoelastic time constant, sensor delay, the exact leak, the
   two-compartment bases, every command-driven fit), started from stage 1. The simulation is the
   model's own CasADi RK4 over the breath batch; CasADi differentiates it exactly
   (:mod:`ventctl.identify.nonlinear`). A sensor delay is started from a scan of whole-sample delays
   with stage 1.

Flow-driven: the measured flow drives the model; each breath starts at rest at P0 and keeps its own
offset. Command-driven: the recorded valve command drives the valve (default
:class:`~ventctl.physics.valve.TanhValve`) and the exhalation limb (``r_exhale``); each breath starts at
rest at PEEP (where the open exhalation limb drives the lung; a breath that starts before the lung has
emptied is a model error the residual shows); stage 1 runs on the flow estimated from the valve.

Standard errors come from ``(J'J)^-1`` with the residual variance (white-noise assumption: optimistic
when residuals are correlated). A parameter whose relative standard error exceeds
``POOR_EXCITATION_RSE`` (or that sits on a bound) is reported in ``warnings``; base parameters the data
cannot determine at all raise :class:`FitError`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.errors import FitError, ModelError
from ventctl.identify.linear import linear_fit
from ventctl.identify.nonlinear import simulate, simulate_with_jacobian
from ventctl.lazy import lazy_module
from ventctl.metrics import prediction_errors
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel
from ventctl.physics.valve import TanhValve, flow_sequence
from ventctl.replay import Replay
from ventctl.sim.openloop import R_EXHALE_DEFAULT, batch_breaths, exhalation_convention
from ventctl.units import ML_PER_L

scipy_optimize = lazy_module("scipy.optimize")

#: fewest breaths a fit accepts
MIN_BREATHS = 2
#: a parameter whose standard error exceeds this fraction of its value is flagged as poorly excited
POOR_EXCITATION_RSE = 0.5
#: longest sensor delay the start-value scan tries, s
DELAY_SCAN_MAX_S = 0.3
#: iterations (function evaluations) of the nonlinear stage
MAX_NFEV = 30
#: nonlinear stage stops when the cost changes by less than this fraction
FTOL = 1e-5
#: nonlinear stage stops when the step changes the parameters by less than this fraction
XTOL = 1e-8
#: RK4 sub-steps are sized at the start with this margin (so every evaluation uses the same step)
SUBSTEP_MARGIN = 1
#: most RK4 sub-steps per sample the nonlinear stage accepts (a stiffer model is refused, not crawled through)
MAX_SUBSTEPS = 64
#: start values of the parameters stage 1 does not give (user units)
START = {"Ct": 1.0, "delay": 0.0}
#: start time constant of the viscoelastic (Maxwell) branch, s, and its compliance as a share of C
START_VISCO_TAU_S, START_VISCO_C2_SHARE = 0.3, 0.3
#: below this the pressure (cmH2O) or flow (L/s) range counts as no excitation at all
MIN_PRESSURE_RANGE, MIN_FLOW_RANGE = 1e-3, 1e-4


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

    def to_dict(self) -> dict:
        """The CLI's JSON form: model, mode, params, mae, rmse, mae_inspiration (+ stderr, warnings)."""
        return {"model": self.model.name, "mode": self.mode, "params": {k: float(v) for k, v in self.params.items()},
                "mae": self.mae, "rmse": self.rmse, "mae_inspiration": self.mae_inspiration,
                "stderr": {k: _finite(v) for k, v in self.stderr.items()}, "aic": self.aic, "bic": self.bic,
                "warnings": list(self.warnings)}


def _finite(x):
    x = float(x)
    return x if np.isfinite(x) else None


# ================================================================================ signals
def breath_volume(replay: Replay, flow: np.ndarray | None = None) -> np.ndarray:
    """Volume (L) delivered since the start of each breath, reset at every breath start.

    Sample-and-hold convention (the flow is held over each sample period): ``V[t] = dt * sum(Q[k] for
    k < t)``, the same as ``control.c2d(..., method="zoh")`` in the simulators.
    """
    q = replay.flow_or_derived() if flow is None else flow
    return _breath_integral(replay, q)


def _breath_integral(replay: Replay, x: np.ndarray) -> np.ndarray:
    inc = np.concatenate([[0.0], x[:-1] * replay.dt])
    v = np.cumsum(inc)
    return v - v[replay.breath_starts()][replay.breath_index()]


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
#: effects whose regression form stage 1 uses
_REGRESSION_EFFECTS = ("rohrer_resistance", "nonlinear_elastance", "inertance", "leak")


@dataclass
class _Linear:
    params: dict          # user units, for the single compartment + regression effects
    stderr: dict
    offsets: np.ndarray   # per-breath pressure offset, cmH2O
    prediction: np.ndarray
    condition: float
    rss: float
    n_coef: int


def _linear_stage(replay: Replay, q: np.ndarray, effects: tuple, shift: int = 0) -> _Linear:
    """Equation-error fit of the single compartment plus the regression-form ``effects``.

    ``shift`` (samples): fit the pressure ``shift`` samples later (a sensor delay)."""
    what = _name(replay)
    bidx = replay.breath_index()
    counts = np.bincount(bidx).astype(float)
    p = replay.pressure
    if shift:
        p = p[np.minimum(np.arange(len(p)) + shift, len(p) - 1)]
    v = _breath_integral(replay, q)
    sig = {"Q": q, "V": v, "Qdot": np.gradient(q, replay.dt), "P": p, "intP": _breath_integral(replay, p)}
    cols: dict[str, np.ndarray] = {}
    rohrer = "rohrer_resistance" in effects
    for name, col in fx.single_compartment.regressors(sig).items():
        if name == "P0" or (rohrer and name == "R"):
            continue
        cols[name] = col
    for e in effects:
        if e in _REGRESSION_EFFECTS:
            cols.update(fx.EFFECTS[e].regressors(sig))
    bounds = {"R": (fx.PARAMS["R"].lower, fx.PARAMS["R"].upper),
              "E": (ML_PER_L / fx.PARAMS["C"].upper, ML_PER_L / fx.PARAMS["C"].lower),
              "RG": (0.0, np.inf), "EG": (0.0, np.inf)}
    names = list(cols)
    lo = [bounds[n][0] if n in bounds else fx.PARAMS[n].lower for n in names]
    hi = [bounds[n][1] if n in bounds else fx.PARAMS[n].upper for n in names]
    X = np.column_stack([cols[n] for n in names])
    Xw, yw = _within(X, bidx, counts), _within(p, bidx, counts)
    lf = linear_fit(Xw, yw, names, lower=lo, upper=hi, what=what)
    coef = dict(zip(names, lf.coef))
    se = dict(zip(names, lf.stderr * np.sqrt((len(yw) - len(names)) / max(len(yw) - len(names) - len(counts), 1))))
    fitted = X @ lf.coef
    offsets = np.bincount(bidx, weights=p - fitted) / counts
    E = coef["E"]
    out = {"C": ML_PER_L / E, "P0": float(np.median(offsets))}
    err = {"C": ML_PER_L * se["E"] / E ** 2, "P0": float(np.std(offsets) / np.sqrt(len(offsets)))}
    for n in ("R", "K1", "K2", "E2", "I"):
        if n in coef:
            out[n], err[n] = coef[n], se[n]
    if "leak" in effects:
        g = coef["EG"] / E
        out["G"] = float(np.clip(g, fx.PARAMS["G"].lower, fx.PARAMS["G"].upper))
        err["G"] = se["EG"] / E
    res = yw - Xw @ lf.coef
    return _Linear(out, err, offsets, fitted + offsets[bidx], lf.condition, float(res @ res), len(names))


def _delay_scan(replay: Replay, q: np.ndarray, effects: tuple) -> tuple[float, _Linear]:
    """Whole-sample sensor delay (s) that minimises stage 1's residual, and that fit."""
    best = None
    for k in range(0, int(round(DELAY_SCAN_MAX_S / replay.dt)) + 1):
        lin = _linear_stage(replay, q, effects, shift=k)
        if best is None or lin.rss < best[1].rss:
            best = (k * replay.dt, lin)
    return best


# ================================================================================ stage 2
def _start_values(model: LungModel, lin: _Linear, delay0: float) -> dict:
    """Start of the nonlinear stage (user units): stage 1 where it applies, physics-based guesses else."""
    p = dict(model.params)
    s = lin.params
    R, C = s.get("R", s.get("K1", p.get("R", 10.0))), s["C"]
    base = model.base.name
    for n in ("R", "C", "P0", "K1", "K2", "E2", "I", "G"):
        if n in p and n in s:
            p[n] = s[n]
    if "rohrer_resistance" in model.effect_names and "K1" not in s:
        p["K1"] = R
    if "R" in p and "R" not in s and "K1" in s:
        p["R"] = s["K1"]
    if base == "parallel_two_compartment":
        p.update(R=0.5 * R, R1=R, R2=R, C1=0.5 * C, C2=0.5 * C)
    elif base == "series_two_compartment":
        p.update(R=R, C1=0.1 * C, R2=0.5 * R, C2=0.9 * C)
    if model.tissue is fx.viscoelastic or base == "viscoelastic":
        c2 = START_VISCO_C2_SHARE * C
        p["C"] = C * (1.0 - START_VISCO_C2_SHARE) if "C" in p else p.get("C")
        p["C2"] = c2
        # tau = R2 C2 C / (C + C2)  ->  R2
        p["R2"] = START_VISCO_TAU_S * (p["C"] + c2) / (p["C"] * c2) * ML_PER_L
    if "Ct" in p:
        p["Ct"] = START["Ct"]
    if "delay" in p:
        p["delay"] = delay0
    info = {q.name: q for q in model.parameters()}
    return {n: float(np.clip(v, info[n].lower, info[n].upper)) for n, v in p.items()}


class _Problem:
    """Residuals and Jacobian of one output-error fit (cached per parameter vector)."""

    def __init__(self, model: LungModel, replay: Replay, mode: str, free: tuple, valve, r_exhale: float):
        self.model, self.replay, self.mode, self.free = model, replay, mode, free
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
            qd = np.gradient(q, dt, axis=1) if eqs.improper else np.zeros_like(q)
            self.inputs = [q, qd]
            self.sim_mode = "flow"
            self.n_sub = SUBSTEP_MARGIN * model.substeps(dt)
        else:
            peep = replay.peep()
            u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
            qv = flow_sequence(valve, replay.u_in, dt)[self.idx]
            uo = u_out[self.idx]
            qd = np.gradient(qv, dt, axis=1) if eqs.improper else np.zeros_like(qv)
            self.inputs = [qv, uo / r_exhale, np.full_like(qv, peep), qd]
            conv = exhalation_convention(model, dt, r_exhale, peep)
            self.sim_mode = "command" if conv == "held" else "command_continuous"
            self.n_sub = SUBSTEP_MARGIN * model.substeps(dt, 1.0 / r_exhale if conv != "held" else 0.0)
            # each breath starts at rest at PEEP, the state the open exhalation limb drives the lung to
            self.p_start = np.full(nb, peep)
        if self.n_sub > MAX_SUBSTEPS:
            raise FitError(f"{_name(replay)}: {model.name} is too stiff to fit at dt = {dt:g} s "
                           f"({self.n_sub} RK4 sub-steps per sample, at most {MAX_SUBSTEPS})")
        names = list(model.params)
        self.cols = [names.index(n) for n in free if n != "delay"]
        self.scale = np.array([self.info[n].scale for n in free if n != "delay"])
        self._key = None

    def model_at(self, theta) -> LungModel:
        return self.model.with_params(**dict(zip(self.free, map(float, theta))))

    def _x0(self, m: LungModel) -> np.ndarray:
        nb = self.idx.shape[0]
        if self.mode == "flow":
            return np.broadcast_to(m.state_at_pressure(m.P0), (nb, len(m.state_names))).copy()
        return np.asarray(m.state_at_pressure(self.p_start), dtype=float)

    def evaluate(self, theta, jac: bool = True):
        """``(y, residual, J)`` at ``theta`` (J None when ``jac`` is False); the last one is cached."""
        key = (tuple(np.asarray(theta, float)), jac)
        if self._key is not None and (key == self._key or (not jac and key[0] == self._key[0])):
            return self._out
        m = self.model_at(theta)
        x0 = self._x0(m)
        if not jac:
            y = simulate(m, self.sim_mode, self.dt, self.n_sub, x0, self.inputs)
            y = _shift(y, m.delay, self.dt)
            r = y - self.meas
            if self.mode == "flow":
                r = self._demean(r)
            self._key, self._out = key, (y, r[self.valid], None)
            return self._out
        y, jp, jx = simulate_with_jacobian(m, self.sim_mode, self.dt, self.n_sub, x0, self.inputs)
        J = jp[:, :, self.cols] * self.scale
        # initial states that depend on the parameters (rest at the measured start pressure): chain rule
        dx = []
        for n in (f for f in self.free if f != "delay"):
            v = float(theta[self.free.index(n)])
            h = 1e-6 * max(abs(v), 1e-3)
            h = -h if v + h > self.info[n].upper else h
            dx.append((self._x0(m.with_params(**{n: v + h})) - x0) / h)
        if dx:
            J = J + np.einsum("btx,bxk->btk", jx, np.stack(dx, axis=-1))
        if "delay" in self.free:
            d = float(theta[self.free.index("delay")])
            y, J, jd = _delay(y, J, d, self.dt)
            k = self.free.index("delay")
            J = np.concatenate([J[..., :k], jd[..., None], J[..., k:]], axis=-1)
        else:
            y = _shift(y, m.delay, self.dt)
            J = _shift(J, m.delay, self.dt)
        r = y - self.meas
        if self.mode == "flow":
            r = self._demean(r)
            J = self._demean(J)
        self._key, self._out = key, (y, r[self.valid], J[self.valid])
        return self._out

    def _demean(self, a):
        w = self.valid.reshape(self.valid.shape + (1,) * (a.ndim - 2))
        mean = (a * w).sum(axis=1, keepdims=True) / self.counts.reshape((-1, 1) + (1,) * (a.ndim - 2))
        return a - mean

    def fun(self, theta):
        return self.evaluate(theta, jac=False)[1]

    def jac(self, theta):
        return self.evaluate(theta)[2]


def _shift_index(delay: float, dt: float, nt: int):
    m = delay / dt
    n = int(np.floor(m + 1e-9))
    f = m - n if m - n > 1e-9 else 0.0
    t = np.arange(nt)
    return np.clip(t - n, 0, nt - 1), np.clip(t - n - 1, 0, nt - 1), f


def _shift(a: np.ndarray, delay: float, dt: float) -> np.ndarray:
    """Delay along axis 1 (whole samples exactly, fractions interpolated; the first sample held)."""
    if delay <= 0.0:
        return a
    i0, i1, f = _shift_index(delay, dt, a.shape[1])
    return (1.0 - f) * a[:, i0] + f * a[:, i1]


def _delay(y, J, delay, dt):
    """Delayed ``y`` and ``J`` and the derivative of the delayed ``y`` with respect to the delay."""
    i0, i1, f = _shift_index(delay, dt, y.shape[1])
    yd = (1.0 - f) * y[:, i0] + f * y[:, i1]
    Jd = (1.0 - f) * J[:, i0] + f * J[:, i1]
    return yd, Jd, (y[:, i1] - y[:, i0]) / dt


# ================================================================================ the fit
def fit(model, replay: Replay, *, mode: str | None = None, free=None, valve=None,
        r_exhale: float = R_EXHALE_DEFAULT, max_nfev: int = MAX_NFEV, start: dict | None = None) -> FitResult:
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

    Raises
    ------
    FitError
        Fewer than 2 breaths, no flow / command, no excitation, or base parameters the data do not
        determine.
    ModelError
        Unknown model names or parameters.
    """
    model = as_model(model)
    mode = mode or replay.mode
    if mode not in ("flow", "command"):
        raise FitError(f"mode must be 'flow' or 'command', not {mode!r}")
    _check_replay(replay, mode)
    valve = valve or TanhValve()
    effects = model.effect_names
    if mode == "flow":
        q = replay.flow_or_derived()
    else:
        u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
        q = flow_sequence(valve, replay.u_in, replay.dt) - u_out * (replay.pressure - replay.peep()) / r_exhale
    lin_effects = tuple(e for e in effects if e in _REGRESSION_EFFECTS)
    if "sensor_delay" in effects:
        delay0, lin = _delay_scan(replay, q, lin_effects)
    else:
        delay0, lin = 0.0, _linear_stage(replay, q, lin_effects)
    if lin.params["C"] <= fx.PARAMS["C"].lower * 1.0001 or lin.params["C"] >= fx.PARAMS["C"].upper * 0.9999:
        raise FitError(f"{_name(replay)}: the data do not determine the compliance (fit on its bound "
                       f"{lin.params['C']:.4g} mL/cmH2O): no volume excitation")
    all_names = tuple(model.params)
    # P0 cancels with the per-breath offsets unless a leak makes the absolute pressure matter
    free = tuple(n for n in all_names if n != "P0" or "G" in all_names) if free is None else tuple(free)
    unknown = [n for n in free if n not in all_names]
    if unknown:
        raise ModelError(f"fit of {model.name}: unknown parameter(s) {', '.join(unknown)}; valid: {', '.join(all_names)}")
    linear_only = (mode == "flow" and model.base.name == "single_compartment"
                   and all(e in _REGRESSION_EFFECTS and e != "leak" for e in effects)
                   and set(free) >= set(all_names) - {"P0"})
    if linear_only:
        params = {n: float(lin.params[n]) for n in all_names}
        fitted = model.with_params(**params)
        stderr = {n: float(lin.stderr.get(n, np.nan)) for n in all_names}
        n_params = lin.n_coef + len(lin.offsets)
        warnings = _warnings(fitted, params, stderr, free)
        return FitResult(model=fitted, params=params, stderr=stderr, mode=mode, prediction=lin.prediction,
                         n_params=n_params, condition=lin.condition, warnings=warnings, stage="linear",
                         nfev=0, free=free, **score(replay, lin.prediction, n_params))
    return _nonlinear(model, replay, mode, free, lin, delay0, valve, r_exhale, max_nfev, start)


def _nonlinear(model, replay, mode, free, lin, delay0, valve, r_exhale, max_nfev, override=None) -> FitResult:
    start = _start_values(model, lin, delay0)
    info0 = {q.name: q for q in model.parameters()}
    for n, v in (override or {}).items():
        if n in start:
            start[n] = float(np.clip(v, info0[n].lower, info0[n].upper))
    if mode == "command":
        start["P0"] = replay.peep() if "G" in start or "E2" in start else start["P0"]
    m0 = model.with_params(**start)
    prob = _Problem(m0, replay, mode, free, valve, r_exhale)
    info = prob.info
    x0 = np.array([start[n] for n in free])
    lb = np.array([info[n].lower for n in free])
    ub = np.array([info[n].upper for n in free])
    # keep the start strictly inside the bounds (trust-region reflective needs an interior point)
    span = ub - lb
    x0 = np.clip(x0, lb + 1e-6 * np.where(np.isfinite(span), span, 1.0), ub - 1e-6 * np.where(np.isfinite(span), span, 1.0))
    try:
        with np.errstate(over="ignore", invalid="ignore"):
            res = scipy_optimize.least_squares(prob.fun, x0, jac=prob.jac, bounds=(lb, ub), x_scale="jac",
                                               ftol=FTOL, xtol=XTOL, max_nfev=max_nfev, method="trf")
    except (RuntimeError, ValueError, np.linalg.LinAlgError) as e:
        raise FitError(f"{_name(replay)}: the fit of {model.name} failed: {e}") from None
    theta = res.x
    fitted = prob.model_at(theta)
    y, r, J = prob.evaluate(theta)
    pred_b = y
    if mode == "flow":
        off = ((prob.meas - y) * prob.valid).sum(axis=1) / prob.counts
        pred_b = y + off[:, None]
        p0 = float(fitted.P0 + np.median(off))
    prediction = np.empty(len(replay))
    prediction[prob.idx[prob.valid]] = pred_b[prob.valid]
    n_offsets = prob.idx.shape[0] if mode == "flow" else 0
    n = r.size
    k = len(free)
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
    if mode == "flow" and "P0" not in free:
        params["P0"] = p0
    stderr = {n: np.nan for n in params}
    stderr.update(dict(zip(free, map(float, se))))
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
                     nfev=int(res.nfev), free=tuple(free), **score(replay, prediction, n_params))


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
