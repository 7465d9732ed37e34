"""Open-loop replay throughput (issues 3, 17): command-driven single compartment + tanh valve + exhale
limb, 75,000 breaths x 80 steps (6 M samples), beside what a user would write instead, interleaved in
the same run.

Contenders:

- **ventctl**: :func:`~ventctl.sim.openloop.simulate_command_driven` -- pressure *and* the errors
  against the measurement (MAE, inspiratory MAE, per-breath MAE); for this case its compiled path
  (:mod:`ventctl.sim.compiled`);
- **ventctl, numpy path**: the same call with the compiled path off;
- **lfilter per phase** (the peer of issue 17): the valve's flow with numpy, then
  ``scipy.signal.lfilter`` over the inspiratory block of every breath and over the expiratory block
  from the state the first left (the exhale limb's constant input as a bias), the layout's regularity
  (30 + 50 steps per breath) used by reshaping: pressure only, no scoring;
- **numba loop**: a fused numba loop over the record written the way a user would (reset at every
  breath, ``math.tanh``, the exhale limb in closed form): pressure only;
- **plain scalar loop**: floats and ``math.tanh`` (the per-step baseline), timed on a subset and
  scaled;
- **floor**: one pass that reads the two command arrays and writes one output (``np.add(u_in, u_out,
  out=...)``): the memory traffic any replay needs.

All contenders' pressures are checked against ventctl's. Targets: < 1 s and < 2 GB (issue 3);
ventctl >= 1.0x lfilter's throughput (issue 17). Throughputs in samples/s; ``ratio`` = ventctl's
throughput / the other's (median over the rounds).
"""

from __future__ import annotations

import math
import time
from pathlib import Path

import numpy as np

from bench.common import Result
from bench.interleave import compare, first_call
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.actuator import R_EXHALE_DEFAULT
from ventctl.sim.openloop import simulate_command_driven

DT = 0.03  # s
STEPS = 80  # per breath, as in the Kaggle data
INSP_STEPS = 30  # 0.9 s of inspiration
PEEP = 5.0  # cmH2O
#: interleaved rounds
ROUNDS = 7


def make_replay(n_breaths: int, seed: int = 0) -> Replay:
    """Kaggle-shaped replay: n_breaths x 80 steps, random inspiratory commands (SYNTHETIC)."""
    rng = np.random.default_rng(seed)
    n = n_breaths * STEPS
    step = np.tile(np.arange(STEPS), n_breaths)
    insp = step < INSP_STEPS
    u_in = np.where(insp, rng.uniform(20, 60, n), 0.0)
    return Replay(time=np.arange(n) * DT, pressure=np.full(n, PEEP), meta=ReplayMeta(dt=DT, PEEP=PEEP),
                  u_in=u_in, u_out=(~insp).astype(float), breath_id=np.repeat(np.arange(n_breaths), STEPS))


def python_loop(replay: Replay, lung: SingleCompartment, valve: TanhValve, r_exhale: float = R_EXHALE_DEFAULT):
    """The same model stepped sample by sample in plain Python (the per-step baseline)."""
    C, R, P0, peep, dt = lung.C_L, lung.R, lung.P0, PEEP, replay.dt
    out = []
    bid, u_in, u_out, p_meas = (a.tolist() for a in (replay.breath_id, replay.u_in, replay.u_out, replay.pressure))
    v = 0.0
    for k in range(len(u_in)):
        qv = min(max(valve.scale * (math.tanh(valve.k * (u_in[k] - valve.u_mid)) + 1.0), 0.0), valve.q_max)
        g = u_out[k] / r_exhale
        if k == 0 or bid[k] != bid[k - 1]:     # the breath starts at its measured pressure
            v = C * (p_meas[k] - P0 - R * (qv - g * (p_meas[k] - peep)))
        q = (qv - g * (v / C + P0 - peep)) / (1.0 + g * R)
        out.append(P0 + v / C + R * q)
        v += q * dt
    return np.array(out)


