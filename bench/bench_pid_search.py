"""Closed-loop PID search throughput (issue 5): many PID candidates x breaths on the nonlinear plant
(tanh valve + single compartment: the one closed-loop driver on :class:`~ventctl.sim.plant.SampledPlant`'s
exact backend), batched, against a per-candidate Python loop of the same simulator.

Target: 10,000 candidates x 10 breaths in < 2 s, >= 30x faster than the per-candidate loop (timed on
a subset of candidates and scaled). Figures: wall time, controller-steps/s of both.
"""

from __future__ import annotations

import numpy as np

from bench.common import Result, peak_memory_mb, timed
from ventctl.control.pid import PID
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.plant import SampledPlant
from ventctl.sim.waveform import target_batch

#: control period, s (the thesis's rigs)
DT = 0.03
#: steps per breath (3 s breath at 20/min)
N_STEPS = 100
#: candidates timed one at a time for the Python-loop reference
LOOP_SUBSET = 100


def _problem(n_candidates: int, n_breaths: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    kp = rng.uniform(0.0, 10.0, n_candidates)
    ki = rng.uniform(0.0, 10.0, n_candidates)
    pips = np.linspace(15.0, 35.0, n_breaths)
    return kp, ki, pips


def batch(lung, kp, ki, pips):
    """All candidates x breaths as one batch."""
    nb = len(pips)
    tg, uo = target_batch(5.0, np.tile(pips, len(kp)), 1.0, 0.0, N_STEPS, DT)
    pid = PID(kp=np.repeat(kp, nb), ki=np.repeat(ki, nb), kd=np.zeros(len(kp) * nb), dt=DT)
    return simulate_closed_loop(lung, pid, tg, uo, DT, peep=5.0)


def per_candidate(lung, kp, ki, pips):
    """One candidate at a time (its breaths batched): the baseline."""
    tg, uo = target_batch(5.0, pips, 1.0, 0.0, N_STEPS, DT)
    return [simulate_closed_loop(lung, PID(kp=a, ki=b, kd=0.0, dt=DT), tg, uo, DT, peep=5.0) for a, b in zip(kp, ki)]


def run(quick: bool = False) -> list[Result]:
    n_cand, n_breaths = (200, 3) if quick else (10_000, 10)
    lung = SingleCompartment(20.0, 20.0, P0=5.0)
    kp, ki, pips = _problem(n_cand, n_breaths)
    reps = 2 if quick else 5
    t_batch = timed(lambda: batch(lung, kp, ki, pips), repeats=reps)
    mem = peak_memory_mb(lambda: batch(lung, kp, ki, pips))
    m = min(LOOP_SUBSET, n_cand) if not quick else 10
    t_loop = timed(lambda: per_candidate(lung, kp[:m], ki[:m], pips), repeats=1 if not quick else 1) * n_cand / m
    # the two give the same trajectories
    res = batch(lung, kp[:m], ki[:m], pips)
    ref = per_candidate(lung, kp[:m], ki[:m], pips)
    same = all(np.allclose(r.pressure, res.pressure[i * len(pips):(i + 1) * len(pips)], equal_nan=True) for i, r in enumerate(ref))
    steps = n_cand * n_breaths * N_STEPS
    return [
        Result(f"PID search: {n_cand} candidates x {n_breaths} breaths closed loop", t_batch, "s", target="< 2 s",
               met=None if quick else t_batch < 2.0, baseline=t_loop, baseline_name="per-candidate loop (scaled)",
               ratio=t_loop / t_batch, peak_mem_mb=mem,
               extra={"controller_steps_per_s": steps / t_batch, "loop_controller_steps_per_s": steps / t_loop,
                      "loop_subset": m, "trajectories_identical": bool(same),
                      "plant_backend": SampledPlant(lung, DT).backend}),
        Result("PID search speed-up vs per-candidate loop", t_loop / t_batch, "x", target=">= 30x",
               met=None if quick else t_loop / t_batch >= 30),
    ]
