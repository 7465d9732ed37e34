"""Contenders timed side by side: interleaved rounds (one call of each per round, in a rotating order),
min and median over the rounds, the load average before and after, peak memory per contender."""

from __future__ import annotations

import os
import statistics
import time

from bench.common import peak_memory_mb


def compare(contenders: dict, rounds: int, warmup: int = 1, memory: bool = True) -> dict:
    """Time every ``contenders[name]()`` over ``rounds`` interleaved rounds after ``warmup`` calls each.

    Returns ``{"contenders": {name: {"min_s", "median_s", "times_s", "peak_mem_mb"}}, "rounds",
    "load_average": [before (1, 5, 15 min), after]}``. The order rotates every round so that no
    contender always runs first after another's allocations.
    """
    names = list(contenders)
    for name in names:
        for _ in range(warmup):
            contenders[name]()
    load0 = os.getloadavg()
    times = {n: [] for n in names}
    for r in range(rounds):
        for name in names[r % len(names):] + names[:r % len(names)]:
            t0 = time.perf_counter()
            contenders[name]()
            times[name].append(time.perf_counter() - t0)
    load1 = os.getloadavg()
    out = {}
    for name in names:
        ts = times[name]
        out[name] = {"min_s": min(ts), "median_s": statistics.median(ts), "times_s": ts,
                     "peak_mem_mb": peak_memory_mb(contenders[name]) if memory else None}
    return {"contenders": out, "rounds": rounds, "load_average": [list(load0), list(load1)]}


def first_call(setup: str, call: str, cache: bool, root) -> dict:
    """A compiled path's first call in a fresh process: ``setup`` (untimed statements), then ``call``
    timed twice. ``cache=False``: an empty numba cache directory (``NUMBA_CACHE_DIR``), so the first call
    compiles (what a first-ever run pays); ``cache=True``: the cache as left by earlier runs (what every
    later process pays). Returns ``{"numba_import_s", "first_call_s", "second_call_s"}`` (or
    ``{"error": ...}``)."""
    import subprocess
    import sys
    import tempfile

    code = (f"import time\nt0 = time.perf_counter()\nimport numba\nt1 = time.perf_counter()\n{setup}\n"
            f"t2 = time.perf_counter()\n{call}\nt3 = time.perf_counter()\n{call}\nt4 = time.perf_counter()\n"
            f"print(t1 - t0, t3 - t2, t4 - t3)")
    env = {**os.environ, "PYTHONPATH": str(root)}
    with tempfile.TemporaryDirectory() as empty:
        if not cache:
            env["NUMBA_CACHE_DIR"] = empty
        p = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, cwd=root,
                           env=env)
    if p.returncode != 0:
        return {"error": p.stderr.strip().splitlines()[-1:]}
    imp, first, second = (float(v) for v in p.stdout.split()[-3:])
    return {"numba_import_s": imp, "first_call_s": first, "second_call_s": second}
