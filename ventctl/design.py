"""The design factory: a :class:`~ventctl.spec.DesignSpec` -> a typed :class:`Design` in one place.

A :class:`Design` is what every command works on (``ventctl evaluate``, ``tune``, ``bode``, ``step``,
the scripts): the spec, the lung (given or identified, and diagnosed), the valve, the whole
:class:`~ventctl.physics.plant.Plant`, the target breaths, the controller and its description, and
the loop analysis at every operating point. The pipeline runs one way::

    spec ─▶ valve ─▶ lung (given, or fitted + diagnosed) ─▶ plant ─▶ targets ─▶ controller
         ─▶ operating points (the whole plant linearised there, the loop's margins)

Controllers are built by the factory registered for their spec ``type``
(:func:`register_controller`; ``pid``, ``scheduled_pid`` and ``mpc`` ship). A factory receives the
partly built design and returns ``(controller, ControllerInfo)``.

Every linearisation is :class:`~ventctl.control.tuning.LinearPlant` (from
:meth:`~ventctl.physics.plant.Plant.linearize` at the plant's own operating point: the quasi-static
rise through the pressure half-way up the mean target step): the tuning rules tune on it and the
margins are checked on it. Nothing here prints or writes.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from ventctl.control import tuning
from ventctl.control.tuning import LinearPlant, Margins
from ventctl.errors import SpecError, VentctlError
from ventctl.jsonsafe import jsonable
from ventctl.physics.lung import LungModel
from ventctl.physics.plant import Plant
from ventctl.physics.valve import TableValve, TanhValve, ValveDynamics
from ventctl.spec import DesignSpec, load_spec
from ventctl.units import PERCENT_PER_FRACTION

#: growth factors of IMC lambda / SIMC tau_c tried until the whole-plant loop is robust
DETUNE_FACTORS = (1.0, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
#: phase margin an automatically detuned design must reach on the whole plant, deg
DETUNE_MIN_PM_DEG = 45.0
#: sensitivity peak an automatically detuned design must stay below on the whole plant
DETUNE_MAX_MS = 1.7


# ---------------------------------------------------------------------------------- typed parts
@dataclass(frozen=True)
class Targets:
    """The spec's target breaths: one row per breath (PIP values x breaths).

    Attributes
    ----------
    pressure : ndarray (n_breaths, n_steps)
        Target pressure, cmH2O.
    u_out : ndarray (n_breaths, n_steps)
        Exhalation valve state (1 open).
    pip : ndarray (n_breaths,)
        Target PIP of each row, cmH2O.
    """

    pressure: np.ndarray
    u_out: np.ndarray
    pip: np.ndarray


@dataclass(frozen=True)
class LungInfo:
    """Where the design's lung came from and its parameters (user units).

    Attributes
    ----------
    model : str
        The model chain.
    source : str
        ``"spec"`` or ``"fit:<file>"``.
    params : dict
        Parameter values, user units (R cmH2O/(L/s), C mL/cmH2O, ...).
    fit : dict or None
        The fit's summary (mode, mae, rmse, stderr, ...) when identified.
    """

    model: str
    source: str
    params: dict
    fit: dict | None = None

    def to_dict(self) -> dict:
        return {"model": self.model, "source": self.source, "params": dict(self.params), **(self.fit or {})}


@dataclass(frozen=True)
class ControllerInfo:
    """What the controller is and how it was made.

    Attributes
    ----------
    type : str
        Spec type (``pid``, ``scheduled_pid``, ``mpc``).
    method : str
        Tuning method (``simc``, ``search``, ``given``, ``scheduled simc``, ``mpc``, ...).
    operating_point_u_in : float
        Design point, valve command %.
    R_eff, C_eff : float
        Effective resistance cmH2O/(L/s) and compliance mL/cmH2O of the whole plant at the design
        point (derived from its linearisation, :class:`~ventctl.control.tuning.LinearPlant`).
    gains : dict or None
        kp %/cmH2O, ki %/(cmH2O s), kd % s/cmH2O (None for an MPC or a schedule).
    feedforward : bool
        The PID runs behind the valve's inverse (gains scaled by the design point's valve gain).
    bias, setpoint_weight : float
        Command feed-forward %, set-point weight b.
    details : dict
        Method-specific: ``design`` (analytic: params, predicted step, detune factor, margins),
        ``search`` (evaluations, constraints met), ``schedule`` (gain table), ``horizon``,
        ``weights`` (MPC), ``solver`` (MPC statistics, added by the evaluation after its run).
    """

    type: str
    method: str
    operating_point_u_in: float
    R_eff: float
    C_eff: float
    gains: dict | None = None
    feedforward: bool = False
    bias: float = 0.0
    setpoint_weight: float = 1.0
    details: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        d = asdict(self)
        return jsonable({**{k: v for k, v in d.items() if k != "details"}, **self.details})


@dataclass(frozen=True)
class OperatingPointAnalysis:
    """The whole plant linearised at one operating point and the loop's margins there.

    Attributes
    ----------
    u_in : float
        Valve command, %.
    valve_flow : float
        Valve flow there, L/s.
    valve_gain : float
        Valve small-signal gain there, (L/s)/%.
    plant : LinearPlant or None
        The linearisation (effective R and C, the operating point's pressure and flows); None when
        there is none (closed or saturated valve: see ``note``).
    gains : dict or None
        The PID gains in force there (None: no PID).
    scale : float
        Loop-gain factor of the valve inverse (:func:`~ventctl.control.tuning.feedforward_scale`).
    margins : Margins or None
    note : str
        Why there are no margins (e.g. a closed valve).
    """

    u_in: float
    valve_flow: float
    valve_gain: float
    plant: LinearPlant | None
    gains: dict | None = None
    scale: float = 1.0
    margins: Margins | None = None
    note: str = ""

    @property
    def R_eff(self) -> float | None:
        return self.plant.R if self.plant is not None else None

    @property
    def C_eff(self) -> float | None:
        return self.plant.C if self.plant is not None else None

    def loop(self):
        """The sampled loop ``L(z)`` whose margins these are (None without a PID)."""
        if self.gains is None or self.plant is None:
            return None
        return tuning.loop(self.gains["kp"], self.gains["ki"], self.gains.get("kd", 0.0), self.plant,
                           scale=self.scale)

    def to_dict(self) -> dict:
        p = self.plant
        row = {"u_in": self.u_in, "valve_flow": self.valve_flow, "valve_gain": self.valve_gain,
               "R_eff": self.R_eff, "C_eff": self.C_eff,
               "linearised_at_pressure": p.op.pressure if p is not None else None,
               "airway_flow": p.op.lung_flow if p is not None else None}
        if self.gains is not None:
            row["gains"] = dict(self.gains)
            row["margins"] = self.margins.to_dict() if self.margins is not None else None
        if self.note:
            row["note"] = self.note
        return jsonable(row)


@dataclass(frozen=True)
class Design:
    """One whole design, typed: everything the commands need, computed once.

    Attributes
    ----------
    spec : DesignSpec
    lung : LungModel
        The design's lung (given or identified, with its adopted effects).
    lung_info : LungInfo
    diagnosis : dict or None
        The missing-effect diagnosis of the stated model (with ``fit_from`` and ``diagnose``).
    fit_replay : Replay or None
        The recording the lung was identified from.
    valve
        The valve object (:class:`~ventctl.physics.valve.TanhValve`, ``TableValve``, ``ValveDynamics``).
    plant : Plant
        Valve + lung as one nonlinear system.
    linear : LinearPlant
        The whole plant linearised at the design point (what the controller was tuned on).
    targets : Targets
    controller
        The controller object (``PID``, ``ScheduledPID``, ``PressureMPC``).
    info : ControllerInfo
    operating_points : list of OperatingPointAnalysis
    actuator : VentilatorActuators or None
        With ``plant: {twin: ...}``: the twin's valves, at rest on the PEEP-holding commands, as the
        closed-loop driver's actuator (the ``valve`` is then their static inhale curve at the rise
        pressure, for the linearisation only).
    """

    spec: DesignSpec
    lung: LungModel
    lung_info: LungInfo
    diagnosis: dict | None
    fit_replay: object
    valve: object
    plant: Plant
    linear: LinearPlant
    targets: Targets
    controller: object
    info: ControllerInfo
    operating_points: list
    actuator: object = None

    @property
    def chain(self) -> str:
        """The model chain of the design's lung (also the open-loop test's model)."""
        return self.lung.name


# ---------------------------------------------------------------------------------- stages
def make_valve(spec: DesignSpec):
    """The spec's valve object."""
    v = spec.valve
    base = TanhValve() if v.type == "tanh" else TableValve.from_csv()
    if v.time_constant > 0 or v.dead_time > 0:
        return ValveDynamics(base, tau=max(v.time_constant, 1e-6), dead_time=v.dead_time)
    return base


