"""Assertions for hand-written tests of designs, lung models and diagnoses.

Each raises :class:`AssertionError` with a message a control engineer reads once: what was checked,
the measured value with its unit, the limit, and the case (breath, operating point, replay) that
decided it. Each returns what it computed, so a test can check more.

The pytest plugin (:mod:`ventctl.pytest_plugin`) words its failures with :func:`describe_requirement`.
"""

from __future__ import annotations

from pathlib import Path

#: per-breath metric (key of ``closed_loop["per_breath"]``) behind each worst-breath requirement
BREATH_METRICS = {"max_overshoot_pct": "overshoot", "max_rise_time_s": "rise_time",
                  "max_settling_time_s": "settling_5", "max_ringing": "ring_crossings", "max_l1_loss": "l1"}
#: margin (key of an operating point's ``margins``) behind each lowest-operating-point requirement
MARGIN_METRICS = {"min_phase_margin_deg": "phase_margin_deg", "min_gain_margin_db": "gain_margin_db"}
#: unit of each per-breath metric
BREATH_METRIC_UNITS = {"overshoot": "%", "rise_time": "s", "settling_5": "s", "ring_crossings": "crossings",
                       "l1": "cmH2O*s"}


def part_of(obj, name, default=None):
    """``obj[name]`` for a mapping, ``obj.name`` otherwise (the evaluation's parts may be either)."""
    if obj is None:
        return default
    if isinstance(obj, dict):
        return obj.get(name, default)
    return getattr(obj, name, default)


def _num(v, unit: str = "") -> str:
    if v is None:
        return "no value"
    return f"{v:.4g} {unit}".rstrip() if isinstance(v, (int, float)) else f"{v} {unit}".rstrip()


def _breath_text(i: int, b, n: int, peep, pip=None) -> str:
    """``#3 of 6, target PIP 25 cmH2O, PEEP 5 cmH2O`` for breath index ``i`` (0-based row)."""
    pip = pip if pip is not None else part_of(b, "target_pip", part_of(b, "pip"))
    parts = [f"#{i + 1} of {n}" if n else f"#{i + 1}"]
    if pip is not None:
        parts.append(f"target PIP {pip:g} cmH2O")
    if peep is not None:
        parts.append(f"PEEP {peep:g} cmH2O")
    return ", ".join(parts)


def _op_text(u_in, ops) -> str:
    """``u_in 40 %, linearised at 15 cmH2O`` (the pressure when the evaluation gives it)."""
    row = next((o for o in ops if part_of(o, "u_in") == u_in), None)
    p = part_of(row, "linearised_at_pressure")
    if p is None:
        p = part_of(part_of(row, "plant"), "pressure")
    return f"u_in {u_in:g} %" + (f", linearised at {p:.3g} cmH2O" if isinstance(p, (int, float)) else "")


def design_name(evaluation) -> tuple[str | None, str | None]:
    """``(name, spec path)`` of the evaluated design."""
    spec = part_of(evaluation, "spec")
    return (part_of(evaluation, "spec_name", part_of(spec, "name")),
            part_of(evaluation, "spec_path", part_of(spec, "path")) or None)


