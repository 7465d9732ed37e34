"""Output-error simulation of any lung model over a breath batch, with exact parameter Jacobians.

The model's own CasADi RK4 step (:func:`ventctl.sim.rk4.rk4_step`: the shared sampled-data
convention, the flow held over each sample) is accumulated over the steps of a breath
(``Function.mapaccum``) and mapped over the breaths (``Function.map``); CasADi's algorithmic
differentiation of that graph gives ``dP/dparams`` and ``dP/dx0`` in the same call. This is what the
nonlinear stage of :func:`ventctl.identify.fit.fit` hands to ``scipy.optimize.least_squares``.
"""

from __future__ import annotations

import functools

import numpy as np

from ventctl.sim.rk4 import MAP_THREADS, rk4_step
from ventctl.sim.rk4 import rollout as simulate  # noqa: F401 (the fit's plain rollout)
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")


@functools.lru_cache(maxsize=64)
def rollout(base: str, effects: tuple, mode: str, dt: float, n_sub: int, nb: int, nt: int) -> ca.Function:
    """CasADi function ``F(x0, *inputs, p, s) -> (y, dy/dp, dy/ds)`` of a (nb breaths x nt steps) batch
    (without the Jacobians: :func:`ventctl.sim.rk4.rollout`, imported here as ``simulate``).

    ``x0`` (nx, nb) initial states; ``inputs`` each (1, nb*nt), breath-major (flow mode: ``Q``,
    ``Qdot``; command modes: ``Q_valve``, ``g``, ``PEEP``, ``Qdot``); ``p`` the model's internal
    parameter vector; ``s`` (nx) a shift added to the state of every breath (its Jacobian gives each
    breath's sensitivity to its own initial state, since breaths are independent). ``y`` (1, nb*nt) is
    the undelayed pressure, cmH2O.
    """
    step = rk4_step(base, effects, mode, float(dt), int(n_sub))
    nx = step.size1_in(0)
    npar = step.size1_in(step.n_in() - 1)
    sim = step.mapaccum(nt)
    sim = sim.map(nb, "thread", MAP_THREADS) if nb > 1 else sim
    n_inputs = step.n_in() - 2
    X0 = ca.MX.sym("x0", nx, nb)
    U = [ca.MX.sym(f"u{i}", 1, nb * nt) for i in range(n_inputs)]
    P = ca.MX.sym("p", npar)
    S = ca.MX.sym("s", nx)
    _, y = sim(X0 + ca.repmat(S, 1, nb), *U, P)
    yv = ca.reshape(y, nb * nt, 1)
    return ca.Function("rollout", [X0, *U, P, S], [y, ca.jacobian(yv, P), ca.jacobian(yv, S)])


def simulate_with_jacobian(model, mode: str, dt: float, n_sub: int, x0: np.ndarray, inputs: list[np.ndarray]):
    """Simulate ``model`` over a padded batch and return ``(y, dy/dp, dy/dx0)``.

    Parameters
    ----------
    x0 : ndarray (nb, nx)
        Initial state of every breath.
    inputs : list of ndarray (nb, nt)
        The step's inputs (see :func:`rollout`).

    Returns
    -------
    y : ndarray (nb, nt)
        Undelayed pressure, cmH2O.
    jp : ndarray (nb, nt, n_params)
        Its derivative with respect to the internal parameter vector.
    jx : ndarray (nb, nt, nx)
        Its derivative with respect to the breath's own initial state.
    """
    nb, nt = inputs[0].shape
    F = rollout(model.base.name, model.effect_names, mode, float(dt), int(n_sub), nb, nt)
    nx = x0.shape[1]
    args = [np.ascontiguousarray(x0.T)] + [np.reshape(u, (1, nb * nt)) for u in inputs]
    y, jp, jx = F(*args, model.param_vector(), np.zeros(nx))
    return (np.asarray(y).reshape(nb, nt), np.asarray(jp).reshape(nb, nt, -1),
            np.asarray(jx).reshape(nb, nt, nx))