def identify_lung(spec: DesignSpec, valve, diagnose: bool = True):
    """The design's lung: from its parameters, or identified from ``lung.fit_from`` (and, with
    ``diagnose`` and the spec's ``lung.diagnose``, diagnosed: which physical effect the stated model
    still misses). Returns ``(model, LungInfo, diagnosis, replay)``."""
    from ventctl.identify.diagnose import diagnose as run_diagnosis
    from ventctl.identify.fit import fit
    from ventctl.io import read_replay

    ls = spec.lung
    chain = "+".join([ls.model, *ls.add])
    if ls.fit_from is None:
        model = LungModel.from_chain(chain, ls.params)
        return model, LungInfo(model.name, "spec", dict(model.params)), None, None
    replay = read_replay(spec.resolve(ls.fit_from))
    result = fit(LungModel.from_chain(chain, ls.params or None), replay, valve=valve, r_exhale=spec.r_exhale)
    d = result.to_dict()
    info = LungInfo(d.pop("model"), f"fit:{Path(replay.path).name}", d.pop("params"), d)
    diagnosis = None
    if diagnose and ls.diagnose:
        # diagnose the stated model before the adopted effects: which effect is missing from it, and
        # does the spec's `add` list include it?
        dg = run_diagnosis(LungModel.from_chain(ls.model, ls.params or None), replay, valve=valve,
                           r_exhale=spec.r_exhale)
        diagnosis = dict(dg.to_dict(), diagnosed_model=ls.model, adopted=list(ls.add),
                         recommendation_adopted=dg.recommended in ls.add or (dg.recommended == "none" and not ls.add))
    return result.model, info, diagnosis, replay


