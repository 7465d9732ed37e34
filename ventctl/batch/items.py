"""Items of a batch diagnosis and the work done on them in a Dask worker.

An item is one recording (a canonical CSV, a RespiraWorks ``.dat``) or, in a Kaggle-format file,
a group of breaths of one (R, C) setting (:func:`kaggle_items`). A :class:`Task` is what one Dask
task runs: one or more items, each giving one record. :func:`run_task` never raises for a bad item:
a file that cannot be read or fitted becomes an error record carrying the message.

A Kaggle file is never read whole by a worker: the client scans it once, line by line, for the byte
range of every breath (:func:`kaggle_index`), and each task reads only its breaths' bytes.
"""

from __future__ import annotations

import glob
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ventctl import limits
from ventctl.errors import InputFileError, VentctlError
from ventctl.io import REPLAY_SUFFIXES, kaggle, read_replay
from ventctl.jsonsafe import jsonable

#: what each item of a batch diagnosis is given: the full missing-effect diagnosis, or only the fit
ANALYSES = ("diagnose", "fit")
#: Kaggle breaths of one (R, C) setting per item (0: the whole setting is one item)
KAGGLE_BREATHS_PER_ITEM = 100
#: bytes of a file's start read to tell a Kaggle file from the others
SNIFF_BYTES = 65536


@dataclass(frozen=True)
class Task:
    """One Dask task: for each of its items, ``fn(*args, item)`` (or ``fn(*args)`` for a one-item
    task without ``items``) gives that item's result dict.

    Attributes
    ----------
    keys : tuple of str
        The items' keys (unique in a job; what ``--resume`` skips).
    fn : callable
        A module-level function (pickled by reference).
    args : tuple
        Arguments common to the items (small: paths, byte ranges, a spec as a dict).
    items : tuple
        One argument per key (empty: a one-item task, ``fn(*args)``).
    sources : tuple of dict
        What each item is (file, format, breaths, sweep point), copied into its record.
    """

    keys: tuple
    fn: object
    args: tuple
    items: tuple = ()
    sources: tuple = ()

    def narrow(self, keep) -> "Task":
        """The same task for the items at positions ``keep`` only."""
        return Task(tuple(self.keys[i] for i in keep), self.fn, self.args, tuple(self.items[i] for i in keep),
                    tuple(self.sources[i] for i in keep))


def _one(fn, args) -> tuple:
    t0 = time.perf_counter()
    try:
        return "ok", jsonable(fn(*args)), "", time.perf_counter() - t0
    except VentctlError as e:
        return "error", None, str(e), time.perf_counter() - t0
    except Exception as e:  # an unexpected failure of one item must not end the job
        return "error", None, f"{type(e).__name__}: {e}", time.perf_counter() - t0


def run_task(task: Task, kind: str) -> list[dict]:
    """Run ``task`` (in a worker): one record per key, in order. Never raises for a bad item: its
    record has ``status: "error"`` and the message."""
    calls = [task.args + (item,) for item in task.items] if task.items else [task.args]
    out = []
    for i, (key, args) in enumerate(zip(task.keys, calls)):
        status, result, error, seconds = _one(task.fn, args)
        out.append({"key": key, "kind": kind, "status": status, "source": task.sources[i] if task.sources else {},
                    "result": result, "error": error, "seconds": seconds})
    return out


# ------------------------------------------------------------------------- the per-item analysis
def diagnose_replay(replay, model: str):
    """The one call of :func:`ventctl.identify.diagnose.diagnose` in the batch package (adapt here
    when its signature changes). ``model`` is a chain string; returns the Diagnosis."""
    from ventctl.identify.diagnose import diagnose
    from ventctl.physics.lung import LungModel

    return diagnose(LungModel.from_chain(model), replay)


def analyse(replay, analysis: str, model: str) -> dict:
    """The JSON result of one item: ``diagnose`` (``Diagnosis.to_dict()`` plus its one-line summary)
    or ``fit`` (``FitResult.to_dict()``). Adds the labels and size of the recording."""
    from ventctl.identify.fit import fit
    from ventctl.physics.lung import LungModel

    if analysis == "diagnose":
        d = diagnose_replay(replay, model)
        out = dict(d.to_dict(), summary=d.summary())
    else:
        out = fit(LungModel.from_chain(model), replay).to_dict()
    out["recording"] = {"R_label": replay.meta.R, "C_label": replay.meta.C, "samples": int(len(replay.time)),
                        "breaths": int(len(replay.breaths())), "dt": float(replay.dt), "format": replay.format}
    return out


def analyse_file(path: str, analysis: str, model: str) -> dict:
    """The result of a whole recording file (any format ventctl reads)."""
    return analyse(read_replay(path), analysis, model)


