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

- :meth:`Plant.operating_point` at a command u0, solved on the plant's own equations ``F``, ``H``
  (every effect, the circuit compliance included). With a leak or an open exhalation limb the plant
  has an equilibrium ``F(x, u0) = 0`` and that is the default point. Without either there is none (the
  lung fills while the valve delivers flow), so a pressure must be given: the point is then the
  **quasi-static rise** through that pressure -- the state a constant valve flow carries the plant to
  after its fast transient, where every compartment and the circuit rise at one rate: the valve flow
  minus the leak splits between the circuit compliance and the airway (``Q_aw = Q_v C/(C + Ct)`` for
  one compartment), and a Rohrer resistance is linearised at ``K1 + 2 K2 |Q_aw|``.
- :meth:`Plant.operating_point_at_pressure` at a plateau pressure P: during a plateau the lung volume is
  constant, so the valve supplies exactly what leaves — the leak ``G P`` plus the exhalation flow. With
  no leak and the exhalation valve closed that is 0 and the valve is closed (gain 0): this raises, and
  asks for an explicit flow — e.g. the **mid-rise flow** :meth:`Plant.rise_flow` that carries the lung
  from PEEP to P in a given rise time.

Delays (``sensor_delay``, valve dead time) are not ODEs: :meth:`Plant.nlsys` leaves them out.
:meth:`Plant.linearize` appends their Padé approximations in continuous time; sampled (``dt`` given)
it appends them **exactly** on the sample grid, as the simulators apply them (the delay line of
:mod:`ventctl.sim.delay`, :func:`ventctl.physics.lung.delay_tf`): ``delay/dt = n + f`` samples give
``z^-n ((1 - f) + f z^-1)``. The zoh-sampled Padé is no substitute for a delay shorter than a sample:
its poles (about ``2 N / delay``, ~1000 rad/s for 5 ms) settle within the sample, so the sampled
model keeps the all-pass's instantaneous jump ``D = (-1)^N`` -- at the sample instant the plant's
resistive feed-through appears with the wrong sign (on the default lung with a 4.9 ms sensor delay
at dt 30 ms, ``P(z = -1)`` is -2.44 cmH2O/% from the Padé against +0.52 on the simulator's grid).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.errors import ModelError
from ventctl.lazy import lazy_module
from ventctl.physics.lung import PADE_ORDER_DEFAULT, LungModel, delay_tf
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
        """Operating point at command ``u0`` (%), solved on the plant's own equations.

        - ``pressure`` None: the **equilibrium** ``F(x, u0) = 0`` (needs a leak or an open exhalation
          limb; else the lung fills and there is none).
        - ``pressure`` given: the **quasi-static rise** through that pressure: the state x with
          ``H(x, u0) = pressure`` whose motion is a uniform rise, ``F(x, u0) = rate · dx_rest/dP`` (every
          compartment and the circuit rising at the same rate, the airway flow and the valve flow
          steady). This is where a constant valve flow carries the plant after its fast transient: the
          valve flow minus the leak splits between the circuit compliance and the airway, so a Rohrer
          resistance is linearised at the airway flow it really carries.

        Both are solved with :func:`scipy.optimize.root` from the rest state (exact CasADi Jacobian).

        Raises
        ------
        ModelError
            No equilibrium (no leak, exhalation valve closed) and no ``pressure``; or the solver
            does not converge.
        """
        lung = self.lung
        qv = float(self.valve.flow(u0))
        G = float(lung.params.get("G", 0.0))
        if pressure is None and G + self.g <= 0.0:
            raise ModelError(f"plant with {lung.name}: no steady state at u_in = {u0:g} % (no leak and the "
                             f"exhalation valve closed: the lung fills); give pressure= (the pressure of "
                             f"the rise to linearise at)")
        p_guess = (qv + self.g * self.peep) / (G + self.g) if pressure is None else float(pressure)
        x = self._solve_point(float(u0), qv, p_guess, rise=pressure is not None)
        p = self.output(x, u0)
        nl = len(lung.state_names)
        q_sensor = float(lung.equations.q_cmd(x[:nl], qv, self.g, self.peep, 0.0, lung.param_vector()))
        q_aw = float(lung.equations.q_aw(x[:nl], q_sensor, 0.0, lung.param_vector()))
        return OperatingPoint(float(u0), qv, float(p), float(self.valve.gain(u0)), q_aw, x)

    def _rest_state(self, p: float, qv: float) -> np.ndarray:
        x = np.asarray(self.lung.state_at_pressure(p), dtype=float)
        return np.append(x, qv) if self.dynamic else x

    def _start(self, p: float, qv: float) -> np.ndarray:
        """Start of the solver: the whole valve flow minus the leak through the airway resistance,
        the compartments at the alveolar pressure behind it, the circuit (if any) at ``p``."""
        lung = self.lung
        q = qv - float(lung.params.get("G", 0.0)) * p - self.g * (p - self.peep)
        k1, k2 = (float(v) for v in lung.equations.resistance(lung.param_vector()))
        x = np.array(lung.state_at_pressure(p - k1 * q - k2 * q * abs(q)), dtype=float)
        names = lung.state_names
        if "P_c" in names:
            x[names.index("P_c")] = p
        if "Q_aw" in names:
            x[names.index("Q_aw")] = q
        return np.append(x, qv) if self.dynamic else x

    def _solve_point(self, u0: float, qv: float, p: float, rise: bool) -> np.ndarray:
        """State of the equilibrium (``rise`` False) or of the quasi-static rise through ``p``."""
        from scipy import optimize

        n = len(self.state_names)
        # direction of a uniform rise: the derivative of the rest states with pressure (compartment
        # volumes by their compliance, the circuit pressure 1, airway and valve flows 0)
        h = 1e-4 * max(1.0, abs(p))
        direction = (self._rest_state(p + h, qv) - self._rest_state(p - h, qv)) / (2 * h)
        scale = np.maximum(np.abs(direction) * max(1.0, abs(p)), 1e-3)
        G = float(self.lung.params.get("G", 0.0))
        rate0 = (qv - G * p - self.g * (p - self.peep)) / self.lung.static_compliance()

        if rise:
            def res(z):
                x, rate = z[:n] * scale, z[n]
                return np.append((self.dynamics(x, u0) - rate * direction) / scale, self.output(x, u0) - p)
        else:
            def res(z):
                return self.dynamics(z * scale, u0) / scale

        sol = None
        # starts: the valve flow through the airway, then rest at p; Powell's hybrid method, then
        # Levenberg-Marquardt (the |Q| of a Rohrer resistance makes the residual only piecewise smooth)
        for x0 in (self._start(p, qv), self._rest_state(p, qv)):
            z0 = np.append(x0 / scale, rate0) if rise else x0 / scale
            for method in ("hybr", "lm"):
                sol = optimize.root(res, z0, method=method, tol=1e-13)
                if np.all(np.isfinite(sol.x)) and np.max(np.abs(res(sol.x))) <= 1e-8:
                    return np.asarray(sol.x[:n] * scale, dtype=float)
        what = f"the rise through {p:g} cmH2O" if rise else "the equilibrium"
        raise ModelError(f"plant with {self.lung.name}: no operating point at u_in = {u0:g} % ({what} "
                         f"did not converge: {sol.message})")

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
                  pade_order: int = PADE_ORDER_DEFAULT, dt: float | None = None) -> control.StateSpace:
        """Linear plant (``control.StateSpace``, input u_in deviation %, output P deviation cmH2O) at an
        :class:`OperatingPoint` or at command ``u0`` (see :meth:`operating_point`), from the exact CasADi
        Jacobian.

        Parameters
        ----------
        delays : bool
            Include the valve dead time (on the input) and the sensor delay (on the output).
        pade_order : int
            Order of their Padé approximations in continuous time.
        dt : float, optional
            Sample period, s. None (default): the continuous plant, delays as Padé approximations.
            Given: the plant as the simulators sample it -- ``control.c2d`` (zoh) of the delay-free
            plant, each delay exact on the sample grid (:func:`ventctl.physics.lung.delay_tf`, the
            delay line's linear interpolation for a fractional sample; see the module docstring).
        """
        op = u0 if isinstance(u0, OperatingPoint) else self.operating_point(u0, pressure)
        A, B, C, D = self.jacobians(op)
        sys = control.ss(A, B, C, D)
        names = list(self.state_names)
        if dt is not None:
            sys = control.c2d(sys, dt, method="zoh")

        def delay_ss(delay):
            return control.ss(delay_tf(delay, dt) if dt is not None
                              else control.tf(*control.pade(delay, pade_order)))

        if delays and self.dynamic and self.valve.dead_time > 0:
            d = delay_ss(self.valve.dead_time)
            sys = control.series(d, sys)          # series(first, second): first's states come first
            names = [f"dead_time{i}" for i in range(d.nstates)] + names
        if delays and self.lung.delay > 0:
            d = delay_ss(self.lung.delay)
            sys = control.series(sys, d)
            names = names + [f"sensor_delay{i}" for i in range(d.nstates)]
        return control.ss(sys.A, sys.B, sys.C, sys.D, *(() if dt is None else (dt,)), inputs=["u_in"],
                          outputs=["P"], states=names, name=f"plant_at_u{op.u0:.4g}".replace(".", "p"))

    def linear_family(self, u_grid, pressure: float | None = None, delays: bool = True) -> list[LinearizedPlant]:
        """Linear models over a grid of commands (%), each with its operating point (and valve gain)."""
        out = []
        for u0 in np.atleast_1d(u_grid):
            op = self.operating_point(float(u0), pressure)
            out.append(LinearizedPlant(op, self.linearize(op, delays=delays)))
        return out
