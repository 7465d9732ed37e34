"""ventctl's controllers as discrete python-control systems (:class:`control.NonlinearIOSystem`).

So a user can ``control.interconnect`` them with any plant and simulate with
``control.input_output_response``. Both systems have the inputs of the batch-first controller
protocol, one loop:

- ``r``: target pressure, cmH2O;
- ``y``: measured airway pressure of the current sample, cmH2O;
- ``u_out``: expiratory-valve state, 0/1 (the controller is active, inspiration, while it is < 0.5);

and the output ``u_in``, the inspiratory-valve command, %. The sample time is the controller's ``dt``.
Timing as in every ventctl loop (:mod:`ventctl.sim.plant`): the command of step k is computed from
the measurement of step k-1, so each system keeps the last measurement as its state ``y_prev`` and
its output depends on its state, ``r`` and ``u_out`` only. A plant with direct feed-through (the
airway pressure depends on the flow applied) therefore interconnects without an algebraic loop.

- :func:`pid_nlsys`: the :class:`~ventctl.control.pid.PID` law as a pure state update, states
  ``integral`` (%), ``y_f`` (filtered measurement, cmH2O), ``fresh`` (1 when the next step starts a
  breath) and ``y_prev`` (cmH2O); initial state :func:`pid_initial_state`.
- :func:`mpc_nlsys`: the :class:`~ventctl.control.mpc.PressureMPC` (OSQP solvers, observer) is not a
  numeric state vector, so the system's states are the step counter ``k`` and ``y_prev``; the
  controller's own state is advanced once per step, in order (``input_output_response`` evaluates a
  step several times with the same inputs: the later calls get the cached result); a run starts at
  ``k = 0``. Calling steps out of order, or one step with two different inputs, raises.
"""

from __future__ import annotations

import control
import numpy as np

from ventctl.control.pid import PID, InvalidGainsError, PIDState

#: input and output names of the controller systems
INPUTS = ("r", "y", "u_out")
OUTPUTS = ("u_in",)
#: state names of :func:`pid_nlsys` and :func:`mpc_nlsys`
PID_STATES = ("integral", "y_f", "fresh", "y_prev")
MPC_STATES = ("k", "y_prev")


def _one(a, name):
    a = np.asarray(a, dtype=float)
    if a.size != 1:
        raise InvalidGainsError(f"a controller system runs one loop: {name} must be a scalar, got shape {a.shape}")
    return float(a.ravel()[0])


def pid_step_vector(pid: PID, x: np.ndarray, r: float, y: float, u_out: float) -> tuple[float, np.ndarray]:
    """One PID step as a pure function: ``(u_in, state_next)`` from the state (integral, y_f, fresh),
    the target ``r`` and measurement ``y`` (cmH2O) and the expiratory-valve state ``u_out``."""
    st = PIDState(integral=np.array([x[0]], dtype=float), y_f=np.array([x[1]], dtype=float),
                  fresh=np.array([x[2] > 0.5]))
    out = pid.step(st, np.array([r], dtype=float), np.array([y], dtype=float), np.array([u_out < 0.5]))
    return float(out[0]), np.array([st.integral[0], st.y_f[0], float(st.fresh[0])])


def pid_nlsys(pid: PID, name: str = "pid") -> control.NonlinearIOSystem:
    """The PID as a discrete :class:`control.NonlinearIOSystem` (see the module docstring).

    Raises
    ------
    InvalidGainsError
        Gains of a batch (arrays of more than one loop).
    """
    for k in ("kp", "ki", "kd", "bias"):
        _one(getattr(pid, k), k)

    def updfcn(t, x, u, params):
        return np.append(pid_step_vector(pid, x, u[0], x[3], u[2])[1], u[1])

    def outfcn(t, x, u, params):
        return np.array([pid_step_vector(pid, x, u[0], x[3], u[2])[0]])

    return control.nlsys(updfcn, outfcn, inputs=list(INPUTS), outputs=list(OUTPUTS), states=list(PID_STATES),
                         dt=pid.dt, name=name)


def pid_initial_state(pid: PID, y0: float) -> np.ndarray:
    """The state of :func:`pid_nlsys` at ``pid.init(1)`` with the measurement ``y0`` (cmH2O, e.g. PEEP)
    before the first step."""
    st = pid.init(1)
    return np.array([st.integral[0], st.y_f[0], float(st.fresh[0]), float(y0)])


class _SequentialController:
    """Runs a batch-first controller for one loop, one step per counter value, caching each step."""

    def __init__(self, controller):
        self.controller = controller
        self.state = None
        self.history: list[tuple[tuple, float]] = []

    def __call__(self, k: int, r: float, y: float, u_out: float) -> float:
        key = (float(r), float(y), float(u_out))
        if k == 0 and (not self.history or self.history[0][0] != key):
            self.state, self.history = self.controller.init(1), []
        if k < len(self.history):
            if self.history[k][0] != key:
                raise RuntimeError(f"controller system: step {k} was already taken with (r, y, u_out) = "
                                   f"{self.history[k][0]}, now called with {key}")
            return self.history[k][1]
        if k != len(self.history):
            raise RuntimeError(f"controller system: step {k} requested after step {len(self.history) - 1} "
                               "(the steps run in order from k = 0)")
        out = self.controller.step(self.state, np.array([key[0]]), np.array([key[1]]), np.array([key[2] < 0.5]))
        self.history.append((key, float(np.asarray(out).ravel()[0])))
        return self.history[k][1]


def mpc_nlsys(mpc, name: str = "mpc") -> control.NonlinearIOSystem:
    """The MPC (any controller of the batch-first protocol, one loop) as a discrete
    :class:`control.NonlinearIOSystem` with states ``k`` (step counter) and ``y_prev`` (cmH2O); initial
    state ``[0, y0]`` (see the module docstring). Give the MPC no target array, or that of one loop."""
    run = _SequentialController(mpc)

    def updfcn(t, x, u, params):
        k = int(round(float(x[0])))
        run(k, u[0], x[1], u[2])
        return np.array([k + 1.0, u[1]])

    def outfcn(t, x, u, params):
        return np.array([run(int(round(float(x[0]))), u[0], x[1], u[2])])

    return control.nlsys(updfcn, outfcn, inputs=list(INPUTS), outputs=list(OUTPUTS), states=list(MPC_STATES),
                         dt=mpc.dt, name=name)
