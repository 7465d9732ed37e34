"""Bode plot of the linearised plant (tanh valve + lung) at three operating points.

    python scripts/bode.py --out fig.png [--R 20] [--C 20] [--model single_compartment+rohrer_resistance]

The valve's small-signal gain changes by orders of magnitude with the command, so the same lung gives
very different loop gains: each curve is the plant linearised (exact CasADi Jacobian) at one command
u0, during the pressure rise through --pressure.
"""

import argparse

import control
import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402

from ventctl.physics.lung import LungModel  # noqa: E402
from ventctl.physics.plant import Plant  # noqa: E402

parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
parser.add_argument("--R", type=float, default=20.0, help="airway resistance, cmH2O/(L/s)")
parser.add_argument("--C", type=float, default=20.0, help="compliance, mL/cmH2O")
parser.add_argument("--model", default="single_compartment", help="lung model chain")
parser.add_argument("--pressure", type=float, default=15.0, help="pressure of the rise, cmH2O")
parser.add_argument("--u0", type=float, nargs=3, default=[30.0, 43.3, 50.0], help="three commands, %%")
parser.add_argument("--out", default="bode.png", help="PNG file to write")
args = parser.parse_args()

lung = LungModel.from_chain(args.model)
lung = lung.with_params(**{k: v for k, v in (("R", args.R), ("C", args.C)) if k in lung.params})
plant = Plant(lung)
family = plant.linear_family(args.u0, pressure=args.pressure)

plt.figure(figsize=(7, 6))
control.bode_plot([f.sys for f in family], omega_limits=(0.1, 1000), dB=True,
                  label=[f"u0 = {f.op.u0:g} %: valve gain {f.op.valve_gain:.3g} L/s/%" for f in family],
                  title=f"u_in -> P, {lung.name} (R {args.R:g}, C {args.C:g}) at {args.pressure:g} cmH2O")
plt.savefig(args.out, dpi=110, bbox_inches="tight")
print(f"wrote {args.out}")
