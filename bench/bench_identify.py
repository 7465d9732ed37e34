"""Identification speed (issue 4) on a 20 s, 100 Hz recording (a QuickLung-like lung with a hidden
orifice resistor, PI controller in the loop, sensor noise), and diagnosis beside its sparse-regression
peers (issues 13 and 17).

Targets: a single-compartment + one-effect linear fit in < 50 ms; the single-compartment fit >= 100x
faster than a thesis-style 20 x 20 grid search over (R, C) by open-loop simulation, run here on the
same data, with an MAE no worse than the grid's best (both scored by the same flow-driven open-loop
simulation, every breath from rest with its own pressure offset; the thesis's first-sample start is
reported beside it).

Diagnosis (issue 17): ``ventctl diagnose FILE --json`` as a fresh process <= 1 s and faster than both
peers of :mod:`bench.diagnose_peers` (pysindy STLSQ, sysidentpy FROLS: the same term library and the
same 5 % gate), each a fresh process too (``python -m bench.diagnose_peers PEER FILE``); the
contenders run interleaved, ``ROUNDS`` rounds, min and median wall time and CPU time (user + system of
the child, ``os.wait4``), with the load average; peak resident memory from one more run of each
through a small launcher. The compiled CasADi steps come from the on-disk cache
(:func:`ventctl.sim.rk4.compiled`) after a warm-up; one run with an empty cache (every step compiled)
is reported beside the warm figure. The same three in one process
(imports paid once, median of ``REPEATS``); and on the independent reference suite
(:mod:`ventctl.testing.suite`, 64 cases) the share of right first recommendations (``"none"`` on a
null, else an effect :func:`~ventctl.identify.diagnose.same_answer` to a true one) and the time per
case of ventctl and of each peer. A peer whose package is missing is skipped with a note.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from bench import diagnose_peers
from bench.common import Result, byte_compile, peak_memory_mb, timed
from ventctl.identify.diagnose import chain_effects, diagnose, diagnose_chain
from ventctl.identify.fit import fit
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.openloop import batch_breaths, flow_driven_batch, simulate_flow_driven
from ventctl.synth import SynthConfig, synthesize

#: rounds of the interleaved process timings, and repeats of the in-process ones
ROUNDS, REPEATS = 5, 5
#: issue 17: ``ventctl diagnose`` on the 20 s recording as a process, s
DIAGNOSE_PROCESS_TARGET_S = 1.0
#: cases of the quick (smoke) run of the suite comparison
QUICK_CASES = ("null R20C20 dt33", "rohrer_resistance K2=15 R20C20 dt33")
#: the floor of a diagnose process: the interpreter and the libraries the diagnosis cannot do without
#: (numpy, scipy's least squares, CasADi, the CLI's click; scipy.signal, python-control and, for
#: ``--json``, rich are not among them: tests/test_cli_startup.py checks that diagnose does not import them)
FLOOR_IMPORTS = "import numpy, scipy.optimize, casadi, click"
ROOT = Path(__file__).resolve().parent.parent
_CLI = "from ventctl.cli import main; main()"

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


#: runs a command and prints its peak resident memory (KB): ``ru_maxrss`` of a child forked from this
#: benchmark would count the benchmark's own resident set at the fork, a small launcher's does not
_PEAK = ("import resource, subprocess, sys; subprocess.run(sys.argv[1:], check=True, stdout=subprocess.DEVNULL); "
         "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss)")


def _peak_mb(argv: list[str], env: dict) -> float:
    """Peak resident memory of one run of ``argv``, MB (through a small launcher process)."""
    out = subprocess.run([sys.executable, "-c", _PEAK, *argv], env=env, cwd=ROOT, check=True,
                         capture_output=True, text=True).stdout
    return float(out.split()[-1]) / 1024.0


def _process(argv: list[str], env: dict) -> dict:
    """Wall time and CPU time (user + system) s of one process (exit 0)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, env=env, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    err = p.stderr.read().decode()
    p.stderr.close()
    if os.waitstatus_to_exitcode(status) != 0:
        raise RuntimeError(f"{' '.join(argv[-3:])}: exit {os.waitstatus_to_exitcode(status)}: {err[-500:]}")
    return {"wall": wall, "cpu": usage.ru_utime + usage.ru_stime}


def _summary(runs: list[dict]) -> dict:
    walls = [r["wall"] for r in runs]
    return {"median_s": statistics.median(walls), "min_s": min(walls), "times_s": walls,
            "cpu_median_s": statistics.median(r["cpu"] for r in runs)}


