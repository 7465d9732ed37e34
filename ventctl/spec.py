"""YAML controller design specs (pydantic models).

A design spec holds one whole design: the lung (a model chain with parameters, or ``fit_from`` a
replay) or a fitted twin of a real ventilator as the plant (``plant: {twin: twin.yaml}``), the valve,
the operating points, the target breaths, the controller, the data to compare with, and the
requirements the design must meet. Every unit is stated in the schema
(``ventctl spec --schema``).

A spec that is not valid raises :class:`~ventctl.errors.SpecError` with one message per bad field,
each naming the field's YAML path and line, what is wrong and what would be valid, e.g.
``design.yaml:14: controller.tuning.method: 'imx' is not one of imc, simc, pole, grid, search``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

import yaml
from pydantic import (AfterValidator, BaseModel, ConfigDict, Field, PrivateAttr, ValidationError, field_validator,
                      model_validator)

from ventctl import limits
from ventctl.defaults import DT_S, OPERATING_POINTS_PCT, PEEP_CMH2O, R_EXHALE_CMH2O_S_PER_L, RR_PER_MIN, TI_S
from ventctl.errors import ModelError, SpecError, VentctlError

PositiveFloat = Annotated[float, Field(gt=0)]
NonNegFloat = Annotated[float, Field(ge=0)]


def _bounded(bound: limits.Bound, kind=float):
    """A field type checked against a :class:`ventctl.limits.Bound` (its range shown in the schema)."""
    def check(v):
        msg = bound.problem(v)
        if msg is not None:
            raise ValueError(msg)
        return v

    return Annotated[kind, Field(json_schema_extra={"minimum": bound.lo, "maximum": bound.hi}), AfterValidator(check)]


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)


class LungSpec(_Strict):
    """The lung: a model chain with parameters, or identified from a replay."""

    model: str = Field("single_compartment", description="Model chain: a base model and effects joined by '+', "
                       "e.g. 'single_compartment+rohrer_resistance+circuit_compliance'.")
    params: dict[str, float] = Field(default_factory=dict, description="Parameter values in user units: "
                                     "R cmH2O/(L/s), C mL/cmH2O, P0 cmH2O, K1 cmH2O/(L/s), K2 cmH2O/(L/s)^2, "
                                     "E2 cmH2O/L^2, I cmH2O s^2/L, R2 cmH2O/(L/s), C2 mL/cmH2O, Ct mL/cmH2O, "
                                     "G L/s/cmH2O, delay s.")
    fit_from: str | None = Field(None, description="Replay file to identify the lung from (path relative to "
                                 "the spec; prefix 'bundled/': the repository's data/).")
    diagnose: bool = Field(True, description="With fit_from: run the missing-effect diagnosis and report it.")
    add: list[str] = Field(default_factory=list, description="Effects to add to the model before fitting "
                           "(the 'add the missing effect' step).")

    @field_validator("model")
    @classmethod
    def _chain_is_known(cls, v: str) -> str:
        from ventctl.physics.effects import parse_chain

        try:
            parse_chain(v)
        except ModelError as e:
            raise ValueError(str(e)) from None
        return v

    @field_validator("add")
    @classmethod
    def _effects_are_known(cls, v: list[str]) -> list[str]:
        from ventctl.physics.effects import effect_class

        for name in v:
            try:
                effect_class(name)
            except ModelError as e:
                raise ValueError(str(e)) from None
        return v

    @model_validator(mode="after")
    def _params_in_bounds(self):
        from ventctl.physics.effects import PARAMS

        for name, value in self.params.items():
            if name not in PARAMS:
                raise ValueError(f"params: unknown parameter {name!r}; valid: {', '.join(PARAMS)}")
            try:
                PARAMS[name].check(value, "lung.params")
            except ModelError as e:
                raise ValueError(str(e).removeprefix("lung.params: ")) from None
        if self.fit_from is None and not ({"R", "C"} <= set(self.params) or "K1" in self.params):
            raise ValueError("give the lung's parameters (at least R and C) or fit_from: <replay file>")
        return self


class PlantSpec(_Strict):
    """A fitted twin of a real ventilator as the plant (``ventctl twin fit``): one recording's lung and
    the twin's identified valves (the leave-one-test-out fold that held that recording out, when the
    twin has the folds). Replaces ``lung`` and ``valve``; the controller runs the firmware's law
    (``controller.type: respiraworks_pi``)."""

    twin: str = Field(description="Twin file written by 'ventctl twin fit --out' (path relative to the spec).")
    recording: str | int | None = Field(None, description="Which of the twin's lungs: a recording's file name or its "
                                  "CoVent test number (default: the twin's first).")


class ValveSpec(_Strict):
    """The inspiratory valve."""

    type: Literal["tanh", "table"] = Field("tanh", description="'tanh': the field's simulator valve; "
                                           "'table': the SMC PVQ31 calibration (with hysteresis).")
    time_constant: NonNegFloat = Field(0.0, description="First-order valve dynamics, s (0: static).")
    dead_time: NonNegFloat = Field(0.0, description="Valve dead time, s.")


class TargetSpec(_Strict):
    """The target breaths: PEEP -> PIP (held for ti) -> PEEP."""

    peep: NonNegFloat = Field(PEEP_CMH2O, description="PEEP, cmH2O.")
    pip: list[PositiveFloat] = Field(default_factory=lambda: [25.0], description="PIP of the target breaths, cmH2O "
                                     "(several values: one set of breaths each).", min_length=limits.PIP_LEVELS.lo,
                                     max_length=limits.PIP_LEVELS.hi)
    ti: _bounded(limits.TI) = Field(TI_S, description="Inspiratory time, s.")
    rr: _bounded(limits.RR) = Field(RR_PER_MIN, description="Respiratory rate, breaths/min.")
    ramp: NonNegFloat = Field(0.0, description="Rise time of the target from PEEP to PIP, s.")
    breaths: _bounded(limits.BREATHS_PER_PIP, int) = Field(3, description="Breaths per PIP value.")

    @field_validator("pip", mode="before")
    @classmethod
    def _scalar_pip(cls, v):
        return [v] if isinstance(v, (int, float)) else v

    @model_validator(mode="after")
    def _consistent(self):
        if any(p <= self.peep for p in self.pip):
            raise ValueError(f"pip: every PIP must exceed PEEP ({self.peep:g} cmH2O)")
        if self.ti >= 60.0 / self.rr:
            raise ValueError(f"ti: {self.ti:g} s does not fit in a breath of {60.0 / self.rr:g} s at rr {self.rr:g}/min")
        return self


class GainsSpec(_Strict):
    """PID gains (u_in % per cmH2O of error)."""

    kp: NonNegFloat = Field(description="Proportional gain, %/cmH2O.")
    ki: NonNegFloat = Field(0.0, description="Integral gain, %/(cmH2O s).")
    kd: NonNegFloat = Field(0.0, description="Derivative gain, % s/cmH2O.")


class TuningSpec(_Strict):
    """How to tune the controller."""

    method: Literal["imc", "simc", "pole", "grid", "search", "mpc"] = Field(
        "simc", description="Analytic (imc, simc, pole), search (grid, search), or mpc.")
    closed_loop_time_constant: PositiveFloat | None = Field(
        None, description="Desired closed-loop time constant (IMC lambda / SIMC tau_c; pole placement: "
        "1/w of the dominant pair), s.")
    operating_point: Annotated[float, Field(ge=0, le=100)] | None = Field(
        None, description="Valve command u_in to linearise at, % (default: the first of operating_points).")


class MPCWeightsSpec(_Strict):
    """MPC stage-cost weights (relative: only their ratios matter); omitted ones keep the MPC's
    defaults (:class:`ventctl.control.mpc.MPCWeights`)."""

    pressure: NonNegFloat | None = Field(None, description="On the squared tracking error, 1/cmH2O^2 (default 1).")
    flow_rate: NonNegFloat | None = Field(None, description="On the squared valve-flow change per sample, "
                                          "1/(L/s)^2 (default 50).")
    flow: NonNegFloat | None = Field(None, description="On the squared deviation of the valve flow from its "
                                     "steady-state value, 1/(L/s)^2 (default 0).")
    slack_linear: NonNegFloat | None = Field(None, description="Exact (L1) penalty of a pressure-limit "
                                             "violation, 1/cmH2O (default 100).")
    slack_quadratic: NonNegFloat | None = Field(None, description="Quadratic penalty of a pressure-limit "
                                                "violation, 1/cmH2O^2 (default 10).")


class ControllerSpec(_Strict):
    """The controller: a PID (given gains or tuned), a gain-scheduled PID, or an MPC."""

    type: Literal["pid", "scheduled_pid", "mpc", "respiraworks_pi"] = Field(
        "pid", description="Controller family (respiraworks_pi: the RespiraWorks firmware's PI law, which also "
        "commands the exhale valve; on a twin plant only).")
    gains: GainsSpec | None = Field(None, description="Fixed PID gains (type pid; type respiraworks_pi: kp, ki in "
                                    "the same units, default the firmware's kp and scheduled ki).")
    tuning: TuningSpec | None = Field(None, description="Tuning method (when gains are not given).")
    bias: Annotated[float, Field(ge=0, le=100)] = Field(0.0, description="Constant command feed-forward, %.")
    feedforward: bool = Field(False, description="Feed-forward through the valve's inverse characteristic.")
    setpoint_weight: Annotated[float, Field(ge=0, le=1)] = Field(
        1.0, description="Set-point weight b of the proportional term (1: plain PID; lower: less overshoot).")
    horizon: _bounded(limits.MPC_HORIZON, int) = Field(30, description="MPC horizon, steps.")
    weights: MPCWeightsSpec = Field(default_factory=MPCWeightsSpec, description="MPC stage-cost weights.")
    pressure_limit_margin: NonNegFloat = Field(5.0, description="MPC hard pressure limit above PIP, cmH2O.")

    @model_validator(mode="after")
    def _complete(self):
        if self.type == "pid" and self.gains is None and self.tuning is None:
            raise ValueError("a pid controller needs gains: {kp, ki, kd} or tuning: {method: ...}")
        if self.gains is not None and self.tuning is not None:
            raise ValueError("give gains or tuning, not both")
        return self


class RequirementsSpec(_Strict):
    """What the design must meet (each optional)."""

    max_overshoot_pct: NonNegFloat | None = Field(None, description="Maximum overshoot, % of PIP - PEEP.")
    max_rise_time_s: PositiveFloat | None = Field(None, description="Maximum 10-90 % rise time, s.")
    max_settling_time_s: PositiveFloat | None = Field(None, description="Maximum 5 % settling time, s.")
    max_ringing: NonNegFloat | None = Field(None, description="Maximum ringing: target-band crossings after the first peak.")
    min_phase_margin_deg: NonNegFloat | None = Field(None, description="Minimum phase margin, degrees.")
    min_gain_margin_db: NonNegFloat | None = Field(None, description="Minimum gain margin, dB.")
    max_l1_loss: NonNegFloat | None = Field(None, description="Maximum mean per-breath L1 loss, cmH2O s.")
    max_plateau_error_cmh2o: NonNegFloat | None = Field(
        None, description="Maximum |plateau pressure - PIP| of any breath (mean over the plateau tail), cmH2O.")
    max_open_loop_mae: NonNegFloat | None = Field(None, description="Maximum open-loop MAE of the model, cmH2O.")


class DesignSpec(_Strict):
    """A whole controller design."""

    name: str = Field(description="Name of the design.")
    description: str = Field("", description="Free text.")
    dt: _bounded(limits.DT) = Field(DT_S, description="Control period, s.")
    r_exhale: PositiveFloat = Field(R_EXHALE_CMH2O_S_PER_L, description="Open exhalation-limb resistance, cmH2O/(L/s).")
    lung: LungSpec | None = Field(None, description="The lung (required unless plant names a twin).")
    plant: PlantSpec | None = Field(None, description="A fitted twin as the plant (instead of lung and valve).")
    valve: ValveSpec = Field(default_factory=ValveSpec)
    operating_points: list[Annotated[float, Field(ge=0, le=100)]] = Field(
        default_factory=lambda: list(OPERATING_POINTS_PCT), description="Valve commands u_in to linearise at, %.")
    target: TargetSpec = Field(default_factory=TargetSpec)
    controller: ControllerSpec
    data: list[str] = Field(default_factory=list, description="Replay files or directories to compare with "
                            "(paths relative to the spec; prefix 'bundled/': the repository's data/; 'realdata/': the "
                            "real-data directory).")
    requirements: RequirementsSpec = Field(default_factory=RequirementsSpec)

    #: file the spec was read from (set by :func:`load_spec`; not part of the YAML)
    _path: str = PrivateAttr("")

    @model_validator(mode="after")
    def _one_plant(self):
        if self.lung is None and self.plant is None:
            raise ValueError("lung: required field is missing (or give plant: {twin: <twin.yaml>} instead)")
        if self.lung is not None and self.plant is not None:
            raise ValueError("plant: a twin plant has its own lung; give lung: or plant:, not both")
        if (self.plant is not None) != (self.controller.type == "respiraworks_pi"):
            raise ValueError("controller.type respiraworks_pi runs on a twin plant (plant: {twin: ...}) and a twin "
                             "plant runs respiraworks_pi: the twin's exhale valve needs the command the firmware's "
                             "law maps (pid, scheduled_pid and mpc command the inhale valve only)")
        if self.controller.type == "respiraworks_pi" and (self.controller.tuning is not None
                                                          or (self.controller.gains and self.controller.gains.kd)):
            raise ValueError("controller: respiraworks_pi takes gains: {kp, ki} (no kd, no tuning; the re-tuning "
                             "on twins is ventctl.twin.redesign.retune)")
        return self

    @model_validator(mode="after")
    def _bounded_work(self):
        t = self.target
        try:
            limits.check_batch(len(t.pip) * t.breaths, t.rr, self.dt, "target", "fewer target.breaths or pip levels")
            if self.controller.type == "mpc":
                limits.check_batch(len(t.pip) * t.breaths, t.rr, self.dt, "controller.type mpc",
                                   "fewer target.breaths or pip levels", limits.MAX_MPC_SOLVES,
                                   f"time bound of {limits.MAX_MPC_SOLVES:,} MPC solves")
            if self.controller.tuning is not None and self.controller.tuning.method in ("grid", "search"):
                limits.check_batch(limits.GRID_CANDIDATES * len(t.pip), t.rr, self.dt,
                                   f"controller.tuning.method {self.controller.tuning.method}",
                                   "fewer target.pip levels")
        except limits.LimitError as e:
            raise ValueError(str(e)) from None
        return self

    @property
    def path(self) -> str:
        return self._path

    def resolve(self, p: str) -> Path:
        """A path in the spec: ``bundled/...`` is in the repository's data/, ``realdata/...`` in the real-data
        directory (``$VENTCTL_DATA`` or ../shared/data, see :mod:`ventctl.datapaths`), anything else is
        relative to the spec's directory."""
        from ventctl.datapaths import BUNDLED_DATA, find_data_dir

        if p == "bundled" or p.startswith("bundled/"):
            return BUNDLED_DATA / p.removeprefix("bundled").lstrip("/")
        if p == "realdata" or p.startswith("realdata/"):
            return find_data_dir(required=True) / p.removeprefix("realdata").lstrip("/")
        q = Path(p)
        return q if q.is_absolute() or not self.path else Path(self.path).parent / q


