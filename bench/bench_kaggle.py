"""The Kaggle format at scale on dask.distributed (issue 16): a SYNTHETIC Kaggle-shaped file of
:data:`KAGGLE_BREATHS` breaths (the real one is not available here), indexed by the client (a
streaming scan), then fitted (``--analysis fit``, the single compartment per 100-breath part of one
(R, C) setting) on 2 fresh workers: an evenly spread sample of the parts (the whole file takes ~15
CPU-minutes here; its time is extrapolated from the sample's breaths/s) and the largest item
``ventctl batch diagnose`` accepts (:data:`ventctl.limits.KAGGLE_ITEM_BREATHS`, 2,000 breaths). Peak
memory per worker is the worker process's peak resident set (``getrusage``), which includes Python,
numpy, CasADi and Dask themselves.
"""

from __future__ import annotations

import os
import tempfile
import time
from pathlib import Path

from bench.bench_batch import _job, _peak_rss_mb
from bench.common import Result, peak_memory_mb
from ventctl.batch import connect, diagnosis_tasks
from ventctl.batch.items import kaggle_index
from ventctl.limits import KAGGLE_ITEM_BREATHS
from ventctl.synth_kaggle import write_kaggle_synthetic

#: breaths of the synthetic Kaggle file (the real training file has 75,450)
KAGGLE_BREATHS = 75_000
#: Kaggle parts fitted in the sample (evenly spread over the file)
KAGGLE_SAMPLE_PARTS = 40
#: memory target per worker, MB
TARGET_MEM_MB = 1000.0


def _kaggle(quick: bool, tmp: Path) -> list[Result]:
    n_breaths = 300 if quick else KAGGLE_BREATHS
    path = tmp / "synthetic_kaggle.csv"
    t0 = time.perf_counter()
    write_kaggle_synthetic(path, n_breaths, seed=16)
    gen_s = time.perf_counter() - t0
    size_mb = path.stat().st_size / 1e6
    t0 = time.perf_counter()
    kaggle_index(str(path))
    index_s = time.perf_counter() - t0  # timed without tracemalloc, which slows the line loop ~30x
    index_mem = peak_memory_mb(lambda: kaggle_index(str(path)))
    parts = diagnosis_tasks([path], analysis="fit")
    step = max(1, len(parts) // (4 if quick else KAGGLE_SAMPLE_PARTS))
    sample = parts[::step]
    whole = max(diagnosis_tasks([path], analysis="fit", kaggle_breaths=KAGGLE_ITEM_BREATHS.hi),
                key=lambda t: len(t.args[3]))
    load = [os.getloadavg()[0]]
    with connect(workers=2) as two:
        base_rss = max(two.run(_peak_rss_mb).values())
        wall, recs = _job(sample, two, tmp, "fit")
        sample_breaths = sum(r["result"]["recording"]["breaths"] for r in recs)
        wall_whole, recs_whole = _job([whole], two, tmp, "fit")
        peak = two.run(_peak_rss_mb)
    load.append(os.getloadavg()[0])
    rate = sample_breaths / wall
    worst = max(peak.values())
    extra = {"file_breaths": n_breaths, "file_mb": size_mb, "generate_s": gen_s, "parts": len(parts),
             "sample_parts": len(sample), "sample_breaths": sample_breaths, "sample_wall_s": wall,
             "largest_item_breaths": recs_whole[0]["result"]["recording"]["breaths"],
             "largest_item_wall_s": wall_whole, "peak_rss_mb_per_worker": sorted(peak.values()),
             "worker_rss_mb_before_job": base_rss, "extrapolated_whole_file_s_2_workers": n_breaths / rate,
             "load_average_1min": load, "synthetic": True}
    return [
        Result(f"Kaggle-shaped synthetic file, {n_breaths} breaths: peak memory per worker", worst, "MB",
               target=f"< {TARGET_MEM_MB:g}", met=None if quick else bool(worst < TARGET_MEM_MB), peak_mem_mb=worst,
               extra=extra),
        Result(f"Kaggle-shaped synthetic file: fit throughput, 2 workers (sample of {len(sample)} parts)", rate,
               "breaths/s", extra=extra),
        Result(f"Kaggle-shaped synthetic file, {n_breaths} breaths: client index scan", index_s, "s",
               peak_mem_mb=index_mem, extra={"file_mb": size_mb}),
    ]


def run(quick: bool = False) -> list[Result]:
    with tempfile.TemporaryDirectory(prefix="ventctl-bench-kaggle-") as d:
        return _kaggle(quick, Path(d))
