"""Checks shared by every reader: required columns, time axis, value ranges.

Each check raises :class:`~ventctl.errors.InputFileError` naming the file, the 1-based line of
the first offending row (``lines`` maps rows to file lines), the column, what is wrong and what is
valid.
"""

from __future__ import annotations

import numpy as np

from ventctl.errors import InputFileError

#: largest allowed deviation of any time step from the median step (fraction), canonical and .dat
DT_JITTER_TOL = 0.01
#: the signals of which a replay needs at least one besides pressure
INPUT_SIGNALS = ("flow", "volume", "u_in")


def require_signals(path: str, present: list[str], header_line: int, found: list[str]) -> None:
    """Pressure and at least one of flow, volume, u_in must be among ``present`` (ventctl names);
    ``found`` are the file's own column names, quoted in the message."""
    if "pressure" not in present:
        raise InputFileError(path, f"no pressure column (found: {', '.join(found)}): a replay needs "
                                   f"'pressure' (cmH2O)", line=header_line)
    if not any(s in present for s in INPUT_SIGNALS):
        raise InputFileError(path, f"no input column (found: {', '.join(found)}): a replay needs at least "
                                   f"one of 'flow' (L/s), 'volume' (L) or 'u_in' (%)", line=header_line)


def check_time(path: str, t: np.ndarray, lines: np.ndarray, column: str = "time",
               tol: float = DT_JITTER_TOL) -> float:
    """Check ``t`` (s) is strictly increasing with a uniform step; return the median step, s.

    A step deviating from the median step by more than ``tol`` (fraction) is an error.
    """
    if len(t) < 2:
        raise InputFileError(path, f"only {len(t)} data row: need at least 2 samples to know the time step",
                             line=int(lines[0]) if len(lines) else None)
    d = np.diff(t)
    bad = np.flatnonzero(d <= 0)
    if bad.size:
        i = bad[0] + 1
        raise InputFileError(path, f"time {float(t[i])!r} s is not after the previous row's {float(t[i - 1])!r} s: time must "
                                   f"be strictly increasing", line=int(lines[i]), column=column)
    step = float(np.median(d))
    dev = np.abs(d - step) / step
    bad = np.flatnonzero(dev > tol)
    if bad.size:
        i = bad[0] + 1
        raise InputFileError(path, f"time step {d[i - 1]:.6g} s deviates {100 * dev[i - 1]:.3g} % from the median "
                                   f"step {step:.6g} s: the step must be uniform within {100 * tol:g} %",
                             line=int(lines[i]), column=column)
    return step


def check_range(path: str, x: np.ndarray, lines: np.ndarray, column: str, lo: float, hi: float,
                unit: str = "") -> None:
    """Every value of ``x`` must lie in [lo, hi]."""
    bad = np.flatnonzero((x < lo) | (x > hi))
    if bad.size:
        i = bad[0]
        raise InputFileError(path, f"value {x[i]:.6g}{unit} is outside [{lo:g}, {hi:g}]{unit}: valid values lie in "
                                   f"that range", line=int(lines[i]), column=column)


def check_binary(path: str, x: np.ndarray, lines: np.ndarray, column: str) -> None:
    """Every value of ``x`` must be 0 or 1."""
    bad = np.flatnonzero((x != 0) & (x != 1))
    if bad.size:
        i = bad[0]
        raise InputFileError(path, f"value {x[i]:.6g} is not 0 or 1: valid values are 0 (closed) and 1 (open)",
                             line=int(lines[i]), column=column)


def check_integral(path: str, x: np.ndarray, lines: np.ndarray, column: str) -> np.ndarray:
    """Every value of ``x`` must be a whole number; return it as int64."""
    bad = np.flatnonzero(x != np.round(x))
    if bad.size:
        i = bad[0]
        raise InputFileError(path, f"value {x[i]:.6g} is not a whole number: expected an integer label",
                             line=int(lines[i]), column=column)
    return x.astype(np.int64)


def check_signals(path: str, signals: dict, lines: np.ndarray) -> None:
    """Range checks of the ventctl signals present in ``signals`` (name -> array)."""
    if "u_in" in signals:
        check_range(path, signals["u_in"], lines, "u_in", 0.0, 100.0, " %")
    if "u_out" in signals:
        check_binary(path, signals["u_out"], lines, "u_out")
