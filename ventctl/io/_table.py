"""Reading a text table (leading ``#`` lines, one header line, rows of numbers) fast, and
naming the exact line and column when it is not valid.

Used by every reader in :mod:`ventctl.io`; the format-specific meaning of the columns is left
to them.
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass

import numpy as np

from ventctl.errors import InputFileError


@dataclass(frozen=True)
class Table:
    """A parsed numeric table.

    Attributes
    ----------
    path : str
        The file.
    comments : list of (int, str)
        Leading ``#`` lines before the header: 1-based line number and the text after ``#``.
    names : list of str
        Column names from the header line.
    header_line : int
        1-based line number of the header.
    data : ndarray, shape (rows, columns)
        The numbers (all finite).
    lines : ndarray of int
        1-based file line number of every data row.
    """

    path: str
    comments: list
    names: list
    header_line: int
    data: np.ndarray
    lines: np.ndarray

    def column(self, name: str) -> np.ndarray:
        """The column called ``name`` (a view into :attr:`data`)."""
        return self.data[:, self.names.index(name)]

    def has(self, name: str) -> bool:
        return name in self.names


def read_text(path: str | os.PathLike) -> str:
    """The file's text (UTF-8, a BOM is dropped).

    Raises
    ------
    InputFileError
        When the file does not exist, is a directory, is not UTF-8 text or is empty.
    """
    p = os.fspath(path)
    if not os.path.exists(p):
        raise InputFileError(p, "no such file: expected a replay file (canonical CSV, Kaggle CSV or RespiraWorks .dat)")
    if os.path.isdir(p):
        raise InputFileError(p, "is a directory: expected one replay file")
    try:
        with open(p, "rb") as f:
            raw = f.read()
    except OSError as e:
        raise InputFileError(p, f"cannot be read ({e.strerror})") from None
    try:
        text = raw.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputFileError(p, f"not UTF-8 text (byte {e.start}): expected a CSV or .dat text file") from None
    if not text.strip():
        raise InputFileError(p, "file is empty: expected a header line and rows of numbers")
    return text


def head(text: str) -> tuple[list[tuple[int, str]], int, str]:
    """Leading ``#`` comments, the header's 1-based line number and the header line itself.

    The header is the first non-empty line that does not start with ``#``; ``(comments, 0, "")``
    when there is none.
    """
    comments = []
    for i, line in enumerate(text.splitlines(), start=1):
        s = line.strip()
        if not s:
            continue
        if s.startswith("#"):
            comments.append((i, s[1:].strip()))
            continue
        return comments, i, s
    return comments, 0, ""


def split_names(header: str, sep: str | None) -> list[str]:
    """Column names of a header line (``sep`` None: whitespace)."""
    return [n.strip() for n in header.split(sep)]


def parse(path: str | os.PathLike, text: str, sep: str | None, expected: str) -> Table:
    """Parse ``text`` as leading ``#`` lines, a header and numeric rows separated by ``sep``
    (``","`` or None for whitespace).

    ``expected`` describes the valid header for error messages.

    Raises
    ------
    InputFileError
        With the line (and column) of the first problem: no header, duplicate or empty column
        names, header only, ragged rows, non-numeric cells, NaN or infinite values.
    """
    p = os.fspath(path)
    comments, hline, header = head(text)
    if not hline:
        raise InputFileError(p, f"no header line, only comments: expected {expected}")
    names = split_names(header, sep)
    if any(not n for n in names):
        raise InputFileError(p, f"empty column name in header '{header}': expected {expected}", line=hline)
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise InputFileError(p, f"duplicate column name(s) {', '.join(dup)} in header: each column must be named once",
                             line=hline)
    all_lines = text.splitlines()
    rows, linenos = [], []
    for i in range(hline, len(all_lines)):
        if all_lines[i].strip():
            rows.append(all_lines[i])
            linenos.append(i + 1)
    if not rows:
        raise InputFileError(p, f"header only: no data rows after the header on line {hline}")
    lines = np.asarray(linenos, dtype=np.int64)
    try:
        data = _loadtxt(rows, sep)
    except ValueError:
        _raise_first_bad_row(p, rows, lines, names, sep, hline)
        raise  # pragma: no cover - _raise_first_bad_row always raises
    if data.shape[1] != len(names):
        _raise_first_bad_row(p, rows, lines, names, sep, hline)
    bad = ~np.isfinite(data)
    if bad.any():
        r, c = np.argwhere(bad)[0]
        raise InputFileError(p, f"value {float(data[r, c])!r} is not a finite number: NaN and inf are not valid",
                             line=int(lines[r]), column=names[c])
    return Table(p, comments, names, hline, data, lines)


def _loadtxt(rows, sep) -> np.ndarray:
    with warnings.catch_warnings():  # "input contained no data" for an empty cell: we report it
        warnings.simplefilter("ignore", UserWarning)
        return np.loadtxt(rows, delimiter=sep, comments=None, dtype=float, ndmin=2)


def _parses(rows, sep, n) -> bool:
    try:
        a = _loadtxt(rows, sep)
    except ValueError:
        return False
    return a.shape[1] == n


def _raise_first_bad_row(path, rows, lines, names, sep, hline):
    """Find the first ragged row or non-numeric cell and raise on it.

    Only runs after the fast parse failed: bisects (each step a fast parse of the half still in
    doubt), so finding the row costs about two whole-file parses, not a Python-level parse per row.
    """
    n = len(names)
    lo, hi = 0, len(rows)  # rows[:lo] parse, rows[lo:hi] hold the first row that does not
    while hi - lo > 1:
        mid = (lo + hi) // 2
        if _parses(rows[lo:mid], sep, n):
            lo = mid
        else:
            hi = mid
    row, line = rows[hi - 1], int(lines[hi - 1])
    cells = row.split(sep)
    if len(cells) != n:
        raise InputFileError(path, f"row has {len(cells)} fields, the header (line {hline}) has {n}: "
                                   f"every row needs one value per column", line=line)
    for name, cell in zip(names, cells):
        if not _parses([cell], None, 1) or not cell.strip():
            shown = cell.strip()
            what = "empty cell" if not shown else f"non-numeric cell '{shown[:40]}'"
            raise InputFileError(path, f"{what}: expected a number", line=line, column=name)
    raise InputFileError(path, "row cannot be read as numbers", line=line)
