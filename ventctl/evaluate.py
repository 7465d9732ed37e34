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

from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np

from ventctl.datapaths import PROJECT_ROOT
from ventctl.errors import SpecError, VentctlError
from ventctl.jsonsafe import jsonable
from ventctl.identify.diagnose import diagnose
from ventctl.identify.fit import fit, fit_single_compartment
from ventctl.io import read_replay, read_replays
from ventctl.lazy import lazy_module
from ventctl.metrics import closed_loop_metrics, replay_metrics
from ventctl.physics.lung import LungModel
from ventctl.physics.plant import Plant
from ventctl.physics.valve import TableValve, TanhValve, ValveDynamics
from ventctl.replay import Replay
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.openloop import batch_breaths, simulate_command_driven, simulate_flow_driven
from ventctl.sim.waveform import BreathTarget, target_batch
from ventctl.spec import DesignSpec, load_spec

control = lazy_module("control")

#: the design ``ventctl evaluate`` runs when no spec is given
DEFAULT_SPEC = PROJECT_ROOT / "designs" / "default.yaml"
#: sensor noise of the simulated closed loop, cmH2O (seeded: results stay deterministic)
SIM_NOISE_CMH2O = 0.1
#: seed of the simulated sensor noise
SIM_SEED = 0
#: growth factors of IMC lambda / SIMC tau_c tried until the full-plant loop is robust
DETUNE_FACTORS = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
#: phase margin an automatically detuned design must reach on the full plant, deg
DETUNE_MIN_PM_DEG = 45.0
#: sensitivity peak an automatically detuned design must stay below on the full plant
DETUNE_MAX_MS = 1.7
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
    model : str
        The design's model chain, fitted to this replay for the open-loop test.
    C_model : float
        Its lung compliance C (the static compliance for bases without a C), mL/cmH2O.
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
    model: str
    C_model: float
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
        return jsonable({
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


# ---------------------------------------------------------------------------------- stages
def open_loop_row(replay: Replay, chain: str = "single_compartment", valve=None,
                  r_exhale: float | None = None) -> OpenLoopRow:
    """The open-loop test of one replay: fit the single compartment (the labelled vs identified R, C
    columns) and the design's model ``chain`` to it, and replay the recorded valve command through
    the fitted model (command-driven; flow-driven when the replay has no command)."""
    sc = fit_single_compartment(replay)
    kw = {} if r_exhale is None else {"r_exhale": r_exhale}
    lung = sc.model if chain == "single_compartment" else fit(chain, replay, valve=valve, **kw).model
    if replay.u_in is not None:
        sim = simulate_command_driven(lung, replay, valve=valve, **kw)
    else:
        sim = simulate_flow_driven(lung, replay)
    return OpenLoopRow(name=Path(replay.path).name if replay.path else replay.meta.source,
                       R_label=replay.meta.R, C_label=replay.meta.C, R_fit=sc.params["R"],
                       C_fit=sc.params["C"], P0_fit=sc.params["P0"], fit_mae=sc.mae, model=lung.name,
                       C_model=float(lung.params.get("C", lung.static_compliance() * 1000.0)), mode=sim.mode,
                       mae=sim.mae, mae_inspiration=sim.mae_inspiration, breaths=len(replay.breaths()))


def make_valve(spec: DesignSpec):
    """The spec's valve object."""
    v = spec.valve
    base = TanhValve() if v.type == "tanh" else TableValve.from_csv()
    if v.time_constant > 0 or v.dead_time > 0:
        return ValveDynamics(base, tau=max(v.time_constant, 1e-6), dead_time=v.dead_time)
    return base


def identify_lung(spec: DesignSpec, valve) -> tuple[LungModel, dict, dict | None, Replay | None]:
    """The design's lung: from its parameters, or identified from ``lung.fit_from`` (and diagnosed:
    which physical effect, if any, the model still misses).

    Returns ``(model, lung_info, diagnosis, replay)``.
    """
    ls = spec.lung
    chain = "+".join([ls.model, *ls.add])
    if ls.fit_from is None:
        model = LungModel.from_chain(chain, ls.params)
        return model, {"model": model.name, "source": "spec", "params": dict(model.params)}, None, None
    replay = read_replay(spec.resolve(ls.fit_from))
    result = fit(LungModel.from_chain(chain, ls.params or None), replay, valve=valve, r_exhale=spec.r_exhale)
    info = {"source": f"fit:{Path(replay.path).name}", **result.to_dict()}
    diagnosis = None
    if ls.diagnose:
        # diagnose the stated model before the adopted effects: which effect is missing from it, and
        # does the spec's `add` list include it? (Diagnosing the extended model again is
        # `ventctl diagnose FILE --model CHAIN`: each further candidate is a nonlinear fit.)
        d = diagnose(replay, LungModel.from_chain(ls.model, ls.params or None), valve=valve, r_exhale=spec.r_exhale)
        diagnosis = dict(d.to_dict(), diagnosed_model=ls.model, adopted=list(ls.add),
                         recommendation_adopted=d.recommended in ls.add or (d.recommended == "none" and not ls.add))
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


def robust_design(spec: DesignSpec, method: str, lung: LungModel, valve, u0: float, R_eff: float, C_eff: float):
    """An analytic design (``tuning.design``) on the single-compartment-like plant (R_eff, C_eff),
    checked on the whole linearised plant (every effect: circuit compliance, Rohrer, delays) at the
    design point, and detuned until it is robust there.

    With no ``closed_loop_time_constant`` in the spec, IMC's lambda / SIMC's tau_c start at their
    defaults and grow by the factors :data:`DETUNE_FACTORS` until the full-plant loop is stable with
    phase margin >= :data:`DETUNE_MIN_PM_DEG` and ``Ms <=`` :data:`DETUNE_MAX_MS` (the effects the
    simple model omits add lag: a circuit compliance's ``R Ct`` acts like extra delay). Returns
    ``(design, full-plant margins, factor)``; the last candidate if none meets the bounds.
    """
    from ventctl.control import tuning

    c = spec.controller
    plant = tuning.linearize(R_eff, C_eff, u0, spec.dt, valve)
    p_full = linearised_plant(lung, valve, u0, _p_mid(spec))
    key, default = {"imc": ("lam", tuning.LAMBDA_THETA * spec.dt),
                    "simc": ("tau_c", tuning.TAU_C_THETA * spec.dt)}.get(method, (None, None))
    given = c.tuning.closed_loop_time_constant
    factors = DETUNE_FACTORS if (key and given is None) else (1.0,)
    for factor in factors:
        kw = {} if key is None else {key: (given if given is not None else default) * factor}
        d = tuning.design(method, plant, **kw)
        m = tuning.margins(sampled_loop(p_full, d.gains(), spec.dt))
        if m.stable and m.phase_margin_deg >= DETUNE_MIN_PM_DEG and m.ms <= DETUNE_MAX_MS:
            break
    return d, m, factor


def _p_mid(spec: DesignSpec) -> float:
    """Pressure half-way up the mean target step, cmH2O: where the rise is linearised."""
    return spec.target.peep + 0.5 * (float(np.mean(spec.target.pip)) - spec.target.peep)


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
        info.update({"method": f"scheduled {method}", "gains": None, "schedule": jsonable(sched.table())})
        return ScheduledPID(sched, spec.dt, b=c.setpoint_weight, bias=c.bias), info
    if c.gains is not None:
        kp, ki, kd = c.gains.kp, c.gains.ki, c.gains.kd
    elif method in tuning.METHODS:
        d, m, factor = robust_design(spec, method, lung, valve, u0, R_eff, C_eff)
        kp, ki, kd = d.kp, d.ki, d.kd
        info["design"] = {"params": d.params, "predicted": d.predicted, "detune_factor": factor,
                          "margins_full_plant_at_design_point": m.to_dict()}
    elif method in ("grid", "search"):
        from ventctl.control import search

        # candidates run on the design's own lung (every effect), behind the valve inverse if asked
        sc = search.Scenario(R=R_eff, C=C_eff, peep=spec.target.peep, pips=tuple(spec.target.pip),
                             ti=spec.target.ti, rr=spec.target.rr, dt=spec.dt, lung=lung,
                             ff_gain=float(valve.gain(u0)) if c.feedforward else None)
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


def linearised_plant(lung: LungModel, valve, u0: float, pressure: float):
    """The whole plant (valve + every effect of the lung) linearised at command ``u0`` (%) on the rise
    through ``pressure`` (cmH2O): a ``control.StateSpace`` from u_in (%) to P (cmH2O), exact CasADi
    Jacobian (:meth:`ventctl.physics.plant.Plant.linearize`)."""
    plant = Plant(lung, valve)
    return plant.linearize(plant.operating_point(u0, pressure=pressure))


def sampled_loop(P, gains: dict, dt: float, scale: float = 1.0):
    """``L(z) = K(z) z^-1 scale P(z)``: the PID (exactly as implemented), the one-sample computation
    delay and the zoh-sampled plant."""
    from ventctl.control import tuning

    Pz = control.ss2tf(control.c2d(P, dt, method="zoh")) * scale
    z1 = control.TransferFunction([1], [1, 0], dt)
    return control.minreal(tuning.controller_tf(gains["kp"], gains["ki"], gains["kd"], dt) * z1 * Pz, verbose=False)


def operating_points(spec: DesignSpec, lung: LungModel, valve, gains_at, feedforward_u0: float | None = None) -> list[dict]:
    """Valve gain, effective R and C, and (for a PID) the margins of the loop on the whole linearised
    plant (every effect of the model) at every operating point.

    ``gains_at(u0)`` gives the PID gains in force at command u0 (%) as a dict kp, ki, kd (None: no PID,
    e.g. an MPC). With valve feed-forward (``feedforward_u0``: the design point) the controller's flow
    demand passes the valve's inverse, so the loop sees the valve gain of the design point at every
    operating point: the plant is scaled by ``g(u0_design) / g(u0)``.
    """
    from ventctl.control import tuning

    p_mid = _p_mid(spec)
    out = []
    for u0 in spec.operating_points:
        q = float(valve.flow(u0))
        g = float(valve.gain(u0))
        R_eff, C_eff = effective_rc(lung, q)
        row = {"u_in": u0, "valve_flow": q, "valve_gain": g, "R_eff": R_eff, "C_eff": C_eff,
               "linearised_at_pressure": p_mid}
        gains = gains_at(u0) if gains_at is not None else None
        if gains is not None:
            row["gains"] = gains
            scale = 1.0 if feedforward_u0 is None else float(valve.gain(feedforward_u0)) / g if g > 0 else 0.0
            try:
                if g <= 0:
                    raise VentctlError(f"the valve is closed or saturated at u_in = {u0:g} %: no linear plant")
                L = sampled_loop(linearised_plant(lung, valve, u0, p_mid), gains, spec.dt, scale)
            except VentctlError as e:
                row["margins"] = None
                row["note"] = str(e)
            else:
                row["margins"] = tuning.margins(L).to_dict()
        out.append(row)
    return out


def controller_operating_points(spec: DesignSpec, lung: LungModel, valve, ctrl, info: dict) -> list[dict]:
    """:func:`operating_points` for the controller :func:`build_controller` made: the PID's gains (a
    schedule's gains at each point; none for an MPC), the valve inverse's design point if any."""
    if info["type"] == "scheduled_pid":
        def gains_at(u):
            return dict(zip(("kp", "ki", "kd"), (float(g) for g in ctrl.schedule.gains_at(u))))
    elif info.get("gains"):
        def gains_at(u):
            return info["gains"]
    else:
        gains_at = None
    return operating_points(spec, lung, valve, gains_at, info["operating_point_u_in"] if info.get("feedforward") else None)


def recorded_loop_comparison(replay: Replay, models: dict, valve, r_exhale: float, peep: float) -> dict | None:
    """Closed-loop prediction of a recording made by a known controller.

    When the replay carries each breath's PI controller (:data:`ventctl.synth.CONTROLLER_COLUMNS`:
    gains, bias, command excitation), every breath is simulated again on each of ``models`` (name ->
    LungModel) with that same controller and target, and its predicted metrics are compared with the
    measured ones breath by breath. Returns None for recordings without a known controller.
    """
    from ventctl.control.pid import PID
    from ventctl.synth import CONTROLLER_COLUMNS

    cols = replay.extra_columns
    if not all(c in cols for c in CONTROLLER_COLUMNS) or replay.target is None or replay.breath_id is None:
        return None
    idx, valid = batch_breaths(replay)
    if not valid.all():  # breaths of unequal length: not a synthetic PID-grid recording
        return None
    kp, ki, bias, exc = (np.asarray(cols[c], float) for c in CONTROLLER_COLUMNS)
    first = idx[:, 0]
    u_out = replay.u_out[idx] if replay.u_out is not None else (~replay.inspiration()[idx]).astype(float)
    pid = PID(kp=kp[first], ki=ki[first], kd=np.zeros(len(first)), dt=replay.dt, bias=bias[first])
    measured = replay_metrics(replay)
    out = {"breaths": int(len(first)), "models": {}}
    for name, lung in models.items():
        res = simulate_closed_loop(lung, pid, replay.target[idx], u_out, replay.dt, valve=valve, peep=peep,
                                   r_exhale=r_exhale, u_excitation=exc[idx])
        pred = closed_loop_metrics(res)
        row = {}
        for k in ("overshoot", "rise_time", "settling_5", "l1"):
            d = np.asarray(pred.values[k], float) - np.asarray(measured.values[k], float)
            d = d[np.isfinite(d)]
            row[f"{k}_mean_abs_error"] = float(np.mean(np.abs(d))) if d.size else None
        row["pressure_mae"] = float(np.nanmean(np.abs(res.pressure - replay.pressure[idx])))
        out["models"][name] = row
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
    lung, lung_info, diagnosis, fit_replay = identify_lung(spec, valve)
    tick("open-loop test")
    chain = lung.name if spec.lung.fit_from else "+".join([spec.lung.model, *spec.lung.add])
    open_loop = [open_loop_row(r, chain, valve, spec.r_exhale) for r in replays]
    tick("controller")
    target, u_out, pips = build_targets(spec)
    ctrl, ctrl_info = build_controller(spec, lung, valve, target, u_out)
    ops = controller_operating_points(spec, lung, valve, ctrl, ctrl_info)
    tick("closed loop")
    res = simulate_closed_loop(lung, ctrl, target, u_out, spec.dt, valve=valve, peep=spec.target.peep,
                               r_exhale=spec.r_exhale, noise_std=SIM_NOISE_CMH2O,
                               rng=np.random.default_rng(SIM_SEED))
    if ctrl_info["type"] == "mpc":
        st = ctrl.stats()
        ctrl_info["solver"] = {"solves": int(np.sum(st.solves)), "fallbacks": int(np.sum(st.fallbacks))}
    tick("metrics")
    mb = closed_loop_metrics(res)
    per_breath = [dict(b.to_dict(), target_pip=float(p)) for b, p in zip(mb.breaths(), pips)]
    closed = {"stable": bool(res.stable.all()), "max_pressure": float(np.nanmax(res.pressure)),
              "summary": mb.summary(), "per_breath": per_breath,
              "by_pip": {f"{p:g}": _summary_rows([b for b in per_breath if b["target_pip"] == p])
                         for p in spec.target.pip}}
    comparison = []
    models = {lung.name: lung}
    if lung.name != "single_compartment" and fit_replay is not None:
        models["single_compartment"] = fit_single_compartment(fit_replay).model
    for r in replays:
        measured = replay_metrics(r).summary()
        row = {"replay": Path(r.path).name,
               "measured": {k: measured[k]["mean"] for k in COMPARED_METRICS},
               "predicted": {k: closed["summary"][k]["mean"] for k in COMPARED_METRICS}}
        if fit_replay is not None and r.path == fit_replay.path:
            row["recorded_loop"] = recorded_loop_comparison(r, models, valve, spec.r_exhale, spec.target.peep)
        comparison.append(row)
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
