"""Honest figures and tables of the evaluation and diagnosis reports (issue 15): one noise floor, one
labelled loop per operating point with its PM and GM, the settling mark the title promises, units and
the model named in the open-loop table, one prediction row, real and SYNTHETIC data kept apart."""

import re

import matplotlib
import numpy as np
import pytest

matplotlib.use("Agg")

from ventctl.datapaths import BUNDLED_DATA, provenance  # noqa: E402
from ventctl.design import build_design  # noqa: E402
from ventctl.evaluation import evaluate  # noqa: E402
from ventctl.identify.diagnose import diagnose  # noqa: E402
from ventctl.io import read_replay  # noqa: E402
from ventctl.report import diagnosis as diag_report  # noqa: E402
from ventctl.report.evaluation import (build_report, comparison_table, fig_bode, fig_closed_loop,  # noqa: E402
                                       open_loop_groups, open_loop_table)
from ventctl.spec import load_spec  # noqa: E402
from ventctl.synth import BUNDLED_EFFECTS, SynthConfig, synthesize  # noqa: E402

REAL = BUNDLED_DATA / "respiraworks" / "2020-06-21-RunForRecord2-AIR" / "covent_pc_4.dat"

#: a given lung with the Rohrer resistor: the operating points differ (R_eff grows with the flow)
ROHRER_SPEC = """\
name: rohrer
dt: 0.03
lung: {model: single_compartment, add: [rohrer_resistance], params: {C: 20, K1: 12, K2: 4, P0: 5}}
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 35], breaths: 1}
controller: {type: pid, gains: {kp: 0.466, ki: 5.03}, feedforward: true}
data: [bundled/respiraworks/2020-06-21-RunForRecord2-AIR/covent_pc_4.dat, bundled/synthetic/synth_R20_C20.csv]
requirements: {max_overshoot_pct: 50}
"""


@pytest.fixture(scope="module")
def rohrer_eval(tmp_path_factory):
    p = tmp_path_factory.mktemp("spec") / "rohrer.yaml"
    p.write_text(ROHRER_SPEC)
    return evaluate(p)


def _texts(fig) -> list[str]:
    out = [t.get_text() for t in fig.texts]
    for ax in fig.axes:
        out += [t.get_text() for t in ax.texts] + [ax.get_title()]
        leg = ax.get_legend()
        if leg is not None:
            out += [t.get_text() for t in leg.get_texts()]
    return out


def test_bode_labels_one_loop_per_operating_point_with_its_pm_and_gm(rohrer_eval):
    design = rohrer_eval.design
    fig = fig_bode(design)
    labels = [t for t in _texts(fig) if t.startswith("u_in ")]
    ops = [op for op in design.operating_points if op.plant is not None]
    assert len(labels) == len(ops) == len(set(labels)) == 3
    for op, lab in zip(ops, labels):
        m = op.margins
        assert f"u_in {op.u_in:g} %" in lab and f"PM {m.phase_margin_deg:.0f} deg" in lab and "GM " in lab
    # the loops differ: R_eff grows along the operating points, so do the crossovers
    assert len({round(op.margins.crossover_rad_s, 3) for op in ops}) == 3


def test_closed_loop_figure_marks_the_5_percent_settling_or_says_there_is_none(rohrer_eval):
    design, closed = rohrer_eval.design, rohrer_eval.closed_loop
    fig = fig_closed_loop(design, closed)
    ax = fig.axes[0]
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    shown = {}
    for b in closed.per_breath:
        shown.setdefault(b["target_pip"], b)
    vlines = [ln for ln in ax.get_lines() if ln.get_linestyle() == "-." and np.ptp(ln.get_xdata()) == 0]
    settled = [b["settling_5"] for b in shown.values() if b["settling_5"] is not None]
    assert sorted(float(ln.get_xdata()[0]) for ln in vlines) == pytest.approx(sorted(settled))
    for (pip, b), text in zip(shown.items(), legend):
        assert text.startswith(f"PIP {pip:g}")
        assert ("settled (5 %) at" in text) == (b["settling_5"] is not None)
        assert ("not settled" in text) == (b["settling_5"] is None)


