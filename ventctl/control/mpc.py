"""Linear MPC on OSQP for airway-pressure tracking: constrained, offset-free, with a PID fallback.

Design
------
**Flow as the decision variable (feed-forward linearisation of the valve).** The tanh valve's
small-signal gain varies by more than 100x over its range (almost closed below 25 %, 0.09 L/s per %
at 43 %, saturated above 53 %), so a model linear in ``u_in`` is only valid near one operating point
and would have to be re-linearised or scheduled along the breath. Instead the MPC decides the valve
*flow* ``q`` (L/s) and maps it to a command with the valve's inverse characteristic,
``u_in = valve.inverse(q)``. The plant seen by the MPC (valve inverse -> valve -> lung) is then linear
in ``q`` with gain 1 everywhere the valve is not saturated, and the valve's range becomes the flow
bounds ``[valve.flow(0), valve.flow(100)]``. A valve-calibration error becomes a flow error, which the
disturbance observer absorbs (:mod:`ventctl.control.observer`).

**Prediction model.** The controller's lung model (any linear lung with ``to_ss()``: flow L/s ->
pressure - P0 cmH2O; a :class:`~ventctl.physics.lung.SingleCompartment` or a two-compartment model),
discretised at the control period with the flow held over each sample (``control.c2d``, zoh), plus a
state holding the previous flow (for the rate limit and the rate penalty)::

    x = [x_lung, q_prev],   x+ = Abar x + Bbar q + cbar(w),   p = Cbar x + D (q + w) + P0

with ``w`` the observer's input-disturbance estimate (L/s), a known constant over the horizon.

**Cost** over the horizon k = 0..N-1 (the reference is the breath's target over the horizon: the
MPC knows the future target; beyond the end of inspiration the last inspiratory target is held)::

    J = sum_k  w_p (p_k - r_k)^2 + w_dq (q_k - q_{k-1})^2 + w_q (q_k - q_s)^2 + w_s1 s_k + w_s2 s_k^2
        + (x_N - x_s)' P_N (x_N - x_s)

with ``(x_s, q_s)`` the steady state that holds the final reference under the disturbance, and the
terminal weight ``P_N`` the solution of the DARE of the same stage cost (``control.dare``), so that
without active constraints the MPC *is* the infinite-horizon LQ regulator (tested against
``control.dlqr``).

**Constraints**: flow bounds (= 0 <= u_in <= 100), flow rate ``|q_k - q_{k-1}| <= rate_limit dt``, and
the airway-pressure limit ``p_k <= p_limit`` (the breath's PIP + margin, optionally capped by an
absolute ceiling), softened by a slack ``s_k >= 0`` with an exact (linear) penalty: it holds whenever
it can, and the QP stays feasible when it cannot (a measured pressure already above the limit in
inspiration cannot be lowered by an inflow-only valve).

**Sparse OSQP formulation** (states and inputs both variables, as in OSQP's MPC example): the QP
matrices are set up once per loop; each step changes only ``q``, ``l`` and ``u``
(``OSQP.update``) and warm-starts from the previous solution.

**Exact unconstrained fast path.** With the slacks fixed at zero and the inequality constraints
dropped, the QP is an equality-constrained quadratic programme whose minimiser (states, flows) is
an affine function of ``v = [x0, w, r_0..r_{N-1}]``; :class:`TrackingQP` solves its KKT system once
(from the same matrices and vectors OSQP gets, so it is the same problem) and keeps the affine map of
every inequality row (flow bounds, rate limits, pressure limits over the horizon) evaluated at that
minimiser. Each step costs one small matrix-vector product per loop. When every row holds, the
point is the QP's optimum, exactly: for any feasible ``(X, U, S)`` the cost is
``J(X, U) + sum(w_s1 s + w_s2 s^2) >= J(X, U) >= J(X*, U*)`` (the slack cost is >= 0 on ``S >= 0``
and ``J(X*, U*)`` is the minimum of ``J`` under the dynamics alone), and ``(X*, U*, S = 0)`` is feasible
and attains that bound; the QP is strictly convex (the condensed Hessian in the flows is positive
definite, checked at set-up, and ``w_s2 > 0``), so that minimiser is unique. Only when some row is
violated is OSQP solved (warm-started from its own last solution). :class:`MPCStats` counts both.

**Robustness.** Every solve's status is checked; a solve that is not ``solved`` (or ``solved
inaccurate``), returns a non-finite move, or exceeds the time budget is replaced by the fallback PID's
output for that step and counted (:class:`MPCStats`). The PID's state must be current when it is
needed: its inputs ``(r, y, active)`` are kept and it is run over them, in order, when a step falls
back, when no loop is in inspiration, or every :data:`PID_CATCH_UP_STEPS` steps (the same outputs and
state as running it at every step, tested; it costs an inspiratory step nothing).

**Batch.** The fast path is one matrix product for all active loops. One OSQP problem per loop, solved
in a Python loop over the loops whose fast path is not exact. This
costs the Python overhead of one ``update`` + ``solve`` per loop and step (roughly half of the ~0.12 ms
a warm-started solve takes here); for the comparison (one loop per lung setting) that is fine. One
block-diagonal QP over 9 loops was measured at 0.21 ms per step against 0.35 ms for 9 separate
solves (warm-started on unchanged data, so both optimistic), but it couples the loops: the
termination criterion is global (the slowest loop sets the iterations of all) and a failure makes
every loop fall back. Per-loop problems keep the fallback per loop.

Units: pressure cmH2O, flow L/s, u_in %, time s.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np

from ventctl.control.observer import DisturbanceObserver, ObserverState, ObserverTuning
from ventctl.control.pid import PID, PIDState
from ventctl.errors import ControllerError, SpecError
from ventctl.lazy import lazy_module
from ventctl.physics.valve import U_MAX_PCT, U_MIN_PCT, TanhValve
from ventctl.sim.openloop import R_EXHALE_DEFAULT

control = lazy_module("control")
osqp = lazy_module("osqp")
sp = lazy_module("scipy.sparse")

#: default prediction horizon, samples
HORIZON_DEFAULT = 30
#: default limit on the rate of change of the valve flow, (L/s)/s
FLOW_RATE_LIMIT_LPS_PER_S = 40.0
#: default hard pressure limit above the breath's PIP, cmH2O
PRESSURE_MARGIN_CMH2O = 2.0
#: default PEEP when neither a target nor a PEEP is given, cmH2O
PEEP_DEFAULT_CMH2O = 5.0
#: fraction of the sample period a solve may take before its result is discarded
SOLVE_BUDGET_FRACTION = 0.5
#: OSQP settings used unless overridden (tolerances tighter than OSQP's default 1e-3: pressures of
#: tens of cmH2O should be tracked to well below 0.1 cmH2O)
OSQP_DEFAULTS = dict(verbose=False, warm_starting=True, polishing=False, eps_abs=1e-4, eps_rel=1e-4,
                     max_iter=4000, check_termination=5, rho=0.01, adaptive_rho_interval=10)
#: OSQP statuses whose solution is used
ACCEPTED_STATUSES = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)
#: fallback PID gains (a moderate PI on u_in %, with the valve's cracking command as bias), used when
#: no fallback controller is given: kp %/cmH2O, ki %/(cmH2O s), bias %
FALLBACK_KP, FALLBACK_KI, FALLBACK_BIAS_PCT = 2.0, 20.0, 30.0
#: most steps the fallback PID may lag behind before it is brought up to date (bounds the cost of a
#: fallback step: it replays at most this many PID steps)
PID_CATCH_UP_STEPS = 64
#: largest difference between the loop's target and the target the MPC was given, cmH2O
TARGET_TOL_CMH2O = 1e-6


@dataclass(frozen=True)
class MPCWeights:
    """Stage-cost weights (relative; only their ratios matter).

    Attributes
    ----------
    pressure : float
        On the squared tracking error, 1/cmH2O^2.
    flow_rate : float
        On the squared flow change per sample, 1/(L/s)^2.
    flow : float
        On the squared deviation of the flow from its steady-state value, 1/(L/s)^2.
    slack_linear : float
        Exact (L1) penalty of a pressure-limit violation, 1/cmH2O: large, so that the limit is hard
        whenever it can be met.
    slack_quadratic : float
        Quadratic penalty of a violation, 1/cmH2O^2.
    """

    pressure: float = 1.0
    flow_rate: float = 50.0
    flow: float = 0.0
    slack_linear: float = 1e2
    slack_quadratic: float = 1e1


@dataclass(frozen=True)
class QPSolution:
    """One solve: the first move, the solver's status and effort.

    Attributes
    ----------
    q0 : float
        First valve flow of the plan, L/s (NaN when the solver gave none).
    status : osqp.SolverStatus
    iterations : int
    solve_time : float
        Wall time of ``update`` + ``solve``, s.
    x : ndarray
        Whole primal solution (states, flows, slacks).
    """

    q0: float
    status: osqp.SolverStatus
    iterations: int
    solve_time: float
    x: np.ndarray

    @property
    def ok(self) -> bool:
        """Usable: accepted status and a finite move."""
        return self.status in ACCEPTED_STATUSES and bool(np.isfinite(self.q0))


class TrackingQP:
    """The sparse MPC quadratic program of one loop, set up once, updated and solved each step.

    Parameters
    ----------
    lung
        Linear lung model of the controller (``to_ss()``, ``P0``).
    dt : float
        Sample period, s.
    horizon : int
        Prediction horizon N, samples.
    weights : MPCWeights
    flow_bounds : (float, float)
        Lower and upper valve flow, L/s (may be infinite).
    rate_limit : float or None
        Flow rate limit, (L/s)/s (None: no limit).
    terminal : {"dare", "none"}
        Terminal weight: the DARE solution of the stage cost, or none.
    osqp_settings : dict
        OSQP settings (merged over :data:`OSQP_DEFAULTS`).
    """

    def __init__(self, lung, dt: float, horizon: int = HORIZON_DEFAULT, weights: MPCWeights = MPCWeights(),
                 flow_bounds: tuple[float, float] = (0.0, np.inf), rate_limit: float | None = FLOW_RATE_LIMIT_LPS_PER_S,
                 terminal: str = "dare", osqp_settings: dict | None = None):
        if horizon < 1:
            raise ControllerError(f"horizon must be >= 1 sample, not {horizon}")
        self.N = N = int(horizon)
        self.dt = float(dt)
        self.weights = weights
        self.P0 = float(lung.P0)
        # a model's linear part is about its rest flow (G P0 for a leaky model): q enters as q - q_rest
        self.q_rest = float(lung.rest_flow()) if hasattr(lung, "rest_flow") else 0.0
        ld = control.c2d(lung.to_ss(), dt, method="zoh")
        Al, Bl, Cl, Dl = (np.asarray(m, dtype=float) for m in (ld.A, ld.B, ld.C, ld.D))
        if Bl.shape[1] != 1 or Cl.shape[0] != 1:
            raise ControllerError("the lung model must have one input (flow) and one output (pressure)")
        nl = Al.shape[0]
        self.nl = nl
        # scale the lung states to pressure units (x~ = T x, T_i = |C_i|; e.g. V/C in cmH2O instead of
        # V in L): keeps the QP's entries of similar size, which OSQP's ADMM converges faster on
        c_abs = np.abs(Cl[0])
        tdiag = np.where(c_abs > 1e-9 * max(c_abs.max(), 1e-300), c_abs, 1.0)
        self.T = tdiag
        Al = (tdiag[:, None] * Al) / tdiag[None, :]
        Bl = tdiag[:, None] * Bl
        Cl = Cl / tdiag[None, :]
        self.nx = nx = nl + 1
        self.D = D = float(Dl[0, 0])
        self.Bl = Bl[:, 0]
        # x = [x_lung, q_prev]; u = q
        A = np.zeros((nx, nx))
        A[:nl, :nl] = Al
        B = np.zeros((nx, 1))
        B[:nl, 0] = Bl[:, 0]
        B[nl, 0] = 1.0
        Cb = np.zeros(nx)
        Cb[:nl] = Cl[0]
        e = np.zeros(nx)
        e[nl] = 1.0
        self.A, self.B, self.Cbar = A, B, Cb
        wp, wdq, wq = weights.pressure, weights.flow_rate, weights.flow
        # stage cost [x; u]' [[Q, S], [S', R]] [x; u] (deviation form)
        Q = wp * np.outer(Cb, Cb) + wdq * np.outer(e, e)
        S = (wp * Cb * D - wdq * e)[:, None]
        R = np.array([[wp * D * D + wdq + wq]])
        self.Q, self.S, self.R = Q, S, R
        if terminal == "dare":
            PN, _, _ = control.dare(A, B, Q, R, S)
            PN = np.asarray(PN, dtype=float)
            PN = 0.5 * (PN + PN.T)
        elif terminal == "none":
            PN = np.zeros((nx, nx))
        else:
            raise ControllerError(f"terminal must be 'dare' or 'none', not {terminal!r}")
        self.PN = PN
        # steady state (x_s, u_s) for output reference rho and disturbance w:
        # [[A - I, B], [Cbar, D]] [x_s; u_s] = [-Bl w; 0; rho]
        M = np.linalg.pinv(np.block([[A - np.eye(nx), B], [Cb[None, :], np.array([[D]])]]))
        self._ss_w = M[:, :nx] @ np.concatenate([-Bl[:, 0], [0.0]])
        self._ss_r = M[:, nx]

        nX = (N + 1) * nx
        self.nX, self.nz = nX, nX + 2 * N
        self.iu0 = nX
        # --- cost
        blocks = [sp.kron(sp.eye(N), sp.csc_matrix(Q)), sp.csc_matrix(PN)]
        Pxx = sp.block_diag(blocks)
        Pxu = sp.vstack([sp.kron(sp.eye(N), sp.csc_matrix(S)), sp.csc_matrix((nx, N))])
        Puu = sp.eye(N) * R[0, 0]
        Pss = sp.eye(N) * weights.slack_quadratic
        P = 2.0 * sp.bmat([[Pxx, Pxu, None], [Pxu.T, Puu, None], [None, None, Pss]])
        self.P = sp.triu(P, format="csc")
        q = np.zeros(self.nz)
        q[nX + N:] = weights.slack_linear
        self._q_base = q
        # --- constraints
        Ax = sp.kron(sp.eye(N + 1), -sp.eye(nx)) + sp.kron(sp.eye(N + 1, k=-1), sp.csc_matrix(A))
        Bu = sp.kron(sp.vstack([sp.csc_matrix((1, N)), sp.eye(N)]), sp.csc_matrix(B))
        Aeq = sp.hstack([Ax, Bu, sp.csc_matrix((nX, N))])
        Abnd = sp.hstack([sp.csc_matrix((N, nX)), sp.eye(N), sp.csc_matrix((N, N))])
        # rate: u_k - q_prev_k (q_prev_k is the last entry of x_k)
        Erate = sp.kron(sp.hstack([sp.eye(N), sp.csc_matrix((N, 1))]), sp.csc_matrix(-e[None, :]))
        Arate = sp.hstack([Erate, sp.eye(N), sp.csc_matrix((N, N))])
        Cp = sp.kron(sp.hstack([sp.eye(N), sp.csc_matrix((N, 1))]), sp.csc_matrix(Cb[None, :]))
        Apres = sp.hstack([Cp, D * sp.eye(N), -sp.eye(N)])
        Aslk = sp.hstack([sp.csc_matrix((N, nX + N)), sp.eye(N)])
        self.Acon = sp.vstack([Aeq, Abnd, Arate, Apres, Aslk], format="csc")
        self.flow_bounds = (float(flow_bounds[0]), float(flow_bounds[1]))
        dq = np.inf if rate_limit is None else float(rate_limit) * self.dt
        self.rate_step = dq
        lo = np.concatenate([np.zeros(nX), np.full(N, self.flow_bounds[0]), np.full(N, -dq),
                             np.full(N, -np.inf), np.zeros(N)])
        hi = np.concatenate([np.zeros(nX), np.full(N, self.flow_bounds[1]), np.full(N, dq),
                             np.full(N, np.inf), np.full(N, np.inf)])
        self._l_base, self._u_base = lo, hi
        self._ipres = slice(nX + 2 * N, nX + 3 * N)
        self.osqp_settings = {**OSQP_DEFAULTS, **(osqp_settings or {})}
        self._build_unconstrained()

    #: length of the fast path's input ``v = [x0 (nx), w, refs (N)]``
    @property
    def nv(self) -> int:
        return self.nx + 1 + self.N

    def _build_unconstrained(self) -> None:
        """The unconstrained optimum (slacks 0, only the dynamics) as an affine map of ``v``.

        Sets ``exact_fast_path`` (False when the condensed Hessian is not positive definite or a slack
        weight is negative: then the minimiser need not be unique or the slack need not be 0 at the
        optimum, and every step goes to OSQP), ``_g0`` (3N,) and ``_GvT`` (nv, 3N): the bound, rate and
        pressure rows of the constraint matrix at the minimiser, ``g = _g0 + v _GvT``, whose first
        entry (the first flow-bound row) is the first move ``q_0``. The pressure rows carry their
        disturbance-dependent bound (``p_k - P0 - D (w - q_rest) <= p_limit``), so that every row's
        bound is a constant but the pressure rows', ``p_limit`` itself.
        """
        N, nx, nX = self.N, self.nx, self.nX
        nxu = nX + N
        P = self.P[:nxu, :nxu]
        P = (P + P.T - sp.diags(P.diagonal())).toarray()
        Aeq = self.Acon[:nX, :nxu].toarray()
        # X = Gam U + (terms of x0, w): the dynamics determine the states from the flows
        Gam = np.vstack([-np.linalg.solve(Aeq[:, :nX], Aeq[:, nX:]), np.eye(N)])
        H = Gam.T @ P @ Gam
        try:
            np.linalg.cholesky(0.5 * (H + H.T))
            pd = True
        except np.linalg.LinAlgError:
            pd = False
        self.exact_fast_path = pd and self.weights.slack_linear >= 0.0 and self.weights.slack_quadratic > 0.0
        kkt = np.block([[P, Aeq.T], [Aeq, np.zeros((nX, nX))]])

        def rhs(v):
            q, lo, _ = self.vectors(v[:nx], v[nx], v[nx + 1:], np.inf)
            return np.concatenate([-q[:nxu], lo[:nX]])

        nv = self.nv
        r0 = rhs(np.zeros(nv))
        Rv = np.column_stack([rhs(e) - r0 for e in np.eye(nv)])     # vectors() is affine in v
        sol = np.linalg.solve(kkt, np.column_stack([r0, Rv]))[:nxu] if pd else np.zeros((nxu, nv + 1))
        Gin = self.Acon[nX:nX + 3 * N, :nxu].toarray()              # bound, rate, pressure rows (S = 0)
        g = Gin @ sol
        g[2 * N:, 0] += self.P0 - self.D * self.q_rest
        g[2 * N:, 1 + nx] += self.D
        self._g0, self._GvT = g[:, 0].copy(), np.ascontiguousarray(g[:, 1:].T)
        self._lo_in = np.concatenate([self._l_base[nX:nX + 2 * N], np.full(N, -np.inf)])
        self._hi_in = np.concatenate([self._u_base[nX:nX + 2 * N], np.zeros(N)])

    def unconstrained(self, v: np.ndarray, p_limit: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First moves of the unconstrained optimum for a batch, and whether it is the QP optimum.

        Parameters
        ----------
        v : ndarray (n, nv)
            Rows ``[x0 (nx: x_lung, q_prev L/s), w (L/s), refs (N, cmH2O)]``, the arguments of
            :meth:`solve` (x_lung in the lung's own units, about the rest state).
        p_limit : ndarray (n,)
            Pressure limits, cmH2O.

        Returns
        -------
        q0 : ndarray (n,)
            First valve flow of the unconstrained optimum, L/s.
        exact : ndarray of bool (n,)
            Every flow bound, rate limit and pressure limit over the horizon holds at that optimum
            (with zero slack), so that it is the QP's unique optimum (see the module docstring).
        """
        g = v @ self._GvT
        g += self._g0
        q0 = g[:, 0].copy()
        g[:, 2 * self.N:] -= p_limit[:, None]      # pressure rows: p_k <= p_limit
        ok = ((g >= self._lo_in) & (g <= self._hi_in)).all(axis=1)
        if not self.exact_fast_path:
            ok[:] = False
        return q0, ok

    def steady_state(self, rho: float, w: float) -> np.ndarray:
        """Steady state ``[x_s, q_s]`` (nx + 1,) holding the model output at ``rho`` (pressure - P0 -
        D w, cmH2O) under the input disturbance ``w`` (L/s, including ``-q_rest``)."""
        return self._ss_w * w + self._ss_r * rho

    def new_solver(self) -> osqp.OSQP:
        """A set-up OSQP solver for this QP (one per loop)."""
        s = osqp.OSQP()
        s.setup(self.P, self._q_base.copy(), self.Acon, self._l_base.copy(), self._u_base.copy(),
                **self.osqp_settings)
        return s

    def vectors(self, x0: np.ndarray, w: float, refs: np.ndarray, p_limit: float):
        """The QP's ``q``, ``l``, ``u`` for initial state ``x0`` = [x_lung, q_prev], disturbance ``w``
        (L/s), reference pressures ``refs`` (N,) cmH2O and pressure limit ``p_limit`` cmH2O."""
        N, nx, nX, wp, wq = self.N, self.nx, self.nX, self.weights.pressure, self.weights.flow
        w = w - self.q_rest
        rho = np.asarray(refs, dtype=float) - self.P0 - self.D * w
        xs = self.steady_state(rho[-1], w)
        q = self._q_base.copy()
        qX = q[:nX].reshape(N + 1, nx)
        qX[:N] = (-2.0 * wp) * rho[:, None] * self.Cbar[None, :]
        qX[N] = -2.0 * (self.PN @ xs[:nx])
        q[nX:nX + N] = (-2.0 * wp * self.D) * rho - 2.0 * wq * xs[nx]
        lo = self._l_base.copy()
        hi = self._u_base.copy()
        cbar = np.zeros(nx)
        cbar[:self.nl] = self.Bl * w
        eq = lo[:nX].reshape(N + 1, nx)
        x0 = np.asarray(x0, dtype=float)
        eq[0, :self.nl] = -self.T * x0[:self.nl]
        eq[0, self.nl:] = -x0[self.nl:]
        eq[1:] = -cbar
        hi[:nX] = lo[:nX]
        hi[self._ipres] = p_limit - self.P0 - self.D * w
        return q, lo, hi

    def solve(self, solver: osqp.OSQP, x0: np.ndarray, w: float, refs: np.ndarray, p_limit: float = np.inf) -> QPSolution:
        """Update ``solver`` with this step's data, solve (warm-started) and return the first move."""
        t0 = time.perf_counter()
        q, lo, hi = self.vectors(x0, w, refs, p_limit)
        solver.update(q=q, l=lo, u=hi)
        res = solver.solve(raise_error=False)
        el = time.perf_counter() - t0
        status = osqp.SolverStatus(res.info.status_val)
        x = np.array(res.x, dtype=float) if res.x is not None else np.full(self.nz, np.nan)
        return QPSolution(q0=float(x[self.iu0]), status=status, iterations=int(res.info.iter), solve_time=el, x=x)