def deciding_case(evaluation, req) -> dict:
    """The breath, operating point or replay that decided a requirement, as text.

    A requirement that names them (``req.breath``: row of the closed-loop batch, ``req.pip``,
    ``req.operating_point``: u_in %, ``req.replay``) is taken at its word. For one that does not,
    the case is found in the evaluation: the worst predicted breath (the one whose metric is the
    requirement's value; for a missing value the first breath without the metric), the operating
    point with the lowest margin, the replay with the worst open-loop MAE. Returns a dict with any of
    ``breath``, ``operating_point``, ``replay``.
    """
    out = {}
    closed = part_of(evaluation, "closed_loop")
    breaths = list(part_of(closed, "per_breath", None) or [])
    ops = list(part_of(evaluation, "operating_points", None) or [])
    peep = part_of(breaths[0], "peep") if breaths else None
    if any(hasattr(req, k) for k in ("breath", "operating_point", "replay")):
        i, u, replay = (getattr(req, k, None) for k in ("breath", "operating_point", "replay"))
        if isinstance(i, int):
            b = breaths[i] if 0 <= i < len(breaths) else None
            out["breath"] = _breath_text(i, b, len(breaths), peep, getattr(req, "pip", None))
        elif i is not None:
            out["breath"] = str(i)
        if isinstance(u, (int, float)):
            out["operating_point"] = _op_text(u, ops)
        elif u is not None:
            out["operating_point"] = str(u)
        if replay is not None:
            out["replay"] = str(replay)
        return out
    if evaluation is None:
        return out
    value = req.value
    if req.name in BREATH_METRICS and breaths:
        key = BREATH_METRICS[req.name]
        vals = [part_of(b, key) for b in breaths]
        if value is None:
            i = next((j for j, v in enumerate(vals) if v is None), None)
            if i is not None:
                out["breath"] = _breath_text(i, breaths[i], len(breaths), peep) + f": no {key}"
        elif req.name == "max_l1_loss":  # a mean: name the worst breath behind it
            finite = [(v, j) for j, v in enumerate(vals) if v is not None]
            if finite:
                v, i = max(finite)
                out["breath"] = (f"mean over {len(finite)} breaths; worst " + _breath_text(i, breaths[i], len(breaths), peep)
                                 + f" ({_num(v, BREATH_METRIC_UNITS[key])})")
        else:
            i = min((j for j, v in enumerate(vals) if v is not None), key=lambda j: abs(vals[j] - value), default=None)
            if i is not None:
                out["breath"] = _breath_text(i, breaths[i], len(breaths), peep)
    elif req.name in MARGIN_METRICS:
        key = MARGIN_METRICS[req.name]
        rows = [(o, part_of(o, "margins")) for o in ops]
        if value is None:
            bad = next(((o, m) for o, m in rows if not m or not part_of(m, "stable") or part_of(m, key) is None), None)
            if bad is not None:
                o, m = bad
                why = part_of(o, "note") or ("the linearised loop is unstable" if m and not part_of(m, "stable") else f"no {key}")
                out["operating_point"] = f"u_in {part_of(o, 'u_in'):g} %: {why}"
        else:
            cand = [(abs(part_of(m, key) - value), o) for o, m in rows if m and part_of(m, key) is not None]
            if cand:
                out["operating_point"] = _op_text(part_of(min(cand, key=lambda c: c[0])[1], "u_in"), ops)
    elif req.name == "max_open_loop_mae":
        rows = [r for r in (part_of(evaluation, "open_loop", None) or []) if part_of(r, "mae") is not None]
        if rows:
            r = min(rows, key=lambda r: abs(part_of(r, "mae") - (value or 0.0)))
            out["replay"] = f"{part_of(r, 'name')} ({part_of(r, 'mode')}-driven, {part_of(r, 'breaths')} breaths)"
    return out


def describe_requirement(req, evaluation=None, report: str | Path | None = None) -> str:
    """A requirement's verdict as a few aligned lines: requirement and design, measured value with its
    unit, limit, the deciding breath / operating point / replay, and where the full report is."""
    upper = not req.name.startswith("min_")
    verdict = "PASSED" if req.passed else "FAILED"
    head = f"requirement {req.name} {verdict}"
    if evaluation is not None:
        name, path = design_name(evaluation)
        head += f" for design {name!r}" + (f" ({path})" if path else "")
    rows = [("measured", _num(req.value, req.unit) + (f"  ({req.detail})" if req.detail else "")),
            ("limit", f"{'<=' if upper else '>='} {req.limit:g} {req.unit}".rstrip())]
    if req.value is None and not req.passed:
        rows[0] = ("measured", "no value: the metric could not be measured" + (f" ({req.detail})" if req.detail else ""))
    elif not req.passed:
        excess = req.value - req.limit if upper else req.limit - req.value
        rows.append(("violation", f"{'above' if upper else 'below'} the limit by {excess:.4g} {req.unit}".rstrip()))
    case = deciding_case(evaluation, req)
    for key, label in (("breath", "breath"), ("operating_point", "operating point"), ("replay", "replay")):
        if key in case:
            rows.append((label, case[key]))
    if report is not None:
        rows.append(("full report", str(report)))
    width = max(len(k) for k, _ in rows)
    return "\n".join([head] + [f"  {k.ljust(width)}  {v}" for k, v in rows])


def assert_requirements(evaluation, names=None, report: str | Path | None = None):
    """Assert that every requirement of an evaluation (or those in ``names``) passed.

    Parameters
    ----------
    evaluation : ventctl.evaluate.Evaluation
        What :func:`ventctl.evaluate.evaluate` returned.
    names : iterable of str, optional
        Requirement names to check (default: all). A name the evaluation did not check is a failure.
    report : path, optional
        Where the full report is, quoted in the message.

    Returns
    -------
    list of Requirement
        The requirements checked.

    Raises
    ------
    AssertionError
        Naming each failed requirement with its measured value, limit, unit and deciding case.
    """
    reqs = list(part_of(evaluation, "requirements", None) or [])
    if names is not None:
        names = list(names)
        by_name = {r.name: r for r in reqs}
        missing = [n for n in names if n not in by_name]
        if missing:
            raise AssertionError(f"design {design_name(evaluation)[0]!r}: requirement(s) {', '.join(missing)} "
                                 f"not checked; the evaluation checked: {', '.join(by_name) or 'none'}")
        reqs = [by_name[n] for n in names]
    failed = [r for r in reqs if not r.passed]
    if failed:
        raise AssertionError(f"{len(failed)} of {len(reqs)} requirement(s) failed\n"
                             + "\n".join(describe_requirement(r, evaluation, report) for r in failed))
    return reqs


def _replay_name(replay) -> str:
    return Path(replay.path).name if getattr(replay, "path", "") else (replay.meta.source or "in-memory replay")


