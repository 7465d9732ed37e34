"""Open-loop simulation of any lung model over a replay (the thesis's open-loop test).

Two modes:

- **flow-driven**: the measured flow into the lung drives the model; the model predicts pressure.
- **command-driven**: the recorded valve command ``u_in`` drives the valve, whose flow drives the lung;
  while the expiratory valve is open (``u_out = 1``) the lung also empties through the exhalation limb,
  a resistance ``r_exhale`` towards PEEP: ``Q = Q_valve(u_in) - u_out (P - PEEP) / r_exhale``.

Breaths are simulated together as a batch (one row per breath, padded), never one Python loop per
breath and sample:

- **linear models** (every effect linear): within one phase (``u_out`` fixed) lung plus exhalation path
  is an LTI system, discretised once per phase (``control.c2d``, zoh: the flow at the sensor is held
  over each sample, the sampled-data convention shared with the fit and the closed-loop simulator,
  see :func:`command_phase_systems`); one vectorised update per step.
- **nonlinear models** (Rohrer, nonlinear elastance): the CasADi equations of the model
  (:func:`ventctl.physics.lung.rk4_step`: fixed-step RK4, sub-steps sized from the fastest mode)
  accumulated over the steps (``Function.mapaccum``) and mapped over the breath batch
  (``Function.map``): one CasADi call for the whole replay. In the command-driven form the algebraic
  loop of the exhalation path, ``Q = Q_valve - u_out (P(Q) - PEEP) / r_exhale``, is solved by Newton
  at each sample (held flow), or at every RK4 stage when the exhalation is faster than the sampling
  (``exhalation="continuous"``, chosen automatically, e.g. with a circuit compliance).

A ``sensor_delay`` shifts the simulated measurement (whole samples exactly, fractions interpolated).
Each breath starts at its measured initial pressure (the thesis's per-breath reset; in the state that
reads that pressure at the first sample's flow, :meth:`LungModel.state_at_output`), unless
``reset="none"`` runs the record as one continuous trajectory. Valve state (hysteresis, dynamics,
dead time) runs over the whole record, not per breath.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import numpy as np

from ventctl.errors import ModelError
from ventctl.lazy import lazy_module
from ventctl.physics.lung import LungModel, rk4_step, shift_delay
from ventctl.physics.valve import TanhValve, flow_sequence
from ventctl.metrics import prediction_errors
from ventctl.replay import Replay

control = lazy_module("control")

#: default resistance of the open exhalation limb plus PEEP valve, cmH2O/(L/s)
R_EXHALE_DEFAULT = 5.0
#: threads CasADi may use to map the RK4 rollout over the breath batch
MAP_THREADS = max(1, min(8, os.cpu_count() or 1))


@dataclass(frozen=True)
class OpenLoopResult:
    """Simulated pressure over a replay and its error against the measurement.

    Attributes
    ----------
    pressure : ndarray
        Simulated airway pressure, cmH2O, one value per replay sample.
    mode : str
        ``"flow"`` or ``"command"``.
    mae : float
        Mean absolute error over all samples, cmH2O.
    mae_inspiration : float
        Mean absolute error over the inspiratory samples, cmH2O.
    breath_mae : ndarray
        Mean absolute error per breath, cmH2O.
    """

    pressure: np.ndarray
    mode: str
    mae: float
    mae_inspiration: float
    breath_mae: np.ndarray


def batch_breaths(replay: Replay, reset: str = "breath") -> tuple[np.ndarray, np.ndarray]:
    """Index arrays that lay a replay out as a padded (n_breaths, n_steps) batch.

    Returns ``(idx, valid)``: ``idx[b, t]`` is the replay sample of step t of breath b (padded with the
    breath's last sample) and ``valid[b, t]`` says whether it is a real sample. With ``reset="none"``
    the whole record is one row.
    """
    if reset == "none":
        n = len(replay)
        return np.arange(n)[None, :], np.ones((1, n), bool)
    if reset != "breath":
        raise ValueError(f"reset must be 'breath' or 'none', not {reset!r}")
    starts = replay.breath_starts()
    stops = np.append(starts[1:], len(replay))
    lengths = stops - starts
    steps = np.arange(lengths.max())
    valid = steps[None, :] < lengths[:, None]
    idx = starts[:, None] + np.minimum(steps[None, :], lengths[:, None] - 1)
    return idx, valid


def simulate_switched(sysd: list[control.StateSpace], phase: np.ndarray, u: np.ndarray, x0: np.ndarray) -> np.ndarray:
    """Simulate a batch of trajectories of a discrete system that switches between LTI phases.

    Parameters
    ----------
    sysd : list of control.StateSpace
        Discrete systems with the same state, input and output sizes, one per phase.
    phase : ndarray of int, shape (n_batch, n_steps)
        Which system is active at each step.
    u : ndarray, shape (n_batch, n_steps, n_inputs)
        Inputs.
    x0 : ndarray, shape (n_batch, n_states)
        Initial states.

    Returns
    -------
    ndarray, shape (n_batch, n_steps)
        First output of the active system at every step.
    """
    A = np.stack([s.A for s in sysd])
    B = np.stack([s.B for s in sysd])
    C = np.stack([s.C[0] for s in sysd])
    D = np.stack([s.D[0] for s in sysd])
    nb, nt = phase.shape
    # time-major copies: each step reads and writes contiguous rows
    ut = np.ascontiguousarray(np.moveaxis(np.asarray(u, dtype=float), 1, 0))   # (nt, nb, m)
    ph = np.ascontiguousarray(np.asarray(phase).T)                              # (nt, nb)
    uniform = (ph == ph[:, :1]).all(axis=1)
    y = np.empty((nt, nb))
    x = np.array(x0, dtype=float)
    for t in range(nt):
        if uniform[t]:
            k = ph[t, 0]
            y[t] = x @ C[k] + ut[t] @ D[k]
            x = x @ A[k].T + ut[t] @ B[k].T
        else:
            # few phases: step every phase and pick per row (cheaper than gathering matrices per row)
            sel = ph[t]
            y[t] = np.choose(sel, [x @ C[k] + ut[t] @ D[k] for k in range(len(sysd))])
            x = np.choose(sel[:, None], [x @ A[k].T + ut[t] @ B[k].T for k in range(len(sysd))])
    return y.T


#: the held-flow exhalation convention is used while the fastest expiratory mode spans at least this
#: many samples; faster modes (a circuit compliance emptying through the limb) use the continuous form
HELD_MIN_TAU_SAMPLES = 2.0


def _exhale_phase(lung, peep: float, r_exhale: float):
    """Continuous-time exhalation phase (limb acting continuously): ``(A, B, C, D)`` in absolute states,
    inputs ``[Q_valve, 1]``, output ``P - P0``."""
    A, B, Cm, D, _ = lung.jacobians()
    g = 1.0 / r_exhale
    k = 1.0 / (1.0 + g * D[0, 0])
    return A - k * g * B @ Cm


def exhalation_convention(lung, dt: float, r_exhale: float = R_EXHALE_DEFAULT, peep: float = 5.0) -> str:
    """``"held"`` (the shared sampled-data convention) when the fastest expiratory mode of the lung plus
    exhalation limb lasts at least ``HELD_MIN_TAU_SAMPLES`` samples, else ``"continuous"``."""
    ev = np.linalg.eigvals(_exhale_phase(lung, peep, r_exhale))
    rho = float(np.max(np.abs(ev))) if ev.size else 0.0
    return "held" if rho * dt * HELD_MIN_TAU_SAMPLES <= 1.0 else "continuous"


def command_phase_systems(lung, dt: float, peep: float, r_exhale: float = R_EXHALE_DEFAULT,
                          exhalation: str = "held") -> list[control.StateSpace]:
    """Discrete systems (inspiration, expiration) of a linear lung fed by a valve flow.

    Inputs ``[Q_valve (L/s), 1]``, output airway pressure minus ``lung.P0`` (cmH2O, undelayed), state
    the lung's own (absolute) states, e.g. ``lung.state_at_pressure(PEEP)`` at rest.

    Sampled-data convention (``exhalation="held"``), shared by the fit, the open-loop replay and the
    closed-loop simulator: the flow at the sensor is computed at each sample and held over the sample
    period, and the lung is discretised exactly for that held flow (``control.c2d``, zoh). With the
    expiratory valve open the held flow is ``Q = Q_valve - (P - PEEP) / r_exhale`` with
    ``P = P0 + C dx + D (Q - Q_rest)``, solved for Q in closed form (``Q_rest = G P0``, the flow that
    holds a leaky lung at rest; dx the deviation from rest at P0). This is the forward-Euler view of
    the exhalation limb: accurate when the expiratory time constant is several samples, stable while it
    exceeds dt/2 (see :func:`exhalation_convention`). ``exhalation="continuous"`` lets the limb act
    continuously (exact zoh of the closed-form phase system; needed with a circuit compliance).
    """
    A, B, Cm, D, Dq = lung.jacobians()
    if abs(Dq[0, 0]) > 0.0:
        raise ModelError(f"model {lung.name}: improper flow -> pressure impedance (inertance without "
                         f"circuit_compliance) has no LTI phase system; it is simulated by the RK4 path")
    if exhalation not in ("held", "continuous"):
        raise ValueError(f"exhalation must be 'held' or 'continuous', not {exhalation!r}")
    q_rest = float(lung.rest_flow())
    xr = np.asarray(lung.state_at_pressure(lung.P0), dtype=float)[:, None]
    d = D[0, 0]
    if exhalation == "held":
        lung_d = control.c2d(control.ss(A, B, Cm, D), dt, method="zoh")
        Ad, Bd = np.asarray(lung_d.A), np.asarray(lung_d.B)
    out = []
    for u_out in (0.0, 1.0):
        g = u_out / r_exhale
        k = 1.0 / (1.0 + g * d)
        # flow deviation dQ = Ku [Q_valve, 1] + Kx dx
        Kx = -k * g * Cm
        Ku = np.array([[k, -k * (q_rest + g * (lung.P0 - peep))]])
        Cc, Dc = Cm + d * Kx, d * Ku
        if exhalation == "held":
            Ac, Bc = Ad + Bd @ Kx, Bd @ Ku
        else:
            Ac, Bc = A + B @ Kx, B @ Ku
        # absolute states: x = dx + xr
        n = Ac.shape[0]
        shift = (np.eye(n) - Ac) @ xr if exhalation == "held" else -Ac @ xr
        Bc = Bc + np.hstack([np.zeros((n, 1)), shift])
        Dc = Dc + np.hstack([np.zeros((1, 1)), -Cc @ xr])
        sys = control.ss(Ac, Bc, Cc, Dc, dt) if exhalation == "held" else \
            control.c2d(control.ss(Ac, Bc, Cc, Dc), dt, method="zoh")
        out.append(sys)
    return out


def _linear(lung: LungModel) -> bool:
    return lung.is_linear


def _run_rk4(lung: LungModel, mode: str, dt: float, x0: np.ndarray, inputs: list[np.ndarray],
             g_max: float = 0.0, n_sub: int | None = None) -> np.ndarray:
    """Run the model's RK4 step over a (n_batch, n_steps) batch in one CasADi call; returns P (undelayed)."""
    nb, nt = inputs[0].shape
    n_sub = n_sub or lung.substeps(dt, g_max if mode == "command_continuous" else 0.0)
    step = rk4_step(lung.base.name, lung.effect_names, mode, float(dt), n_sub)
    sim = step.mapaccum(nt)
    sim = sim.map(nb, "thread", MAP_THREADS) if nb > 1 else sim
    args = [np.ascontiguousarray(x0.T)] + [np.reshape(u, (1, nb * nt)) for u in inputs]
    _, y = sim(*args, lung.param_vector())
    return np.asarray(y).reshape(nb, nt)


def flow_driven_batch(lung: LungModel, q: np.ndarray, p_start: np.ndarray, dt: float,
                      method: str = "auto", n_sub: int | None = None, x0: np.ndarray | None = None) -> np.ndarray:
    """Measured pressure (cmH2O) of a lung driven by flows ``q`` (n_batch, n_steps, L/s), each held over
    its sample period (the shared sampled-data convention).

    Each row starts in the state that reads ``p_start`` (cmH2O, one per row) at its first flow sample
    (:meth:`LungModel.state_at_output`; at rest when that flow is the rest flow). ``method``:
    ``"exact"`` (linear models: exact zoh discretisation), ``"rk4"`` (CasADi RK4), ``"auto"`` (exact
    when linear). ``n_sub``: RK4 sub-steps per sample (default from the fastest mode,
    :meth:`LungModel.substeps`). ``x0`` (n_batch, n_states): explicit initial states instead.
    """
    q = np.atleast_2d(np.asarray(q, dtype=float))
    nb, nt = q.shape
    qdot = np.gradient(q, dt, axis=1) if nt > 1 else np.zeros_like(q)
    if x0 is None:
        x0 = lung.state_at_output(np.asarray(p_start, dtype=float) * np.ones(nb), q[:, 0])
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (nb, len(lung.state_names)))
    use_exact = method == "exact" or (method == "auto" and _linear(lung))
    if use_exact:
        if not _linear(lung):
            raise ModelError(f"model {lung.name} is nonlinear: method='exact' needs a linear model")
        A, B, C, D, Dq = lung.jacobians()
        sysd = control.c2d(control.ss(A, B, C, D), dt, method="zoh")
        du = (q - float(lung.rest_flow()))[..., None]
        dx0 = x0 - lung.state_at_pressure(lung.P0)[None, :]
        y = simulate_switched([sysd], np.zeros((nb, nt), int), du, dx0) + lung.P0 + Dq[0, 0] * qdot
    elif method in ("rk4", "auto"):
        y = _run_rk4(lung, "flow", dt, x0, [q, qdot], n_sub=n_sub)
    else:
        raise ValueError(f"method must be 'auto', 'exact' or 'rk4', not {method!r}")
    return shift_delay(y, lung.delay, dt)


