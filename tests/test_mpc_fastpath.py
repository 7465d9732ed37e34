"""The MPC's exact unconstrained fast path (issue 17): on every step of closed loops on the nine
QuickLung settings, with rate and pressure limits active on some steps, the applied move equals an
independent OSQP solve of the same QP at tight tolerances; both paths are taken; a lagging fallback
PID gives exactly the output of one run at every step."""

from __future__ import annotations

import numpy as np
import pytest

from ventctl.control.compare import QUICKLUNG_SETTINGS, breath_train, mismatched_plant
from ventctl.control.mpc import MPCWeights, PressureMPC, TrackingQP
from ventctl.control.pid import PID
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop

DT = 0.03
NO_DEADLINE_S = 5.0
#: OSQP at tolerances far below the 1e-5 L/s compared (polished: the exact active-set solution)
TIGHT = dict(eps_abs=1e-11, eps_rel=1e-11, polishing=True, max_iter=200000)
#: agreement of the applied first move with the tight OSQP solution, L/s
MOVE_TOL_LPS = 1e-5


class Lockstep:
    """Runs the MPC and, at every inspiratory step, solves the same QP data with a separate, tight
    OSQP problem; records the applied flow, the reference flow and the path the MPC took."""

    def __init__(self, mpc: PressureMPC, lung):
        self.mpc = mpc
        q = mpc.qp
        rate = None if not np.isfinite(q.rate_step) else q.rate_step / q.dt
        self.ref_qp = TrackingQP(lung, DT, q.N, q.weights, q.flow_bounds, rate, osqp_settings=TIGHT)
        self.rows = []   # (loop, step, applied q L/s, reference q0 L/s, fast?)

    def init(self, n):
        self.solvers = [self.ref_qp.new_solver() for _ in range(n)]
        return self.mpc.init(n)

    def step(self, state, r, y, active):
        t, q_prev, fast0 = state.t, state.q_prev.copy(), state.fast.copy()
        u = self.mpc.step(state, r, y, active)
        act = np.flatnonzero(active)
        if act.size:
            v, p_lim = self.mpc.qp_inputs(state.obs.z, q_prev, t, np.asarray(r, float), act)
            nx = self.ref_qp.nx
            for j, i in enumerate(act):
                ref = self.ref_qp.solve(self.solvers[i], v[j, :nx], v[j, nx], v[j, nx + 1:], p_lim[j])
                assert ref.status.name == "OSQP_SOLVED", ref.status
                lo, hi = self.mpc.qp.flow_bounds
                self.rows.append((i, t, float(state.q_prev[i]), float(np.clip(ref.q0, lo, hi)),
                                  bool(state.fast[i] > fast0[i])))
        return u


@pytest.mark.parametrize("limits", [dict(rate_limit=8.0, pressure_margin=0.3),
                                    dict(rate_limit=40.0, pressure_margin=0.05)],
                         ids=["tight-rate", "pressure-limit-near-PIP"])
def test_fast_path_equals_osqp_on_every_step_of_the_nine_settings(limits):
    """Every inspiratory step of the nine settings (the model's R, C errors and leak in the plant, so
    the disturbance estimate is non-zero): the applied flow equals the tight OSQP optimum of the same
    QP to 1e-5 L/s, on the fast-path steps and on the OSQP steps; both paths occur."""
    tg, uo = breath_train((15.0, 25.0, 35.0), DT)
    n_fast = n_osqp = 0
    for R, C in QUICKLUNG_SETTINGS:
        model = SingleCompartment(R, C)
        mpc = PressureMPC(model, DT, target=tg, u_out=uo, solve_budget=NO_DEADLINE_S, osqp_settings=TIGHT, **limits)
        run = Lockstep(mpc, model)
        simulate_closed_loop(mismatched_plant(R, C, {}), run, tg, uo, DT)
        rows = np.array([r[2:] for r in run.rows])
        err = np.abs(rows[:, 0] - rows[:, 1])
        assert err.max() < MOVE_TOL_LPS, (R, C, err.max(), run.rows[int(err.argmax())])
        st = mpc.stats()
        assert st.fallbacks.sum() == 0
        fast = rows[:, 2].astype(bool)
        assert fast.sum() == st.fast.sum() and (~fast).sum() == st.solves.sum()
        n_fast += int(fast.sum())
        n_osqp += int((~fast).sum())
    assert n_fast > 0 and n_osqp > 0, (n_fast, n_osqp)