# ------------------------------------------------------------------ loading with line numbers
def _line_of(node, loc) -> int | None:
    """1-based line of the YAML node at pydantic location ``loc`` (deepest node found)."""
    if node is None:
        return None
    line = node.start_mark.line + 1 if node is not None else None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            nxt = next((v for k, v in node.value if getattr(k, "value", None) == key), None)
            if nxt is None:
                break
            node = nxt
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
        else:
            break
        line = node.start_mark.line + 1
    return line


def _message(err: dict) -> str:
    t = err["type"]
    if t == "literal_error":
        expected = err.get("ctx", {}).get("expected", "")
        valid = ", ".join(x.strip().strip("'") for x in expected.replace(" or ", ",").split(","))
        return f"{err['input']!r} is not one of {valid}"
    if t == "extra_forbidden":
        return "unknown key (not part of the schema; see 'ventctl spec --schema')"
    if t == "missing":
        return "required field is missing"
    msg = err["msg"]
    return msg.removeprefix("Value error, ")


def _format_errors(path: str, root, exc: ValidationError) -> list[str]:
    out = []  # (line, message), sorted by line
    for err in exc.errors():
        loc = [k for k in err["loc"] if not (isinstance(k, str) and k.startswith("function-"))]
        field = ".".join(str(k) for k in loc) or "(top level)"
        line = _line_of(root, loc)
        where = f"{path}:{line}" if line else path
        out.append((line or 0, f"{where}: {field}: {_message(err)}"))
    return [m for _, m in sorted(out, key=lambda x: x[0])]