def _params_text(params: dict) -> str:
    from ventctl.physics.effects import PARAMS

    return ", ".join(f"{k} {v:.4g} {PARAMS[k].unit if k in PARAMS else ''}".rstrip() for k, v in params.items())


def assert_fits(replay, model, max_mae: float, *, refit: bool = True, **fit_kw):
    """Assert that a lung model reproduces a replay's pressure within ``max_mae`` (cmH2O).

    Parameters
    ----------
    replay : ventctl.replay.Replay
        The recording.
    model : LungModel or str
        With ``refit=True`` the structure to identify (e.g. ``"single_compartment+leak"``); with
        ``refit=False`` a model with its parameters, simulated as it is (the open-loop test:
        command-driven when the replay has the valve command, else flow-driven).
    max_mae : float
        Largest accepted mean absolute pressure error, cmH2O.
    refit : bool
        Identify the parameters on this replay first (default) or test the model as given.
    **fit_kw
        Passed to :func:`ventctl.identify.fit.fit` (``mode``, ``valve``, ``r_exhale``, ...); with
        ``refit=False``, ``valve`` and ``r_exhale`` go to the command-driven simulation.

    Returns
    -------
    FitResult or OpenLoopResult
        The fit (``refit=True``) or the simulation.

    Raises
    ------
    AssertionError
        With the MAE and limit in cmH2O, the inspiratory MAE, the worst breath and the parameters.
    """
    import numpy as np

    from ventctl.identify.fit import as_model, fit

    lung = as_model(model)
    if refit:
        res = fit(lung, replay, **fit_kw)
        how, params = f"{res.mode}-driven fit", res.params
    elif replay.u_in is not None:
        from ventctl.sim.openloop import simulate_command_driven

        kw = {k: fit_kw[k] for k in ("valve", "r_exhale") if k in fit_kw}
        res = simulate_command_driven(lung, replay, **kw)
        how, params = "command-driven open-loop test, parameters as given", dict(lung.params)
    else:
        from ventctl.sim.openloop import simulate_flow_driven

        res = simulate_flow_driven(lung, replay)
        how, params = "flow-driven open-loop test, parameters as given", dict(lung.params)
    if not res.mae <= max_mae:
        bm = np.asarray(res.breath_mae, dtype=float)
        worst = int(np.nanargmax(bm)) if bm.size and np.isfinite(bm).any() else None
        lines = [f"model {lung.name} does not fit {_replay_name(replay)}",
                 f"  MAE              {res.mae:.4g} cmH2O  ({how})",
                 f"  limit            <= {max_mae:g} cmH2O",
                 f"  inspiration MAE  {res.mae_inspiration:.4g} cmH2O"]
        if worst is not None:
            lines.append(f"  worst breath     #{worst + 1} of {bm.size}: MAE {bm[worst]:.4g} cmH2O")
        lines.append(f"  parameters       {_params_text(params)}")
        raise AssertionError("\n".join(lines))
    return res


def assert_diagnoses(replay, effect: str, base="single_compartment", **diagnose_kw):
    """Assert that the missing-effect diagnosis of ``replay`` recommends ``effect``.

    Parameters
    ----------
    replay : ventctl.replay.Replay
        The recording.
    effect : str
        The expected recommendation: an effect name (an input-output equivalent one also counts,
        e.g. viscoelastic / parallel_two_compartment) or ``"none"`` (the base model suffices).
    base : LungModel or str
        The model the diagnosis extends.
    **diagnose_kw
        Passed to :func:`ventctl.identify.diagnose.diagnose` (``effects``, ``mode``, ``valve``, ...).

    Returns
    -------
    Diagnosis

    Raises
    ------
    AssertionError
        With the recommendation, its evidence, and why the expected effect did not earn its
        parameters (its MAE and ΔBIC against the baseline and the noise floor, in cmH2O).
    ValueError
        ``effect`` is not an effect of the catalogue nor ``"none"``.
    """
    from ventctl.identify.diagnose import diagnose, same_answer
    from ventctl.physics.effects import EFFECTS

    if effect != "none" and effect not in EFFECTS:
        raise ValueError(f"effect {effect!r} is not one of none, {', '.join(EFFECTS)}")
    d = diagnose(base, replay, **diagnose_kw)
    if same_answer(d.recommended, effect):
        return d
    lines = [f"diagnosis of {_replay_name(replay)} on {d.baseline.model.name}: expected {effect!r}, "
             f"recommended {d.recommended!r}",
             f"  baseline     MAE {d.baseline.mae:.4g} cmH2O, noise floor {d.noise_floor:.4g} cmH2O",
             f"  recommended  {d.summary()}"]
    if effect != "none":
        cand = next((c for c in d.candidates if same_answer(c.effect, effect)), None)
        if cand is None:
            lines.append(f"  {effect}: not a candidate (tried: {', '.join(c.effect for c in d.candidates) or 'none'})")
        else:
            lines.append(f"  {effect}: {cand.evidence}")  # its evidence ends with why it does not earn
    raise AssertionError("\n".join(lines))
