"""The sampled plant: a lung model fed by an actuator, stepped one sample period at a time.

:class:`SampledPlant` is the one simulator of ventctl's plant, used by the closed loop
(:mod:`ventctl.sim.closed_loop`) and the open-loop replay (:mod:`ventctl.sim.openloop`). Two backends:

- ``"exact"`` (linear lungs): the lung discretised exactly (:func:`ventctl.sim.exact.zoh`, what
  ``control.c2d`` computes with method zoh) for the flow held
  over the sample; the exhale path's algebraic loop solved in closed form, any conductance per loop.
- ``"rk4"`` (every other lung: Rohrer, nonlinear elastance, inertance without circuit compliance,
  a circuit compliance emptying within a sample): the model's CasADi equations
  (:attr:`LungModel.equations`) integrated by :func:`ventctl.sim.rk4.rk4_step`, mapped over the batch.

**Sample timing** (the one convention of every simulation, fit and controller in ventctl). Step t
covers ``[t dt, (t+1) dt)``:

1. the controller computes ``u_in[t]`` from the measurement of the previous sample, ``y[t-1]``
   (``y[-1]`` is the rest pressure, PEEP); the actuator turns it into ``(q_valve, g_exhale, p_ref)``
   (:mod:`ventctl.sim.actuator`), held over the step;
2. the net flow at the sensor ``Q[t] = q_valve - g_exhale (P - p_ref)`` is solved with the lung's
   pressure at the sample and **held** over the step (the sampled-data convention, "held"); when the
   exhale path empties the model faster than ``HELD_MIN_TAU_SAMPLES`` samples (a circuit
   compliance) it acts continuously instead, at every RK4 stage ("continuous",
   :func:`exhalation_convention`), and ``Q[t]`` is the flow averaged over the step;
3. ``p[t] = h(x[t], Q[t])`` is the airway pressure at ``t dt`` with that flow applied (it includes
   the resistive drop of ``Q[t]``), undelayed; the sensor reads ``y[t] = p[t - delay/dt]`` (the
   delay line, :mod:`ventctl.sim.delay`) plus noise; then the lung steps to ``x[t+1]``.

A recording made by the closed loop therefore replays exactly in the open loop.
"""

from __future__ import annotations

import numpy as np

from ventctl.errors import ModelError
from ventctl.sim.exact import lti_response, zoh
from ventctl.sim.actuator import PEEP_DEFAULT_CMH2O, R_EXHALE_DEFAULT, ValveAndLimb
from ventctl.sim.rk4 import MAP_THREADS, rk4_step, rollout
from ventctl.lazy import lazy_module

control = lazy_module("control")

#: the held-flow exhalation convention is used while the fastest expiratory mode spans at least this
#: many samples; faster modes (a circuit compliance emptying through the limb) use the continuous form
HELD_MIN_TAU_SAMPLES = 2.0
#: backends of :class:`SampledPlant`
BACKENDS = ("auto", "exact", "rk4")


def _fastest_exhale_mode(lung, g: float) -> float:
    """|lambda_max| (1/s) of the lung with an exhale path of conductance ``g`` acting continuously."""
    A, B, Cm, D, _ = lung.jacobians()
    if g > 0.0:
        A = A - g / (1.0 + g * D[0, 0]) * B @ Cm
    ev = np.linalg.eigvals(A)
    return float(np.max(np.abs(ev))) if ev.size else 0.0


def exhalation_convention(lung, dt: float, r_exhale: float = R_EXHALE_DEFAULT,
                          peep: float = PEEP_DEFAULT_CMH2O) -> str:
    """``"held"`` (the shared sampled-data convention) when the fastest expiratory mode of the lung plus
    an exhale path of resistance ``r_exhale`` (cmH2O/(L/s)) lasts at least ``HELD_MIN_TAU_SAMPLES``
    samples of ``dt`` s, else ``"continuous"``. (The modes are those at rest; ``peep`` is accepted for
    the callers' symmetry.)"""
    rho = _fastest_exhale_mode(lung, 1.0 / r_exhale if r_exhale > 0 else 0.0)
    return "held" if rho * dt * HELD_MIN_TAU_SAMPLES <= 1.0 else "continuous"


