"""A twin of a real ventilator from its own logs: identified lungs + identified actuators + the
recorded controller, and its YAML file (``ventctl twin fit``).

- **Lungs** (one per recording: each CoVent test is another QuickLung setting): the
  single-compartment model plus the effect :func:`ventctl.identify.diagnose.diagnose` recommends
  (unless its fit carries warnings, e.g. a parameter on its bound: the note says so), fitted
  flow-driven (the venturi flow) on the recording's first ``lung_breaths`` breaths, so the later
  breaths stay unseen for the closed-loop scoring of phase 2.
- **Actuators** (:mod:`ventctl.twin.actuators`): both pinch valves pooled over all recordings, with
  standard errors and leave-one-test-out cross-validation.
- **Controller** (:mod:`ventctl.control.respiraworks`): the firmware's PI law, ki scheduled from each
  recording's PIP/PEEP, and how well it reconstructs the recorded commands.

The YAML (``ventctl_twin: 1``) holds every number in named units; :func:`load_twin` reads it back.
"""

from __future__ import annotations

import os
import tempfile
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import yaml

from ventctl.control.respiraworks import (BLOWER_MAPPING, KI_MAX, KI_MIN, KI_OFFSET_CMH2O, KP_PER_KPA,
                                          LOOP_PERIOD_S, RespiraWorksPI, ValveMapping, reconstruct_commands,
                                          replay_settings)
from ventctl.errors import VentctlError
from ventctl.jsonsafe import jsonable
from ventctl.physics.actuators import VentilatorActuators
from ventctl.physics.lung import LungModel
from ventctl.replay import FLOW_SAMPLING_KEY, Replay
from ventctl.units import ML_PER_L

#: version of the twin file layout
TWIN_FORMAT = 1
#: breaths of each recording the lung is identified from (the rest are for scoring)
LUNG_BREATHS_DEFAULT = 3
#: a fitted leak must draw the measured end-expiratory flow within this, L/s
LEAK_FLOW_TOLERANCE_LPS = 0.05
#: the part of each expiration whose mean flow is the end-expiratory flow
END_EXPIRATION_FRACTION = 0.2
#: a fitted leak may draw at most this much more per breath than the recording's net flow loses, mL
LEAK_VOLUME_TOLERANCE_ML = 50.0
#: the airway-resistance effects a second diagnosis step may add on top of the adopted lung: a test
#: lung's resistor is an orifice (flow-dependent) and, regressed on the recordings, direction-dependent
#: (docs/twin.md section 5); each fills its own port, so one can join the other
AIRWAY_EFFECTS = ("rohrer_resistance", "asymmetric_resistance")
#: the firmware the controller was checked against
FIRMWARE = ("RespiraWorks/Ventilator 8c17f209 (2020-07-01), controller/lib/core/controller.cpp "
            "Controller::Run, controller/lib/pid/pid.cpp PID::Compute")


class TwinError(VentctlError):
    """A twin that cannot be built or read (inputs without commands, a bad twin file or path)."""


@dataclass(frozen=True)
class LungEntry:
    """The lung identified for one recording.

    Attributes
    ----------
    file : str
    model : LungModel
        Fitted model (base + the recommended effect, if any), parameters in user units.
    labels : dict
        The recording's labelled R (cmH2O/(L/s)), C (mL/cmH2O), PIP and PEEP (cmH2O) (None if absent).
    mae : float
        Fit MAE on the fitted breaths, cmH2O.
    breaths_fitted : int
    diagnosis : str
        diagnose's one-sentence recommendation.
    pip, peep : float
        Set-point levels the controller runs at, cmH2O.
    refinement : dict
        Evidence of the closed-loop refinement of ``model`` (:mod:`ventctl.twin.refine`); empty when
        the lung is the flow-driven fit.
    """

    file: str
    model: LungModel
    labels: dict
    mae: float
    breaths_fitted: int
    diagnosis: str
    pip: float
    peep: float
    refinement: dict = field(default_factory=dict)

    def controller(self, dt: float = LOOP_PERIOD_S) -> RespiraWorksPI:
        """The recorded controller at this recording's settings."""
        return RespiraWorksPI.for_settings(self.pip, self.peep, dt=dt)


