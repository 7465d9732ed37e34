"""Open-loop simulation of a lung model over a replay (the thesis's open-loop test).

Two modes:

- **flow-driven**: the measured flow into the lung drives the model; the model predicts pressure.
- **command-driven**: the recorded valve command ``u_in`` drives the valve, whose flow drives the lung;
  while the expiratory valve is open (``u_out = 1``) the lung also empties through the exhalation limb,
  a resistance ``r_exhale`` towards PEEP: ``Q = Q_valve(u_in) - u_out (P - PEEP) / r_exhale``.

Within one phase (``u_out`` fixed) a linear lung plus the exhalation path is an LTI system, so each
phase is discretised exactly once (``control.c2d``) and breaths are simulated together as a batch:
one vectorised update per time step over all breaths, not a Python loop per breath and sample.
Each breath starts at rest at its measured initial pressure (the thesis's per-breath reset), unless
``reset="none"`` runs the record as one continuous trajectory.
"""

from __future__ import annotations

from dataclasses import dataclass

import control
import numpy as np

from ventctl.physics.valve import TanhValve
from ventctl.replay import Replay

#: default resistance of the open exhalation limb plus PEEP valve, cmH2O/(L/s)
R_EXHALE_DEFAULT = 5.0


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
    y = np.empty((nb, nt))
    x = np.array(x0, dtype=float)
    single = len(sysd) == 1
    for t in range(nt):
        ph = 0 if single else phase[:, t]
        ut = u[:, t, :]
        if single:
            y[:, t] = x @ C[0] + ut @ D[0]
            x = x @ A[0].T + ut @ B[0].T
        else:
            y[:, t] = np.einsum("bi,bi->b", C[ph], x) + np.einsum("bi,bi->b", D[ph], ut)
            x = np.einsum("bij,bj->bi", A[ph], x) + np.einsum("bij,bj->bi", B[ph], ut)
    return y


def command_phase_systems(lung, dt: float, peep: float, r_exhale: float = R_EXHALE_DEFAULT) -> list[control.StateSpace]:
    """Discrete systems (inspiration, expiration) of a linear lung fed by a valve flow.

    Inputs ``[Q_valve (L/s), 1]``, output airway pressure minus ``lung.P0`` (cmH2O).

    Sampled-data convention, shared by the fit, the open-loop replay and the closed-loop simulator:
    the net flow into the lung is computed at each sample and held over the sample period, and the
    lung is discretised exactly for that held flow (``control.c2d``, zoh). With the expiratory valve
    open, the held flow is ``Q = Q_valve - (P - PEEP) / r_exhale`` with ``P = P0 + C x + D Q``, solved
    for Q in closed form. (This is the forward-Euler view of the exhalation limb: accurate when the
    expiratory time constant ``(R + r_exhale) C`` is several samples, and stable while it exceeds dt/2.)
    """
    lung_d = control.c2d(lung.to_ss(), dt, method="zoh")
    Ad, Bd, Cm, D = (np.asarray(m, dtype=float) for m in (lung_d.A, lung_d.B, lung_d.C, lung_d.D))
    d = D[0, 0]
    out = []
    for u_out in (0.0, 1.0):
        g = u_out / r_exhale
        k = 1.0 / (1.0 + g * d)
        offset = lung.P0 - peep
        # Q = k Q_valve - k g (C x + offset)
        Kx = -k * g * Cm                      # (1, nx)
        Ku = np.array([[k, -k * g * offset]])  # (1, 2)
        out.append(control.ss(Ad + Bd @ Kx, Bd @ Ku, Cm + d * Kx, d * Ku, dt))
    return out


def _initial_state(lung, replay: Replay, idx, systems, phase, u) -> np.ndarray:
    """Each row's initial state: at rest at the first measured pressure less the part of it that the
    first sample's flow causes through the model's feed-through (``D``), e.g. ``R Q`` of a single
    compartment, so that a breath recorded from mid-flow starts at the right volume."""
    D = np.stack([s.D[0] for s in systems])[phase[:, 0]]
    p_rest = replay.pressure[idx[:, 0]] - np.einsum("bi,bi->b", D, u[:, 0, :])
    return np.asarray(lung.state_at_pressure(p_rest))


def _score(replay: Replay, y: np.ndarray, idx: np.ndarray, valid: np.ndarray, mode: str) -> OpenLoopResult:
    p = np.empty(len(replay))
    p[idx[valid]] = y[valid]
    err = np.abs(p - replay.pressure)
    insp = replay.inspiration()
    bidx = replay.breath_index()
    breath_mae = np.bincount(bidx, weights=err) / np.maximum(np.bincount(bidx), 1)
    return OpenLoopResult(pressure=p, mode=mode, mae=float(err.mean()),
                          mae_inspiration=float(err[insp].mean()) if insp.any() else float("nan"),
                          breath_mae=breath_mae)


def simulate_flow_driven(lung, replay: Replay, reset: str = "breath") -> OpenLoopResult:
    """Predict pressure from the measured flow (flow-driven open-loop test).

    The flow is held over each sample period (``c2d`` with ``zoh``, the convention of the fit and of
    the closed-loop simulator). Each breath (``reset="breath"``) starts at rest at its measured initial pressure.
    """
    q = replay.flow_or_derived()
    idx, valid = batch_breaths(replay, reset)
    sysd = control.c2d(lung.to_ss(), replay.dt, method="zoh")
    u = q[idx][..., None]
    x0 = _initial_state(lung, replay, idx, [sysd], np.zeros(idx.shape, int), u)
    y = simulate_switched([sysd], np.zeros(idx.shape, int), u, x0) + lung.P0
    return _score(replay, y, idx, valid, "flow")


def simulate_command_driven(lung, replay: Replay, valve=None, r_exhale: float = R_EXHALE_DEFAULT,
                            peep: float | None = None, reset: str = "breath") -> OpenLoopResult:
    """Predict pressure from the recorded valve command (the thesis's open-loop test).

    Parameters
    ----------
    lung
        Linear lung model (``to_ss()``, ``P0``, ``state_at_pressure``).
    replay : Replay
        Must carry ``u_in``; ``u_out`` is taken from the replay, else from its inspiratory phase.
    valve
        Inspiratory valve (default :class:`~ventctl.physics.valve.TanhValve`).
    r_exhale : float
        Resistance of the open exhalation limb, cmH2O/(L/s).
    peep : float, optional
        Pressure the exhalation limb empties towards, cmH2O (default: the replay's PEEP).
    """
    if replay.u_in is None:
        raise ValueError("command-driven simulation needs u_in")
    valve = valve or TanhValve()
    peep = replay.peep() if peep is None else peep
    u_out = replay.u_out if replay.u_out is not None else (~replay.inspiration()).astype(float)
    idx, valid = batch_breaths(replay, reset)
    systems = command_phase_systems(lung, replay.dt, peep, r_exhale)
    qv = valve.flow(replay.u_in)[idx]
    u = np.stack([qv, np.ones_like(qv)], axis=-1)
    phase = (u_out[idx] > 0.5).astype(int)
    x0 = _initial_state(lung, replay, idx, systems, phase, u)
    y = simulate_switched(systems, phase, u, x0) + lung.P0
    return _score(replay, y, idx, valid, "command")
