"""MPC per-step time against the horizon (10, 30, 100), with the exact fast path (the default) and
with OSQP on every step (``fast_path=False``; the sparse formulation should grow about linearly),
single compartment R20/C20, PIP 15/25/35.

The peers (do-mpc, ``control.optimal`` warm-started, the OSQP floor) are compared in
:mod:`bench.bench_mpc` (same problem, interleaved, several repetitions); the earlier comparison here
(``control.optimal`` solved cold against re-solves of an already-solved QP) is gone.
"""

from __future__ import annotations

import numpy as np

from bench.common import Result
from ventctl.control.compare import breath_train
from ventctl.control.mpc import PressureMPC
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop

DT = 0.03  # s
HORIZONS = (10, 30, 100)
LUNG = SingleCompartment(20.0, 20.0)


def step_times(horizon: int, n_breaths: int, fast_path: bool = True) -> np.ndarray:
    """Per-step controller times (ms) over a closed loop of ``n_breaths`` breaths."""
    tg, uo = breath_train([(15.0, 25.0, 35.0)[i % 3] for i in range(n_breaths)], DT)
    mpc = PressureMPC(LUNG, DT, horizon=horizon, target=tg, u_out=uo, solve_budget=1e9, fast_path=fast_path)
    simulate_closed_loop(LUNG, mpc, tg, uo, DT)
    return np.asarray(mpc.stats().step_times) * 1e3


def run(quick: bool = False) -> list[Result]:
    out = []
    for fast in (True, False):
        label = "fast path" if fast else "OSQP every step"
        medians = {}
        for N in HORIZONS if not quick else (10, 30):
            st = step_times(N, 1 if quick else 6, fast)
            medians[N] = float(np.median(st))
            out.append(Result(f"mpc per-step time, horizon {N} ({label})", medians[N], "ms", target="(scaling)",
                              extra={"p99_ms": float(np.percentile(st, 99)), "steps": int(st.size)}))
        if quick:      # two tiny runs: the exponent is noise (and may be negative)
            continue
        Ns = np.array(sorted(medians))
        slope = float(np.polyfit(np.log(Ns), np.log([medians[n] for n in Ns]), 1)[0])
        out.append(Result(f"mpc per-step time growth exponent vs horizon ({label})", slope, "1",
                          target="<= 1 (linear)", met=slope <= 1.1))
    return out
