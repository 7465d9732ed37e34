"""Pressure MPC (issue 6): LQ equivalence, constraints in closed loop, forced fallback, offset-free
tracking on a mismatched plant, the 9 QuickLung settings against the tuned PID, config hook, bench smoke."""

from __future__ import annotations

import control
import numpy as np
import pytest

from ventctl.control.compare import (QUICKLUNG_SETTINGS, breath_train, compare_setting, loop_metrics,
                                     mismatched_plant)
from ventctl.control.mpc import MPCWeights, PressureMPC, TrackingQP, mpc_from_config
from ventctl.control.pid import PID
from ventctl.errors import SpecError
from ventctl.physics.effects import Leak
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.physics.valve import TanhValve
from ventctl.sim.closed_loop import simulate_closed_loop
from ventctl.sim.waveform import BreathTarget

DT = 0.03
#: generous solve budget for tests whose outcome must not depend on the machine's load, s
NO_DEADLINE_S = 5.0
TIGHT = dict(eps_abs=1e-11, eps_rel=1e-11, polishing=True, max_iter=200000)


def _lq_reference(lung, dt, w: MPCWeights):
    """The LQ problem of the MPC built independently: x = [x_lung, q_prev], u = q, stage cost
    w_p (C x + D u)^2 + w_dq (u - q_prev)^2 + w_q u^2."""
    ld = control.c2d(lung.to_ss(), dt)
    nl = ld.nstates
    A = np.zeros((nl + 1, nl + 1))
    A[:nl, :nl] = ld.A
    B = np.vstack([ld.B, [[1.0]]])
    c = np.append(np.asarray(ld.C)[0], 0.0)
    e = np.zeros(nl + 1)
    e[-1] = 1.0
    D = float(ld.D[0, 0])
    Q = w.pressure * np.outer(c, c) + w.flow_rate * np.outer(e, e)
    R = np.array([[w.pressure * D * D + w.flow_rate + w.flow]])
    N = (w.pressure * c * D - w.flow_rate * e)[:, None]
    K, _, _ = control.dlqr(A, B, Q, R, N)
    return A, B, c, D, np.asarray(K)


@pytest.mark.parametrize("lung", [SingleCompartment(20.0, 20.0),
                                  LungModel("viscoelastic", (), {"R": 10.0, "C": 30.0, "P0": 0.0, "R2": 15.0, "C2": 20.0})],
                         ids=["single", "viscoelastic"])
def test_first_move_is_lq_optimal_feedback(lung):
    """DARE terminal cost, no active constraint: the first move equals -K x of control.dlqr (1e-6)."""
    w = MPCWeights(pressure=1.0, flow_rate=5.0, flow=0.5)
    qp = TrackingQP(lung, DT, 30, w, flow_bounds=(-np.inf, np.inf), rate_limit=None, osqp_settings=TIGHT)
    A, B, c, D, K = _lq_reference(lung, DT, w)
    solver = qp.new_solver()
    rng = np.random.default_rng(1)
    for _ in range(3):
        x0 = np.append(rng.uniform(-0.3, 0.3, qp.nl), rng.uniform(-1, 1))
        sol = qp.solve(solver, x0, 0.0, np.full(30, lung.P0))
        assert sol.ok
        assert sol.q0 == pytest.approx(float(-(K @ x0)[0]), abs=1e-6)
        # the fast path's affine map: the same move, and exact (no constraint here)
        q_fast, exact = qp.unconstrained(np.r_[x0, 0.0, np.full(30, lung.P0)][None, :], np.array([np.inf]))
        assert exact[0] and q_fast[0] == pytest.approx(float(-(K @ x0)[0]), abs=1e-6)
    # a constant non-zero reference: the same feedback about the steady state that holds it
    r = 20.0
    x0 = np.append(rng.uniform(0.0, 0.3, qp.nl), 0.2)
    sol = qp.solve(solver, x0, 0.0, np.full(30, r))
    M = np.block([[A - np.eye(len(x0)), B], [c[None, :], np.array([[D]])]])
    xs_us = np.linalg.lstsq(M, np.r_[np.zeros(len(x0)), r - lung.P0], rcond=None)[0]
    xs, us = xs_us[:-1], xs_us[-1]
    assert sol.q0 == pytest.approx(us - float((K @ (x0 - xs))[0]), abs=1e-6)
    q_fast, exact = qp.unconstrained(np.r_[x0, 0.0, np.full(30, r)][None, :], np.array([np.inf]))
    assert exact[0] and q_fast[0] == pytest.approx(us - float((K @ (x0 - xs))[0]), abs=1e-6)


