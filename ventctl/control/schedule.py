"""Gain scheduling across operating points of the tanh valve.

The valve's small-signal gain ``g(u0)`` changes by more than 100x over u_in, so the loop gain of a
fixed command-domain PID does too: a PID tuned at the steep middle is sluggish where the valve is
nearly closed, one tuned there is unstable in the middle. A schedule designs one PID per operating
point from the family of linearisations of the whole plant (:meth:`ventctl.control.tuning.LinearPlant.from_plant`,
at the plant's own operating point) and interpolates
the gains between them on a scheduling variable:

- ``"u"``: the controller's own previous command u_in (%), the operating point itself;
- ``"setpoint"``: the pressure target (cmH2O), mapped to an operating point through the valve command
  that delivers the mean rise flow :meth:`~ventctl.physics.plant.Plant.rise_flow` (the flow that
  carries the lung and circuit to ``r`` in ``rise_time``).

The scheduled controller keeps the PID law of :class:`~ventctl.control.pid.PID` (integral stored in %,
so a gain change does not bump the output). Margins are reported at every design point, and "frozen"
margins at points between them (the interpolated gains on that point's linearisation).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.control.pid import PID, PIDState, U_MAX_PCT, U_MIN_PCT
from ventctl.control.tuning import LinearPlant, TunedPID, analyse, design
from ventctl.defaults import DT_S
from ventctl.errors import VentctlError
from ventctl.physics.plant import RISE_TIME_DEFAULT_S, Plant

#: default operating points of a u-schedule, % (from nearly closed to nearly saturated)
U_POINTS_DEFAULT = (27.0, 31.0, 35.0, 39.0, 43.3, 47.0, 51.0)


@dataclass(frozen=True)
class Schedule:
    """A gain table on a scheduling variable.

    Attributes
    ----------
    variable : str
        ``"u"`` (%) or ``"setpoint"`` (cmH2O).
    points : ndarray
        Scheduling-variable values of the table (increasing).
    u0 : ndarray
        Operating point (valve command, %) of each row.
    kp, ki, kd : ndarray
        Gains per row, %/cmH2O, %/(cmH2O s), % s/cmH2O.
    designs : list of TunedPID
        The design at each point (margins, predicted step).
    """

    variable: str
    points: np.ndarray
    u0: np.ndarray
    kp: np.ndarray
    ki: np.ndarray
    kd: np.ndarray
    designs: list

    def gains_at(self, v):
        """Interpolated (kp, ki, kd) at scheduling value(s) ``v`` (held constant beyond the table)."""
        return (np.interp(v, self.points, self.kp), np.interp(v, self.points, self.ki),
                np.interp(v, self.points, self.kd))

    def table(self) -> list[dict]:
        """One row per design point: variable value, u0, gains, margins, predicted overshoot."""
        return [{self.variable: float(p), "u0": float(u), "kp": d.kp, "ki": d.ki, "kd": d.kd,
                 "margins": d.margins.to_dict(), "predicted": d.predicted}
                for p, u, d in zip(self.points, self.u0, self.designs)]

    def frozen_margins(self, plant_at, between: int = 1) -> list[dict]:
        """Margins of the interpolated gains at points midway between design points, each on its own
        linearisation (``plant_at(v)`` -> LinearPlant)."""
        out = []
        for a, b in zip(self.points[:-1], self.points[1:]):
            for f in np.linspace(0, 1, between + 2)[1:-1]:
                v = a + f * (b - a)
                kp, ki, kd = self.gains_at(v)
                m, pred = analyse(float(kp), float(ki), float(kd), plant_at(v))
                out.append({self.variable: float(v), "kp": float(kp), "ki": float(ki), "margins": m.to_dict(),
                            "predicted": pred})
        return out


def u_schedule(plant: Plant, dt: float = DT_S, method: str = "simc", points=U_POINTS_DEFAULT,
               pressure: float | None = None, **kw) -> Schedule:
    """Schedule on u_in: one ``method`` design per operating point in ``points`` (%), each on the whole
    plant linearised there (on the rise through ``pressure``, cmH2O, for a lung without a leak)."""
    pts = np.asarray(sorted(points), float)
    designs = [design(method, LinearPlant.from_plant(plant, float(u), pressure, dt), **kw) for u in pts]
    return _schedule("u", pts, pts, designs)


def setpoint_schedule(plant: Plant, pressures, dt: float = DT_S, method: str = "simc",
                      rise_time: float = RISE_TIME_DEFAULT_S, **kw) -> Schedule:
    """Schedule on the pressure set point: the design at each pressure in ``pressures`` (cmH2O) on the
    plant linearised on the rise through it at the mean rise flow (:meth:`Plant.rise_flow`)."""
    pts = np.asarray(sorted(pressures), float)
    if np.any(pts <= plant.peep):
        raise VentctlError(f"set-point schedule: every pressure must exceed PEEP ({plant.peep:g} cmH2O)")
    ops = [plant.operating_point_at_pressure(float(p), flow=plant.rise_flow(float(p), rise_time=rise_time))
           for p in pts]
    designs = [design(method, LinearPlant.from_plant(plant, op, dt=dt), **kw) for op in ops]
    return _schedule("setpoint", pts, [op.u0 for op in ops], designs)


def _schedule(var, pts, u0, designs: list[TunedPID]) -> Schedule:
    return Schedule(variable=var, points=pts, u0=np.asarray(u0, float),
                    kp=np.array([d.kp for d in designs]), ki=np.array([d.ki for d in designs]),
                    kd=np.array([d.kd for d in designs]), designs=designs)


@dataclass
class ScheduledState(PIDState):
    """PID state plus the previous command (%), the u-schedule's variable."""

    u_prev: np.ndarray = None


@dataclass(frozen=True)
class ScheduledPID:
    """PID whose gains follow a :class:`Schedule` (same law and interface as :class:`PID`).

    Attributes
    ----------
    schedule : Schedule
    dt : float
        Sample period, s.
    b, tf, bias, u_min, u_max
        As :class:`PID`.
    """

    schedule: Schedule
    dt: float
    b: float = 1.0
    tf: float | None = None
    bias: float = 0.0
    u_min: float = U_MIN_PCT
    u_max: float = U_MAX_PCT

    name = "scheduled_pid"

    def init(self, n: int) -> ScheduledState:
        z = np.zeros(n)
        return ScheduledState(integral=z.copy(), y_f=z.copy(), fresh=np.ones(n, bool),
                              u_prev=np.full(n, float(self.schedule.points[0])))

    def step(self, state: ScheduledState, r, y, active) -> np.ndarray:
        """One step for every loop (see :meth:`PID.step`); gains from the schedule at the previous
        command (``u``) or at the target (``setpoint``)."""
        v = state.u_prev if self.schedule.variable == "u" else np.asarray(r, float)
        kp, ki, kd = self.schedule.gains_at(v)
        pid = PID(kp=kp, ki=ki, kd=kd, dt=self.dt, b=self.b, tf=self.tf, bias=self.bias,
                  u_min=self.u_min, u_max=self.u_max)
        u = pid.step(state, r, y, active)
        state.u_prev = np.where(active, u, float(self.schedule.points[0]))
        return u