# ------------------------------------------------------------------------- finding the files
def expand_paths(paths) -> list[Path]:
    """Files named by ``paths``: files, directories (every ``.csv`` / ``.dat`` below, hidden ones
    skipped) and glob patterns (``**`` recursive). Sorted within each argument, duplicates dropped.

    Raises
    ------
    InputFileError
        A path that does not exist, a pattern that matches nothing, a directory without replay files.
    """
    out, seen = [], set()
    for arg in paths:
        arg = os.fspath(arg)
        if any(ch in arg for ch in "*?["):
            found = sorted(Path(m) for m in glob.glob(arg, recursive=True) if Path(m).is_file())
            if not found:
                raise InputFileError(arg, "the pattern matches no file")
        elif Path(arg).is_dir():
            root = Path(arg)
            found = sorted(f for f in root.rglob("*") if f.is_file() and f.suffix.lower() in REPLAY_SUFFIXES
                           and not any(part.startswith(".") for part in f.relative_to(root).parts))
            if not found:
                raise InputFileError(arg, f"directory has no replay files (expected {', '.join(REPLAY_SUFFIXES)})")
        elif Path(arg).exists():
            found = [Path(arg)]
        else:
            raise InputFileError(arg, "no such file or directory: expected replay files, folders or glob patterns")
        for f in found:
            r = f.resolve()
            if r not in seen:
                seen.add(r)
                out.append(f)
    return out


def is_kaggle(path: str | os.PathLike) -> bool:
    """True when the file's header (the first non-empty, non-``#`` line) is a Kaggle header, read
    from its first bytes only; False for anything else (including unreadable files: the reader
    names their problem)."""
    try:
        with open(path, "rb") as f:
            head = f.read(SNIFF_BYTES).decode("utf-8-sig", errors="replace")
    except OSError:
        return False
    for line in head.splitlines():
        s = line.strip()
        if s and not s.startswith("#"):
            names = [n.strip() for n in s.split(",")]
            return "," in s and all(k in names for k in kaggle.KEY_COLUMNS)
    return False


# ------------------------------------------------------------------------- Kaggle files in parts
@dataclass(frozen=True)
class KaggleIndex:
    """Where every breath of a Kaggle file is.

    Attributes
    ----------
    header : str
        The header line (without the newline).
    header_line : int
        Its 1-based line number.
    breath_id, offset, nbytes, line, R, C : ndarray
        Per breath: id, byte offset and length of its rows, 1-based line of its first row, R and C of
        its first row (cmH2O/(L/s), mL/cmH2O).
    """

    header: str
    header_line: int
    breath_id: np.ndarray
    offset: np.ndarray
    nbytes: np.ndarray
    line: np.ndarray
    R: np.ndarray
    C: np.ndarray


def kaggle_index(path: str | os.PathLike) -> KaggleIndex | None:
    """Scan a Kaggle file line by line (bounded memory) for the byte range of every breath.

    Returns None when the file's structure does not allow reading it in parts (no R/C columns, a
    breath that is not 80 contiguous rows, a cell that is not a number where the scan looks): the
    file is then one item, and the reader names the problem.
    """
    header, hline, starts = None, 0, []
    ib = iR = iC = -1
    cur, rows, offset = None, 0, 0
    with open(path, "rb") as f:
        for lineno, raw in enumerate(f, start=1):
            n = len(raw)
            s = raw.strip()
            if header is None:
                if s and not s.startswith(b"#"):
                    try:
                        header = s.decode("utf-8-sig")
                    except UnicodeDecodeError:
                        return None
                    names = [x.strip() for x in header.split(",")]
                    if not all(k in names for k in ("breath_id", "R", "C")):
                        return None
                    ib, iR, iC = names.index("breath_id"), names.index("R"), names.index("C")
                    hline, need = lineno, max(ib, iR, iC)
                offset += n
                continue
            if s:
                cells = s.split(b",", need + 1)
                if len(cells) <= need:
                    return None
                bid = cells[ib]
                if bid != cur:
                    if cur is not None and rows != kaggle.BREATH_LEN:
                        return None
                    try:
                        starts.append((int(bid), offset, lineno, float(cells[iR]), float(cells[iC])))
                    except ValueError:
                        return None
                    cur, rows = bid, 0
                rows += 1
            offset += n
    if header is None or not starts or rows != kaggle.BREATH_LEN:
        return None
    a = np.array(starts, dtype=float)
    ids = a[:, 0].astype(np.int64)
    if len(np.unique(ids)) != len(ids):  # a breath_id appears again after other breaths
        return None
    off = a[:, 1].astype(np.int64)
    return KaggleIndex(header=header, header_line=hline, breath_id=ids, offset=off,
                       nbytes=np.diff(np.append(off, offset)), line=a[:, 2].astype(np.int64), R=a[:, 3], C=a[:, 4])


