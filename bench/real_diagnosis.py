"""The per-test diagnosis table of ``docs/real-data.md``: ``ventctl diagnose`` on the 16 flow-carrying
RespiraWorks recordings (UFlow-Performance and RunForRecord2, 8 CoVent tests each) and, on the R50 tests,
the chain (:func:`ventctl.identify.diagnose.diagnose_chain`, default look-ahead).

``python -m bench.real_diagnosis [--data-dir DIR]`` prints the markdown table (real data from
``../shared/data``, ``$VENTCTL_DATA`` or ``--data-dir``); nothing is written.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

FOLDERS = ("2020-07-31-UFlow-Performance", "2020-06-21-RunForRecord2-AIR")
#: tests whose chain is reported (the R50 settings)
CHAIN_TESTS = (6, 7)


def _fmt_change(before: float, after: float) -> str:
    return f"{after:.3f} ({100 * (after / before - 1):+.0f} %)"


def rows(data_dir: Path):
    from ventctl.identify.diagnose import chain_effects, diagnose_chain
    from ventctl.io import read_replay

    for folder in FOLDERS:
        for test in range(1, 9):
            files = sorted((data_dir / "respiraworks" / folder).glob(f"*covent_pc_{test}.dat"))
            if not files:
                continue
            r = read_replay(files[0])
            chain = diagnose_chain("single_compartment", r, max_effects=3 if test in CHAIN_TESTS else 1)
            d = chain[0]
            b = d.baseline
            best = d.best
            label = f"{r.meta.R:g} / {r.meta.C:g}" if r.meta.R and r.meta.C else "–"
            after = _fmt_change(b.mae, best.mae) if d.recommended != "none" and best is not None else "–"
            effects = chain_effects(chain)
            final = chain[-1].baseline.mae if chain[-1].recommended == "none" else chain[-1].best.mae
            yield (folder[:10], test, label, f"{b.params['R']:.1f}, {b.params['C']:.1f}", f"{b.mae:.3f}",
                   f"{d.noise_floor:.3f}", d.recommended, ", ".join(d.ambiguous_with) or "–",
                   ", ".join(a.kind for a in d.artefacts) or "–",
                   after, " + ".join(effects) if test in CHAIN_TESTS else "–",
                   _fmt_change(b.mae, final) if test in CHAIN_TESTS else "–")


def main(argv=None) -> int:
    from ventctl.datapaths import find_data_dir

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data-dir", type=Path, default=None)
    a = ap.parse_args(argv)
    data = a.data_dir or find_data_dir()
    if data is None:
        print("no real data: pass --data-dir or set VENTCTL_DATA", file=sys.stderr)
        return 2
    print("| folder | test | R / C label | baseline R, C | baseline MAE | noise floor | recommended | ambiguous with "
          "| artefacts | MAE after (recommended) | chain | MAE after the chain |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for row in rows(Path(data)):
        print("| " + " | ".join(str(x) for x in row) + " |", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
