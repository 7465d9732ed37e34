"""ventctl's identification on data it did not make (issue 12): the independent reference-simulator
suite (:mod:`ventctl.testing.suite`) side by side with ``synth.py`` data of the same settings, in one run.

For every case that an issue-12 target names (each effect at dt 5, 10 and 33 ms; the R5/C10 and R20/C20
nulls) the true model is fitted to the reference recording and to a ``synth.py`` recording of the same
lung, sample period, noise and length; the figures are the share of cases whose every parameter is
recovered within 10 %, the share whose true model reaches <= 1.1x the noise floor, and the median
MAE / floor ratio, for each source. A gap between the two columns is what ventctl's own data cannot show.
The full run also diagnoses every case of the suite (issue 13: right first recommendation, the truth in
``ambiguous_with`` counted separately, the ``--chain`` ending on exactly the true effects, "none" on the
nulls, time per case) and times the suite's simulation without the cache (target: well under a minute).
"""

from __future__ import annotations

import os
import statistics
import time

import numpy as np

from bench.common import Result
from ventctl.synth import SynthConfig, synthesize
from ventctl.testing.suite import (FLOOR_RATIO_TARGET, RECOVERY_TARGET_PCT, fit_true_model, measure, simulate_cases,
                                   suite_cases, target_cases)

#: synth.py breath period at its default rate (20 /min), s
SYNTH_BREATH_S = 3.0
#: cases of the quick (smoke) run
QUICK_CASES = ("null R20C20 dt33", "rohrer_resistance K2=15 R20C20 dt33")


def synth_twin(case):
    """A ``synth.py`` recording of the case's lung, sample period, sensor noise and record length."""
    L, s = case.lung, case.config.sensors
    params = {k: v for k, v in case.true_params().items() if k not in ("R", "C", "K1")}
    if "rohrer_resistance" in case.effects:
        params["K1"] = L.R
    cfg = SynthConfig(R=L.R, C=L.C, dt=case.dt, breaths=max(2, int(round(case.config.protocol.duration / SYNTH_BREATH_S))),
                      pressure_noise=s.pressure_noise, flow_noise=s.flow_noise, seed=case.config.seed,
                      effects=case.effects, effect_params=params)
    return synthesize(cfg)


def fit_figures(case, replay) -> dict:
    """Worst parameter error (%) and MAE / noise floor of the true model fitted to ``replay``."""
    f = fit_true_model(case, replay)
    worst = max((abs(v) for v in f["recovery"].values()), default=float("nan"))
    ratio = f["mae"] / f["floor"] if f["floor"] > 0 else float("nan")
    return {"recovery_pct": f["recovery"], "max_recovery_pct": worst, "ratio": ratio, "error": f["error"]}


def _share(xs, ok) -> float:
    return 100.0 * sum(1 for x in xs if ok(x)) / max(len(xs), 1)


def run(quick: bool = False) -> list[Result]:
    all_cases = suite_cases()
    names = set(QUICK_CASES) if quick else set(sum(target_cases().values(), []))
    cases = [c for c in all_cases if c.name in names]
    recs = simulate_cases(cases)
    rows = []
    for c in cases:
        ref_fig = fit_figures(c, recs[c.name].replay)
        syn_fig = fit_figures(c, synth_twin(c))
        rows.append({"case": c.name, "reference": ref_fig, "synth": syn_fig})
    out = []
    for what, key, ok in (("parameters within 10 %", "max_recovery_pct", lambda x: x <= RECOVERY_TARGET_PCT),
                          (f"true model <= {FLOOR_RATIO_TARGET:g}x noise floor", "ratio",
                           lambda x: x <= FLOOR_RATIO_TARGET)):
        # recovery is judged on the effect cases, the floor on every case (the nulls' true model is the base)
        sel = [r for r in rows if key == "ratio" or not r["case"].startswith("null")]
        for src, label in (("reference", "reference simulator"), ("synth", "synth.py, same settings")):
            v = _share([r[src][key] for r in sel], ok)
            out.append(Result(f"{label}: {what} ({len(sel)} cases)", v, "% of cases", target="100 %",
                              met=None if quick or src == "synth" else v >= 100.0,
                              extra={"rows": rows} if (key == "ratio" and src == "reference") else {}))
    for src, label in (("reference", "reference simulator"), ("synth", "synth.py, same settings")):
        ratios = [r[src]["ratio"] for r in rows if np.isfinite(r[src]["ratio"])]
        med = statistics.median(ratios) if ratios else float("nan")
        out.append(Result(f"{label}: median true-model MAE / noise floor", med, "x floor",
                          target=f"<= {FLOOR_RATIO_TARGET:g}",
                          met=None if quick or src == "synth" else med <= FLOOR_RATIO_TARGET))
    if not quick:
        t0, c0 = time.perf_counter(), time.process_time()
        simulate_cases(all_cases, cache=False)
        t_sim, cpu_sim = time.perf_counter() - t0, time.process_time() - c0
        # wall time on a shared machine is mostly other processes' load; CPU time is reported beside it
        out.append(Result(f"reference suite simulation ({len(all_cases)} replays, no cache)", t_sim, "s",
                          target="< 60 s", met=t_sim < 60.0,
                          extra={"cpu_s": cpu_sim, "load_average": os.getloadavg()}))
        out += diagnosis_results(all_cases)
    return out


def diagnosis_results(cases, chain: bool = True) -> list[Result]:
    """Issue 13's figures on ``cases``: right first recommendation (and, counted separately, the truth
    in ``ambiguous_with`` of a declared near-equivalent pair), the chain ending on exactly the true
    effects, "none" on the nulls, and the time per case (wall and CPU)."""
    ms, cpu = [], []
    for c, r in zip(cases, simulate_cases(cases).values()):
        c0 = time.process_time()
        ms.append(measure(c, r, run_diagnosis=True, run_chain=chain))
        cpu.append(time.process_time() - c0)
    n = len(ms)
    right = sum(1 for m in ms if m.diagnosis_right)
    amb = sum(1 for m in ms if m.extra.get("ambiguous_right"))
    nulls = [m for m in ms if m.kind == "null"]
    null_ok = sum(1 for m in nulls if m.diagnosis_right)
    rows = [dict(m.row(), **{k: m.extra.get(k) for k in ("ambiguous_with", "artefacts", "chain", "chain_right")})
            for m in ms]
    timing = {"median_wall_s": statistics.median(m.diagnose_s for m in ms), "median_cpu_s": statistics.median(cpu),
              "min_wall_s": min(m.diagnose_s for m in ms), "load_average": os.getloadavg()}
    out = [Result(f"diagnose: right first recommendation on the reference suite ({n} cases)", 100.0 * right / n,
                  "% of cases", target=">= 95 %", met=100.0 * right / n >= 95.0,
                  extra={"ambiguous_right": amb, "with_ambiguous_pct": 100.0 * (right + amb) / n, **timing,
                         "rows": rows}),
           Result(f"diagnose: 'none' on the nulls ({len(nulls)} cases)", 100.0 * null_ok / max(len(nulls), 1),
                  "% of nulls", target="100 %", met=null_ok == len(nulls))]
    if chain:
        ch = sum(1 for m in ms if m.extra.get("chain_right"))
        out.append(Result(f"diagnose --chain: ends on exactly the true effects ({n} cases)", 100.0 * ch / n,
                          "% of cases", target=">= 90 %", met=100.0 * ch / n >= 90.0, extra=timing))
    out.append(Result("diagnose: time per case (first diagnosis and chain)", timing["median_wall_s"], "s",
                      extra=timing))
    return out
