"""The Kaggle "ventilator pressure prediction" CSV.

``id,breath_id,R,C,time_step,u_in,u_out,pressure`` plus an optional ``flow`` column (L/s):
80 rows per breath, ``time_step`` (s) restarting in every breath, ``R`` cmH2O/(L/s) and ``C``
mL/cmH2O on every row, ``u_in`` % 0-100, ``u_out`` 0/1, ``pressure`` cmH2O.

The reader joins the breaths on one continuous, uniform time axis whose step is the median of the
within-breath ``time_step`` differences (the recorded ``time_step`` is kept as an extra column).
"""

from __future__ import annotations

import os

import numpy as np

from ventctl.errors import InputFileError
from ventctl.io import _table, _validate
from ventctl.replay import Replay, ReplayMeta

FORMAT = "kaggle"
#: rows in every Kaggle breath
BREATH_LEN = 80
#: largest allowed deviation of a within-breath time step from the median step (fraction).
#: The Kaggle rig logged at about 30 Hz with loop-timing jitter of a few % per step, so the 1 %
#: rule of the canonical format would reject real files. What must hold is that the uniform time
#: axis we build puts every sample in its own slot: a step within 50 % of the median is closer
#: to one nominal step than to zero or two, i.e. no sample was dropped or duplicated. Beyond that
#: the breath has a gap, and replaying it on a uniform axis would be wrong.
JITTER_TOL = 0.5
#: the columns a Kaggle file must have to be read as one (the rest are checked as signals)
KEY_COLUMNS = ("breath_id", "time_step")
EXPECTED = "the header 'id,breath_id,R,C,time_step,u_in,u_out,pressure' (optionally ',flow')"
_SIGNALS = ("pressure", "flow", "u_in", "u_out")


def read(path: str | os.PathLike, text: str | None = None, jitter_tol: float = JITTER_TOL) -> Replay:
    """Read a Kaggle ventilator CSV as one replay of all its breaths.

    When the file holds one (R, C) setting it becomes ``meta.R`` / ``meta.C``; with several, the
    per-row ``R`` and ``C`` are kept as extra columns and ``meta.extra["settings"]`` lists them
    (:func:`split_settings` makes one replay per setting).

    Raises
    ------
    InputFileError
        Missing columns, a breath that is not 80 contiguous rows, time_step not increasing within a
        breath or a step more than ``jitter_tol`` off the median, R or C changing within a breath,
        u_in outside [0, 100], u_out not 0/1, and every table error of :func:`ventctl.io._table.parse`.
    """
    p = os.fspath(path)
    text = _table.read_text(p) if text is None else text
    tab = _table.parse(p, text, ",", EXPECTED)
    for key in KEY_COLUMNS:
        if not tab.has(key):
            raise InputFileError(p, f"no '{key}' column (found: {', '.join(tab.names)}): expected {EXPECTED}",
                                 line=tab.header_line)
    _validate.require_signals(p, [n for n in tab.names if n in _SIGNALS], tab.header_line, tab.names)
    lines = tab.lines
    bid = _validate.check_integral(p, tab.column("breath_id"), lines, "breath_id")
    starts = _check_breaths(p, bid, lines)
    within = np.ones(max(len(bid) - 1, 0), dtype=bool)
    within[starts[1:] - 1] = False  # the step from one breath's last row to the next's first
    step = _check_time_step(p, tab.column("time_step"), bid, lines, within, jitter_tol)
    sig = {n: tab.column(n).copy() for n in _SIGNALS if tab.has(n)}
    _validate.check_signals(p, sig, lines)
    settings, per_row = _settings(p, tab, bid, lines, within)
    extra_cols = {n: tab.column(n).copy() for n in tab.names if n not in _SIGNALS + ("breath_id", "R", "C")}
    extra = {}
    R = C = None
    if len(settings) == 1:
        R, C = settings[0]
    elif settings:
        extra_cols.update(per_row)
        extra["settings"] = " ".join(f"R{r:g}C{c:g}" for r, c in settings)
    meta = ReplayMeta(dt=step, R=R, C=C, source=f"Kaggle ventilator-pressure {os.path.basename(p)}", extra=extra)
    time = np.arange(len(bid)) * step
    return Replay(time=time, meta=meta, breath_id=bid, extra_columns=extra_cols, path=p, format=FORMAT, **sig)