@dataclass(frozen=True)
class Twin:
    """Lungs, actuators, controller (module docstring). ``identification`` and ``reconstruction`` are
    the evidence (plain data) written beside the model; ``folds`` maps a recording's file to the
    valves of the leave-one-test-out fold that held it out."""

    lungs: list
    actuators: VentilatorActuators
    mapping: ValveMapping = BLOWER_MAPPING
    identification: dict = field(default_factory=dict)
    reconstruction: list = field(default_factory=list)
    folds: dict = field(default_factory=dict)

    def actuators_for(self, file) -> tuple[VentilatorActuators, bool]:
        """``(valves, cross_validated)`` to predict recording ``file``: the fold fitted without it when
        the twin has one (matched by path, else base name), else the valves fitted on all (False)."""
        name = Path(str(file)).name
        for k, act in self.folds.items():
            if str(file) == k or Path(k).name == name:
                return act, True
        return self.actuators, False

    def lung(self, file_or_test) -> LungEntry:
        """The lung of a recording, by file name (or its base name) or CoVent test number."""
        for e in self.lungs:
            if str(file_or_test) in (e.file, Path(e.file).name, str(e.labels.get("covent_test"))):
                return e
        raise TwinError(f"the twin has no lung for {file_or_test!r}; it has "
                        f"{', '.join(Path(e.file).name for e in self.lungs)}")

    def to_dict(self) -> dict:
        return jsonable({
            "ventctl_twin": TWIN_FORMAT,
            "units": {"pressure": "cmH2O", "flow": "L/s", "R": "cmH2O/(L/s)", "C": "mL/cmH2O", "commands": "0-1",
                      "kp": "1/kPa", "ki": "1/(kPa s)"},
            "controller": {"type": "respiraworks_pi", "firmware": FIRMWARE, "kp_per_kpa": KP_PER_KPA,
                           "ki_schedule": {"offset_cmh2o": KI_OFFSET_CMH2O, "min": KI_MIN, "max": KI_MAX},
                           "loop_period_s": LOOP_PERIOD_S,
                           "mapping": {"inhale_offset": self.mapping.inhale_offset,
                                       "exhale_open": self.mapping.exhale_open,
                                       "exhale_slope": self.mapping.exhale_slope},
                           "reconstruction": self.reconstruction},
            "actuators": {**self.actuators.to_dict(), "identification": self.identification,
                          "folds": [{"held_out": k, **a.to_dict()} for k, a in self.folds.items()]},
            "lungs": [{"file": e.file, "labels": e.labels, "model": e.model.name,
                       "params": {k: float(v) for k, v in e.model.params.items()}, "mae_cmh2o": e.mae,
                       "breaths_fitted": e.breaths_fitted, "diagnosis": e.diagnosis,
                       "pip_cmh2o": e.pip, "peep_cmh2o": e.peep, "closed_loop_refinement": e.refinement}
                      for e in self.lungs],
        })


def head(replay: Replay, n_breaths: int) -> Replay:
    """The replay up to the end of its ``n_breaths``-th complete breath (the partial breath before the
    first onset, if any, included)."""
    complete = replay.complete_breaths()
    if not complete:
        return replay
    stop = complete[min(n_breaths, len(complete)) - 1].stop
    cut = {c: getattr(replay, c)[:stop] for c in ("time", "pressure", "flow", "volume", "target", "u_in", "u_out",
                                                  "breath_id") if getattr(replay, c) is not None}
    return replay.with_(extra_columns={k: v[:stop] for k, v in replay.extra_columns.items()}, **cut)


def end_expiratory_flow(replay) -> float:
    """Mean net flow over the last ``END_EXPIRATION_FRACTION`` of every expiration, L/s: what a leak
    would draw at PEEP (zero for a sealed circuit)."""
    exp = ~replay.inspiration()
    q = replay.flow_or_derived()
    vals = []
    for b in replay.complete_breaths():
        idx = np.arange(b.start, b.stop)[exp[b.start:b.stop]]
        if len(idx) >= 5:
            vals.append(q[idx[-max(2, int(len(idx) * END_EXPIRATION_FRACTION)):]])
    return float(np.mean(np.concatenate(vals))) if vals else float("nan")


