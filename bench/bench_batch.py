"""Batch jobs on dask.distributed (issue 16): throughput, scaling, Dask's overhead, worker memory.

Workload 1, recordings: ``ventctl batch diagnose`` (the full missing-effect diagnosis) of real
RespiraWorks recordings (a subset, :data:`N_RECORDINGS`; the bundled synthetic set when the real data
are absent), timed as a single-process loop over the same tasks (the peer: what one would write
without Dask), on a 1-worker and on a 2-worker embedded ``LocalCluster``, interleaved, each
:data:`REPEATS` times in the same run; wall time of the whole job (submission to last record
written). Scaling = 1-worker time / 2-worker time. Dask's overhead per task = (1-worker time - loop
time) / tasks, and the round trip of a no-op task through :func:`ventctl.batch.run`.

The Kaggle format at scale is :mod:`bench.bench_kaggle` (``python -m bench --only batch`` runs this
module alone).
"""

from __future__ import annotations

import os
import statistics
import tempfile
import time
from pathlib import Path

from bench.common import Result
from ventctl.batch import connect, diagnosis_tasks, read_records, run_task
from ventctl.batch import run as run_batch
from ventctl.batch.items import Task
from ventctl.datapaths import BUNDLED_DATA, respiraworks_dir

#: timed repetitions of each configuration (interleaved)
REPEATS = 3
#: real recordings diagnosed per repetition (a subset of the 32: the run must stay within minutes)
N_RECORDINGS = 6
#: no-op tasks timed for the per-task round trip
NOOP_TASKS = 200
#: 2-worker scaling target
TARGET_SCALING = 1.6


def _noop() -> dict:
    return {}


def _peak_rss_mb() -> float:
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _files(quick: bool) -> tuple[list[Path], str]:
    rw = respiraworks_dir()
    if rw is not None and not quick:
        return sorted(rw.rglob("*.dat"))[:N_RECORDINGS], "RespiraWorks"
    return sorted((BUNDLED_DATA / "synthetic").glob("*.csv"))[: 2 if quick else N_RECORDINGS], "bundled synthetic"


def _job(tasks, client, tmp: Path, kind: str) -> tuple[float, list[dict]]:
    out = tmp / f"r{time.time_ns()}.jsonl"
    t0 = time.perf_counter()
    run_batch(tasks, out, client, kind=kind)
    wall = time.perf_counter() - t0
    recs = read_records(out)
    out.unlink()
    assert len(recs) == sum(len(t.keys) for t in tasks) and all(r["status"] == "ok" for r in recs), \
        [r["error"] for r in recs if r["error"]]
    return wall, recs


def _loop(tasks, kind: str) -> float:
    t0 = time.perf_counter()
    recs = [rec for t in tasks for rec in run_task(t, kind)]
    assert all(r["status"] == "ok" for r in recs)
    return time.perf_counter() - t0


def _recordings(quick: bool, tmp: Path) -> list[Result]:
    files, what = _files(quick)
    kind = "fit" if quick else "diagnose"
    tasks = diagnosis_tasks(files, analysis=kind)
    reps = 1 if quick else REPEATS
    walls = {"loop": [], "1 worker": [], "2 workers": []}
    load = [os.getloadavg()[0]]
    with connect(workers=1) as one, connect(workers=2) as two:
        # warm-up: imports and CasADi functions in every process
        _loop(tasks[:1], kind)
        _, recs = _job(tasks[:2], one, tmp, kind)
        _job(tasks[:2], two, tmp, kind)
        breaths = None
        for _ in range(reps):
            walls["loop"].append(_loop(tasks, kind))
            w, recs = _job(tasks, one, tmp, kind)
            walls["1 worker"].append(w)
            w, recs = _job(tasks, two, tmp, kind)
            walls["2 workers"].append(w)
            breaths = sum(r["result"]["recording"]["breaths"] for r in recs)
            load.append(os.getloadavg()[0])
        t0 = time.perf_counter()
        noop = [Task((f"noop{i}",), _noop, ()) for i in range(20 if quick else NOOP_TASKS)]
        run_batch(noop, tmp / "noop.jsonl", two, kind="noop")
        noop_s = (time.perf_counter() - t0) / len(noop)
    n = len(tasks)
    med = {k: statistics.median(v) for k, v in walls.items()}
    mins = {k: min(v) for k, v in walls.items()}
    common = {"recordings": n, "data": what, "analysis": kind, "breaths": breaths, "repeats": reps,
              "wall_s_median": med, "wall_s_min": mins, "load_average_1min": load}
    scaling = med["1 worker"] / med["2 workers"]
    out = []
    for k in ("1 worker", "2 workers"):
        rate, base = n / med[k], n / med["loop"]
        out.append(Result(f"batch {kind} of {n} {what} recordings, {k}", rate, "recordings/s",
                          baseline=base, baseline_name="single-process loop over the same tasks",
                          ratio=rate / base, extra=dict(common, breaths_per_s=breaths / med[k],
                                                        breaths_per_s_loop=breaths / med["loop"])))
    out.append(Result(f"batch {kind}: scaling 2 workers vs 1 ({n} recordings)", scaling, "x",
                      target=f">= {TARGET_SCALING}", met=None if quick else bool(scaling >= TARGET_SCALING),
                      extra=dict(common, efficiency_per_worker=scaling / 2)))
    out.append(Result("Dask overhead per task (1 worker vs the loop)", max(0.0, (med["1 worker"] - med["loop"]) / n) * 1e3,
                      "ms", extra=dict(common, noop_round_trip_ms=noop_s * 1e3,
                                       note="the first figure includes the worker's own speed differences "
                                            "(single-threaded BLAS); the no-op round trip is Dask alone")))
    return out


def run(quick: bool = False) -> list[Result]:
    with tempfile.TemporaryDirectory(prefix="ventctl-bench-batch-") as d:
        tmp = Path(d)
        return _recordings(quick, tmp)