def diagnose_processes(path: str, peers: list[str], rounds: int = ROUNDS) -> dict:
    """Interleaved process timings of ``ventctl diagnose FILE --json`` and of each peer on ``path``
    (after one warm-up each), the import floor, and one ventctl run with an empty compile cache
(``out["ventctl"]["cold_compile"]``)."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    byte_compile(ROOT)
    argvs = {"ventctl": [sys.executable, "-c", _CLI, "diagnose", path, "--json"],
             **{p: [sys.executable, "-m", "bench.diagnose_peers", p, path] for p in peers},
             "floor": [sys.executable, "-c", FLOOR_IMPORTS]}
    for argv in argvs.values():
        _process(argv, env)
    runs = {n: [] for n in argvs}
    for _ in range(rounds):
        for n, argv in argvs.items():
            runs[n].append(_process(argv, env))
    out = {n: {**_summary(r), "peak_mb": _peak_mb(argvs[n], env)} for n, r in runs.items()}
    with tempfile.TemporaryDirectory() as cache:
        from ventctl.casadi_store import COMPILE_CACHE_ENV

        cold = _process(argvs["ventctl"], {**env, COMPILE_CACHE_ENV: cache})
        out["ventctl"]["cold_compile"] = {"wall_s": cold["wall"], "cpu_s": cold["cpu"],
                                          "libraries": len(list(Path(cache).glob("*.so")))}
    return out


def diagnose_in_process(r, peers: list[str], repeats: int = REPEATS) -> dict:
    """Interleaved in-process timings (median, min) of ventctl's diagnose and each peer on ``r``."""
    fns = {"ventctl": lambda: diagnose("single_compartment", r),
           **{p: (lambda p=p: diagnose_peers.recommend(p, r)) for p in peers}}
    for fn in fns.values():
        fn()
    times = {n: [] for n in fns}
    for _ in range(repeats):
        for n, fn in fns.items():
            t0 = time.perf_counter()
            fn()
            times[n].append(time.perf_counter() - t0)
    return {n: {"median_s": statistics.median(t), "min_s": min(t), "times_s": t} for n, t in times.items()}


def suite_accuracy(peers: list[str], quick: bool) -> dict:
    """Right first recommendation and time per case on the reference suite, ventctl and each peer."""
    from ventctl.testing.suite import simulate_cases, suite_cases

    cases = [c for c in suite_cases() if not quick or c.name in QUICK_CASES]
    recs = simulate_cases(cases)
    rows = []
    for c in cases:
        replay = recs[c.name].replay
        row = {"case": c.name, "truth": c.chain}
        for n in ["ventctl", *peers]:
            t0 = time.perf_counter()
            try:
                if n == "ventctl":
                    ch = diagnose_chain("single_compartment", replay)
                    found, chain = ch[0].recommended, chain_effects(ch)
                else:
                    ans = diagnose_peers.recommend(n, replay)
                    found, chain = ans["recommended"], ans["chain"]
            except Exception as e:  # a failure is a wrong answer, with its reason
                found, chain = f"error: {e}", None
            row[n] = {"recommended": found, "right": c.first_right(found), "chain": chain,
                      "chain_right": c.chain_right(chain),
                      "s": time.perf_counter() - t0}
        rows.append(row)
    out = {}
    for n in ["ventctl", *peers]:
        out[n] = {"right_pct": 100.0 * sum(r[n]["right"] for r in rows) / len(rows),
                  "chain_pct": 100.0 * sum(r[n]["chain_right"] for r in rows) / len(rows),
                  "median_s": statistics.median(r[n]["s"] for r in rows), "total_s": sum(r[n]["s"] for r in rows)}
    out["rows"] = rows
    out["cases"] = len(rows)
    return out


def _share_ratio(v: float, b: float) -> float:
    """ventctl's share over the peer's (> 1: ventctl ahead; a peer with none right: inf, or 1 when neither)."""
    if b > 0:
        return v / b
    return float("inf") if v > 0 else 1.0


def process_results(quick: bool) -> dict | None:
    """:func:`diagnose_processes` on the bench recording (None for a quick run). :func:`run` times the
    processes before any work of its own: after its grid searches every process of this machine ran
    about 8 % slower (ventctl 0.897 -> 0.969 s, the floor 0.584 -> 0.629 s, both peers alike)."""
    if quick:
        return None
    from ventctl.io import write_replay

    peers = [p for p in diagnose_peers.PEERS if diagnose_peers.missing(p) is None]
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "diagnose_20s_100Hz.csv")
        write_replay(recording(), path)
        return diagnose_processes(path, peers)


