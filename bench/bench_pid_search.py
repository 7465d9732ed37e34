"""Benchmark: many PID candidates x breaths of closed loop on the nonlinear plant (tanh valve + lung).

Prints the batched time for N candidates x B breaths, the per-candidate Python loop time (measured on
a subset and scaled), and the speed-up. Usage: ``python bench/bench_pid_search.py [N] [B]``.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from ventctl.control.pid import PID
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import target_batch

#: control period, s (the thesis's rigs)
DT = 0.03
#: steps per breath (3 s breath at 20/min)
N_STEPS = 100
#: candidates timed one at a time for the Python-loop reference
LOOP_SUBSET = 100


def run(n_candidates: int = 10_000, n_breaths: int = 10, loop_subset: int = LOOP_SUBSET, seed: int = 0) -> dict:
    """Time the batch and the per-candidate loop; returns the numbers (s, and the speed-up)."""
    rng = np.random.default_rng(seed)
    kp = rng.uniform(0.0, 10.0, n_candidates)
    ki = rng.uniform(0.0, 10.0, n_candidates)
    pips = np.linspace(15.0, 35.0, n_breaths)
    lung = SingleCompartment(20.0, 20.0, P0=5.0)
    tg, uo = target_batch(5.0, np.tile(pips, n_candidates), 1.0, 0.0, N_STEPS, DT)
    pid = PID(kp=np.repeat(kp, n_breaths), ki=np.repeat(ki, n_breaths), kd=np.zeros(n_candidates * n_breaths), dt=DT)
    simulate_closed_loop(lung, PID(kp=kp[0], ki=ki[0], kd=0.0, dt=DT), tg[:n_breaths], uo[:n_breaths], DT,
                         peep=5.0)  # warm-up (imports, c2d)
    t0 = time.perf_counter()
    res = simulate_closed_loop(lung, pid, tg, uo, DT, peep=5.0)
    t_batch = time.perf_counter() - t0
    t0 = time.perf_counter()
    res2 = simulate_closed_loop(lung, pid, tg, uo, DT, peep=5.0)
    t_batch_warm = time.perf_counter() - t0
    m = min(loop_subset, n_candidates)
    tg1, uo1 = target_batch(5.0, pips, 1.0, 0.0, N_STEPS, DT)
    t0 = time.perf_counter()
    for i in range(m):
        r1 = simulate_closed_loop(lung, PID(kp=kp[i], ki=ki[i], kd=0.0, dt=DT), tg1, uo1, DT, peep=5.0)
    t_loop = (time.perf_counter() - t0) / m * n_candidates
    assert np.allclose(r1.pressure, res.pressure[(m - 1) * n_breaths:m * n_breaths], equal_nan=True)
    return {"candidates": n_candidates, "breaths": n_breaths, "steps": N_STEPS, "batch_s": t_batch,
            "batch_warm_s": t_batch_warm, "loop_s_extrapolated": t_loop, "loop_subset": m,
            "speedup": t_loop / t_batch, "stable_fraction": float(res2.stable.mean())}


def main(argv=None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    n = int(argv[0]) if argv else 10_000
    b = int(argv[1]) if len(argv) > 1 else 10
    r = run(n, b)
    print(f"closed loop, {r['candidates']} PID candidates x {r['breaths']} breaths x {r['steps']} steps "
          f"(tanh valve + single compartment, dt {DT} s)")
    print(f"  batched:              {r['batch_s']:.3f} s (second run {r['batch_warm_s']:.3f} s)")
    print(f"  per-candidate loop:   {r['loop_s_extrapolated']:.1f} s (timed on {r['loop_subset']} candidates, scaled)")
    print(f"  speed-up:             {r['speedup']:.0f}x")


if __name__ == "__main__":
    main()
