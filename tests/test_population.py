"""The robustness population of an evaluation: seeded and bounded, the nominal lung reproduces the
nominal closed loop exactly, and the physics of the other lungs shows in the numbers."""

import json

import numpy as np
import pytest

from ventctl.design import build_design, simulate
from ventctl.evaluation import (POPULATION_C_RANGE, POPULATION_MISMATCH, POPULATION_R_RANGE, evaluate,
                                population_lungs, population_section)
from ventctl.metrics import closed_loop_metrics
from ventctl.physics.lung import SingleCompartment
from ventctl.spec import load_spec

SPEC = """
name: population test - R20 C20 PI behind the valve inverse
dt: 0.03
lung: {model: single_compartment, params: {R: 20, C: 20}}
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], ti: 1.0, rr: 20, breaths: 1}
controller: {type: pid, gains: {kp: 0.3, ki: 4.0}, feedforward: true}
requirements: {max_overshoot_pct: 10}
"""


@pytest.fixture(scope="module")
def design(tmp_path_factory):
    p = tmp_path_factory.mktemp("pop") / "spec.yaml"
    p.write_text(SPEC)
    return build_design(load_spec(p))


def test_nominal_lung_reproduces_the_nominal_closed_loop_exactly(design):
    pop = population_section(design, n=20, seed=3)
    assert len(pop.lungs) == 20 and pop.lungs[0].kind == "nominal"
    m = closed_loop_metrics(simulate(design))          # noise-free nominal closed loop
    nom = pop.lungs[0]
    assert nom.overshoot == float(np.max(m.overshoot))
    assert nom.rise_time == float(np.max(m.rise_time))
    assert nom.l1 == float(np.mean(m.l1))
    assert nom.plateau_error == -float(m.sse[np.argmax(np.abs(m.sse))])


def test_population_is_seeded_and_bounded(design):
    a, b = population_lungs(design, 20, seed=7), population_lungs(design, 20, seed=7)
    assert [x[1].params for x in a] == [x[1].params for x in b]
    assert population_lungs(design, 20, seed=8)[1][1].params != a[1][1].params
    kinds = [x[0] for x in a]
    assert kinds.count("mismatch") >= 9 and kinds.count("range") >= 9
    for kind, lung, fr, fc, leak in a[1:]:
        if kind == "range":
            assert POPULATION_R_RANGE[0] <= lung.params["R"] <= POPULATION_R_RANGE[1]
            assert POPULATION_C_RANGE[0] <= lung.params["C"] <= POPULATION_C_RANGE[1]
        else:
            assert abs(fr - 1) <= POPULATION_MISMATCH and abs(fc - 1) <= POPULATION_MISMATCH
            assert lung.params["R"] == pytest.approx(20 * fr) and lung.params["C"] == pytest.approx(20 * fc)
        assert (leak > 0) == ("G" in lung.params)
    assert 0 < sum(x[4] > 0 for x in a) < 20


def test_a_stiffer_lung_rises_faster_and_a_leak_costs_plateau_pressure(design):
    rows = [("range", SingleCompartment(20.0, C, P0=5.0), 1.0, 1.0, 0.0) for C in (10.0, 25.0, 50.0)]
    pop = population_section(design, lungs=rows)
    rise = [m.rise_time for m in pop.lungs]
    assert rise[0] < rise[1] < rise[2]
    leaky = SingleCompartment(20.0, 20.0, P0=5.0) + "leak"
    tight = SingleCompartment(20.0, 20.0, P0=5.0)
    pop = population_section(design, lungs=[("range", tight, 1, 1, 0.0), ("range", leaky.with_params(G=0.02), 1, 1, 0.02)])
    # the same PI on a lung losing G p: the pressure at the end of the plateau is lower
    assert pop.lungs[1].plateau_error < pop.lungs[0].plateau_error


def test_distribution_and_table(design):
    pop = population_section(design, n=20, seed=3)
    d = pop.distribution("overshoot")
    vals = [m.overshoot for m in pop.lungs]
    assert d["worst"] == max(vals) and d["median"] == pytest.approx(np.median(vals))
    assert d["median"] <= d["p90"] <= d["worst"]
    rows = {r["metric"]: r for r in pop.table()}
    assert rows["overshoot"]["worst_R"] == pop.lungs[d["worst_lung"]].R
    assert rows["stable"]["worst"] == sum(m.stable for m in pop.lungs)
    from ventctl.report.html import Report
    from ventctl.report.population import add_population_section
    rep = Report("t")
    add_population_section(rep, pop)
    html = "".join(rep.parts)
    assert f"{d['worst']:.1f}" in html and "mL/cmH2O" in html


def test_results_json_carries_the_population(design):
    ev = evaluate(design.spec)
    doc = json.loads(json.dumps(ev.to_dict()))
    pop = doc["population"]
    assert pop["n_lungs"] == len(ev.population.lungs) and pop["lungs"][0]["kind"] == "nominal"
    assert set(pop["distribution"]) == {"overshoot", "rise_time", "plateau_error", "l1"}


def test_plateau_error_requirement_names_the_worst_breath(design, tmp_path):
    """max_plateau_error_cmh2o: |plateau pressure - PIP| of the worst breath, which the row names."""
    from ventctl.evaluation import check_requirements, closed_loop_section

    spec = design.spec.model_copy(update={"requirements": design.spec.requirements.model_copy(
        update={"max_plateau_error_cmh2o": 1e-6})})
    closed = closed_loop_section(design)
    r = next(x for x in check_requirements(spec, closed, design.operating_points, []) if x.name == "max_plateau_error_cmh2o")
    errs = [abs(b["sse"]) for b in closed.per_breath]
    assert r.value == pytest.approx(max(errs)) and r.breath == int(np.argmax(errs))
    assert r.passed == (max(errs) <= 1e-6) and r.unit == "cmH2O"
