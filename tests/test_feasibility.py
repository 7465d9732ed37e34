"""The limiting cause of a failed requirement (ventctl.feasibility): the actuator's bound is the
analytic fastest breath, the PI frontier's phase margins are python-control's, and what the causes
claim holds when the claimed candidate is run through the design factory."""

import numpy as np
import pytest

from ventctl.control import tuning
from ventctl.design import build_design, simulate
from ventctl.evaluation import check_requirements, closed_loop_section
from ventctl.feasibility import actuator_bound, limiting_causes, pi_frontier
from ventctl.metrics import closed_loop_metrics
from ventctl.spec import DesignSpec

R, C = 5.0, 50.0          # cmH2O/(L/s), mL/cmH2O: a slow lung, so the full-open breath spans many samples
PEEP, PIP = 5.0, 35.0     # cmH2O
DT = 0.01                 # s


def _spec(requirements: dict, gains=None, **lung) -> DesignSpec:
    return DesignSpec.model_validate({
        "name": "feasibility test", "dt": DT,
        "lung": {"model": "single_compartment", "params": {"R": R, "C": C, "P0": PEEP, **lung}},
        "target": {"peep": PEEP, "pip": [PIP], "ti": 1.0, "rr": 20, "breaths": 1},
        "controller": {"type": "pid", "gains": gains or {"kp": 1.0, "ki": 5.0}, "feedforward": True},
        "operating_points": [40, 35, 45],
        "requirements": requirements})


def _design(requirements, gains=None):
    return build_design(_spec(requirements, gains), diagnose=False)


def test_the_full_open_breath_is_the_constant_flow_inflation_of_the_lung():
    d = _design({})
    (b,) = actuator_bound(d)
    q = d.valve.q_max                      # a flow source: fully open it delivers q_max whatever the pressure
    assert b.peak_flow == pytest.approx(q, rel=1e-6)
    # p(t) = PEEP + R q + q t / C (exhale valve shut): 90 % of the step at t90
    t90 = (0.9 * (PIP - PEEP) - R * q) * (C / 1000.0) / q
    assert b.t90 == pytest.approx(t90, abs=DT)
    # 10 % of the step is inside the first sample's resistive jump (R q = 8.6 cmH2O > 3 cmH2O)
    assert b.rise_time <= b.t90


def test_a_rise_below_the_actuator_bound_is_reported_as_actuator_saturation():
    d = _design({"max_rise_time_s": 0.05})
    closed = closed_loop_section(d)
    reqs = check_requirements(d.spec, closed, d.operating_points, [])
    (rise,) = [r for r in reqs if r.name == "max_rise_time_s"]
    assert not rise.passed
    causes = limiting_causes(d, reqs)
    assert "cannot be met by any controller (actuator saturation)" in causes["max_rise_time_s"]


def test_no_cause_is_computed_when_every_closed_loop_requirement_passes():
    d = _design({"max_overshoot_pct": 1000.0})
    closed = closed_loop_section(d)
    reqs = check_requirements(d.spec, closed, d.operating_points, [])
    assert all(r.passed for r in reqs)
    assert limiting_causes(d, reqs) == {}


def test_the_frontier_phase_margins_are_python_controls():
    d = _design({})
    fr = pi_frontier(d)
    for j in range(0, fr.n, 5):
        exact = []
        for op in d.operating_points:
            m = tuning.margins(tuning.loop(fr.kp[j], fr.ki[j], 0.0, op.plant, scale=op.scale))
            exact.append(m.phase_margin_deg if m.stable else -np.inf)
        if np.isfinite(min(exact)):
            assert fr.min_pm_deg[j] == pytest.approx(min(exact), abs=0.5), j
        else:
            assert fr.min_pm_deg[j] == -np.inf, j


def test_a_controller_limited_cause_names_gains_that_do_meet_the_targets():
    # a PI 4x stronger than the design's (inside the scan) sets achievable targets the design misses
    strong = build_design(_spec({}, gains={"kp": 1.0, "ki": 5.0}), diagnose=False)
    ms = closed_loop_metrics(simulate(strong))
    pm = min(op.margins.phase_margin_deg for op in strong.operating_points)
    limits = {"max_rise_time_s": 1.01 * float(np.nanmax(ms.rise_time)),
              "max_overshoot_pct": float(np.nanmax(ms.overshoot)) + 1.0, "min_phase_margin_deg": pm - 1.0}
    d = _design(limits, gains={"kp": 0.25, "ki": 1.25})
    closed = closed_loop_section(d)
    reqs = check_requirements(d.spec, closed, d.operating_points, [])
    assert not next(r for r in reqs if r.name == "max_rise_time_s").passed
    cause = limiting_causes(d, reqs)["max_rise_time_s"]
    assert cause.startswith("controller-limited"), cause
    # the named candidate, built by the design factory, meets every closed-loop target and the margin
    kp = float(cause.split("kp ")[1].split(" ")[0])
    ki = float(cause.split("ki ")[1].split(" ")[0])
    b = float(cause.split("b ")[1].split(",")[0])
    spec = _spec(limits, gains={"kp": kp, "ki": ki})
    spec = spec.model_copy(update={"controller": spec.controller.model_copy(update={"setpoint_weight": b})})
    better = build_design(spec, diagnose=False)
    m = closed_loop_metrics(simulate(better))
    assert np.nanmax(m.rise_time) <= limits["max_rise_time_s"] + 1e-9
    assert np.nanmax(m.overshoot) <= limits["max_overshoot_pct"] + 1e-9
    assert min(op.margins.phase_margin_deg for op in better.operating_points) >= limits["min_phase_margin_deg"] - 0.5


def test_the_phase_margin_is_named_the_limit_only_when_faster_pis_exist_without_it():
    from ventctl.feasibility import Frontier, _beyond_pm

    limits = {"max_rise_time_s": 0.15, "max_overshoot_pct": 10.0}
    # candidate 1 meets both targets but keeps only 30 deg; candidate 0 is robust and slow
    fr = Frontier(np.array([0.1, 1.0]), np.array([1.0, 10.0]), np.array([1.0, 1.0]), np.array([60.0, 30.0]),
                  {"overshoot": np.array([2.0, 8.0]), "rise_time": np.array([0.4, 0.1]), "sse": np.zeros(2)}, 45.0)
    assert "phase-margin requirement is the limit" in _beyond_pm(fr, limits)
    assert "PM 30 deg" in _beyond_pm(fr, limits)
    slow = Frontier(fr.kp, fr.ki, fr.b, fr.min_pm_deg,
                    {"overshoot": np.array([2.0, 30.0]), "rise_time": np.array([0.4, 0.1]), "sse": np.zeros(2)}, 45.0)
    assert "the PI structure is the limit" in _beyond_pm(slow, limits)
