"""The MPC step beside the tools a user would pick instead (issue 17), on the same problem.

Problem: the single compartment R 20 cmH2O/(L/s), C 20 mL/cmH2O as model and plant, dt 0.03 s,
horizon 30, the default weights, flow bounds (the tanh valve's range), rate limit 40 (L/s)/s and the
pressure limit PIP + 2 cmH2O; breaths of PIP 15/25/35 cmH2O. One ventctl closed loop is recorded first:
at every inspiratory step the QP data (state, disturbance estimate, reference window, pressure
limit). Then, interleaved, in every repetition:

- **ventctl whole step**: a fresh closed loop; ``PressureMPC.step`` timed inside the controller
  (observer + fast path or OSQP + valve inverse + bookkeeping), inspiratory steps;
- **affine map**: :meth:`TrackingQP.unconstrained` alone on the recorded data;
- **OSQP minimal** (the floor of any OSQP-based step): a bare ``solver.update(q, l, u)`` + ``solve()``
  of the same QP on the recorded data, warm-started, its vectors built outside the timing;
- **do-mpc** (IPOPT through CasADi): the same linear model, horizon, stage and terminal cost, flow
  bounds, rate limit and pressure limit (hard; ventctl's is soft with an exact penalty, which on these
  steps is never violated), the reference window and the disturbance as time-varying parameters;
  ``make_step`` (warm-started from its previous solution, as do-mpc does) on the recorded data;
- **control.optimal** (python-control, scipy SLSQP, shooting): the same problem (the reference enters
  through a clock state), ``compute_trajectory`` warm-started from the previous step's inputs shifted by
  one sample, on the first few recorded steps (one solve takes seconds).

Each peer's first move is compared with OSQP's (tight) on the same data (the same problem check).
Reported per contender: the median and p99 of the per-step times of each repetition, and over the
repetitions their min and median; the load average before and after.
"""

from __future__ import annotations

import os
import statistics
import time
import warnings

import numpy as np

from ventctl.control.compare import breath_train
from ventctl.control.mpc import PressureMPC
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop

DT = 0.03  # s
HORIZON = 30  # samples
LUNG = SingleCompartment(20.0, 20.0)
PIPS = (15.0, 25.0, 35.0)
#: recorded steps control.optimal solves per repetition (after one untimed warm-up solve)
OCP_STEPS = 2
#: OSQP settings of the first-move check (the same problem?), tight
TIGHT = dict(eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=200000)


def make_mpc(tg, uo, **kw) -> PressureMPC:
    return PressureMPC(LUNG, DT, horizon=HORIZON, target=tg, u_out=uo, solve_budget=1e9, **kw)


class _Recorder:
    """Runs the MPC and records the QP data of every inspiratory step."""

    def __init__(self, mpc):
        self.mpc, self.v, self.p_lim, self.q0 = mpc, [], [], []

    def init(self, n):
        return self.mpc.init(n)

    def step(self, state, r, y, active):
        t, q_prev = state.t, state.q_prev.copy()
        u = self.mpc.step(state, r, y, active)
        act = np.flatnonzero(active)
        if act.size:
            v, p = self.mpc.qp_inputs(state.obs.z, q_prev, t, np.asarray(r, float), act)
            self.v.append(v[0])
            self.p_lim.append(p[0])
        return u


def record(n_breaths: int):
    """Closed-loop QP data: ``(tg, uo, v (n, nv), p_lim (n,))``."""
    tg, uo = breath_train([PIPS[i % 3] for i in range(n_breaths)], DT)
    rec = _Recorder(make_mpc(tg, uo))
    simulate_closed_loop(LUNG, rec, tg, uo, DT)
    return tg, uo, np.array(rec.v), np.array(rec.p_lim)


def _per_step(fn, items) -> np.ndarray:
    out = np.empty(len(items))
    for k, it in enumerate(items):
        t0 = time.perf_counter()
        fn(it)
        out[k] = time.perf_counter() - t0
    return out