@dataclass
class MPCState:
    """Per-loop state of :class:`PressureMPC` for a batch of ``n`` loops.

    Attributes
    ----------
    t : int
        Steps taken.
    obs : ObserverState
    pid : PIDState
        State of the fallback PID.
    solvers : list of osqp.OSQP
        One QP solver per loop.
    q_prev : ndarray (n,)
        Valve flow applied over the previous step, L/s (model valve).
    phase_prev : ndarray of int (n,)
        Phase of the previous step (0 inspiration, 1 expiration).
    fallbacks, solves, inaccurate : ndarray of int (n,)
        Steps on the fallback PID, OSQP solves, solves accepted with status "solved inaccurate".
    fast : ndarray of int (n,)
        Steps whose move is the unconstrained optimum (the exact fast path; no OSQP solve).
    pid_pending : list
        ``(r, y, active)`` of the steps the fallback PID has not run yet (it is brought up to date,
        exactly, when it is needed, when no loop is in inspiration, or after
        :data:`PID_CATCH_UP_STEPS` steps).
    reasons : dict
        Fallback count per reason (status name or "too_slow").
    solve_times, step_times, step_cpu_times, iterations : list
        Wall time of every ``update`` + ``solve`` (s), of every inspiratory ``step`` call (observer +
        PID + all solves of the batch, s), the thread CPU time of every such step (s; excludes time
        the thread was preempted), and OSQP iterations of every solve.
    """

    t: int
    obs: ObserverState
    pid: PIDState
    solvers: list
    q_prev: np.ndarray
    phase_prev: np.ndarray
    fallbacks: np.ndarray
    solves: np.ndarray
    inaccurate: np.ndarray
    fast: np.ndarray
    pid_pending: list = field(default_factory=list)
    reasons: dict = field(default_factory=dict)
    solve_times: list = field(default_factory=list)
    step_times: list = field(default_factory=list)
    step_cpu_times: list = field(default_factory=list)
    iterations: list = field(default_factory=list)


