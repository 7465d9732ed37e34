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

Feed-forward through the valve's inverse characteristic (``valve=`` a valve with ``inverse`` and
``q_max``): the law above then computes a *flow demand* q (L/s) instead of a command, clamped to
[0, q_max], and the command is ``u = valve.inverse(q)``. The static valve nonlinearity is cancelled,
so the loop sees the lung's impedance alone and one set of gains fits every operating point; gains
are then in (L/s)/cmH2O, (L/s)/(cmH2O·s), (L/s)·s/cmH2O, and ``bias`` in L/s. (The gain of the
command-domain PID linearised at ``u0`` is the flow-domain gain divided by ``valve.gain(u0)``.)

:class:`LegacyPID` is the field's reference "PID" (People's Ventilator Project -> venti -> deluca),
kept only to replay old recordings faithfully: it is not a PID (see its docstring).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.errors import InvalidGainsError  # noqa: F401  (re-exported: ventctl.control.pid.InvalidGainsError)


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
    valve : optional
        Valve whose inverse characteristic linearises the loop (see the module docstring); the output
        clamp is then [0, valve.q_max] L/s on the flow demand.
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
    valve: object | None = None

    name = "pid"

    def __post_init__(self):
        for name in ("kp", "ki", "kd"):
            g = np.asarray(getattr(self, name), dtype=float)
            if not np.all(np.isfinite(g)) or np.any(g < 0):
                raise InvalidGainsError(f"PID gain {name} must be finite and >= 0, got {getattr(self, name)!r}")
        if not (self.dt > 0):
            raise InvalidGainsError(f"PID dt must be > 0 s, got {self.dt!r}")
        if self.tf is not None and not (self.tf >= 0):
            raise InvalidGainsError(f"PID tf must be >= 0 s, got {self.tf!r}")

    def to_nlsys(self, name: str = "pid"):
        """This PID (scalar gains) as a discrete ``control.nlsys`` (:func:`ventctl.control.systems.pid_nlsys`)."""
        from ventctl.control.systems import pid_nlsys

        return pid_nlsys(self, name)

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
        lo, hi = (0.0, float(self.valve.q_max)) if self.valve is not None else (self.u_min, self.u_max)
        u = np.clip(u_raw, lo, hi)
        # conditional integration: do not integrate further into saturation
        winding = ((u_raw >= hi) & (e > 0)) | ((u_raw <= lo) & (e < 0))
        integral = state.integral + np.where(winding, 0.0, np.asarray(self.ki) * self.dt * e)
        if self.valve is not None:
            u = np.where(u > 0.0, self.valve.inverse(u), self.u_min)
        u = np.where(active, u, 0.0)
        state.integral = np.where(active, integral, 0.0)
        state.y_f = np.where(active, y_f, y)
        state.fresh = ~active
        return u


#: time constant of the legacy controller's moving averages, s (venti/deluca ``RC = 0.5``)
LEGACY_RC_S = 0.5


@dataclass
class LegacyPIDState:
    """State of :class:`LegacyPID`: previous error P, averaged "integral" I and "derivative" D
    (all cmH2O), and whether a loop starts afresh."""

    P: np.ndarray
    I: np.ndarray
    D: np.ndarray
    fresh: np.ndarray


@dataclass(frozen=True)
class LegacyPID:
    """The field's legacy "PID" (PVP -> venti -> deluca), for replaying old recordings faithfully.

    NOT a PID: with ``decay = dt / (dt + RC)`` (RC = 0.5 s) and error ``e = r - y`` (cmH2O)::

        P = e
        I <- I + decay (e - I)            an exponential moving average of the error, not an integral
        D <- D + decay (e - P_prev - D)   a moving average of the error *difference*, not divided by dt
        u = clip(kp P + ki I + kd D, 0, 100)

    So ``ki`` and ``kd`` are in %/cmH2O like ``kp`` (no 1/s or s); there is no anti-windup (none is
    needed: the "integral" is bounded by the error) and no zero steady-state error on a plateau with a
    leak. These are the defects the background notes list; :class:`PID` is the real controller.
    Off inspiration the output is 0; with ``reset_each_breath`` (default) the averages restart at each
    inspiration like the thesis's per-breath episodes, else they run on through expiration.

    Attributes
    ----------
    kp, ki, kd : float or ndarray
        Weights of P, I, D, % per cmH2O each.
    dt : float
        Sample period, s.
    rc : float
        Time constant of the moving averages, s.
    reset_each_breath : bool
        Restart the averages at every inspiration onset.
    """

    kp: float | np.ndarray
    ki: float | np.ndarray
    kd: float | np.ndarray
    dt: float
    rc: float = LEGACY_RC_S
    reset_each_breath: bool = True

    name = "legacy_pid"

    @property
    def decay(self) -> float:
        """Weight of the newest sample in the moving averages, ``dt / (dt + rc)``."""
        return self.dt / (self.dt + self.rc)

    def init(self, n: int) -> LegacyPIDState:
        """Zero state for ``n`` loops."""
        z = np.zeros(n)
        return LegacyPIDState(P=z.copy(), I=z.copy(), D=z.copy(), fresh=np.ones(n, bool))

    def step(self, state: LegacyPIDState, r: np.ndarray, y: np.ndarray, active: np.ndarray) -> np.ndarray:
        """One step for every loop (same interface as :meth:`PID.step`); returns u (%)."""
        e = np.asarray(r, float) - np.asarray(y, float)
        restart = state.fresh & active if self.reset_each_breath else np.zeros_like(active)
        P_prev = np.where(restart, 0.0, state.P)
        I0 = np.where(restart, 0.0, state.I)
        D0 = np.where(restart, 0.0, state.D)
        a = self.decay
        I = I0 + a * (e - I0)
        D = D0 + a * (e - P_prev - D0)
        u = np.clip(np.asarray(self.kp) * e + np.asarray(self.ki) * I + np.asarray(self.kd) * D, U_MIN_PCT, U_MAX_PCT)
        run = active | (not self.reset_each_breath)
        state.P = np.where(run, e, 0.0)
        state.I = np.where(run, I, 0.0)
        state.D = np.where(run, D, 0.0)
        state.fresh = ~active
        return np.where(active, u, 0.0)