def _run(plant, model, pips=(15.0, 25.0, 35.0), **kw):
    tg, uo = breath_train(pips, DT)
    mpc = PressureMPC(model, DT, target=tg, u_out=uo, **{"solve_budget": NO_DEADLINE_S, **kw})
    res = simulate_closed_loop(plant, mpc, tg, uo, DT)
    return mpc, res, tg, uo


@pytest.mark.parametrize("R,C", [(5.0, 10.0), (20.0, 20.0), (50.0, 50.0)])
def test_constraints_hold_in_closed_loop(R, C):
    """A pressure limit *below* the target (so that it is active) and the rate limit hold in closed loop;
    u_in stays in [0, 100] %."""
    lung = SingleCompartment(R, C)
    margin = -3.0
    mpc, res, tg, uo = _run(lung, lung, pressure_margin=margin, rate_limit=30.0)
    st = mpc.stats()
    assert st.fallbacks.sum() == 0
    u, p = res.u_in[0], res.pressure[0]
    assert u.min() >= 0.0 and u.max() <= 100.0
    insp = uo[0] < 0.5
    limit = np.zeros_like(p)
    for b in range(3):
        n = BreathTarget().n_steps(DT)
        limit[b * n:(b + 1) * n] = tg[0, b * n:(b + 1) * n].max() + margin
    # the valve passes flow(0 %) > 0 even when closed: at most that much can fill the lung over an
    # inspiration beyond what any controller can prevent; plus the solver's tolerance
    creep = float(TanhValve().flow(0.0)) * BreathTarget().ti / lung.C_L
    assert np.all(p[insp] <= limit[insp] + creep + 0.02)
    # the limit is active: the pressure gets close to it
    assert np.max(p[insp] - limit[insp]) > -0.1
    q = TanhValve().flow(u)
    dq = np.abs(np.diff(np.r_[q[0], q]))[insp]
    assert np.all(dq <= 30.0 * DT + 1e-3)


def test_forced_solver_failure_falls_back_to_pid():
    """max_iter=1 and no fast path: every solve fails, each is counted, and the loop is exactly the
    fallback PID's (which lags behind and is replayed when needed: same output as running it every step)."""
    lung = SingleCompartment(20.0, 20.0)
    pid = PID(kp=1.0, ki=30.0, kd=0.0, dt=DT, bias=30.0)
    tg, uo = breath_train((25.0, 25.0), DT)
    mpc = PressureMPC(lung, DT, target=tg, u_out=uo, fallback=pid, osqp_settings={"max_iter": 1}, fast_path=False)
    res = simulate_closed_loop(lung, mpc, tg, uo, DT)
    st = mpc.stats()
    n_insp = int((uo < 0.5).sum())
    assert st.solves[0] == n_insp and st.fallbacks[0] == n_insp
    assert st.reasons == {"OSQP_MAX_ITER_REACHED": n_insp}
    ref = simulate_closed_loop(lung, pid, tg, uo, DT)
    np.testing.assert_allclose(res.u_in, ref.u_in, atol=1e-12)
    np.testing.assert_allclose(res.pressure, ref.pressure, atol=1e-12)


def test_too_slow_solves_fall_back():
    """A budget no OSQP solve can meet (fast path off): every result is discarded (as too slow or timed
    out) and counted."""
    lung = SingleCompartment(20.0, 20.0)
    tg, uo = breath_train((25.0,), DT)
    mpc = PressureMPC(lung, DT, target=tg, u_out=uo, solve_budget=1e-9, fast_path=False)
    simulate_closed_loop(lung, mpc, tg, uo, DT)
    st = mpc.stats()
    assert st.fallbacks[0] == st.solves[0] > 0
    assert set(st.reasons) <= {"too_slow", "OSQP_TIME_LIMIT_REACHED"}


def test_offset_free_on_leaky_mismatched_plant():
    """A long plateau on a plant with a leak and R, C errors the model lacks: no steady error."""
    model = SingleCompartment(20.0, 20.0)
    plant = SingleCompartment(26.0, 16.0) + Leak(G=1.0 / 200.0)
    tg, uo = breath_train((25.0, 25.0), DT, ti=2.0, rr=12.0)
    mpc = PressureMPC(model, DT, target=tg, u_out=uo, solve_budget=NO_DEADLINE_S)
    res = simulate_closed_loop(plant, mpc, tg, uo, DT)
    m = loop_metrics(res, BreathTarget(ti=2.0, rr=12.0).n_steps(DT))
    assert np.all(m.plateau_error < 0.05)
    # the observer learnt the leak: about -G P at the plateau (L/s)
    w = mpc.last_state.obs.z[0, -1]
    assert w == pytest.approx(-25.0 / 200.0, rel=0.3)


