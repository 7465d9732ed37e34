"""``ventctl evaluate`` end to end on the default design: load, identify, tune, simulate, metrics,
report (results.json, report.html, figures). Target (issue 7): well within 60 s on a fresh machine."""

from __future__ import annotations

import tempfile

from bench.common import Result, peak_memory_mb, timed
from ventctl.evaluation import evaluate
from ventctl.report.evaluation import write_outputs


def once(out_dir: str) -> None:
    write_outputs(evaluate(), out_dir)


def run(quick: bool = False) -> list[Result]:
    with tempfile.TemporaryDirectory() as d:
        t = timed(lambda: once(d), repeats=1 if quick else 5, warmup=0 if quick else 1)
        mem = None if quick else peak_memory_mb(lambda: once(d))
    return [Result("ventctl evaluate, default design, end to end", t, "s", target="< 60 s",
                   met=None if quick else t < 60.0, peak_mem_mb=mem)]