def lfilter_per_phase(replay: Replay, lung: SingleCompartment, valve: TanhValve, r_exhale: float = R_EXHALE_DEFAULT):
    """The peer: numpy valve, then ``lfilter`` per phase over all breaths (inspiration: the volume
    integrates the valve flow; expiration: a first-order filter of the flow plus the limb's bias)."""
    from scipy.signal import lfilter

    C, R, P0, dt = lung.C_L, lung.R, lung.P0, replay.dt
    qv = valve.flow(replay.u_in).reshape(-1, STEPS)
    p_meas = replay.pressure.reshape(-1, STEPS)
    qi, qe = qv[:, :INSP_STEPS], qv[:, INSP_STEPS:]
    v0 = C * (p_meas[:, 0] - P0 - R * qi[:, 0])
    vi, zf = lfilter([0.0, dt], [1.0, -1.0], qi, axis=1, zi=v0[:, None])
    g = 1.0 / r_exhale
    k = 1.0 / (1.0 + g * R)
    a = 1.0 - dt * g * k / C
    w = dt * k * (qe + g * (PEEP - P0))
    ve, _ = lfilter([0.0, 1.0], [1.0, -a], w, axis=1, zi=zf)
    p = np.empty_like(qv)
    p[:, :INSP_STEPS] = P0 + vi / C + R * qi
    p[:, INSP_STEPS:] = P0 + ve / C + R * k * (qe - g * (P0 + ve / C - PEEP))
    return p.ravel()


def _numba_loop():
    import numba

    @numba.njit(cache=False)
    def loop(bid, u_in, u_out, p_meas, dt, k, u_mid, scale, q_max, R, C, P0, peep, r_ex, out):
        v = 0.0
        for i in range(u_in.shape[0]):
            qv = min(max(scale * (math.tanh(k * (u_in[i] - u_mid)) + 1.0), 0.0), q_max)
            g = u_out[i] / r_ex
            if i == 0 or bid[i] != bid[i - 1]:
                v = C * (p_meas[i] - P0 - R * (qv - g * (p_meas[i] - peep)))
            q = (qv - g * (v / C + P0 - peep)) / (1.0 + g * R)
            out[i] = P0 + v / C + R * q
            v += q * dt

    return loop


def first_calls() -> dict:
    """ventctl's compiled replay, first call in a fresh process after the numpy path has run once
    (python-control, CasADi loaded): cold (an empty numba cache: compile) and with the on-disk cache (load)."""
    setup = ("from bench.bench_openloop import make_replay\nfrom ventctl.physics.lung import SingleCompartment\n"
             "from ventctl.sim.openloop import simulate_command_driven\nreplay = make_replay(100)\n"
             "lung = SingleCompartment(R=20, C=20, P0=5.0)\nimport ventctl.sim.compiled as vc\n"
             "keep = vc.worth_compiling\nvc.worth_compiling = lambda n: False\n"
             "simulate_command_driven(lung, replay)\nvc.worth_compiling = keep")
    call = "simulate_command_driven(lung, replay)"
    root = Path(__file__).resolve().parent.parent
    return {"cold_no_cache": first_call(setup, call, False, root), "with_cache": first_call(setup, call, True, root)}