@dataclass(frozen=True)
class TwinPlant:
    """A fitted twin as the design's plant (``plant: {twin: ...}``).

    Attributes
    ----------
    lung : LungModel
        The twin's lung of the named recording.
    actuators : VentilatorActuators
        Its valves (the fold that held the recording out, when the twin has folds), at rest on the
        commands that hold the spec's PEEP.
    valve : TableValve
        The inhale valve's static flow curve at the rise pressure (:func:`rise_pressure`), command %
        -> L/s, for the whole-plant linearisation.
    mapping : ValveMapping
        The firmware's PID output -> valve commands.
    holding_output : float
        The PID output (0-1) whose commands hold PEEP at rest (the controller's integrator start).
    info : LungInfo
    """

    lung: LungModel
    actuators: object
    valve: object
    mapping: object
    holding_output: float
    info: LungInfo


#: command grid of a twin's static inhale valve curve, 0-1
TWIN_VALVE_GRID = np.linspace(0.0, 1.0, 101)


def twin_plant(spec: DesignSpec) -> TwinPlant:
    """The plant of a spec with ``plant: {twin: ...}`` (the twin file was checked by the spec loader)."""
    from ventctl.twin.model import load_twin

    path = spec.resolve(spec.plant.twin)
    twin = load_twin(path)
    entry = twin.lung(spec.plant.recording if spec.plant.recording is not None else twin.lungs[0].file)
    act, cross_validated = twin.actuators_for(entry.file)
    peep = spec.target.peep
    mp = twin.mapping
    out0 = act.holding_output(mp.inhale, mp.exhale, peep, float(entry.model.rest_flow(peep)))
    act = replace(act, rest_commands=(float(mp.inhale(out0)), float(mp.exhale(out0))))
    q = act.inhale.flow(TWIN_VALVE_GRID, rise_pressure(spec))
    q_max = float(q[-1])
    if not q_max > 0:
        raise SpecError(f"{spec.path}: plant: the twin's inhale valve gives no flow at {rise_pressure(spec):g} cmH2O "
                        f"(its supply is {act.inhale.supply_cmh2o:g} cmH2O): lower target.pip")
    grid = 100.0 * TWIN_VALVE_GRID
    valve = TableValve(setpoint_pct=100.0 * q / q_max, duty_rising=grid / 100.0, duty_falling=grid / 100.0,
                       q_max=q_max, source=f"{Path(path).name}: inhale pinch valve at {rise_pressure(spec):g} cmH2O")
    info = LungInfo(entry.model.name, f"twin:{Path(path).name}:{Path(entry.file).name}", dict(entry.model.params),
                    {"cross_validated_actuators": cross_validated, "breaths_fitted": entry.breaths_fitted,
                     "labels": entry.labels, "diagnosis": entry.diagnosis})
    return TwinPlant(entry.model, act, valve, mp, out0, info)


