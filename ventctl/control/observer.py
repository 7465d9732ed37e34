"""Disturbance observer for offset-free pressure MPC: a switched steady-state Kalman predictor.

The observer's model is the controller's linear lung model plus the ventilator's exhalation limb (the
same sampled-data convention as the closed-loop simulator, :func:`ventctl.sim.openloop.command_phase_systems`:
the flow is held over each sample), augmented with one integrating **input disturbance** ``w`` (L/s):
a constant flow error added to the valve flow. A leak, a valve calibration error or any slowly varying
flow the model lacks shows up in ``w``.

Why an input and not an output disturbance: the lung (flow -> pressure) contains an integrator, and an
output bias next to an integrator is not observable (both are constant under zero flow: the rank test
``rank [[I - A, -B_d], [C, C_d]] = n + n_d`` of offset-free MPC fails). An input disturbance passes it.

State ``z = [x_lung, w]`` (x_lung the lung model's own states, e.g. volume L; w in L/s). Timing (the
one-sample computation delay of :mod:`ventctl.sim.closed_loop`): at step t the controller holds the
prediction ``z[t-1 | t-2]``, the measurement ``y[t-1]`` (cmH2O) and the flow it applied over step t-1,
and forms the one-step prediction (predictor-form Kalman filter, gain from :func:`control.dlqe`)::

    z[t | t-1] = A_ph z[t-1 | t-2] + B_ph q[t-1] + c_ph + L_ph (y[t-1] - C_ph z[t-1 | t-2] - D_ph q[t-1] - d_ph)

with ``ph`` the phase (inspiration / expiration) of step t-1. The gains are stationary per phase.
In expiration the disturbance row of the gain is zero (``w`` is held): the exhalation limb is a rough
model and a leak learnt at the plateau is what the next inspiration needs.

Vectorised over a batch of loops: one array update per step for all loops.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.errors import ControllerError
from ventctl.lazy import lazy_module
from ventctl.sim.openloop import R_EXHALE_DEFAULT, command_phase_systems

control = lazy_module("control")

#: default standard deviation of the pressure-sensor noise assumed by the observer, cmH2O
MEAS_NOISE_CMH2O = 0.05
#: default standard deviation of the unmodelled flow into the lung per sample (white), L/s
FLOW_NOISE_LPS = 0.3
#: default standard deviation of the per-sample change of the input disturbance (random walk), L/s
DISTURBANCE_NOISE_LPS = 0.02


@dataclass(frozen=True)
class ObserverTuning:
    """Noise levels that set the Kalman gains (their ratios set the observer's speed).

    Attributes
    ----------
    meas_noise : float
        Pressure-sensor noise standard deviation, cmH2O.
    flow_noise : float
        White flow noise into the lung per sample, L/s.
    disturbance_noise : float
        Random-walk step of the input disturbance per sample, L/s (larger: faster, noisier ``w``).
    """

    meas_noise: float = MEAS_NOISE_CMH2O
    flow_noise: float = FLOW_NOISE_LPS
    disturbance_noise: float = DISTURBANCE_NOISE_LPS


@dataclass
class ObserverState:
    """Per-loop observer state.

    Attributes
    ----------
    z : ndarray (n, nx + 1)
        Predicted augmented state ``[x_lung, w]`` for the current step (w in L/s).
    fresh : ndarray of bool (n,)
        Loops whose estimate is (re)initialised from the next measurement.
    c, d : ndarray (n, 2, nx + 1) and (n, 2)
        Per-loop affine terms of the state update and of the output (cmH2O, includes ``P0``) in each
        phase (they depend on the loop's PEEP through the exhalation limb).
    """

    z: np.ndarray
    fresh: np.ndarray
    c: np.ndarray
    d: np.ndarray


class DisturbanceObserver:
    """Switched (inspiration / expiration) Kalman predictor with an input-disturbance state.

    Parameters
    ----------
    lung
        Linear lung model of the controller (``to_ss()`` flow L/s -> pressure - P0 cmH2O, ``P0``,
        ``state_at_pressure``).
    dt : float
        Sample period, s.
    peep : float or ndarray (n,)
        PEEP the exhalation limb vents to, cmH2O (one per loop).
    r_exhale : float
        Open exhalation-limb resistance, cmH2O/(L/s).
    tuning : ObserverTuning
        Noise levels.
    """

    def __init__(self, lung, dt: float, peep, r_exhale: float = R_EXHALE_DEFAULT,
                 tuning: ObserverTuning = ObserverTuning()):
        self.lung = lung
        self.dt = float(dt)
        self.tuning = tuning
        peep = np.atleast_1d(np.asarray(peep, dtype=float))
        self.peep = peep
        peeps, which = np.unique(peep, return_inverse=True)
        pairs = [command_phase_systems(lung, dt, float(p), r_exhale) for p in peeps]
        nx = pairs[0][0].nstates
        self.nx = nx
        nz = nx + 1
        # augmented matrices per phase (independent of PEEP): the disturbance enters like valve flow
        A = np.zeros((2, nz, nz))
        Bq = np.zeros((2, nz))
        Cz = np.zeros((2, nz))
        Dq = np.zeros(2)
        L = np.zeros((2, nz))
        for ph, s in enumerate(pairs[0]):
            Ad, Bd, Cd, Dd = (np.asarray(m, dtype=float) for m in (s.A, s.B, s.C, s.D))
            A[ph, :nx, :nx] = Ad
            A[ph, :nx, nx] = Bd[:, 0]
            A[ph, nx, nx] = 1.0
            Bq[ph, :nx] = Bd[:, 0]
            Cz[ph, :nx] = Cd[0]
            Cz[ph, nx] = Dd[0, 0]
            Dq[ph] = Dd[0, 0]
            L[ph] = self._gain(A[ph], Bd[:, :1], Cz[ph], with_disturbance=(ph == 0))
        self.A, self.Bq, self.Cz, self.Dq, self.L = A, Bq, Cz, Dq, L
        # affine (constant-input) terms per loop and phase: (n, 2, nz) and (n, 2)
        c = np.zeros((len(peeps), 2, nz))
        d = np.zeros((len(peeps), 2))
        for i, pair in enumerate(pairs):
            for ph, s in enumerate(pair):
                c[i, ph, :nx] = np.asarray(s.B, dtype=float)[:, 1]
                d[i, ph] = float(np.asarray(s.D, dtype=float)[0, 1])
        self._c = c[which]
        self._d = d[which] + float(lung.P0)

    def _gain(self, A, Bl, Cz, with_disturbance: bool) -> np.ndarray:
        """Stationary predictor gain of one phase, (nz,). Without the disturbance (expiration) the
        gain is that of the lung alone and the disturbance row is zero."""
        t = self.tuning
        nx = self.nx
        RN = np.array([[t.meas_noise ** 2]])
        if with_disturbance:
            G = np.zeros((nx + 1, 2))
            G[:nx, 0] = Bl[:, 0]
            G[nx, 1] = 1.0
            QN = np.diag([t.flow_noise ** 2, t.disturbance_noise ** 2])
            Lg, _, _ = control.dlqe(A, G, Cz[None, :], QN, RN)
            return np.asarray(Lg, dtype=float)[:, 0]
        Lg, _, _ = control.dlqe(A[:nx, :nx], Bl, Cz[None, :nx], np.array([[t.flow_noise ** 2]]), RN)
        return np.concatenate([np.asarray(Lg, dtype=float)[:, 0], [0.0]])

    def rest_state(self, p) -> np.ndarray:
        """Model state (n, nx) at rest at pressures ``p`` (cmH2O): the lung's own states
        (``lung.state_at_pressure``), the convention of :func:`~ventctl.sim.openloop.command_phase_systems`."""
        p = np.atleast_1d(np.asarray(p, dtype=float))
        return np.asarray(self.lung.state_at_pressure(p), dtype=float).reshape(p.size, self.nx)

    def init(self, n: int) -> ObserverState:
        """State for ``n`` loops (initialised at rest from the first measurement)."""
        if len(self.peep) not in (1, n):
            raise ControllerError(f"observer built for {len(self.peep)} PEEP values, asked for {n} loops")
        c = np.broadcast_to(self._c, (n,) + self._c.shape[1:]).copy()
        d = np.broadcast_to(self._d, (n, 2)).copy()
        return ObserverState(z=np.zeros((n, self.nx + 1)), fresh=np.ones(n, bool), c=c, d=d)

    def update(self, state: ObserverState, y: np.ndarray, q_prev: np.ndarray, phase_prev: np.ndarray) -> np.ndarray:
        """Advance every loop's estimate to the current step; returns ``state.z`` (n, nx + 1).

        Parameters
        ----------
        y : ndarray (n,)
            Pressure measured over the previous step, cmH2O.
        q_prev : ndarray (n,)
            Valve flow applied over the previous step, L/s (the model valve's flow of the applied command).
        phase_prev : ndarray of int (n,)
            Phase of the previous step: 0 inspiration, 1 expiration.
        """
        z = state.z
        ph = phase_prev
        p0 = int(ph[0])
        if (ph == p0).all():          # every loop in the same phase (the usual case): plain products
            y_hat = z @ self.Cz[p0] + self.Dq[p0] * q_prev + state.d[:, p0]
            innov = y - y_hat
            z_new = z @ self.A[p0].T + self.Bq[p0] * q_prev[:, None] + state.c[:, p0] + self.L[p0] * innov[:, None]
        else:
            rows = np.arange(len(y))
            y_hat = np.einsum("bi,bi->b", self.Cz[ph], z) + self.Dq[ph] * q_prev + state.d[rows, ph]
            innov = y - y_hat
            z_new = (np.einsum("bij,bj->bi", self.A[ph], z) + self.Bq[ph] * q_prev[:, None]
                     + state.c[rows, ph] + self.L[ph] * innov[:, None])
        if state.fresh.any():
            f = state.fresh
            z_new[f, :self.nx] = self.rest_state(y[f])
            z_new[f, self.nx] = 0.0
            state.fresh = np.zeros_like(state.fresh)
        state.z = z_new
        return z_new
