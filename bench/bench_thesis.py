"""The thesis's own criterion on real data (issue 12): every flow-carrying RespiraWorks recording, the
identified model fitted with ``criterion="thesis"`` against the thesis's method, a 20 x 20 (R, C) grid
of single compartments, both scored by the same free run (each breath simulated from its first
measured sample, :func:`ventctl.identify.fit.thesis_mae`).

Per recording: the single compartment fitted with the thesis criterion, the chain ``ventctl diagnose``
recommends (default criterion) refitted with the thesis criterion, the grid's best, and the thesis's
Table 3 at the recording's labelled (R, C) where the thesis has that setting. Target: the fit no worse
than the grid's best on every recording (``ratio`` = grid MAE / fit MAE, > 1: ventctl better).

Quick mode: the two bundled measured-flow recordings, a 5 x 5 sub-grid, the single compartment only.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np

from bench.bench_identify import GRID_C, GRID_R
from bench.common import Result
from ventctl.datapaths import BUNDLED_REAL, respiraworks_dir
from ventctl.identify.diagnose import diagnose, fit_nested
from ventctl.identify.fit import fit, thesis_mae
from ventctl.io import read_replays
from ventctl.io.describe import flow_derived
from ventctl.physics.lung import SingleCompartment

#: Nadeem 2021, Table 3: average open-loop MAE (cmH2O) per lung setting (R cmH2O/(L/s), C mL/cmH2O)
#: of the thesis's single compartment and of its learned simulator ("StitchedSim")
THESIS_TABLE3 = {(5, 10): (10.97, 0.42), (5, 20): (5.99, 0.27), (5, 50): (2.81, 0.85),
                 (20, 10): (10.38, 0.59), (20, 20): (9.41, 0.78), (20, 50): (4.68, 4.31),
                 (50, 10): (6.21, 0.61), (50, 20): (10.35, 6.00), (50, 50): (8.09, 2.96)}


def recordings(quick: bool = False) -> list:
    """The RespiraWorks recordings whose flow is measured (not derived): the 16 of ``../shared/data``
    (``$VENTCTL_DATA``), or in quick mode the bundled ones."""
    root = BUNDLED_REAL if quick else respiraworks_dir(required=True)
    folders = sorted(p for p in Path(root).iterdir() if p.is_dir())
    return [r for f in folders for r in read_replays(f) if not flow_derived(r)]


def grid_best(replay, grid_r=GRID_R, grid_c=GRID_C) -> tuple[float, float, float]:
    """``(MAE, R, C)`` of the best single compartment of the (R, C) grid by the thesis's free run."""
    return min((thesis_mae(SingleCompartment(R=R, C=C, P0=replay.peep()), replay), float(R), float(C))
               for R in grid_r for C in grid_c)


def label(replay) -> str:
    folder = Path(replay.path).parent.name
    return f"{folder[:10]} test {replay.meta.extra.get('covent_test', '?')}"


def one(replay, quick: bool) -> dict:
    """Every figure of one recording (MAE cmH2O, times s)."""
    grid_r, grid_c = (GRID_R[::4], GRID_C[::4]) if quick else (GRID_R, GRID_C)
    t0 = time.perf_counter()
    g_mae, g_R, g_C = grid_best(replay, grid_r, grid_c)
    t_grid = time.perf_counter() - t0
    t0 = time.perf_counter()
    sc = fit("single_compartment", replay, criterion="thesis")
    t_fit = time.perf_counter() - t0
    out = {"recording": label(replay), "label_R": replay.meta.R, "label_C": replay.meta.C,
           "grid_best_mae": g_mae, "grid_R": g_R, "grid_C": g_C, "grid_size": len(grid_r) * len(grid_c),
           "grid_s": t_grid, "fit_mae": sc.mae_thesis, "fit_R": sc.params["R"], "fit_C": sc.params["C"],
           "fit_s": t_fit, "fit_over_grid": sc.mae_thesis / g_mae,
           "offsets_fit_mae_thesis": fit("single_compartment", replay).mae_thesis}
    thesis = THESIS_TABLE3.get((replay.meta.R, replay.meta.C))
    if thesis is not None:
        out["thesis_single_mae"], out["thesis_stitched_mae"] = thesis
    if not quick:
        rec = diagnose("single_compartment", replay).recommended
        chain = "single_compartment" if rec == "none" else f"single_compartment+{rec}"
        ch = sc if rec == "none" else fit_nested("single_compartment", rec, replay, sc, criterion="thesis")
        out.update(chain=chain, chain_mae=ch.mae_thesis, chain_over_grid=ch.mae_thesis / g_mae,
                   chain_params={k: float(v) for k, v in ch.params.items()})
    return out


def run(quick: bool = False) -> list[Result]:
    rows = [one(r, quick) for r in (recordings(quick)[:2] if quick else recordings())]
    results = [Result(f"thesis criterion, {d['recording']}: single compartment fit vs grid", d["fit_mae"], "cmH2O",
                      target="<= grid best", met=None if quick else bool(d["fit_mae"] <= d["grid_best_mae"]),
                      baseline=d["grid_best_mae"], baseline_name=f"{d['grid_size']}-point (R, C) grid",
                      ratio=d["grid_best_mae"] / d["fit_mae"], extra=d) for d in rows]
    worst = max(rows, key=lambda d: d["fit_over_grid"])
    extra = {"recordings": len(rows), "worst_recording": worst["recording"],
             "wins": sum(d["fit_mae"] <= d["grid_best_mae"] for d in rows),
             "median_fit_s": float(np.median([d["fit_s"] for d in rows])),
             "median_grid_s": float(np.median([d["grid_s"] for d in rows])),
             "load_average_1min": os.getloadavg()[0]}
    if not quick:
        worst_chain = max(rows, key=lambda d: d["chain_over_grid"])
        extra.update(worst_chain_over_grid=worst_chain["chain_over_grid"],
                     worst_chain_recording=worst_chain["recording"],
                     chain_wins=sum(d["chain_mae"] <= d["grid_best_mae"] for d in rows))
    met = None if quick else bool(worst["fit_over_grid"] <= 1.0)
    results.append(Result("thesis criterion: worst fit / grid-best MAE over the recordings", worst["fit_over_grid"],
                          "1", target="<= 1 on every recording", met=met, extra=extra))
    return results


if __name__ == "__main__":
    import json

    for r in run():
        print(json.dumps(r.to_dict(), default=float))
