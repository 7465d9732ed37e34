"""Shared benchmark machinery: repeated timing after a warm-up, peak memory, result records."""

from __future__ import annotations

import statistics
import subprocess
import sys
import time
import tracemalloc
from dataclasses import asdict, dataclass, field
from pathlib import Path

#: repeats of every timed call (the median is reported)
REPEATS = 5


@dataclass
class Result:
    """One benchmark figure, with its target and (when there is one) the baseline it is compared with.

    ``value`` and ``baseline`` are in ``unit``; ``ratio`` is baseline/value for times (speed-up) and
    value/baseline for throughputs, so that > 1 always means ventctl is better.
    """

    name: str
    value: float
    unit: str
    target: str = ""
    met: bool | None = None
    baseline: float | None = None
    baseline_name: str = ""
    ratio: float | None = None
    peak_mem_mb: float | None = None
    extra: dict = field(default_factory=dict)

    def to_dict(self) -> dict:
        return asdict(self)


def byte_compile(tree: Path) -> None:
    """Compile ``tree``'s ventctl and bench packages to bytecode, as an installed package has it (pip
    compiles on install, and the peers' libraries have theirs): with ``PYTHONDONTWRITEBYTECODE`` set,
    as on this machine, every timed process would otherwise compile them from source (about 50 ms)."""
    subprocess.run([sys.executable, "-m", "compileall", "-q", *(d for d in ("ventctl", "bench") if (tree / d).is_dir())],
                   cwd=tree, check=True)


def timed(fn, repeats: int = REPEATS, warmup: int = 1) -> float:
    """Median wall time of ``fn()`` over ``repeats`` calls after ``warmup`` calls, s."""
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def peak_memory_mb(fn) -> float:
    """Peak memory allocated by Python and numpy during one call of ``fn()``, MB (tracemalloc)."""
    tracemalloc.start()
    try:
        fn()
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    return peak / 1e6
