"""The one RK4 of ventctl: a lung model's CasADi equations integrated over one sample period.

:func:`rk4_step` builds the step of a model structure (:attr:`LungModel.equations`) for the
sampled-data conventions of :mod:`ventctl.sim.plant`; :func:`rollout` accumulates it over the steps
of a batch (``Function.mapaccum``) and maps it over the rows (``Function.map``): one CasADi call for
a whole replay. The fit's Jacobian rollout (:mod:`ventctl.identify.nonlinear`) builds on the same step.

:func:`compiled` turns such a CasADi function into C (CasADi's code generator), compiles it with the
system C compiler and loads it back (``casadi.external``): the same expression graph, evaluated as
machine code instead of by CasADi's virtual machine. The libraries are cached on disk, keyed by a hash
of the generated source, so only the first use of a structure pays for the compiler
(:func:`compiled_by_key`: found by a key of what the function is built from, so that a fresh process
does not even build it).
"""

from __future__ import annotations

import functools
import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from ventctl.casadi_store import cache_dir, enabled
from ventctl.lazy import lazy_module
from ventctl.physics.lung import equations

ca = lazy_module("casadi")

#: threads CasADi may use to map a rollout or a closed-loop step over the batch
MAP_THREADS = max(1, min(8, os.cpu_count() or 1))
#: the step's modes: the flow at the sensor held (``flow``: measured; ``command``: solved from the
#: valve flow and the exhalation limb at the sample), or the limb acting at every stage
MODES = ("flow", "command", "command_continuous")
#: C compiler (``$CC`` or gcc) and its flags for :func:`compiled`
COMPILER_FLAGS = ("-O2", "-shared", "-fPIC")
#: generated sources larger than this (bytes) run on the CasADi VM: the compiler would cost more than it saves
COMPILE_MAX_SOURCE = 400_000
#: seconds the compiler may take before :func:`compiled` gives up (and the VM runs the function)
COMPILE_TIMEOUT_S = 60.0


def integrate(rhs, x, h: float, n_sub: int):
    """Classic RK4 of ``rhs(x) -> (dx/dt, q)`` over ``n_sub`` steps of ``h`` s from ``x`` (CasADi
    expressions); returns ``(x_end, integral of q)`` (the quadrature uses the same stages)."""
    area = 0.0
    for _ in range(n_sub):
        k1, q1 = rhs(x)
        k2, q2 = rhs(x + 0.5 * h * k1)
        k3, q3 = rhs(x + 0.5 * h * k2)
        k4, q4 = rhs(x + h * k3)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        area = area + (h / 6.0) * (q1 + 2.0 * q2 + 2.0 * q3 + q4)
    return x, area


