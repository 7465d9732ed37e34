"""Identify the ventilator's valves (:mod:`ventctl.physics.actuators`) from its recordings.

Input: recordings that carry the valve commands and the venturi flows (the RespiraWorks 2020-07-01
Control-Tests, read by :mod:`ventctl.io.respiraworks`): per sample the inhale and exhale commands
(0-1), the circuit pressure (cmH2O) and the inhale and exhale flows (L/s, derived from the venturis).

Method (per valve, all tests pooled): the flow is linear in the opening curve's non-negative
increments once the nonlinear parameters are fixed (inhale: supply pressure, lag, backlash; exhale:
pressure exponent, lag, backlash), so the increments are a non-negative least-squares solve
(``scipy.optimize.nnls``, which keeps the curve monotone) inside a bounded
``scipy.optimize.least_squares`` over the nonlinear parameters (variable projection). The transport
delay is a scan over whole samples.

Uncertainty: standard errors of every parameter from ``(J'J)^-1 s²`` at the optimum (numerical J of
the full parameter vector; optimistic: residuals are correlated in time) and, from the
leave-one-test-out folds, jackknife standard errors ``sqrt((n−1)/n Σ(θ_i − θ̄)²)``.

Cross-validation: each test is predicted by the valves fitted on the others (flow MAE, L/s).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg
import scipy.optimize

from ventctl.errors import FitError
from ventctl.physics.actuators import ExhalePinchValve, InhalePinchValve, VentilatorActuators, backlash, lag

#: inhale command knots of the opening curve, 0-1 (the firmware floor is 0.05)
INHALE_KNOTS = (0.05, 0.15, 0.25, 0.35, 0.45, 0.55, 0.7, 0.85, 1.0)
#: exhale command knots, 0-1 (the coupled law spans 0.05..0.6)
EXHALE_KNOTS = (0.05, 0.15, 0.25, 0.35, 0.45, 0.55, 0.6)
#: bounds of the nonlinear parameters: supply pressure (cmH2O), exhale exponent, lag (s), backlash (0-1)
SUPPLY_BOUNDS_CMH2O = (40.0, 300.0)
EXPONENT_BOUNDS = (0.2, 1.5)
TAU_BOUNDS_S = (0.0, 0.3)
HYSTERESIS_BOUNDS = (0.0, 0.2)
#: bounds of the blower supply's droop R_b (P_supply = P_0 − R_b q), cmH2O/(L/s)
DROOP_BOUNDS = (0.0, 100.0)
#: transport delays scanned, samples
DELAY_SCAN = (0, 1, 2, 3, 4)
#: relative step of the numerical Jacobian for the standard errors
JAC_REL_STEP = 1e-4


@dataclass(frozen=True)
class ValveData:
    """What one recording gives the identification (all arrays per sample).

    Attributes
    ----------
    name : str
    dt : float
        Sample period, s.
    u_in, u_ex : ndarray
        Inhale and exhale valve commands, 0-1.
    pressure : ndarray
        Circuit pressure, cmH2O.
    q_in, q_ex : ndarray
        Inhale and exhale flows, L/s.
    """

    name: str
    dt: float
    u_in: np.ndarray
    u_ex: np.ndarray
    pressure: np.ndarray
    q_in: np.ndarray
    q_ex: np.ndarray

    @classmethod
    def from_replay(cls, replay) -> "ValveData":
        c = replay.extra_columns
        need = ("cmd_inh_valve", "cmd_exh_valve", "flow_inhale", "flow_exhale")
        missing = [k for k in need if k not in c]
        if missing:
            raise FitError(f"{replay.path or 'replay'}: actuator identification needs the valve commands and "
                           f"venturi flows (columns {', '.join(missing)} missing; the RespiraWorks Control-Tests "
                           "carry them)")
        return cls(name=replay.path or replay.meta.source, dt=replay.dt, u_in=np.asarray(c["cmd_inh_valve"], float),
                   u_ex=np.asarray(c["cmd_exh_valve"], float), pressure=np.asarray(replay.pressure, float),
                   q_in=np.asarray(c["flow_inhale"], float), q_ex=np.asarray(c["flow_exhale"], float))


def _cum_basis(u: np.ndarray, knots) -> np.ndarray:
    """Columns b_j(u) with g(u) = Σ_j b_j(u) d_j for the opening g = cumsum(d) interpolated at knots."""
    k = np.asarray(knots)
    w = np.stack([np.interp(u, k, np.eye(len(k))[j]) for j in range(len(k))], axis=-1)  # hat functions
    return np.cumsum(w[..., ::-1], axis=-1)[..., ::-1]


# theta layout per valve: (pressure parameter, tau_s, hysteresis, supply droop (inhale; 0 for the exhale))
_KINDS = {
    "inhale": dict(knots=INHALE_KNOTS, cls=InhalePinchValve, pname="supply_cmh2o", pbounds=SUPPLY_BOUNDS_CMH2O,
                   u="u_in", q="q_in"),
    "exhale": dict(knots=EXHALE_KNOTS, cls=ExhalePinchValve, pname="exponent", pbounds=EXPONENT_BOUNDS,
                   u="u_ex", q="q_ex"),
}


def _pressure_term(kind: str, theta, d: ValveData) -> np.ndarray:
    """The factor the opening multiplies. Inhale: sqrt(P_supply(q) − P) with the supply's droop taken
    at the measured flow (equation error: keeps the flow linear in the opening curve); exhale:
    sign(P)|P|^n."""
    p = d.pressure
    if kind == "inhale":
        return np.sqrt(np.maximum(theta[0] - theta[3] * d.q_in - p, 0.0))
    return np.sign(p) * np.abs(p) ** theta[0]


def _design(kind: str, data: list[ValveData], theta, delay: int) -> tuple[np.ndarray, np.ndarray]:
    spec = _KINDS[kind]
    rows, ys = [], []
    for d in data:
        u_eff = lag(backlash(getattr(d, spec["u"]), theta[2]), theta[1], d.dt, delay)
        rows.append(_cum_basis(u_eff, spec["knots"]) * _pressure_term(kind, theta, d)[:, None])
        ys.append(getattr(d, spec["q"]))
    return np.concatenate(rows), np.concatenate(ys)


def _solve_increments(X: np.ndarray, y: np.ndarray) -> np.ndarray:
    """argmin |X d − y| over d >= 0, solved on the reduced (k x k) problem R d ≈ R^-T X'y with
    R'R = X'X (the same minimiser; k is a few knots, X has ~10^4 rows)."""
    g = X.T @ X
    g[np.diag_indices_from(g)] += 1e-12 * np.trace(g)  # knots no sample reaches stay solvable
    r = np.linalg.cholesky(g).T
    return scipy.optimize.nnls(r, scipy.linalg.solve_triangular(r, X.T @ y, trans="T"), maxiter=50 * X.shape[1])[0]


@dataclass(frozen=True)
class ValveFit:
    """One valve identified: the model, its parameters with standard errors, and the fit residual.

    Attributes
    ----------
    kind : str
        ``"inhale"`` or ``"exhale"``.
    valve : InhalePinchValve or ExhalePinchValve
    params : dict
        name -> value (``opening_<knot>`` L/s per pressure unit, the pressure parameter, ``tau_s``,
        ``hysteresis``; ``delay_steps`` is scanned, not fitted).
    stderr : dict
        name -> standard error from (J'J)^-1 s² (NaN where the parameter sits on a bound).
    mae : float
        Flow MAE on the data it was fitted to, L/s.
    """

    kind: str
    valve: object
    params: dict
    stderr: dict
    mae: float


def _param_names(kind: str) -> list[str]:
    spec = _KINDS[kind]
    return [f"opening_{k:g}" for k in spec["knots"]] + [spec["pname"], "tau_s", "hysteresis"] + \
        (["supply_droop"] if kind == "inhale" else [])


def fit_valve(kind: str, data: list[ValveData], *, delays=DELAY_SCAN, hysteresis: bool = True,
              droop: bool = True, with_stderr: bool = True) -> ValveFit:
    """Identify the ``kind`` (``"inhale"``/``"exhale"``) valve from recordings (module docstring).

    Parameters
    ----------
    hysteresis : bool
        Fit the backlash width (else it is 0).
    droop : bool
        Inhale: fit the supply's droop with flow (else a stiff supply).
    with_stderr : bool
        Compute the (J'J)^-1 standard errors (one numerical Jacobian).
    """
    spec = _KINDS[kind]
    if not data:
        raise FitError("actuator identification needs at least one recording")
    pmax = max(float(np.max(d.pressure)) for d in data)
    plo = max(spec["pbounds"][0], pmax + 1.0) if kind == "inhale" else spec["pbounds"][0]
    fit_droop = droop and kind == "inhale"
    lo = np.array([plo, TAU_BOUNDS_S[0], HYSTERESIS_BOUNDS[0], DROOP_BOUNDS[0]])
    hi = np.array([spec["pbounds"][1], TAU_BOUNDS_S[1], HYSTERESIS_BOUNDS[1] if hysteresis else 1e-9,
                   DROOP_BOUNDS[1] if fit_droop else 1e-9])
    x0 = np.array([max(plo * 1.3, 70.0) if kind == "inhale" else 0.5, 0.03, 0.02 if hysteresis else 0.0,
                   5.0 if fit_droop else 0.0])
    x0 = np.clip(x0, lo, hi)

    def resid(theta, delay):
        X, y = _design(kind, data, theta, delay)
        return X @ _solve_increments(X, y) - y

    def solve(x_start, delay, free):
        # least squares over the free nonlinear parameters (the others held at x_start)
        def r(z):
            x = x_start.copy()
            x[free] = z
            return resid(x, delay)
        sol = scipy.optimize.least_squares(r, x_start[free], bounds=(lo[free], hi[free]), diff_step=1e-3,
                                           x_scale=np.array([10.0, 0.02, 0.02, 5.0])[free], max_nfev=40)
        x = x_start.copy()
        x[free] = sol.x
        return x, sol.cost

    # stage 1: the delay scan without backlash (cheap); stage 2: the backlash at the best delay
    no_play = np.array([0, 1, 3]) if fit_droop else np.array([0, 1])
    scans = [(*solve(np.array([x0[0], x0[1], 0.0, x0[3]]), d, no_play), d) for d in delays]
    theta, cost, delay = min(scans, key=lambda t: t[1])
    if hysteresis:
        theta_h, cost_h = solve(np.array([theta[0], theta[1], x0[2], theta[3]]), delay,
                                np.append(no_play, 2))
        if cost_h < cost:
            theta = theta_h
    X, y = _design(kind, data, theta, delay)
    inc = _solve_increments(X, y)
    opening = np.cumsum(inc)
    extra = {"supply_droop": float(theta[3])} if kind == "inhale" else {}
    valve = spec["cls"](knots=tuple(spec["knots"]), opening=tuple(opening), tau_s=float(theta[1]),
                        delay_steps=int(delay), hysteresis=float(theta[2]), **{spec["pname"]: float(theta[0])}, **extra)
    names = _param_names(kind)
    theta = theta if kind == "inhale" else theta[:3]
    values = np.concatenate([opening, theta])
    r = X @ inc - y
    stderr = dict.fromkeys(names, float("nan"))
    if with_stderr:
        stderr = _stderr(kind, data, inc, theta, delay, names, lo[:len(theta)], hi[:len(theta)])
    return ValveFit(kind=kind, valve=valve, params=dict(zip(names, map(float, values))), stderr=stderr,
                    mae=float(np.mean(np.abs(r))))


def _stderr(kind, data, inc, theta, delay, names, lo, hi) -> dict:
    """(J'J)^-1 s² standard errors of (opening values, theta) from a central-difference Jacobian."""
    nk = len(inc)

    def model(x):
        X, _ = _design(kind, data, x[nk:], delay)
        return X @ x[:nk]

    x = np.concatenate([inc, theta])
    _, y = _design(kind, data, theta, delay)
    r = model(x) - y
    cols = []
    for j in range(len(x)):
        h = JAC_REL_STEP * max(abs(x[j]), 1e-3)
        xp, xm = x.copy(), x.copy()
        xp[j] += h
        xm[j] = x[j] - h
        if j >= nk:  # keep theta inside its bounds (one-sided at a bound)
            xm[j] = max(xm[j], lo[j - nk])
            xp[j] = min(xp[j], hi[j - nk])
        cols.append((model(xp) - model(xm)) / (xp[j] - xm[j]) if xp[j] > xm[j] else np.zeros_like(r))
    J = np.stack(cols, axis=1)
    dof = max(len(r) - len(x), 1)
    s2 = float(r @ r) / dof
    # opening values = cumsum(increments): propagate with L (lower-triangular ones) on the increments block
    T = np.eye(len(x))
    T[:nk, :nk] = np.tril(np.ones((nk, nk)))
    try:
        cov = np.linalg.pinv(J.T @ J) * s2
    except np.linalg.LinAlgError:
        return dict.fromkeys(names, float("nan"))
    cov = T @ cov @ T.T
    se = np.sqrt(np.maximum(np.diag(cov), 0.0))
    on_bound = np.concatenate([inc <= 0, (theta <= lo + 1e-9) | (theta >= hi - 1e-9)])
    on_bound[:nk] = False  # a zero increment does not make the cumulative opening undetermined
    return {n: (float("nan") if b else float(s)) for n, s, b in zip(names, se, on_bound)}


def predict(valve, d: ValveData, kind: str) -> np.ndarray:
    """The valve's flow along a recording's commands and pressure, L/s."""
    spec = _KINDS[kind]
    return valve.flow_sequence(getattr(d, spec["u"]), d.pressure, d.dt)


@dataclass(frozen=True)
class Identification:
    """Both valves identified on all recordings, with leave-one-test-out cross-validation.

    Attributes
    ----------
    actuators : VentilatorActuators
        Fitted on every recording.
    inhale, exhale : ValveFit
    cv : list of dict
        Per held-out recording: ``name``, ``inhale_mae``, ``exhale_mae``, ``net_mae`` (L/s), from
        valves fitted on the others.
    jackknife_stderr : dict
        ``{"inhale": {param: se}, "exhale": {...}}`` from the folds.
    folds : dict
        Held-out recording name -> the :class:`VentilatorActuators` fitted on the others (the twin's
        cross-validated free run uses them).
    """

    actuators: VentilatorActuators
    inhale: ValveFit
    exhale: ValveFit
    cv: list = field(default_factory=list)
    jackknife_stderr: dict = field(default_factory=dict)
    folds: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        def vf(f: ValveFit):
            return {"params": f.params, "stderr": f.stderr, "jackknife_stderr": self.jackknife_stderr.get(f.kind, {}),
                    "fit_mae_lps": f.mae}
        return {"model": self.actuators.to_dict(), "inhale": vf(self.inhale), "exhale": vf(self.exhale),
                "cross_validation": self.cv}


def _jackknife(folds: list[dict]) -> dict:
    n = len(folds)
    if n < 2:
        return {}
    out = {}
    for k in folds[0]:
        v = np.array([f[k] for f in folds])
        out[k] = float(np.sqrt((n - 1) / n * np.sum((v - v.mean()) ** 2)))
    return out


def identify_actuators(replays, *, cross_validate: bool = True, hysteresis: bool = True) -> Identification:
    """Identify both valves from recordings (module docstring); ``cross_validate`` runs the
    leave-one-test-out folds (one refit per recording) for the CV errors and jackknife errors."""
    data = [ValveData.from_replay(r) for r in replays]
    dts = {round(d.dt, 9) for d in data}
    if len(dts) != 1:
        raise FitError(f"actuator identification needs one sample period, got {sorted(dts)} s")
    fits = {k: fit_valve(k, data, hysteresis=hysteresis) for k in ("inhale", "exhale")}
    cv, folds, fold_valves = [], {"inhale": [], "exhale": []}, {}
    if cross_validate and len(data) > 1:
        for i, held in enumerate(data):
            rest = data[:i] + data[i + 1:]
            row = {"name": held.name}
            pred, valves = {}, {}
            for k in ("inhale", "exhale"):
                f = fit_valve(k, rest, delays=(fits[k].valve.delay_steps,), hysteresis=hysteresis, with_stderr=False)
                folds[k].append(f.params)
                valves[k] = f.valve
                pred[k] = predict(f.valve, held, k)
                row[f"{k}_mae"] = float(np.mean(np.abs(pred[k] - getattr(held, _KINDS[k]["q"]))))
            row["net_mae"] = float(np.mean(np.abs((pred["inhale"] - pred["exhale"]) - (held.q_in - held.q_ex))))
            cv.append(row)
            fold_valves[held.name] = VentilatorActuators(dt=float(held.dt), **valves)
    act = VentilatorActuators(inhale=fits["inhale"].valve, exhale=fits["exhale"].valve, dt=float(data[0].dt))
    return Identification(actuators=act, inhale=fits["inhale"], exhale=fits["exhale"], cv=cv,
                          jackknife_stderr={k: _jackknife(v) for k, v in folds.items() if v}, folds=fold_valves)
