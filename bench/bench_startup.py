"""CLI start-up (issue 17): ``ventctl --help`` and ``ventctl info FILE`` as processes, the way a user
runs them, beside the floor ``python -c "import click, rich"`` (what any click + rich CLI pays) and
the bare interpreter; ``info`` reads the file with numpy, so ``import click, rich, numpy`` is its floor.

Every contender is a fresh process, run interleaved (one of each per round) over several rounds;
min and median wall time are reported with the load average, peak resident memory from
``os.wait4``. Targets: ``--help`` <= 0.3 s, ``info`` <= 0.5 s; and bad input refused (exit 2) in < 2 s: ``tune --dt 5``,
``evaluate --out /proc/x``.

``python -m bench.bench_startup [TREE ...]`` prints the figures of this tree and of other source trees
(e.g. the previous commit's checkout), all interleaved in the same run.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

from bench.common import Result, byte_compile

ROOT = Path(__file__).resolve().parent.parent
#: rounds of the interleaved contenders (a fresh process each)
ROUNDS = 7
TARGETS_S = {"ventctl --help": 0.3, "ventctl info FILE": 0.5, "ventctl tune --dt 5 (refused, exit 2)": 2.0,
             "ventctl evaluate --out /proc/x (refused, exit 2)": 2.0}
_CLI = "from ventctl.cli import main; main()"


def contenders() -> dict[str, list[str]]:
    """Name -> argv of each timed process (a name with 'exit 2' is a refused bad input)."""
    replay = str(ROOT / "data" / "synthetic" / "synth_R20_C20.csv")
    return {
        "ventctl --help": [sys.executable, "-c", _CLI, "--help"],
        "ventctl info FILE": [sys.executable, "-c", _CLI, "info", replay],
        "python -c 'import click, rich' (floor)": [sys.executable, "-c", "import click, rich"],
        "python -c 'import click, rich, numpy' (info's floor)": [sys.executable, "-c", "import click, rich, numpy"],
        "python -c pass (interpreter)": [sys.executable, "-c", "pass"],
        "ventctl tune --dt 5 (refused, exit 2)": [sys.executable, "-c", _CLI, "tune", "--R", "20", "--C", "20", "--dt", "5"],
        "ventctl evaluate --out /proc/x (refused, exit 2)": [sys.executable, "-c", _CLI, "evaluate", "--out", "/proc/x"],
    }


def _once(argv: list[str], env: dict, cwd: Path, expect: int = 0) -> tuple[float, float]:
    """Wall time s and peak resident memory MB of one process (which must exit with ``expect``)."""
    t0 = time.perf_counter()
    p = subprocess.Popen(argv, env=env, cwd=cwd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    _, status, usage = os.wait4(p.pid, 0)
    wall = time.perf_counter() - t0
    p.returncode = os.waitstatus_to_exitcode(status)
    err = p.stderr.read().decode()
    p.stderr.close()
    if p.returncode != expect:
        raise RuntimeError(f"{' '.join(argv[3:]) or argv}: exit {p.returncode}: {err[-500:]}")
    return wall, usage.ru_maxrss / 1024.0


def measure(trees: tuple[Path, ...] = (ROOT,), rounds: int = ROUNDS) -> dict[str, dict]:
    """Interleaved timings of every contender (the ventctl ones once per source tree, named
    ``name [tree]`` when there are several): ``{name: {"times", "min", "median", "peak_mb"}}``."""
    cs = {}
    for tree in trees:
        byte_compile(tree)
        env = {**os.environ, "PYTHONPATH": str(tree)}
        for name, argv in contenders().items():
            # other trees (e.g. before this work): only the start-up figures, not the refusals
            if tree == trees[0] or (name.startswith("ventctl") and "exit 2" not in name):
                cs[f"{name} [{tree}]" if len(trees) > 1 and name.startswith("ventctl") else name] = (argv, env, tree)
    def once(name, argv, env, cwd):
        return _once(argv, env, cwd, expect=2 if "exit 2" in name else 0)

    for name, (argv, env, cwd) in cs.items():  # warm the file-system cache once
        once(name, argv, env, cwd)
    times: dict[str, list[float]] = {n: [] for n in cs}
    peaks: dict[str, float] = {n: 0.0 for n in cs}
    for _ in range(rounds):
        for name, (argv, env, cwd) in cs.items():
            wall, peak = once(name, argv, env, cwd)
            times[name].append(wall)
            peaks[name] = max(peaks[name], peak)
    return {n: {"times": t, "min": min(t), "median": statistics.median(t), "peak_mb": peaks[n]}
            for n, t in times.items()}


def run(quick: bool = False) -> list[Result]:
    load = os.getloadavg()
    m = measure(rounds=2 if quick else ROUNDS)
    load_after = os.getloadavg()
    out = []
    for name, target in TARGETS_S.items():
        floor_name = next(n for n in m if ("(info's floor)" if "info" in name else "(floor)") in n)
        floor = m[floor_name]
        r = m[name]
        out.append(Result(
            name=f"start-up: {name} (process, median of {len(r['times'])})", value=r["median"], unit="s",
            target=f"<= {target:g} s", met=None if quick else r["median"] <= target,
            baseline=floor["median"], baseline_name=floor_name, ratio=floor["median"] / r["median"],
            peak_mem_mb=r["peak_mb"],
            extra={"min_s": r["min"], "times_s": r["times"], "floor_min_s": floor["min"],
                   "above_floor_s": r["median"] - floor["median"], "load_average": [load, load_after],
                   "others": {n: {"min_s": v["min"], "median_s": v["median"], "peak_mb": v["peak_mb"]}
                              for n, v in m.items() if n not in TARGETS_S}}))
    return out


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    trees = (ROOT, *(Path(a).resolve() for a in argv))
    print(f"load average {' '.join(f'{x:.2f}' for x in os.getloadavg())}; {ROUNDS} interleaved rounds")
    for name, r in measure(trees).items():
        print(f"{name:60s} min {r['min']:.3f} s  median {r['median']:.3f} s  peak {r['peak_mb']:.0f} MB")
    print(f"load average after {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
