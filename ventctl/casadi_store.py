"""The on-disk store of ventctl's CasADi functions, so that a fresh process loads what an earlier one
built instead of building it again: the compiled libraries of :mod:`ventctl.sim.rk4` and the serialised
symbolic functions of a model structure (its equations, :func:`ventctl.physics.lung.equations`, and the
fit's affine sensitivity system, :func:`ventctl.identify.nonlinear.affine_system`).

Each entry is keyed by what it is built from (for the symbolic functions: the source files of the code
that builds them, every component's module included, and the CasADi version): a change to any of it
builds anew. ``VENTCTL_COMPILE=0`` turns the store off (everything built in process);
``VENTCTL_CASADI_CACHE`` sets its directory. A missing, unreadable or corrupted entry is built again;
a store that cannot be written is skipped.
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path

from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: environment variable: ``0`` turns the store off (nothing compiled, loaded or written)
COMPILE_ENV = "VENTCTL_COMPILE"
#: environment variable: directory of the store (default ``$XDG_CACHE_HOME/ventctl/casadi``)
COMPILE_CACHE_ENV = "VENTCTL_CASADI_CACHE"


def enabled() -> bool:
    """False when ``VENTCTL_COMPILE=0``."""
    return os.environ.get(COMPILE_ENV, "1") != "0"


def cache_dir() -> Path:
    """Directory of the store (``$VENTCTL_CASADI_CACHE``, else ``$XDG_CACHE_HOME/ventctl/casadi``, else
    ``~/.cache/ventctl/casadi``)."""
    env = os.environ.get(COMPILE_CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ventctl" / "casadi"


@functools.lru_cache(maxsize=None)
def _file_digest(path: str) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def source_key(*objects, detail: str = "") -> str | None:
    """A key of the source files that define ``objects`` (modules, classes or functions), of the CasADi
    version and of ``detail`` (what else the stored function depends on, e.g. the structure's names).
    None when one of them has no source file (defined interactively or by ``exec``): what it builds is
    not stored."""
    files = set()
    for o in objects:
        module = o if isinstance(o, type(sys)) else sys.modules.get(getattr(o, "__module__", None) or "")
        path = getattr(module, "__file__", None)
        if not path:
            return None
        files.add(path)
    try:
        digests = [_file_digest(f) for f in sorted(files)]
    except OSError:
        return None
    return hashlib.sha256("\0".join([ca.__version__, *digests, detail]).encode()).hexdigest()


def stored(kind: str, key: str | None, build: Callable[[], dict]) -> dict:
    """``build()`` (a dict of names to CasADi functions, None or JSON values), or the entry of ``kind``
    and ``key`` that an earlier call stored: loaded without calling ``build`` (``key`` None: built,
    not stored)."""
    if not enabled() or key is None:
        return build()
    path = cache_dir() / f"{kind}_{hashlib.sha256(key.encode()).hexdigest()[:20]}.json"
    try:
        data = json.loads(path.read_text())
        return {k: ca.Function.deserialize(v["casadi"]) if isinstance(v, dict) else v for k, v in data.items()}
    except (OSError, ValueError, KeyError, TypeError, RuntimeError):
        pass
    out = build()
    text = json.dumps({k: {"casadi": v.serialize()} if isinstance(v, ca.Function) else v for k, v in out.items()})
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile("w", dir=path.parent, suffix=".tmp", delete=False) as f:
            tmp = f.name
            f.write(text)
        os.replace(tmp, path)             # whole or absent: concurrent processes never read half a file
    except OSError:
        if tmp is not None and os.path.exists(tmp):
            os.unlink(tmp)
    return out