@dataclass(frozen=True)
class MPCStats:
    """What the MPC did over a run (result data; see :meth:`PressureMPC.stats`).

    Attributes
    ----------
    solves, fallbacks, inaccurate : ndarray of int (n,)
        Per loop: OSQP solves, steps that fell back to the PID, solves accepted as "solved inaccurate".
    reasons : dict
        Fallbacks per reason.
    solve_times, step_times : ndarray
        Per-solve (update + solve) and per-step (whole controller step) wall times, s.
    step_cpu_times : ndarray
        Per-step thread CPU time, s (the wall time less preemption by other processes).
    iterations : ndarray of int
        OSQP iterations per solve.
    fast : ndarray of int (n,)
        Per loop: steps that took the exact unconstrained fast path (no OSQP solve).
    """

    solves: np.ndarray
    fallbacks: np.ndarray
    inaccurate: np.ndarray
    reasons: dict
    solve_times: np.ndarray
    step_times: np.ndarray
    iterations: np.ndarray
    step_cpu_times: np.ndarray = field(default_factory=lambda: np.zeros(0))
    fast: np.ndarray = field(default_factory=lambda: np.zeros(0, dtype=np.int64))

    @property
    def fast_fraction(self) -> float:
        """Fraction of the inspiratory loop-steps that took the fast path (0 when there were none)."""
        n = int(np.sum(self.fast) + np.sum(self.solves))
        return float(np.sum(self.fast)) / n if n else 0.0

    def timing_summary(self) -> dict:
        """Median, p90, p99 and max of the per-step, per-step CPU and per-solve times, ms."""
        out = {}
        for name, v in (("step", self.step_times), ("step_cpu", self.step_cpu_times), ("solve", self.solve_times)):
            v = np.asarray(v) * 1e3
            out[name] = ({k: float(np.percentile(v, p)) for k, p in (("median", 50), ("p90", 90), ("p99", 99))}
                         | {"max": float(v.max()), "n": int(v.size)}) if v.size else {"n": 0}
        return out


