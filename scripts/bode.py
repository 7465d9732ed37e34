"""Bode plot of a design: the plant (valve + lung, every effect) linearised at each operating point of
the spec, and the loop with its controller, margins marked.

    python scripts/bode.py designs/quicklung_R20_C20_pid.yaml --out bode.png
"""

import argparse

from ventctl.analysis import bode_figure, format_margins_row, load_design, margins_table

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("spec", help="YAML design spec")
parser.add_argument("--out", default="bode.png", help="PNG file to write")
args = parser.parse_args()

design = load_design(args.spec)
bode_figure(design).savefig(args.out, dpi=110, bbox_inches="tight")
for row in margins_table(design):
    print(f"valve gain {row['valve_gain']:.4f} (L/s)/%; " + format_margins_row(row))
print(f"wrote {args.out}")