def command_phase_systems(lung, dt: float, peep: float, r_exhale: float = R_EXHALE_DEFAULT,
                          exhalation: str = "held") -> list[control.StateSpace]:
    """Discrete systems (inspiration, expiration) of a linear lung fed by a valve flow, as
    ``control.StateSpace`` (for the observer, the MPC and the continuous-limb replay).

    Inputs ``[Q_valve (L/s), 1]``, output airway pressure minus ``lung.P0`` (cmH2O, undelayed), state
    the lung's own (absolute) states, e.g. ``lung.state_at_pressure(PEEP)`` at rest. ``"held"``: the
    module's convention with ``g = u_out / r_exhale`` (the matrices of :class:`SampledPlant`'s exact
    step for these two conductances); ``"continuous"``: the limb acting continuously (exact zoh of the
    closed-form phase system; needed with a circuit compliance).
    """
    A, B, Cm, D, Dq = lung.jacobians()
    if abs(Dq[0, 0]) > 0.0:
        raise ModelError(f"model {lung.name}: improper flow -> pressure impedance (inertance without "
                         f"circuit_compliance) has no LTI phase system; it is simulated by the RK4 path")
    if exhalation not in ("held", "continuous"):
        raise ValueError(f"exhalation must be 'held' or 'continuous', not {exhalation!r}")
    q_rest = float(lung.rest_flow())
    xr = np.asarray(lung.state_at_pressure(lung.P0), dtype=float)[:, None]
    d = D[0, 0]
    if exhalation == "held":
        lung_d = control.c2d(control.ss(A, B, Cm, D), dt, method="zoh")
        Ad, Bd = np.asarray(lung_d.A), np.asarray(lung_d.B)
    out = []
    for u_out in (0.0, 1.0):
        g = u_out / r_exhale
        k = 1.0 / (1.0 + g * d)
        # flow deviation dQ = Ku [Q_valve, 1] + Kx dx
        Kx = -k * g * Cm
        Ku = np.array([[k, -k * (q_rest + g * (lung.P0 - peep))]])
        Cc, Dc = Cm + d * Kx, d * Ku
        if exhalation == "held":
            Ac, Bc = Ad + Bd @ Kx, Bd @ Ku
        else:
            Ac, Bc = A + B @ Kx, B @ Ku
        # absolute states: x = dx + xr
        n = Ac.shape[0]
        shift = (np.eye(n) - Ac) @ xr if exhalation == "held" else -Ac @ xr
        Bc = Bc + np.hstack([np.zeros((n, 1)), shift])
        Dc = Dc + np.hstack([np.zeros((1, 1)), -Cc @ xr])
        sys = control.ss(Ac, Bc, Cc, Dc, dt) if exhalation == "held" else \
            control.c2d(control.ss(Ac, Bc, Cc, Dc), dt, method="zoh")
        out.append(sys)
    return out


