"""Every benchmark module runs once on tiny sizes (a smoke test: benchmarks are not tests, and their
targets are judged only by a full ``python -m bench`` run)."""

import importlib
import math

import pytest

from bench.__main__ import modules


@pytest.mark.parametrize("name", modules(None))
def test_benchmark_runs_on_tiny_sizes(name):
    results = importlib.import_module(f"bench.{name}").run(quick=True)
    assert results
    for r in results:
        assert r.name and r.unit
        assert math.isfinite(r.value) and r.value >= 0
        assert r.met is None  # quick runs judge no target
        if r.baseline is not None:
            assert r.ratio is not None and r.ratio > 0
