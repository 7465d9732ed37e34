"""A small nonlinear least-squares fit of a lung model's parameters to a flow-driven replay.

This is the first use of fitting: ``scipy.optimize.least_squares`` on the open-loop simulation error,
within the parameters' physical bounds. It is deliberately simple (no linear initialisation, no
standard errors, no excitation check); :mod:`ventctl.identify` builds the real identification.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from ventctl.errors import ModelError
from ventctl.physics.lung import LungModel
from ventctl.replay import Replay
from ventctl.sim.openloop import batch_breaths, flow_driven_batch

#: RK4 sub-steps are sized once, at the start, with this margin (so every evaluation uses the same step)
SUBSTEP_MARGIN = 2


@dataclass(frozen=True)
class QuickFit:
    """Result of :func:`fit_flow_driven`.

    Attributes
    ----------
    model : LungModel
        The model with the fitted parameters.
    free : tuple of str
        Names of the parameters that were fitted.
    rmse : float
        Root-mean-square pressure error at the optimum, cmH2O.
    nfev : int
        Simulations run.
    success : bool
        The optimiser's convergence flag.
    """

    model: LungModel
    free: tuple
    rmse: float
    nfev: int
    success: bool


def fit_flow_driven(model: LungModel, replay: Replay, free=None, reset: str = "breath") -> QuickFit:
    """Fit ``free`` parameters of ``model`` to a flow-driven replay.

    The current values of ``model`` are the starting point; bounds are the parameters' physical bounds.
    Residual: simulated minus measured pressure at every sample (cmH2O). Default ``free``: every
    parameter but P0 — each breath starts at rest at its measured pressure, so P0 cancels out of every
    model that is linear in volume (it only enters through a nonlinear elastance).
    """
    free = tuple(n for n in model.params if n != "P0") if free is None else tuple(free)
    info = {p.name: p for p in model.parameters()}
    unknown = [n for n in free if n not in info]
    if unknown:
        raise ModelError(f"fit of {model.name}: unknown parameter(s) {', '.join(unknown)}; valid: {', '.join(info)}")
    lb = np.array([info[n].lower for n in free])
    ub = np.array([info[n].upper for n in free])
    x0 = np.clip(np.array([model.params[n] for n in free]), lb, ub)
    q = replay.flow_or_derived()
    idx, valid = batch_breaths(replay, reset)
    qb, p_start, meas = q[idx], replay.pressure[idx[:, 0]], replay.pressure[idx]
    n_sub = None if model.is_linear else SUBSTEP_MARGIN * model.substeps(replay.dt)

    def residual(theta):
        m = model.with_params(**dict(zip(free, theta)))
        y = flow_driven_batch(m, qb, p_start, replay.dt, n_sub=n_sub)
        return (y - meas)[valid]

    scale = np.where(np.abs(x0) > 0, np.abs(x0), 1.0)
    res = scipy.optimize.least_squares(residual, x0, bounds=(lb, ub), x_scale=scale, diff_step=1e-6)
    fitted = model.with_params(**dict(zip(free, res.x)))
    return QuickFit(fitted, free, float(np.sqrt(np.mean(res.fun ** 2))), int(res.nfev), bool(res.success))