class OSQPFloor:
    """Bare ``update`` + ``solve`` of the same QP (vectors precomputed)."""

    def __init__(self, qp, v, p_lim, settings=None):
        self.qp = qp
        nx = qp.nx
        self.vecs = [qp.vectors(vi[:nx], vi[nx], vi[nx + 1:], pi) for vi, pi in zip(v, p_lim)]
        self.solver = qp.new_solver() if settings is None else _solver(qp, settings)

    def solve(self, k):
        q, lo, hi = self.vecs[k]
        self.solver.update(q=q, l=lo, u=hi)
        return self.solver.solve(raise_error=False)

    def first_move(self, k) -> float:
        return float(self.solve(k).x[self.qp.iu0])


def _solver(qp, settings):
    import osqp

    s = osqp.OSQP()
    s.setup(qp.P, qp._q_base.copy(), qp.Acon, qp._l_base.copy(), qp._u_base.copy(),
            **{**qp.osqp_settings, **settings})
    return s


def _rho_window(qp, vi):
    """Deviation-form reference window (N,) and disturbance w - q_rest of a recorded step."""
    wd = vi[qp.nx] - qp.q_rest
    return vi[qp.nx + 1:] - qp.P0 - qp.D * wd, wd


def _x0_scaled(qp, vi):
    return np.r_[qp.T * vi[:qp.nl], vi[qp.nl]]


class DoMPC:
    """do-mpc's MPC (IPOPT) on the same QP."""

    def __init__(self, qp, v, p_lim):
        import casadi as ca
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc

        self.qp, self.v, self.p_lim = qp, v, p_lim
        nx, nl, N = qp.nx, qp.nl, qp.N
        wts = qp.weights
        model = do_mpc.model.Model("discrete")
        x = model.set_variable("_x", "x", shape=(nx, 1))
        q = model.set_variable("_u", "q")
        rho = model.set_variable("_tvp", "rho")
        rho_end = model.set_variable("_tvp", "rho_end")
        wd = model.set_variable("_tvp", "w")
        plim = model.set_variable("_tvp", "plim")          # p_limit - P0 - D w
        bw = np.r_[qp.Bl, 0.0]
        model.set_rhs("x", ca.DM(qp.A) @ x + ca.DM(qp.B) @ q + ca.DM(bw) * wd)
        model.setup()
        mpc = do_mpc.controller.MPC(model)
        mpc.settings.n_horizon = N
        mpc.settings.t_step = DT
        mpc.settings.store_full_solution = False
        mpc.settings.supress_ipopt_output()
        C = ca.DM(qp.Cbar[None, :])
        e = C @ x + qp.D * q - rho
        xs_w, xs_r = qp._ss_w[:nx], qp._ss_r[:nx]
        dx = x - (ca.DM(xs_w) * wd + ca.DM(xs_r) * rho_end)
        qs = qp._ss_w[nx] * wd + qp._ss_r[nx] * rho_end
        lterm = wts.pressure * e ** 2 + wts.flow_rate * (q - x[nl]) ** 2 + wts.flow * (q - qs) ** 2
        mterm = ca.mtimes([dx.T, ca.DM(qp.PN), dx])
        mpc.set_objective(lterm=lterm, mterm=mterm)
        mpc.set_rterm(q=0.0)
        lo, hi = qp.flow_bounds
        mpc.bounds["lower", "_u", "q"] = lo
        mpc.bounds["upper", "_u", "q"] = hi
        if np.isfinite(qp.rate_step):
            mpc.set_nl_cons("rate_up", q - x[nl], ub=qp.rate_step)
            mpc.set_nl_cons("rate_down", x[nl] - q, ub=qp.rate_step)
        mpc.set_nl_cons("pressure", C @ x + qp.D * q - plim, ub=0.0)
        tvp = mpc.get_tvp_template()
        self.k = 0

        def tvp_fun(t_now):
            vi = self.v[self.k]
            r, w = _rho_window(qp, vi)
            for j in range(N + 1):
                tvp["_tvp", j, "rho"] = r[min(j, N - 1)]
                tvp["_tvp", j, "rho_end"] = r[-1]
                tvp["_tvp", j, "w"] = w
                tvp["_tvp", j, "plim"] = self.p_lim[self.k] - qp.P0 - qp.D * w
            return tvp

        mpc.set_tvp_fun(tvp_fun)
        mpc.setup()
        mpc.x0 = _x0_scaled(qp, v[0])[:, None]
        mpc.set_initial_guess()
        self.mpc = mpc

    def first_move(self, k) -> float:
        self.k = k
        return float(np.asarray(self.mpc.make_step(_x0_scaled(self.qp, self.v[k])[:, None])).ravel()[0])