def build_targets(spec: DesignSpec) -> Targets:
    """Target breaths of the spec: rows = PIP values x breaths."""
    from ventctl.sim.waveform import BreathTarget, target_batch

    t = spec.target
    bt = BreathTarget(peep=t.peep, pip=t.pip[0], ti=t.ti, rr=t.rr, ramp=t.ramp)
    pips = np.repeat(np.asarray(t.pip, dtype=float), t.breaths)
    target, u_out = target_batch(t.peep, pips, t.ti, t.ramp, bt.n_steps(spec.dt), spec.dt)
    return Targets(target, u_out, pips)


def rise_pressure(spec: DesignSpec) -> float:
    """Pressure half-way up the mean target step, cmH2O: where the rise is linearised."""
    return spec.target.peep + 0.5 * (float(np.mean(spec.target.pip)) - spec.target.peep)


def design_point(spec: DesignSpec) -> float:
    """The valve command the controller is designed at, %."""
    c = spec.controller
    return (c.tuning.operating_point if c.tuning and c.tuning.operating_point is not None
            else spec.operating_points[0])


@dataclass(frozen=True)
class _Context:
    """What a controller factory gets: the design so far."""

    spec: DesignSpec
    lung: LungModel
    valve: object
    plant: Plant
    targets: Targets
    u0: float
    linear: LinearPlant   # the whole plant linearised at the design point
    twin: TwinPlant | None = None


ControllerFactory = Callable[[_Context], tuple]
#: controller factories by spec ``controller.type``
CONTROLLERS: dict[str, ControllerFactory] = {}


def register_controller(type_name: str):
    """Register a controller factory ``f(context) -> (controller, ControllerInfo)`` for a spec type."""
    def deco(f: ControllerFactory) -> ControllerFactory:
        CONTROLLERS[type_name] = f
        return f
    return deco


