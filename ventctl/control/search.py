"""Search tuning: many PID candidates at once on the nonlinear plant (tanh valve + lung).

Every candidate runs the same set of target breaths; candidates x breaths form one flat batch of
:func:`~ventctl.sim.closed_loop.simulate_closed_loop` (one array update per time step for all of
them), scored per breath by :mod:`ventctl.metrics` and averaged per candidate.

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
  and to ``L1 <= l1_cap`` (default: the grid's best L1), so the result is never worse in L1 than
  the grid, and better in the combined cost. The grid's best is always a feasible start.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.control.pid import PID
from ventctl.control.tuning import U0_DEFAULT_PCT, LinearPlant, analyse, pi_loop_ms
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
        The best's linearised loop is stable with ``Ms <= max_ms`` (False e.g. when only the grid's
        best reaches the L1 cap and its loop linearised at u0 is unstable: the nonlinear loop is then
        held stable by valve saturation, not by margins).
    """

    method: str
    best: dict
    cost: float
    scores: Scores | None = None
    grid_best: dict | None = None
    margins: dict = field(default_factory=dict)
    evaluations: int = 0
    constraints_met: bool = True


def grid_search(sc: Scenario, kp_values=None, ki_values=None, valve=None, u0: float | None = None) -> SearchResult:
    """The thesis-style grid (default 21 x 21 over [0, 10] x [0, 10], D = 0), one batch."""
    kp_values = np.linspace(0.0, GRID_MAX, GRID_POINTS) if kp_values is None else np.asarray(kp_values, float)
    ki_values = np.linspace(0.0, GRID_MAX, GRID_POINTS) if ki_values is None else np.asarray(ki_values, float)
    KP, KI = np.meshgrid(kp_values, ki_values, indexing="ij")
    s = evaluate(sc, KP.ravel(), KI.ravel(), valve=valve)
    i = int(np.argmin(s.l1))
    best = s.row(i)
    plant = _plant(sc, u0, valve)
    met = bool(_margin_penalty(plant, [best["kp"]], [best["ki"]], MAX_MS)[0] == 0.0)
    return SearchResult(method="grid", best=best, cost=best["l1"], scores=s, margins=_margins(best, plant),
                        evaluations=len(s.l1), constraints_met=met)


def _plant(sc: Scenario, u0, valve) -> LinearPlant:
    """The scenario's whole plant linearised at ``u0`` on the rise half-way to the mean PIP."""
    from ventctl.physics.plant import Plant

    lung = sc.lung if sc.lung is not None else SingleCompartment(sc.R, sc.C, P0=sc.peep)
    p_mid = sc.peep + 0.5 * (float(np.mean(sc.pips)) - sc.peep)
    return LinearPlant.from_plant(Plant(lung, valve), U0_DEFAULT_PCT if u0 is None else u0, p_mid, sc.dt)


def _margins(best: dict, plant: LinearPlant) -> dict:
    m, _ = analyse(best["kp"], best["ki"], best.get("kd", 0.0), plant)
    return m.to_dict()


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


def _margin_penalty(plant: LinearPlant, kp, ki, max_ms: float) -> np.ndarray:
    stable, ms = loop_ms(plant, kp, ki)
    bad = ~stable | (np.asarray(kp) < 0) | (np.asarray(ki) < 0)
    return np.where(bad, UNSTABLE_COST, W_MS * np.maximum(ms - max_ms, 0.0))


def optimise(sc: Scenario, grid: SearchResult | None = None, valve=None, u0: float | None = None,
             max_ms: float = MAX_MS, l1_cap: float | None = None,
             bounds=((0.0, KP_MAX), (0.0, KI_MAX)), maxiter: int = 15, popsize: int = 12,
             seed: int = 0, polish_iter: int = 60) -> SearchResult:
    """Minimise the combined cost over (kp, ki) with margin constraints; see the module docstring.

    ``grid`` (default: run :func:`grid_search`) provides the L1 cap and a feasible start: the result's
    L1 never exceeds the grid's best L1 (it is returned unchanged if nothing better is found).
    Margins of the loop linearised at ``u0`` are only a penalty: the nonlinear loop decides.
    """
    grid = grid or grid_search(sc, valve=valve, u0=u0)
    cap = grid.best["l1"] if l1_cap is None else l1_cap
    plant = _plant(sc, u0, valve)
    n_eval = [0]

    def batch_cost(X):
        X = np.atleast_2d(X)
        kp, ki = X[:, 0], X[:, 1]
        s = evaluate(sc, kp, ki, valve=valve)
        n_eval[0] += len(kp)
        return cost(s, _margin_penalty(plant, kp, ki, max_ms), cap)

    x_grid = np.array([grid.best["kp"], grid.best["ki"]])
    de = optimize.differential_evolution(lambda X: batch_cost(X.T), bounds, vectorized=True, updating="deferred",
                                         maxiter=maxiter, popsize=popsize, seed=seed, polish=False,
                                         x0=np.clip(x_grid, [b[0] for b in bounds], [b[1] for b in bounds]), tol=1e-4)
    nm = optimize.minimize(lambda x: float(batch_cost(x[None, :])[0]), de.x, method="Nelder-Mead",
                           bounds=bounds, options={"xatol": 1e-3, "fatol": 1e-4, "maxiter": polish_iter})
    cands = np.array([x_grid, de.x, nm.x])
    s = evaluate(sc, cands[:, 0], cands[:, 1], valve=valve)
    J = cost(s, _margin_penalty(plant, cands[:, 0], cands[:, 1], max_ms), cap)
    ok = s.l1 <= cap + 1e-12
    J = np.where(ok, J, np.inf)
    i = int(np.argmin(J))
    best = s.row(i)
    pen = _margin_penalty(plant, cands[i:i + 1, 0], cands[i:i + 1, 1], max_ms)[0]
    return SearchResult(method="search", best=best, cost=float(J[i]), grid_best=grid.best,
                        margins=_margins(best, plant), evaluations=n_eval[0] + grid.evaluations + 3,
                        constraints_met=bool(pen == 0.0))