def net_volume_lost(replay) -> float:
    """Mean over the complete breaths of the net volume that goes in and does not come out,
    ``∫ q_net dt`` per breath, L: what a leak between the venturis could have taken."""
    q = replay.flow_or_derived()
    b = replay.complete_breaths()
    return float(np.mean([np.sum(q[x.start:x.stop]) * replay.dt for x in b])) if b else float("nan")


def leak_volume(model: LungModel, replay) -> float:
    """Mean volume per complete breath the model's leak draws at the recorded pressure, L."""
    b = replay.complete_breaths()
    if not b:
        return float("nan")
    q = np.asarray(model.rest_flow(np.asarray(replay.pressure, float)), float)
    return float(np.mean([np.sum(q[x.start:x.stop]) * replay.dt for x in b]))


def _contradicted_leak(model: LungModel, peep: float, q_end: float, replay=None) -> str | None:
    """Why a fitted leak is not what the recording shows, else None (also for a model without a leak):
    its flow at PEEP differs from the measured end-expiratory flow by more than
    ``LEAK_FLOW_TOLERANCE_LPS``, or (with ``replay``) it draws more volume per breath at the recorded
    pressure than the net flow loses, by more than ``LEAK_VOLUME_TOLERANCE_ML`` (a leak cannot take
    gas that comes back out)."""
    q_leak = float(model.rest_flow(peep))
    if q_leak == 0.0:
        return None
    if np.isfinite(q_end) and abs(q_leak - q_end) > LEAK_FLOW_TOLERANCE_LPS:
        return (f"its flow at PEEP {q_leak:.3f} L/s is not the measured end-expiratory flow {q_end:.3f} L/s "
                f"(tolerance {LEAK_FLOW_TOLERANCE_LPS} L/s)")
    if replay is not None:
        drawn, lost = leak_volume(model, replay) * ML_PER_L, net_volume_lost(replay) * ML_PER_L
        if np.isfinite(lost) and drawn > lost + LEAK_VOLUME_TOLERANCE_ML:
            return (f"it draws {drawn:.0f} mL per breath at the recorded pressure, the net flow loses {lost:.0f} mL "
                    f"(tolerance {LEAK_VOLUME_TOLERANCE_ML:g} mL)")
    return None


def _circuit_volume(c) -> bool:
    """A viscoelastic candidate whose one objection is its tubing-sized static compliance (every
    evidence gate passed): the gas volume of the circuit between two resistances, which a twin of
    ventilator + circuit + lung keeps (docs/twin.md section 4)."""
    from ventctl.physics.effects.viscoelastic import TUBING_SHARE

    p = c.fit.params if c.fit is not None else {}
    return (c.effect == "viscoelastic" and len(c.reasons) == 1 and "C2" in p
            and p["C"] / (p["C"] + p["C2"]) < TUBING_SHARE)


def _adopt(d, res, notes: list, peep: float, q_end: float, part):
    """The fit a diagnosis ``d`` adopts (``res`` when none qualifies), by the rules of
    :func:`identify_lung`; appends why candidates were passed over to ``notes``."""
    group = [d.recommended, *d.ambiguous_with] if d.recommended != "none" else []
    first = sorted((d.candidate(n) for n in group), key=lambda c: (c.fit is None, c.mae))
    tubing = [c for c in d.candidates if not c.earns and _circuit_volume(c)]
    for c in first + [c for c in d.candidates if c.earns and c.effect not in group] + tubing:
        if c.fit is None:
            continue
        why = "; ".join(c.fit.warnings) if c.fit.warnings else _contradicted_leak(c.fit.model, peep, q_end, part)
        if why:
            notes.append(f"Not adopted: {c.effect} ({why}).")
            continue
        if c in tubing:
            notes.append(f"Adopted as the circuit's gas volume: {c.effect} (C {c.fit.params['C']:.3g} mL/cmH2O "
                         f"between R {c.fit.params['R']:.3g} and R2 {c.fit.params['R2']:.3g} cmH2O/(L/s)).")
            return c.fit
        if c.effect != d.recommended:
            notes.append(f"Adopted instead: {c.effect}.")
        return c.fit
    return res


