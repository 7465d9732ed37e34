"""MPC per-step time against the horizon (10, 30, 100; the sparse formulation should grow about
linearly), and OSQP against python-control's own MPC machinery (``control.optimal.solve_ocp``, scipy
SLSQP) as the reference peer on the same QP (single compartment R20/C20 + previous-flow state).

The peer problem drops the rate and pressure limits (inactive at this state) and keeps the flow
bounds, the stage cost and the DARE terminal cost, so both solve the same convex problem; their first
moves are compared as a check.
"""

from __future__ import annotations

import time

import control
import control.optimal as opt
import numpy as np

from bench.common import Result, timed
from ventctl.control.compare import breath_train
from ventctl.control.mpc import PressureMPC, TrackingQP
from ventctl.physics.lung import SingleCompartment
from ventctl.sim.closed_loop import simulate_closed_loop

DT = 0.03  # s
HORIZONS = (10, 30, 100)
LUNG = SingleCompartment(20.0, 20.0)


def step_times(horizon: int, n_breaths: int) -> np.ndarray:
    """Per-step controller times (ms) over a closed loop of ``n_breaths`` breaths."""
    tg, uo = breath_train([(15.0, 25.0, 35.0)[i % 3] for i in range(n_breaths)], DT)
    mpc = PressureMPC(LUNG, DT, horizon=horizon, target=tg, u_out=uo, solve_budget=1e9)
    simulate_closed_loop(LUNG, mpc, tg, uo, DT)
    return np.asarray(mpc.stats().step_times) * 1e3


def peer_problem(horizon: int, rho: float = 20.0):
    """The same QP for OSQP (TrackingQP) and for control.optimal; returns (osqp_solve, ocp_solve)."""
    qp = TrackingQP(LUNG, DT, horizon, rate_limit=None, flow_bounds=(0.0, 1.72))
    x0 = np.zeros(qp.nx)
    refs = np.full(horizon, rho + qp.P0)
    solver = qp.new_solver()
    sys = control.ss(qp.A, qp.B, np.eye(qp.nx), np.zeros((qp.nx, 1)), DT)
    xs = qp.steady_state(rho, 0.0)
    wp, wdq = qp.weights.pressure, qp.weights.flow_rate
    nl = qp.nl

    def cost(x, u):
        e = qp.Cbar @ x + qp.D * u[0] - rho
        return wp * e * e + wdq * (u[0] - x[nl]) ** 2

    def terminal(x, u):
        d = x - xs[:qp.nx]
        return d @ qp.PN @ d

    timepts = np.arange(horizon + 1) * DT
    cons = [opt.input_range_constraint(sys, [0.0], [1.72])]

    def solve_osqp():
        return qp.solve(solver, x0, 0.0, refs).q0

    def solve_ocp():
        res = opt.solve_ocp(sys, timepts, x0, cost, cons, terminal_cost=terminal,
                            initial_guess=np.full((1, horizon + 1), xs[qp.nx]), print_summary=False)
        return float(res.inputs[0, 0])

    return solve_osqp, solve_ocp


def run(quick: bool = False) -> list[Result]:
    out = []
    medians = {}
    for N in HORIZONS if not quick else (10, 30):
        st = step_times(N, 1 if quick else 6)
        medians[N] = float(np.median(st))
        out.append(Result(f"mpc per-step time, horizon {N}", medians[N], "ms", target="(scaling)",
                          extra={"p99_ms": float(np.percentile(st, 99)), "steps": int(st.size)}))
    Ns = np.array(sorted(medians))
    slope = float(np.polyfit(np.log(Ns), np.log([medians[n] for n in Ns]), 1)[0])
    out.append(Result("mpc per-step time growth exponent vs horizon", slope, "1", target="<= 1 (linear)",
                      met=None if quick else slope <= 1.1))
    s_osqp, s_ocp = peer_problem(10 if quick else 30)
    t_osqp = timed(s_osqp, repeats=5)
    t0 = time.perf_counter()
    u_ocp = s_ocp()
    t_ocp = time.perf_counter() - t0
    u_osqp = s_osqp()
    out.append(Result(f"mpc solve, horizon {10 if quick else 30}: OSQP vs control.optimal (scipy)", t_osqp * 1e3, "ms",
                      target="(peer)", baseline=t_ocp * 1e3, baseline_name="control.optimal.solve_ocp",
                      ratio=t_ocp / t_osqp, extra={"first_move_osqp_Lps": u_osqp, "first_move_ocp_Lps": u_ocp}))
    return out
