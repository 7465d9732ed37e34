"""The JSON Lines results file of a batch job: one record per item, appended as items complete.

Every record is written with one ``write`` of its whole line (terminated by ``\\n``) and flushed, so
an interrupted job (Ctrl-C, a killed process) leaves whole lines, and at worst one unterminated
last line, which :func:`completed_keys` cuts off before a resumed job appends to the file.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

from ventctl.errors import VentctlError


class OutputError(VentctlError):
    """A results file that cannot be written or resumed."""


def check_output(path: str | os.PathLike, resume: bool) -> Path:
    """Check, before any work starts, that ``path`` can take the results.

    Raises
    ------
    OutputError
        A directory, a missing parent directory, a file that exists without ``resume`` (the job
        would overwrite it) or a resumed file that is not JSON Lines of batch records.
    """
    p = Path(path)
    if p.is_dir():
        raise OutputError(f"{p}: is a directory: --out takes a .jsonl file name")
    if not p.parent.is_dir():
        raise OutputError(f"{p}: directory {p.parent} does not exist: create it or choose another --out")
    if p.exists() and not resume:
        raise OutputError(f"{p}: exists: pass --resume to skip the items it holds, or remove it to start over")
    if not os.access(p.parent, os.W_OK) or (p.exists() and not os.access(p, os.W_OK)):
        raise OutputError(f"{p}: not writable")
    return p


def completed_keys(path: str | os.PathLike) -> set[str]:
    """Keys of the records already in ``path`` (empty when it does not exist).

    An unterminated last line (the job was killed while writing it) is cut off the file, so that
    the item is done again and the file stays whole lines.

    Raises
    ------
    OutputError
        A line that is not a JSON object with a ``key`` (not a batch results file).
    """
    p = Path(path)
    if not p.exists():
        return set()
    data = p.read_bytes()
    end = data.rfind(b"\n") + 1
    if end < len(data):
        with open(p, "r+b") as f:
            f.truncate(end)
    keys = set()
    for i, line in enumerate(data[:end].splitlines(), start=1):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
            keys.add(rec["key"])
        except (ValueError, TypeError, KeyError):
            raise OutputError(f"{p}:{i}: not a batch record (a JSON object with a 'key'): "
                              f"--resume needs the results file of an earlier run") from None
    return keys


class RecordWriter:
    """Appends records to a JSON Lines file, one whole line per ``os.write``, flushed to disk on close."""

    def __init__(self, path: str | os.PathLike):
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def write(self, record: dict) -> None:
        data = (json.dumps(record, allow_nan=False, sort_keys=True) + "\n").encode()
        view = memoryview(data)
        while view:
            n = os.write(self._fd, view)
            view = view[n:]

    def close(self) -> None:
        if self._fd >= 0:
            os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def read_records(path: str | os.PathLike) -> list[dict]:
    """Every record of a results file (whole lines only)."""
    out = []
    with open(path, "rb") as f:
        for line in f:
            if line.endswith(b"\n") and line.strip():
                out.append(json.loads(line))
    return out
