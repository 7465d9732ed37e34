"""Closed-loop PID search throughput (issues 5, 17): 10,000 PID candidates x 10 breaths (100 steps each)
on the nonlinear plant (tanh valve + exhale limb + single compartment), batched, beside the loops a
user would write instead, interleaved in the same run.

Contenders (all produce the same pressure, flow and command trajectories, checked):

- **ventctl**: :func:`~ventctl.sim.closed_loop.simulate_closed_loop` with a batched
  :class:`~ventctl.control.pid.PID` (the one closed-loop driver; for this case its compiled path,
  :mod:`ventctl.sim.compiled`);
- **ventctl, numpy path**: the same driver with the compiled path off (one array update per step);
- **numba, time-major** (the peer of issue 17): a fused numba loop written the way a user would, outer
  loop over time, inner over the loops, on time-major arrays;
- **numba, loop-major**: the same fused loop with the outer loop over the loops (each loop's steps
  are then one chain of dependent operations);
- **plain scalar Python loop**: floats and ``math.tanh``, timed on a subset of candidates and scaled;
- **floor**: one pass that reads the target and phase arrays and writes the three output arrays
  (``np.add``/``np.copyto``): the memory traffic any batched closed loop needs.

Targets: < 2 s (issue 5); ventctl >= 1.0x the numba time-major loop (issue 17). The numba
contenders and ventctl's kernels are compiled before timing; the first call of ventctl's compiled
loop in a fresh process, cold (an empty numba cache: compile) and cached, is reported in ``extra``.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from bench.common import Result
from bench.interleave import compare, first_call
from ventctl.control.pid import PID
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.sim.actuator import R_EXHALE_DEFAULT
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import target_batch

#: control period, s (the thesis's rigs)
DT = 0.03
#: steps per breath (3 s breath at 20/min)
N_STEPS = 100
#: PEEP, cmH2O; lung R cmH2O/(L/s), C mL/cmH2O
PEEP, R_LUNG, C_LUNG = 5.0, 20.0, 20.0
#: candidates of the plain Python loop (scaled to all)
SCALAR_SUBSET = 20
#: interleaved rounds
ROUNDS = 7
ROOT = Path(__file__).resolve().parent.parent
FLOOR = "floor (2 input arrays -> 3 output arrays, numpy copies)"


def _problem(n_candidates: int, n_breaths: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    kp = rng.uniform(0.0, 10.0, n_candidates)
    ki = rng.uniform(0.0, 10.0, n_candidates)
    pips = np.linspace(15.0, 35.0, n_breaths)
    return kp, ki, pips


def ventctl_loop(lung, kp, ki, tg, uo, nb: int):
    """The batch through ventctl's closed-loop driver."""
    pid = PID(kp=np.repeat(kp, nb), ki=np.repeat(ki, nb), kd=0.0, dt=DT)
    return simulate_closed_loop(lung, pid, tg, uo, DT, peep=PEEP)


def ventctl_numpy(lung, kp, ki, tg, uo, nb: int):
    """The same driver with the compiled path switched off (its numpy path)."""
    import ventctl.sim.compiled as vc

    keep = vc.worth_compiling
    vc.worth_compiling = lambda n: False
    try:
        return ventctl_loop(lung, kp, ki, tg, uo, nb)
    finally:
        vc.worth_compiling = keep


def _numba_peers():
    """The user-written numba loops (compiled on first call)."""
    import numba

    @numba.njit(cache=False)
    def time_major(kp, ki, target_t, u_out_t, dt, k, u_mid, scale, q_max, R, C, P0, peep, r_ex, p_t, q_t, u_t):
        nt, n = target_t.shape
        vol = np.zeros(n)
        integ = np.zeros(n)
        y = np.full(n, peep)
        for t in range(nt):
            for i in range(n):
                r = target_t[t, i]
                e = r - y[i]
                if u_out_t[t, i] < 0.5:
                    u_raw = kp[i] * e + integ[i]
                    u = min(max(u_raw, 0.0), 100.0)
                    if not ((u_raw >= 100.0 and e > 0) or (u_raw <= 0.0 and e < 0)):
                        integ[i] += ki[i] * dt * e
                else:
                    u = 0.0
                    integ[i] = 0.0
                qv = min(max(scale * (math.tanh(k * (u - u_mid)) + 1.0), 0.0), q_max)
                g = u_out_t[t, i] / r_ex
                po = P0 + vol[i] / C
                q = (qv - g * (po - peep)) / (1.0 + g * R)
                p = po + R * q
                vol[i] += q * dt
                y[i] = p
                p_t[t, i] = p
                q_t[t, i] = q
                u_t[t, i] = u

    @numba.njit(cache=False)
    def loop_major(kp, ki, target, u_out, dt, k, u_mid, scale, q_max, R, C, P0, peep, r_ex, p_o, q_o, u_o):
        n, nt = target.shape
        for i in range(n):
            vol = 0.0
            integ = 0.0
            y = peep
            for t in range(nt):
                r = target[i, t]
                e = r - y
                if u_out[i, t] < 0.5:
                    u_raw = kp[i] * e + integ
                    u = min(max(u_raw, 0.0), 100.0)
                    if not ((u_raw >= 100.0 and e > 0) or (u_raw <= 0.0 and e < 0)):
                        integ += ki[i] * dt * e
                else:
                    u = 0.0
                    integ = 0.0
                qv = min(max(scale * (math.tanh(k * (u - u_mid)) + 1.0), 0.0), q_max)
                g = u_out[i, t] / r_ex
                po = P0 + vol / C
                q = (qv - g * (po - peep)) / (1.0 + g * R)
                y = po + R * q
                vol += q * dt
                p_o[i, t] = y
                q_o[i, t] = q
                u_o[i, t] = u

    return time_major, loop_major