@functools.lru_cache(maxsize=256)
def rk4_step(base_name: str, effect_names: tuple, mode: str, dt: float, n_sub: int,
             with_flow: bool = False) -> ca.Function:
    """One sample period of a model structure as a CasADi function (fixed-step RK4, ``n_sub`` sub-steps).

    - ``mode="flow"``: ``(x, Q_k, Qdot_k, Qs_k, p) -> (x_k+1, P_k)``, the measured flow ``Q_k + Qs_k (t -
      t_k)`` over the period: held when the slope ``Qs_k`` (L/s², :func:`ventctl.physics.lung.flow_slope`)
      is 0, joined linearly to the next sample otherwise (the flow rides along the RK4 stages as a
      state, so a linear flow is integrated exactly).
    - ``mode="command"``: ``(x, Q_valve, g, P_ref, Qdot, p) -> (x_k+1, P_k)``: the held flow solves the
      exhalation loop at the sample, ``Q_k = Q_valve - g (P(x_k, Q_k) - P_ref)`` (Newton; g the
      exhalation-path conductance, L/s/cmH2O, P_ref the pressure it vents to, cmH2O).
    - ``mode="command_continuous"``: same inputs; the loop is solved at every RK4 stage (the limb acts
      continuously: exact, and stable for exhalation modes faster than the sample period).

    ``P_k`` is the airway pressure at the start of the period (cmH2O, undelayed). ``n_sub = 0`` leaves
    the state where it is (the output and the held flow at the sample only). With ``with_flow``
    a third output ``Q_k`` is the net flow into the patient averaged over the period (L/s, what a flow
    sensor reports: the held flow itself, or in the continuous mode the RK4 quadrature of the flow).
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {', '.join(MODES)}, not {mode!r}")
    eq = equations(base_name, effect_names)
    x, pv = ca.SX.sym("x", len(eq.state_names)), ca.SX.sym("p", len(eq.param_names))
    qd = ca.SX.sym("Qdot")
    if mode == "flow":
        qk, qs = ca.SX.sym("Q"), ca.SX.sym("Qs")
        ins, y = [x, qk, qd, qs, pv], eq.h(x, qk, qd, pv)
    else:
        qv, g, pref = ca.SX.sym("Qv"), ca.SX.sym("g"), ca.SX.sym("P_ref")
        ins, y = [x, qv, g, pref, qd, pv], eq.h_cmd(x, qv, g, pref, qd, pv)
        qk = eq.q_cmd(x, qv, g, pref, qd, pv)
    nx = x.numel()
    if mode == "command_continuous":
        def rhs(xx):
            return eq.f_cmd(xx, qv, g, pref, qd, pv), eq.q_cmd(xx, qv, g, pref, qd, pv)
    elif mode == "flow":
        def rhs(xq):    # the state and the flow along its ramp
            return ca.vertcat(eq.f(xq[:nx], xq[nx], qd, pv), qs), xq[nx]
    else:
        def rhs(xx):
            return eq.f(xx, qk, qd, pv), qk
    xk, area = integrate(rhs, ca.vertcat(x, qk) if mode == "flow" else x, dt / max(n_sub, 1), n_sub)
    xk = xk[:nx]
    outs = [xk, y] + ([area / dt if mode != "command" and n_sub > 0 else qk] if with_flow else [])
    return ca.Function(f"{mode}_step", ins, outs)


@functools.lru_cache(maxsize=64)
def _rollout_function(base_name: str, effect_names: tuple, mode: str, dt: float, n_sub: int, nb: int,
                      nt: int) -> ca.Function:
    sim = rk4_step(base_name, effect_names, mode, dt, n_sub).mapaccum(nt)
    return sim.map(nb, "thread", MAP_THREADS) if nb > 1 else sim


def rollout(lung, mode: str, dt: float, n_sub: int, x0: np.ndarray, inputs: list[np.ndarray]) -> np.ndarray:
    """Undelayed pressure (nb, nt), cmH2O, of ``lung`` over a batch in one CasADi call.

    ``x0`` (nb, nx) initial states; ``inputs`` each (nb, nt), the step's inputs in order (flow mode:
    ``Q``, ``Qdot``, ``Qs``; command modes: ``Q_valve``, ``g``, ``P_ref``, ``Qdot``), each held over its sample.
    """
    nb, nt = inputs[0].shape
    sim = _rollout_function(lung.base.name, lung.effect_names, mode, float(dt), int(n_sub), nb, nt)
    args = [np.ascontiguousarray(np.asarray(x0, dtype=float).T)] + [np.reshape(u, (1, nb * nt)) for u in inputs]
    _, y = sim(*args, lung.param_vector())
    return np.asarray(y).reshape(nb, nt)


@functools.lru_cache(maxsize=1)
def _compiler() -> str | None:
    return shutil.which(os.environ.get("CC", "gcc"))


def compiled(fn: ca.Function) -> ca.Function:
    """``fn`` compiled to machine code (CasADi code generation + the C compiler), or ``fn`` itself when
    compilation is off (``VENTCTL_COMPILE=0``), no compiler is found, the source is too large
    (``COMPILE_MAX_SOURCE``) or the compiler or the cache fails.

    The shared library is cached in :func:`ventctl.casadi_store.cache_dir` under a hash of the generated
    source, the CasADi version and the compiler flags; it is written under a temporary name and renamed,
    so concurrent processes never load a half-written file. The function computes the same expressions
    (the generated code evaluates the same graph; results agree to rounding).
    """
    cc = _compiler()
    if not enabled() or cc is None:
        return fn
    src = _source(fn)
    if src is None:
        return fn
    key = _key(src, cc)
    return _load_or_compile(fn, cache_dir() / f"{fn.name()}_{key}.so", src, cc)


def compiled_by_key(name: str, key: str, build) -> ca.Function:
    """:func:`compiled` of the function ``build()`` (named ``name``) found in the cache by ``key`` alone:
    when its library exists, the function is neither built nor generated (what a fresh process would
    otherwise spend tracing, differentiating and generating a large graph), else it is built, compiled
    and stored under ``key``. ``key`` must determine the function: the caller hashes what it is built
    from (the serialised model step and the code that composes it); the CasADi version, the compiler and
    its flags are added here.
    """
    cc = _compiler()
    if not enabled() or cc is None:
        return build()
    lib = cache_dir() / f"{name}_{_key(key, cc)}.so"
    if lib.exists():
        try:
            return ca.external(name, str(lib))
        except RuntimeError:
            pass
    fn = build()
    src = _source(fn)
    return fn if src is None else _load_or_compile(fn, lib, src, cc)


def _source(fn: ca.Function) -> str | None:
    """CasADi's generated C of ``fn`` (None when larger than ``COMPILE_MAX_SOURCE``)."""
    cg = ca.CodeGenerator(f"{fn.name()}.c")
    cg.add(fn)
    src = cg.dump()
    return None if len(src) > COMPILE_MAX_SOURCE else src


def _key(text: str, cc: str) -> str:
    return hashlib.sha256("\0".join([text, ca.__version__, cc, *COMPILER_FLAGS]).encode()).hexdigest()[:20]


def _load_or_compile(fn: ca.Function, lib: Path, src: str, cc: str) -> ca.Function:
    folder = lib.parent
    try:
        if not lib.exists():
            folder.mkdir(parents=True, exist_ok=True)
            with tempfile.TemporaryDirectory(dir=folder) as tmp:
                c_file, tmp_lib = Path(tmp) / "f.c", Path(tmp) / "f.so"
                c_file.write_text(src)
                subprocess.run([cc, *COMPILER_FLAGS, "-o", str(tmp_lib), str(c_file)], check=True,
                               capture_output=True, timeout=COMPILE_TIMEOUT_S)
                os.replace(tmp_lib, lib)
        return ca.external(fn.name(), str(lib))
    except (OSError, subprocess.SubprocessError, RuntimeError):
        return fn
