"""``ventctl evaluate``: a whole design, from its spec to its verdict, as a pure function returning data.

Pipeline (one way)::

    spec ─▶ Design (ventctl.design.build_design: lung given or identified + diagnosed, valve, plant,
            controller, margins at the operating points)
         ─▶ open-loop test on the data ─▶ closed-loop simulation on the target breaths ─▶ metrics
         ─▶ predicted vs measured ─▶ requirements (PASS/FAIL, each naming the breath or operating
            point that decided it)
         ─▶ robustness: the same controller over a seeded lung population (worst case, distribution)

The result is an :class:`Evaluation` of typed sections (``to_dict()`` is results.json). Nothing here
prints or writes: :mod:`ventctl.report.evaluation` renders the result, the CLI prints it.
Deterministic: the same spec and data give the same numbers (seeded noise, no wall-clock budgets).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np

from ventctl.datapaths import PROJECT_ROOT
from ventctl.design import Design, build_design, simulate
from ventctl.feasibility import limiting_causes
from ventctl.identify.fit import fit, fit_single_compartment
from ventctl.io import read_replays
from ventctl.jsonsafe import jsonable
from ventctl.metrics import closed_loop_metrics, plateau_error, replay_metrics
from ventctl.replay import Replay
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.openloop import batch_breaths, simulate_command_driven, simulate_flow_driven
from ventctl.spec import DesignSpec, load_spec

#: the design ``ventctl evaluate`` runs when no spec is given
DEFAULT_SPEC = PROJECT_ROOT / "designs" / "default.yaml"
#: sensor noise of the simulated closed loop, cmH2O (seeded: results stay deterministic)
SIM_NOISE_CMH2O = 0.1
#: seed of the simulated sensor noise
SIM_SEED = 0
#: summary metrics compared between prediction and measurement
COMPARED_METRICS = ("rise_time", "overshoot", "settling_5", "ring_crossings", "l1", "sse")
#: per-breath metric, unit and description of each closed-loop requirement (upper limits)
BREATH_REQUIREMENTS = {
    "max_overshoot_pct": ("overshoot", "%"),
    "max_rise_time_s": ("rise_time", "s"),
    "max_settling_time_s": ("settling_5", "s"),
    "max_ringing": ("ring_crossings", "crossings"),
}


#: lungs of the robustness population of every evaluation (the nominal lung included)
POPULATION_SIZE = 24
#: seed of the population sample (the population is part of the deterministic result)
POPULATION_SEED = 15
#: resistance and compliance range of the population's other lungs, cmH2O/(L/s) and mL/cmH2O
POPULATION_R_RANGE = (5.0, 50.0)
POPULATION_C_RANGE = (10.0, 50.0)
#: relative mismatch of the design lung's resistance and compliance in the population
POPULATION_MISMATCH = 0.30
#: test leak of the population's leaky lungs, L/min at LEAK_REF_PRESSURE_CMH2O
LEAK_L_PER_MIN = 6.0
#: pressure the test leak is specified at, cmH2O
LEAK_REF_PRESSURE_CMH2O = 20.0
#: metrics of the population section: key, unit, description
POPULATION_METRICS = (("overshoot", "%", "overshoot, worst breath"),
                      ("rise_time", "s", "10-90 % rise, worst breath"),
                      ("plateau_error", "cmH2O", "plateau error (pressure - PIP), largest |.| over breaths"),
                      ("l1", "cmH2O*s", "L1 loss, mean over breaths"))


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
    """One requirement of the spec, checked on the evaluated design.

    Attributes
    ----------
    name : str
        The spec's requirement key (``max_overshoot_pct``, ...).
    limit : float
        Its limit, in ``unit``.
    value : float or None
        The deciding value (the worst breath / operating point / replay), in ``unit``; None when it
        could not be measured (then the requirement fails and ``detail`` says why).
    unit : str
    passed : bool
    detail : str
        How the value was taken, or why it is missing.
    breath : int or None
        Index of the target breath that decided it (row of the closed-loop batch), if a breath did.
    pip : float or None
        That breath's target PIP, cmH2O.
    operating_point : float or None
        Valve command u_in (%) of the operating point that decided it, if one did.
    replay : str or None
        The replay that decided it (open-loop requirements).
    cause : str
        For a failed closed-loop requirement: why the plant or the controller family cannot meet it
        (:func:`ventctl.feasibility.limiting_causes`: the actuator's bound, the PI frontier); else "".
    """

    name: str
    limit: float
    value: float | None
    unit: str
    passed: bool
    detail: str = ""
    breath: int | None = None
    pip: float | None = None
    operating_point: float | None = None
    replay: str | None = None
    cause: str = ""

    @property
    def where(self) -> str:
        """Human-readable: what decided it."""
        parts = []
        if self.breath is not None:
            parts.append(f"breath {self.breath} (PIP {self.pip:g} cmH2O)" if self.pip is not None
                         else f"breath {self.breath}")
        if self.operating_point is not None:
            parts.append(f"u_in {self.operating_point:g} %")
        if self.replay is not None:
            parts.append(self.replay)
        return ", ".join(parts + ([self.detail] if self.detail else []))


@dataclass(frozen=True)
class ClosedLoop:
    """The simulated closed loop on the design's lung over its target breaths.

    Attributes
    ----------
    stable : bool
    max_pressure : float
        cmH2O.
    summary : dict
        Per metric: mean, min, max, ... over breaths (:meth:`ventctl.metrics.MetricsBatch.summary`).
    per_breath : list of dict
        Each breath's metrics (:mod:`ventctl.metrics` keys) with ``target_pip`` (cmH2O).
    by_pip : dict
        Mean of each metric per PIP level (key: the PIP as text).
    result : ClosedLoopResult
        The simulated signals (not in the JSON).
    metrics : MetricsBatch
        (not in the JSON)
    """

    stable: bool
    max_pressure: float
    summary: dict
    per_breath: list
    by_pip: dict
    result: object = field(repr=False, default=None)
    metrics: object = field(repr=False, default=None)

    def to_dict(self) -> dict:
        return {"stable": self.stable, "max_pressure": self.max_pressure, "summary": self.summary,
                "per_breath": self.per_breath, "by_pip": self.by_pip}


@dataclass(frozen=True)
class Comparison:
    """Predicted (this design) vs measured (the recording's own controller) summary metrics of one replay;
    ``recorded_loop``: the recording's own controller re-simulated on the models (synthetic PI grids)."""

    replay: str
    measured: dict
    predicted: dict
    recorded_loop: dict | None = None

    def to_dict(self) -> dict:
        d = {"replay": self.replay, "measured": self.measured, "predicted": self.predicted}
        if self.recorded_loop is not None:
            d["recorded_loop"] = self.recorded_loop
        return d


@dataclass(frozen=True)
class PopulationLung:
    """One lung of the robustness population and the design's closed loop on it.

    Attributes
    ----------
    kind : str
        ``"nominal"`` (the design's own lung), ``"mismatch"`` (its resistance and compliance scaled by
        ``r_factor``, ``c_factor``) or ``"range"`` (a single compartment of R, C from the population
        range).
    R, C : float
        Resistance cmH2O/(L/s) (for a Rohrer lung: its K1) and compliance mL/cmH2O.
    r_factor, c_factor : float
        Scale of the design lung's resistance and compliance parameters (1 for ``range`` lungs).
    leak : float
        Leak conductance G, L/s/cmH2O (0: no leak).
    stable : bool
        Every breath stayed finite and bounded.
    overshoot, rise_time, plateau_error, l1 : float or None
        Worst-breath overshoot %, worst-breath 10-90 % rise s (None: some breath never reached 90 %
        of its step), plateau error cmH2O (mean pressure minus PIP over the plateau tail, the breath of
        largest magnitude), mean L1 cmH2O s.
    """

    kind: str
    R: float
    C: float
    r_factor: float
    c_factor: float
    leak: float
    stable: bool
    overshoot: float | None
    rise_time: float | None
    plateau_error: float | None
    l1: float | None


@dataclass(frozen=True)
class Population:
    """The design's closed loop over a seeded, bounded lung population (noise-free).

    Attributes
    ----------
    lungs : list of PopulationLung
        ``lungs[0]`` is the design's own lung.
    seed : int
    """

    lungs: list
    seed: int

    def distribution(self, key: str) -> dict:
        """Median, p90 and worst of one metric over the lungs (worst: largest; for the plateau error
        median and p90 of its magnitude and the worst signed, of largest magnitude), with the lung index of the worst and how many lungs lack the metric
        (unstable or never reaching 90 %: they count as failing, the worst is then None)."""
        vals = np.array([np.nan if getattr(m, key) is None else getattr(m, key) for m in self.lungs], float)
        missing = int(np.sum(~np.isfinite(vals)))
        mag = np.abs(vals) if key == "plateau_error" else vals
        ok = np.isfinite(vals)
        if not ok.any():
            return {"median": None, "p90": None, "worst": None, "worst_lung": None, "missing": missing}
        i = int(np.nanargmax(mag))
        return {"median": float(np.median(mag[ok])), "p90": float(np.percentile(mag[ok], 90)),
                "worst": None if missing else float(vals[i]), "worst_lung": None if missing else i,
                "missing": missing}

    @property
    def all_stable(self) -> bool:
        return all(m.stable for m in self.lungs)

    def table(self) -> list[dict]:
        """One row per metric (what the report renders): metric, unit, description, median, p90, worst,
        the worst lung's R, C and leak, missing count; last row the stable count."""
        rows = []
        for key, unit, desc in POPULATION_METRICS:
            d = self.distribution(key)
            w = self.lungs[d["worst_lung"]] if d["worst_lung"] is not None else None
            rows.append({"metric": key, "unit": unit, "description": desc, **d,
                         "worst_R": w.R if w else None, "worst_C": w.C if w else None,
                         "worst_leak": w.leak if w else None})
        rows.append({"metric": "stable", "unit": "lungs", "description": "stable closed loops",
                     "median": None, "p90": None, "worst": sum(m.stable for m in self.lungs),
                     "worst_lung": None, "missing": sum(not m.stable for m in self.lungs)})
        return rows

    def to_dict(self) -> dict:
        return jsonable({"n_lungs": len(self.lungs), "seed": self.seed, "all_stable": self.all_stable,
                         "ranges": {"R": list(POPULATION_R_RANGE), "C": list(POPULATION_C_RANGE),
                                    "mismatch": POPULATION_MISMATCH,
                                    "leak_l_per_min_at_20_cmh2o": LEAK_L_PER_MIN},
                         "distribution": {k: self.distribution(k) for k, _, _ in POPULATION_METRICS},
                         "lungs": [asdict(m) for m in self.lungs]})


@dataclass(frozen=True)
class Evaluation:
    """Everything ``ventctl evaluate`` found, in typed sections. ``to_dict()`` gives the JSON (stable
    keys).

    Attributes
    ----------
    design : Design
        The design (spec, lung, valve, plant, controller, operating points).
    open_loop : list of OpenLoopRow
    closed_loop : ClosedLoop
    comparison : list of Comparison
    requirements : list of Requirement
    replays : list of Replay
        The data the design was compared with.
    """

    design: Design
    open_loop: list
    closed_loop: ClosedLoop
    comparison: list
    requirements: list
    replays: list = field(default_factory=list, repr=False)
    population: Population | None = None

    @property
    def spec(self) -> DesignSpec:
        return self.design.spec

    @property
    def lung(self):
        return self.design.lung_info

    @property
    def diagnosis(self) -> dict | None:
        return self.design.diagnosis

    @property
    def controller(self):
        return self.design.info

    @property
    def operating_points(self) -> list:
        return self.design.operating_points

    @property
    def passed(self) -> bool:
        """Every requirement passes (a spec without requirements passes)."""
        return all(r.passed for r in self.requirements)

    @property
    def failed(self) -> list:
        """The requirements that fail."""
        return [r for r in self.requirements if not r.passed]

    def to_dict(self) -> dict:
        return jsonable({
            "spec": {"name": self.spec.name, "path": self.spec.path},
            "lung": self.lung.to_dict(),
            "diagnosis": self.diagnosis,
            "open_loop": [asdict(r) for r in self.open_loop],
            "operating_points": [op.to_dict() for op in self.operating_points],
            "controller": self.controller.to_dict(),
            "closed_loop": self.closed_loop.to_dict(),
            "comparison": [c.to_dict() for c in self.comparison],
            "requirements": [asdict(r) for r in self.requirements],
            "population": self.population.to_dict() if self.population is not None else None,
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


def check_requirements(spec: DesignSpec, closed: ClosedLoop, ops: list, open_loop: list) -> list[Requirement]:
    """Each requirement of the spec against the worst case of the evaluated design.

    A closed-loop requirement is decided by its worst breath; a breath on which the metric could not
    be measured (e.g. no rise time: the pressure never reached 90 % of the step; or an unstable
    loop) **fails** it, and the row names that breath. Margin requirements are decided by the worst
    operating point; one without margins (unstable loop, closed valve) fails it.
    """
    req = spec.requirements
    pb = closed.per_breath
    out = []

    for name, (key, unit) in BREATH_REQUIREMENTS.items():
        limit = getattr(req, name)
        if limit is None:
            continue
        missing = [i for i, b in enumerate(pb) if b.get(key) is None]
        if missing or not pb:
            i = missing[0] if missing else None
            out.append(Requirement(name, float(limit), None, unit, False,
                                   f"{key} not measurable on {len(missing)} of {len(pb)} breaths"
                                   + (" (the pressure never reached 90 % of the step)" if key == "rise_time" else ""),
                                   breath=i, pip=pb[i]["target_pip"] if i is not None else None))
            continue
        i = int(np.argmax([b[key] for b in pb]))
        v = float(pb[i][key])
        out.append(Requirement(name, float(limit), v, unit, v <= limit, "worst breath", breath=i,
                               pip=pb[i]["target_pip"]))
    if req.max_plateau_error_cmh2o is not None:
        limit = float(req.max_plateau_error_cmh2o)
        missing = [i for i, b in enumerate(pb) if b.get("sse") is None]
        if missing or not pb:
            i = missing[0] if missing else None
            out.append(Requirement("max_plateau_error_cmh2o", limit, None, "cmH2O", False,
                                   f"plateau error not measurable on {len(missing)} of {len(pb)} breaths",
                                   breath=i, pip=pb[i]["target_pip"] if i is not None else None))
        else:
            i = int(np.argmax([abs(b["sse"]) for b in pb]))
            pe = plateau_error(pb[i]["sse"])    # pressure - PIP, cmH2O
            out.append(Requirement("max_plateau_error_cmh2o", limit, abs(pe), "cmH2O", abs(pe) <= limit,
                                   f"worst breath: plateau {'above' if pe > 0 else 'below'} target by {abs(pe):.2f} cmH2O",
                                   breath=i, pip=pb[i]["target_pip"]))
    if req.max_l1_loss is not None:
        l1 = [b.get("l1") for b in pb]
        if not l1 or any(v is None for v in l1):
            i = next((k for k, v in enumerate(l1) if v is None), None)
            out.append(Requirement("max_l1_loss", float(req.max_l1_loss), None, "cmH2O*s", False,
                                   "L1 not measurable on every breath", breath=i,
                                   pip=pb[i]["target_pip"] if i is not None else None))
        else:
            i = int(np.argmax(l1))
            v = float(np.mean(l1))
            out.append(Requirement("max_l1_loss", float(req.max_l1_loss), v, "cmH2O*s", v <= req.max_l1_loss,
                                   f"mean over breaths (worst: {l1[i]:.3g})", breath=i, pip=pb[i]["target_pip"]))
    for name, attr, unit in (("min_phase_margin_deg", "phase_margin_deg", "deg"),
                             ("min_gain_margin_db", "gain_margin_db", "dB")):
        limit = getattr(req, name)
        if limit is None:
            continue
        bad = [o for o in ops if o.margins is None or not o.margins.stable]
        if bad or not ops:
            o = bad[0] if bad else None
            why = (o.note or ("unstable loop" if o.margins is not None else "no PID loop")) if o else "no operating points"
            out.append(Requirement(name, float(limit), None, unit, False, why,
                                   operating_point=o.u_in if o else None))
            continue
        vals = [getattr(o.margins, attr) for o in ops]
        i = int(np.argmin(vals))
        out.append(Requirement(name, float(limit), float(vals[i]), unit, vals[i] >= limit,
                               "lowest operating point", operating_point=ops[i].u_in))
    if req.max_open_loop_mae is not None:
        if not open_loop:
            out.append(Requirement("max_open_loop_mae", float(req.max_open_loop_mae), None, "cmH2O", False,
                                   "no replay to test on (spec data: is empty)"))
        else:
            i = int(np.argmax([r.mae for r in open_loop]))
            r = open_loop[i]
            out.append(Requirement("max_open_loop_mae", float(req.max_open_loop_mae), float(r.mae), "cmH2O",
                                   r.mae <= req.max_open_loop_mae, "worst replay", replay=r.name))
    return out


def closed_loop_section(design: Design, noise_std: float = SIM_NOISE_CMH2O, seed: int = SIM_SEED) -> ClosedLoop:
    """Simulate the design's closed loop (seeded sensor noise) and score every breath."""
    res = simulate(design, noise_std, seed)
    mb = closed_loop_metrics(res)
    per_breath = [dict(b.to_dict(), target_pip=float(p)) for b, p in zip(mb.breaths(), design.targets.pip)]
    by_pip = {f"{p:g}": _summary_rows([b for b in per_breath if b["target_pip"] == p]) for p in design.spec.target.pip}
    return ClosedLoop(bool(res.stable.all()), float(np.nanmax(res.pressure)), mb.summary(), per_breath, by_pip,
                      res, mb)


_RESISTANCES = ("R", "K1", "K2")     # resistance parameters scaled by a mismatch
_COMPLIANCES = ("C",)


def population_lungs(design: Design, n: int = POPULATION_SIZE, seed: int = POPULATION_SEED) -> list[tuple]:
    """The seeded population: ``(kind, LungModel, r_factor, c_factor, leak)`` for ``n`` lungs.

    Lung 0 is the design's own lung. The others alternate between the design lung with its resistance
    (R, or K1 and K2) and compliance scaled by independent factors in 1 -/+ :data:`POPULATION_MISMATCH`,
    and single compartments with R, C drawn log-uniformly from :data:`POPULATION_R_RANGE`,
    :data:`POPULATION_C_RANGE`; every other pair also gets the test leak (:data:`LEAK_L_PER_MIN` at
    :data:`LEAK_REF_PRESSURE_CMH2O`).
    """
    from ventctl.physics.lung import SingleCompartment

    if n < 1:
        raise ValueError("a population needs at least the nominal lung")
    rng = np.random.default_rng(seed)
    g_leak = LEAK_L_PER_MIN / 60.0 / LEAK_REF_PRESSURE_CMH2O
    nominal = design.lung
    out = [("nominal", nominal, 1.0, 1.0, 0.0)]
    for k in range(1, n):
        leak = g_leak if (k - 1) // 2 % 2 == 1 else 0.0
        if k % 2 == 1:
            fr, fc = rng.uniform(1 - POPULATION_MISMATCH, 1 + POPULATION_MISMATCH, 2)
            p = nominal.params
            lung = nominal.with_params(**{x: p[x] * fr for x in _RESISTANCES if x in p},
                                       **{x: p[x] * fc for x in _COMPLIANCES if x in p})
            kind = "mismatch"
        else:
            lo, hi = np.log(POPULATION_R_RANGE), np.log(POPULATION_C_RANGE)
            R, C = np.exp(rng.uniform(lo[0], lo[1])), np.exp(rng.uniform(hi[0], hi[1]))
            lung, fr, fc, kind = SingleCompartment(float(R), float(C), P0=nominal.P0), 1.0, 1.0, "range"
        if leak:
            # the test leak takes the leak slot (replacing an orifice leak the lung was fitted with)
            own = next((e.name for e in lung.effects if e.slot == "leak" and e.name != "leak"), None)
            lung = lung.without(own) if own else lung
            lung = (lung if "G" in lung.params else lung + "leak").with_params(G=leak)
        out.append((kind, lung, float(fr), float(fc), leak))
    return out


def population_section(design: Design, n: int = POPULATION_SIZE, seed: int = POPULATION_SEED,
                       lungs: list | None = None) -> Population:
    """The design's controller, unchanged, on every lung of the population (``lungs``: explicit
    ``(kind, LungModel, r_factor, c_factor, leak)`` rows, default :func:`population_lungs`), each lung's
    target breaths one batch of the closed-loop driver, noise-free."""
    rows = []
    for kind, lung, fr, fc, leak in (lungs if lungs is not None else population_lungs(design, n, seed)):
        res = simulate(design, lung=lung)
        rows.append(_population_row(kind, lung, fr, fc, leak, res))
    return Population(rows, seed)


def _population_row(kind, lung, fr, fc, leak, res) -> PopulationLung:
    m = closed_loop_metrics(res)
    stable = bool(res.stable.all())

    def worst(x):
        x = np.asarray(x, float)
        return float(np.max(x)) if stable and np.all(np.isfinite(x)) else None

    pe = -np.asarray(m.sse, float)
    plateau = float(pe[np.argmax(np.abs(pe))]) if stable and np.all(np.isfinite(pe)) else None
    l1 = np.asarray(m.l1, float)
    p = lung.params
    return PopulationLung(kind, float(p.get("R", p.get("K1", np.nan))), float(p.get("C", np.nan)), fr, fc, leak,
                          stable, worst(m.overshoot), worst(m.rise_time), plateau,
                          float(np.mean(l1)) if stable and np.all(np.isfinite(l1)) else None)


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
    design = build_design(spec)
    tick("open-loop test")
    open_loop = [open_loop_row(r, design.chain, design.valve, spec.r_exhale) for r in replays]
    tick("closed loop")
    closed = closed_loop_section(design)
    if design.info.type == "mpc":
        st = design.controller.stats()
        solver = {"solves": int(np.sum(st.solves)), "fallbacks": int(np.sum(st.fallbacks))}
        design = replace(design, info=replace(design.info, details={**design.info.details, "solver": solver}))
    tick("metrics")
    comparison = []
    models = {design.lung.name: design.lung}
    if design.lung.name != "single_compartment" and design.fit_replay is not None:
        models["single_compartment"] = fit_single_compartment(design.fit_replay).model
    for r in replays:
        measured = replay_metrics(r).summary()
        recorded = None
        if design.fit_replay is not None and r.path == design.fit_replay.path:
            recorded = recorded_loop_comparison(r, models, design.valve, spec.r_exhale, spec.target.peep)
        comparison.append(Comparison(Path(r.path).name, {k: measured[k]["mean"] for k in COMPARED_METRICS},
                                     {k: closed.summary[k]["mean"] for k in COMPARED_METRICS}, recorded))
    reqs = check_requirements(spec, closed, design.operating_points, open_loop)
    tick("limiting causes")
    causes = limiting_causes(design, reqs)
    reqs = [replace(r, cause=causes.get(r.name, "")) for r in reqs]
    tick("population")
    population = population_section(design)
    return Evaluation(design, open_loop, closed, comparison, reqs, replays, population)


__all__ = ["BREATH_REQUIREMENTS", "COMPARED_METRICS", "ClosedLoop", "Comparison", "DEFAULT_SPEC", "Evaluation",
           "OpenLoopRow", "POPULATION_SIZE", "Population", "PopulationLung", "Requirement", "population_lungs",
           "population_section", "SIM_NOISE_CMH2O", "SIM_SEED", "check_requirements", "closed_loop_section",
           "evaluate", "open_loop_row", "recorded_loop_comparison"]


def _summary_rows(rows: list) -> dict:
    """Mean of each numeric metric over rows (None when no finite value)."""
    out = {}
    for k in COMPARED_METRICS + ("t90", "settling_2", "peep_error", "ring_ptp"):
        vals = [r[k] for r in rows if isinstance(r.get(k), (int, float)) and r.get(k) is not None]
        out[k] = float(np.mean(vals)) if vals else None
    return out
