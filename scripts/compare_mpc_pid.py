"""MPC vs PID on the 9 QuickLung settings, a fair comparison: table (CSV + JSON) and figures.

Usage: ``python scripts/compare_mpc_pid.py [--out DIR] [--breaths N] [--pid-tuning search|grid]``

Both controllers know the same lung model (the setting's nominal single compartment) and both run
behind the valve's inverse characteristic; the PID is tuned by ventctl's optimiser
(``ventctl.control.search.optimise``, Ms <= 2 at u_in 35 / 40 / 45 %); ``--pid-tuning grid`` gives the
old thesis grid (no feed-forward, tuned on the simulated plant) for reference. For the nominal plant
and for a mismatched plant (R x 1.3, C x 0.8 and a 6 L/min leak at 30 cmH2O that neither model has),
writes into DIR:

- ``mpc_vs_pid_<case>.png``: one panel per setting, the target and both pressure traces over the
  last three breaths (PIP 15, 25, 35 cmH2O), with the MPC's pressure limit (PIP + margin);
- ``mpc_vs_pid_<case>.csv`` / ``.json``: one row per setting (L1, overshoot, rise time, plateau
  error, ringing, effort, max pressure, limit excess, rate violations, fallbacks) plus the timing.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from ventctl.control.compare import compare_mpc_pid  # noqa: E402
from ventctl.sim.waveform import BreathTarget  # noqa: E402

CASES = {"nominal": None, "mismatched": {}}
SHOW_BREATHS = 3


def figure(comp, title: str, path: Path) -> None:
    n = BreathTarget().n_steps(comp.dt)
    fig, axes = plt.subplots(3, 3, figsize=(15, 10), sharex=True)
    for ax, s in zip(axes.ravel(), comp.settings):
        nt = s.mpc_result.pressure.shape[1]
        sl = slice(nt - SHOW_BREATHS * n, nt)
        t = np.arange(nt)[sl] * comp.dt
        tg = s.mpc_result.target[0, sl]
        insp = s.mpc_result.u_out[0, sl] < 0.5
        limit = np.where(insp, 0.0, np.nan)
        for b in range(SHOW_BREATHS):
            seg = slice(b * n, (b + 1) * n)
            limit[seg] += tg[seg].max() + 2.0
        ax.plot(t, tg, "k--", lw=1, label="target")
        gains = (f"kp={s.pid.kp:.3g} (L/s)/cmH2O ki={s.pid.ki:.3g} (L/s)/(cmH2O s), valve inverse"
                 if s.pid.valve is not None else f"kp={s.pid.kp:g} ki={s.pid.ki:g} bias={s.pid.bias:g}")
        ax.plot(t, s.pid_result.pressure[0, sl], color="tab:orange", lw=1.2, label=f"PID ({s.pid_tuning}) {gains}")
        ax.plot(t, s.mpc_result.pressure[0, sl], color="tab:blue", lw=1.4, label="MPC")
        ax.plot(t, limit, color="tab:red", lw=0.8, alpha=0.6, label="MPC pressure limit")
        r = s.row()
        ax.set_title(f"R={s.R:g} C={s.C:g}: L1 MPC {r['mpc_l1']:.2f} / PID {r['pid_l1']:.2f} cmH2O·s", fontsize=9)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=6, loc="center right")
    for ax in axes[-1]:
        ax.set_xlabel("time (s)")
    for ax in axes[:, 0]:
        ax.set_ylabel("airway pressure (cmH2O)")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--out", default="compare_mpc_pid_out", help="output directory")
    ap.add_argument("--breaths", type=int, default=6, help="breaths per setting (PIP cycles 15, 25, 35)")
    ap.add_argument("--pid-tuning", choices=("search", "grid"), default="search",
                    help="search: ventctl's optimiser behind the valve inverse (default); grid: the thesis grid")
    ap.add_argument("--solve-budget", type=float, default=None,
                    help="wall-clock budget of one MPC solve, s (default: none, deterministic results; with a budget "
                         "a late solve falls back to the PID, so the figures depend on the machine's load)")
    args = ap.parse_args(argv)
    mpc_kwargs = {"solve_budget": 1e9 if args.solve_budget is None else args.solve_budget}
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pips = [(15.0, 25.0, 35.0)[i % 3] for i in range(max(args.breaths, SHOW_BREATHS))]
    for case, mismatch in CASES.items():
        comp = compare_mpc_pid(pips=pips, mismatch=mismatch, pid_tuning=args.pid_tuning, mpc_kwargs=mpc_kwargs)
        rows = comp.table()
        with open(out / f"mpc_vs_pid_{case}.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(rows[0]))
            w.writeheader()
            w.writerows(rows)
        (out / f"mpc_vs_pid_{case}.json").write_text(json.dumps(
            {"case": case, "mismatch": comp.mismatch, "dt": comp.dt, "mpc_wins_l1": comp.mpc_wins,
             "timing_ms": comp.timing(), "rows": rows}, indent=2, default=float) + "\n")
        title = (f"MPC vs {args.pid_tuning}-tuned PID, {case} plant" + ("" if mismatch is None else
                 " (plant R x1.3, C x0.8, leak 1/300 L/s/cmH2O; both models nominal)"))
        figure(comp, title, out / f"mpc_vs_pid_{case}.png")
        print(f"\n{case}: MPC beats PID's L1 on {comp.mpc_wins}/9 settings")
        print(f"{'R':>4} {'C':>4} | {'L1 mpc':>7} {'pid':>6} | {'os% mpc':>7} {'pid':>5} | {'plat mpc':>8} {'pid':>5} | "
              f"{'pmax mpc':>8} {'pid':>5} | {'ring mpc':>8} {'pid':>4} | {'rise mpc':>8} {'pid':>6} | fb")
        for r in rows:
            print(f"{r['R']:4.0f} {r['C']:4.0f} | {r['mpc_l1']:7.3f} {r['pid_l1']:6.3f} | {r['mpc_overshoot_pct']:7.1f} "
                  f"{r['pid_overshoot_pct']:5.1f} | {r['mpc_plateau_error']:8.3f} {r['pid_plateau_error']:5.2f} | "
                  f"{r['mpc_max_pressure']:8.2f} {r['pid_max_pressure']:5.1f} | {r['mpc_ring_crossings']:8d} "
                  f"{r['pid_ring_crossings']:4d} | {r['mpc_rise_time']:8.3f} {r['pid_rise_time']:6.3f} | {r['mpc_fallbacks']}")
        tm = comp.timing()
        print("per-step ms: " + ", ".join(f"{k} {v:.3f}" for k, v in tm["step"].items() if k != "n")
              + f" (n={tm['step']['n']}); thread-CPU p99 {tm['step_cpu']['p99']:.3f}" if "step_cpu" in tm else "")
    print(f"\nwritten to {out}/")
    return 0


if __name__ == "__main__":
    sys.exit(main())
