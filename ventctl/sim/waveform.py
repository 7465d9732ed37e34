"""Target pressure waveforms: PEEP -> PIP (held for the inspiratory time) -> PEEP."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.units import S_PER_MIN


@dataclass(frozen=True)
class BreathTarget:
    """One pressure-control breath.

    Attributes
    ----------
    peep : float
        Positive end-expiratory pressure, cmH2O.
    pip : float
        Peak inspiratory pressure (the plateau target), cmH2O.
    ti : float
        Inspiratory time, s.
    rr : float
        Respiratory rate, breaths/min (breath period 60/rr s).
    ramp : float
        Rise time of the target from PEEP to PIP, s (0: a step).
    """

    peep: float = 5.0
    pip: float = 25.0
    ti: float = 1.0
    rr: float = 20.0
    ramp: float = 0.0

    @property
    def period(self) -> float:
        """Breath period, s."""
        return S_PER_MIN / self.rr

    def n_steps(self, dt: float) -> int:
        """Samples per breath at sample period ``dt`` (s)."""
        return int(round(self.period / dt))


def target_batch(peep, pip, ti, ramp, n_steps: int, dt: float) -> tuple[np.ndarray, np.ndarray]:
    """Target pressure and expiratory-valve state for a batch of breaths.

    Parameters are scalars or arrays broadcastable to (n_batch,): PEEP and PIP (cmH2O), inspiratory
    time and ramp (s). Returns ``(target, u_out)``, each (n_batch, n_steps): the target rises linearly
    from PEEP to PIP over ``ramp`` s, holds PIP until ``ti``, then returns to PEEP; ``u_out`` is 0 during
    inspiration (t < ti) and 1 after.
    """
    peep, pip, ti, ramp = (np.atleast_1d(np.asarray(a, dtype=float)) for a in (peep, pip, ti, ramp))
    peep, pip, ti, ramp = np.broadcast_arrays(peep, pip, ti, ramp)
    t = np.arange(n_steps) * dt
    frac = np.clip(t[None, :] / np.maximum(ramp[:, None], 1e-12), 0.0, 1.0)
    insp = t[None, :] < ti[:, None] - 1e-9
    target = np.where(insp, peep[:, None] + frac * (pip - peep)[:, None], peep[:, None])
    return target, (~insp).astype(float)