def diagnosis_results(quick: bool, proc: dict | None = None) -> list[Result]:
    """The diagnosis figures beside each peer (see the module docstring); ``proc``: the process timings
    (:func:`process_results`, measured here when not given)."""
    r = recording()
    peers = [p for p in diagnose_peers.PEERS if diagnose_peers.missing(p) is None]
    notes = {p: diagnose_peers.missing(p) for p in diagnose_peers.PEERS if p not in peers}
    load0 = os.getloadavg()
    out = []
    proc = process_results(quick) if proc is None else proc
    inproc = diagnose_in_process(r, peers, repeats=1 if quick else REPEATS)
    mem = {} if quick else {"ventctl": peak_memory_mb(lambda: diagnose("single_compartment", r)),
                            **{p: peak_memory_mb(lambda p=p: diagnose_peers.recommend(p, r)) for p in peers}}
    suite = suite_accuracy(peers, quick)
    load = [load0, os.getloadavg()]
    for p in diagnose_peers.PEERS:
        skip = {"skipped": notes[p]} if p in notes else {}
        if proc is not None:
            v, b = proc["ventctl"], proc.get(p)
            out.append(Result(
                f"diagnose 20 s @ 100 Hz as a process vs {p} (median of {ROUNDS}, interleaved)", v["median_s"], "s",
                target=f"<= {DIAGNOSE_PROCESS_TARGET_S:g} s and faster than the peer",
                met=bool(v["median_s"] <= DIAGNOSE_PROCESS_TARGET_S and (b is None or v["median_s"] < b["median_s"])),
                baseline=None if b is None else b["median_s"], baseline_name=f"{p} process (same library, same gate)",
                ratio=None if b is None else b["median_s"] / v["median_s"], peak_mem_mb=v["peak_mb"],
                extra={"ventctl": v, "peer": b, "floor": proc["floor"], "floor_imports": FLOOR_IMPORTS,
                       "above_floor_s": v["median_s"] - proc["floor"]["median_s"], "load_average": load, **skip}))
        v, b = inproc["ventctl"], inproc.get(p)
        out.append(Result(
            f"diagnose 20 s @ 100 Hz in process vs {p}", v["median_s"], "s", target="faster than the peer",
            met=None if quick or b is None else bool(v["median_s"] < b["median_s"]),
            baseline=None if b is None else b["median_s"], baseline_name=f"{p} in process",
            ratio=None if b is None else b["median_s"] / v["median_s"], peak_mem_mb=mem.get("ventctl"),
            extra={"ventctl": v, "peer": b, "peer_peak_mem_mb": mem.get(p), "load_average": load, **skip}))
        v, b = suite["ventctl"], suite.get(p)
        out.append(Result(
            f"diagnose --chain: ends on exactly the true effects on the reference suite ({suite['cases']} cases) "
            f"vs {p}", v["chain_pct"], "% of cases", target="ahead of the peer",
            met=None if quick or b is None else bool(v["chain_pct"] > b["chain_pct"]),
            baseline=None if b is None else b["chain_pct"], baseline_name=f"{p}: selected effects (same gate)",
            ratio=None if b is None else _share_ratio(v["chain_pct"], b["chain_pct"]),
            extra={"ventctl_median_s_per_case": v["median_s"], "load_average": load, **skip}))
        out.append(Result(
            f"diagnose: right first recommendation on the reference suite ({suite['cases']} cases) vs {p}",
            v["right_pct"], "% of cases", target="ahead of the peer",
            met=None if quick or b is None else bool(v["right_pct"] > b["right_pct"]),
            baseline=None if b is None else b["right_pct"], baseline_name=f"{p}: right first recommendation",
            ratio=None if b is None else _share_ratio(v["right_pct"], b["right_pct"]),
            extra={"ventctl_median_s_per_case": v["median_s"], "peer_median_s_per_case": None if b is None else b["median_s"],
                   "load_average": load, **skip,
                   **({"rows": suite["rows"]} if p == next(iter(diagnose_peers.PEERS)) else {})}))
    return out


def run(quick: bool = False) -> list[Result]:
    proc = process_results(quick)
    r = recording()
    reps = 3 if quick else 7
    t_lin = timed(lambda: fit("single_compartment+rohrer_resistance", r), repeats=reps)
    t_sc = timed(lambda: fit("single_compartment", r), repeats=reps)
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
        Result("single-compartment fit vs 20x20 grid search", t_sc * 1e3, "ms", target=">= 100x, MAE <= grid",
               baseline=t_grid * 1e3, baseline_name="20 x 20 (R, C) grid, open-loop simulation",
               ratio=t_grid / t_sc, met=None if quick else bool((t_grid / t_sc >= 100) and sc_mae <= g_mae),
               extra={"fit_open_loop_mae": sc_mae, "grid_best_mae": g_mae, "fit_R": sc.params["R"],
                      "fit_C": sc.params["C"], "grid_R": g_R, "grid_C": g_C,
                      "thesis_criterion_fit_mae": thesis_mae(sc.model, r), "thesis_criterion_grid_best_mae": th_mae,
                      "thesis_criterion_grid_R": th_R, "thesis_criterion_grid_C": th_C}),
    ] + diagnosis_results(quick, proc)


def main() -> int:
    """Print the diagnosis figures (processes, in process, the suite) without writing results.json."""
    for res in diagnosis_results(quick="--quick" in sys.argv[1:]):
        print(f"{res.name}: {res.value:.4g} {res.unit}; peer {res.baseline}; ratio {res.ratio}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