def test_fast_path_viscoelastic_model_equals_osqp():
    """A two-compartment model (3 QP states) with a tight rate limit: the same equality on every step."""
    lung = LungModel("viscoelastic", (), {"R": 10.0, "C": 30.0, "P0": 0.0, "R2": 15.0, "C2": 20.0})
    tg, uo = breath_train((15.0, 25.0, 35.0), DT)
    mpc = PressureMPC(lung, DT, target=tg, u_out=uo, solve_budget=NO_DEADLINE_S, osqp_settings=TIGHT, rate_limit=8.0)
    run = Lockstep(mpc, lung)
    simulate_closed_loop(lung, run, tg, uo, DT)
    rows = np.array([r[2:] for r in run.rows])
    assert np.abs(rows[:, 0] - rows[:, 1]).max() < MOVE_TOL_LPS
    assert 0 < rows[:, 2].sum() < len(rows)


def test_no_constraint_active_means_fast_path_everywhere_and_same_loop_as_osqp():
    """No rate limit, no pressure limit, unbounded flow: every step is on the fast path, and the closed
    loop is that of the all-OSQP controller (tight) to 1e-6 cmH2O."""
    lung = SingleCompartment(20.0, 20.0)
    tg, uo = breath_train((25.0,), DT)
    kw = dict(target=tg, u_out=uo, solve_budget=NO_DEADLINE_S, rate_limit=None, pressure_margin=np.inf,
              flow_bounds=(-np.inf, np.inf), osqp_settings=TIGHT, weights=MPCWeights(flow_rate=5.0))
    fast = PressureMPC(lung, DT, **kw)
    a = simulate_closed_loop(lung, fast, tg, uo, DT)
    b = simulate_closed_loop(lung, PressureMPC(lung, DT, fast_path=False, **kw), tg, uo, DT)
    st = fast.stats()
    assert st.solves.sum() == 0 and st.fast.sum() == int((uo < 0.5).sum()) and st.fast_fraction == 1.0
    np.testing.assert_allclose(a.pressure, b.pressure, atol=1e-6)


def test_intermittent_fallback_uses_the_pid_as_if_it_ran_every_step():
    """OSQP forced to fail (max_iter=1) while the fast path serves the unconstrained steps: the
    failures fall back and are counted, and on each of them u_in is exactly the output of a PID that
    ran at every step on the same (r, y, active)."""
    lung = SingleCompartment(20.0, 20.0)
    tg, uo = breath_train((15.0, 35.0, 25.0), DT)
    pid_args = dict(kp=1.0, ki=30.0, kd=0.0, dt=DT, bias=30.0)
    mpc = PressureMPC(lung, DT, target=tg, u_out=uo, fallback=PID(**pid_args), osqp_settings={"max_iter": 1},
                      rate_limit=8.0)
    ref_pid = PID(**pid_args)

    class Spy:
        def init(self, n):
            self.ref = ref_pid.init(n)
            self.checked = 0
            return mpc.init(n)

        def step(self, state, r, y, active):
            fb = state.fallbacks.copy()
            u = mpc.step(state, r, y, active)
            u_ref = ref_pid.step(self.ref, r, y, active)
            hit = state.fallbacks > fb
            np.testing.assert_allclose(u[hit], u_ref[hit], atol=1e-12)
            self.checked += int(hit.sum())
            return u

    spy = Spy()
    simulate_closed_loop(lung, spy, tg, uo, DT)
    st = mpc.stats()
    n_insp = int((uo < 0.5).sum())
    assert st.fallbacks[0] == st.solves[0] == spy.checked > 0
    assert st.fast[0] > 0 and st.fast[0] + st.solves[0] == n_insp
    assert st.reasons == {"OSQP_MAX_ITER_REACHED": int(st.solves[0])}
