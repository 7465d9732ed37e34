"""The closed-loop driver: controller -> actuator -> lung -> sensor, for every controller and lung.

Vectorised over a batch of loops (controllers x breaths x targets as one flat batch): every time step
is one array update for all loops, on one :class:`~ventctl.sim.plant.SampledPlant` (exact backend for
a linear lung, CasADi RK4 for the rest), with the sample timing documented there: ``u_in[t]`` is
computed from the measurement of the previous sample, ``p[t]`` is the airway pressure at the sample
with the flow of step t applied. Each loop rests at its own PEEP at the start, and its exhale path
vents to that PEEP. A loop whose pressure leaves ``[-DIVERGENCE_LIMIT_CMH2O, DIVERGENCE_LIMIT_CMH2O]``
(or is not finite) is marked unstable, its sample recorded as NaN, and its lung put back to rest at
its PEEP -- on either backend. A :class:`~ventctl.control.pid.PID` on a linear lung behind the tanh
valve runs the same loop compiled (:mod:`ventctl.sim.compiled`) when the batch is large.

Controllers follow the batch-first protocol ``init(n) -> state`` and ``step(state, r, y, active) -> u``
(``r``, ``y`` (n,) cmH2O, ``active`` (n,) bool = inspiration, ``u`` (n,) %), e.g.
:class:`ventctl.control.pid.PID` with gain arrays of shape (n,) or :class:`ventctl.control.mpc.PressureMPC`.
Two optional class attributes let a controller that runs a real ventilator's whole breath drive the
loop (e.g. :class:`ventctl.control.respiraworks.RespiraWorksPI`):

- ``always_on = True``: the controller regulates in both phases; the driver passes ``active`` all
  True (``u_out`` then only says which phase the set point is in);
- ``commands_exhale = True``: after each ``step`` the controller leaves its exhale-valve command
  (n,) in ``state.exhale``; the driver hands it to the actuator as ``u_out`` (in place of the
  phase) and records it in :attr:`ClosedLoopResult.u_out`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.sim.actuator import R_EXHALE_DEFAULT, ValveAndLimb
from ventctl.sim.compiled import pid_closed_loop
from ventctl.sim.delay import DelayLine
from ventctl.sim.plant import SampledPlant

#: pressure magnitude beyond which a simulated loop counts as diverged, cmH2O
DIVERGENCE_LIMIT_CMH2O = 1e4


@dataclass(frozen=True)
class ClosedLoopResult:
    """Trajectories of a batch of closed loops, each array (n_batch, n_steps).

    Attributes
    ----------
    pressure : airway pressure, cmH2O (noise-free, undelayed)
    measured : pressure the controller saw, cmH2O (delayed by the lung's sensor delay, with sensor noise)
    flow : net flow into the patient at the ventilator, L/s (noise-free)
    u_in : valve command, %
    u_out : expiratory valve state, 0/1 (what the actuator was given: the phase, or the exhale
        command of a ``commands_exhale`` controller)
    phase : the set point's phase, 0 inspiration / 1 expiration (the driver's ``u_out`` input; what
        breath metrics split a breath by, whatever the actuator was given)
    target : target pressure, cmH2O
    dt : sample period, s
    stable : bool (n_batch,) -- False where the trajectory diverged (non-finite or beyond
        ``DIVERGENCE_LIMIT_CMH2O``)
    """

    pressure: np.ndarray
    measured: np.ndarray
    flow: np.ndarray
    u_in: np.ndarray
    u_out: np.ndarray
    target: np.ndarray
    dt: float
    stable: np.ndarray
    phase: np.ndarray

    #: signals of :meth:`to_response`: exogenous inputs and outputs, with units
    INPUTS = ("target", "u_out")
    OUTPUTS = ("pressure", "measured", "flow", "u_in")
    UNITS = {"target": "cmH2O", "u_out": "0/1", "pressure": "cmH2O", "measured": "cmH2O", "flow": "L/s",
             "u_in": "%"}

    @property
    def time(self) -> np.ndarray:
        """Sample times, s (n_steps,)."""
        return np.arange(self.pressure.shape[1]) * self.dt

    def to_response(self, trace_labels=None):
        """The batch as a :class:`control.TimeResponseData`, one trace per loop.

        Inputs ``target`` (cmH2O) and ``u_out`` (0/1), outputs ``pressure``, ``measured`` (cmH2O),
        ``flow`` (L/s) and ``u_in`` (%); ``time`` in s. ``to_pandas()`` of the result gives a long table
        (``time``, ``trace``, one column per signal).
        """
        import control

        nb = self.pressure.shape[0]
        outputs = np.stack([getattr(self, k) for k in self.OUTPUTS])          # (n_out, n_traces, n_t)
        inputs = np.stack([getattr(self, k) for k in self.INPUTS])
        labels = list(trace_labels) if trace_labels is not None else [f"loop{i}" for i in range(nb)]
        return control.TimeResponseData(self.time, outputs, None, inputs, output_labels=list(self.OUTPUTS),
                                        input_labels=list(self.INPUTS), trace_labels=labels, multi_trace=True,
                                        title="ventctl closed loop", sysname="closed_loop", squeeze=False)


def simulate_closed_loop(lung, controller, target: np.ndarray, u_out: np.ndarray, dt: float, *,
                         valve=None, peep: float | np.ndarray | None = None,
                         r_exhale: float = R_EXHALE_DEFAULT, u_excitation: np.ndarray | None = None,
                         noise_std: float = 0.0, rng: np.random.Generator | None = None,
                         actuator=None, backend: str = "auto") -> ClosedLoopResult:
    """Run a batch of pressure-control loops on any lung (see the module docstring).

    Parameters
    ----------
    lung : LungModel
        Lung model, flow L/s -> pressure cmH2O (linear: exact backend; else RK4).
    controller
        Object with ``init(n)`` and ``step(state, r, y, active) -> u`` (batch-first protocol).
    target, u_out : ndarray (n_batch, n_steps)
        Target pressure (cmH2O) and expiratory-valve state (0/1), see :func:`ventctl.sim.waveform.target_batch`.
    dt : float
        Sample period, s.
    valve
        Static inspiratory valve of the default actuator (default :class:`~ventctl.physics.valve.TanhValve`).
    peep : float or ndarray (n_batch,), optional
        Pressure each loop's exhalation limb vents to and its lung starts at, cmH2O (default: each
        loop's first target sample).
    r_exhale : float
        Open exhalation-limb resistance of the default actuator, cmH2O/(L/s).
    u_excitation : ndarray (n_batch, n_steps), optional
        Added to the controller's command during inspiration (excitation), %; the sum is clamped to [0, 100].
    noise_std : float
        Standard deviation of the pressure-sensor noise the controller sees, cmH2O.
    rng : numpy.random.Generator, optional
        Noise source (required when ``noise_std > 0``).
    actuator : optional
        Replaces the default :class:`~ventctl.sim.actuator.ValveAndLimb` (``valve``, ``r_exhale``,
        ``peep``) by any :class:`~ventctl.sim.actuator.Actuator`; ``peep`` still sets the start.
    backend : {"auto", "exact", "rk4"}
        The :class:`~ventctl.sim.plant.SampledPlant` backend.
    """
    target = np.asarray(target, dtype=float)
    nb, nt = target.shape
    peep_b = (target[:, 0].copy() if peep is None
              else np.array(np.broadcast_to(np.asarray(peep, dtype=float), (nb,))))
    if actuator is None:
        actuator = ValveAndLimb(valve, r_exhale, peep_b)
    plant = SampledPlant(lung, dt, actuator, backend=backend)
    if noise_std <= 0 and u_excitation is None:   # a PID on the exact plant: the compiled loop
        out = pid_closed_loop(plant, controller, actuator, target, u_out, peep_b, DIVERGENCE_LIMIT_CMH2O)
        if out is not None:
            return ClosedLoopResult(target=target, dt=dt, phase=np.asarray(u_out, float), **out)
    x = plant.rest_state(peep_b)
    ctrl_state = controller.init(nb)
    act_state = actuator.init(nb)
    sensor = DelayLine(plant.delay, dt)
    # time-major buffers: each step writes one contiguous row; the result holds transposed views
    out = {k: np.empty((nt, nb)) for k in ("pressure", "flow", "u_in")}
    clean = noise_std <= 0 and plant.delay <= 0
    out["measured"] = out["pressure"] if clean else np.empty((nt, nb))
    noise = rng.normal(0.0, noise_std, size=(nt, nb)) if noise_std > 0 else None
    u_out_t = np.ascontiguousarray(np.asarray(u_out, dtype=float).T)
    active_t = np.ones_like(u_out_t, bool) if getattr(controller, "always_on", False) else u_out_t < 0.5
    exhale_cmd = bool(getattr(controller, "commands_exhale", False))
    if exhale_cmd:
        out["u_out"] = np.empty((nt, nb))
    target_t = np.ascontiguousarray(target.T)
    exc_t = None if u_excitation is None else np.ascontiguousarray(np.asarray(u_excitation, float).T)
    stable = np.ones(nb, bool)
    y = p_seen = peep_b
    qv_prev = None
    for t in range(nt):
        active = active_t[t]
        u = controller.step(ctrl_state, target_t[t], y, active)
        if exc_t is not None:
            u = np.where(active, np.clip(u + exc_t[t], 0.0, 100.0), u)
        if exhale_cmd:
            u_act = out["u_out"][t] = ctrl_state.exhale
        else:
            u_act = u_out_t[t]
        qv, g, p_ref = actuator.inputs(act_state, u, u_act, p_seen)
        qdot = None
        if plant.improper:
            qv = np.asarray(qv, dtype=float)
            qdot = np.zeros(nb) if qv_prev is None else (qv - qv_prev) / dt
            qv_prev = qv
        x, p, q = plant.step(x, qv, g, p_ref, qdot)
        ok = np.abs(p) <= DIVERGENCE_LIMIT_CMH2O        # False for NaN too
        if not ok.all():
            bad = ~ok
            stable &= ok
            p = np.where(bad, np.nan, p)
            x = plant.reset(x, bad, peep_b)
            p_seen = np.where(bad, peep_b, p)       # the next step's actuator sees the lung at rest
        else:
            p_seen = p
        out["pressure"][t] = p
        out["flow"][t] = q
        out["u_in"][t] = u
        if clean:
            y = p
        else:
            y = sensor.push(p)
            if noise is not None:
                y = y + noise[t]
            out["measured"][t] = y
    out = {k: v.T for k, v in out.items()}
    phase = np.asarray(u_out, float)
    out.setdefault("u_out", phase)
    return ClosedLoopResult(target=target, dt=dt, stable=stable, phase=phase, **out)
