"""Output-error simulation of any lung model over a breath batch, with exact parameter Jacobians.

The model's own CasADi RK4 step (:func:`ventctl.sim.rk4.rk4_step`: the shared sampled-data
convention, the measured flow held over each sample or joined linearly to the next) is the only
simulator. For the Jacobians the step is
augmented with its forward sensitivities (:func:`sample_step`): with ``θ = (p, x0)`` and
``S = dx/dθ``, one sample period maps ``S`` to ``(∂x⁺/∂x) S + [∂x⁺/∂p, 0]`` and the pressure's
derivative is ``(∂P/∂x) S + [∂P/∂p, 0]``, the partial derivatives taken by CasADi from the step itself
(the chain rule of the discrete rollout: the same numbers as differentiating the whole rollout, at the
cost of one augmented step per sample). The step is compiled to machine code once per structure and
sample period (:func:`ventctl.sim.rk4.compiled`, cached on disk), accumulated over the steps of a
breath (``Function.mapaccum``) and mapped over the breaths (``Function.map``). This is what the
nonlinear stage of :func:`ventctl.identify.fit.fit` hands to ``scipy.optimize.least_squares``.

**Exact path.** A flow-driven structure whose equations are affine in the state and the flow
(leak, circuit compliance, viscoelastic tissue, sensor delay, ...: checked symbolically,
:func:`affine_system`) needs no RK4: its forward-sensitivity system is itself affine, so the sample
step is its zero-order-hold discretisation (:func:`ventctl.sim.exact.zoh`, one matrix exponential per
evaluation) and the rollout is an exact linear response (:func:`ventctl.sim.exact.lti_response`). It is
the limit of the RK4 rollout as the sub-steps go to zero (the same convention, no truncation error), at
a cost that does not grow with the stiffness of the parameters; ``n_sub`` is then ignored.
"""

from __future__ import annotations

import functools
import hashlib
import sys

import numpy as np

from ventctl.casadi_store import source_key, stored
from ventctl.lazy import lazy_module
from ventctl.physics.lung import equations, structure_sources
from ventctl.sim.exact import lti_response, zoh
from ventctl.sim.rk4 import compiled, compiled_by_key, rk4_step

ca = lazy_module("casadi")


def _unique_name(kind: str, *key) -> str:
    """A C-safe function name unique to ``key`` (compiled libraries of different structures never share
    a symbol name)."""
    return f"ventctl_{kind}_{hashlib.sha256(repr(key).encode()).hexdigest()[:16]}"


def _tangent(fn: ca.Function, k: int, nx: int, npar: int, held: bool = False, stacked: bool = False) -> ca.Function:
    """Output ``k`` of ``fn(x, *u, p)`` and its derivative with respect to ``θ = (p, x0)``, as a function
    ``(z, *u, p[, dq]) -> (o, do/dθ)`` of ``z = [x; vec(S)]``, ``S = dx/dθ`` (nx, np + nx): the chain
    rule ``(∂o/∂x) S + [∂o/∂p, 0]`` (+ ``(∂o/∂u0) dq`` with ``held``: ``dq`` (1, np + nx) the derivative
    of the first input, the held flow). ``stacked``: one output ``[o; vec(do/dθ)]`` (the next ``z``)."""
    x, S, p = ca.SX.sym("x", nx), ca.SX.sym("S", nx, npar + nx), ca.SX.sym("p", npar)
    u = [ca.SX.sym(fn.name_in(i), fn.sparsity_in(i)) for i in range(1, fn.n_in() - 1)]
    dq = [ca.SX.sym("dq", 1, npar + nx)] if held else []
    o = fn(x, *u, p)[k]
    d = ca.mtimes(ca.jacobian(o, x), S) + ca.horzcat(ca.jacobian(o, p), ca.SX(o.numel(), nx))
    if held:
        d = d + ca.mtimes(ca.jacobian(o, u[0]), dq[0])
    # common subexpressions merged (the sensitivities repeat the step's own terms): fewer operations, the same arithmetic
    outs = [ca.cse(ca.vertcat(o, ca.vec(d)))] if stacked else [ca.cse(o), ca.cse(d)]
    return ca.Function(f"{fn.name()}_d{k}", [ca.vertcat(x, ca.vec(S)), *u, p, *dq], outs)


