"""The one RK4 of ventctl: a lung model's CasADi equations integrated over one sample period.

:func:`rk4_step` builds the step of a model structure (:attr:`LungModel.equations`) for the
sampled-data conventions of :mod:`ventctl.sim.plant`; :func:`rollout` accumulates it over the steps
of a batch (``Function.mapaccum``) and maps it over the rows (``Function.map``): one CasADi call for
a whole replay. The fit's Jacobian rollout (:mod:`ventctl.identify.nonlinear`) builds on the same step.
"""

from __future__ import annotations

import functools
import os

import numpy as np

from ventctl.physics.lung import equations
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: threads CasADi may use to map a rollout or a closed-loop step over the batch
MAP_THREADS = max(1, min(8, os.cpu_count() or 1))
#: the step's modes: the flow at the sensor held (``flow``: measured; ``command``: solved from the
#: valve flow and the exhalation limb at the sample), or the limb acting at every stage
MODES = ("flow", "command", "command_continuous")


def integrate(rhs, x, h: float, n_sub: int):
    """Classic RK4 of ``rhs(x) -> (dx/dt, q)`` over ``n_sub`` steps of ``h`` s from ``x`` (CasADi
    expressions); returns ``(x_end, integral of q)`` (the quadrature uses the same stages)."""
    area = 0.0
    for _ in range(n_sub):
        k1, q1 = rhs(x)
        k2, q2 = rhs(x + 0.5 * h * k1)
        k3, q3 = rhs(x + 0.5 * h * k2)
        k4, q4 = rhs(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        area = area + (h / 6.0) * (q1 + 2.0 * q2 + 2.0 * q3 + q4)
    return x, area


@functools.lru_cache(maxsize=256)
def rk4_step(base_name: str, effect_names: tuple, mode: str, dt: float, n_sub: int,
             with_flow: bool = False) -> ca.Function:
    """One sample period of a model structure as a CasADi function (fixed-step RK4, ``n_sub`` sub-steps).

    - ``mode="flow"``: ``(x, Q_k, Qdot_k, p) -> (x_k+1, P_k)``, the measured flow held over the period.
    - ``mode="command"``: ``(x, Q_valve, g, P_ref, Qdot, p) -> (x_k+1, P_k)``: the held flow solves the
      exhalation loop at the sample, ``Q_k = Q_valve - g (P(x_k, Q_k) - P_ref)`` (Newton; g the
      exhalation-path conductance, L/s/cmH2O, P_ref the pressure it vents to, cmH2O).
    - ``mode="command_continuous"``: same inputs; the loop is solved at every RK4 stage (the limb acts
      continuously: exact, and stable for exhalation modes faster than the sample period).

    ``P_k`` is the airway pressure at the start of the period (cmH2O, undelayed). With ``with_flow``
    a third output ``Q_k`` is the net flow into the patient averaged over the period (L/s, what a flow
    sensor reports: the held flow itself, or in the continuous mode the RK4 quadrature of the flow).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, not {mode!r}")
    eq = equations(base_name, effect_names)
    x, pv = ca.SX.sym("x", len(eq.state_names)), ca.SX.sym("p", len(eq.param_names))
    qd = ca.SX.sym("Qdot")
    if mode == "flow":
        qk = ca.SX.sym("Q")
        ins, y = [x, qk, qd, pv], eq.h(x, qk, qd, pv)
    else:
        qv, g, pref = ca.SX.sym("Qv"), ca.SX.sym("g"), ca.SX.sym("P_ref")
        ins, y = [x, qv, g, pref, qd, pv], eq.h_cmd(x, qv, g, pref, qd, pv)
        qk = eq.q_cmd(x, qv, g, pref, qd, pv)
    if mode == "command_continuous":
        def rhs(xx):
            return eq.f_cmd(xx, qv, g, pref, qd, pv), eq.q_cmd(xx, qv, g, pref, qd, pv)
    else:
        def rhs(xx):
            return eq.f(xx, qk, qd, pv), qk
    xk, area = integrate(rhs, x, dt / n_sub, n_sub)
    outs = [xk, y] + ([area / dt if mode == "command_continuous" else qk] if with_flow else [])
    return ca.Function(f"{mode}_step", ins, outs)


@functools.lru_cache(maxsize=64)
def _rollout_function(base_name: str, effect_names: tuple, mode: str, dt: float, n_sub: int, nb: int,
                      nt: int) -> ca.Function:
    sim = rk4_step(base_name, effect_names, mode, dt, n_sub).mapaccum(nt)
    return sim.map(nb, "thread", MAP_THREADS) if nb > 1 else sim


def rollout(lung, mode: str, dt: float, n_sub: int, x0: np.ndarray, inputs: list[np.ndarray]) -> np.ndarray:
    """Undelayed pressure (nb, nt), cmH2O, of ``lung`` over a batch in one CasADi call.

    ``x0`` (nb, nx) initial states; ``inputs`` each (nb, nt), the step's inputs in order (flow mode:
    ``Q``, ``Qdot``; command modes: ``Q_valve``, ``g``, ``P_ref``, ``Qdot``), each held over its sample.
    """
    nb, nt = inputs[0].shape
    sim = _rollout_function(lung.base.name, lung.effect_names, mode, float(dt), int(n_sub), nb, nt)
    args = [np.ascontiguousarray(np.asarray(x0, dtype=float).T)] + [np.reshape(u, (1, nb * nt)) for u in inputs]
    _, y = sim(*args, lung.param_vector())
    return np.asarray(y).reshape(nb, nt)
