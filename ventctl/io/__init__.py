"""Reading and writing replay files in every format ventctl knows.

Formats (chosen by content, the first non-empty lines, not by file extension):

- ``"canonical"``: the ventctl replay CSV (:mod:`ventctl.io.canonical`), also what ventctl writes;
- ``"kaggle"``: the Kaggle ventilator-pressure CSV (:mod:`ventctl.io.kaggle`);
- ``"respiraworks"``: RespiraWorks ``.dat`` recordings (:mod:`ventctl.io.respiraworks`).

Every reader returns :class:`~ventctl.replay.Replay` objects in ventctl units (pressure cmH2O,
flow L/s, volume L, time s, R cmH2O/(L/s), C mL/cmH2O) and raises
:class:`~ventctl.errors.InputFileError` naming file, line or column, what is wrong and what is valid.
"""

from __future__ import annotations

import os
from pathlib import Path

from ventctl.errors import InputFileError
from ventctl.io import _table, canonical, kaggle, respiraworks
from ventctl.io.describe import describe
from ventctl.replay import Replay

#: format name -> reader ``(path, text) -> Replay``
READERS = {
    canonical.FORMAT: canonical.read,
    kaggle.FORMAT: kaggle.read,
    respiraworks.FORMAT: respiraworks.read,
}
FORMATS = tuple(READERS)
#: file name endings :func:`read_replays` picks up in a directory
REPLAY_SUFFIXES = (".csv", ".dat")
_KNOWN = ("a canonical ventctl CSV header (time,pressure,...), the Kaggle header "
          "(id,breath_id,R,C,time_step,u_in,u_out,pressure) or a RespiraWorks .dat header "
          "(time(sec) pc_setpoint pressure ...)")

__all__ = ["FORMATS", "describe", "detect_format", "read_replay", "read_replays", "write_replay"]


def _detect(path: str, text: str) -> str:
    comments, hline, header = _table.head(text)
    if not hline:
        raise InputFileError(path, f"no header line, only '#' comments: expected {_KNOWN}")
    if "," in header:
        names = _table.split_names(header, ",")
        return kaggle.FORMAT if all(k in names for k in kaggle.KEY_COLUMNS) else canonical.FORMAT
    names = header.split()
    if len(names) > 1 or path.lower().endswith(".dat"):
        return respiraworks.FORMAT
    return canonical.FORMAT  # one column: the canonical reader says what is missing


def detect_format(path: str | os.PathLike) -> str:
    """The format of a replay file, from its first non-empty lines: one of :data:`FORMATS`.

    A header with commas is Kaggle when it has ``breath_id`` and ``time_step``, else canonical; a
    whitespace-separated header of several names (or a ``.dat`` file) is RespiraWorks.

    Raises
    ------
    InputFileError
        Missing, unreadable or empty file, or no header line.
    """
    p = os.fspath(path)
    return _detect(p, _table.read_text(p))


def read_replay(path: str | os.PathLike, fmt: str | None = None) -> Replay:
    """Read one replay file (format detected from content unless ``fmt`` names one).

    A Kaggle file with several (R, C) settings gives one replay of all breaths with per-row R and C
    extra columns; :func:`read_replays` splits it.

    Raises
    ------
    InputFileError
        For every problem with the file (see the format modules), or an unknown ``fmt``.
    """
    p = os.fspath(path)
    if fmt is not None and fmt not in READERS:
        raise InputFileError(p, f"unknown format '{fmt}': valid formats are {', '.join(FORMATS)}")
    text = _table.read_text(p)
    return READERS[fmt or _detect(p, text)](p, text)


def read_replays(path: str | os.PathLike) -> list[Replay]:
    """All replays in a file or directory.

    A file gives one replay, or one per (R, C) setting for a Kaggle file; a directory gives every
    ``.csv`` and ``.dat`` file under it (recursively, sorted by relative path; hidden files skipped).

    Raises
    ------
    InputFileError
        A missing path, a directory without replay files, or any unreadable file.
    """
    p = Path(path)
    if p.is_dir():
        files = sorted(f for f in p.rglob("*") if f.is_file() and f.suffix.lower() in REPLAY_SUFFIXES
                       and not any(part.startswith(".") for part in f.relative_to(p).parts))
        if not files:
            raise InputFileError(str(p), f"directory has no replay files (expected {', '.join(REPLAY_SUFFIXES)})")
    else:
        files = [p]
    out = []
    for f in files:
        r = read_replay(f)
        out.extend(kaggle.split_settings(r) if r.format == kaggle.FORMAT else [r])
    return out


def write_replay(replay: Replay, path: str | os.PathLike) -> None:
    """Write ``replay`` as a canonical ventctl CSV, atomically; reading it back reproduces every
    column exactly (floats are written by ``repr``)."""
    canonical.write(replay, path)
