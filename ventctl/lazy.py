"""Heavy third-party modules loaded on first use, so that a command pays only for what it uses
(``ventctl info`` needs numpy, not python-control, CasADi or scipy)."""

from __future__ import annotations

import importlib.util
import sys
from types import ModuleType


def lazy_module(name: str) -> ModuleType:
    """The module ``name``, executed on its first attribute access (:class:`importlib.util.LazyLoader`).

    ``control = lazy_module("control")`` at the top of a module stands for ``import control``; an
    already imported module is returned as it is.
    """
    if name in sys.modules:
        return sys.modules[name]
    spec = importlib.util.find_spec(name)
    if spec is None:
        raise ModuleNotFoundError(f"No module named {name!r}", name=name)
    loader = importlib.util.LazyLoader(spec.loader)
    spec.loader = loader
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    loader.exec_module(module)
    return module


def is_loaded(name: str) -> bool:
    """Whether ``name`` has been imported and executed (not only registered lazily)."""
    m = sys.modules.get(name)
    return m is not None and not isinstance(m, importlib.util._LazyModule)
