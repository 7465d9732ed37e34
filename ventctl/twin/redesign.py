"""Re-tuning the recorded controller on the twin: the same RespiraWorks PI law (clamps, valve
mapping, integrator through expiration), other fixed gains, chosen by the twin's closed-loop free runs.

Every candidate (kp, ki) of a grid runs as one batch per recording through ventctl's closed-loop
driver (:func:`ventctl.twin.predict.free_run`), each on that recording's lung and valves,
noise-free; a candidate
is admissible when on every recording its mean overshoot is at most ``max_overshoot_pct`` and its
mean ring crossings per breath at most ``max_crossings``; among those, the one with the smallest mean
10-90 % rise time wins.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, replace

import numpy as np

from ventctl.metrics import replay_metrics
from ventctl.twin.predict import free_run, score_start

#: gains tried, 1/kPa and 1/(kPa·s) (the firmware's kp 0.04 and ki 10, 20 among them)
KP_GRID = (0.04, 0.1, 0.2, 0.25, 0.3)
KI_GRID = (5.0, 10.0, 16.0, 17.0, 18.0, 19.0, 20.0)
#: admissibility of a re-tuned controller (issue 14: no ringing, overshoot <= 10 %)
MAX_OVERSHOOT_PCT = 10.0
MAX_CROSSINGS = 1.0


@dataclass(frozen=True)
class Case:
    """One recording to design for: its replay (set point and phases), lung, valves and the recorded
    controller at its settings (a :class:`~ventctl.control.respiraworks.RespiraWorksPI`)."""

    name: str
    replay: object
    lung: object
    actuators: object
    controller: object
    breaths_fitted: int = 3


def predicted_metrics(case: Case, kp, ki) -> dict:
    """Mean per-breath metrics (overshoot %, rise_time s, ring_crossings, ring_ptp cmH2O) of the twin's
    free run for each (kp, ki) pair (arrays (n,)), on the breaths after the lung's; noise-free."""
    kp, ki = np.atleast_1d(np.asarray(kp, float)), np.atleast_1d(np.asarray(ki, float))
    ctl = replace(case.controller, kp=kp, ki=ki)
    r = case.replay
    res = free_run(None, r, actuators=case.actuators, lung=case.lung, controller=ctl, noise_std=0.0,
                   n_batch=len(kp))
    start = score_start(r, case.breaths_fitted)
    out = []
    for j in range(len(kp)):
        if not res.stable[j]:
            out.append({"overshoot": np.inf, "rise_time": np.inf, "ring_crossings": np.inf, "ring_ptp": np.inf})
            continue
        m = replay_metrics(r.with_(pressure=res.pressure[j]))
        keep = m.onset >= start
        out.append({k: float(np.nanmean(np.asarray(m.values[k], float)[keep]))
                    for k in ("overshoot", "rise_time", "ring_crossings", "ring_ptp")})
    return out


def retune(cases: list, kp_grid=KP_GRID, ki_grid=KI_GRID, *, max_overshoot_pct: float = MAX_OVERSHOOT_PCT,
           max_crossings: float = MAX_CROSSINGS) -> dict:
    """Grid search of (kp, ki) on the twins of ``cases`` (module docstring).

    Returns
    -------
    dict
        ``candidates``: per (kp, ki) the per-case metrics and ``admissible``; ``best``: the chosen
        ``{kp, ki}`` (None when no candidate is admissible).
    """
    pairs = list(itertools.product(kp_grid, ki_grid))
    kp, ki = np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])
    per_case = {c.name: predicted_metrics(c, kp, ki) for c in cases}
    cands = []
    for j, (a, b) in enumerate(pairs):
        ms = {name: v[j] for name, v in per_case.items()}
        ok = all(m["overshoot"] <= max_overshoot_pct and m["ring_crossings"] <= max_crossings for m in ms.values())
        cands.append({"kp_per_kpa": a, "ki_per_kpa_s": b, "admissible": ok, "metrics": ms,
                      "mean_rise_time_s": float(np.mean([m["rise_time"] for m in ms.values()]))})
    good = [c for c in cands if c["admissible"]]
    best = min(good, key=lambda c: c["mean_rise_time_s"]) if good else None
    return {"candidates": cands, "best": None if best is None else {"kp_per_kpa": best["kp_per_kpa"],
                                                                     "ki_per_kpa_s": best["ki_per_kpa_s"]}}