class ControlOptimal:
    """python-control's ``OptimalControlProblem`` (scipy SLSQP, shooting) on the same QP; states
    ``[x, w, k, 1]`` (disturbance, clock and a unit state make the problem linear time-invariant)."""

    def __init__(self, qp, v, p_lim):
        import control
        import control.optimal as opt
        from scipy.optimize import LinearConstraint

        self.qp, self.v, self.p_lim = qp, v, p_lim
        nx, nl, N = qp.nx, qp.nl, qp.N
        na = nx + 3
        A = np.zeros((na, na))
        A[:nx, :nx] = qp.A
        A[:nx, nx] = np.r_[qp.Bl, 0.0]
        A[nx, nx] = 1.0
        A[nx + 1, nx + 1] = A[nx + 1, nx + 2] = 1.0        # clock k+ = k + 1
        A[nx + 2, nx + 2] = 1.0
        B = np.zeros((na, 1))
        B[:nx, 0] = qp.B[:, 0]
        sys = control.ss(A, B, np.eye(na), np.zeros((na, 1)), DT)
        wts = qp.weights
        self.cur = {}
        cur = self.cur

        def cost(xa, u):
            k = min(int(round(xa[nx + 1])), N - 1)
            e = qp.Cbar @ xa[:nx] + qp.D * u[0] - cur["rho"][k]
            return wts.pressure * e * e + wts.flow_rate * (u[0] - xa[nl]) ** 2 + wts.flow * (u[0] - cur["qs"]) ** 2

        def terminal(xa, u):
            d = xa[:nx] - cur["xs"]
            return d @ qp.PN @ d

        lo, hi = qp.flow_bounds
        cons = [opt.input_range_constraint(sys, [lo], [hi])]
        if np.isfinite(qp.rate_step):
            row = np.zeros((1, na + 1))
            row[0, nl], row[0, na] = -1.0, 1.0
            cons.append((LinearConstraint, row, [-qp.rate_step], [qp.rate_step]))
        prow = np.zeros((1, na + 1))
        prow[0, :nx] = qp.Cbar
        prow[0, nx] = qp.D
        prow[0, na] = qp.D
        self.prow = prow
        self.cons = cons
        self.ocp = lambda c: opt.OptimalControlProblem(sys, np.arange(N + 1) * DT, cost, c, terminal_cost=terminal)
        self.guess = None

    def first_move(self, k) -> float:
        from scipy.optimize import LinearConstraint

        qp = self.qp
        vi = self.v[k]
        rho, w = _rho_window(qp, vi)
        self.cur["rho"] = rho
        xs = qp.steady_state(rho[-1], w)
        self.cur["xs"], self.cur["qs"] = xs[:qp.nx], xs[qp.nx]
        # the pressure limit of this step (a linear constraint with this step's bound)
        cons = self.cons + [(LinearConstraint, self.prow, [-np.inf], [self.p_lim[k] - qp.P0])]
        ocp = self.ocp(cons)
        x0 = np.r_[_x0_scaled(qp, vi), w, 0.0, 1.0]
        guess = self.guess if self.guess is not None else np.full((1, qp.N + 1), xs[qp.nx])
        res = ocp.compute_trajectory(x0, initial_guess=guess, print_summary=False)
        u = np.asarray(res.inputs)
        self.guess = np.c_[u[:, 1:], u[:, -1:]]          # warm start: shifted by one sample
        return float(u[0, 0])


