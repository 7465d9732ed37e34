"""Where real measurement data live.

Search order: an explicit directory (``--data-dir``), the ``VENTCTL_DATA`` environment variable, then
``../shared/data`` relative to the project root or to the current directory. Data are never copied
into the repository; ``ventctl data fetch`` downloads them.
"""

from __future__ import annotations

import os
from pathlib import Path

from ventctl.errors import DataNotFoundError

#: environment variable naming the real-data directory
DATA_ENV = "VENTCTL_DATA"
#: project root (the directory holding ``pyproject.toml`` in a source checkout)
PROJECT_ROOT = Path(__file__).resolve().parent.parent
#: data bundled with the repository (synthetic replays made by ``ventctl synth``)
BUNDLED_DATA = PROJECT_ROOT / "data"


def _candidates(explicit: str | os.PathLike | None):
    if explicit:
        yield Path(explicit)
        return
    env = os.environ.get(DATA_ENV)
    if env:
        yield Path(env)
        return
    yield PROJECT_ROOT.parent / "shared" / "data"
    yield Path.cwd().parent / "shared" / "data"


def find_data_dir(explicit: str | os.PathLike | None = None, required: bool = False) -> Path | None:
    """The real-data directory, or None when there is none (DataNotFoundError when ``required``)."""
    for c in _candidates(explicit):
        if c.is_dir():
            return c
    if required:
        where = explicit or os.environ.get(DATA_ENV) or str(PROJECT_ROOT.parent / "shared" / "data")
        raise DataNotFoundError(f"{where}: no real-data directory there; pass --data-dir DIR, set "
                                f"{DATA_ENV}, or run 'ventctl data fetch respiraworks --dest DIR'")
    return None


def respiraworks_dir(explicit: str | os.PathLike | None = None, required: bool = False) -> Path | None:
    """The ``respiraworks/`` folder of the real-data directory, if present."""
    d = find_data_dir(explicit, required)
    if d is None:
        return None
    rw = d / "respiraworks" if (d / "respiraworks").is_dir() else d
    if not any(rw.glob("*/*.dat")) and not any(rw.glob("*.dat")):
        if required:
            raise DataNotFoundError(f"{rw}: no RespiraWorks .dat files found")
        return None
    return rw
