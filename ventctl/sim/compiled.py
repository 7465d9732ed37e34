"""Compiled paths of the exact sampled plant: the command-driven replay and the PID closed loop.

Not a second model: an implementation of the same two loops, for the cases written here, with every
coefficient taken from the existing classes -- the lung's exact discretisation from
:class:`~ventctl.sim.plant.SampledPlant` (:meth:`~ventctl.sim.plant.SampledPlant.exact_coefficients`,
``control.c2d`` of the lung's own Jacobians), the valve curve from
:class:`~ventctl.physics.valve.TanhValve`'s fields, the exhale limb from
:class:`~ventctl.sim.actuator.ValveAndLimb`, the delay from :func:`~ventctl.sim.delay.delay_split`, the
control law from :class:`~ventctl.control.pid.PID`'s fields. Each sample is the numpy path's step
with the sample timing of :mod:`ventctl.sim.plant`; the kernels (:mod:`ventctl.sim._kernels`, numba)
fuse the steps into one pass per breath or per block of loops, without batch-wide temporaries. Two
rewritings change only the rounding: the replay steps the two exact phase systems
(:func:`~ventctl.sim.plant.command_phase_systems`, the exhale limb's vent pressure a constant input),
and the tanh valve's curve is evaluated as ``2 scale / (1 + exp(-2 k (u - u_mid)))`` (= ``scale
(tanh(k (u - u_mid)) + 1)``). ``tests/test_compiled_*.py`` check both paths against the numpy path and
python-control's ``forced_response`` to 1e-9.

- :func:`command_replay` (used by :func:`ventctl.sim.openloop.simulate_command_driven`): a linear
  proper lung in the held convention, any valve (the tanh valve is evaluated in the kernel; any other
  valve's flow sequence is computed first), breaths on the flat record (no padded batch), the sensor
  delay within each breath, and the errors against the measurement summed in the same pass.
- :func:`pid_closed_loop` (used by :func:`ventctl.sim.closed_loop.simulate_closed_loop`): a
  :class:`~ventctl.control.pid.PID` (optionally behind a tanh valve's inverse) driving a
  :class:`~ventctl.sim.actuator.ValveAndLimb` with a tanh valve into a linear proper lung, no sensor
  noise or excitation; the sensor delay, divergence detection (NaN sample, lung back to rest) as in the
  numpy driver.

Both return ``None`` when a case is not theirs (the caller then runs the numpy path) or when it does
not pay (:func:`worth_compiling`). numba is imported on the first compiled call, never at
``import ventctl``.
"""

from __future__ import annotations

import sys

import numpy as np

from ventctl.physics.valve import U_MAX_PCT, U_MIN_PCT, TanhValve, flow_sequence
from ventctl.sim.actuator import ValveAndLimb
from ventctl.sim.delay import delay_split
from ventctl.sim.plant import command_phase_systems

#: batches of at least this many samples (loops x steps) take the compiled path even when numba is not
#: loaded yet; smaller ones only once it is. A process's first compiled call pays numba's import and the
#: load of the cached kernel (measured 0.65-0.85 s + 0.7-0.8 s at load average ~18 on 2 cores,
#: bench/results.json "first_call"), what the numpy path (2.6-4.6 Msamples/s there) needs for ~4-7 M samples
MIN_COMPILED_SAMPLES = 5_000_000


def worth_compiling(n_samples: int) -> bool:
    """Whether a batch of ``n_samples`` samples takes the compiled path: numba is loaded already (its
    import is paid) or the batch is at least :data:`MIN_COMPILED_SAMPLES`."""
    return n_samples > 0 and (n_samples >= MIN_COMPILED_SAMPLES or "numba" in sys.modules)


def _kernels():
    from ventctl.sim import _kernels

    return _kernels


def _arr(a, dtype=float) -> np.ndarray:
    """C-contiguous, writeable (the kernels' one compiled signature)."""
    a = np.ascontiguousarray(a, dtype=dtype)
    return a if a.flags.writeable else a.copy()


def _valve_params(valve: TanhValve) -> np.ndarray:
    """The tanh valve's curve (1/%, %, L/s, L/s) and its inverse's command range (%)."""
    return np.array([valve.k, valve.u_mid, valve.scale, valve.q_max, U_MIN_PCT, U_MAX_PCT], dtype=float)


def _exact_held(plant) -> bool:
    return plant.backend == "exact" and plant.exhalation == "held" and not plant.improper


def _affine_states(lung, p, Q) -> np.ndarray:
    """``lung.state_at_output(p, Q)`` (n, nx) of a linear lung, from its values at three points (the map
    is affine in p and Q there): no per-sample model evaluation."""
    pts = np.asarray(lung.state_at_output(np.array([0.0, 1.0, 0.0]), np.array([0.0, 0.0, 1.0])), dtype=float)
    pts = pts.reshape(3, -1)
    return pts[0] + np.multiply.outer(p, pts[1] - pts[0]) + np.multiply.outer(Q, pts[2] - pts[0])


