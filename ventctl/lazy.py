"""Heavy third-party modules loaded on first use, so that a command pays only for what it uses
(``ventctl info`` needs numpy, not python-control, CasADi or scipy)."""

from __future__ import annotations

import importlib
import sys
from types import ModuleType


class _LazyModule(ModuleType):
    """Stands for a module until an attribute is first read; then imports it (the import system's
    own locks make that thread-safe) and takes over its namespace, so later reads are plain
    attribute reads."""

    def __getattr__(self, attr: str):
        real = importlib.import_module(self.__name__)
        self.__dict__.update(real.__dict__)
        return getattr(real, attr)


def lazy_module(name: str) -> ModuleType:
    """``control = lazy_module("control")`` at the top of a module stands for ``import control``:
    the module is imported when one of its attributes is first used (at once if it already is)."""
    return sys.modules.get(name) or _LazyModule(name)


def is_loaded(name: str) -> bool:
    """Whether the module ``name`` has been imported."""
    return name in sys.modules