def test_open_loop_tables_name_the_model_show_its_c_units_and_keep_real_and_synthetic_apart(rohrer_eval):
    groups = open_loop_groups(rohrer_eval)
    titles = [g[0] for g in groups]
    assert titles[0] == "Real recordings" and titles[1].startswith("SYNTHETIC")
    assert [label for label, _, _ in groups[0][2]] == ["respiraworks/2020-06-21-RunForRecord2-AIR/covent_pc_4.dat"]
    assert "Apache" in groups[0][1] and "recovers the planted effects" in groups[1][1]
    header, rows = open_loop_table(groups[1][2])
    model = "single_compartment+rohrer_resistance"
    assert f"open-loop MAE cmH2O ({model})" in header and f"C mL/cmH2O ({model})" in header
    assert not any("single-compartment fit" in h and "MAE" in h and model not in h and "fit MAE" not in h
                   for h in header)
    row = dict(zip(header, rows[0]))
    r = rohrer_eval.open_loop[1]
    assert row[f"C mL/cmH2O ({model})"] == r.C_model and row[f"open-loop MAE cmH2O ({model})"] == r.mae
    for h in header[1:]:
        if h != "mode":
            assert re.search(r"cmH2O|mL/cmH2O", h), h


def test_predicted_vs_measured_shows_the_one_prediction_once(rohrer_eval):
    comp = rohrer_eval.comparison
    assert len(comp) == 2
    header, rows = comparison_table(comp, rohrer_eval.replays)
    assert [r[0] for r in rows] == ["measured", "measured", "predicted"]
    assert all(h in ("", "replay") or re.search(r" (s|%|crossings|cmH2O s|cmH2O)$", h) for h in header), header


def test_report_says_the_lung_was_identified_from_a_real_recording_with_source_and_licence():
    replay = read_replay(REAL)
    assert provenance(replay).startswith("real recording") and "Apache" in provenance(replay)
    synth = read_replay(BUNDLED_DATA / "synthetic" / "synth_R20_C20.csv")
    assert provenance(synth).startswith("SYNTHETIC") and all(e in provenance(synth) for e in BUNDLED_EFFECTS)


def test_every_report_table_has_units(rohrer_eval):
    html = build_report(rohrer_eval).render()
    for table in re.findall(r"<table.*?</table>", html, flags=re.S):
        head = re.findall(r"<th[^>]*>(.*?)</th>", table)
        assert "unit" in head or any(re.search(r"cmH2O|mL|L/s| s\b|%|deg|dB", h) for h in head), head
    assert "Nadeem" in html and "Princeton University" in html and "2021" in html


def test_diagnosis_figures_show_the_noise_floor_of_the_diagnosis(tmp_path, monkeypatch):
    """One noise floor: every figure shows the diagnosis's value (the minimum over the fitted models'
    residuals), the same number `ventctl diagnose` prints, not each model's own residual estimate."""
    replay = synthesize(SynthConfig(R=50, C=20, breaths=8, seed=5, effects=BUNDLED_EFFECTS, effect_params={"Ct": 1.0}))
    d = diagnose("single_compartment", replay)
    figs, save = [], diag_report._save
    monkeypatch.setattr(diag_report, "_save", lambda fig, path: (figs.append(fig), save(fig, path))[1])
    diag_report.write_report(tmp_path, replay, d)
    floors = {float(x) for f in figs for t in _texts(f) for x in re.findall(r"noise floor[^0-9]*([0-9.]+) cmH2O", t)}
    assert floors == {round(d.noise_floor, 3)}
    from ventctl.identify.residuals import residual_views
    own = residual_views(replay, d.baseline).noise_floor
    assert round(own, 3) != round(d.noise_floor, 3), "the test needs a baseline whose own floor differs"


def test_the_overshoot_of_the_verdict_is_the_worst_breath_of_the_closed_loop_table(rohrer_eval):
    """One overshoot (ventctl.metrics): the table's per-PIP mean and the verdict's worst breath differ
    only by the aggregation, and the table shows both (`step` 31.90 % vs `evaluate` 32.21 % was the mean
    of two breaths against the worse one)."""
    html = build_report(rohrer_eval).render()
    assert "overshoot % (mean)" in html and "overshoot % (worst breath)" in html
    req = next(r for r in rohrer_eval.requirements if r.name == "max_overshoot_pct")
    per = [b["overshoot"] for b in rohrer_eval.closed_loop.per_breath]
    assert req.value == pytest.approx(max(per))
    by_pip = {}
    for b in rohrer_eval.closed_loop.per_breath:
        by_pip.setdefault(b["target_pip"], []).append(b["overshoot"])
    for p, s in rohrer_eval.closed_loop.by_pip.items():
        assert s["overshoot"] == pytest.approx(np.mean(by_pip[float(p)]))
