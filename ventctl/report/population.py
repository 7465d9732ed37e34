"""The robustness-population section of the evaluation report (one function, called by the report
builder): worst case and distribution of the design's closed loop over the lung population of
:func:`ventctl.evaluation.population_section`."""

from __future__ import annotations

from ventctl.evaluation import (LEAK_L_PER_MIN, LEAK_REF_PRESSURE_CMH2O, POPULATION_C_RANGE, POPULATION_MISMATCH,
                                POPULATION_R_RANGE, Population)


def _num(v, fmt: str) -> str:
    return "-" if v is None else format(v, fmt)


def add_population_section(report, population: Population | None) -> None:
    """Append the population heading, a one-line description and its table to ``report``
    (:class:`ventctl.report.html.Report`); nothing when the evaluation has no population."""
    if population is None:
        return
    n = len(population.lungs)
    report.heading(f"Robustness over {n} lungs")
    report.text(f"The design's controller, unchanged, on the nominal lung, the design lung with resistance and "
                f"compliance mismatched by up to ±{POPULATION_MISMATCH * 100:.0f} %, and single compartments with "
                f"R {POPULATION_R_RANGE[0]:g}–{POPULATION_R_RANGE[1]:g} cmH2O/(L/s), C {POPULATION_C_RANGE[0]:g}–"
                f"{POPULATION_C_RANGE[1]:g} mL/cmH2O (log-uniform, seed {population.seed}); half of them with a "
                f"{LEAK_L_PER_MIN:g} L/min leak at {LEAK_REF_PRESSURE_CMH2O:g} cmH2O. Noise-free, the spec's target "
                f"breaths. Stable loops: {sum(m.stable for m in population.lungs)} of {n}.")
    header = ["metric", "unit", "median", "p90", "worst", "worst lung R cmH2O/(L/s)", "worst lung C mL/cmH2O",
              "worst lung leak L/min", "lungs without the metric"]
    rows = []
    for r in population.table():
        if r["metric"] == "stable":
            continue
        fmt = ".3f" if r["unit"] == "s" else ".1f" if r["unit"] == "%" else ".2f"
        leak = None if r["worst_leak"] is None else r["worst_leak"] * 60.0 * LEAK_REF_PRESSURE_CMH2O
        rows.append([r["description"], r["unit"], _num(r["median"], fmt), _num(r["p90"], fmt), _num(r["worst"], fmt),
                     _num(r["worst_R"], ".1f"), _num(r["worst_C"], ".1f"), _num(leak, ".1f"), r["missing"]])
    report.table(header, rows)
