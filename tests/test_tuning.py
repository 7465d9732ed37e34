"""Analytic designs on the linearised lung + tanh valve: stable on the nonlinear plant, predictions hold."""

import numpy as np
import pytest

from ventctl.control.schedule import ScheduledPID, setpoint_schedule, u_schedule
from ventctl.control.tuning import LinearPlant, TuningError, analyse, design, loop, margins, pi_loop_ms
from ventctl.control.tuning import single_compartment_plant as linearize
from ventctl.metrics import closed_loop_metrics
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.physics.plant import Plant
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import target_batch

DT = 0.03
PEEP = 5.0
SETTINGS = [(R, C) for R in (5.0, 20.0, 50.0) for C in (10.0, 20.0, 50.0)]
METHODS = ("imc", "simc", "pole")
#: steps small enough that the flow demand stays inside [0, q_max] of the valve: the linearisation
#: (made exact by the valve-inverse feed-forward) is valid there
SMALL_STEPS = np.array([1.0, 2.0, 5.0])


def sim(R, C, pid, pips, n=100):
    tg, uo = target_batch(PEEP, pips, 1.0, 0.0, n, DT)
    return simulate_closed_loop(SingleCompartment(R, C, P0=PEEP), pid, tg, uo, DT, peep=PEEP)


@pytest.mark.parametrize("R,C", SETTINGS)
def test_every_design_is_stable_on_the_nonlinear_plant_and_reports_margins(R, C):
    plant = linearize(R, C, dt=DT)
    for method in METHODS:
        d = design(method, plant)
        m = d.margins
        assert m.stable and m.max_pole_radius < 1
        assert np.isfinite(m.phase_margin_deg) and m.phase_margin_deg > 30
        assert 1.0 < m.ms < 2.5 and np.isfinite(m.disk_margin) and m.disk_margin > 0.4
        assert m.delay_margin_s > DT  # survives at least one more sample of delay
        # the command-domain PID on the tanh valve, over the clinical PIP range
        res = sim(R, C, d.pid(), np.array([10.0, 20.0, 35.0]))
        assert res.stable.all(), (method, R, C)
        mt = closed_loop_metrics(res)
        # bounded: no pressure beyond twice the largest step (a command-domain PID is sluggish in the
        # valve's dead zone for small steps -- what scheduling / feed-forward address -- but stable)
        assert np.nanmax(res.pressure) < PEEP + 2 * 30.0
        assert np.all(mt.ring_crossings < 2)


@pytest.mark.parametrize("R,C", SETTINGS)
def test_predicted_overshoot_matches_the_nonlinear_loop_near_the_design_point(R, C):
    plant = linearize(R, C, dt=DT)
    for method in ("imc", "simc"):
        d = design(method, plant)
        res = sim(R, C, d.pid(feedforward=True), PEEP + SMALL_STEPS)
        mt = closed_loop_metrics(res)
        assert np.all(np.abs(mt.overshoot - d.predicted["overshoot"]) < 5.0), (method, mt.overshoot, d.predicted)
        assert np.all(np.abs(mt.rise_time - d.predicted["rise_time"]) <= DT + 1e-9)


def test_margins_follow_the_loop_gain():
    plant = linearize(20.0, 20.0, dt=DT)
    d = design("simc", plant)
    m_hi, _ = analyse(d.kp * 0.9 * d.margins.gain_margin, d.ki * 0.9 * d.margins.gain_margin, 0.0, plant)
    m_over, _ = analyse(d.kp * 1.1 * d.margins.gain_margin, d.ki * 1.1 * d.margins.gain_margin, 0.0, plant)
    assert m_hi.stable and not m_over.stable
    m_unstable = margins(loop(50.0, 100.0, 0.0, plant))
    assert m_unstable.stable is False and m_unstable.max_pole_radius > 1


def test_design_errors_are_ventctl_errors():
    with pytest.raises(TuningError):
        linearize(20.0, 20.0, u0=100.0)  # tanh valve saturated: gain 0
    with pytest.raises(TuningError):
        linearize(-1.0, 20.0)
    with pytest.raises(TuningError):
        linearize(20.0, 20.0, dt=0.0)
    with pytest.raises(TuningError):
        design("bogus", linearize(20.0, 20.0))


def test_gain_schedule_margins_at_and_between_points():
    s = u_schedule(Plant(SingleCompartment(20.0, 20.0, PEEP)), DT, pressure=15.0)
    assert len(s.table()) == len(s.points)
    for row in s.table():
        assert row["margins"]["stable"] and row["margins"]["ms"] < 2.0
    # the gain follows 1/g(u0): larger where the valve is flatter
    assert s.kp[0] > s.kp[list(s.points).index(43.3)]
    frozen = s.frozen_margins(lambda v: linearize(20.0, 20.0, v, DT))
    assert all(f["margins"]["stable"] for f in frozen)
    res = sim(20.0, 20.0, ScheduledPID(s, DT), np.array([15.0, 25.0, 35.0]))
    assert res.stable.all()
    sp = setpoint_schedule(Plant(SingleCompartment(20.0, 20.0, PEEP)), [10.0, 20.0, 30.0], DT)
    assert np.all(np.diff(sp.u0) >= 0) and all(r["margins"]["stable"] for r in sp.table())


@pytest.mark.parametrize("u0", [35.0, 43.3, 50.0])
def test_effective_r_and_c_of_a_single_compartment_are_its_own(u0):
    """The rules' k_R, k_I are derived from Plant.linearize: for one compartment g R and g / C at any
    frequency, so the effective R and C are the lung's."""
    for w in (None, 1.0, 30.0):
        p = LinearPlant.from_plant(Plant(SingleCompartment(20.0, 30.0, PEEP)), u0, pressure=15.0, dt=DT, w_ref=w)
        assert p.R == pytest.approx(20.0, rel=1e-9) and p.C == pytest.approx(30.0, rel=1e-9)
        assert p.k_R == pytest.approx(p.g * 20.0, rel=1e-9) and p.tau_z == pytest.approx(20.0 * 0.030, rel=1e-9)


def test_rules_see_the_rohrer_resistance_at_the_flow_of_the_operating_point():
    """Circuit compliance + Rohrer: the effective R grows with the valve flow (K1 + 2 K2 |Q_aw|, not K1
    at every point), and the vectorised PI loop equals the exact loop's margins on the same plant."""
    lung = LungModel.from_chain("single_compartment+rohrer_resistance+circuit_compliance",
                                {"K1": 8.0, "K2": 15.0, "C": 20.0, "Ct": 2.0, "P0": PEEP})
    plants = [LinearPlant.from_plant(Plant(lung), u, pressure=15.0, dt=DT) for u in (35.0, 40.0, 45.0)]
    R = [p.R for p in plants]
    assert R[0] > 8.0 + 1.0 and np.all(np.diff(R) > 1.0)
    for p in plants:
        # the low-frequency expansion: k_I from the static compliance, k_R the Rohrer slope at the airway
        # flow seen through the circuit compliance's divider (C/(C + Ct))^2
        frac = 20.0 / 22.0
        assert p.C == pytest.approx(22.0, rel=1e-6)
        assert p.R == pytest.approx((8.0 + 2 * 15.0 * p.op.lung_flow) * frac ** 2, rel=1e-6)
    for p in plants:
        d = design("simc", p)
        stable, ms = pi_loop_ms(p, [d.kp], [d.ki], n_freq=4000)
        assert stable[0] == d.margins.stable
        assert ms[0] == pytest.approx(d.margins.ms, rel=2e-3)
