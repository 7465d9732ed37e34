"""``ventctl evaluate``: a whole design, from its spec to its verdict, as a pure function returning data.

Pipeline (one way)::

    spec ─▶ data (replays) ─▶ lung (given, or identified + diagnosed) ─▶ open-loop test on the data
         ─▶ plant linearised at the operating points ─▶ controller (given or tuned) ─▶ margins
         ─▶ closed-loop simulation on the target breaths ─▶ metrics ─▶ predicted vs measured
         ─▶ requirements (PASS/FAIL)

Nothing here prints or writes: :mod:`ventctl.report.evaluation` renders the result, the CLI prints it.
Deterministic: the same spec and data give the same numbers (seeded noise, no wall-clock budgets).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ventctl.datapaths import PROJECT_ROOT
from ventctl.errors import SpecError, VentctlError
from ventctl.identify.fit import fit_single_compartment
from ventctl.io import read_replay, read_replays
from ventctl.metrics import closed_loop_metrics, replay_metrics
from ventctl.physics.lung import LungModel
from ventctl.physics.valve import TableValve, TanhValve, ValveDynamics
from ventctl.replay import Replay
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.openloop import simulate_command_driven, simulate_flow_driven
from ventctl.sim.waveform import BreathTarget, target_batch
from ventctl.spec import DesignSpec, load_spec

#: the design ``ventctl evaluate`` runs when no spec is given
DEFAULT_SPEC = PROJECT_ROOT / "designs" / "default.yaml"
#: sensor noise of the simulated closed loop, cmH2O (seeded: results stay deterministic)
SIM_NOISE_CMH2O = 0.1
#: seed of the simulated sensor noise
SIM_SEED = 0
#: summary metrics compared between prediction and measurement
COMPARED_METRICS = ("rise_time", "overshoot", "settling_5", "ring_crossings", "l1", "sse")


# ---------------------------------------------------------------------------------- results
@dataclass(frozen=True)
class OpenLoopRow:
    """Open-loop test of one replay with the design's lung model.

    Attributes
    ----------
    name : str
        File name of the replay.
    R_label, C_label : float or None
        Labelled resistance cmH2O/(L/s) and compliance mL/cmH2O.
    R_fit, C_fit, P0_fit : float
        Single-compartment parameters identified on this replay (flow-driven linear fit),
        cmH2O/(L/s), mL/cmH2O, cmH2O.
    fit_mae : float
        MAE of that flow-driven fit, cmH2O.
    mode : str
        How the open-loop replay was driven: ``"command"`` (recorded u_in through the valve) or
        ``"flow"`` (recorded flow).
    mae, mae_inspiration : float
        Open-loop MAE of the fitted model over the whole record and over inspiration, cmH2O.
    breaths : int
        Number of breaths.
    """

    name: str
    R_label: float | None
    C_label: float | None
    R_fit: float
    C_fit: float
    P0_fit: float
    fit_mae: float
    mode: str
    mae: float
    mae_inspiration: float
    breaths: int


@dataclass(frozen=True)
class Requirement:
    """One requirement of the spec, checked on the evaluated design."""

    name: str
    limit: float
    value: float | None
    unit: str
    passed: bool
    detail: str = ""


@dataclass
class Evaluation:
    """Everything ``ventctl evaluate`` found. ``to_dict()`` gives the JSON (stable keys);
    ``artefacts`` holds arrays for the figures (not part of the JSON)."""

    spec_name: str
    spec_path: str
    lung: dict
    diagnosis: dict | None
    open_loop: list
    operating_points: list
    controller: dict
    closed_loop: dict
    comparison: list
    requirements: list
    artefacts: dict = field(default_factory=dict, repr=False)

    @property
    def passed(self) -> bool:
        return all(r.passed for r in self.requirements)

    def to_dict(self) -> dict:
        return _clean({
            "spec": {"name": self.spec_name, "path": self.spec_path},
            "lung": self.lung,
            "diagnosis": self.diagnosis,
            "open_loop": [asdict(r) for r in self.open_loop],
            "operating_points": self.operating_points,
            "controller": self.controller,
            "closed_loop": self.closed_loop,
            "comparison": self.comparison,
            "requirements": [asdict(r) for r in self.requirements],
            "passed": self.passed,
        })


def _clean(x):
    """JSON-ready: numpy scalars to Python, NaN/inf to None, tuples to lists."""
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_clean(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.ndarray):
        return _clean(x.tolist())
    return x


# ---------------------------------------------------------------------------------- stages
def open_loop_row(replay: Replay, model=None, valve=None, r_exhale: float | None = None) -> OpenLoopRow:
    """Fit the single compartment to ``replay`` and run the open-loop test with ``model`` (default:
    that fit) -- command-driven when the replay carries u_in, else flow-driven."""
    fit = fit_single_compartment(replay)
    lung = model if model is not None else fit.model
    kw = {} if r_exhale is None else {"r_exhale": r_exhale}
    if replay.u_in is not None:
        sim = simulate_command_driven(lung, replay, valve=valve, **kw)
    else:
        sim = simulate_flow_driven(lung, replay)
    return OpenLoopRow(name=Path(replay.path).name if replay.path else replay.meta.source,
                       R_label=replay.meta.R, C_label=replay.meta.C, R_fit=fit.params["R"],
                       C_fit=fit.params["C"], P0_fit=fit.params["P0"], fit_mae=fit.mae, mode=sim.mode,
                       mae=sim.mae, mae_inspiration=sim.mae_inspiration, breaths=len(replay.breaths()))


def make_valve(spec: DesignSpec):
    """The spec's valve object."""
    v = spec.valve
    base = TanhValve() if v.type == "tanh" else TableValve.from_csv()
    if v.time_constant > 0 or v.dead_time > 0:
        return ValveDynamics(base, tau=max(v.time_constant, 1e-6), dead_time=v.dead_time)
    return base


