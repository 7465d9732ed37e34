"""Closed-loop breaths of a design on its lung, one per PIP level, with rise, peak and settling marked.

    python scripts/step.py designs/quicklung_R20_C20_pid.yaml --out step.png
"""

import argparse

from ventctl.analysis import load_design, step_figure

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("spec", help="YAML design spec")
parser.add_argument("--out", default="step.png", help="PNG file to write")
args = parser.parse_args()

fig, closed = step_figure(load_design(args.spec))
fig.savefig(args.out, dpi=110, bbox_inches="tight")
for b in closed.per_breath:
    print(f"PIP {b['target_pip']:4.1f} cmH2O: rise {b['rise_time']} s, overshoot {b['overshoot']} %, "
          f"5 % settling {b['settling_5']} s, L1 {b['l1']} cmH2O s")
print(f"wrote {args.out}")
