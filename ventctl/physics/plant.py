"""The plant a pressure controller drives: inspiratory valve + (circuit) + lung, from u_in (%) to the
measured airway pressure (cmH2O).

:class:`Plant` joins a valve (:mod:`ventctl.physics.valve`) and a :class:`~ventctl.physics.lung.LungModel`
into one set of CasADi equations ``dx/dt = F(x, u_in)``, ``P = H(x, u_in)``, handed out as a
``control.nlsys`` (:meth:`Plant.nlsys`) and linearised exactly with CasADi Jacobians
(:meth:`Plant.linearize`). During inspiration the expiratory valve is closed (``r_exhale=None``); with
``r_exhale`` given the exhalation limb is open towards PEEP and the flow into the patient is
``Q = Q_valve - (P - PEEP)/r_exhale`` (solved with the lung's Newton loop).

**Operating points.** The valve's small-signal gain varies by > 100× over its range (tanh valve), so
the plant is linearised where it operates:

- :meth:`Plant.operating_point` at a command u0: valve flow ``Q_v = q(u0)``. With a leak or an open
  exhalation limb the plant has an equilibrium ``G P + (P - PEEP)/r_exhale = Q_v`` and that is the
  default pressure. Without either there is none (the lung fills while the valve delivers flow), so a
  pressure must be given: the point is then the **quasi-static rise** through that pressure — the valve
  flow minus the leak goes through the airway, every compartment sits at the alveolar pressure
  ``P - ΔP_aw(Q_aw)``.
- :meth:`Plant.operating_point_at_pressure` at a plateau pressure P: during a plateau the lung volume is
  constant, so the valve supplies exactly what leaves — the leak ``G P`` plus the exhalation flow. With
  no leak and the exhalation valve closed that is 0 and the valve is closed (gain 0): this raises, and
  asks for an explicit flow — e.g. the **mid-rise flow** :meth:`Plant.rise_flow` that carries the lung
  from PEEP to P in a given rise time.

Delays (``sensor_delay``, valve dead time) are not ODEs: :meth:`Plant.nlsys` leaves them out,
:meth:`Plant.linearize` appends their Padé approximations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.errors import ModelError
from ventctl.lazy import lazy_module
from ventctl.physics.lung import PADE_ORDER_DEFAULT, LungModel
from ventctl.physics.valve import TanhValve, ValveDynamics

ca = lazy_module("casadi")
control = lazy_module("control")

#: default rise time used to define a mid-rise operating flow, s
RISE_TIME_DEFAULT_S = 0.3


@dataclass(frozen=True)
class OperatingPoint:
    """Where the plant is linearised.

    Attributes
    ----------
    u0 : float
        Valve command, %.
    flow : float
        Valve flow, L/s.
    pressure : float
        Airway pressure, cmH2O.
    valve_gain : float
        Small-signal valve gain dq/du at u0, (L/s)/%.
    lung_flow : float
        Flow through the airway into the lung, L/s (0 at an equilibrium).
    state : ndarray
        Plant state (lung states, then the valve flow when the valve has dynamics).
    """

    u0: float
    flow: float
    pressure: float
    valve_gain: float
    lung_flow: float
    state: np.ndarray


@dataclass(frozen=True)
class LinearizedPlant:
    """A linear model of the plant at one operating point: ``sys`` from u_in (%) to P (cmH2O)."""

    op: OperatingPoint
    sys: control.StateSpace


class Plant:
    """Valve + lung as one nonlinear system from u_in (%) to airway pressure (cmH2O).

    Parameters
    ----------
    lung : LungModel
        The lung (with its circuit compliance, leak, sensor delay effects).
    valve
        :class:`~ventctl.physics.valve.TanhValve` (default), :class:`~ventctl.physics.valve.TableValve`
        (its ``branch`` characteristic), or :class:`~ventctl.physics.valve.ValveDynamics` around either
        (adds the valve flow as a state; dead time Padé in :meth:`linearize`).
    r_exhale : float, optional
        Resistance of the open exhalation limb, cmH2O/(L/s); None (default) = expiratory valve closed.
    peep : float, optional
        Pressure the exhalation limb empties towards, cmH2O (default: the lung's P0).
    """

    def __init__(self, lung: LungModel, valve=None, r_exhale: float | None = None, peep: float | None = None):
        self.lung = lung
        self.valve = valve if valve is not None else TanhValve()
        if r_exhale is not None and not r_exhale > 0:
            raise ModelError(f"plant: r_exhale must be a positive resistance in cmH2O/(L/s) or None, not {r_exhale!r}")
        self.r_exhale = r_exhale
        self.g = 0.0 if r_exhale is None else 1.0 / r_exhale
        self.peep = float(lung.P0 if peep is None else peep)
        self.dynamic = isinstance(self.valve, ValveDynamics)
        eq = lung.equations
        if eq.improper and not self.dynamic:
            raise ModelError(f"plant with {lung.name}: an inertance without circuit_compliance makes the "
                             f"pressure depend on d(u_in)/dt (improper); add circuit_compliance or valve "
                             f"dynamics (ValveDynamics)")
        nl = len(eq.state_names)
        self.state_names = tuple(eq.state_names) + (("Q_valve",) if self.dynamic else ())
        x, u = ca.SX.sym("x", len(self.state_names)), ca.SX.sym("u_in")
        pv = ca.DM(lung.param_vector())
        q_static = self.valve.casadi_flow(u)
        if self.dynamic:
            qv = x[nl]
            dqv = (q_static - qv) / self.valve.tau
            qd = dqv if eq.improper else 0.0
        else:
            qv, qd = q_static, 0.0
        dx = eq.f_cmd(x[:nl], qv, self.g, self.peep, qd, pv)
        if self.dynamic:
            dx = ca.vertcat(dx, dqv)
        y = eq.h_cmd(x[:nl], qv, self.g, self.peep, qd, pv)
        self._F = ca.Function("plant_f", [x, u], [dx])
        self._H = ca.Function("plant_h", [x, u], [y])
        self._J = ca.Function("plant_jacobians", [x, u], [ca.jacobian(dx, x), ca.jacobian(dx, u),
                                                          ca.jacobian(y, x), ca.jacobian(y, u)])

    # ------------------------------------------------------------ nonlinear system
    def dynamics(self, x, u) -> np.ndarray:
        """dx/dt at state x and command u (%)."""
        return np.asarray(self._F(np.asarray(x, float), float(np.ravel(u)[0]))).ravel()

    def output(self, x, u) -> float:
        """Airway pressure (cmH2O, before the sensor delay) at state x and command u."""
        return float(self._H(np.asarray(x, float), float(np.ravel(u)[0])))

    def nlsys(self) -> control.NonlinearIOSystem:
        """The plant as ``control.nlsys`` (input ``u_in`` %, output ``P`` cmH2O; delays left out)."""
        return control.nlsys(lambda t, x, u, params: self.dynamics(x, u),
                             lambda t, x, u, params: np.array([self.output(x, u)]),
                             states=list(self.state_names), inputs=["u_in"], outputs=["P"],
                             name=f"plant[{self.lung.name}]")

    # ------------------------------------------------------------ operating points
    def operating_point(self, u0: float, pressure: float | None = None) -> OperatingPoint:
        """Operating point at command ``u0`` (%): the equilibrium when there is one (leak or open
        exhalation limb), else the quasi-static rise through ``pressure`` (required then)."""
        lung = self.lung
        qv = float(self.valve.flow(u0))
        G = float(lung.params.get("G", 0.0))
        if pressure is None:
            if G + self.g <= 0.0:
                raise ModelError(f"plant with {lung.name}: no steady state at u_in = {u0:g} % (no leak and the "
                                 f"exhalation valve closed: the lung fills); give pressure= (the pressure of "
                                 f"the rise to linearise at)")
            pressure = (qv + self.g * self.peep) / (G + self.g)
        p = float(pressure)
        q_sensor = qv - self.g * (p - self.peep)
        q_aw = q_sensor - G * p
        x = lung.state_at_output(p, q_sensor)
        if self.dynamic:
            x = np.append(x, qv)
        return OperatingPoint(float(u0), qv, p, float(self.valve.gain(u0)), q_aw, x)

    def operating_point_at_pressure(self, pressure: float, flow: float | None = None) -> OperatingPoint:
        """Operating point on a pressure plateau at ``pressure`` (cmH2O).

        The valve flow is ``flow`` when given (e.g. :meth:`rise_flow`), else what leaves the patient at
        that pressure: leak ``G P`` plus the open exhalation limb's ``(P - PEEP)/r_exhale``. The command
        is the valve's inverse at that flow.
        """
        G = float(self.lung.params.get("G", 0.0))
        q = G * pressure + self.g * (pressure - self.peep) if flow is None else float(flow)
        if not q > 0.0:
            raise ModelError(f"plant with {self.lung.name}: on a plateau at {pressure:g} cmH2O with no leak and "
                             f"the exhalation valve closed the valve flow is 0 (valve closed, gain 0); give "
                             f"flow= (e.g. plant.rise_flow({pressure:g})) or add a leak")
        if q > self.valve.q_max:
            raise ModelError(f"plant: flow {q:g} L/s at {pressure:g} cmH2O exceeds the valve's maximum "
                             f"{self.valve.q_max:g} L/s")
        u0 = float(self.valve.inverse(q))
        return self.operating_point(u0, pressure)

    def rise_flow(self, pressure: float, peep: float | None = None, rise_time: float = RISE_TIME_DEFAULT_S) -> float:
        """Mid-rise flow (L/s): the mean flow that raises the static compliance (lung + circuit) from
        ``peep`` to ``pressure`` in ``rise_time`` s, plus the leak at ``pressure``."""
        peep = self.peep if peep is None else peep
        G = float(self.lung.params.get("G", 0.0))
        return self.lung.static_compliance() * (pressure - peep) / rise_time + G * pressure

    # ------------------------------------------------------------ linearisation
    def jacobians(self, op: OperatingPoint):
        """Exact CasADi Jacobians ``(A, B, C, D)`` at an operating point (no delays)."""
        return tuple(np.atleast_2d(np.asarray(m, dtype=float)) for m in self._J(op.state, op.u0))

    def linearize(self, u0, pressure: float | None = None, delays: bool = True,
                  pade_order: int = PADE_ORDER_DEFAULT) -> control.StateSpace:
        """Linear plant (``control.StateSpace``, input u_in deviation %, output P deviation cmH2O) at an
        :class:`OperatingPoint` or at command ``u0`` (see :meth:`operating_point`), from the exact CasADi
        Jacobian; with ``delays`` the valve dead time and the sensor delay as Padé approximations."""
        op = u0 if isinstance(u0, OperatingPoint) else self.operating_point(u0, pressure)
        A, B, C, D = self.jacobians(op)
        sys = control.ss(A, B, C, D)
        names = list(self.state_names)
        if delays and self.dynamic and self.valve.dead_time > 0:
            pade = control.ss(control.tf(*control.pade(self.valve.dead_time, pade_order)))
            sys = control.series(pade, sys)          # series(first, second): first's states come first
            names = [f"dead_time{i}" for i in range(pade.nstates)] + names
        if delays and self.lung.delay > 0:
            pade = control.ss(control.tf(*control.pade(self.lung.delay, pade_order)))
            sys = control.series(sys, pade)
            names = names + [f"sensor_delay{i}" for i in range(pade.nstates)]
        return control.ss(sys.A, sys.B, sys.C, sys.D, inputs=["u_in"], outputs=["P"], states=names,
                          name=f"plant_at_u{op.u0:.4g}".replace(".", "p"))

    def linear_family(self, u_grid, pressure: float | None = None, delays: bool = True) -> list[LinearizedPlant]:
        """Linear models over a grid of commands (%), each with its operating point (and valve gain)."""
        out = []
        for u0 in np.atleast_1d(u_grid):
            op = self.operating_point(float(u0), pressure)
            out.append(LinearizedPlant(op, self.linearize(op, delays=delays)))
        return out
