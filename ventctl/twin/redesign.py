"""Re-tuning the recorded controller on the twin, through the design factory: the same RespiraWorks
PI law (clamps, valve mapping, integrator through expiration), other fixed gains, chosen by the
twin's closed loops.

Each recording becomes a design spec (:func:`case_spec`): its twin as the plant
(``plant: {twin: ..., recording: ...}``), the recording's own breath as the target (PEEP, PIP,
inspiratory time, rate and the set point's ramp, :func:`recording_target`) and the firmware's law
(``controller.type: respiraworks_pi``), built by :func:`ventctl.design.build_design` like any other
design. Every candidate (kp, ki) of a grid runs as one copy of the design's breaths, all candidates
side by side in one batch of :func:`ventctl.design.simulate` (the one closed-loop driver), noise-free;
a candidate is admissible when on every design it reaches 90 % of the span in every breath, its
mean overshoot is at most ``max_overshoot_pct`` and its mean ring crossings per breath at most
``max_crossings``; among those, the one with the smallest mean 10-90 % rise time wins
(:func:`choose`, also on a subset of the designs).

Each breath of a design starts in a steady expiration at PEEP (the PEEP-holding valve commands and
integrator, :func:`ventctl.design.twin_plant`), as a breath of a running ventilator does once its
expiration has settled; the recording's own breaths are what :mod:`ventctl.twin.predict` replays.
"""

from __future__ import annotations

import itertools
from dataclasses import replace
from pathlib import Path

import numpy as np

from ventctl.control.respiraworks import FIRMWARE_PER_PCT_GAIN, replay_settings
from ventctl.metrics import closed_loop_metrics
from ventctl.twin.model import TwinError
from ventctl.units import S_PER_MIN

#: gains tried, 1/kPa and 1/(kPa·s) (the firmware's kp 0.04 and ki 10, 20 among them): kp from a
#: quarter of the firmware's to 12.5 times it (steps of 0.05 above 0.05), ki from a fortieth of its
#: ki 20 up to it
KP_GRID = (0.01, 0.02, 0.03, 0.04, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.35, 0.4, 0.45, 0.5)
KI_GRID = (0.5, 1.0, 1.5, 2.0, 3.0, 4.0, 5.0, 7.5, 10.0, 12.5, 15.0, 17.5, 20.0)
#: admissibility of a re-tuned controller (issue 14: no ringing, overshoot <= 10 %)
MAX_OVERSHOOT_PCT = 10.0
MAX_CROSSINGS = 1.0
#: the metrics of a candidate (ventctl.metrics names; % of the span, s, count per breath, cmH2O, cmH2O)
METRICS = ("overshoot", "rise_time", "ring_crossings", "ring_ptp", "peep_error")


def spec_gains(kp_per_kpa: float, ki_per_kpa_s: float) -> dict:
    """The firmware's gains (1/kPa and 1/(kPa·s) on a 0-1 output) as a spec's ``gains`` (%/cmH2O,
    %/(cmH2O s))."""
    return {"kp": float(kp_per_kpa) / FIRMWARE_PER_PCT_GAIN, "ki": float(ki_per_kpa_s) / FIRMWARE_PER_PCT_GAIN}


def recording_target(replay) -> dict:
    """The breath a recording ran, as a spec's ``target``: PEEP and PIP (cmH2O, the labels, else the
    set point's range), the set point's inspiratory time and ramp (s, medians over the breaths; in
    :func:`ventctl.sim.waveform.target_batch`'s convention: the onset sample is at PEEP, the ramp
    reaches PIP ``ramp`` s later, the target is back at PEEP ``ti`` s after the onset) and the rate
    (breaths/min, from the median breath period)."""
    pip, peep = replay_settings(replay)
    tg = np.asarray(replay.target, float)
    tol = 1e-6 * max(abs(pip), 1.0)
    up = np.flatnonzero((tg[1:] > peep + tol) & (tg[:-1] <= peep + tol)) + 1     # first sample above PEEP
    ti, ramp = [], []
    for k in up:
        above = np.flatnonzero(tg[k:] <= peep + tol)
        at_pip = np.flatnonzero(tg[k:] >= pip - tol)
        if above.size and at_pip.size:
            ti.append((above[0] + 0.5) * replay.dt)
            ramp.append((at_pip[0] + 1) * replay.dt)
    if not ti:
        raise TwinError(f"{replay.path or 'replay'}: its set point has no complete breath from PEEP {peep:g} to "
                        f"PIP {pip:g} cmH2O")
    period = (np.median(np.diff(up)) if len(up) > 1 else len(replay) - up[0]) * replay.dt
    return {"peep": peep, "pip": pip, "ti": float(np.median(ti)), "rr": float(S_PER_MIN / period),
            "ramp": float(np.median(ramp)), "breaths": 1}


def case_spec(twin_path, replay, *, gains: tuple | None = None, name: str | None = None) -> dict:
    """The design spec (a mapping for :func:`ventctl.spec.validate_spec`) of one recording on its twin:
    ``gains`` (kp 1/kPa, ki 1/(kPa·s)) fixed, else the firmware's kp and scheduled ki."""
    ctl = {"type": "respiraworks_pi"}
    if gains is not None:
        ctl["gains"] = spec_gains(*gains)
    return {"name": name or Path(replay.path).name, "plant": {"twin": str(Path(twin_path).resolve()),
                                                              "recording": Path(replay.path).name},
            "target": recording_target(replay), "controller": ctl}