def command_driven_batch(lung: LungModel, q_valve: np.ndarray, u_out: np.ndarray, p_start: np.ndarray,
                         dt: float, peep: float, r_exhale: float = R_EXHALE_DEFAULT,
                         method: str = "auto", x0: np.ndarray | None = None,
                         exhalation: str = "auto") -> np.ndarray:
    """Measured pressure (cmH2O) of a lung fed by valve flows ``q_valve`` (n_batch, n_steps, L/s, held
    over each sample) with the exhalation limb open where ``u_out`` (same shape, 0/1) is 1.

    ``exhalation``: ``"held"`` (the shared convention, see :func:`command_phase_systems`),
    ``"continuous"``, or ``"auto"`` (:func:`exhalation_convention`). Each row starts in the state that
    reads ``p_start`` with the first sample's flow ``Q = Q_valve - u_out (p_start - PEEP)/r_exhale``
    (:meth:`LungModel.state_at_output`), unless explicit initial states ``x0`` (n_batch, n_states)
    are given."""
    qv = np.atleast_2d(np.asarray(q_valve, dtype=float))
    nb, nt = qv.shape
    uo = np.broadcast_to(np.asarray(u_out, dtype=float), qv.shape)
    if x0 is None:
        p_start = np.asarray(p_start, dtype=float) * np.ones(nb)
        x0 = lung.state_at_output(p_start, qv[:, 0] - uo[:, 0] * (p_start - peep) / r_exhale)
    x0 = np.broadcast_to(np.asarray(x0, dtype=float), (nb, len(lung.state_names)))
    if exhalation == "auto":
        exhalation = exhalation_convention(lung, dt, r_exhale, peep)
    improper = lung.equations.improper
    use_exact = method == "exact" or (method == "auto" and _linear(lung) and not improper)
    if use_exact:
        systems = command_phase_systems(lung, dt, peep, r_exhale, exhalation)
        u = np.stack([qv, np.ones_like(qv)], axis=-1)
        y = simulate_switched(systems, (uo > 0.5).astype(int), u, x0) + lung.P0
    elif method in ("rk4", "auto"):
        qdot = np.gradient(qv, dt, axis=1) if (improper and nt > 1) else np.zeros_like(qv)
        mode = "command" if exhalation == "held" else "command_continuous"
        y = _run_rk4(lung, mode, dt, x0, [qv, uo / r_exhale, np.full_like(qv, peep), qdot],
                     g_max=1.0 / r_exhale)
    else:
        raise ValueError(f"method must be 'auto', 'exact' or 'rk4', not {method!r}")
    return shift_delay(y, lung.delay, dt)