def simulate_switched(sysd: list[control.StateSpace], phase: np.ndarray, u: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Batch of trajectories (n_batch, n_steps) of the first output of a discrete system that switches
    between LTI phases ``sysd`` (same sizes) by ``phase`` (n_batch, n_steps, int); inputs ``u``
    (n_batch, n_steps, n_inputs), initial states ``x0`` (n_batch, n_states)."""
    A = np.stack([s.A for s in sysd])
    B = np.stack([s.B for s in sysd])
    C = np.stack([s.C[0] for s in sysd])
    D = np.stack([s.D[0] for s in sysd])
    nb, nt = phase.shape
    ut = np.ascontiguousarray(np.moveaxis(np.asarray(u, dtype=float), 1, 0))   # (nt, nb, m)
    ph = np.ascontiguousarray(np.asarray(phase).T)                              # (nt, nb)
    uniform = (ph == ph[:, :1]).all(axis=1)
    y = np.empty((nt, nb))
    x = np.array(x0, dtype=float)
    for t in range(nt):
        if uniform[t]:
            k = ph[t, 0]
            y[t] = x @ C[k] + ut[t] @ D[k]
            x = x @ A[k].T + ut[t] @ B[k].T
        else:
            sel = ph[t]
            y[t] = np.choose(sel, [x @ C[k] + ut[t] @ D[k] for k in range(len(sysd))])
            x = np.choose(sel[:, None], [x @ A[k].T + ut[t] @ B[k].T for k in range(len(sysd))])
    return y.T


class SampledPlant:
    """A lung fed by an actuator, sampled every ``dt`` s (see the module docstring for the timing).

    Parameters
    ----------
    lung : LungModel
        Any lung model, flow L/s -> pressure cmH2O.
    dt : float
        Sample period, s.
    actuator : optional
        The :class:`~ventctl.sim.actuator.Actuator` (default: :class:`~ventctl.sim.actuator.ValveAndLimb`
        of ``valve``, ``r_exhale``, ``peep``); :class:`~ventctl.sim.actuator.FlowSource` for a
        flow-driven replay.
    valve, r_exhale, peep
        Parts of the default actuator (valve default :class:`~ventctl.physics.valve.TanhValve`;
        cmH2O/(L/s); cmH2O, one per loop or one for all).
    backend : {"auto", "exact", "rk4"}
        ``"auto"``: exact for a linear lung in the held convention, RK4 otherwise.
    exhalation : {"auto", "held", "continuous"}
        Convention of the exhale path (``"auto"``: :func:`exhalation_convention` at ``actuator.g_max``).
    n_sub : int, optional
        RK4 sub-steps per sample (default from the fastest mode, :meth:`LungModel.substeps`).

    Notes
    -----
    States are kept in the backend's layout (exact: deviation from rest at P0, (n,) for a one-state
    lung else (n, nx); RK4: absolute, (nx, n)); :meth:`rest_state` makes them, :meth:`lung_states`
    reads them back as (n, nx).
    """

    def __init__(self, lung, dt: float, actuator=None, *, valve=None, r_exhale: float = R_EXHALE_DEFAULT,
                 peep=PEEP_DEFAULT_CMH2O, backend: str = "auto", exhalation: str = "auto", n_sub: int | None = None):
        if backend not in BACKENDS:
            raise ValueError(f"backend must be one of {', '.join(BACKENDS)}, not {backend!r}")
        self.lung, self.dt = lung, float(dt)
        self.actuator = actuator if actuator is not None else ValveAndLimb(valve, r_exhale, peep)
        self.g_max = float(self.actuator.g_max)
        self.flow_driven = self.g_max == 0.0
        if exhalation == "auto":
            exhalation = "held" if self.flow_driven else exhalation_convention(lung, dt, 1.0 / self.g_max)
        if exhalation not in ("held", "continuous"):
            raise ValueError(f"exhalation must be 'auto', 'held' or 'continuous', not {exhalation!r}")
        self.exhalation = exhalation
        self.improper = bool(lung.equations.improper)
        exact_ok = lung.is_linear and (self.flow_driven or not self.improper)
        if backend == "exact" and not exact_ok:
            raise ModelError(f"model {lung.name}: the exact backend needs a linear lung (and, fed by a "
                             f"valve, a proper one); use backend='rk4'")
        self.backend = backend if backend != "auto" else ("exact" if exact_ok and exhalation == "held" else "rk4")
        self.delay = float(lung.delay)
        self.mode = "flow" if self.flow_driven else ("command" if exhalation == "held" else "command_continuous")
        if self.backend == "exact":
            self._setup_exact()
        else:
            self.n_sub = int(n_sub or lung.substeps(dt, self.g_max if exhalation == "continuous" else 0.0))
            self._pvec = lung.param_vector()
            self._mapped: dict[int, object] = {}

    # ------------------------------------------------------------------ exact backend
    def _setup_exact(self):
        lung = self.lung
        A, B, C, D, Dq = lung.jacobians()
        self._xr = np.asarray(lung.state_at_pressure(lung.P0), dtype=float)
        self._qr = float(lung.rest_flow())
        self._D, self._Dq = float(D[0, 0]), float(Dq[0, 0])
        self._p_open0 = float(lung.P0) - self._D * self._qr   # pressure at zero flow, less C dx
        if self.exhalation == "held":
            Ad, Bd = zoh(A, B, self.dt, ramp=(0,) if self.flow_driven else ())
            self._Ad, self._Bd = Ad, Bd[:, 0]
            if self.flow_driven:   # what a unit flow slope within the sample adds (first-order hold)
                self._Bs = Bd[:, 1]
        self._C = np.asarray(C)[0]
        self.scalar = self._xr.size == 1
        if self.scalar:
            self._a = float(self._Ad[0, 0]) if self.exhalation == "held" else None
            self._b = float(self._Bd[0]) if self.exhalation == "held" else None
            self._c = float(self._C[0])

    def _exact_step(self, x, q_valve, g, p_ref, qdot):
        """One exact held step (the flow's slope within the sample is added by :meth:`run`)."""
        if self.scalar:
            po = self._c * x + self._p_open0
        else:
            po = x @ self._C + self._p_open0
        if isinstance(g, float) and g == 0.0:
            Q = q_valve
        else:
            Q = (q_valve - g * (po - p_ref)) / (1.0 + g * self._D)
        p = po + self._D * Q
        if self.improper and qdot is not None:
            p = p + self._Dq * qdot
        dq = Q if self._qr == 0.0 else Q - self._qr
        if self.scalar:
            xn = self._a * x + self._b * dq
        else:
            xn = x @ self._Ad.T + dq[:, None] * self._Bd
        return xn, p, Q

    def exact_coefficients(self) -> dict:
        """The exact held step's coefficients (what :mod:`ventctl.sim.compiled` runs): ``Ad`` (nx, nx),
        ``Bd`` (nx,), ``C`` (nx,), ``D`` (cmH2O/(L/s)), ``p_open0`` (cmH2O), ``q_rest`` (L/s); states are
        deviations from rest at P0, ``po = C x + p_open0``, ``x+ = Ad x + Bd (Q - q_rest)``."""
        if self.backend != "exact" or self.exhalation != "held":
            raise ModelError("exact_coefficients: only the exact backend in the held convention has them")
        return {"Ad": np.ascontiguousarray(self._Ad, dtype=float), "Bd": np.ascontiguousarray(self._Bd, dtype=float),
                "C": np.ascontiguousarray(self._C, dtype=float), "D": self._D, "p_open0": self._p_open0,
                "q_rest": self._qr}

    # ------------------------------------------------------------------ RK4 backend
    def _step_function(self, n: int):
        f = self._mapped.get(n)
        if f is None:
            f = rk4_step(self.lung.base.name, self.lung.effect_names, self.mode, self.dt, self.n_sub, True)
            f = f.map(n, "thread", MAP_THREADS) if n > 1 else f
            self._mapped[n] = f
        return f

    @staticmethod
    def _row(v, n):
        v = np.asarray(v, dtype=float)
        return v.reshape(1, -1) if v.size in (1, n) else np.broadcast_to(v, (n,)).reshape(1, -1)

    def _rk4_step(self, x, q_valve, g, p_ref, qdot):
        n = x.shape[1]
        f = self._step_function(n)
        qd = np.zeros(1) if qdot is None else qdot
        if self.flow_driven:   # the flow held over the step (a causal step does not know the next sample)
            xn, p, q = f(x, self._row(q_valve, n), self._row(qd, n), self._row(0.0, n), self._pvec)
        else:
            xn, p, q = f(x, self._row(q_valve, n), self._row(g, n), self._row(p_ref, n), self._row(qd, n),
                         self._pvec)
        return np.asarray(xn), np.asarray(p).ravel(), np.asarray(q).ravel()

    # ------------------------------------------------------------------ public
    def rest_state(self, p, Q=None) -> np.ndarray:
        """States (backend layout) of loops that read pressure ``p`` (cmH2O, (n,)): at rest, or with
        ventilator flow ``Q`` (L/s) quasi-statically (:meth:`LungModel.state_at_output`)."""
        p = np.atleast_1d(np.asarray(p, dtype=float))
        x = self.lung.state_at_pressure(p) if Q is None else self.lung.state_at_output(p, Q)
        return self.from_lung_states(x)

    def from_lung_states(self, x) -> np.ndarray:
        """Backend layout of absolute lung states ``x`` (n, nx)."""
        x = np.atleast_2d(np.asarray(x, dtype=float))
        if self.backend == "rk4":
            return np.ascontiguousarray(x.T)
        dx = x - self._xr[None, :]
        return dx[:, 0].copy() if self.scalar else dx

    def lung_states(self, x) -> np.ndarray:
        """Absolute lung states (n, nx) of backend-layout states ``x``."""
        if self.backend == "rk4":
            return np.asarray(x).T.copy()
        return (x[:, None] if self.scalar else x) + self._xr[None, :]

    def reset(self, x, mask: np.ndarray, p) -> np.ndarray:
        """``x`` with the loops in ``mask`` (n,) put back to rest at pressure ``p`` (cmH2O)."""
        rest = self.rest_state(np.broadcast_to(np.asarray(p, dtype=float), mask.shape))
        if self.backend == "rk4":
            return np.where(mask[None, :], rest, x)
        return np.where(mask if self.scalar else mask[:, None], rest, x)

    def step(self, x, q_valve, g_exhale, p_ref, qdot=None):
        """One sample period for every loop: ``(x_next, p, Q)``.

        ``q_valve`` (n,) L/s, ``g_exhale`` (n,) or 0.0 L/s/cmH2O, ``p_ref`` (n,) or scalar cmH2O (the
        actuator's outputs); ``qdot`` (n,) the valve-flow rate, (L/s)/s, for an improper lung. Returns
        the next states, the airway pressure ``p`` at the sample (cmH2O, undelayed) and the net flow
        into the patient over the sample ``Q`` (L/s).
        """
        if self.backend == "exact":
            return self._exact_step(x, q_valve, g_exhale, p_ref, qdot)
        return self._rk4_step(x, q_valve, g_exhale, p_ref, qdot)

    def run(self, x0, q_valve, g_exhale=None, p_ref=None, qdot=None, q_slope=None) -> np.ndarray:
        """Undelayed airway pressure (n_batch, n_steps), cmH2O, over a whole open-loop horizon.

        ``q_valve``, ``g_exhale``, ``p_ref``, ``qdot``: (n_batch, n_steps) (or scalars) held over each
        sample; ``x0`` states in the backend layout. A flow-driven plant also takes ``q_slope`` (L/s²,
        :func:`ventctl.physics.lung.flow_slope`; default 0, the flow held): the flow within each sample
        ``Q_k + q_slope_k (t - t_k)``. The RK4 backend rolls the horizon out in one CasADi call
        (:func:`ventctl.sim.rk4.rollout`); the exact one is one linear response when flow-driven and
        steps time-major otherwise (the exhale path's algebraic loop).
        """
        qv = np.atleast_2d(np.asarray(q_valve, dtype=float))
        nb, nt = qv.shape
        full = (lambda v: np.broadcast_to(np.asarray(0.0 if v is None else v, dtype=float), (nb, nt)))
        if q_slope is not None and not self.flow_driven:
            raise ValueError("q_slope: only a flow-driven plant takes the flow's slope within the sample")
        if self.backend == "rk4":
            inputs = ([qv, full(qdot), full(q_slope)] if self.flow_driven
                      else [qv, full(g_exhale), full(p_ref), full(qdot)])
            return rollout(self.lung, self.mode, self.dt, self.n_sub, self.lung_states(x0), inputs)
        if self.exhalation == "continuous":
            return self._run_continuous(x0, qv, full(g_exhale), p_ref)
        if self.flow_driven:
            return self._run_flow_driven(x0, qv, qdot if qdot is None else full(qdot),
                                         q_slope if q_slope is None else full(q_slope))
        def per_step(v):
            """Time-major rows, a row that is the same for every loop as a float (the cheap path)."""
            if v is None:
                return [0.0] * nt
            vt = np.ascontiguousarray(full(v).T)
            same = (vt == vt[:, :1]).all(axis=1)
            return [float(vt[t, 0]) if same[t] else vt[t] for t in range(nt)]
        qv_t = np.ascontiguousarray(qv.T)
        g_t, pr_t = per_step(g_exhale), per_step(p_ref)
        qd_t = None if qdot is None else np.ascontiguousarray(full(qdot).T)
        y = np.empty((nt, nb))
        x = x0
        for t in range(nt):
            x, y[t], _ = self._exact_step(x, qv_t[t], g_t[t], pr_t[t], None if qd_t is None else qd_t[t])
        return y.T

    def _run_flow_driven(self, x0, q, qdot, q_slope):
        """Exact flow-driven replay as one linear response (:func:`ventctl.sim.exact.lti_response`): the
        steps of :meth:`_exact_step` with no exhale path, ``x⁺ = Ad x + Bd (Q - q_rest) + Bs Qs`` and
        ``p = C x + D Q (+ Dq dQ/dt) + p_open0``."""
        u, G = [q - self._qr], [self._Bd]
        if q_slope is not None:
            u.append(q_slope)
            G.append(self._Bs)
        D = np.array([[self._D] + [0.0] * (len(u) - 1)])
        z0 = x0[:, None] if self.scalar else x0
        y = lti_response(self._Ad, np.column_stack(G), self._C[None, :], D, z0, np.stack(u, axis=-1))[..., 0]
        y = y + (self._p_open0 + self._D * self._qr)
        if self.improper and qdot is not None:
            y = y + self._Dq * qdot
        return y

    def _run_continuous(self, x0, qv, g, p_ref):
        """Exact replay with the limb acting continuously: the two phase systems (g in {0, g_max})."""
        pr = np.unique(np.asarray(p_ref, dtype=float))
        levels = np.unique(g)
        if pr.size != 1 or not np.all(np.isclose(levels, 0.0) | np.isclose(levels, self.g_max)):
            raise ModelError("the exact continuous-limb replay takes one vent pressure and an on/off limb; "
                             "use backend='rk4'")
        systems = command_phase_systems(self.lung, self.dt, float(pr[0]), 1.0 / self.g_max, "continuous")
        u = np.stack([qv, np.ones_like(qv)], axis=-1)
        return simulate_switched(systems, (g > 0.5 * self.g_max).astype(int), u, self.lung_states(x0)) + self.lung.P0