def load_spec(path: str | Path) -> DesignSpec:
    """Read and validate a YAML design spec.

    Raises
    ------
    SpecError
        With one line per bad field (``file:line: field.path: what is wrong``) in ``.messages``.
    """
    p = str(path)
    try:
        text = Path(p).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise SpecError(f"{p}: no such spec file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise SpecError(f"{p}: cannot read the spec ({e.__class__.__name__}: {e})") from None
    try:
        root = yaml.compose(text)
        data = yaml.safe_load(text)
    except yaml.YAMLError as e:
        mark = getattr(e, "problem_mark", None)
        where = f"{p}:{mark.line + 1}" if mark is not None else p
        problem = getattr(e, "problem", None) or str(e)
        raise SpecError(f"{where}: not valid YAML: {problem}") from None
    if not isinstance(data, dict):
        raise SpecError(f"{p}: a design spec is a YAML mapping (name:, lung:, controller:, ...), "
                        f"not {type(data).__name__}")
    return validate_spec(data, p, root)


def validate_spec(data: dict, path: str | Path = "", root=None) -> DesignSpec:
    """Validate a spec given as a mapping (e.g. built from CLI options); ``path`` is where relative
    paths in it are resolved from and what error messages name (``root``: its YAML node, for lines).

    Raises
    ------
    SpecError
        One line per bad field, ``path[:line]: field.path: what is wrong``.
    """
    p = str(path)
    try:
        spec = DesignSpec.model_validate(data)
    except ValidationError as e:
        messages = _format_errors(p or "spec", root, e)
        raise SpecError("; ".join(messages), messages) from None
    spec._path = p
    if spec.plant is not None:
        spec = _with_twin(spec, p, root)
    return spec


def _with_twin(spec: DesignSpec, path: str, root) -> DesignSpec:
    """Check the twin of ``plant`` before any work (the file exists, is a twin, has the named
    recording) and run the design at the twin's sample period (its valves' dynamics are sampled
    there): ``dt`` defaults to it, another given ``dt`` is an error."""
    from ventctl.twin.model import load_twin

    def fail(keys, msg):
        line = _line_of(root, keys) if root is not None else None
        where = f"{path or 'spec'}:{line}" if line else (path or "spec")
        raise SpecError(f"{where}: {'.'.join(keys)}: {msg}", [f"{where}: {'.'.join(keys)}: {msg}"])

    try:
        twin = load_twin(spec.resolve(spec.plant.twin))
    except VentctlError as e:
        fail(["plant", "twin"], str(e))
    if not twin.lungs:
        fail(["plant", "twin"], "the twin has no lungs")
    if spec.plant.recording is not None:
        try:
            twin.lung(spec.plant.recording)
        except VentctlError as e:
            fail(["plant", "recording"], str(e))
    dt = twin.actuators.dt
    if "dt" in spec.model_fields_set and abs(spec.dt - dt) > 1e-12:
        fail(["dt"], f"{spec.dt:g} s is not the twin's sample period {dt:g} s (its valves' lags and delays are "
                     "sampled there); leave dt out or give that")
    out = spec.model_copy(update={"dt": dt})
    out._path = spec.path
    return out


def json_schema() -> dict:
    """The JSON schema of a design spec (every unit in the field descriptions)."""
    return DesignSpec.model_json_schema()


def reference_markdown() -> str:
    """The spec reference (docs/spec.md), generated from the schema: every section, field, type,
    default and description (with its unit)."""
    schema = json_schema()
    defs = schema.get("$defs", {})
    lines = ["# Design spec reference", "",
             "Generated from the schema (`ventctl spec --schema`); do not edit by hand: "
             "`ventctl spec --markdown > docs/spec.md` regenerates it.", ""]

    def typ(p: dict) -> str:
        if "$ref" in p:
            return p["$ref"].split("/")[-1]
        if "anyOf" in p:
            return " or ".join(typ(a) for a in p["anyOf"])
        if "enum" in p:
            return " | ".join(repr(v) for v in p["enum"])
        if "const" in p:
            return repr(p["const"])
        if p.get("type") == "array":
            return f"list of {typ(p.get('items', {}))}"
        if p.get("type") == "object" and "additionalProperties" in p and isinstance(p["additionalProperties"], dict):
            return f"mapping of {typ(p['additionalProperties'])}"
        bounds = [f"{k.replace('exclusiveMinimum', '>').replace('exclusiveMaximum', '<').replace('minimum', '>=').replace('maximum', '<=')} {p[k]}"
                  for k in ("exclusiveMinimum", "minimum", "exclusiveMaximum", "maximum") if k in p]
        return p.get("type", "any") + (f" ({', '.join(bounds)})" if bounds else "")

    def section(title: str, s: dict) -> None:
        lines.extend([f"## {title}", "", s.get("description", "").strip(), "",
                      "| field | type | default | description |", "|---|---|---|---|"])
        required = set(s.get("required", []))
        for name, p in s.get("properties", {}).items():
            default = "required" if name in required else (repr(p["default"]) if "default" in p else "(its defaults)")
            desc = p.get("description", "").replace("|", "/").replace("\n", " ")
            lines.append(f"| `{name}` | {typ(p).replace('|', '/')} | {default} | {desc} |")
        lines.append("")

    section("DesignSpec (top level)", schema)
    for name in sorted(defs):
        section(name, defs[name])
    return "\n".join(lines).rstrip() + "\n"