def identify_lung(spec: DesignSpec) -> tuple[LungModel, dict, dict | None, Replay | None]:
    """The design's lung: from its parameters, or identified from ``lung.fit_from``.

    Returns ``(model, lung_info, diagnosis, replay)``.
    """
    ls = spec.lung
    chain = "+".join([ls.model, *ls.add])
    if ls.fit_from is None:
        model = LungModel.from_chain(chain, ls.params)
        return model, {"model": model.name, "source": "spec", "params": dict(model.params)}, None, None
    replay = read_replay(spec.resolve(ls.fit_from))
    if chain != "single_compartment":
        raise SpecError(f"{spec.path}: lung.fit_from identifies the single compartment only (model {chain!r})")
    result = fit_single_compartment(replay)
    info = {"model": result.model.name, "source": f"fit:{Path(replay.path).name}",
            "params": dict(result.params), "stderr": dict(result.stderr), "mode": result.mode,
            "fit_mae": result.mae, "fit_rmse": result.rmse, "fit_mae_inspiration": result.mae_inspiration,
            "warnings": list(result.warnings)}
    diagnosis = None
    return result.model, info, diagnosis, replay


def effective_rc(lung: LungModel, flow: float) -> tuple[float, float]:
    """Resistance (cmH2O/(L/s)) and compliance (mL/cmH2O) the valve sees at a flow (L/s): R, or the
    Rohrer chord slope ``K1 + 2 K2 |Q|``; the static compliance. The basis of the analytic tunings."""
    p = lung.params
    R = p["R"] if "R" in p else p["K1"] + 2.0 * p.get("K2", 0.0) * abs(flow)
    return float(R), float(lung.static_compliance() * 1000.0)


