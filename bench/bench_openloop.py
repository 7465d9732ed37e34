"""Open-loop replay throughput (issue 3): command-driven single compartment + tanh valve.

Target: 75,000 breaths x 80 steps in < 1 s with < 2 GB peak memory, >= 50x faster than a
straightforward per-step Python loop of the same model (the loops are timed on a subset and their
per-step rate extrapolated; all figures are reported as steps/s). Two loops are measured:

- the *straightforward* loop: the same model objects stepped sample by sample (the discrete phase
  systems' matrices and the valve's ``flow``, numpy per step) -- what the target is judged on;
- a hand-written scalar loop (plain floats and ``math.tanh``): the hardest pure-Python peer, reported
  beside it so the ratio is not flattered.
"""

from __future__ import annotations

import math

import numpy as np

from bench.common import Result, peak_memory_mb, timed
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.actuator import R_EXHALE_DEFAULT
from ventctl.sim.openloop import simulate_command_driven
from ventctl.sim.plant import command_phase_systems

DT = 0.03  # s
STEPS = 80  # per breath, as in the Kaggle data
INSP_STEPS = 30  # 0.9 s of inspiration


def make_replay(n_breaths: int, seed: int = 0) -> Replay:
    """Kaggle-shaped replay: n_breaths x 80 steps, random inspiratory commands."""
    rng = np.random.default_rng(seed)
    n = n_breaths * STEPS
    step = np.tile(np.arange(STEPS), n_breaths)
    insp = step < INSP_STEPS
    u_in = np.where(insp, rng.uniform(20, 60, n), 0.0)
    return Replay(time=np.arange(n) * DT, pressure=np.full(n, 5.0), meta=ReplayMeta(dt=DT, PEEP=5.0),
                  u_in=u_in, u_out=(~insp).astype(float), breath_id=np.repeat(np.arange(n_breaths), STEPS))


def model_loop(replay: Replay, lung, valve, r_exhale: float = R_EXHALE_DEFAULT):
    """The same model stepped sample by sample with its own objects (the straightforward baseline)."""
    systems = command_phase_systems(lung, replay.dt, 5.0, r_exhale)
    A = [s.A for s in systems]
    B = [s.B for s in systems]
    C = [s.C for s in systems]
    D = [s.D for s in systems]
    out = np.empty(len(replay))
    x = None
    for k in range(len(replay)):
        ph = int(replay.u_out[k] > 0.5)
        inp = np.array([float(valve.flow(replay.u_in[k])), 1.0])
        if k == 0 or replay.breath_id[k] != replay.breath_id[k - 1]:
            p_rest = replay.pressure[k] - (D[ph] @ inp)[0]
            x = np.asarray(lung.state_at_pressure(p_rest), dtype=float).ravel()
        out[k] = lung.P0 + (C[ph] @ x + D[ph] @ inp)[0]
        x = A[ph] @ x + B[ph] @ inp
    return out


def python_loop(replay: Replay, lung: SingleCompartment, valve: TanhValve, r_exhale: float = R_EXHALE_DEFAULT):
    """The same model stepped sample by sample in plain Python (the baseline)."""
    C = lung.C_L
    R = lung.R
    peep = 5.0
    out = []
    bid = replay.breath_id.tolist()
    u_in = replay.u_in.tolist()
    u_out = replay.u_out.tolist()
    p_meas = replay.pressure.tolist()
    v = 0.0
    for k in range(len(u_in)):
        if k == 0 or bid[k] != bid[k - 1]:
            qv0 = valve.scale * (math.tanh(valve.k * (u_in[k] - valve.u_mid)) + 1.0)
            v = C * (p_meas[k] - R * min(qv0, valve.q_max) * (1 - u_out[k]) - lung.P0)
        qv = min(max(valve.scale * (math.tanh(valve.k * (u_in[k] - valve.u_mid)) + 1.0), 0.0), valve.q_max)
        g = u_out[k] / r_exhale
        q = (qv - g * (v / C + lung.P0 - peep)) / (1.0 + g * R)
        out.append(lung.P0 + v / C + R * q)
        v += q * replay.dt
    return out


def run(quick: bool = False) -> list[Result]:
    lung, valve = SingleCompartment(R=20, C=20, P0=5.0), TanhValve()
    n_breaths = 750 if quick else 75_000
    replay = make_replay(n_breaths)
    steps = n_breaths * STEPS
    t_vec = timed(lambda: simulate_command_driven(lung, replay, valve=valve), repeats=3 if quick else 5)
    mem = peak_memory_mb(lambda: simulate_command_driven(lung, replay, valve=valve))
    sub = make_replay(max(n_breaths // 150, 5))
    reps = 3 if quick else 5
    scalar_rate = len(sub) / timed(lambda: python_loop(sub, lung, valve), repeats=reps)
    small = make_replay(max(n_breaths // 1500, 5))
    loop_rate = len(small) / timed(lambda: model_loop(small, lung, valve), repeats=reps)
    vec_rate = steps / t_vec
    # all three agree (same model, same convention)
    vec = simulate_command_driven(lung, sub, valve=valve).pressure
    err = float(max(np.max(np.abs(vec - np.asarray(python_loop(sub, lung, valve)))),
                    np.max(np.abs(simulate_command_driven(lung, small, valve=valve).pressure - model_loop(small, lung, valve)))))
    return [
        Result("open-loop replay 75k breaths x 80 steps" if not quick else "open-loop replay (quick)",
               t_vec, "s", target="< 1 s", met=(t_vec < 1.0) if not quick else None, peak_mem_mb=mem,
               extra={"steps": steps, "steps_per_s": vec_rate, "max_abs_diff_vs_loop_cmH2O": err}),
        Result("open-loop replay throughput vs per-step Python loop", vec_rate, "steps/s", target=">= 50x",
               baseline=loop_rate, baseline_name="per-step loop over the model's objects", ratio=vec_rate / loop_rate,
               met=(vec_rate / loop_rate >= 50) if not quick else None),
        Result("open-loop replay throughput vs scalar Python loop", vec_rate, "steps/s", target="(peer)",
               baseline=scalar_rate, baseline_name="hand-written scalar loop", ratio=vec_rate / scalar_rate),
        Result("open-loop replay peak memory", mem, "MB", target="< 2000 MB", met=mem < 2000 if not quick else None),
    ]