def have_do_mpc() -> bool:
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            import do_mpc  # noqa: F401
    except ImportError:
        return False
    return True


def summary(per_rep: list[np.ndarray]) -> dict:
    """Per-repetition median and p99 (ms), and their min and median over the repetitions."""
    med = [float(np.median(t)) * 1e3 for t in per_rep]
    p99 = [float(np.percentile(t, 99)) * 1e3 for t in per_rep]
    return {"median_ms": {"min": min(med), "median": statistics.median(med)},
            "p99_ms": {"min": min(p99), "median": statistics.median(p99)},
            "per_rep_median_ms": med, "steps_per_rep": int(len(per_rep[0]))}


def compare(n_breaths: int = 6, reps: int = 5, ocp_steps: int = OCP_STEPS) -> dict:
    """Every contender, interleaved over ``reps`` repetitions; returns the summaries, the first-move
    checks, the fast-path fraction and the load average."""
    load0 = os.getloadavg()
    tg, uo, v, p_lim = record(n_breaths)
    qp = make_mpc(tg, uo).qp
    n = len(v)
    idx = list(range(n))
    floor = OSQPFloor(qp, v, p_lim)
    tight = OSQPFloor(qp, v, p_lim, TIGHT)
    q_ref = np.array([tight.first_move(k) for k in idx])
    peers = {"OSQP minimal (update + solve)": floor}
    if have_do_mpc():
        peers["do-mpc (IPOPT)"] = DoMPC(qp, v, p_lim)
    ocp = ControlOptimal(qp, v, p_lim) if ocp_steps else None
    checks = {}
    # warm-ups (and the same-problem checks: first moves against tight OSQP)
    checks["affine map (where exact)"] = float(np.max(np.abs(
        np.where(qp.unconstrained(v, p_lim)[1], qp.unconstrained(v, p_lim)[0], q_ref) - q_ref)))
    for name, peer in peers.items():
        checks[name] = float(np.max(np.abs([peer.first_move(k) - q_ref[k] for k in idx])))
    if ocp is not None:
        checks["control.optimal (warm)"] = float(np.max(np.abs([ocp.first_move(k) - q_ref[k]
                                                                for k in range(ocp_steps + 1)])))
    times = {"ventctl whole step": [], "affine map": [], **{k: [] for k in peers}}
    if ocp is not None:
        times["control.optimal (warm)"] = []
    fast = []
    one = np.empty(1)
    for _ in range(reps):
        mpc = make_mpc(tg, uo)
        simulate_closed_loop(LUNG, mpc, tg, uo, DT)
        st = mpc.stats()
        times["ventctl whole step"].append(np.asarray(st.step_times))
        fast.append(st.fast_fraction)

        def affine(k):
            one[0] = p_lim[k]
            return qp.unconstrained(v[k:k + 1], one)

        times["affine map"].append(_per_step(affine, idx))
        for name, peer in peers.items():
            times[name].append(_per_step(peer.solve if name.startswith("OSQP") else peer.first_move, idx))
        if ocp is not None:
            ocp.first_move(0)                      # warm start from the step before the timed ones
            times["control.optimal (warm)"].append(_per_step(ocp.first_move, range(1, ocp_steps + 1)))
    return {"summary": {k: summary(t) for k, t in times.items()}, "first_move_max_diff_Lps": checks,
            "fast_fraction": fast, "steps": n, "reps": reps, "load_average": [load0, os.getloadavg()],
            "do_mpc": have_do_mpc()}