def robust_design(ctx: _Context, method: str) -> tuple:
    """An analytic design (``tuning.design``) on the whole plant linearised at the design point, detuned
    until it is robust there: with no ``closed_loop_time_constant`` in the spec, IMC's lambda / SIMC's
    tau_c start at their defaults and grow by :data:`DETUNE_FACTORS` until the loop is stable with
    phase margin >= :data:`DETUNE_MIN_PM_DEG` and ``Ms <=`` :data:`DETUNE_MAX_MS`. Tuned and checked on
    the same plant. Returns ``(TunedPID, factor)``; the last candidate if none meets the bounds."""
    spec, lp = ctx.spec, ctx.linear
    key, default = {"imc": ("lam", tuning.LAMBDA_THETA * lp.theta),
                    "simc": ("tau_c", tuning.TAU_C_THETA * lp.theta)}.get(method, (None, None))
    given = spec.controller.tuning.closed_loop_time_constant
    if method == "pole" and given is not None:
        d = tuning.design(method, lp, w=1.0 / given)   # the dominant pair's time constant
        return d, 1.0
    factors = DETUNE_FACTORS if (key and given is None) else (1.0,)
    for factor in factors:
        kw = {} if key is None else {key: (given if given is not None else default) * factor}
        d = tuning.design(method, lp, **kw)
        m = d.margins
        if m.stable and m.phase_margin_deg >= DETUNE_MIN_PM_DEG and m.ms <= DETUNE_MAX_MS:
            break
    return d, factor


@register_controller("pid")
def _pid(ctx: _Context):
    from ventctl.control import search

    spec, c, lp = ctx.spec, ctx.spec.controller, ctx.linear
    method = c.tuning.method if c.tuning else "given"
    details = {}
    if c.gains is not None:
        gains = {"kp": c.gains.kp, "ki": c.gains.ki, "kd": c.gains.kd}
    elif method in tuning.METHODS:
        d, factor = robust_design(ctx, method)
        gains = d.gains()
        details["design"] = {"params": d.params, "predicted": d.predicted, "detune_factor": factor,
                             "margins_full_plant_at_design_point": d.margins.to_dict()}
    elif method in ("grid", "search"):
        # candidates run on the design's own lung (every effect), behind the valve inverse if asked
        sc = search.Scenario(R=lp.R, C=lp.C, peep=spec.target.peep, pips=tuple(spec.target.pip),
                             ti=spec.target.ti, rr=spec.target.rr, dt=spec.dt, lung=ctx.lung,
                             ff_gain=lp.g if c.feedforward else None)
        # the robustness constraint is checked at every operating point of the design
        grid = search.grid_search(sc, valve=ctx.valve, u0=ctx.u0, operating_points=spec.operating_points)
        res = grid if method == "grid" else search.optimise(sc, grid=grid, valve=ctx.valve, u0=ctx.u0,
                                                            operating_points=spec.operating_points)
        gains = {"kp": res.best["kp"], "ki": res.best["ki"], "kd": res.best.get("kd", 0.0)}
        details["search"] = res.summary()
    else:
        raise SpecError(f"{spec.path}: controller.tuning.method {method!r} needs controller.type mpc")
    info = ControllerInfo("pid", method, ctx.u0, lp.R, lp.C, gains, c.feedforward, c.bias, c.setpoint_weight,
                          details)
    ctrl = tuning.make_pid(gains, spec.dt, lp.g if c.feedforward else None, ctx.valve,
                           b=c.setpoint_weight, bias=c.bias)
    return ctrl, info


@register_controller("scheduled_pid")
def _scheduled(ctx: _Context):
    from ventctl.control.schedule import ScheduledPID, u_schedule

    spec, c, lp = ctx.spec, ctx.spec.controller, ctx.linear
    method = c.tuning.method if c.tuning else "simc"
    rule = method if method in tuning.METHODS else "simc"
    sched = u_schedule(ctx.plant, spec.dt, method=rule, points=spec.operating_points, pressure=rise_pressure(spec))
    info = ControllerInfo("scheduled_pid", f"scheduled {rule}", ctx.u0, lp.R, lp.C, None, False, c.bias,
                          c.setpoint_weight, {"schedule": jsonable(sched.table())})
    return ScheduledPID(sched, spec.dt, b=c.setpoint_weight, bias=c.bias), info


