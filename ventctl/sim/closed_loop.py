"""Closed-loop simulation: controller -> valve -> lung (+ exhalation limb) -> measured pressure.

Vectorised over a batch of loops (controllers x breaths x targets as one flat batch): every time step
is one array update for all loops. Timing convention (a real sampled controller): the command
``u_in[t]`` is computed from the pressure measured at the previous sample, ``p[t-1]``, and held over
step t; ``p[t]`` is the airway pressure during step t. This is the same convention as the open-loop
replay (:mod:`ventctl.sim.openloop`), so a recording made here replays exactly.

Performance: the result's arrays are transposed views of time-major buffers (no copy), and a
one-state lung (single compartment) steps with scalar coefficients; 10,000 controllers x 10 breaths x
100 steps take about a second (``bench/bench_pid_search.py``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.physics.valve import TanhValve
from ventctl.sim.openloop import R_EXHALE_DEFAULT, command_phase_systems, exhalation_convention


@dataclass(frozen=True)
class ClosedLoopResult:
    """Trajectories of a batch of closed loops, each array (n_batch, n_steps).

    Attributes
    ----------
    pressure : airway pressure, cmH2O (noise-free)
    measured : pressure the controller saw, cmH2O (with sensor noise)
    flow : net flow into the patient at the ventilator, L/s (noise-free)
    u_in : valve command, %
    u_out : expiratory valve state, 0/1
    target : target pressure, cmH2O
    dt : sample period, s
    stable : bool (n_batch,) -- False where the trajectory diverged (non-finite or beyond
        ``divergence_limit``)
    """

    pressure: np.ndarray
    measured: np.ndarray
    flow: np.ndarray
    u_in: np.ndarray
    u_out: np.ndarray
    target: np.ndarray
    dt: float
    stable: np.ndarray


#: pressure magnitude beyond which a simulated loop counts as diverged, cmH2O
DIVERGENCE_LIMIT_CMH2O = 1e4


def fast_path(lung, dt: float, r_exhale: float, peep: float) -> bool:
    """Whether :func:`simulate_closed_loop`'s exact linear path applies to ``lung``: linear, no sensor
    delay, proper, and an exhalation limb slow enough for the held-flow convention."""
    if not getattr(lung, "is_linear", True):
        return False
    if getattr(lung, "delay", 0.0) > 0 or getattr(getattr(lung, "equations", None), "improper", False):
        return False
    return exhalation_convention(lung, dt, r_exhale, peep) == "held"


def simulate_closed_loop(lung, controller, target: np.ndarray, u_out: np.ndarray, dt: float, *,
                         valve=None, peep: float | np.ndarray | None = None,
                         r_exhale: float = R_EXHALE_DEFAULT, u_excitation: np.ndarray | None = None,
                         noise_std: float = 0.0, rng: np.random.Generator | None = None) -> ClosedLoopResult:
    """Run a batch of pressure-control loops on a lung fed by a static valve.

    A linear lung without sensor delay whose exhalation limb fits the held-flow convention takes the
    fast path here (exact per-phase discrete systems); any other model (Rohrer, nonlinear elastance,
    sensor delay, a circuit compliance that empties within a sample) is handed to the general CasADi
    RK4 loop, :func:`ventctl.sim.closed_loop_rk4.simulate_closed_loop_rk4`, with the same conventions.

    Parameters
    ----------
    lung
        Lung model (``to_ss()``, ``P0``, ``state_at_pressure``), flow L/s -> pressure cmH2O.
    controller
        Object with ``init(n)`` and ``step(state, r, y, active) -> u`` (e.g. :class:`ventctl.control.pid.PID`
        with gain arrays of shape (n_batch,)).
    target, u_out : ndarray (n_batch, n_steps)
        Target pressure (cmH2O) and expiratory-valve state (0/1), see :func:`ventctl.sim.waveform.target_batch`.
    dt : float
        Sample period, s.
    valve
        Static valve (default :class:`TanhValve`).
    peep : float or ndarray (n_batch,), optional
        Pressure the exhalation limb vents to and the lung starts at, cmH2O (default: the first target sample).
    r_exhale : float
        Open exhalation-limb resistance, cmH2O/(L/s).
    u_excitation : ndarray (n_batch, n_steps), optional
        Added to the controller's command during inspiration (excitation), %; the sum is clamped to [0, 100].
    noise_std : float
        Standard deviation of the pressure-sensor noise the controller sees, cmH2O.
    rng : numpy.random.Generator, optional
        Noise source (required when ``noise_std > 0``).
    """
    valve = valve or TanhValve()
    target = np.asarray(target, dtype=float)
    nb, nt = target.shape
    peep_b = target[:, 0] if peep is None else np.broadcast_to(np.asarray(peep, dtype=float), (nb,))
    if not fast_path(lung, dt, r_exhale, float(np.min(peep_b))):
        from ventctl.sim.closed_loop_rk4 import simulate_closed_loop_rk4

        return simulate_closed_loop_rk4(lung, controller, target, u_out, dt, valve=valve, peep=peep,
                                        r_exhale=r_exhale, u_excitation=u_excitation, noise_std=noise_std, rng=rng)
    # one pair of phase systems per distinct PEEP (usually one)
    peeps, which = np.unique(peep_b, return_inverse=True)
    systems = [command_phase_systems(lung, dt, float(p), r_exhale) for p in peeps]
    A = np.stack([[s.A for s in pair] for pair in systems])          # (n_peep, 2, nx, nx)
    B = np.stack([[s.B for s in pair] for pair in systems])          # (n_peep, 2, nx, 2)
    Cm = np.stack([[s.C[0] for s in pair] for pair in systems])      # (n_peep, 2, nx)
    Dm = np.stack([[s.D[0] for s in pair] for pair in systems])      # (n_peep, 2, 2)

    x = np.asarray(lung.state_at_pressure(peep_b), dtype=float)
    state = controller.init(nb)
    # time-major buffers: each step writes one contiguous row; the result holds transposed views
    # (no copy), shape (n_batch, n_steps)
    out = {k: np.empty((nt, nb)) for k in ("pressure", "flow", "u_in")}
    # noise-free: the controller sees the pressure itself (one buffer serves both)
    out["measured"] = out["pressure"] if noise_std <= 0 else np.empty((nt, nb))
    y_meas = peep_b.copy()
    noise = (rng.normal(0.0, noise_std, size=(nt, nb)) if noise_std > 0 else None)
    stable = np.ones(nb, bool)
    u_out_a = np.asarray(u_out)
    phases = np.ascontiguousarray((u_out_a.T > 0.5).astype(np.int8))
    target_t = np.ascontiguousarray(target.T)
    exc_t = None if u_excitation is None else np.ascontiguousarray(np.asarray(u_excitation, float).T)
    # steps where every loop shares one PEEP and one phase take a plain matrix product
    uniform = (len(peeps) == 1) & (phases == phases[:, :1]).all(axis=1)
    scalar = A.shape[-1] == 1  # one-state lung: scalar coefficients, no matrix products
    ones = np.ones(nb)
    for t in range(nt):
        ph = phases[t]
        active = ph == 0
        u = controller.step(state, target_t[t], y_meas, active)
        if exc_t is not None:
            u = np.where(active, np.clip(u + exc_t[t], 0.0, 100.0), u)
        qv = valve.flow(u)
        if uniform[t] and scalar:
            k = int(ph[0])
            a, b0, b1 = A[0, k, 0, 0], B[0, k, 0, 0], B[0, k, 0, 1]
            c, d0, d1 = Cm[0, k, 0], Dm[0, k, 0], Dm[0, k, 1]
            xs = x[:, 0]
            p = (lung.P0 + d1) + c * xs + d0 * qv
            x = (a * xs + b0 * qv + b1)[:, None]
        elif uniform[t]:
            k = int(ph[0])
            inp = np.stack([qv, ones], axis=1)
            p = lung.P0 + x @ Cm[0, k] + inp @ Dm[0, k]
            x = x @ A[0, k].T + inp @ B[0, k].T
        else:
            inp = np.stack([qv, ones], axis=1)
            ph_i = ph.astype(np.intp)
            p = lung.P0 + np.einsum("bi,bi->b", Cm[which, ph_i], x) + np.einsum("bi,bi->b", Dm[which, ph_i], inp)
            x = np.einsum("bij,bj->bi", A[which, ph_i], x) + np.einsum("bij,bj->bi", B[which, ph_i], inp)
        bad = ~np.isfinite(p) | (np.abs(p) > DIVERGENCE_LIMIT_CMH2O)
        if bad.any():
            stable &= ~bad
            p = np.where(bad, np.nan, p)
            x = np.where(bad[:, None], 0.0, x)
        out["pressure"][t] = p
        out["u_in"][t] = u
        if uniform[t] and ph[0] == 0:
            out["flow"][t] = qv
        else:
            out["flow"][t] = qv - ph * (p - peep_b) / r_exhale
        y_meas = p if noise is None else p + noise[t]
        if noise is not None:
            out["measured"][t] = y_meas
    out = {k: v.T for k, v in out.items()}
    return ClosedLoopResult(target=target, u_out=np.asarray(u_out, float), dt=dt, stable=stable, **out)