class PressureMPC:
    """Offset-free linear MPC for pressure control, a controller for :func:`ventctl.sim.closed_loop.simulate_closed_loop`.

    Parameters
    ----------
    lung
        The controller's linear lung model (``to_ss()``, ``P0``, ``state_at_pressure``); it may differ
        from the simulated plant (model mismatch).
    dt : float
        Sample period, s.
    horizon : int
        Prediction horizon, samples.
    weights : MPCWeights
    valve
        Model of the inspiratory valve, used for its inverse (default :class:`TanhValve`).
    target, u_out : ndarray (n, n_steps), optional
        The loops' whole target pressure (cmH2O) and expiratory-valve state (0/1) trajectories, the
        same arrays given to the simulator: the MPC reads the future target over its horizon from
        them, counting its own steps (and checks at every step that the loop's target matches).
        Without them the current target is held over the horizon (no preview).
    peep : float or ndarray (n,), optional
        PEEP, cmH2O (default: the first target sample, else 5).
    r_exhale : float
        Exhalation-limb resistance the observer assumes, cmH2O/(L/s).
    pressure_margin : float
        Pressure limit above each breath's PIP (max target of its inspiration), cmH2O.
    pressure_ceiling : float, optional
        Absolute pressure limit, cmH2O (the lower of the two applies).
    rate_limit : float or None
        Valve-flow rate limit, (L/s)/s.
    observer : ObserverTuning
    fallback
        Controller with the PID interface used when a solve fails (default: a moderate PI).
    solve_budget : float, optional
        Wall time a solve may take, s (default: half the sample period); slower solves are discarded.
    terminal : {"dare", "none"}
    osqp_settings : dict, optional
        Overrides of :data:`OSQP_DEFAULTS` (e.g. ``max_iter=1`` to force failures).
    flow_bounds : (float, float), optional
        Override of the valve-flow bounds, L/s (default: the valve's flow at 0 % and at 100 %).
    fast_path : bool
        Use the exact unconstrained fast path (default); False solves every step with OSQP.
    """

    name = "mpc"

    def __init__(self, lung, dt: float, *, horizon: int = HORIZON_DEFAULT, weights: MPCWeights = MPCWeights(),
                 valve=None, target: np.ndarray | None = None, u_out: np.ndarray | None = None,
                 peep=None, r_exhale: float = R_EXHALE_DEFAULT, pressure_margin: float = PRESSURE_MARGIN_CMH2O,
                 pressure_ceiling: float | None = None, rate_limit: float | None = FLOW_RATE_LIMIT_LPS_PER_S,
                 observer: ObserverTuning = ObserverTuning(), fallback=None, solve_budget: float | None = None,
                 terminal: str = "dare", osqp_settings: dict | None = None,
                 flow_bounds: tuple[float, float] | None = None, fast_path: bool = True):
        delay = float(getattr(lung, "delay", 0.0) or 0.0)
        if delay > 0.0:
            # the prediction model and the observer share the lung's states; a delay's states (exact on
            # the sample grid) are not in the observer yet
            raise ControllerError(f"controller mpc: the lung model {lung.name} has a sensor delay of "
                                  f"{1e3 * delay:.3g} ms, which the MPC's prediction model does not represent; "
                                  f"use a pid or scheduled_pid controller, or a lung without sensor_delay")
        self.lung = lung
        self.fast_path = bool(fast_path)
        self.dt = float(dt)
        self.valve = valve or TanhValve()
        if flow_bounds is None:
            flow_bounds = (float(self.valve.flow(U_MIN_PCT)), float(self.valve.flow(U_MAX_PCT)))
        self.qp = TrackingQP(lung, dt, horizon, weights, flow_bounds, rate_limit, terminal, osqp_settings)
        self.horizon = self.qp.N
        self.pressure_margin = float(pressure_margin)
        self.pressure_ceiling = np.inf if pressure_ceiling is None else float(pressure_ceiling)
        self.solve_budget = SOLVE_BUDGET_FRACTION * self.dt if solve_budget is None else float(solve_budget)
        if "time_limit" not in (osqp_settings or {}):
            self.qp.osqp_settings["time_limit"] = self.solve_budget
        self.fallback = fallback or PID(kp=FALLBACK_KP, ki=FALLBACK_KI, kd=0.0, dt=self.dt, bias=FALLBACK_BIAS_PCT)
        self._set_target(target, u_out)
        if peep is None:
            peep = self._target[:, 0] if self._target is not None else PEEP_DEFAULT_CMH2O
        self.observer = DisturbanceObserver(lung, dt, peep, r_exhale, observer)
        # the observer holds the lung's own states; the QP's linear model is about the rest state at P0
        self._x_rest = self.observer.rest_state(float(lung.P0))[0]
        self.last_state: MPCState | None = None

    def _set_target(self, target, u_out) -> None:
        if target is None:
            self._target = None
            return
        target = np.atleast_2d(np.asarray(target, dtype=float))
        active = (np.ones_like(target, bool) if u_out is None
                  else np.atleast_2d(np.asarray(u_out, dtype=float)) < 0.5)
        if active.shape != target.shape:
            raise ControllerError(f"u_out shape {active.shape} does not match target shape {target.shape}")
        nb, nt = target.shape
        # per step: end (exclusive) of the inspiration it belongs to, and that inspiration's PIP
        seg_end = np.full((nb, nt), nt, dtype=np.int64)
        seg_pip = target.copy()
        for b in range(nb):
            a = active[b]
            starts = np.flatnonzero(a & ~np.r_[False, a[:-1]])
            stops = np.flatnonzero(a & ~np.r_[a[1:], False]) + 1
            for s0, s1 in zip(starts, stops):
                seg_end[b, s0:s1] = s1
                seg_pip[b, s0:s1] = target[b, s0:s1].max()
        self._target, self._seg_last = target, seg_end - 1
        self._p_limit = np.minimum(self.pressure_ceiling, seg_pip + self.pressure_margin)
        self._k = np.arange(self.horizon)

    def to_nlsys(self, name: str = "mpc"):
        """This MPC (one loop) as a discrete ``control.nlsys`` (:func:`ventctl.control.systems.mpc_nlsys`)."""
        from ventctl.control.systems import mpc_nlsys

        return mpc_nlsys(self, name)

    def init(self, n: int) -> MPCState:
        """Fresh state for ``n`` loops (sets up one OSQP solver per loop)."""
        if self._target is not None and self._target.shape[0] != n:
            raise ControllerError(f"the MPC holds targets of {self._target.shape[0]} loops, the simulation runs {n}")
        z = np.zeros(n, dtype=np.int64)
        st = MPCState(t=0, obs=self.observer.init(n), pid=self.fallback.init(n),
                      solvers=[self.qp.new_solver() for _ in range(n)], q_prev=np.zeros(n),
                      phase_prev=np.ones(n, dtype=np.int64), fallbacks=z.copy(), solves=z.copy(), inaccurate=z.copy(),
                      fast=z.copy())
        self.last_state = st
        return st

    def qp_inputs(self, z: np.ndarray, q_prev: np.ndarray, t: int, r: np.ndarray,
                  act: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The QP data of the loops ``act`` at step ``t``, from the observer's estimate ``z`` (n, nl + 1)
        of that step, the flows ``q_prev`` (n,) L/s applied over the previous step and the targets ``r``
        (n,) cmH2O.

        Returns
        -------
        v : ndarray (len(act), nv)
            Rows ``[x_lung - x_rest, q_prev (L/s), w (L/s), refs (N, cmH2O)]``: the initial state, the
            disturbance estimate and the reference over the horizon (see :meth:`TrackingQP.unconstrained`).
        p_limit : ndarray (len(act),)
            Pressure limits, cmH2O.
        """
        qp = self.qp
        nl, nx = qp.nl, qp.nx
        every = act.size == len(z)
        if not every:
            z, q_prev = z[act], q_prev[act]
        v = np.empty((act.size, qp.nv))
        v[:, :nl] = z[:, :nl] - self._x_rest
        v[:, nl] = q_prev
        v[:, nx] = z[:, nl]
        if self._target is None:
            ra = r[act]
            v[:, nx + 1:] = ra[:, None]
            return v, np.minimum(self.pressure_ceiling, ra + self.pressure_margin)
        if act.size == 1:
            i = act[0]
            last = self._seg_last[i, t]
            if t + self.horizon - 1 <= last:               # the window lies inside the inspiration
                v[0, nx + 1:] = self._target[i, t:t + self.horizon]
            else:
                v[0, nx + 1:] = self._target[i, np.minimum(t + self._k, last)]
        else:
            idx = np.minimum(t + self._k, self._seg_last[act, t][:, None])
            v[:, nx + 1:] = self._target[act[:, None], idx]
        return v, self._p_limit[act, t]

    def _solve_osqp(self, state: MPCState, act, v, p_lim, ok, q0) -> list:
        """OSQP for the loops ``act[j]`` with ``ok[j]`` False: writes their moves into ``q0``, counts the
        solves; returns the indices j whose solve is unusable (failed or too slow: fallback)."""
        qp, nx = self.qp, self.qp.nx
        fell = []
        for j in np.flatnonzero(~ok):
            i = act[j]
            sol = qp.solve(state.solvers[i], v[j, :nx], v[j, nx], v[j, nx + 1:], p_lim[j])
            state.solves[i] += 1
            state.solve_times.append(sol.solve_time)
            state.iterations.append(sol.iterations)
            reason = None
            if not sol.ok:
                reason = sol.status.name
            elif sol.solve_time > self.solve_budget:
                reason = "too_slow"
            if reason is None:
                q0[j] = sol.q0
                if sol.status != osqp.SolverStatus.OSQP_SOLVED:
                    state.inaccurate[i] += 1
            else:
                fell.append(j)
                state.fallbacks[i] += 1
                state.reasons[reason] = state.reasons.get(reason, 0) + 1
        return fell

    def _pid_catch_up(self, state: MPCState) -> np.ndarray | None:
        """Run the fallback PID over its pending steps (in order: exactly what running it at every step
        gives); returns its output of the last of them (None if none was pending)."""
        u = None
        for r, y, active in state.pid_pending:
            u = self.fallback.step(state.pid, r, y, active)
        state.pid_pending.clear()
        return u

    def step(self, state: MPCState, r: np.ndarray, y: np.ndarray, active: np.ndarray) -> np.ndarray:
        """One control step for every loop; returns u_in (%).

        Parameters
        ----------
        r, y : ndarray (n,)
            Target and measured airway pressure (measured over the previous step), cmH2O.
        active : ndarray of bool (n,)
            Inspiration. Inactive loops output 0 (the expiratory valve is open) and only their
            observer runs.
        """
        c0 = time.thread_time()          # (a system call of a few us: outside the wall-time window)
        t0 = time.perf_counter()
        t = state.t
        r = np.array(r, dtype=float)
        if self._target is not None:
            if t >= self._target.shape[1] or ((self._target[:, t] != r).any()
                                              and np.abs(self._target[:, t] - r).max() > TARGET_TOL_CMH2O):
                raise ControllerError(f"step {t}: the loop's target does not match the target the MPC was given "
                                 "(give the MPC the same target array, and a fresh init() per run)")
        y = np.array(y, dtype=float)
        active = np.array(active, dtype=bool)
        z = self.observer.update(state.obs, y, state.q_prev, state.phase_prev)
        # the fallback PID lags behind (its steps are replayed when its output is needed)
        state.pid_pending.append((r, y, active))
        act = np.flatnonzero(active)
        u = np.zeros(r.size)
        if act.size:
            qp = self.qp
            v, p_lim = self.qp_inputs(z, state.q_prev, t, r, act)
            if self.fast_path:
                q0, ok = qp.unconstrained(v, p_lim)
                state.fast[act] += ok
            else:
                q0, ok = np.empty(act.size), np.zeros(act.size, bool)
            fell = [] if ok.all() else self._solve_osqp(state, act, v, p_lim, ok, q0)
            lo, hi = qp.flow_bounds
            if fell:
                q0[fell] = lo
            u[act] = self.valve.inverse(np.minimum(np.maximum(q0, lo), hi))
            if fell:
                u_pid = self._pid_catch_up(state)
                u[act[fell]] = u_pid[act[fell]]
        if not act.size or len(state.pid_pending) >= PID_CATCH_UP_STEPS:
            self._pid_catch_up(state)
        np.minimum(np.maximum(u, U_MIN_PCT, out=u), U_MAX_PCT, out=u)
        state.q_prev = np.asarray(self.valve.flow(u), dtype=float)
        state.phase_prev = np.where(active, 0, 1)
        state.t = t + 1
        if act.size:
            wall = time.perf_counter() - t0
            state.step_cpu_times.append(time.thread_time() - c0)
            state.step_times.append(wall)
        return u

    def stats(self, state: MPCState | None = None) -> MPCStats:
        """Counts and timings of a run (default: of the last ``init``)."""
        st = state or self.last_state
        if st is None:
            raise ControllerError("the MPC has not been run (no init yet)")
        return MPCStats(solves=st.solves.copy(), fallbacks=st.fallbacks.copy(), inaccurate=st.inaccurate.copy(),
                        reasons=dict(st.reasons), solve_times=np.asarray(st.solve_times),
                        step_times=np.asarray(st.step_times), iterations=np.asarray(st.iterations, dtype=int),
                        step_cpu_times=np.asarray(st.step_cpu_times), fast=st.fast.copy())


#: keys ``mpc_from_config`` accepts, and the constructor argument each maps to
_CONFIG_KEYS = {"type", "horizon", "weights", "pressure_margin", "pressure_ceiling", "rate_limit", "observer",
                "solve_budget", "terminal", "osqp", "r_exhale", "peep"}


def mpc_from_config(lung, dt: float, config: dict, *, target=None, u_out=None, valve=None, fallback=None) -> PressureMPC:
    """Build a :class:`PressureMPC` from a controller spec such as
    ``{type: mpc, horizon: 30, weights: {pressure: 1, flow_rate: 20}}``.

    Keys (all optional but ``type``): ``horizon`` (samples), ``weights`` (fields of :class:`MPCWeights`),
    ``pressure_margin`` (cmH2O), ``pressure_ceiling`` (cmH2O), ``rate_limit`` ((L/s)/s or null),
    ``observer`` (fields of :class:`ObserverTuning`), ``solve_budget`` (s), ``terminal`` ("dare" or
    "none"), ``osqp`` (solver settings), ``r_exhale`` (cmH2O/(L/s)), ``peep`` (cmH2O).
    Raises :class:`~ventctl.errors.SpecError` naming the bad field.
    """
    if not isinstance(config, dict):
        raise SpecError(f"controller: expected a mapping, got {type(config).__name__}")
    if config.get("type", "mpc") != "mpc":
        raise SpecError(f"controller.type: expected 'mpc', got {config.get('type')!r}")
    unknown = sorted(set(config) - _CONFIG_KEYS)
    if unknown:
        raise SpecError(f"controller: unknown key(s) {unknown}; valid: {sorted(_CONFIG_KEYS)}")

    def sub(key, cls):
        d = config.get(key) or {}
        if not isinstance(d, dict):
            raise SpecError(f"controller.{key}: expected a mapping")
        valid = set(cls.__dataclass_fields__)
        bad = sorted(set(d) - valid)
        if bad:
            raise SpecError(f"controller.{key}: unknown field(s) {bad}; valid: {sorted(valid)}")
        for k, v in d.items():
            if not isinstance(v, (int, float)) or isinstance(v, bool) or not np.isfinite(v) or v < 0:
                raise SpecError(f"controller.{key}.{k}: expected a non-negative number, got {v!r}")
        return cls(**{k: float(v) for k, v in d.items()})

    horizon = config.get("horizon", HORIZON_DEFAULT)
    if not isinstance(horizon, int) or isinstance(horizon, bool) or horizon < 1:
        raise SpecError(f"controller.horizon: expected a positive integer (samples), got {horizon!r}")
    kw = {}
    for key in ("pressure_margin", "pressure_ceiling", "rate_limit", "solve_budget", "r_exhale", "peep"):
        if key in config:
            kw[key] = config[key]
    return PressureMPC(lung, dt, horizon=horizon, weights=sub("weights", MPCWeights),
                       observer=sub("observer", ObserverTuning), terminal=config.get("terminal", "dare"),
                       osqp_settings=config.get("osqp"), target=target, u_out=u_out, valve=valve,
                       fallback=fallback, **kw)