@register_controller("mpc")
def _mpc(ctx: _Context):
    from ventctl.control.mpc import mpc_from_config

    spec, c, lp = ctx.spec, ctx.spec.controller, ctx.linear
    weights = c.weights.model_dump(exclude_none=True)
    cfg = {"type": "mpc", "horizon": c.horizon, "pressure_margin": c.pressure_limit_margin,
           "r_exhale": spec.r_exhale, "solve_budget": 1e9}  # no wall-clock fallback: deterministic
    if weights:
        cfg["weights"] = weights
    fallback = tuning.design("simc", lp).pid()
    ctrl = mpc_from_config(ctx.lung, spec.dt, cfg, target=ctx.targets.pressure, u_out=ctx.targets.u_out,
                           valve=ctx.valve, fallback=fallback)
    info = ControllerInfo("mpc", "mpc", ctx.u0, lp.R, lp.C, None, False, 0.0, 1.0,
                          {"horizon": c.horizon, "weights": weights})
    return ctrl, info


@register_controller("respiraworks_pi")
def _respiraworks(ctx: _Context):
    """The RespiraWorks firmware's PI law on a twin plant: the spec's gains (%/cmH2O, %/(cmH2O s),
    converted to the firmware's 1/kPa on a 0-1 output), else the firmware's kp and its ki scheduled
    from each target row's PIP and PEEP; the integrator starts on the PEEP-holding output."""
    from ventctl.control.respiraworks import FIRMWARE_PER_PCT_GAIN as per_kpa
    from ventctl.control.respiraworks import KP_PER_KPA, RespiraWorksPI, scheduled_ki

    spec, c, lp, tw = ctx.spec, ctx.spec.controller, ctx.linear, ctx.twin
    if c.gains is not None:
        kp, ki, method = c.gains.kp * per_kpa, c.gains.ki * per_kpa, "given"
    else:
        kp, ki, method = KP_PER_KPA, scheduled_ki(ctx.targets.pip, spec.target.peep), "firmware"
    ctrl = RespiraWorksPI(ki=ki, kp=kp, dt=spec.dt, mapping=tw.mapping, integral_start=tw.holding_output)
    ki_arr = np.atleast_1d(np.asarray(ki, float))
    details = {"firmware_gains": {"kp_per_kpa": float(kp), "ki_per_kpa_s": jsonable(ki_arr.tolist())},
               "integral_start": tw.holding_output}
    gains = {"kp": float(kp) / per_kpa, "ki": float(np.mean(ki_arr)) / per_kpa, "kd": 0.0}
    # no margins: the law also moves the exhale valve, which the one-valve loop analysis does not model
    info = ControllerInfo("respiraworks_pi", method, ctx.u0, lp.R, lp.C, None, False, 0.0, 1.0,
                          {**details, "gains_pct_per_cmh2o": gains})
    return ctrl, info


def analyse_operating_points(spec: DesignSpec, plant: Plant, controller, info: ControllerInfo,
                             points=None) -> list:
    """The whole plant linearised at every operating point (``points``, default the spec's; on the rise
    half-way up the mean step) and,
    for a PID, the margins of its loop there: a schedule's gains at each point; behind the valve
    inverse the loop sees the design point's valve gain, ``g(u_design) / g(u0)`` times the plant."""
    if info.type == "scheduled_pid":
        def gains_at(u):
            return dict(zip(("kp", "ki", "kd"), (float(g) for g in controller.schedule.gains_at(u))))
    elif info.gains:
        def gains_at(u):
            return info.gains
    else:
        gains_at = None
    ff_gain = float(plant.valve.gain(info.operating_point_u_in)) if info.feedforward else None
    out = []
    for u0 in (spec.operating_points if points is None else points):
        q, g = float(plant.valve.flow(u0)), float(plant.valve.gain(u0))
        gains = gains_at(u0) if gains_at is not None else None
        try:
            lp = LinearPlant.from_plant(plant, u0, rise_pressure(spec), spec.dt)
        except VentctlError as e:
            out.append(OperatingPointAnalysis(u0, q, g, None, gains, note=str(e)))
            continue
        scale = tuning.feedforward_scale(lp, ff_gain)
        m = None if gains is None else tuning.margins(tuning.loop(gains["kp"], gains["ki"], gains.get("kd", 0.0),
                                                                  lp, scale=scale))
        out.append(OperatingPointAnalysis(u0, q, g, lp, gains, scale, m))
    return out