def build_targets(spec: DesignSpec) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Target breaths of the spec: rows = PIP values x breaths. Returns (target, u_out, pip per row)."""
    t = spec.target
    bt = BreathTarget(peep=t.peep, pip=t.pip[0], ti=t.ti, rr=t.rr, ramp=t.ramp)
    pips = np.repeat(np.asarray(t.pip, dtype=float), t.breaths)
    target, u_out = target_batch(t.peep, pips, t.ti, t.ramp, bt.n_steps(spec.dt), spec.dt)
    return target, u_out, pips


def build_controller(spec: DesignSpec, lung: LungModel, valve, target, u_out):
    """The controller object and its description (gains, method, design details)."""
    from ventctl.control import tuning
    from ventctl.control.pid import PID

    c = spec.controller
    u0 = (c.tuning.operating_point if c.tuning and c.tuning.operating_point is not None
          else spec.operating_points[0])
    R_eff, C_eff = effective_rc(lung, float(valve.flow(u0)))
    info = {"type": c.type, "operating_point_u_in": u0, "R_eff": R_eff, "C_eff": C_eff}
    if c.type == "mpc":
        from ventctl.control.mpc import mpc_from_config

        cfg = {"type": "mpc", "horizon": c.horizon, "pressure_margin": c.pressure_limit_margin,
               "r_exhale": spec.r_exhale, "solve_budget": 1e9}  # no wall-clock fallback: deterministic
        if c.weights:
            cfg["weights"] = dict(c.weights)
        fallback = tuning.design("simc", tuning.linearize(R_eff, C_eff, u0, spec.dt, valve)).pid()
        ctrl = mpc_from_config(lung, spec.dt, cfg, target=target, u_out=u_out, valve=valve, fallback=fallback)
        info.update({"horizon": c.horizon, "weights": dict(c.weights), "gains": None, "method": "mpc"})
        return ctrl, info
    method = c.tuning.method if c.tuning else "given"
    if c.type == "scheduled_pid":
        from ventctl.control.schedule import ScheduledPID, u_schedule

        sched = u_schedule(R_eff, C_eff, spec.dt, method=method if method in tuning.METHODS else "simc",
                           points=spec.operating_points, valve=valve)
        info.update({"method": f"scheduled {method}", "gains": None, "schedule": _clean(sched.table())})
        info["gains_at"] = lambda u: dict(zip(("kp", "ki", "kd"), (float(g) for g in sched.gains_at(u))))
        return ScheduledPID(sched, spec.dt, b=c.setpoint_weight, bias=c.bias), info
    if c.gains is not None:
        kp, ki, kd = c.gains.kp, c.gains.ki, c.gains.kd
    elif method in tuning.METHODS:
        kw = {}
        if c.tuning.closed_loop_time_constant is not None:
            kw = {"imc": {"lam": c.tuning.closed_loop_time_constant},
                  "simc": {"tau_c": c.tuning.closed_loop_time_constant}}.get(method, {})
        d = tuning.design(method, tuning.linearize(R_eff, C_eff, u0, spec.dt, valve), **kw)
        kp, ki, kd = d.kp, d.ki, d.kd
        info["design"] = {"params": d.params, "predicted": d.predicted}
    elif method in ("grid", "search"):
        from ventctl.control import search

        sc = search.Scenario(R=R_eff, C=C_eff, peep=spec.target.peep, pips=tuple(spec.target.pip),
                             ti=spec.target.ti, rr=spec.target.rr, dt=spec.dt)
        grid = search.grid_search(sc, valve=valve, u0=u0)
        res = grid if method == "grid" else search.optimise(sc, grid=grid, valve=valve, u0=u0)
        kp, ki, kd = res.best["kp"], res.best["ki"], res.best.get("kd", 0.0)
        info["search"] = {"evaluations": res.evaluations, "constraints_met": res.constraints_met,
                          "best": res.best, "grid_best": res.grid_best}
    else:
        raise SpecError(f"{spec.path}: controller.tuning.method {method!r} needs controller.type mpc")
    info.update({"gains": {"kp": kp, "ki": ki, "kd": kd}, "method": method, "bias": c.bias,
                 "feedforward": c.feedforward, "setpoint_weight": c.setpoint_weight})
    if c.feedforward:
        # the same loop in the flow domain behind the valve's inverse: gains times the valve gain at u0
        g = float(valve.gain(u0))
        return PID(kp=kp * g, ki=ki * g, kd=kd * g, dt=spec.dt, b=c.setpoint_weight, valve=valve), info
    return PID(kp=kp, ki=ki, kd=kd, dt=spec.dt, b=c.setpoint_weight, bias=c.bias), info


def operating_points(spec: DesignSpec, lung: LungModel, valve, gains_at) -> list[dict]:
    """Valve gain, effective R and C, and (for a PID) the loop's margins at every operating point.

    ``gains_at(u0)`` gives the PID gains in force at command u0 (%) as a dict kp, ki, kd (None: no
    PID, e.g. an MPC)."""
    from ventctl.control import tuning

    out = []
    for u0 in spec.operating_points:
        q = float(valve.flow(u0))
        R_eff, C_eff = effective_rc(lung, q)
        row = {"u_in": u0, "valve_flow": q, "valve_gain": float(valve.gain(u0)), "R_eff": R_eff, "C_eff": C_eff}
        gains = gains_at(u0) if gains_at is not None else None
        if gains is not None:
            row["gains"] = gains
            try:
                plant = tuning.linearize(R_eff, C_eff, u0, spec.dt, valve)
            except VentctlError as e:
                row["margins"] = None
                row["note"] = str(e)
            else:
                m, pred = tuning.analyse(gains["kp"], gains["ki"], gains["kd"], plant)
                row["margins"] = m.to_dict() if hasattr(m, "to_dict") else asdict(m)
                row["predicted_step"] = pred
        out.append(row)
    return out


def check_requirements(spec: DesignSpec, closed: dict, ops: list, open_loop: list) -> list[Requirement]:
    """Each requirement of the spec against the worst case of the evaluated design."""
    req = spec.requirements
    pred = closed["per_breath"]
    out = []

    def worst(key, fn=max):
        vals = [b[key] for b in pred if b.get(key) is not None]
        return fn(vals) if vals else None

    def add(name, limit, value, unit, upper=True, detail=""):
        if limit is None:
            return
        ok = value is not None and (value <= limit if upper else value >= limit)
        out.append(Requirement(name, float(limit), None if value is None else float(value), unit, bool(ok), detail))

    add("max_overshoot_pct", req.max_overshoot_pct, worst("overshoot"), "%", detail="worst predicted breath")
    add("max_rise_time_s", req.max_rise_time_s, worst("rise_time"), "s", detail="worst predicted breath")
    add("max_settling_time_s", req.max_settling_time_s, worst("settling_5"), "s", detail="5 % band, worst breath")
    add("max_ringing", req.max_ringing, worst("ring_crossings"), "crossings", detail="worst predicted breath")
    l1 = [b["l1"] for b in pred if b.get("l1") is not None]
    add("max_l1_loss", req.max_l1_loss, float(np.mean(l1)) if l1 else None, "cmH2O*s", detail="mean over breaths")
    margins = [o["margins"] for o in ops if o.get("margins")]
    if req.min_phase_margin_deg is not None:
        pm = [m.get("phase_margin_deg") if m.get("stable") else None for m in margins]
        val = None if not pm or any(v is None for v in pm) else min(pm)
        add("min_phase_margin_deg", req.min_phase_margin_deg, val, "deg", upper=False, detail="lowest operating point")
    if req.min_gain_margin_db is not None:
        gm = [m.get("gain_margin_db") if m.get("stable") else None for m in margins]
        val = None if not gm or any(v is None for v in gm) else min(gm)
        add("min_gain_margin_db", req.min_gain_margin_db, val, "dB", upper=False, detail="lowest operating point")
    if req.max_open_loop_mae is not None:
        maes = [r.mae for r in open_loop]
        add("max_open_loop_mae", req.max_open_loop_mae, max(maes) if maes else None, "cmH2O", detail="worst replay")
    return out


# ---------------------------------------------------------------------------------- entry
def evaluate(spec: DesignSpec | str | Path | None = None, progress=None) -> Evaluation:
    """Evaluate a design spec (default: ``designs/default.yaml``).

    Parameters
    ----------
    spec : DesignSpec or path, optional
    progress : callable, optional
        ``progress(stage: str)`` is called as each stage starts (for progress bars).
    """
    tick = progress or (lambda stage: None)
    if not isinstance(spec, DesignSpec):
        spec = load_spec(spec or DEFAULT_SPEC)
    tick("data")
    replays = [r for p in spec.data for r in read_replays(spec.resolve(p))]
    tick("lung")
    valve = make_valve(spec)
    lung, lung_info, diagnosis, fit_replay = identify_lung(spec)
    tick("open-loop test")
    open_loop = [open_loop_row(r, None, valve, spec.r_exhale) for r in replays]
    tick("controller")
    target, u_out, pips = build_targets(spec)
    ctrl, ctrl_info = build_controller(spec, lung, valve, target, u_out)
    gains = ctrl_info.get("gains")
    gains_at = ctrl_info.pop("gains_at", None) or ((lambda u: gains) if gains else None)
    ops = operating_points(spec, lung, valve, gains_at)
    tick("closed loop")
    res = simulate_closed_loop(lung, ctrl, target, u_out, spec.dt, valve=valve, peep=spec.target.peep,
                               r_exhale=spec.r_exhale, noise_std=SIM_NOISE_CMH2O,
                               rng=np.random.default_rng(SIM_SEED))
    if hasattr(ctrl, "stats"):
        st = ctrl.stats()
        ctrl_info["solver"] = {"solves": int(np.sum(st.solves)) if hasattr(st, "solves") else None,
                               "fallbacks": int(np.sum(st.fallbacks)) if hasattr(st, "fallbacks") else None}
    tick("metrics")
    mb = closed_loop_metrics(res)
    per_breath = [dict(b.to_dict(), target_pip=float(p)) for b, p in zip(mb.breaths(), pips)]
    closed = {"stable": bool(res.stable.all()), "max_pressure": float(np.nanmax(res.pressure)),
              "summary": mb.summary(), "per_breath": per_breath,
              "by_pip": {f"{p:g}": _summary_rows([b for b in per_breath if b["target_pip"] == p])
                         for p in spec.target.pip}}
    comparison = []
    for r in replays:
        measured = replay_metrics(r).summary()
        comparison.append({"replay": Path(r.path).name,
                           "measured": {k: measured[k]["mean"] for k in COMPARED_METRICS},
                           "predicted": {k: closed["summary"][k]["mean"] for k in COMPARED_METRICS}})
    reqs = check_requirements(spec, closed, ops, open_loop)
    ev = Evaluation(spec_name=spec.name, spec_path=str(spec.path), lung=lung_info, diagnosis=diagnosis,
                    open_loop=open_loop, operating_points=ops, controller=ctrl_info, closed_loop=closed,
                    comparison=comparison, requirements=reqs)
    ev.artefacts = {"spec": spec, "lung": lung, "valve": valve, "closed_loop": res, "replays": replays,
                    "fit_replay": fit_replay, "metrics": mb}
    return ev


def _summary_rows(rows: list) -> dict:
    """Mean of each numeric metric over rows (None when no finite value)."""
    out = {}
    for k in COMPARED_METRICS + ("t90", "settling_2", "peep_error", "ring_ptp"):
        vals = [r[k] for r in rows if isinstance(r.get(k), (int, float)) and r.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out
