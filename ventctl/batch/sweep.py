"""Design sweeps: a grid or random population of design points, each evaluated like ``ventctl evaluate``.

The population file (``--over FILE.yaml``)::

    mode: grid            # grid: every combination; random: `samples` draws (seeded)
    chunk: 4              # points per Dask task
    parameters:
      lung.params.R: [5, 20, 50]          # any field of the design spec, by its dotted path
      lung.params.C: [10, 20, 50]
      target.pip: [15, 25, 35]
      controller.tuning.method: [imc, simc]
      mismatch.R: [0.8, 1.0, 1.25]        # the plant's R is the design lung's R times this factor

In ``random`` mode a value is a list (a choice) or one of ``{uniform: [lo, hi]}``,
``{log_uniform: [lo, hi]}``, ``{choice: [a, b, ...]}``; ``samples`` and ``seed`` set the draws.

Each point is the design spec with those fields replaced, validated like any spec before the job
starts (a bad point stops the job with the field named, exit 2). It is evaluated with
:func:`ventctl.evaluate.evaluate`; with ``mismatch.*`` factors the designed controller is then run
again in closed loop on the mismatched plant (the design lung with its parameters scaled), with the
same targets and the same seeded sensor noise.
"""

from __future__ import annotations

import copy
import itertools
import json
import math
from pathlib import Path
from typing import Annotated, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from ventctl.batch.items import Task
from ventctl.errors import SpecError

#: design points per task when the population file does not say
CHUNK_DEFAULT = 4
#: prefix of the plant-mismatch parameters of a population
MISMATCH = "mismatch."
#: closed-loop metrics kept per point (means over the breaths)
KEPT_METRICS = ("rise_time", "overshoot", "settling_5", "ring_crossings", "l1", "peep_error")


class _Over(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True)

    mode: Literal["grid", "random"] = Field("grid", description="grid: every combination; random: seeded draws.")
    samples: Annotated[int, Field(ge=1, le=1_000_000)] | None = Field(None, description="Draws (random mode).")
    seed: int = Field(0, description="Seed of the random draws.")
    chunk: Annotated[int, Field(ge=1, le=10_000)] = Field(CHUNK_DEFAULT, description="Design points per task.")
    parameters: dict[str, list | dict] = Field(description="Dotted spec path (or mismatch.NAME) -> values.")

    @field_validator("parameters")
    @classmethod
    def _values(cls, v):
        if not v:
            raise ValueError("give at least one parameter to sweep")
        for name, vals in v.items():
            if isinstance(vals, list) and not vals:
                raise ValueError(f"{name}: empty list of values")
            if isinstance(vals, dict):
                if len(vals) != 1 or next(iter(vals)) not in ("uniform", "log_uniform", "choice"):
                    raise ValueError(f"{name}: a distribution is one of {{uniform: [lo, hi]}}, "
                                     f"{{log_uniform: [lo, hi]}}, {{choice: [a, b, ...]}}")
                kind, arg = next(iter(vals.items()))
                if not isinstance(arg, list) or not arg:
                    raise ValueError(f"{name}: {kind} needs a list")
                if kind != "choice":
                    if len(arg) != 2 or not all(isinstance(a, (int, float)) for a in arg) or not arg[0] < arg[1]:
                        raise ValueError(f"{name}: {kind} needs [lo, hi] with lo < hi")
                    if kind == "log_uniform" and arg[0] <= 0:
                        raise ValueError(f"{name}: log_uniform needs lo > 0")
            if name.startswith(MISMATCH):
                factors = vals if isinstance(vals, list) else next(iter(vals.values()))
                if any(not isinstance(f, (int, float)) or f <= 0 for f in factors):
                    raise ValueError(f"{name}: mismatch factors must be numbers > 0 (1: the design lung)")
        return v


