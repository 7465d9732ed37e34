"""Pressure-MPC timing (issue 6): per-step wall time and a 10-breath closed loop.

Targets: horizon 30, a model with >= 3 states, median per-step time < 0.3 ms and p99 < 2 ms; a
10-breath closed loop at dt 0.03 s in < 0.5 s. The per-step time is the whole controller step
(observer update + fallback PID + QP vector update + OSQP solve) of one loop, measured inside the
controller; the closed-loop time includes the simulator. The thread CPU time of each step is
reported beside the wall time: on a shared machine the wall-time tail (p99) is preemption by other
processes, which the CPU time excludes.

Two models: the single compartment (QP states: volume, previous flow; plus the observer's input
disturbance: 3 model states) and the viscoelastic two-compartment lung (QP states: two volumes and
the previous flow; 4 with the disturbance). Each runs on its own model as plant, PIP 15/25/35.

The peers (issue 17; :mod:`bench.mpc_peers`): the whole step beside do-mpc (IPOPT), python-control's
``control.optimal`` (warm-started), the floor of an OSQP-based step (a bare ``update`` + ``solve``)
and the fast path's affine map alone, interleaved in the same run over several repetitions. Targets:
whole-step median <= 0.1 ms and >= 30x do-mpc. do-mpc is optional (``pip install ventctl[bench]``);
without it that peer is skipped with a note.

``python -m bench.bench_mpc`` prints the distributions; ``python -m bench --only mpc`` records them.
"""

from __future__ import annotations

import sys
import time

import numpy as np

from bench import mpc_peers
from bench.common import Result
from ventctl.control.compare import breath_train
from ventctl.control.mpc import PressureMPC
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop

DT = 0.03  # s
HORIZON = 30  # samples
N_BREATHS = 10
MEDIAN_TARGET_MS, P99_TARGET_MS, LOOP_TARGET_S = 0.3, 2.0, 0.5
#: issue 17: whole-step median, ms, and speed-up over do-mpc
PEER_MEDIAN_TARGET_MS, DO_MPC_RATIO_TARGET = 0.1, 30.0
#: peer comparison sizes: breaths recorded (PIP 15/25/35), interleaved repetitions, control.optimal steps per repetition
PEER_BREATHS, PEER_REPS, PEER_OCP_STEPS = 6, 5, 1
#: repeats of the 10-breath loop (the median is reported)
LOOP_REPEATS = 3


def models() -> dict:
    """The benchmarked lung models (model = plant)."""
    return {"single_compartment": SingleCompartment(20.0, 20.0),
            "viscoelastic": LungModel("viscoelastic", (), {"R": 10.0, "C": 30.0, "P0": 0.0, "R2": 15.0, "C2": 20.0})}


def run_loop(lung, n_breaths: int = N_BREATHS):
    """One loop over ``n_breaths`` breaths; returns ``(wall time s, MPCStats)``."""
    pips = [(15.0, 25.0, 35.0)[i % 3] for i in range(n_breaths)]
    tg, uo = breath_train(pips, DT)
    mpc = PressureMPC(lung, DT, horizon=HORIZON, target=tg, u_out=uo)
    t0 = time.perf_counter()
    simulate_closed_loop(lung, mpc, tg, uo, DT)
    return time.perf_counter() - t0, mpc.stats()


def run(quick: bool = False) -> list[Result]:
    out = []
    n_breaths = 2 if quick else N_BREATHS
    for name, lung in models().items():
        run_loop(lung, 1)                                   # warm-up (imports, CasADi, first setups)
        walls, stats = [], []
        for _ in range(1 if quick else LOOP_REPEATS):
            w, s = run_loop(lung, n_breaths)
            walls.append(w)
            stats.append(s)
        steps = np.concatenate([s.step_times for s in stats]) * 1e3
        solves = np.concatenate([s.solve_times for s in stats]) * 1e3
        cpu = np.concatenate([s.step_cpu_times for s in stats]) * 1e3
        fallbacks = int(sum(s.fallbacks.sum() for s in stats))
        fast = float(np.mean([s.fast_fraction for s in stats]))
        n_states = PressureMPC(lung, DT).qp.nx + 1          # QP states + the observer's disturbance
        extra = {"model_states": n_states, "fallbacks": fallbacks, "n_steps": int(steps.size), "fast_path_fraction": fast,
                 "step_ms": {k: float(np.percentile(steps, p)) for k, p in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))},
                 "step_cpu_ms": {k: float(np.percentile(cpu, p)) for k, p in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))},
                 "osqp_solves": int(solves.size),
                 "solve_ms": {k: float(np.percentile(solves, p)) for k, p in (("p50", 50), ("p90", 90), ("p99", 99), ("max", 100))} if solves.size else {},
                 "iterations_p50_p99": [float(np.percentile(np.concatenate([s.iterations for s in stats]), p)) for p in (50, 99)] if solves.size else []}
        med, p99 = float(np.median(steps)), float(np.percentile(steps, 99))
        wall = float(np.median(walls))
        out.append(Result(f"mpc {name}: per-step time, median (N={HORIZON})", med, "ms", f"< {MEDIAN_TARGET_MS}",
                          None if quick else med < MEDIAN_TARGET_MS, extra=extra))
        out.append(Result(f"mpc {name}: per-step time, p99", p99, "ms", f"< {P99_TARGET_MS}",
                          None if quick else p99 < P99_TARGET_MS))
        out.append(Result(f"mpc {name}: {n_breaths}-breath closed loop (dt {DT} s)", wall, "s", f"< {LOOP_TARGET_S}",
                          None if quick or n_breaths != N_BREATHS else wall < LOOP_TARGET_S))
    return out + peers(quick)


