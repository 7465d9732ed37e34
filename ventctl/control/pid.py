"""A discrete PID controller that is really one, vectorised over a batch of loops.

Units: error in cmH2O, command u_in in %; so ``kp`` is %/cmH2O, ``ki`` %/(cmH2O·s), ``kd`` %·s/cmH2O.

Law (parallel form, sample period ``dt``)::

    u = bias + kp (b r - y) + I + D
    I <- I + ki dt (r - y)                (true integral; conditional integration anti-windup:
                                           frozen while u is saturated and the error pushes further out)
    D = -kd d(y_f)/dt,  y_f first-order filtered measurement with time constant tf
    u is clamped to [u_min, u_max]

Derivative acts on the measurement (no derivative kick at the PEEP -> PIP step); ``b`` weights the
set-point in the proportional term. Off inspiration (expiratory valve open) the output is 0 and the
state is reset, so every breath starts bumplessly from the same state.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

#: valid command range of the inspiratory valve, %
U_MIN_PCT, U_MAX_PCT = 0.0, 100.0


@dataclass
class PIDState:
    """Per-loop controller state: integral (%), filtered measurement (cmH2O), and whether the loop
    starts afresh at this step (its filter is then initialised from the measurement)."""

    integral: np.ndarray
    y_f: np.ndarray
    fresh: np.ndarray


@dataclass(frozen=True)
class PID:
    """Discrete PID for airway-pressure control (see module docstring for the law).

    Attributes
    ----------
    kp, ki, kd : float or ndarray
        Gains, %/cmH2O, %/(cmH2O·s), %·s/cmH2O. Arrays of shape (n_batch,) run a batch of controllers.
    dt : float
        Sample period, s.
    b : float
        Set-point weight of the proportional term (0..1).
    tf : float or None
        Derivative filter time constant, s (default: 2 dt).
    bias : float or ndarray
        Constant feed-forward on the command, % (e.g. the valve's cracking command).
    u_min, u_max : float
        Output clamp, %.
    """

    kp: float | np.ndarray
    ki: float | np.ndarray
    kd: float | np.ndarray
    dt: float
    b: float = 1.0
    tf: float | None = None
    bias: float | np.ndarray = 0.0
    u_min: float = U_MIN_PCT
    u_max: float = U_MAX_PCT

    name = "pid"

    def init(self, n: int) -> PIDState:
        """Reset state for ``n`` loops."""
        z = np.zeros(n)
        return PIDState(integral=z.copy(), y_f=z.copy(), fresh=np.ones(n, bool))

    def step(self, state: PIDState, r: np.ndarray, y: np.ndarray, active: np.ndarray) -> np.ndarray:
        """One control step for every loop; updates ``state`` in place and returns u (%).

        Parameters
        ----------
        r, y : ndarray (n,)
            Target and measured airway pressure, cmH2O.
        active : ndarray of bool (n,)
            Inspiration (controller on). Inactive loops output 0 and are reset.
        """
        tf = 2.0 * self.dt if self.tf is None else self.tf
        alpha = self.dt / (tf + self.dt)
        # bumpless start: the filter starts at the first measurement of the breath
        y_f_prev = np.where(state.fresh, y, state.y_f)
        y_f = y_f_prev + alpha * (y - y_f_prev)
        d = -np.asarray(self.kd) * (y_f - y_f_prev) / self.dt
        e = r - y
        u_raw = self.bias + np.asarray(self.kp) * (self.b * r - y) + state.integral + d
        u = np.clip(u_raw, self.u_min, self.u_max)
        # conditional integration: do not integrate further into saturation
        winding = ((u_raw >= self.u_max) & (e > 0)) | ((u_raw <= self.u_min) & (e < 0))
        integral = state.integral + np.where(winding, 0.0, np.asarray(self.ki) * self.dt * e)
        u = np.where(active, u, 0.0)
        state.integral = np.where(active, integral, 0.0)
        state.y_f = np.where(active, y_f, y)
        state.fresh = ~active
        return u
