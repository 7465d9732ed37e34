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