def scalar_loop(kp, ki, tg, uo, nb: int, valve: TanhValve, R=R_LUNG, C=C_LUNG / 1000.0, r_ex=R_EXHALE_DEFAULT):
    """Plain Python: one loop at a time, one sample at a time, floats and ``math.tanh``."""
    out = []
    for c in range(len(kp)):
        for b in range(nb):
            row_t, row_u = tg[c * nb + b].tolist(), uo[c * nb + b].tolist()
            vol, integ, y = 0.0, 0.0, PEEP
            p_row = []
            for r, u_o in zip(row_t, row_u):
                e = r - y
                if u_o < 0.5:
                    u_raw = kp[c] * e + integ
                    u = min(max(u_raw, 0.0), 100.0)
                    if not ((u_raw >= 100.0 and e > 0) or (u_raw <= 0.0 and e < 0)):
                        integ += ki[c] * DT * e
                else:
                    u, integ = 0.0, 0.0
                qv = min(max(valve.scale * (math.tanh(valve.k * (u - valve.u_mid)) + 1.0), 0.0), valve.q_max)
                g = u_o / r_ex
                po = PEEP + vol / C
                q = (qv - g * (po - PEEP)) / (1.0 + g * R)
                y = po + R * q
                vol += q * DT
                p_row.append(y)
            out.append(p_row)
    return np.array(out)


def first_calls() -> dict:
    """ventctl's compiled closed loop, first call in a fresh process after the numpy path has run once
    (python-control, CasADi loaded): cold (an empty numba cache: compile) and with the on-disk cache (load)."""
    setup = ("import numpy as np\nfrom bench.bench_pid_search import _problem, ventctl_loop, ventctl_numpy\n"
             "from ventctl.physics.lung import SingleCompartment\nfrom ventctl.sim.waveform import target_batch\n"
             "kp, ki, pips = _problem(2, 2)\ntg, uo = target_batch(5.0, np.tile(pips, 2), 1.0, 0.0, 100, 0.03)\n"
             "lung = SingleCompartment(20.0, 20.0, P0=5.0)\nventctl_numpy(lung, kp, ki, tg, uo, 2)")
    call = "ventctl_loop(lung, kp, ki, tg, uo, 2)"
    return {"cold_no_cache": first_call(setup, call, False, ROOT), "with_cache": first_call(setup, call, True, ROOT)}


