"""Run every benchmark: ``python -m bench [--quick] [--only NAME]``.

Writes ``bench/results.json`` (with the machine it ran on) and prints a table. Each benchmark module
``bench/bench_*.py`` has ``run(quick: bool) -> list[Result]``; baselines run in the same process.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent


def machine() -> dict:
    import numpy

    import ventctl

    return {"python": sys.version.split()[0], "platform": platform.platform(), "processor": platform.processor(),
            "cpus": os.cpu_count(), "numpy": numpy.__version__, "ventctl": ventctl.__version__,
            "date": time.strftime("%Y-%m-%d %H:%M:%S %Z")}


def modules(only: str | None) -> list[str]:
    names = sorted(p.stem for p in HERE.glob("bench_*.py"))
    return [n for n in names if only is None or only in n]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    ap.add_argument("--quick", action="store_true", help="tiny sizes (a smoke run; targets not judged)")
    ap.add_argument("--only", help="run only benchmarks whose module name contains this")
    ap.add_argument("--out", default=str(HERE / "results.json"), help="results file")
    args = ap.parse_args(argv)
    results = []
    t0 = time.perf_counter()
    for name in modules(args.only):
        mod = importlib.import_module(f"bench.{name}")
        t = time.perf_counter()
        for r in mod.run(quick=args.quick):
            d = r.to_dict()
            d["module"] = name
            results.append(d)
        print(f"[{name}] {time.perf_counter() - t:.1f} s", file=sys.stderr)
    out = {"machine": machine(), "quick": args.quick, "total_s": time.perf_counter() - t0, "results": results}
    if args.only and Path(args.out).exists():
        # a partial run replaces its own modules' entries and keeps the others
        old = json.loads(Path(args.out).read_text())
        ran = {d["module"] for d in results}
        out["results"] = [d for d in old.get("results", []) if d.get("module") not in ran] + results
        out["partial_runs"] = old.get("partial_runs", []) + [{"only": args.only, "machine": out["machine"]}]
        out["total_s"] = old.get("total_s")
    if not args.quick:
        tmp = Path(args.out).with_suffix(".tmp")
        tmp.write_text(json.dumps(out, indent=2, default=float) + "\n")
        os.replace(tmp, args.out)
    print(f"{'benchmark':58s} {'value':>12s} {'unit':10s} {'target':>10s} {'met':>5s} {'ratio':>8s}")
    for d in results:
        ratio = "" if d["ratio"] is None else f"{d['ratio']:.1f}x"
        met = {True: "yes", False: "NO", None: "-"}[d["met"]]
        print(f"{d['name'][:58]:58s} {d['value']:12.4g} {d['unit'][:10]:10s} {d['target'][:10]:>10s} {met:>5s} {ratio:>8s}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
