"""Fit several lung models to one recording and overlay them on the measured pressure.

    python scripts/compare_models.py data/synthetic/synth_R50_C20.csv single_compartment \
        single_compartment+circuit_compliance+rohrer_resistance --out models.png
"""

import argparse

from ventctl.analysis import compare_models_figure
from ventctl.io import read_replay

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("replay", help="replay file (canonical CSV, Kaggle CSV, RespiraWorks .dat)")
parser.add_argument("models", nargs="+", help="model chains, e.g. single_compartment+rohrer_resistance")
parser.add_argument("--out", default="models.png", help="PNG file to write")
args = parser.parse_args()

fig, rows = compare_models_figure(read_replay(args.replay), args.models)
fig.savefig(args.out, dpi=110, bbox_inches="tight")
for r in rows:
    print(f"{r['model']}: fit MAE {r['fit_mae']:.3f}, open-loop MAE {r['open_loop_mae']:.3f} cmH2O")
print(f"wrote {args.out}")