@functools.lru_cache(maxsize=256)
def sample_step(base: str, effects: tuple, mode: str, dt: float, n_sub: int, sens: bool = True) -> ca.Function:
    """One sample period of a structure, as :func:`ventctl.sim.rk4.rk4_step`, optionally with its
    forward sensitivities: ``(z, *inputs, p) -> (z⁺, out)``.

    Built from the model's own step: the output (and the held flow of the ``command`` mode) of
    :func:`rk4_step` with no sub-step at the start of the period, then ``n_sub`` RK4 sub-steps of
    ``dt/n_sub`` (:func:`rk4_step` with one sub-step, repeated by ``Function.fold``: the same
    arithmetic as the unrolled step, and a graph whose size does not grow with ``n_sub``). A held-flow
    mode integrates every sub-step at the flow held over the sample (measured, or solved at the sample
    for ``command``), exactly as :func:`rk4_step` does.

    Without ``sens``: ``z = x`` and ``out = P``. With ``sens``: ``z = [x; vec(S)]`` (column-major),
    ``S = dx/dθ`` of shape (nx, np + nx) with ``θ = (p, x0)`` (start a breath from ``S = [0, I]``);
    ``out = [P; dP/dθ]`` (1 + np + nx). ``P`` is the undelayed pressure at the start of the period
    (cmH2O); inputs as :func:`rk4_step`.
    """
    dt, n_sub = float(dt), int(n_sub)
    head = rk4_step(base, effects, mode, dt, 0, with_flow=mode == "command")   # (x, *u, p) -> (x, P[, Q])
    sub = rk4_step(base, effects, "command_continuous" if mode == "command_continuous" else "flow",
                   dt / n_sub, 1)                                               # (x, *u_sub, p) -> (x⁺, .)
    nx, npar = head.size1_in(0), head.size1_in(head.n_in() - 1)
    u = [ca.MX.sym(head.name_in(i), head.sparsity_in(i)) for i in range(1, head.n_in() - 1)]
    p = ca.MX.sym("p", npar)
    nz = nx * (1 + npar + nx) if sens else nx
    z = ca.MX.sym("z", nz)
    if not sens:
        y, q = head(z, *u, p)[1:3] if mode == "command" else (head(z, *u, p)[1], None)
        sub_u = [q, u[-1], ca.MX(0.0)] if mode == "command" else u   # the solved flow, held
        si = sub.sx_in()
        kernel = ca.Function("kernel", si, sub.call(si)[:1])
        return ca.Function(_unique_name("step", base, effects, mode, dt, n_sub), [z, *u, p],
                           [_fold(kernel, mode, n_sub, dt / n_sub, z, sub_u, p, []), y])
    if n_sub == 1:
        # one sub-step: the whole step as one expression, so that the output at the start of the period
        # and the first RK4 stage share their common terms (the same arithmetic, done once)
        z, p = ca.SX.sym("z", nz), ca.SX.sym("p", npar)
        u = [ca.SX.sym(head.name_in(i), head.sparsity_in(i)) for i in range(1, head.n_in() - 1)]
    sym = ca.SX if n_sub == 1 else ca.MX
    y, dy = _tangent(head, 1, nx, npar)(z, *u, p)
    held = mode != "command_continuous"
    if mode == "command":
        q, dq = _tangent(head, 2, nx, npar)(z, *u, p)
        sub_u, extra = [q, u[-1], sym(0.0)], [dq]
    else:
        sub_u, extra = u, ([sym(1, npar + nx)] if held else [])
    kernel = _tangent(sub, 0, nx, npar, held=held, stacked=True)
    if n_sub == 1:
        outs = ca.cse([kernel(z, *sub_u, p, *extra), ca.vertcat(y, dy.T)])
    else:
        outs = [_fold(kernel, mode, n_sub, dt / n_sub, z, sub_u, p, extra), ca.vertcat(y, dy.T)]
    return ca.Function(_unique_name("sens", base, effects, mode, dt, n_sub), [z, *u, p], outs)


