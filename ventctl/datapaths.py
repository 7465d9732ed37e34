"""Where real measurement data live.

Search order: an explicit directory (``--data-dir``), the ``VENTCTL_DATA`` environment variable, then
``../shared/data`` relative to the project root or to the current directory. The full real data set
is never copied into the repository (``ventctl data fetch`` downloads it); three real RespiraWorks
recordings are bundled under ``data/respiraworks/`` (Apache-2.0, with LICENSE and NOTICE) beside the
SYNTHETIC set under ``data/synthetic/`` (``ventctl synth --bundled data``).
"""

from __future__ import annotations

import os
from pathlib import Path

from ventctl.errors import DataNotFoundError

#: environment variable naming the real-data directory
DATA_ENV = "VENTCTL_DATA"
#: project root (the directory holding ``pyproject.toml`` in a source checkout)
PROJECT_ROOT = Path(__file__).resolve().parent.parent
#: data bundled with the repository (a spec's ``bundled/`` prefix)
BUNDLED_DATA = PROJECT_ROOT / "data"
#: the bundled SYNTHETIC replays (``ventctl synth --bundled data``; planted effects in their headers)
BUNDLED_SYNTHETIC = BUNDLED_DATA / "synthetic"
#: the bundled REAL recordings: unmodified RespiraWorks files, Apache-2.0 (LICENSE and NOTICE there)
BUNDLED_REAL = BUNDLED_DATA / "respiraworks"
#: attribution of the RespiraWorks recordings (source repository, licence), as the reports print it
RESPIRAWORKS_ATTRIBUTION = ("RespiraWorks/Ventilator (github.com/RespiraWorks/Ventilator, commit 718bce0), "
                            "Apache License 2.0")


def provenance(replay) -> str:
    """Where a replay comes from, for reports: ``"real"``, ``"SYNTHETIC"`` or ``""`` (unknown), with the
    source: a real RespiraWorks recording names the upstream repository and licence, a synthetic one
    its generator and planted effects (its header's ``synthetic`` / ``planted_effects`` keys)."""
    extra = getattr(replay.meta, "extra", {}) or {}
    if str(extra.get("synthetic", "")).lower() == "true" or replay.meta.source.upper().startswith("SYNTHETIC"):
        planted = extra.get("planted_effects")
        return "SYNTHETIC (" + replay.meta.source.removeprefix("SYNTHETIC: ") + (
            f"; planted effects: {planted})" if planted else ")")
    if replay.format == "respiraworks":
        return f"real recording: {RESPIRAWORKS_ATTRIBUTION}"
    return ""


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
