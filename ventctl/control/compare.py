"""MPC versus PID on the same plants and breaths, as data (issue 6).

For every lung setting (the 9 QuickLung settings R in {5, 20, 50} cmH2O/(L/s) x C in {10, 20, 50}
mL/cmH2O by default) both controllers run the same breath train (PIP 15, 25, 35 cmH2O, ...) on the same
simulated plant (:func:`ventctl.sim.closed_loop.simulate_closed_loop`: linear lung + tanh valve +
exhalation limb). The comparison is fair: both controllers know the same lung *model* (the nominal
SingleCompartment(R, C)), and both run behind the same feed-forward through the valve's inverse
characteristic (the MPC decides a valve flow, the PID's output is a flow too). The PID is tuned by the
project's own optimiser (:func:`tune_pid_search`: :func:`ventctl.control.search.optimise` on the
nonlinear model plant, Ms <= 2 at every operating point); ``pid_tuning="grid"`` keeps the thesis-style
grid over (kp, ki, bias) without feed-forward, tuned on the simulated plant itself
(:func:`tune_pid_grid`), for reference. The plant is the model's own lung (``mismatch=None``) or a
deliberately wrong one (resistance and compliance errors and a leak neither controller's model has).

The step metrics come from :mod:`ventctl.metrics`, plus what a constrained controller adds
(:func:`loop_metrics`: plateau error at the end of inspiration, control effort, pressure-limit excess,
rate-limit violations).

Units: pressure cmH2O, flow L/s, u_in %, time s, R cmH2O/(L/s), C mL/cmH2O.
"""

from __future__ import annotations

import functools
import time
from dataclasses import dataclass, field

import numpy as np

from ventctl import metrics
from ventctl.control.mpc import PRESSURE_MARGIN_CMH2O, MPCStats, PressureMPC
from ventctl.control.pid import PID
from ventctl.defaults import DT_S, PEEP_CMH2O, RR_PER_MIN, TI_S
from ventctl.metrics import MetricsBatch
from ventctl.physics.effects import Leak
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.sim.closed_loop import ClosedLoopResult, simulate_closed_loop
from ventctl.sim.waveform import BreathTarget, target_batch

#: window at the end of inspiration over which the plateau error is measured, s (shorter than
#: ``ventctl.metrics``' sse window, half the plateau, which a flow-limited rise at C = 50 mL/cmH2O and
#: PIP 35 cmH2O still overlaps)
PLATEAU_WINDOW_S = 0.15
#: the IngMar QuickLung's 9 settings, (R cmH2O/(L/s), C mL/cmH2O)
QUICKLUNG_SETTINGS = tuple((r, c) for r in (5.0, 20.0, 50.0) for c in (10.0, 20.0, 50.0))
#: PIPs of the breath train each setting runs, cmH2O
PIPS_DEFAULT = (15.0, 25.0, 35.0, 15.0, 25.0, 35.0)
#: default control period, s
DT_DEFAULT = DT_S
#: default PID grid: kp %/cmH2O, ki %/(cmH2O s), bias %
PID_GRID_KP = (0.5, 1.0, 2.0, 4.0, 8.0)
PID_GRID_KI = (5.0, 10.0, 20.0, 40.0, 80.0, 160.0)
PID_GRID_BIAS = (0.0, 30.0)
#: default plant mismatch: plant R and C as multiples of the model's, and a leak conductance G
#: (L/s/cmH2O; 1/300 leaks 0.1 L/s = 6 L/min at 30 cmH2O, inside the ISO test range of 3-10 L/min)
MISMATCH_DEFAULT = {"R_factor": 1.3, "C_factor": 0.8, "G": 1.0 / 300.0}
#: tolerance on the flow-rate limit when counting violations, L/s
RATE_TOL_LPS = 1e-6
#: design point (valve command, %) of the search-tuned PID and the operating points its Ms <= 2
#: constraint is checked at
PID_DESIGN_POINT_PCT = 40.0
PID_OPERATING_POINTS_PCT = (35.0, 40.0, 45.0)
#: PIP levels the search-tuned PID is scored on, cmH2O
PID_SEARCH_PIPS = (15.0, 25.0, 35.0)
#: optimiser budget of the search-tuned PID (differential-evolution iterations, population, polish)
PID_SEARCH_BUDGET = {"maxiter": 8, "popsize": 8, "polish_iter": 30}