def case_design(twin_path, replay, **kw):
    """:func:`ventctl.design.build_design` of :func:`case_spec`."""
    from ventctl.design import build_design
    from ventctl.spec import validate_spec

    return build_design(validate_spec(case_spec(twin_path, replay, **kw)), diagnose=False)


def run_gains(design, kp, ki):
    """The design's closed loop (:func:`ventctl.design.simulate`, noise-free) with the law's gains
    replaced by each (kp 1/kPa, ki 1/(kPa·s)) pair (arrays (n,)): one copy of the design's breaths per
    pair, rows ``j * n_breaths ... (j + 1) * n_breaths - 1`` for pair ``j``."""
    from ventctl.design import simulate

    kp, ki = np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(ki, float))
    nb = design.targets.pressure.shape[0]
    ctl = replace(design.controller, kp=np.repeat(kp, nb), ki=np.repeat(ki, nb))
    return simulate(design, controller=ctl, copies=len(kp))


def predicted_metrics(design, kp, ki) -> list[dict]:
    """Mean per-breath metrics (:data:`METRICS`) of the design's closed loop with the law's gains
    replaced by each (kp 1/kPa, ki 1/(kPa·s)) pair (arrays (n,)), noise-free; ``inf`` for a run that
    diverged; a NaN rise time when a breath never reaches 90 % of the span."""
    kp = np.atleast_1d(np.asarray(kp, float))
    nb = design.targets.pressure.shape[0]
    res = run_gains(design, kp, ki)
    m = closed_loop_metrics(res)
    out = []
    for j in range(len(kp)):
        rows = slice(j * nb, (j + 1) * nb)
        if not res.stable[rows].all():
            out.append({k: np.inf for k in METRICS})
            continue
        # a breath that never reaches 90 % has no rise time: the design's rise is then NaN too
        out.append({k: float((np.mean if k == "rise_time" else np.nanmean)(np.asarray(m.values[k], float)[rows]))
                    for k in METRICS})
    return out


def admissible(m: dict, max_overshoot_pct: float = MAX_OVERSHOOT_PCT, max_crossings: float = MAX_CROSSINGS) -> bool:
    """One design's mean metrics (:func:`predicted_metrics`) meet the rule: 90 % reached (a finite
    rise time), overshoot <= ``max_overshoot_pct`` %, ring crossings <= ``max_crossings`` per breath."""
    return bool(np.isfinite(m["rise_time"]) and m["overshoot"] <= max_overshoot_pct
                and m["ring_crossings"] <= max_crossings)


def choose(candidates: list, names=None, **rule) -> dict | None:
    """The candidate of :func:`retune` admissible on every design of ``names`` (default: all) with the
    smallest mean rise time over them, or None; ``rule``: :func:`admissible`'s bounds."""
    best, best_rise = None, np.inf
    for c in candidates:
        ms = [m for n, m in c["metrics"].items() if names is None or n in names]
        if ms and all(admissible(m, **rule) for m in ms):
            rise = float(np.mean([m["rise_time"] for m in ms]))
            if rise < best_rise:
                best, best_rise = c, rise
    return best


def retune(designs: list, kp_grid=KP_GRID, ki_grid=KI_GRID, *, max_overshoot_pct: float = MAX_OVERSHOOT_PCT,
           max_crossings: float = MAX_CROSSINGS) -> dict:
    """Grid search of (kp, ki) on twin designs (module docstring; e.g. from :func:`case_design`).

    Returns
    -------
    dict
        ``candidates``: per (kp, ki) the per-design metrics (by ``spec.name``), ``admissible`` (on
        every design) and ``mean_rise_time_s``; ``best``: the chosen ``{kp_per_kpa, ki_per_kpa_s}``
        (None when no candidate is admissible on every design; :func:`choose` picks on a subset).
    """
    names = [d.spec.name for d in designs]
    twice = sorted({n for n in names if names.count(n) > 1})
    if twice:
        # (the UFlow and Control-Tests files share their names: a dict by name would keep one of each pair)
        raise TwinError(f"retune: designs named {', '.join(twice)} more than once; give each its own name "
                        "(case_design(..., name=...))")
    rule = {"max_overshoot_pct": max_overshoot_pct, "max_crossings": max_crossings}
    pairs = list(itertools.product(kp_grid, ki_grid))
    kp, ki = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    per_design = {d.spec.name: predicted_metrics(d, kp, ki) for d in designs}
    cands = []
    for j, (a, b) in enumerate(pairs):
        ms = {name: v[j] for name, v in per_design.items()}
        cands.append({"kp_per_kpa": a, "ki_per_kpa_s": b, "admissible": all(admissible(m, **rule) for m in ms.values()),
                      "metrics": ms, "mean_rise_time_s": float(np.mean([m["rise_time"] for m in ms.values()]))})
    best = choose(cands, **rule)
    return {"candidates": cands, "best": None if best is None else {"kp_per_kpa": best["kp_per_kpa"],
                                                                     "ki_per_kpa_s": best["ki_per_kpa_s"]}}