def identify_lung(replay: Replay, lung_breaths: int = LUNG_BREATHS_DEFAULT) -> LungEntry:
    """Diagnose and fit the lung of one recording on its first ``lung_breaths`` breaths.

    The lung is the best-fitting of diagnose's recommendation and the effects it cannot be told from
    (``ambiguous_with``), then the other earning candidates (in its ranking): the first whose fit has
    no warning and, for a leak, whose leak flow at PEEP is the measured end-expiratory flow; else the
    baseline. Then a second step of ``diagnose`` on top of the adopted lung among
    :data:`AIRWAY_EFFECTS` (those not yet in it), adopted by the same rules when one earns.
    (A leak the circuit does not have can still lower a flow-driven fit's error by absorbing a
    nonlinear resistance; in closed loop it would then steal the flow that makes the rise.)"""
    from ventctl.identify.diagnose import candidate_effects, diagnose

    # identified in the convention of the closed loop that will run it: the twin's simulator holds the
    # actuator's flow over each sample, so its lung is the discrete-time model of a held flow (a
    # sensor's linear-in-time flow would give the continuous-time lung, whose circuit node the held
    # simulation then drives with flow steps it never sees in the recording); and it is judged on a
    # free run, so it is identified by the free-run (thesis) criterion, every breath from its first
    # measured sample
    part = head(replay, lung_breaths)
    part = part.with_(meta=replace(part.meta, extra={**part.meta.extra, FLOW_SAMPLING_KEY: "held"}))
    d = diagnose("single_compartment", part, criterion="thesis")
    pip, peep = replay_settings(replay)
    q_end = end_expiratory_flow(part)
    res, notes = d.baseline, [d.summary()]
    # effects the data cannot tell from the recommendation (``ambiguous_with``, e.g. viscoelastic =
    # circuit compliance + a series resistance) are re-parametrisations of the same behaviour: a twin is
    # judged on what it predicts, so the best-fitting of that group goes first, then the other earners
    res = _adopt(d, res, notes, peep, q_end, part)
    # (on the baseline the first step already tried them)
    airway = [e for e in AIRWAY_EFFECTS if e in candidate_effects(res.model)] if res is not d.baseline else []
    if airway:
        d2 = diagnose(res.model, part, effects=airway, criterion="thesis")
        notes.append(f"Second step: {d2.summary()}")
        res = _adopt(d2, res, notes, peep, q_end, part)
    m = replay.meta
    labels = {"R": m.R, "C": m.C, "PIP": m.PIP, "PEEP": m.PEEP, "covent_test": m.extra.get("covent_test")}
    return LungEntry(file=replay.path, model=res.model, labels=labels, mae=float(res.mae),
                     breaths_fitted=min(lung_breaths, len(replay.complete_breaths())), diagnosis=" ".join(notes),
                     pip=pip, peep=peep)


def _check_inputs(replays) -> None:
    for r in replays:
        missing = [c for c in ("cmd_inh_valve", "cmd_exh_valve", "flow_inhale", "flow_exhale")
                   if c not in r.extra_columns]
        if missing or r.target is None:
            raise TwinError(f"{r.path or 'replay'}: a twin needs the recorded valve commands, the venturi flows and "
                            f"the set point (missing: {', '.join(missing) or 'pc_setpoint'}); valid inputs are "
                            "RespiraWorks Control-Tests .dat files (columns dp_inhale dp_exhale cmd_inh_valve ...)")