def _check_breaths(path: str, bid: np.ndarray, lines: np.ndarray) -> np.ndarray:
    """Start index of every breath; each breath must be 80 contiguous rows."""
    starts = np.concatenate([[0], np.flatnonzero(np.diff(bid) != 0) + 1]).astype(int)
    ids = bid[starts]
    _, first = np.unique(ids, return_index=True)
    if len(first) != len(ids):
        seen = np.zeros(len(ids), dtype=bool)
        seen[first] = True
        k = int(np.flatnonzero(~seen)[0])
        raise InputFileError(path, f"breath_id {ids[k]} appears again after other breaths: each breath's rows "
                                   f"must be contiguous", line=int(lines[starts[k]]), column="breath_id")
    lengths = np.diff(np.append(starts, len(bid)))
    bad = np.flatnonzero(lengths != BREATH_LEN)
    if bad.size:
        k = int(bad[0])
        a, b = int(lines[starts[k]]), int(lines[starts[k] + lengths[k] - 1])
        raise InputFileError(path, f"breath_id {ids[k]} has {lengths[k]} rows (lines {a}-{b}): every Kaggle "
                                   f"breath has {BREATH_LEN} rows", line=a, column="breath_id")
    return starts


def _check_time_step(path, ts, bid, lines, within, tol) -> float:
    """Median within-breath step, s; steps must increase and stay within ``tol`` of it."""
    d = np.diff(ts)
    bad = np.flatnonzero((d <= 0) & within)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputFileError(path, f"time_step {float(ts[i])!r} s is not after the previous row's {float(ts[i - 1])!r} s in "
                                   f"breath_id {bid[i]}: time_step must increase within a breath",
                             line=int(lines[i]), column="time_step")
    step = float(np.median(d[within]))
    dev = np.abs(d - step) / step
    bad = np.flatnonzero((dev > tol) & within)
    if bad.size:
        i = int(bad[0]) + 1
        raise InputFileError(path, f"time step {d[i - 1]:.6g} s in breath_id {bid[i]} deviates "
                                   f"{100 * dev[i - 1]:.3g} % from the median step {step:.6g} s: steps must be "
                                   f"within {100 * tol:g} % (a larger gap means a dropped sample)",
                             line=int(lines[i]), column="time_step")
    return step


def _settings(path, tab, bid, lines, within) -> tuple[list, dict]:
    """The distinct (R, C) settings in order of appearance, and the per-row R, C columns."""
    if not (tab.has("R") and tab.has("C")):
        return [], {}
    per_row = {"R": tab.column("R").copy(), "C": tab.column("C").copy()}
    for name, x in per_row.items():
        changed = np.flatnonzero((np.diff(x) != 0) & within)
        if changed.size:
            i = int(changed[0]) + 1
            raise InputFileError(path, f"{name} changes from {x[i - 1]:g} to {x[i]:g} inside breath_id {bid[i]}: "
                                       f"R and C are constant within a breath", line=int(lines[i]), column=name)
        bad = np.flatnonzero(x <= 0)
        if bad.size:
            i = int(bad[0])
            raise InputFileError(path, f"{name} is {x[i]:g}: lung settings must be positive",
                                 line=int(lines[i]), column=name)
    pairs = np.stack([per_row["R"], per_row["C"]], axis=1)
    _, first = np.unique(pairs, axis=0, return_index=True)
    settings = [(float(pairs[i, 0]), float(pairs[i, 1])) for i in sorted(first)]
    return settings, per_row


def split_settings(replay: Replay) -> list[Replay]:
    """One replay per (R, C) setting of a multi-setting Kaggle replay (order of first appearance);
    a single-setting replay is returned alone. Each part gets its own continuous time axis."""
    if "R" not in replay.extra_columns or "C" not in replay.extra_columns:
        return [replay]
    R, C = replay.extra_columns["R"], replay.extra_columns["C"]
    pairs = np.stack([R, C], axis=1)
    _, first = np.unique(pairs, axis=0, return_index=True)
    out = []
    for i in sorted(first):
        r, c = float(R[i]), float(C[i])
        mask = (R == r) & (C == c)
        n = int(mask.sum())
        sig = {k: getattr(replay, k)[mask] for k in _SIGNALS + ("breath_id",) if getattr(replay, k) is not None}
        extra_cols = {k: v[mask] for k, v in replay.extra_columns.items() if k not in ("R", "C")}
        extra = {k: v for k, v in replay.meta.extra.items() if k != "settings"}
        meta = ReplayMeta(dt=replay.dt, R=r, C=c, source=f"{replay.meta.source} R={r:g} C={c:g}", extra=extra)
        out.append(Replay(time=np.arange(n) * replay.dt, meta=meta, extra_columns=extra_cols, path=replay.path,
                          format=replay.format, **sig))
    return out