def kaggle_items(path: str, index: KaggleIndex, breaths_per_item: int = KAGGLE_BREATHS_PER_ITEM):
    """Items of a Kaggle file: its breaths grouped by (R, C) setting (order of first appearance), in
    parts of at most ``breaths_per_item`` breaths in file order, of equal sizes within one (a fit needs
    two breaths: no part of one breath is left over).

    Returns a list of ``(key, breath positions in the index, source dict)``.
    """
    pairs = np.stack([index.R, index.C], axis=1)
    _, first = np.unique(pairs, axis=0, return_index=True)
    out = []
    for i in sorted(first):
        R, C = float(index.R[i]), float(index.C[i])
        pos = np.flatnonzero((index.R == R) & (index.C == C))
        n_parts = -(-len(pos) // breaths_per_item)
        for k, part in enumerate(np.array_split(pos, n_parts)):  # sizes differ by one at most
            ids = index.breath_id[part]
            key = f"{path}::R{R:g}_C{C:g}::{k:05d}"
            out.append((key, part, {"file": path, "format": kaggle.FORMAT, "R": R, "C": C,
                                    "breath_ids": [int(b) for b in ids]}))
    return out


def _runs(offset: np.ndarray, nbytes: np.ndarray):
    """Merge adjacent byte ranges into (start, length) runs (fewer seeks)."""
    runs = []
    for o, n in zip(offset.tolist(), nbytes.tolist()):
        if runs and runs[-1][0] + runs[-1][1] == o:
            runs[-1][1] += n
        else:
            runs.append([o, n])
    return runs


def _refile(e: InputFileError, path: str, file_lines: np.ndarray, header_line: int) -> InputFileError:
    """An error of the reader on a part's text, with the line numbers of the file."""
    where = e.path + (f":{e.line}" if e.line is not None else "") + (f": column '{e.column}'" if e.column else "")
    message = str(e)[len(where) + 2:]
    line = e.line
    if line is not None:
        line = header_line if line == 1 else int(file_lines[line - 2])
    return InputFileError(path, message, line=line, column=e.column)


def read_kaggle_part(path: str, header: str, header_line: int, offset, nbytes, first_line):
    """The replay of some breaths of a Kaggle file, read from their byte ranges only.

    Raises
    ------
    InputFileError
        What the Kaggle reader finds, with the file's line numbers.
    """
    offset, nbytes, first_line = (np.asarray(x, dtype=np.int64) for x in (offset, nbytes, first_line))
    chunks = [header.encode(), b"\n"]
    with open(path, "rb") as f:
        for o, n in _runs(offset, nbytes):
            f.seek(o)
            chunks.append(f.read(n))
    try:
        text = b"".join(chunks).decode("utf-8")
    except UnicodeDecodeError as e:
        raise InputFileError(path, f"not UTF-8 text (near byte {int(offset[0]) + e.start}): expected a CSV text file") from None
    del chunks
    file_lines = (first_line[:, None] + np.arange(kaggle.BREATH_LEN)[None, :]).ravel()
    try:
        return kaggle.read(path, text)
    except InputFileError as e:
        raise _refile(e, path, file_lines, header_line) from None


def analyse_kaggle_part(path, header, header_line, offset, nbytes, first_line, analysis, model) -> dict:
    """The result of a group of breaths of one (R, C) setting of a Kaggle file."""
    replay = read_kaggle_part(path, header, header_line, offset, nbytes, first_line)
    return analyse(replay, analysis, model)


def diagnosis_tasks(paths, *, analysis: str = "diagnose", model: str = "single_compartment",
                    kaggle_breaths: int = KAGGLE_BREATHS_PER_ITEM) -> list[Task]:
    """The tasks of ``ventctl batch diagnose``: one per recording file, one per part of a Kaggle file.

    Raises
    ------
    VentctlError
        Paths that name no file, an unknown analysis or model chain, ``kaggle_breaths`` outside
        :data:`ventctl.limits.KAGGLE_ITEM_BREATHS` (all caught here, before any work starts).
    """
    from ventctl.physics.lung import LungModel

    if analysis not in ANALYSES:
        raise VentctlError(f"analysis {analysis!r} is not one of {', '.join(ANALYSES)}")
    limits.KAGGLE_ITEM_BREATHS.check(kaggle_breaths, "--kaggle-breaths")
    model = LungModel.from_chain(model).name
    tasks = []
    for f in expand_paths(paths):
        p = str(f)
        index = kaggle_index(p) if is_kaggle(p) else None
        if index is None:
            tasks.append(Task((p,), analyse_file, (p, analysis, model), sources=({"file": p},)))
            continue
        for key, part, src in kaggle_items(p, index, kaggle_breaths):
            args = (p, index.header, index.header_line, index.offset[part], index.nbytes[part], index.line[part],
                    analysis, model)
            tasks.append(Task((key,), analyse_kaggle_part, args, sources=(src,)))
    return tasks