def fit_twin(replays, *, lung_breaths: int = LUNG_BREATHS_DEFAULT, cross_validate: bool = True,
             refine: bool = True, progress=None) -> Twin:
    """Build a twin from recordings that carry the valve commands (module docstring).

    Parameters
    ----------
    replays : list of Replay
    lung_breaths : int
        Breaths of each recording its lung is identified from.
    cross_validate : bool
        Run the actuators' leave-one-test-out folds.
    refine : bool
        Refine each flow-driven lung on the closed-loop free run of its identification breaths, with
        the valves the twin predicts that recording with (:func:`ventctl.twin.refine.refine_lung`).
    progress : callable, optional
        Called with a short text after each stage.

    Raises
    ------
    TwinError
        A recording without commands, venturi flows or set point (checked before any fitting).
    """
    from ventctl.twin.actuators import identify_actuators

    replays = list(replays)
    if not replays:
        raise TwinError("a twin needs at least one recording")
    if lung_breaths < 1:
        raise TwinError(f"lung_breaths must be >= 1, got {lung_breaths}")
    _check_inputs(replays)
    say = progress or (lambda s: None)
    recs = []
    for r in replays:
        rec = reconstruct_commands(r)
        recs.append({"file": r.path, **rec.to_dict()})
    say("controller reconstructed")
    ident = identify_actuators(replays, cross_validate=cross_validate)
    say("actuators identified")
    lungs = []
    for r in replays:
        lungs.append(identify_lung(r, lung_breaths))
        say(f"lung of {Path(r.path).name} identified")
    ident_d = ident.to_dict()
    ident_d.pop("model")
    twin = Twin(lungs=lungs, actuators=ident.actuators, identification=ident_d, reconstruction=recs,
                folds=ident.folds)
    if not refine:
        return twin
    from ventctl.twin.refine import refine_lung

    refined = []
    for r, e in zip(replays, lungs):
        refined.append(refine_lung(e, r, twin.actuators_for(r.path)[0])[0])
        say(f"lung of {Path(r.path).name} refined on its closed-loop free run")
    return replace(twin, lungs=refined)


def check_output_path(path) -> Path:
    """The output path, checked before any work: a ``.yaml``/``.yml`` file in an existing, writable
    directory (not a directory itself)."""
    p = Path(path)
    if p.suffix.lower() not in (".yaml", ".yml"):
        raise TwinError(f"{p}: the twin file must end in .yaml or .yml")
    if p.is_dir():
        raise TwinError(f"{p}: is a directory; give a file name such as {p / 'twin.yaml'}")
    parent = p.parent if str(p.parent) else Path(".")
    if not parent.is_dir():
        raise TwinError(f"{p}: directory {parent} does not exist")
    if not os.access(parent, os.W_OK):
        raise TwinError(f"{p}: directory {parent} is not writable")
    return p


def write_twin(twin: Twin, path) -> Path:
    """Write the twin as YAML atomically (a temporary file in the same directory, then renamed)."""
    p = check_output_path(path)
    text = yaml.safe_dump(twin.to_dict(), sort_keys=False, width=120, allow_unicode=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{p.name}.", suffix=".tmp", dir=p.parent if str(p.parent) else ".")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
    return p


def load_twin(path) -> Twin:
    """Read a twin YAML written by :func:`write_twin`.

    Raises
    ------
    TwinError
        Not a file, not YAML, not a ventctl twin, or an invalid field (naming it).
    """
    p = Path(path)
    try:
        d = yaml.safe_load(p.read_text())
    except OSError as e:
        raise TwinError(f"{p}: cannot read the twin file ({e.strerror})") from None
    except yaml.YAMLError as e:
        raise TwinError(f"{p}: not YAML ({str(e).splitlines()[0]})") from None
    if not isinstance(d, dict) or d.get("ventctl_twin") != TWIN_FORMAT:
        raise TwinError(f"{p}: not a ventctl twin file (expected 'ventctl_twin: {TWIN_FORMAT}' at the top)")
    try:
        act = VentilatorActuators.from_dict(d["actuators"])
        mp = d["controller"]["mapping"]
        mapping = ValveMapping(float(mp["inhale_offset"]), float(mp["exhale_open"]), float(mp["exhale_slope"]))
        lungs = [LungEntry(file=e["file"], model=LungModel.from_chain(e["model"], e["params"]), labels=e["labels"],
                           mae=float(e["mae_cmh2o"]), breaths_fitted=int(e["breaths_fitted"]),
                           diagnosis=str(e["diagnosis"]), pip=float(e["pip_cmh2o"]), peep=float(e["peep_cmh2o"]),
                           refinement=dict(e.get("closed_loop_refinement") or {}))
                 for e in d["lungs"]]
        folds = {str(f["held_out"]): VentilatorActuators.from_dict(f) for f in d["actuators"].get("folds") or []}
    except VentctlError as e:
        raise TwinError(f"{p}: {e}") from None
    except (KeyError, TypeError, ValueError) as e:
        raise TwinError(f"{p}: missing or invalid field {e}") from None
    return Twin(lungs=lungs, actuators=act, mapping=mapping, identification=d["actuators"].get("identification", {}),
                reconstruction=d["controller"].get("reconstruction", []), folds=folds)