def run(quick: bool = False) -> list[Result]:
    lung, valve = SingleCompartment(R=20, C=20, P0=PEEP), TanhValve()
    n_breaths = 750 if quick else 75_000
    replay = make_replay(n_breaths)
    steps = n_breaths * STEPS
    loop = _numba_loop()
    consts = (DT, valve.k, valve.u_mid, valve.scale, valve.q_max, lung.R, lung.C_L, lung.P0, PEEP, R_EXHALE_DEFAULT)

    def numba_loop():
        out = np.empty(steps)
        loop(replay.breath_id, replay.u_in, replay.u_out, replay.pressure, *consts, out)
        return out

    def numpy_path():
        import ventctl.sim.compiled as vc

        keep = vc.worth_compiling
        vc.worth_compiling = lambda n: False
        try:
            return simulate_command_driven(lung, replay, valve=valve)
        finally:
            vc.worth_compiling = keep

    def floor():
        return np.add(replay.u_in, replay.u_out, out=np.empty(steps))

    contenders = {"ventctl": lambda: simulate_command_driven(lung, replay, valve=valve),
                  "ventctl numpy path": numpy_path, "lfilter per phase": lambda: lfilter_per_phase(replay, lung, valve),
                  "numba loop": numba_loop, "floor (read 2 arrays, write 1)": floor}
    c = compare(contenders, rounds=2 if quick else ROUNDS)
    sub = make_replay(max(n_breaths // 150, 5))
    t0 = time.perf_counter()
    p_scalar = python_loop(sub, lung, valve)
    scalar_rate = len(sub) / (time.perf_counter() - t0)
    # every contender gives the same pressures
    ref = simulate_command_driven(lung, replay, valve=valve)
    diff = {"ventctl numpy path": float(np.max(np.abs(numpy_path().pressure - ref.pressure))),
            "lfilter per phase": float(np.max(np.abs(lfilter_per_phase(replay, lung, valve) - ref.pressure))),
            "numba loop": float(np.max(np.abs(numba_loop() - ref.pressure))),
            "plain scalar loop": float(np.max(np.abs(p_scalar - ref.pressure[:len(sub)])))}
    s = c["contenders"]
    rate = {k: steps / v["median_s"] for k, v in s.items()}
    me = s["ventctl"]
    extra = {"steps": steps, "rounds": c["rounds"], "load_average": c["load_average"],
             "contenders": {k: {"min_s": v["min_s"], "median_s": v["median_s"], "peak_mem_mb": v["peak_mem_mb"],
                                "steps_per_s_median": rate[k]} for k, v in s.items()},
             "plain_scalar_loop_steps_per_s": scalar_rate, "scalar_subset_steps": len(sub),
             "max_abs_diff_vs_ventctl_cmH2O": diff, "floor": "floor (read 2 arrays, write 1)",
             "ventctl_vs_floor": me["median_s"] / s["floor (read 2 arrays, write 1)"]["median_s"],
             "first_call": None if quick else first_calls(),
             "note": "ventctl's figure includes the scoring (MAE, inspiratory MAE, per-breath MAE); the peers "
                     "compute the pressure only"}
    r_lf = rate["ventctl"] / rate["lfilter per phase"]
    return [
        Result("open-loop replay 75k breaths x 80 steps" if not quick else "open-loop replay (quick)",
               me["median_s"], "s", target="< 1 s", met=(me["median_s"] < 1.0) if not quick else None,
               peak_mem_mb=me["peak_mem_mb"], extra={"min_s": me["min_s"], "steps": steps, "steps_per_s": rate["ventctl"]}),
        Result("open-loop replay throughput vs lfilter per phase", rate["ventctl"], "steps/s", target=">= 1.0x",
               met=(r_lf >= 1.0) if not quick else None, baseline=rate["lfilter per phase"],
               baseline_name="scipy.signal.lfilter per phase, same run", ratio=r_lf, peak_mem_mb=me["peak_mem_mb"],
               extra=extra),
        Result("open-loop replay throughput vs numba loop", rate["ventctl"], "steps/s", target="(peer)",
               baseline=rate["numba loop"], baseline_name="user-written numba loop", ratio=rate["ventctl"] / rate["numba loop"]),
        Result("open-loop replay throughput vs floor", rate["ventctl"], "steps/s", target="(floor)",
               baseline=rate["floor (read 2 arrays, write 1)"], baseline_name="np.add of the two command arrays",
               ratio=rate["ventctl"] / rate["floor (read 2 arrays, write 1)"]),
        Result("open-loop replay throughput vs ventctl's numpy path", rate["ventctl"], "steps/s", target="(own numpy path)",
               baseline=rate["ventctl numpy path"], baseline_name="simulate_command_driven, compiled path off",
               ratio=rate["ventctl"] / rate["ventctl numpy path"]),
        Result("open-loop replay throughput vs plain scalar Python loop", rate["ventctl"], "steps/s",
               target="(per-step baseline)", baseline=scalar_rate, baseline_name="plain scalar loop (floats, math.tanh)",
               ratio=rate["ventctl"] / scalar_rate),
        Result("open-loop replay peak memory", me["peak_mem_mb"], "MB", target="< 2000 MB",
               met=me["peak_mem_mb"] < 2000 if not quick else None),
    ]