def command_replay(lung, dt: float, valve, u_in, u_out, p_meas, starts, stops, peep: float, r_exhale: float):
    """The command-driven replay of a flat record, segment by segment (each segment starts in the state
    that reads its first measured pressure, as :func:`ventctl.sim.openloop.command_driven_batch`).

    ``lung``: linear and proper, in the held convention (the caller checks); run as its two phase
    systems (:func:`~ventctl.sim.plant.command_phase_systems`: :class:`~ventctl.sim.plant.SampledPlant`'s
    exact step with the limb of resistance ``r_exhale`` (cmH2O/(L/s)) closed and open, the vent
    pressure ``peep`` (cmH2O) as a constant input); ``dt`` s; ``u_in`` (%), ``u_out`` (0/1), ``p_meas``
    (cmH2O): (n,); ``starts``, ``stops``: segment bounds (the breaths, or the whole record). Returns
    ``(pressure (n,) cmH2O, per-segment sums of |measured - simulated| (cmH2O), inspiratory sum,
    inspiratory samples)``, or ``None`` (a ``u_out`` other than 0/1, or too small to pay).
    """
    n = len(u_in)
    if not worth_compiling(n):
        return None
    u_in, u_out = _arr(u_in), _arr(u_out)
    tanh = type(valve) is TanhValve
    q_flow = np.empty(0) if tanh else _arr(flow_sequence(valve, u_in, dt))
    starts, stops = _arr(starts, np.int64), _arr(stops, np.int64)
    p_start = np.asarray(p_meas, dtype=float)[starts]
    q0 = valve.flow(u_in[starts]) if tanh else q_flow[starts]
    x0 = _affine_states(lung, p_start, q0 - u_out[starts] * (p_start - peep) / r_exhale)
    systems = command_phase_systems(lung, dt, peep, r_exhale, "held")
    A, B, C, D = (_arr(np.stack([np.asarray(getattr(s, m), dtype=float) for s in systems])) for m in "ABCD")
    d_n, d_f = delay_split(lung.delay, dt)
    p = np.empty(n)
    seg_err = np.empty(len(starts))
    e_insp, n_insp = _kernels().replay(
        starts, stops, u_in, q_flow, tanh, _valve_params(valve if tanh else TanhValve()), u_out, _arr(p_meas),
        _arr(x0.reshape(len(starts), -1)), A, B, _arr(C[:, 0, :]), _arr(D[:, 0, :]), float(lung.P0), d_n, d_f,
        p, seg_err)
    if n_insp < 0:
        return None
    return p, seg_err, float(e_insp), int(n_insp)


def pid_closed_loop(plant, controller, actuator, target, u_out, peep, limit: float):
    """PID closed loops on the exact plant (see the module docstring), or ``None``.

    ``target``, ``u_out`` (n_batch, n_steps): cmH2O, 0/1; ``peep`` (n_batch,) cmH2O: each loop's start
    and rest; ``limit``: divergence bound, cmH2O. Returns the :class:`~ventctl.sim.closed_loop.ClosedLoopResult`
    fields ``pressure``, ``measured``, ``flow``, ``u_in``, ``u_out``, ``stable``.
    """
    from ventctl.control.pid import PID

    ff = controller.valve if type(controller) is PID else None
    if (type(controller) is not PID or not isinstance(actuator, ValveAndLimb)
            or type(actuator.valve) is not TanhValve or (ff is not None and type(ff) is not TanhValve)
            or np.ndim(controller.b) != 0 or not _exact_held(plant)):
        return None
    nb, nt = target.shape
    if not worth_compiling(nb * nt):
        return None
    pid = controller
    per_loop = (lambda v: np.array(np.broadcast_to(np.asarray(v, dtype=float), (nb,))))
    tf = 2.0 * pid.dt if pid.tf is None else pid.tf
    lo, hi = (0.0, float(ff.q_max)) if ff is not None else (float(pid.u_min), float(pid.u_max))
    c = plant.exact_coefficients()
    d_n, d_f = delay_split(plant.delay, plant.dt)
    x_rest = _arr(plant.rest_state(peep).reshape(nb, -1))
    out = {k: np.empty((nb, nt)) for k in ("pressure", "flow", "u_in")}
    out["measured"] = np.empty((nb, nt)) if (d_n > 0 or d_f > 0.0) else out["pressure"]
    stable = np.empty(nb, dtype=np.bool_)
    u_out_f = _arr(u_out)
    _kernels().pid_loop(
        _arr(target), u_out_f, per_loop(pid.kp), per_loop(pid.ki), per_loop(pid.kd),
        per_loop(pid.bias), float(pid.b), pid.dt / (tf + pid.dt), float(pid.dt), lo, hi, float(pid.u_min),
        ff is not None, _valve_params(ff if ff is not None else actuator.valve), _valve_params(actuator.valve),
        float(actuator.g_max), per_loop(actuator.peep), per_loop(peep), x_rest, c["Ad"], c["Bd"], c["C"], c["D"],
        c["p_open0"], c["q_rest"], d_n, d_f, float(limit),
        out["pressure"], out["measured"], out["flow"], out["u_in"], stable)
    return {**out, "u_out": u_out_f, "stable": stable}