def _fold(kernel: ca.Function, mode: str, n_sub: int, h: float, z, u: list, p, extra: list):
    """``n_sub`` sub-steps of ``kernel(z, *u, p, *extra) -> z⁺`` (``Function.fold``). In the flow mode
    the flow of each sub-step's start rides along with the state, ``Q + j h Qs`` (``u = [Q, Qdot,
    Qs]``): the same ramp as the unrolled step of :func:`rk4_step`."""
    if mode != "flow":
        return kernel.fold(n_sub)(z, *u, p, *extra)
    nz = z.numel()
    zq, qd, qs = ca.MX.sym("zq", nz + 1), ca.MX.sym("Qdot"), ca.MX.sym("Qs")
    rest = [ca.MX.sym(f"e{i}", e.sparsity()) for i, e in enumerate(extra)]
    pp = ca.MX.sym("p", p.sparsity())
    ramp = ca.Function("ramp", [zq, qd, qs, pp, *rest],
                       [ca.vertcat(kernel(zq[:nz], zq[nz], qd, qs, pp, *rest), zq[nz] + h * qs)])
    return ramp.fold(n_sub)(ca.vertcat(z, u[0]), u[1], u[2], p, *extra)[:nz]


@functools.lru_cache(maxsize=256)
def _step(base: str, effects: tuple, mode: str, dt: float, n_sub: int, sens: bool) -> ca.Function:
    """The compiled :func:`sample_step` of one structure, mode, period and sub-steps, found in the compile
    cache by what it is built from: the sources of this module, of the RK4 step it composes and of the
    structure's equations (:func:`ventctl.sim.rk4.compiled_by_key`; a fresh process loads the library
    without building the step or tracing its sensitivities)."""
    dt, n_sub, sens = float(dt), int(n_sub), bool(sens)
    key = source_key(sys.modules[__name__], rk4_step, *structure_sources(base, effects),
                     detail=repr((base, effects, mode, dt, n_sub, sens)))
    build = functools.partial(sample_step, base, effects, mode, dt, n_sub, sens)
    if key is None:                 # a component without a source file: found by its generated source
        return compiled(build())
    return compiled_by_key(_unique_name("sens" if sens else "step", base, effects, mode, dt, n_sub), key, build)


@functools.lru_cache(maxsize=128)
def rollout(base: str, effects: tuple, mode: str, dt: float, n_sub: int, nb: int, nt: int,
            sens: bool = True) -> ca.Function:
    """CasADi function ``F(z0, *inputs, p) -> (z_end, out)`` of a (nb breaths x nt steps) batch: the
    compiled :func:`sample_step` (with sensitivities when ``sens``; without, its state and output are
    ``x`` and ``P``) accumulated over the steps and mapped over the breaths.

    ``z0`` (nz, nb) initial (augmented) states; ``inputs`` each (1, nb*nt), breath-major (flow mode:
    ``Q``, ``Qdot``; command modes: ``Q_valve``, ``g``, ``PEEP``, ``Qdot``); ``p`` the model's internal
    parameter vector; ``out`` (nout, nb*nt).
    """
    acc = _step(base, effects, mode, float(dt), int(n_sub), bool(sens)).mapaccum(nt)
    return acc.map(nb, "serial") if nb > 1 else acc


@functools.lru_cache(maxsize=256)
def affine_system(base: str, effects: tuple) -> ca.Function | None:
    """:func:`assemble_affine_system`, cached in process and in :mod:`ventctl.casadi_store`."""
    key = source_key(sys.modules[__name__], *structure_sources(base, effects), detail=repr((base, effects)))
    return stored("affine", key, lambda: {"F": assemble_affine_system(base, effects)})["F"]