def breath_train(pips, dt: float = DT_DEFAULT, peep: float = PEEP_CMH2O, ti: float = TI_S, rr: float = RR_PER_MIN,
                 ramp: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Consecutive breaths with the given PIPs (cmH2O) as one row: ``(target, u_out)``, each (1, n_steps)."""
    nb = BreathTarget(peep, 0.0, ti, rr, ramp).n_steps(dt)
    tg, uo = target_batch(peep, np.asarray(pips, dtype=float), ti, ramp, nb, dt)
    return tg.reshape(1, -1), uo.reshape(1, -1)


def inspirations(u_out_row: np.ndarray) -> list[tuple[int, int]]:
    """(start, stop) sample indices of every inspiration (u_out = 0) of one row."""
    a = np.asarray(u_out_row) < 0.5
    starts = np.flatnonzero(a & ~np.r_[False, a[:-1]])
    stops = np.flatnonzero(a & ~np.r_[a[1:], False]) + 1
    return list(zip(starts.tolist(), stops.tolist()))


@dataclass(frozen=True)
class LoopMetrics:
    """Per-breath figures of one loop's breath train.

    Attributes
    ----------
    steps : ventctl.metrics.MetricsBatch
        The standard step-response metrics of every breath (l1 cmH2O s, overshoot % of PIP - PEEP,
        rise_time s, sse cmH2O, ring_crossings, ring_ptp cmH2O, ...; see :mod:`ventctl.metrics`).
    effort : ndarray
        Total variation of u_in over each inspiration, %.
    plateau_error : ndarray
        ``|mean p - PIP|`` over the last ``PLATEAU_WINDOW_S`` of each inspiration, cmH2O.
    max_pressure : ndarray
        Highest airway pressure of each inspiration, cmH2O.
    limit_excess : ndarray
        ``max(p - (PIP + margin), 0)`` of each inspiration, cmH2O.
    rate_violations : ndarray of int
        Samples of each inspiration whose valve-flow change exceeds the rate limit.
    """

    steps: MetricsBatch
    plateau_error: np.ndarray
    effort: np.ndarray
    max_pressure: np.ndarray
    limit_excess: np.ndarray
    rate_violations: np.ndarray


def loop_metrics(res: ClosedLoopResult, breath_steps: int, row: int = 0, margin: float = PRESSURE_MARGIN_CMH2O,
                 rate_step: float | None = None, valve=None) -> LoopMetrics:
    """Metrics of one loop whose row is a train of breaths of ``breath_steps`` samples each, each
    starting at its inspiration onset (as made by :func:`breath_train`).

    ``margin`` (cmH2O) sets the pressure limit PIP + margin; ``rate_step`` (L/s per sample) the flow
    rate limit whose violations are counted (through ``valve``'s flow of the applied command).
    """
    valve = valve or TanhValve()
    nb = res.pressure.shape[1] // breath_steps
    shape = (nb, breath_steps)
    p = res.pressure[row, :nb * breath_steps].reshape(shape)
    tg = res.target[row, :nb * breath_steps].reshape(shape)
    insp = (res.phase[row, :nb * breath_steps] < 0.5).reshape(shape)
    u = res.u_in[row, :nb * breath_steps].reshape(shape)
    steps = metrics.breath_metrics(p, tg, insp, res.dt)
    pip = np.max(np.where(insp, tg, -np.inf), axis=1)
    p_insp = np.where(insp, p, -np.inf)
    du = np.where(insp[:, 1:], np.abs(np.diff(u, axis=1)), 0.0)
    # flow change of every inspiratory sample against the sample before it (across the breath boundary too)
    q = valve.flow(res.u_in[row, :nb * breath_steps])
    dq = np.abs(np.diff(np.r_[q[0], q])).reshape(shape)
    rate_v = (((dq > rate_step + RATE_TOL_LPS) & insp).sum(axis=1) if rate_step is not None
              else np.zeros(nb, int))
    n_plat = max(1, int(round(PLATEAU_WINDOW_S / res.dt)))
    plat = np.array([abs(p[i, np.flatnonzero(insp[i])[-n_plat:]].mean() - pip[i]) for i in range(nb)])
    return LoopMetrics(steps=steps, plateau_error=plat, effort=du.sum(axis=1), max_pressure=p_insp.max(axis=1),
                       limit_excess=np.maximum(p_insp.max(axis=1) - pip - margin, 0.0), rate_violations=rate_v)


def tune_pid_grid(plant, target: np.ndarray, u_out: np.ndarray, dt: float, *, valve=None,
                  kp=PID_GRID_KP, ki=PID_GRID_KI, bias=PID_GRID_BIAS) -> tuple[PID, float]:
    """PID (D = 0) with the least mean per-breath L1 loss on ``plant`` over the grid; returns
    ``(pid, l1)``. All grid points run as one batch of the closed-loop simulator."""
    KP, KI, BI = (a.ravel() for a in np.meshgrid(kp, ki, bias, indexing="ij"))
    n = KP.size
    tg = np.repeat(np.atleast_2d(target), n, axis=0)
    uo = np.repeat(np.atleast_2d(u_out), n, axis=0)
    pid = PID(kp=KP, ki=KI, kd=0.0, dt=dt, bias=BI)
    res = simulate_closed_loop(plant, pid, tg, uo, dt, valve=valve)
    insp = uo < 0.5
    n_breaths = len(inspirations(uo[0]))
    l1 = np.where(res.stable, np.nansum(np.abs(tg - res.pressure) * insp, axis=1) * dt / n_breaths, np.inf)
    b = int(np.argmin(l1))
    return PID(kp=float(KP[b]), ki=float(KI[b]), kd=0.0, dt=dt, bias=float(BI[b])), float(l1[b])


def tune_pid_search(model, dt: float = DT_DEFAULT, *, valve=None, peep: float = PEEP_CMH2O, ti: float = TI_S,
                    rr: float = RR_PER_MIN, pips=PID_SEARCH_PIPS, u0: float = PID_DESIGN_POINT_PCT,
                    operating_points=PID_OPERATING_POINTS_PCT, **budget):
    """PI (D = 0) behind the valve's inverse, tuned by the project's optimiser on the lung ``model``
    (:func:`ventctl.control.search.optimise`: L1 + overshoot + ringing + effort, Ms <= 2 on the whole
    plant at every operating point). Returns ``(pid, SearchResult)``; the PID's gains are in the flow
    domain (command gains times the valve gain at ``u0``, (L/s)/%)."""
    from ventctl.control import search, tuning

    valve = valve or TanhValve()
    g = float(valve.gain(u0))
    sc = search.Scenario(R=float(model.params.get("R", np.nan)), C=float(model.params.get("C", np.nan)), peep=peep,
                         pips=tuple(pips), ti=ti, rr=rr, dt=dt, lung=model, ff_gain=g)
    res = search.optimise(sc, valve=valve, u0=u0, operating_points=operating_points,
                          **{**PID_SEARCH_BUDGET, **budget})
    pid = tuning.make_pid({"kp": res.best["kp"], "ki": res.best["ki"]}, dt, g, valve)
    return pid, res


@functools.lru_cache(maxsize=32)
def _search_tuned(R: float, C: float, dt: float, rr: float, valve) -> tuple:
    """:func:`tune_pid_search` on SingleCompartment(R, C), once per setting (the nominal and the
    mismatched case share it: the PID, like the MPC, knows only the model)."""
    pid, res = tune_pid_search(SingleCompartment(R, C), dt, valve=valve, rr=rr)
    return pid, res.summary()


@dataclass(frozen=True)
class SettingComparison:
    """One lung setting: both controllers' runs and metrics.

    Attributes
    ----------
    R, C : float
        Setting of the plant's nominal lung (the MPC's model), cmH2O/(L/s) and mL/cmH2O.
    plant : object
        The simulated lung (the nominal one, or the mismatched one).
    pid : PID
        The tuned PID.
    mpc_result, pid_result : ClosedLoopResult
    mpc_metrics, pid_metrics : LoopMetrics
    mpc_stats : MPCStats
        Fallback counts and timings of the MPC.
    mpc_wall_time : float
        Wall time of the MPC's closed-loop run, s.
    """

    R: float
    C: float
    plant: object
    pid: PID
    mpc_result: ClosedLoopResult
    pid_result: ClosedLoopResult
    mpc_metrics: LoopMetrics
    pid_metrics: LoopMetrics
    mpc_stats: MPCStats
    mpc_wall_time: float
    pid_tuning: str = "search"
    pid_search: dict | None = None

    def row(self) -> dict:
        """Means over the breaths (maxima for pressures and violations), both controllers. The PID's
        gains: flow domain ((L/s)/cmH2O, (L/s)/(cmH2O s)) with feed-forward, else command domain."""
        d = {"R": self.R, "C": self.C, "pid_tuning": self.pid_tuning, "pid_feedforward": self.pid.valve is not None,
             "pid_kp": float(self.pid.kp), "pid_ki": float(self.pid.ki), "pid_bias": float(self.pid.bias)}
        if self.pid_search is not None:
            d |= {"pid_constraints_met": self.pid_search["constraints_met"], "pid_worst_ms": self.pid_search["worst_ms"]}
        for tag, m in (("mpc", self.mpc_metrics), ("pid", self.pid_metrics)):
            st = m.steps
            d |= {f"{tag}_l1": float(np.mean(st.l1)), f"{tag}_overshoot_pct": float(np.max(st.overshoot)),
                  f"{tag}_rise_time": _nanmean(st.rise_time), f"{tag}_plateau_error": float(m.plateau_error.max()),
                  f"{tag}_ring_crossings": int(np.sum(st.ring_crossings)), f"{tag}_ring_ptp": _nanmean(st.ring_ptp),
                  f"{tag}_effort": float(m.effort.mean()), f"{tag}_max_pressure": float(m.max_pressure.max()),
                  f"{tag}_limit_excess": float(m.limit_excess.max()),
                  f"{tag}_rate_violations": int(m.rate_violations.sum())}
        d["mpc_fallbacks"] = int(self.mpc_stats.fallbacks.sum())
        d["mpc_solves"] = int(self.mpc_stats.solves.sum())
        d["mpc_wins_l1"] = bool(d["mpc_l1"] < d["pid_l1"])
        return d


@dataclass(frozen=True)
class Comparison:
    """MPC vs PID over several lung settings.

    Attributes
    ----------
    settings : list of SettingComparison
    dt : float
        Control period, s.
    mismatch : dict or None
        Plant mismatch used (None: the MPC's model is the plant's lung).
    mpc_config : dict
        Keyword arguments the MPCs were built with.
    """

    settings: list
    dt: float
    mismatch: dict | None
    mpc_config: dict = field(default_factory=dict)

    def table(self) -> list[dict]:
        """One row per setting (see :meth:`SettingComparison.row`)."""
        return [s.row() for s in self.settings]

    @property
    def mpc_wins(self) -> int:
        """Settings where the MPC's mean L1 loss is below the PID's."""
        return sum(r["mpc_wins_l1"] for r in self.table())

    def timing(self) -> dict:
        """Per-step (wall and thread CPU) and per-solve time distributions over every MPC run, ms."""
        steps = np.concatenate([s.mpc_stats.step_times for s in self.settings])
        solves = np.concatenate([s.mpc_stats.solve_times for s in self.settings])
        cpu = np.concatenate([s.mpc_stats.step_cpu_times for s in self.settings])
        return MPCStats(np.zeros(1), np.zeros(1), np.zeros(1), {}, solves, steps, np.zeros(1), cpu).timing_summary()


def _nanmean(v) -> float:
    v = np.asarray(v, dtype=float)
    return float(np.nanmean(v)) if np.isfinite(v).any() else float("nan")


def mismatched_plant(R: float, C: float, mismatch: dict | None):
    """The simulated lung for a model (R, C): the same lung, or one with the ``mismatch`` factors and leak."""
    if mismatch is None:
        return SingleCompartment(R, C)
    m = {**MISMATCH_DEFAULT, **mismatch}
    plant = SingleCompartment(R * m["R_factor"], C * m["C_factor"])
    return plant + Leak(G=m["G"]) if m["G"] > 0 else plant


def compare_setting(R: float, C: float, target: np.ndarray, u_out: np.ndarray, dt: float = DT_DEFAULT, *,
                    mismatch: dict | None = None, mpc_kwargs: dict | None = None, pid: PID | None = None,
                    valve=None, rr: float = RR_PER_MIN, pid_tuning: str = "search") -> SettingComparison:
    """Run the tuned PID (or ``pid``) and the MPC (model: SingleCompartment(R, C)) on the plant of one
    setting. ``pid_tuning``: ``"search"`` (the optimiser on the model, behind the valve inverse: the
    same information and feed-forward as the MPC) or ``"grid"`` (the thesis grid on the plant itself,
    no feed-forward)."""
    valve = valve or TanhValve()
    plant = mismatched_plant(R, C, mismatch)
    found, label = None, pid_tuning if pid is None else "given"
    if pid is None and pid_tuning == "search":
        pid, found = _search_tuned(float(R), float(C), float(dt), float(rr), valve)
    elif pid is None and pid_tuning == "grid":
        pid, _ = tune_pid_grid(plant, target, u_out, dt, valve=valve)
    elif pid is None:
        raise ValueError(f"pid_tuning must be 'search' or 'grid', not {pid_tuning!r}")
    kw = dict(mpc_kwargs or {})
    mpc = PressureMPC(SingleCompartment(R, C), dt, target=target, u_out=u_out, valve=valve, **kw)
    t0 = time.perf_counter()
    res_mpc = simulate_closed_loop(plant, mpc, target, u_out, dt, valve=valve)
    wall = time.perf_counter() - t0
    res_pid = simulate_closed_loop(plant, pid, target, u_out, dt, valve=valve)
    margin = mpc.pressure_margin
    n_breath = BreathTarget(rr=rr).n_steps(dt)
    return SettingComparison(R=R, C=C, plant=plant, pid=pid, mpc_result=res_mpc, pid_result=res_pid,
                             mpc_metrics=loop_metrics(res_mpc, n_breath, margin=margin, rate_step=mpc.qp.rate_step, valve=valve),
                             pid_metrics=loop_metrics(res_pid, n_breath, margin=margin, rate_step=mpc.qp.rate_step, valve=valve),
                             mpc_stats=mpc.stats(), mpc_wall_time=wall,
                             pid_tuning=label,
                             pid_search=found)


def compare_mpc_pid(settings=QUICKLUNG_SETTINGS, pips=PIPS_DEFAULT, dt: float = DT_DEFAULT, *,
                    mismatch: dict | None = None, mpc_kwargs: dict | None = None, peep: float = PEEP_CMH2O,
                    ti: float = TI_S, rr: float = RR_PER_MIN, ramp: float = 0.0, pid_tuning: str = "search") -> Comparison:
    """MPC vs tuned PID (``pid_tuning``, see :func:`compare_setting`) at every (R, C) of ``settings`` on
    the breath train ``pips`` (cmH2O)."""
    target, u_out = breath_train(pips, dt, peep, ti, rr, ramp)
    out = [compare_setting(R, C, target, u_out, dt, mismatch=mismatch, mpc_kwargs=mpc_kwargs, rr=rr,
                           pid_tuning=pid_tuning) for R, C in settings]
    return Comparison(settings=out, dt=dt, mismatch=None if mismatch is None else {**MISMATCH_DEFAULT, **mismatch},
                      mpc_config=dict(mpc_kwargs or {}))
