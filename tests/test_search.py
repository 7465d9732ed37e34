"""Search tuning on the nonlinear plant, and closed-loop prediction of recordings."""

import numpy as np
import pytest

from ventctl.control.pid import PID
from ventctl.control.search import Scenario, evaluate, grid_search, loop_ms, optimise
from ventctl.control.tuning import analyse
from ventctl.control.tuning import single_compartment_plant as linearize
from ventctl.identify.fit import fit_single_compartment
from ventctl.metrics import closed_loop_metrics, replay_metrics
from ventctl.physics.lung import SingleCompartment
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import target_batch

SETTINGS = [(R, C) for R in (5.0, 20.0, 50.0) for C in (10.0, 20.0, 50.0)]


@pytest.mark.parametrize("R,C", SETTINGS)
def test_search_is_no_worse_than_the_thesis_grid(R, C):
    sc = Scenario(R=R, C=C, pips=(15.0, 25.0, 35.0))
    g = grid_search(sc)
    o = optimise(sc, grid=g, maxiter=5, popsize=6, polish_iter=25)
    assert g.evaluations == 21 * 21
    assert o.best["l1"] <= g.best["l1"] + 1e-12
    assert o.best["stable"]
    for k in ("overshoot", "ring_crossings", "effort", "rise_time"):
        assert np.isfinite(o.best[k])
    assert o.cost <= g.best["l1"] + 1.0 * g.best["overshoot"] / 100 + 0.1 * g.best["ring_crossings"] + 1.0 * g.best["effort"] \
        or not g.constraints_met


def test_batched_evaluation_equals_one_candidate_at_a_time():
    sc = Scenario(R=20.0, C=20.0, pips=(15.0, 30.0))
    kp, ki = np.array([0.2, 1.0, 3.0]), np.array([5.0, 20.0, 1.0])
    batch = evaluate(sc, kp, ki)
    for i in range(3):
        one = evaluate(sc, kp[i:i + 1], ki[i:i + 1])
        assert one.l1[0] == pytest.approx(batch.l1[i], rel=1e-12)
        assert one.overshoot[0] == pytest.approx(batch.overshoot[i], rel=1e-12)


def test_unstable_candidates_are_reported_not_nan():
    sc = Scenario(R=20.0, C=20.0, pips=(25.0,))
    s = evaluate(sc, [1e6], [1e6])
    assert (not s.stable[0]) or np.isfinite(s.l1[0])
    stable, ms = loop_ms(linearize(20.0, 20.0), [50.0], [100.0])
    assert not stable[0]


def test_vectorised_ms_matches_python_control():
    plant = linearize(20.0, 20.0)
    kp, ki = np.array([0.1, 0.3]), np.array([5.0, 10.0])
    st, ms = loop_ms(plant, kp, ki)
    for i in range(2):
        m, _ = analyse(kp[i], ki[i], 0.0, plant)
        assert st[i] == m.stable and ms[i] == pytest.approx(m.ms, rel=2e-3)


# ----------------------------------------------------------------- closed-loop prediction of recordings
DT = 0.03
PEEP = 5.0
KP, KI = 0.3, 8.0


def recording(R=20.0, C=20.0, noise=0.02, seed=3):
    """A synthetic recording: known lung + known PI, 8 breaths with PIPs 15..35, sensor noise."""
    rng = np.random.default_rng(seed)
    pips = np.linspace(15.0, 35.0, 8)
    n = 100
    tg, uo = target_batch(PEEP, pips, 1.0, 0.0, n, DT)
    lung = SingleCompartment(R, C, P0=PEEP)
    res = simulate_closed_loop(lung, PID(kp=KP, ki=KI, kd=0.0, dt=DT), tg, uo, DT, peep=PEEP,
                               noise_std=noise, rng=rng)
    nb = len(pips)
    rep = Replay(time=np.arange(nb * n) * DT, pressure=np.asarray(res.measured).ravel(),
                 flow=np.asarray(res.flow).ravel() + rng.normal(0, 0.002, nb * n),
                 target=tg.ravel(), u_in=np.asarray(res.u_in).ravel(), u_out=uo.ravel(),
                 breath_id=np.repeat(np.arange(nb), n), meta=ReplayMeta(dt=DT, R=R, C=C, PEEP=PEEP,
                                                                   extra={"flow_sampling": "held"}))
    return rep, tg, uo


def predicted(lung, tg, uo):
    res = simulate_closed_loop(lung, PID(kp=KP, ki=KI, kd=0.0, dt=DT), tg, uo, DT, peep=PEEP)
    return closed_loop_metrics(res)