def assemble_affine_system(base: str, effects: tuple) -> ca.Function | None:
    """The continuous forward-sensitivity system of a flow-driven structure, or None when its equations
    are not affine in the state and the flow.

    ``p -> (F, G, H, D)`` of ``dz/dt = F z + G u``, ``[P; dP/dθ] = H z + D u``, with
    ``z = [x; vec(S)]`` (column-major), ``S = dx/dθ`` (nx, np + nx), ``θ = (p, x0)``, and
    ``u = [Q, Qdot, 1]`` (the last column carries the affine terms; a flow slope within the sample, a
    third input of the batch, ramps the ``Q`` column: :func:`ventctl.sim.exact.zoh` with ``ramp``). For
    an affine model ``dS/dt = (∂f/∂x) S + [∂f/∂p, 0]`` is affine in ``(z, u)`` too, so the matrices are
    exact Jacobians of the augmented equations (CasADi), not a linearisation.
    """
    eq = equations(base, effects)
    nx, npar = len(eq.state_names), len(eq.param_names)
    x, S, p = ca.SX.sym("x", nx), ca.SX.sym("S", nx, npar + nx), ca.SX.sym("p", npar)
    q, qd = ca.SX.sym("Q"), ca.SX.sym("Qdot")
    f, h = eq.f(x, q, qd, p), eq.h(x, q, qd, p)
    sens = ca.vertcat(f, ca.vec(ca.mtimes(ca.jacobian(f, x), S) + ca.horzcat(ca.jacobian(f, p), ca.SX(nx, nx))))
    out = ca.vertcat(h, (ca.mtimes(ca.jacobian(h, x), S) + ca.horzcat(ca.jacobian(h, p), ca.SX(1, nx))).T)
    z, u = ca.vertcat(x, ca.vec(S)), ca.vertcat(q, qd)
    if ca.depends_on(ca.jacobian(ca.vertcat(sens, out), ca.vertcat(z, u)), ca.vertcat(z, u)):
        return None
    zu = ca.vertcat(z, u)
    const = [ca.substitute(e, zu, ca.SX.zeros(zu.shape)) for e in (sens, out)]
    mats = [ca.jacobian(sens, z), ca.horzcat(ca.jacobian(sens, u), const[0]),
            ca.jacobian(out, z), ca.horzcat(ca.jacobian(out, u), const[1])]
    return ca.Function(_unique_name("affine", base, effects), [p], [ca.densify(m) for m in mats])


def has_exact_path(model, mode: str) -> bool:
    """True when :func:`simulate` and :func:`simulate_with_jacobian` take the exact path for ``model`` in
    ``mode`` (flow-driven and affine; ``n_sub`` is then ignored)."""
    return _exact(model, mode, True) is not None


def _exact(model, mode: str, exact: bool):
    """The structure's :func:`affine_system` when the exact path applies (asked for, flow-driven, affine)."""
    return affine_system(model.base.name, model.effect_names) if exact and mode == "flow" else None


def _exact_response(fn, model, dt: float, x0: np.ndarray, inputs: list[np.ndarray], sens: bool) -> np.ndarray:
    """(nb, nt, 1 [+ np + nx]) outputs of the exact path (pressure, then its derivatives)."""
    pv = model.param_vector()
    F, G, H, D = (np.ascontiguousarray(m) for m in _call(fn, pv))
    nb, nx = x0.shape
    if sens:
        z0 = _augmented_start(x0, len(pv))
    else:                                       # the state block alone: x does not depend on S
        F, G, H, D, z0 = F[:nx, :nx], G[:nx], H[:1, :nx], D[:1], x0
    u = [inputs[0], inputs[1], np.ones_like(inputs[0])]
    if len(inputs) > 2:             # the flow's slope within each sample (the flow joined linearly)
        u.append(inputs[2])
        D = np.hstack([D, np.zeros((D.shape[0], 1))])    # the pressure at the sample does not see it
    Fd, Gd = zoh(F, G, dt, ramp=(0,) if len(inputs) > 2 else ())
    return lti_response(Fd, Gd, H, D, z0, np.stack(u, axis=-1))