def run(quick: bool = False) -> list[Result]:
    n_cand, n_breaths = (200, 3) if quick else (10_000, 10)
    lung = SingleCompartment(R_LUNG, C_LUNG, P0=PEEP)
    valve = TanhValve()
    kp, ki, pips = _problem(n_cand, n_breaths)
    tg, uo = target_batch(PEEP, np.tile(pips, n_cand), 1.0, 0.0, N_STEPS, DT)
    kp_l, ki_l = np.repeat(kp, n_breaths), np.repeat(ki, n_breaths)
    tg_t, uo_t = np.ascontiguousarray(tg.T), np.ascontiguousarray(uo.T)
    time_major, loop_major = _numba_peers()
    shape = tg.shape
    consts = (DT, valve.k, valve.u_mid, valve.scale, valve.q_max, R_LUNG, C_LUNG / 1000.0, PEEP, PEEP, R_EXHALE_DEFAULT)

    def numba_time_major():
        out = [np.empty(shape[::-1]) for _ in range(3)]
        time_major(kp_l, ki_l, tg_t, uo_t, *consts, *out)
        return [o.T for o in out]

    def numba_loop_major():
        out = [np.empty(shape) for _ in range(3)]
        loop_major(kp_l, ki_l, tg, uo, *consts, *out)
        return out

    def floor():
        out = [np.empty(shape) for _ in range(3)]
        np.add(tg, uo, out=out[0])
        np.copyto(out[1], tg)
        np.copyto(out[2], uo)
        return out

    contenders = {"ventctl": lambda: ventctl_loop(lung, kp, ki, tg, uo, n_breaths),
                  "ventctl numpy path": lambda: ventctl_numpy(lung, kp, ki, tg, uo, n_breaths),
                  "numba time-major loop": numba_time_major, "numba loop-major loop": numba_loop_major,
                  FLOOR: floor}
    c = compare(contenders, rounds=2 if quick else ROUNDS)
    m = min(SCALAR_SUBSET, n_cand) if not quick else 2
    t0 = time.perf_counter()
    p_scalar = scalar_loop(kp[:m], ki[:m], tg, uo, n_breaths, valve)
    t_scalar = (time.perf_counter() - t0) * n_cand / m
    # every contender gives the same trajectories
    ref = ventctl_loop(lung, kp, ki, tg, uo, n_breaths)
    npy = ventctl_numpy(lung, kp, ki, tg, uo, n_breaths)
    tm, lm = numba_time_major(), numba_loop_major()
    mine = (ref.pressure, ref.flow, ref.u_in)

    def worst(other):
        return float(max(np.nanmax(np.abs(a - b)) for a, b in zip(mine, other)))

    diff = {"ventctl numpy path": worst((npy.pressure, npy.flow, npy.u_in)), "numba time-major loop": worst(tm),
            "numba loop-major loop": worst(lm),
            "plain scalar loop": float(np.nanmax(np.abs(ref.pressure[:m * n_breaths] - p_scalar)))}
    s = c["contenders"]
    me, peer, lm_s, floor_s, npy_s = (s[k] for k in ("ventctl", "numba time-major loop", "numba loop-major loop",
                                                     FLOOR, "ventctl numpy path"))
    steps = n_cand * n_breaths * N_STEPS
    extra = {"steps": steps, "rounds": c["rounds"], "load_average": c["load_average"],
             "contenders": {k: {"min_s": v["min_s"], "median_s": v["median_s"], "peak_mem_mb": v["peak_mem_mb"],
                                "steps_per_s_median": steps / v["median_s"]} for k, v in s.items()},
             "plain_scalar_loop_s_scaled": t_scalar, "scalar_loop_subset_candidates": m,
             "max_abs_diff_vs_ventctl": diff, "floor": FLOOR,
             "ventctl_over_floor_median": me["median_s"] / floor_s["median_s"],
             "stable_fraction": float(ref.stable.mean())}
    if not quick:
        extra["first_call"] = first_calls()
    ratio = peer["median_s"] / me["median_s"]
    t_med = me["median_s"]
    return [
        Result(f"PID search: {n_cand} candidates x {n_breaths} breaths closed loop", t_med, "s", target="< 2 s",
               met=None if quick else t_med < 2.0, peak_mem_mb=me["peak_mem_mb"],
               extra={"min_s": me["min_s"], "controller_steps_per_s": steps / t_med}),
        Result("PID search vs numba time-major fused loop (median)", t_med, "s", target=">= 1.0x",
               met=None if quick else ratio >= 1.0, baseline=peer["median_s"],
               baseline_name="numba time-major fused loop, same run", ratio=ratio, peak_mem_mb=me["peak_mem_mb"],
               extra=extra),
        Result("PID search vs numba loop-major loop", t_med, "s", target="(peer)", baseline=lm_s["median_s"],
               baseline_name="numba loop-major fused loop, same run", ratio=lm_s["median_s"] / t_med),
        Result("PID search vs floor", t_med, "s", target="(floor)", baseline=floor_s["median_s"],
               baseline_name=FLOOR, ratio=floor_s["median_s"] / t_med),
        Result("PID search vs ventctl's numpy path", t_med, "s", target="(own numpy path)", baseline=npy_s["median_s"],
               baseline_name="simulate_closed_loop, compiled path off", ratio=npy_s["median_s"] / t_med),
        Result("PID search vs plain scalar Python loop", t_med, "s", target="(per-step baseline)", baseline=t_scalar,
               baseline_name=f"plain scalar loop (floats, math.tanh), {m} candidates scaled", ratio=t_scalar / t_med),
    ]
