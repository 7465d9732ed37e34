"""Search tuning: many PID candidates at once on the nonlinear plant (tanh valve + lung).

Every candidate runs the same set of target breaths; candidates x breaths form one flat batch of
:func:`~ventctl.sim.closed_loop.simulate_closed_loop` (the one closed-loop driver; for a batch this
large, a PID on the linear lung behind the tanh valve, its compiled loop
:func:`ventctl.sim.compiled.pid_closed_loop`, the same steps fused per block of loops), scored per
breath by :mod:`ventctl.metrics` and averaged per candidate.

- :func:`grid_search`: the thesis's grid, P, I in [0, 10] with D = 0 (the thesis's I was an
  exponential average; ours is a true integral, so here ``kp`` is in %/cmH2O and ``ki`` in
  %/(cmH2O s)). Best = lowest mean per-breath L1 among the stable candidates.
- :func:`optimise`: a scipy optimiser (``differential_evolution`` with a vectorised population,
  then Nelder-Mead polish) on the cost::

      J = L1 + W_OVERSHOOT * overshoot/100 + W_RINGING * ring_crossings + W_EFFORT * effort

  (per-candidate means over breaths; L1 cmH2O s, overshoot % of the step, crossings count, effort =
  mean |du| per sample over inspiration / 100 %), subject to a robustness constraint on the loop
  linearised at ``u0``: linearly stable and ``Ms <= max_ms`` (default 2, which guarantees a gain
  margin >= 2 and a phase margin >= 29 deg; evaluated vectorised by :func:`loop_ms`; violations are
  penalised)
  and to ``L1 <= l1_cap`` (default: the best L1 of the grid's candidates that meet the robustness
  constraint), so the result is never worse in L1 than the constrained grid, and better in the
  combined cost.

The robustness constraint is checked on the whole plant linearised at **every** operating point of
the design (``operating_points``; behind the valve inverse with that point's loop-gain factor
:func:`~ventctl.control.tuning.feedforward_scale`), not only at the design point. When no candidate
meets it, the result says so: ``constraints_met`` is False, ``feasible`` is False and ``worst_ms`` /
``worst_operating_point`` give the least-violating candidate's figure; the gains are then the
least-violating candidate's, never a silently violating optimum.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.control.pid import PID
from ventctl.control.tuning import U0_DEFAULT_PCT, LinearPlant, feedforward_scale, loop, margins, pi_loop_ms
from ventctl.lazy import lazy_module
from ventctl.metrics import closed_loop_metrics
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import target_batch

optimize = lazy_module("scipy.optimize")

#: thesis grid range of P and I
GRID_MAX = 10.0
#: default grid points per axis
GRID_POINTS = 21
#: cost weights: per 100 % overshoot, per band crossing, per 100 % mean command step
W_OVERSHOOT, W_RINGING, W_EFFORT = 1.0, 0.1, 1.0
#: penalty per unit of sensitivity peak above the limit / per cmH2O s above the L1 cap
W_MS, W_L1CAP = 10.0, 100.0
#: cost of an unstable candidate
UNSTABLE_COST = 1e6
#: default robustness constraint on the loop linearised at u0: Ms <= 2 guarantees a gain margin >= 2
#: and a phase margin >= 29 deg
MAX_MS = 2.0
#: frequency points of the vectorised Ms
MS_FREQ_POINTS = 400
#: default search box of the optimiser: kp %/cmH2O, ki %/(cmH2O s)
KP_MAX, KI_MAX = 10.0, 40.0


@dataclass(frozen=True)
class Scenario:
    """The breaths every candidate is scored on.

    Attributes
    ----------
    R, C : float
        Lung, cmH2O/(L/s) and mL/cmH2O.
    peep : float
        cmH2O.
    pips : tuple of float
        PIP of each scored breath, cmH2O.
    ti, rr : float
        Inspiratory time s, respiratory rate 1/min.
    dt : float
        Control period, s.
    lung : LungModel, optional
        The plant's lung when it is more than the single compartment (R, C) -- e.g. an identified
        model with Rohrer resistance and circuit compliance; the robustness constraint is checked on
        this lung's whole linearised plant.
    ff_gain : float, optional
        Run every candidate behind the valve's inverse characteristic (feed-forward), with its gains
        scaled by this valve gain, (L/s)/% (the design point's): gains stay in command units.
    """

    R: float
    C: float
    peep: float = 5.0
    pips: tuple = tuple(np.linspace(15.0, 35.0, 10))
    ti: float = 1.0
    rr: float = 20.0
    dt: float = 0.03
    lung: object = None
    ff_gain: float | None = None

    @property
    def n_steps(self) -> int:
        return int(round(60.0 / self.rr / self.dt))


@dataclass(frozen=True)
class Scores:
    """Per-candidate means over the scenario's breaths (arrays of shape (n_candidates,))."""

    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    l1: np.ndarray
    overshoot: np.ndarray
    ring_crossings: np.ndarray
    effort: np.ndarray
    rise_time: np.ndarray
    stable: np.ndarray

    def row(self, i: int) -> dict:
        return {k: float(getattr(self, k)[i]) if k != "stable" else bool(self.stable[i])
                for k in ("kp", "ki", "kd", "l1", "overshoot", "ring_crossings", "effort", "rise_time", "stable")}


def evaluate(sc: Scenario, kp, ki, kd=None, valve=None, bias: float = 0.0) -> Scores:
    """Run every candidate on every breath of ``sc`` in one batch and score it.

    A candidate is unstable when any of its breaths diverged or ends inspiration still ringing
    without settling; its L1 is then inf (reported, never NaN).
    """
    kp = np.atleast_1d(np.asarray(kp, float))
    ki = np.atleast_1d(np.asarray(ki, float))
    kd = np.zeros_like(kp) if kd is None else np.atleast_1d(np.asarray(kd, float))
    kp, ki, kd = np.broadcast_arrays(kp, ki, kd)
    nc, nb = len(kp), len(sc.pips)
    lung = sc.lung if sc.lung is not None else SingleCompartment(sc.R, sc.C, P0=sc.peep)
    valve = valve or TanhValve()
    tg, uo = target_batch(sc.peep, np.tile(np.asarray(sc.pips, float), nc), sc.ti, 0.0, sc.n_steps, sc.dt)
    g = 1.0 if sc.ff_gain is None else float(sc.ff_gain)
    pid = PID(kp=g * np.repeat(kp, nb), ki=g * np.repeat(ki, nb), kd=g * np.repeat(kd, nb), dt=sc.dt, bias=bias,
              valve=valve if sc.ff_gain is not None else None)
    res = simulate_closed_loop(lung, pid, tg, uo, sc.dt, valve=valve, peep=sc.peep)
    m = closed_loop_metrics(res)
    insp = uo < 0.5
    du = np.abs(np.diff(res.u_in, axis=1, prepend=0.0))
    effort = np.where(insp, du, 0.0).sum(axis=1) / np.maximum(insp.sum(axis=1), 1) / 100.0

    def per(x):
        return np.asarray(x, float).reshape(nc, nb)

    stable = res.stable.reshape(nc, nb).all(axis=1)
    with np.errstate(invalid="ignore"):
        l1 = np.where(stable, per(m.l1).mean(axis=1), np.inf)
        return Scores(kp=kp.copy(), ki=ki.copy(), kd=kd.copy(), l1=l1,
                      overshoot=np.where(stable, per(m.overshoot).mean(axis=1), np.nan),
                      ring_crossings=np.where(stable, per(m.ring_crossings).mean(axis=1), np.nan),
                      effort=np.where(stable, per(effort).mean(axis=1), np.nan),
                      rise_time=np.where(stable, _nanmean_rows(per(m.rise_time)), np.nan),
                      stable=stable)


def _nanmean_rows(x: np.ndarray) -> np.ndarray:
    """Row means ignoring NaN (NaN for an all-NaN row, e.g. a candidate that never reaches 90 %)."""
    ok = np.isfinite(x)
    n = ok.sum(axis=1)
    return np.where(n > 0, np.where(ok, x, 0.0).sum(axis=1) / np.maximum(n, 1), np.nan)


@dataclass(frozen=True)
class SearchResult:
    """Best gains of a search, their scores and (for the optimiser) the grid reference.

    Attributes
    ----------
    method : str
    best : dict
        kp, ki, kd and their mean metrics (l1, overshoot, ring_crossings, effort, rise_time, stable).
    cost : float
        Combined cost of the best (optimiser), or its L1 (grid).
    scores : Scores or None
        Every candidate's scores (grid).
    grid_best : dict or None
        The grid's best, for comparison (optimiser).
    margins : dict
        Margins of the best on the loop linearised at ``u0`` (:class:`~ventctl.control.tuning.Margins`).
    evaluations : int
        Candidates simulated.
    constraints_met : bool
        The best's loop is stable with ``Ms <= max_ms`` on the whole plant linearised at every
        operating point checked (``operating_points``).
    worst_ms : float
        The best's largest sensitivity peak over those operating points (inf: a loop is unstable).
    worst_operating_point : float or None
        The valve command (%) where that peak is.
    operating_points : tuple of float
        The operating points the constraint was checked at, %.
    max_ms : float
        The constraint's limit.
    """

    method: str
    best: dict
    cost: float
    scores: Scores | None = None
    grid_best: dict | None = None
    margins: dict = field(default_factory=dict)
    evaluations: int = 0
    constraints_met: bool = True
    worst_ms: float = float("nan")
    worst_operating_point: float | None = None
    operating_points: tuple = ()
    max_ms: float = MAX_MS

    @property
    def feasible(self) -> bool:
        """A candidate meeting the robustness constraint was found (the same as ``constraints_met``)."""
        return self.constraints_met

    def summary(self) -> dict:
        """JSON-ready: evaluations, feasibility, worst Ms and where, the checked operating points."""
        return {"evaluations": self.evaluations, "constraints_met": self.constraints_met,
                "status": "feasible" if self.constraints_met else "infeasible",
                "max_ms": self.max_ms, "worst_ms": self.worst_ms,
                "worst_operating_point_u_in": self.worst_operating_point,
                "operating_points_checked": list(self.operating_points), "best": self.best,
                "grid_best": self.grid_best}


def grid_search(sc: Scenario, kp_values=None, ki_values=None, valve=None, u0: float | None = None,
                operating_points=None, max_ms: float = MAX_MS) -> SearchResult:
    """The thesis-style grid (default 21 x 21 over [0, 10] x [0, 10], D = 0), one batch.

    Best = the lowest L1 among the stable candidates that meet the robustness constraint at every
    operating point (``operating_points``, default ``(u0,)``); when none does, the lowest L1 overall,
    with ``constraints_met=False``.
    """
    kp_values = np.linspace(0.0, GRID_MAX, GRID_POINTS) if kp_values is None else np.asarray(kp_values, float)
    ki_values = np.linspace(0.0, GRID_MAX, GRID_POINTS) if ki_values is None else np.asarray(ki_values, float)
    KP, KI = np.meshgrid(kp_values, ki_values, indexing="ij")
    s = evaluate(sc, KP.ravel(), KI.ravel(), valve=valve)
    plants = _plants(sc, u0, operating_points, valve)
    ms, _ = worst_ms(plants, s.kp, s.ki, sc.ff_gain)
    ok = np.isfinite(s.l1) & (ms <= max_ms)
    i = int(np.argmin(np.where(ok, s.l1, np.inf))) if ok.any() else int(np.argmin(s.l1))
    return _result("grid", s.row(i), s.l1[i], plants, sc, max_ms, scores=s, evaluations=len(s.l1))


def _plants(sc: Scenario, u0, operating_points, valve) -> list:
    """The scenario's whole plant linearised at the design point ``u0`` first, then at every other
    operating point (on the rise half-way to the mean PIP); points without a linearisation (closed or
    saturated valve) are left out."""
    from ventctl.errors import VentctlError
    from ventctl.physics.plant import Plant

    lung = sc.lung if sc.lung is not None else SingleCompartment(sc.R, sc.C, P0=sc.peep)
    plant = Plant(lung, valve or TanhValve(), peep=sc.peep)
    p_mid = sc.peep + 0.5 * (float(np.mean(sc.pips)) - sc.peep)
    u_design = U0_DEFAULT_PCT if u0 is None else float(u0)
    pts = [u_design] + [float(u) for u in (operating_points or ()) if float(u) != u_design]
    out = []
    for u in pts:
        try:
            out.append(LinearPlant.from_plant(plant, u, p_mid, sc.dt))
        except VentctlError:
            if u == u_design:
                raise
    return out


def worst_ms(plants: list, kp, ki, ff_gain: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised over candidates: the largest sensitivity peak over the linearised plants (inf where a
    loop is unstable or a gain negative) and the index of the plant where it is. Behind the valve
    inverse (``ff_gain``, (L/s)/%), each plant's loop carries its factor ``ff_gain / g(u0)``."""
    kp, ki = np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(ki, float))
    rows = []
    for lp in plants:
        stable, ms = pi_loop_ms(lp, kp, ki, MS_FREQ_POINTS, feedforward_scale(lp, ff_gain))
        rows.append(np.where(stable & (kp >= 0) & (ki >= 0), ms, np.inf))
    M = np.vstack(rows)
    return M.max(axis=0), M.argmax(axis=0)


def _result(method, best, J, plants, sc, max_ms, **kw) -> SearchResult:
    ms, j = worst_ms(plants, [best["kp"]], [best["ki"]], sc.ff_gain)
    lp = plants[int(j[0])]
    m = margins(loop(best["kp"], best["ki"], best.get("kd", 0.0), lp, scale=feedforward_scale(lp, sc.ff_gain)))
    met = bool(np.isfinite(best["l1"]) and ms[0] <= max_ms)
    return SearchResult(method=method, best=best, cost=float(J), margins=m.to_dict(), constraints_met=met,
                        worst_ms=float(ms[0]), worst_operating_point=float(lp.op.u0),
                        operating_points=tuple(float(p.op.u0) for p in plants), max_ms=max_ms, **kw)


def cost(s: Scores, margin_pen: np.ndarray | None = None, l1_cap: float = np.inf) -> np.ndarray:
    """Combined cost of scored candidates (see the module docstring)."""
    with np.errstate(invalid="ignore"):
        J = (s.l1 + W_OVERSHOOT * s.overshoot / 100.0 + W_RINGING * s.ring_crossings + W_EFFORT * s.effort
             + W_L1CAP * np.maximum(s.l1 - l1_cap, 0.0))
    if margin_pen is not None:
        J = J + margin_pen
    return np.where(s.stable & np.isfinite(J), J, UNSTABLE_COST)


def loop_ms(plant: LinearPlant, kp, ki, n_freq: int = MS_FREQ_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised over candidates: (stable, Ms) of the sampled PI loop on the linearised whole plant
    (:func:`ventctl.control.tuning.pi_loop_ms`, the same loop as :func:`ventctl.control.tuning.loop`)."""
    return pi_loop_ms(plant, kp, ki, n_freq)


def _margin_penalty(plants: list, kp, ki, max_ms: float, ff_gain: float | None = None) -> np.ndarray:
    ms, _ = worst_ms(plants, kp, ki, ff_gain)
    return np.where(np.isfinite(ms), W_MS * np.maximum(ms - max_ms, 0.0), UNSTABLE_COST)


def optimise(sc: Scenario, grid: SearchResult | None = None, valve=None, u0: float | None = None,
             max_ms: float = MAX_MS, l1_cap: float | None = None,
             bounds=((0.0, KP_MAX), (0.0, KI_MAX)), maxiter: int = 15, popsize: int = 12,
             seed: int = 0, polish_iter: int = 60, operating_points=None) -> SearchResult:
    """Minimise the combined cost over (kp, ki) subject to the robustness constraint at every operating
    point; see the module docstring.

    ``grid`` (default: run :func:`grid_search` with the same operating points) provides the start and
    the L1 cap: when its best meets the constraint, the result's L1 never exceeds it. The returned best
    is the lowest-cost candidate that meets the constraint; when none does, the least-violating one,
    with ``constraints_met=False`` (infeasible) and its worst Ms.
    """
    grid = grid or grid_search(sc, valve=valve, u0=u0, operating_points=operating_points, max_ms=max_ms)
    cap = (grid.best["l1"] if grid.constraints_met else np.inf) if l1_cap is None else l1_cap
    plants = _plants(sc, u0, operating_points, valve)
    n_eval = [0]

    def batch_cost(X):
        X = np.atleast_2d(X)
        kp, ki = X[:, 0], X[:, 1]
        s = evaluate(sc, kp, ki, valve=valve)
        n_eval[0] += len(kp)
        return cost(s, _margin_penalty(plants, kp, ki, max_ms, sc.ff_gain), cap)

    x_grid = np.array([grid.best["kp"], grid.best["ki"]])
    de = optimize.differential_evolution(lambda X: batch_cost(X.T), bounds, vectorized=True, updating="deferred",
                                         maxiter=maxiter, popsize=popsize, seed=seed, polish=False,
                                         x0=np.clip(x_grid, [b[0] for b in bounds], [b[1] for b in bounds]), tol=1e-4)
    nm = optimize.minimize(lambda x: float(batch_cost(x[None, :])[0]), de.x, method="Nelder-Mead",
                           bounds=bounds, options={"xatol": 1e-3, "fatol": 1e-4, "maxiter": polish_iter})
    cands = np.array([x_grid, de.x, nm.x])
    s = evaluate(sc, cands[:, 0], cands[:, 1], valve=valve)
    ms, _ = worst_ms(plants, cands[:, 0], cands[:, 1], sc.ff_gain)
    J = cost(s, None, cap)
    feasible = np.isfinite(s.l1) & (ms <= max_ms) & (s.l1 <= cap + 1e-12)
    if feasible.any():
        i = int(np.argmin(np.where(feasible, J, np.inf)))
    else:   # infeasible: the least-violating stable candidate (its worst Ms is reported)
        i = int(np.argmin(np.where(np.isfinite(s.l1), ms, np.inf)))
    return _result("search", s.row(i), J[i], plants, sc, max_ms, grid_best=grid.best,
                   evaluations=n_eval[0] + grid.evaluations + 3)
