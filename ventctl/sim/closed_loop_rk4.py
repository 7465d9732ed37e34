"""Closed loop on **any** lung model (nonlinear effects, circuit compliance, sensor delay): one CasADi
RK4 step per sample, mapped over the batch of loops.

This is the general (slower) companion of :func:`ventctl.sim.closed_loop.simulate_closed_loop`, whose
fast path needs a linear lung. Same timing convention: the command ``u_in[t]`` is computed from the
pressure *measured* at the previous sample and held over step t; ``p[t]`` is the airway pressure at
the start of step t; the flow at the sensor is held over each sample (the shared sampled-data
convention, :func:`ventctl.physics.lung.rk4_step` ``mode="command"``), or, when the exhalation limb
empties the model faster than the sampling (a circuit compliance), the limb acts continuously
(``mode="command_continuous"``, chosen by :func:`ventctl.sim.openloop.exhalation_convention`). A
``sensor_delay`` delays what the controller and the recording see (whole samples exactly, fractions
interpolated).
"""

from __future__ import annotations

import numpy as np

from ventctl.lazy import lazy_module
from ventctl.physics.lung import rk4_step
from ventctl.physics.valve import TanhValve
from ventctl.sim.closed_loop import DIVERGENCE_LIMIT_CMH2O, ClosedLoopResult
from ventctl.sim.openloop import MAP_THREADS, R_EXHALE_DEFAULT, exhalation_convention

ca = lazy_module("casadi")


def _step_function(lung, dt: float, r_exhale: float, peep: float, nb: int) -> tuple[ca.Function, str]:
    """Mapped CasADi function ``(x, Q_valve, g, PEEP, Qdot, p) -> (x_next, P, Q)`` over ``nb`` loops.

    ``Q`` is the net flow into the patient averaged over the sample (what a flow sensor reports): the
    held flow itself in the held convention; in the continuous one the RK4 quadrature of the flow along
    the stages (the instantaneous flow at the sample start would be far from the volume delivered when
    a circuit compliance empties through the limb within a fraction of the sample).
    """
    conv = exhalation_convention(lung, dt, r_exhale, peep)
    mode = "command" if conv == "held" else "command_continuous"
    n_sub = lung.substeps(dt, 1.0 / r_exhale if mode == "command_continuous" else 0.0)
    eq = lung.equations
    x, qv, g, pe, qd = (ca.SX.sym(n, k) for n, k in (("x", len(eq.state_names)), ("qv", 1), ("g", 1),
                                                      ("pe", 1), ("qd", 1)))
    p = ca.SX.sym("p", len(eq.param_names))
    y = eq.h_cmd(x, qv, g, pe, qd, p)
    if mode == "command":
        xn, _ = rk4_step(lung.base.name, lung.effect_names, mode, float(dt), n_sub)(x, qv, g, pe, qd, p)
        q = eq.q_cmd(x, qv, g, pe, qd, p)
    else:
        h = dt / n_sub
        xn, vol = x, 0.0

        def rhs(xx):
            return eq.f_cmd(xx, qv, g, pe, qd, p), eq.q_cmd(xx, qv, g, pe, qd, p)
        for _ in range(n_sub):
            k1, q1 = rhs(xn)
            k2, q2 = rhs(xn + 0.5 * h * k1)
            k3, q3 = rhs(xn + 0.5 * h * k2)
            k4, q4 = rhs(xn + h * k3)
            xn = xn + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
            vol = vol + (h / 6.0) * (q1 + 2.0 * q2 + 2.0 * q3 + q4)
        q = vol / dt
    f = ca.Function("cl_step", [x, qv, g, pe, qd, p], [xn, y, q])
    return (f.map(nb, "thread", MAP_THREADS) if nb > 1 else f), mode


def simulate_closed_loop_rk4(lung, controller, target: np.ndarray, u_out: np.ndarray, dt: float, *,
                             valve=None, peep: float | None = None, r_exhale: float = R_EXHALE_DEFAULT,
                             u_excitation: np.ndarray | None = None, noise_std: float = 0.0,
                             rng: np.random.Generator | None = None) -> ClosedLoopResult:
    """Run a batch of pressure-control loops on any :class:`~ventctl.physics.lung.LungModel`.

    Parameters and result as :func:`ventctl.sim.closed_loop.simulate_closed_loop` (one PEEP for the
    batch, cmH2O); ``measured`` is the delayed pressure plus sensor noise (what the controller saw and
    what a recording holds), ``pressure`` the undelayed, noise-free airway pressure.
    """
    valve = valve or TanhValve()
    target = np.asarray(target, dtype=float)
    nb, nt = target.shape
    peep = float(target[0, 0] if peep is None else np.asarray(peep, dtype=float).ravel()[0])
    f, _ = _step_function(lung, dt, r_exhale, peep, nb)
    pvec = lung.param_vector()
    x = np.ascontiguousarray(np.broadcast_to(lung.state_at_pressure(peep), (nb, len(lung.state_names))).T)
    m = lung.delay / dt
    n_del = int(np.floor(m + 1e-9))
    f_del = m - n_del if m - n_del > 1e-9 else 0.0
    out = {k: np.empty((nt, nb)) for k in ("pressure", "measured", "flow", "u_in")}
    noise = rng.normal(0.0, noise_std, size=(nt, nb)) if noise_std > 0 else np.zeros((nt, nb))
    u_out_t = np.ascontiguousarray(np.asarray(u_out, dtype=float).T)
    target_t = np.ascontiguousarray(target.T)
    exc_t = None if u_excitation is None else np.ascontiguousarray(np.asarray(u_excitation, float).T)
    state = controller.init(nb)
    stable = np.ones(nb, bool)
    y_meas = np.full(nb, peep)
    qv_prev = np.zeros(nb)
    peep_row = np.full((1, nb), peep)
    for t in range(nt):
        active = u_out_t[t] < 0.5
        u = controller.step(state, target_t[t], y_meas, active)
        if exc_t is not None:
            u = np.where(active, np.clip(u + exc_t[t], 0.0, 100.0), u)
        qv = np.asarray(valve.flow(u), dtype=float)
        qdot = (qv - qv_prev) / dt if lung.equations.improper else np.zeros(nb)
        qv_prev = qv
        xn, p, q = f(x, qv[None, :], (u_out_t[t] / r_exhale)[None, :], peep_row, qdot[None, :], pvec)
        p, q = np.asarray(p).ravel(), np.asarray(q).ravel()
        bad = ~np.isfinite(p) | (np.abs(p) > DIVERGENCE_LIMIT_CMH2O)
        x = np.asarray(xn)
        if bad.any():
            stable &= ~bad
            p = np.where(bad, np.nan, p)
            x = np.where(bad[None, :], lung.state_at_pressure(peep)[:, None], x)
        out["pressure"][t], out["flow"][t], out["u_in"][t] = p, q, u
        # what the sensor reads: the pressure delay/dt samples ago (the first sample held before the start)
        a = out["pressure"][max(t - n_del, 0)]
        pd = a if f_del == 0.0 else (1.0 - f_del) * a + f_del * out["pressure"][max(t - n_del - 1, 0)]
        y_meas = pd + noise[t]
        out["measured"][t] = y_meas
    out = {k: v.T for k, v in out.items()}
    return ClosedLoopResult(target=target, u_out=np.asarray(u_out, float), dt=dt, stable=stable, **out)