def _score(replay: Replay, y: np.ndarray, idx: np.ndarray, valid: np.ndarray, mode: str) -> OpenLoopResult:
    n = len(replay)
    if valid.all() and idx.size == n and idx[0, 0] == 0 and np.all(np.diff(idx.ravel()) == 1):
        p = y.ravel()  # equal-length breaths laid end to end: the batch is the record
    else:
        p = np.empty(n)
        p[idx[valid]] = y[valid]
    e = prediction_errors(replay, p)
    return OpenLoopResult(pressure=p, mode=mode, mae=e["mae"], mae_inspiration=e["mae_inspiration"],
                          breath_mae=e["breath_mae"])


def simulate_flow_driven(lung, replay: Replay, reset: str = "breath", method: str = "auto") -> OpenLoopResult:
    """Predict pressure from the measured flow (flow-driven open-loop test), any :class:`LungModel`.

    The flow is held over each sample period (``c2d`` with ``zoh``, the convention of the fit and of
    the closed-loop simulator; RK4 on the held flow for nonlinear models). Each breath (``reset="breath"``) starts at
    its measured initial pressure (:func:`flow_driven_batch`). ``method``: ``"auto"``, ``"exact"`` or ``"rk4"``.
    """
    q = replay.flow_or_derived()
    idx, valid = batch_breaths(replay, reset)
    y = flow_driven_batch(lung, q[idx], replay.pressure[idx[:, 0]], replay.dt, method)
    return _score(replay, y, idx, valid, "flow")