def peers(quick: bool = False) -> list[Result]:
    """The whole step beside do-mpc, control.optimal (warm), the OSQP floor and the affine map."""
    c = mpc_peers.compare(n_breaths=1 if quick else PEER_BREATHS, reps=1 if quick else PEER_REPS,
                          ocp_steps=0 if quick else PEER_OCP_STEPS)
    sm = c["summary"]
    me = sm["ventctl whole step"]
    med, p99 = me["median_ms"]["median"], me["p99_ms"]["median"]
    floor = sm["OSQP minimal (update + solve)"]["median_ms"]["median"]
    extra = {"contenders": sm, "first_move_max_diff_Lps": c["first_move_max_diff_Lps"],
             "fast_path_fraction": c["fast_fraction"], "steps": c["steps"], "reps": c["reps"],
             "load_average": c["load_average"], "floor": "OSQP minimal (update + solve)", "floor_ms": floor,
             "vs_floor": floor / med, "affine_map_ms": sm["affine map"]["median_ms"]["median"]}
    dm = sm.get("do-mpc (IPOPT)")
    if dm is None:
        extra["note"] = "do-mpc not installed (pip install ventctl[bench]): that peer was skipped"
    ratio = dm["median_ms"]["median"] / med if dm else None
    met = None if quick else (med <= PEER_MEDIAN_TARGET_MS and ratio is not None and ratio >= DO_MPC_RATIO_TARGET)
    out = [Result(f"mpc whole step, horizon {HORIZON}, median (beside do-mpc)", med, "ms",
                  f"<= {PEER_MEDIAN_TARGET_MS} ms, >= {DO_MPC_RATIO_TARGET:g}x", met,
                  baseline=dm["median_ms"]["median"] if dm else None,
                  baseline_name="do-mpc make_step (IPOPT), same problem" if dm else "", ratio=ratio, extra=extra),
           Result(f"mpc whole step, horizon {HORIZON}, p99 (beside do-mpc)", p99, "ms", "(peer)",
                  baseline=dm["p99_ms"]["median"] if dm else None, baseline_name="do-mpc p99" if dm else "",
                  ratio=dm["p99_ms"]["median"] / p99 if dm else None),
           Result(f"mpc whole step, horizon {HORIZON}, beside the OSQP floor", med, "ms", "(floor)",
                  baseline=floor, baseline_name="OSQP minimal (update + solve)", ratio=floor / med)]
    oc = sm.get("control.optimal (warm)")
    if oc:
        out.append(Result(f"mpc whole step, horizon {HORIZON}, beside control.optimal (warm)", med, "ms", "(peer)",
                          baseline=oc["median_ms"]["median"], baseline_name="control.optimal compute_trajectory, warm",
                          ratio=oc["median_ms"]["median"] / med))
    return out


def main() -> int:
    quick = "--quick" in sys.argv
    for r in run(quick=quick):
        if r.ratio is not None:
            print(f"{r.name:60s} {r.value:9.4f} {r.unit:3s} {r.baseline_name}: {r.baseline:.4g} -> {r.ratio:.1f}x")
            continue
        print(f"{r.name:60s} {r.value:9.4f} {r.unit:3s} target {r.target:8s} met {r.met}")
        if "model_states" in r.extra:
            e = r.extra
            print(f"    model states {e['model_states']}, steps {e['n_steps']}, fast path {e['fast_path_fraction']:.1%}, "
                  f"OSQP solves {e['osqp_solves']}, fallbacks {e['fallbacks']}, OSQP iterations p50/p99 {e['iterations_p50_p99']}")
            print("    per step  (ms): " + "  ".join(f"{k} {v:.3f}" for k, v in e["step_ms"].items()))
            print("    per step, thread CPU (ms): " + "  ".join(f"{k} {v:.3f}" for k, v in e["step_cpu_ms"].items()))
            print("    per solve (ms): " + "  ".join(f"{k} {v:.3f}" for k, v in e["solve_ms"].items()))
    return 0


if __name__ == "__main__":
    sys.exit(main())