def _augmented_start(x0: np.ndarray, npar: int) -> np.ndarray:
    """``z0 = [x0; vec(S0)]`` of every breath (nb, nx (1 + npar + nx)), ``S0 = [0, I]``."""
    nb, nx = x0.shape
    s0 = np.hstack([np.zeros((nx, npar)), np.eye(nx)]).reshape(-1, order="F")
    return np.hstack([x0, np.broadcast_to(s0, (nb, s0.size))])


def _call(fn: ca.Function, *args: np.ndarray) -> list[np.ndarray]:
    """``fn`` evaluated on numpy arrays into numpy arrays through its buffer (no conversion to and from
    CasADi matrices, which costs more than a cheap rollout). CasADi stores a matrix column by column: an
    (r, c) input is any array of its r·c values in that order (a C-ordered (c, r) array), or of r values
    repeated over the c columns (as CasADi's call repeats a column); the outputs are (r, c) views."""
    buf, trigger = fn.buffer()
    keep = []
    for i, a in enumerate(args):
        r, c = fn.size_in(i)
        a = np.asarray(a, dtype=float).reshape(-1, r)
        keep.append(np.ascontiguousarray(np.broadcast_to(a, (c, r))))
        buf.set_arg(i, memoryview(keep[-1]))
    outs = [np.empty(fn.size_out(i)[::-1]) for i in range(fn.n_out())]
    for i, o in enumerate(outs):
        buf.set_res(i, memoryview(o))
    trigger()
    return [o.T for o in outs]


def simulate(model, mode: str, dt: float, n_sub: int, x0: np.ndarray, inputs: list[np.ndarray],
             exact: bool = True) -> np.ndarray:
    """Undelayed pressure (nb, nt), cmH2O, of ``model`` over a padded batch (the compiled RK4 rollout;
    the same convention as :func:`ventctl.sim.rk4.rollout`); with ``exact``, the exact path for an
    affine flow-driven structure."""
    nb, nt = inputs[0].shape
    fn = _exact(model, mode, exact)
    if fn is not None:
        return _exact_response(fn, model, dt, np.asarray(x0, dtype=float), inputs, False)[..., 0]
    F = rollout(model.base.name, model.effect_names, mode, float(dt), int(n_sub), nb, nt, sens=False)
    _, y = _call(F, x0, *inputs, model.param_vector())       # x0 (nb, nx): breath by breath, as CasADi's (nx, nb)
    return np.ascontiguousarray(y).reshape(nb, nt)


def simulate_with_jacobian(model, mode: str, dt: float, n_sub: int, x0: np.ndarray, inputs: list[np.ndarray],
                           exact: bool = True):
    """Simulate ``model`` over a padded batch and return ``(y, dy/dp, dy/dx0)`` (the compiled RK4
    rollout with its forward sensitivities; with ``exact``, the exact path for an affine flow-driven
    structure).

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
    x0 = np.asarray(x0, dtype=float)
    nx = x0.shape[1]
    pv = model.param_vector()
    npar = len(pv)
    fn = _exact(model, mode, exact)
    if fn is not None:
        out = _exact_response(fn, model, dt, x0, inputs, True)
        return out[..., 0], out[..., 1:1 + npar], out[..., 1 + npar:]
    F = rollout(model.base.name, model.effect_names, mode, float(dt), int(n_sub), nb, nt)
    _, out = _call(F, _augmented_start(x0, npar), *inputs, pv)
    out = np.ascontiguousarray(out)                # (1 + npar + nx, nb*nt), row-major as the fit expects
    d = out[1:].T.reshape(nb, nt, npar + nx)
    return out[0].reshape(nb, nt), d[..., :npar], d[..., npar:]