def build_design(spec: DesignSpec | str | Path, diagnose: bool = True) -> Design:
    """The factory: a spec (or its path) -> a :class:`Design`.

    Identifies (with ``fit_from``) and diagnoses (with ``diagnose`` and the spec's ``lung.diagnose``)
    the lung, builds the valve, the plant and the target breaths, the controller registered for
    ``controller.type`` (tuned on the whole plant linearised at the design point), and the loop
    analysis at every operating point.

    Raises
    ------
    SpecError
        An invalid spec or a controller type without a registered factory.
    VentctlError
        Bad data, a model or design that cannot be computed.
    """
    spec = spec if isinstance(spec, DesignSpec) else load_spec(spec)
    if spec.plant is not None:
        tw = twin_plant(spec)
        valve, lung, lung_info, diagnosis, replay = tw.valve, tw.lung, tw.info, None, None
    else:
        tw = None
        valve = make_valve(spec)
        lung, lung_info, diagnosis, replay = identify_lung(spec, valve, diagnose)
    plant = Plant(lung, valve, peep=spec.target.peep)
    targets = build_targets(spec)
    points = spec.operating_points
    if tw is not None and "operating_points" not in spec.model_fields_set:
        # a twin's valve curve is its own: linearise at the command that holds PEEP
        points = [PERCENT_PER_FRACTION * tw.actuators.rest_commands[0]]
    u0 = design_point(spec) if tw is None else points[0]
    linear = LinearPlant.from_plant(plant, u0, rise_pressure(spec), spec.dt)
    ctx = _Context(spec, lung, valve, plant, targets, u0, linear, tw)
    factory = CONTROLLERS.get(spec.controller.type)
    if factory is None:
        raise SpecError(f"{spec.path}: controller.type: {spec.controller.type!r} has no controller factory; "
                        f"valid: {', '.join(CONTROLLERS)}")
    controller, info = factory(ctx)
    ops = analyse_operating_points(spec, plant, controller, info, points)
    return Design(spec, lung, lung_info, diagnosis, replay, valve, plant, linear, targets, controller, info, ops,
                  tw.actuators if tw is not None else None)


def simulate(design: Design, noise_std: float = 0.0, seed: int = 0, *, lung=None, controller=None,
             copies: int = 1):
    """The design's closed loop on its own plant over its target breaths (noise-free by default;
    seeded sensor noise of ``noise_std`` cmH2O otherwise): its lung behind its valve, or a twin's lung
    behind the twin's valves. ``lung`` replaces the design's lung (e.g. a population's), ``controller``
    the design's controller (e.g. the same law with gain arrays of shape ``(copies * n_breaths,)``);
    ``copies`` runs the target breaths that many times side by side (copy-major rows). Returns the
    ``ClosedLoopResult``."""
    from ventctl.sim.closed_loop import simulate_closed_loop

    spec = design.spec
    target, u_out = (np.tile(a, (copies, 1)) for a in (design.targets.pressure, design.targets.u_out))
    actuator = design.actuator.for_driver() if design.actuator is not None else None
    return simulate_closed_loop(design.lung if lung is None else lung, controller if controller is not None else design.controller, target,
                                u_out, spec.dt, valve=design.valve, peep=spec.target.peep, r_exhale=spec.r_exhale,
                                noise_std=noise_std, rng=np.random.default_rng(seed), actuator=actuator)


def margins_table(design: Design) -> list[dict]:
    """One row per operating point: u_in %, valve gain, effective R and C, and the loop's margins
    (None for an MPC)."""
    out = []
    for op in design.operating_points:
        m = op.margins
        out.append({"u_in": op.u_in, "valve_gain": op.valve_gain, "R_eff": op.R_eff, "C_eff": op.C_eff,
                    "stable": m.stable if m else None, "gain_margin_db": m.gain_margin_db if m else None,
                    "phase_margin_deg": m.phase_margin_deg if m else None,
                    "delay_margin_s": m.delay_margin_s if m else None, "ms": m.ms if m else None})
    return out