def load_over(path: str | Path):
    """Read and validate a population file (see the module docstring).

    Raises
    ------
    SpecError
        Not YAML, unknown keys, a bad distribution, grid mode with a distribution, random mode
        without ``samples``.
    """
    p = str(path)
    try:
        data = yaml.safe_load(Path(p).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise SpecError(f"{p}: no such population file") from None
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as e:
        raise SpecError(f"{p}: cannot read the population file ({type(e).__name__}: {str(e).splitlines()[0]})") from None
    if not isinstance(data, dict):
        raise SpecError(f"{p}: a population file is a YAML mapping (mode:, parameters:, ...)")
    try:
        over = _Over.model_validate(data)
    except ValidationError as e:
        msgs = [f"{p}: {'.'.join(str(k) for k in err['loc'])}: {err['msg'].removeprefix('Value error, ')}"
                for err in e.errors()]
        raise SpecError("; ".join(msgs), msgs) from None
    if over.mode == "grid" and any(isinstance(v, dict) for v in over.parameters.values()):
        bad = next(k for k, v in over.parameters.items() if isinstance(v, dict))
        raise SpecError(f"{p}: parameters.{bad}: a distribution needs mode: random (a grid takes lists)")
    if over.mode == "random" and over.samples is None:
        raise SpecError(f"{p}: samples: random mode needs the number of draws (samples: N)")
    return over


def population(over) -> list[dict]:
    """The design points: dicts parameter -> value, in a deterministic order."""
    names = list(over.parameters)
    if over.mode == "grid":
        return [dict(zip(names, combo)) for combo in itertools.product(*(over.parameters[n] for n in names))]
    rng = np.random.default_rng(over.seed)
    out = []
    for _ in range(over.samples):
        point = {}
        for n in names:
            v = over.parameters[n]
            kind, arg = ("choice", v) if isinstance(v, list) else next(iter(v.items()))
            if kind == "choice":
                point[n] = arg[int(rng.integers(len(arg)))]
            elif kind == "uniform":
                point[n] = float(rng.uniform(arg[0], arg[1]))
            else:
                point[n] = float(math.exp(rng.uniform(math.log(arg[0]), math.log(arg[1]))))
        out.append(point)
    return out


def point_key(point: dict) -> str:
    """The key of a design point in the results (its assignment, canonical JSON)."""
    return json.dumps(point, sort_keys=True)


def _assign(data: dict, dotted: str, value) -> None:
    node = data
    parts = dotted.split(".")
    for part in parts[:-1]:
        nxt = node.get(part)
        if nxt is None:
            nxt = node[part] = {}
        if not isinstance(nxt, dict):
            raise SpecError(f"{dotted}: {part} is not a section of the design spec")
        node = nxt
    node[parts[-1]] = value


def point_spec(raw: dict, spec_path: str, point: dict):
    """The design spec of a point and its mismatch factors ``{param: factor}``.

    Raises
    ------
    SpecError
        The point makes the spec invalid (the field and what is wrong).
    """
    from ventctl.spec import DesignSpec

    data = copy.deepcopy(raw)
    mismatch = {}
    for name, value in point.items():
        if name.startswith(MISMATCH):
            mismatch[name.removeprefix(MISMATCH)] = float(value)
        else:
            _assign(data, name, value)
    try:
        spec = DesignSpec.model_validate(data)
    except ValidationError as e:
        err = e.errors()[0]
        raise SpecError(f"{spec_path}: point {point_key(point)}: {'.'.join(str(k) for k in err['loc'])}: "
                        f"{err['msg'].removeprefix('Value error, ')}") from None
    spec._path = spec_path
    return spec, mismatch


def _means(summary: dict) -> dict:
    return {k: summary[k]["mean"] for k in KEPT_METRICS if k in summary}


def evaluate_point(raw: dict, spec_path: str, point: dict) -> dict:
    """Evaluate one design point (in a worker): the verdict, requirements, controller and closed-loop
    means of :func:`ventctl.evaluate.evaluate`, and with mismatch factors the same controller on the
    mismatched plant."""
    from dataclasses import replace

    from ventctl.design import simulate
    from ventctl.evaluation import SIM_NOISE_CMH2O, SIM_SEED, evaluate
    from ventctl.metrics import closed_loop_metrics

    spec, mismatch = point_spec(raw, spec_path, point)
    ev = evaluate(spec)
    d = ev.to_dict()
    ctrl = d["controller"]
    out = {"point": point, "passed": d["passed"],
           "requirements": [{k: r[k] for k in ("name", "value", "limit", "unit", "passed")} for r in d["requirements"]],
           "lung": {"model": d["lung"].get("model"), "params": d["lung"].get("params")},
           "controller": {"type": ctrl.get("type"), "method": ctrl.get("method"), "gains": ctrl.get("gains")},
           "closed_loop": {"stable": d["closed_loop"]["stable"], "max_pressure": d["closed_loop"]["max_pressure"],
                           "mean": _means(d["closed_loop"]["summary"])}}
    if mismatch:
        lung = ev.design.lung
        unknown = sorted(set(mismatch) - set(lung.params))
        if unknown:
            raise SpecError(f"mismatch.{unknown[0]}: the design lung {lung.name} has no parameter {unknown[0]} "
                            f"(it has {', '.join(lung.params)})")
        plant = lung.with_params(**{k: lung.params[k] * f for k, f in mismatch.items()})
        # the designed controller, unchanged, on the mismatched plant (the design's one closed-loop driver)
        res = simulate(replace(ev.design, lung=plant), noise_std=SIM_NOISE_CMH2O, seed=SIM_SEED)
        out["mismatch"] = {"factors": mismatch, "plant_params": dict(plant.params),
                           "stable": bool(res.stable.all()), "max_pressure": float(np.nanmax(res.pressure)),
                           "mean": _means(closed_loop_metrics(res).summary())}
    return out


def sweep_tasks(spec_path: str | Path, over_path: str | Path, chunk: int | None = None) -> list[Task]:
    """The tasks of ``ventctl sweep``: the population in chunks of ``chunk`` points (default: the
    file's ``chunk``). Every point is validated here, before any work starts.

    Raises
    ------
    SpecError
        A bad spec, population file or point.
    """
    from ventctl.physics.lung import LungModel
    from ventctl.spec import load_spec

    spec = load_spec(spec_path)
    over = load_over(over_path)
    raw = yaml.safe_load(Path(spec_path).read_text(encoding="utf-8"))
    points = population(over)
    for pt in points:
        s, mismatch = point_spec(raw, str(spec_path), pt)
        names = LungModel.from_chain("+".join([s.lung.model, *s.lung.add]), s.lung.params or None).params
        for m in mismatch:
            if m not in names:
                raise SpecError(f"{over_path}: parameters.mismatch.{m}: the design lung has no parameter {m} "
                                f"(it has {', '.join(names)})")
    size = chunk or over.chunk
    if size < 1:
        raise SpecError(f"--chunk {size}: must be >= 1")
    keys = [point_key(p) if over.mode == "grid" else f"sample {i}: {point_key(p)}" for i, p in enumerate(points)]
    if len(set(keys)) != len(keys):
        raise SpecError(f"{over_path}: the population repeats a design point ({next(k for k in keys if keys.count(k) > 1)})")
    tasks = []
    for i in range(0, len(points), size):
        part = points[i:i + size]
        tasks.append(Task(tuple(keys[i:i + size]), evaluate_point, (raw, str(spec.path)), items=tuple(part),
                          sources=tuple({"spec": str(spec.path), "point": p} for p in part)))
    return tasks