@pytest.mark.parametrize("R,C", [(5.0, 50.0), (20.0, 20.0), (50.0, 10.0)])
def test_closed_loop_prediction_with_the_true_and_the_fitted_plant(R, C):
    rep, tg, uo = recording(R, C)
    meas = replay_metrics(rep)
    assert len(meas) == 8
    true = predicted(SingleCompartment(R, C, P0=PEEP), tg, uo)
    assert np.all(np.abs(true.overshoot - meas.overshoot) < 1.0)
    assert np.all(np.abs(true.rise_time - meas.rise_time) <= DT)
    fit = fit_single_compartment(rep)
    fitted = predicted(SingleCompartment(fit.model.R, fit.model.C, P0=PEEP), tg, uo)
    assert np.all(np.abs(fitted.overshoot - meas.overshoot) < 3.0)
    assert np.all(np.abs(fitted.rise_time - meas.rise_time) <= 2 * DT)
    assert np.all(np.abs(fitted.ring_crossings - meas.ring_crossings) <= 1)


def _independent_ms(R, C, u, pips, kp, ki):
    """Ms of the PI loop on the whole plant linearised at u (python-control margins, not loop_ms)."""
    from ventctl.control import tuning
    from ventctl.physics.plant import Plant
    from ventctl.physics.valve import TanhValve

    plant = Plant(SingleCompartment(R, C, P0=5.0), TanhValve(), peep=5.0)
    lp = tuning.LinearPlant.from_plant(plant, u, 5.0 + 0.5 * (np.mean(pips) - 5.0), 0.03)
    m = tuning.margins(tuning.loop(kp, ki, 0.0, lp))
    return m.ms if m.stable else np.inf


@pytest.mark.parametrize("R,C", [(50.0, 10.0), (5.0, 10.0), (20.0, 20.0)])
def test_search_meets_its_constraint_at_every_operating_point(R, C):
    """Settings where the grid's L1-best corner (loop unstable at the design point) used to be returned
    with constraints_met False: the optimiser must return gains with Ms <= 2 at every operating point,
    checked independently on python-control's margins of the whole linearised plant."""
    pips, ops = (15.0, 25.0, 35.0), (35.0, 40.0, 45.0)
    sc = Scenario(R=R, C=C, pips=pips)
    o = optimise(sc, u0=40.0, operating_points=ops, maxiter=5, popsize=6, polish_iter=25)
    assert o.constraints_met and o.feasible
    assert set(o.operating_points) == set(ops)
    ms = [_independent_ms(R, C, u, pips, o.best["kp"], o.best["ki"]) for u in ops]
    assert max(ms) <= 2.0 * (1 + 5e-3)
    assert o.worst_ms == pytest.approx(max(ms), rel=5e-3)
    assert o.best["l1"] <= o.grid_best["l1"] + 1e-12     # no worse than the constrained grid


def test_search_reports_infeasible_instead_of_a_silently_violating_design():
    """Ms >= 1 for every strictly proper loop (Bode's sensitivity integral): Ms <= 0.9 cannot be met."""
    sc = Scenario(R=20.0, C=20.0, pips=(25.0,))
    o = optimise(sc, u0=40.0, operating_points=(35.0, 45.0), max_ms=0.9, maxiter=3, popsize=5, polish_iter=10)
    assert not o.constraints_met and not o.feasible
    s = o.summary()
    assert s["status"] == "infeasible" and s["max_ms"] == 0.9
    assert np.isfinite(o.worst_ms) and o.worst_ms > 1.0
    assert o.worst_operating_point in (35.0, 40.0, 45.0)


def test_mpc_pid_comparison_is_fair():
    """The comparison's PID is the project's optimiser's (Ms <= 2 at every operating point) behind the
    same valve inverse as the MPC, tuned on the same model the MPC has (the nominal lung), so the
    nominal and the mismatched plant get the same PID."""
    from ventctl.control.compare import PID_OPERATING_POINTS_PCT, breath_train, compare_setting, tune_pid_search

    tg, uo = breath_train((15.0, 25.0), 0.03)
    a = compare_setting(20.0, 20.0, tg, uo, 0.03, mpc_kwargs={"solve_budget": 1e9})
    b = compare_setting(20.0, 20.0, tg, uo, 0.03, mismatch={}, mpc_kwargs={"solve_budget": 1e9})
    ra = a.row()
    assert ra["pid_tuning"] == "search" and ra["pid_feedforward"] and ra["pid_constraints_met"]
    assert ra["pid_worst_ms"] <= 2.0 + 1e-9
    assert (b.pid.kp, b.pid.ki) == (a.pid.kp, a.pid.ki)
    pid, res = tune_pid_search(SingleCompartment(20.0, 20.0), 0.03)
    assert set(res.operating_points) == set(PID_OPERATING_POINTS_PCT)
    assert pid.kp == pytest.approx(a.pid.kp) and pid.valve is not None
    assert a.pid_result.stable.all() and b.pid_result.stable.all()
