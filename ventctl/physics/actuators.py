"""Actuators of a real ventilator: the blower-fed inhale pinch valve and the exhale pinch valve.

Beside the command -> flow valves of :mod:`ventctl.physics.valve` (which ignore the circuit pressure),
these model what RespiraWorks' ventilator does (identified from its own recordings by
:mod:`ventctl.twin.actuators`). Commands are the firmware's 0-1 valve positions, pressure cmH2O,
flow L/s.

Inhale (blower at full power behind a pinch valve), an orifice fed from a supply pressure that
falls with the flow drawn (the blower's fan curve, linearised: an internal resistance
``P_supply(q) = P_0 − R_b q``)::

    q_in = g_in(u_eff) · sqrt(max(P_supply(q_in) − P, 0))
         = sqrt(g⁴R_b²/4 + g²·max(P_0 − P, 0)) − g²R_b/2       (the positive root)

``R_b = 0``: a stiff supply. (A droop in q² would not be identifiable: it only rescales g.)

Exhale (pinch valve to atmosphere), a command-dependent opening with a pressure-flow exponent n
(0.5 = turbulent orifice, 1 = laminar)::

    q_ex = g_ex(u_eff) · sign(P) · |P|^n

``g(u)`` is a monotone piecewise-linear opening curve through fixed command knots (its value at the
lowest knot is the valve's leakage when "closed"), in L/s per cmH2O^0.5 (inhale) or per cmH2O^n
(exhale). The effective command ``u_eff`` is the command after a backlash (play) of width
``hysteresis`` (the pinch mechanism's dead band on reversal) and a first-order lag ``tau_s`` with a
transport delay of ``delay_steps`` samples: the opening follows the command, the pressure acts at once.

:class:`VentilatorActuators` bundles both for a closed-loop driver: vectorised over a batch of
loops, ``init(n)`` then ``step(state, u_in, u_ex, p) -> (q_in, q_ex)`` at the sample period, or the
memoryless :meth:`VentilatorActuators.static` (commands, pressure) -> (inhale flow, exhale flow,
exhale conductance).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import scipy.signal

from ventctl.errors import ModelError
from ventctl.units import PERCENT_PER_FRACTION

#: pressure scale below which the exhale conductance q/P is taken as its limit, cmH2O
CONDUCTANCE_P_MIN_CMH2O = 0.5


def _monotone(name: str, knots, values):
    k, v = np.asarray(knots, float), np.asarray(values, float)
    if k.ndim != 1 or k.shape != v.shape or len(k) < 2 or np.any(np.diff(k) <= 0):
        raise ModelError(f"{name}: opening knots must be strictly increasing and match the values")
    if np.any(v < 0) or np.any(np.diff(v) < -1e-12) or not np.all(np.isfinite(v)):
        raise ModelError(f"{name}: opening values must be finite, >= 0 and non-decreasing")
    return k, v


def backlash(u: np.ndarray, width: float, u0=None) -> np.ndarray:
    """Play operator along the last axis: the output follows the input only once it has moved more
    than ``width / 2`` away (a dead band on reversal). ``u0`` is the initial output (default the
    first input)."""
    u = np.asarray(u, float)
    if width <= 0:
        return u.copy()
    h = width / 2
    if u.ndim == 1:  # the common case (a recording): plain floats are ~100x faster than numpy scalars
        y = float(u[0] if u0 is None else u0)
        out1 = []
        for x in u.tolist():
            y = x - h if y < x - h else (x + h if y > x + h else y)
            out1.append(y)
        return np.array(out1)
    out = np.empty_like(u)
    y = u[..., 0].copy() if u0 is None else np.broadcast_to(np.asarray(u0, float), u.shape[:-1]).copy()
    for k in range(u.shape[-1]):
        y = np.clip(y, u[..., k] - h, u[..., k] + h)
        out[..., k] = y
    return out


def lag(u: np.ndarray, tau_s: float, dt: float, delay_steps: int = 0) -> np.ndarray:
    """First-order lag (exact zero-order-hold discretisation, starting at rest at the first input)
    and a transport delay of whole samples, along the last axis."""
    u = np.asarray(u, float)
    if delay_steps > 0:
        u = np.concatenate([np.repeat(u[..., :1], delay_steps, axis=-1), u[..., :-delay_steps]], axis=-1)
    if tau_s <= 0:
        return u.copy()
    a = np.exp(-dt / tau_s)
    zi = (a * u[..., :1])  # steady state at the first sample
    y, _ = scipy.signal.lfilter([1 - a], [1, -a], u, axis=-1, zi=zi)
    return y


@dataclass(frozen=True)
class _Valve:
    knots: tuple
    opening: tuple
    tau_s: float = 0.0
    delay_steps: int = 0
    hysteresis: float = 0.0

    def __post_init__(self):
        _monotone(type(self).__name__, self.knots, self.opening)
        if not (self.tau_s >= 0 and self.hysteresis >= 0 and self.delay_steps >= 0):
            raise ModelError(f"{type(self).__name__}: tau_s, hysteresis and delay_steps must be >= 0")

    def g(self, u) -> np.ndarray:
        """Opening at command ``u`` (0-1), flow units per pressure unit (module docstring)."""
        return np.interp(np.asarray(u, float), self.knots, self.opening)

    def effective(self, u: np.ndarray, dt: float) -> np.ndarray:
        """The effective command along the last axis (backlash, then delay and lag)."""
        return lag(backlash(u, self.hysteresis), self.tau_s, dt, self.delay_steps)

    def flow_sequence(self, u: np.ndarray, p: np.ndarray, dt: float) -> np.ndarray:
        """Flow along command and pressure sequences (last axis time, sample period ``dt`` s), L/s."""
        return self.flow(self.effective(u, dt), p)


@dataclass(frozen=True)
class InhalePinchValve(_Valve):
    """Blower-fed inhale pinch valve (module docstring).

    Attributes
    ----------
    knots : tuple of float
        Command knots, 0-1.
    opening : tuple of float
        g_in at the knots, L/s/cmH2O^0.5 (non-decreasing).
    supply_cmh2o : float
        Blower pressure behind the valve at zero flow, P_0, cmH2O.
    supply_droop : float
        Fall of the supply pressure with the flow drawn, R_b, cmH2O/(L/s) (0: stiff supply).
    tau_s, delay_steps, hysteresis : float, int, float
        Opening lag (s), transport delay (samples), backlash width (0-1 command).
    """

    supply_cmh2o: float = 60.0
    supply_droop: float = 0.0

    def flow(self, u_eff, p) -> np.ndarray:
        """Static flow at an effective command ``u_eff`` (0-1) and circuit pressure ``p`` (cmH2O), L/s."""
        g2 = self.g(u_eff) ** 2
        head = np.maximum(self.supply_cmh2o - np.asarray(p, float), 0.0)
        if self.supply_droop == 0.0:
            return np.sqrt(g2 * head)
        half = 0.5 * g2 * self.supply_droop
        return g2 * head / (np.sqrt(half * half + g2 * head) + half)  # the root, without cancellation


@dataclass(frozen=True)
class ExhalePinchValve(_Valve):
    """Exhale pinch valve to atmosphere (module docstring).

    Attributes
    ----------
    knots, opening : tuple of float
        Command knots (0-1) and g_ex there, L/s/cmH2O^n (non-decreasing).
    exponent : float
        Pressure-flow exponent n (0.5 orifice .. 1 laminar).
    tau_s, delay_steps, hysteresis : float, int, float
        As :class:`InhalePinchValve`.
    """

    exponent: float = 0.5

    def flow(self, u_eff, p) -> np.ndarray:
        """Static flow out at an effective command ``u_eff`` (0-1) and pressure ``p`` (cmH2O), L/s."""
        p = np.asarray(p, float)
        return self.g(u_eff) * np.sign(p) * np.abs(p) ** self.exponent

    def conductance(self, u_eff, p) -> np.ndarray:
        """q_ex / P, L/s/cmH2O (the chord conductance; at |P| below ``CONDUCTANCE_P_MIN_CMH2O`` the
        value there, so it stays finite for n < 1)."""
        pa = np.maximum(np.abs(np.asarray(p, float)), CONDUCTANCE_P_MIN_CMH2O)
        return self.g(u_eff) * pa ** (self.exponent - 1.0)


@dataclass
class ActuatorState:
    """Per-loop state of :class:`VentilatorActuators`: backlash outputs, lagged commands (0-1) and
    the delay lines (n, delay_steps) of both valves."""

    play_in: np.ndarray
    play_ex: np.ndarray
    lag_in: np.ndarray
    lag_ex: np.ndarray
    line_in: np.ndarray
    line_ex: np.ndarray


@dataclass(frozen=True)
class VentilatorActuators:
    """Both valves of the ventilator, for a closed-loop driver (module docstring).

    Attributes
    ----------
    inhale : InhalePinchValve
    exhale : ExhalePinchValve
    dt : float
        Sample period the dynamics are stepped at, s.
    """

    inhale: InhalePinchValve
    exhale: ExhalePinchValve
    dt: float = 0.01
    #: commands (0-1) both valves have held before a loop starts (:meth:`init`'s defaults): the
    #: closed inhale and open exhale valve of an idle ventilator, or the PEEP-holding commands
    #: (:meth:`holding_output`) for a loop that starts in a steady expiration
    rest_commands: tuple = (0.0, 1.0)

    def holding_output(self, inhale_command, exhale_command, p, q_lung: float = 0.0) -> float:
        """The controller output ``out`` (0-1) whose valve commands hold pressure ``p`` (cmH2O) at rest:
        inhale flow = exhale flow + ``q_lung`` (L/s, e.g. a leak's flow at ``p``), with the commands
        ``inhale_command(out)``, ``exhale_command(out)`` (0-1). The end of [0, 1] nearer the balance
        when none holds it."""
        from scipy.optimize import brentq

        def excess(out):
            return float(self.inhale.flow(inhale_command(out), p) - self.exhale.flow(exhale_command(out), p) - q_lung)
        lo, hi = excess(0.0), excess(1.0)
        if lo >= 0 or hi <= 0:
            return 0.0 if lo >= 0 else 1.0
        return float(brentq(excess, 0.0, 1.0, xtol=1e-9))

    def static(self, u_in, u_ex, p) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Memoryless map (inhale command, exhale command 0-1, pressure cmH2O) -> (inhale flow L/s,
        exhale flow L/s, exhale conductance L/s/cmH2O); broadcasts."""
        return self.inhale.flow(u_in, p), self.exhale.flow(u_ex, p), self.exhale.conductance(u_ex, p)

    def init(self, n: int, u_in0=None, u_ex0=None) -> ActuatorState:
        """State of ``n`` loops at rest at commands ``u_in0``, ``u_ex0`` (0-1; scalars or shape (n,);
        default :attr:`rest_commands`)."""
        u_in0 = self.rest_commands[0] if u_in0 is None else u_in0
        u_ex0 = self.rest_commands[1] if u_ex0 is None else u_ex0
        def f(x):
            return np.broadcast_to(np.asarray(x, float), (n,)).copy()

        def line(x, d):  # (n, d) delay line, (n, 0) without delay
            return np.repeat(f(x)[:, None], d, axis=1)
        return ActuatorState(f(u_in0), f(u_ex0), f(u_in0), f(u_ex0),
                             line(u_in0, self.inhale.delay_steps), line(u_ex0, self.exhale.delay_steps))

    def _advance(self, v: _Valve, u, play, lagged, line):
        h = v.hysteresis / 2
        play = np.clip(play, u - h, u + h)
        if line.shape[1]:
            delayed, line = line[:, 0].copy(), np.concatenate([line[:, 1:], play[:, None]], axis=1)
        else:
            delayed = play
        a = np.exp(-self.dt / v.tau_s) if v.tau_s > 0 else 0.0
        lagged = a * lagged + (1 - a) * delayed
        return lagged, play, line

    def _advance_both(self, state: ActuatorState, u_in, u_ex) -> None:
        u_in, u_ex = np.asarray(u_in, float), np.asarray(u_ex, float)
        state.lag_in, state.play_in, state.line_in = self._advance(self.inhale, u_in, state.play_in, state.lag_in,
                                                                  state.line_in)
        state.lag_ex, state.play_ex, state.line_ex = self._advance(self.exhale, u_ex, state.play_ex, state.lag_ex,
                                                                  state.line_ex)

    def step(self, state: ActuatorState, u_in, u_ex, p) -> tuple[np.ndarray, np.ndarray]:
        """Advance one sample with commands ``u_in``, ``u_ex`` (0-1, shape (n,)) at pressure ``p``
        (cmH2O); returns (inhale flow, exhale flow), L/s. Matches :meth:`_Valve.flow_sequence`."""
        self._advance_both(state, u_in, u_ex)
        return self.inhale.flow(state.lag_in, p), self.exhale.flow(state.lag_ex, p)

    # -- the sampled plant's actuator protocol (ventctl.sim.actuator.Actuator) ------------------------
    @property
    def g_max(self) -> float:
        """Largest exhale chord conductance (valve fully open, at ``CONDUCTANCE_P_MIN_CMH2O``), L/s/cmH2O."""
        return float(self.exhale.conductance(self.exhale.knots[-1], 0.0))

    def inputs(self, state: ActuatorState, u_in, u_out, p):
        """One sample for :class:`~ventctl.sim.plant.SampledPlant`: inhale command ``u_in`` in %,
        exhale command ``u_out`` 0-1 (a ``commands_exhale`` controller's), pressure ``p`` cmH2O of the
        previous sample. Returns ``(q_in L/s, exhale chord conductance L/s/cmH2O, 0.0)``: the exhale
        valve vents to atmosphere (0 cmH2O gauge).

        The driver's own sample convention already puts one sample between a pressure and the
        command computed from it (the firmware logs both in the same loop), so a closed loop uses
        :meth:`for_driver` to keep the recorded transport delays."""
        self._advance_both(state, np.asarray(u_in, float) / PERCENT_PER_FRACTION, u_out)
        return self.inhale.flow(state.lag_in, p), self.exhale.conductance(state.lag_ex, p), 0.0

    def for_driver(self, driver_delay_steps: int = 1) -> "VentilatorActuators":
        """The same valves with ``driver_delay_steps`` fewer samples of transport delay (never below 0):
        what the closed-loop driver's sample timing (:mod:`ventctl.sim.plant`) leaves to the actuator."""
        def cut(v):
            return dataclasses.replace(v, delay_steps=max(v.delay_steps - driver_delay_steps, 0))
        return dataclasses.replace(self, inhale=cut(self.inhale), exhale=cut(self.exhale))

    def to_dict(self) -> dict:
        """Plain data (YAML/JSON): parameters with units in their names."""
        def valve(v: _Valve, extra: dict) -> dict:
            return {"knots": [float(x) for x in v.knots], "opening": [float(x) for x in v.opening],
                    "tau_s": float(v.tau_s), "delay_steps": int(v.delay_steps),
                    "hysteresis": float(v.hysteresis), **extra}
        return {"dt_s": float(self.dt),
                "inhale": valve(self.inhale, {"supply_cmh2o": float(self.inhale.supply_cmh2o),
                                              "supply_droop_cmh2o_per_lps": float(self.inhale.supply_droop),
                                              "opening_unit": "L/s/cmH2O^0.5"}),
                "exhale": valve(self.exhale, {"exponent": float(self.exhale.exponent),
                                              "opening_unit": "L/s/cmH2O^exponent"})}

    @classmethod
    def from_dict(cls, d: dict) -> "VentilatorActuators":
        """Inverse of :meth:`to_dict`."""
        def args(v: dict) -> dict:
            return dict(knots=tuple(v["knots"]), opening=tuple(v["opening"]), tau_s=float(v["tau_s"]),
                        delay_steps=int(v["delay_steps"]), hysteresis=float(v["hysteresis"]))
        try:
            return cls(inhale=InhalePinchValve(**args(d["inhale"]), supply_cmh2o=float(d["inhale"]["supply_cmh2o"]),
                                               supply_droop=float(d["inhale"].get("supply_droop_cmh2o_per_lps", 0.0))),
                       exhale=ExhalePinchValve(**args(d["exhale"]), exponent=float(d["exhale"]["exponent"])),
                       dt=float(d["dt_s"]))
        except (KeyError, TypeError, ValueError) as e:
            raise ModelError(f"actuator parameters incomplete or invalid: {e}") from None