def simulate_command_driven(lung, replay: Replay, valve=None, r_exhale: float = R_EXHALE_DEFAULT,
                            peep: float | None = None, reset: str = "breath",
                            method: str = "auto", exhalation: str = "auto") -> OpenLoopResult:
    """Predict pressure from the recorded valve command (the thesis's open-loop test).

    Parameters
    ----------
    lung : LungModel
        Any lung model (linear: exact per-phase zoh; nonlinear: CasADi RK4).
    replay : Replay
        Must carry ``u_in``; ``u_out`` is taken from the replay, else from its inspiratory phase.
    valve
        Inspiratory valve (default :class:`~ventctl.physics.valve.TanhValve`); a valve with state
        (:class:`~ventctl.physics.valve.TableValve` hysteresis, :class:`~ventctl.physics.valve.ValveDynamics`)
        runs over the whole record.
    r_exhale : float
        Resistance of the open exhalation limb, cmH2O/(L/s).
    peep : float, optional
        Pressure the exhalation limb empties towards, cmH2O (default: the replay's PEEP).
    method : str
        ``"auto"``, ``"exact"`` or ``"rk4"``.
    exhalation : str
        ``"held"``, ``"continuous"`` or ``"auto"`` (see :func:`command_driven_batch`).
    """
    if replay.u_in is None:
        raise ValueError("command-driven simulation needs u_in")
    valve = valve or TanhValve()
    peep = replay.peep() if peep is None else peep
    u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
    idx, valid = batch_breaths(replay, reset)
    qv = flow_sequence(valve, replay.u_in, replay.dt)[idx]
    y = command_driven_batch(lung, qv, u_out[idx], replay.pressure[idx[:, 0]], replay.dt, peep,
                             r_exhale, method, exhalation=exhalation)
    return _score(replay, y, idx, valid, "command")