@pytest.mark.parametrize("mismatch", [None, {}], ids=["nominal", "mismatched"])
def test_nine_quicklung_settings(mismatch):
    """All 9 settings, PIP 15/25/35: stable, pressure never > limit + 0.5 cmH2O, plateau error < 0.5
    cmH2O (also with the plant's R, C errors and leak), and the MPC beats the grid-tuned PID's L1 loss
    on at least 7 of 9."""
    tg, uo = breath_train((15.0, 25.0, 35.0), DT)
    wins = 0
    for R, C in QUICKLUNG_SETTINGS:
        s = compare_setting(R, C, tg, uo, DT, mismatch=mismatch, mpc_kwargs={"solve_budget": NO_DEADLINE_S})
        row = s.row()
        assert s.mpc_result.stable.all()
        assert row["mpc_limit_excess"] <= 0.5, (R, C, row)
        assert row["mpc_plateau_error"] < 0.5, (R, C, row)
        assert row["mpc_fallbacks"] == 0
        wins += row["mpc_wins_l1"]
    assert wins >= 7


def test_batch_loops_are_independent():
    """Three loops with different PIPs in one MPC give the same traces as three separate runs."""
    lung = SingleCompartment(20.0, 10.0)
    rows = [breath_train((p,), DT) for p in (15.0, 25.0, 35.0)]
    tg = np.vstack([r[0] for r in rows])
    uo = np.vstack([r[1] for r in rows])
    mpc = PressureMPC(lung, DT, target=tg, u_out=uo, solve_budget=NO_DEADLINE_S)
    res = simulate_closed_loop(lung, mpc, tg, uo, DT)
    for i, (t1, u1) in enumerate(rows):
        one = PressureMPC(lung, DT, target=t1, u_out=u1, solve_budget=NO_DEADLINE_S)
        r1 = simulate_closed_loop(lung, one, t1, u1, DT)
        np.testing.assert_allclose(res.pressure[i], r1.pressure[0], atol=1e-9)


def test_target_out_of_step_is_an_error():
    lung = SingleCompartment(20.0, 20.0)
    tg, uo = breath_train((25.0,), DT)
    mpc = PressureMPC(lung, DT, target=tg + 1.0, u_out=uo)
    with pytest.raises(ValueError, match="target"):
        simulate_closed_loop(lung, mpc, tg, uo, DT)


def test_no_preview_mode_tracks():
    """Without the target array the MPC holds the current target over its horizon and still tracks."""
    lung = SingleCompartment(20.0, 20.0)
    tg, uo = breath_train((25.0,), DT)
    mpc = PressureMPC(lung, DT, solve_budget=NO_DEADLINE_S)
    res = simulate_closed_loop(lung, mpc, tg, uo, DT)
    m = loop_metrics(res, BreathTarget().n_steps(DT))
    assert m.plateau_error[0] < 0.05


def test_mpc_from_config():
    lung = SingleCompartment(20.0, 20.0)
    m = mpc_from_config(lung, DT, {"type": "mpc", "horizon": 12, "weights": {"pressure": 2, "flow_rate": 10},
                                   "rate_limit": None, "observer": {"disturbance_noise": 0.05}})
    assert m.horizon == 12 and m.qp.weights.pressure == 2.0 and m.qp.rate_step == np.inf
    assert m.observer.tuning.disturbance_noise == 0.05
    for bad, field in [({"type": "pid"}, "type"), ({"horizon": 0}, "horizon"), ({"wieghts": {}}, "wieghts"),
                       ({"weights": {"presure": 1}}, "presure"), ({"weights": {"pressure": -1}}, "pressure")]:
        with pytest.raises(SpecError, match=field):
            mpc_from_config(lung, DT, bad)


def test_mismatched_plant_is_what_it_says():
    p = mismatched_plant(20.0, 20.0, {})
    assert p.R == pytest.approx(26.0) and p.C == pytest.approx(16.0) and p.has("leak")
    assert not mismatched_plant(20.0, 20.0, None).has("leak")


def test_a_lung_with_a_sensor_delay_is_refused_with_a_clear_error():
    """The MPC's prediction model and observer share the lung's states and have none for a delay: a
    delayed lung is refused by name, with what would be valid (it crashed with a shape error)."""
    from ventctl.errors import ControllerError
    from ventctl.physics.lung import LungModel

    lung = LungModel.from_chain("single_compartment+sensor_delay", {"R": 20.0, "C": 20.0, "P0": 5.0, "delay": 0.005})
    with pytest.raises(ControllerError, match="sensor delay of 5 ms.*pid"):
        PressureMPC(lung, 0.03)
