"""Identification speed (issue 4) on a 20 s, 100 Hz recording (a QuickLung-like lung with a hidden
orifice resistor, PI controller in the loop, sensor noise).

Targets: a single-compartment + one-effect linear fit in < 50 ms; a full ``diagnose`` (every effect
tried, refitted and ranked) in < 3 s; and the single-compartment fit >= 100x faster than a thesis-style
20 x 20 grid search over (R, C) by open-loop simulation, run here on the same data, with an MAE no
worse than the grid's best (both scored by the same flow-driven open-loop simulation, every breath
from rest with its own pressure offset; the thesis's first-sample start is reported beside it).
"""

from __future__ import annotations

import numpy as np

from bench.common import Result, timed
from ventctl.identify.diagnose import diagnose
from ventctl.identify.fit import fit
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.openloop import batch_breaths, flow_driven_batch, simulate_flow_driven
from ventctl.synth import SynthConfig, synthesize

#: grid of the thesis-style search: 20 values each, R cmH2O/(L/s) and C mL/cmH2O
GRID_R = np.linspace(1.0, 60.0, 20)
GRID_C = np.linspace(5.0, 60.0, 20)


def recording():
    """20 s at 100 Hz: 5 breaths of 4 s (15 /min), R20 C20 with a hidden Rohrer resistor."""
    return synthesize(SynthConfig(R=20, C=20, dt=0.01, rr=15, breaths=5, seed=11, effects=("rohrer_resistance",),
                                  flow_noise=0.002))


def offset_mae(model, replay) -> float:
    """MAE (cmH2O) of a flow-driven open-loop simulation, every breath from rest with its own pressure
    offset (the per-breath volume handling of :func:`ventctl.identify.fit.fit`)."""
    idx, valid = batch_breaths(replay)
    x0 = np.broadcast_to(model.state_at_pressure(model.P0), (idx.shape[0], len(model.state_names)))
    y = flow_driven_batch(model, replay.flow[idx], None, replay.dt, x0=x0)
    e = np.where(valid, replay.pressure[idx] - y, 0.0)
    e = np.where(valid, e - (e.sum(axis=1) / valid.sum(axis=1))[:, None], 0.0)
    return float(np.abs(e[valid]).mean())


def grid_search(replay, score=offset_mae):
    """Best (R, C) of the 20 x 20 grid by open-loop simulation (the thesis's method)."""
    best = None
    for R in GRID_R:
        for C in GRID_C:
            mae = score(SingleCompartment(R=R, C=C, P0=replay.peep()), replay)
            if best is None or mae < best[0]:
                best = (mae, R, C)
    return best


def thesis_mae(model, replay) -> float:
    """MAE of the thesis's open-loop test (each breath started at its first measured pressure)."""
    return simulate_flow_driven(model, replay).mae


def run(quick: bool = False) -> list[Result]:
    r = recording()
    reps = 3 if quick else 7
    t_lin = timed(lambda: fit("single_compartment+rohrer_resistance", r), repeats=reps)
    t_sc = timed(lambda: fit("single_compartment", r), repeats=reps)
    t_diag = timed(lambda: diagnose("single_compartment", r), repeats=1 if quick else 3)
    d = diagnose("single_compartment", r)
    sc = fit("single_compartment", r)
    sc_mae = offset_mae(sc.model, r)
    t_grid = timed(lambda: grid_search(r), repeats=1, warmup=0)
    g_mae, g_R, g_C = grid_search(r)
    # the thesis's own criterion, reported for honesty: there the start pressure (first sample, with its
    # noise and resistive drop) decides much of the error, and the grid can tune R to it
    th_mae, th_R, th_C = grid_search(r, thesis_mae)
    return [
        Result("linear fit single_compartment+rohrer_resistance, 20 s @ 100 Hz", t_lin * 1e3, "ms",
               target="< 50 ms", met=None if quick else t_lin < 0.05, extra={"samples": len(r)}),
        Result("full diagnose, 20 s @ 100 Hz", t_diag, "s", target="< 3 s", met=None if quick else t_diag < 3.0,
               extra={"recommended": d.recommended, "candidates": len(d.candidates),
                      "baseline_mae": d.baseline.mae, "noise_floor": d.noise_floor}),
        Result("single-compartment fit vs 20x20 grid search", t_sc * 1e3, "ms", target=">= 100x, MAE <= grid",
               baseline=t_grid * 1e3, baseline_name="20 x 20 (R, C) grid, open-loop simulation",
               ratio=t_grid / t_sc, met=None if quick else bool((t_grid / t_sc >= 100) and sc_mae <= g_mae),
               extra={"fit_open_loop_mae": sc_mae, "grid_best_mae": g_mae, "fit_R": sc.params["R"],
                      "fit_C": sc.params["C"], "grid_R": g_R, "grid_C": g_C,
                      "thesis_criterion_fit_mae": thesis_mae(sc.model, r), "thesis_criterion_grid_best_mae": th_mae,
                      "thesis_criterion_grid_R": th_R, "thesis_criterion_grid_C": th_C}),
    ]
