"""The canonical ventctl replay CSV (``../shared/docs/formats.md``): reader and writer.

::

    # R: 20
    # dt: 0.01
    time,pressure,flow,target,u_in,u_out,breath_id
    0.00000,4.93902,-0.01288,5.00000,0.00000,0,0

Leading ``# key: value`` lines are metadata: ``R`` cmH2O/(L/s), ``C`` mL/cmH2O, ``PEEP`` and
``PIP`` cmH2O, ``dt`` s, ``source`` text; other keys are kept in ``meta.extra``. Columns (any
order): ``time`` s, ``pressure`` cmH2O, ``flow`` L/s, ``volume`` L, ``target`` cmH2O, ``u_in`` %,
``u_out`` 0/1, ``breath_id`` integer; other columns are kept in ``Replay.extra_columns``.
"""

from __future__ import annotations

import os
import tempfile

import numpy as np

from ventctl.errors import InputFileError
from ventctl.io import _table, _validate
from ventctl.replay import FLOW_SAMPLING_KEY, FLOW_SAMPLINGS, Replay, ReplayMeta

FORMAT = "canonical"
#: ventctl's signal columns, in the order the writer puts them
SIGNALS = ("time", "pressure", "flow", "volume", "target", "u_in", "u_out", "breath_id")
#: metadata keys read as numbers into :class:`ReplayMeta`
NUMERIC_META = ("R", "C", "PEEP", "PIP", "dt")
EXPECTED = "a header like 'time,pressure,flow,target,u_in,u_out,breath_id' (pressure and one of flow, volume, u_in)"


def read(path: str | os.PathLike, text: str | None = None) -> Replay:
    """Read a canonical ventctl CSV replay.

    Parameters
    ----------
    path : path-like
        The file.
    text : str, optional
        Its content, when already read.

    Raises
    ------
    InputFileError
        For any problem, with line/column and what is valid.
    """
    p = os.fspath(path)
    text = _table.read_text(p) if text is None else text
    tab = _table.parse(p, text, ",", EXPECTED)
    meta_values, extra = _metadata(p, tab.comments)
    _validate.require_signals(p, [n for n in tab.names if n in SIGNALS], tab.header_line, tab.names)
    sig = {n: tab.column(n) for n in tab.names if n in SIGNALS}
    if "time" in sig:
        step = _validate.check_time(p, sig["time"], tab.lines)
        dt = meta_values.get("dt", step)
        if abs(dt - step) > _validate.DT_JITTER_TOL * step:
            raise InputFileError(p, f"metadata dt {dt:g} s disagrees with the median time step {step:g} s: they "
                                    f"must agree within {100 * _validate.DT_JITTER_TOL:g} %",
                                 line=meta_values["dt_line"])
    elif "dt" in meta_values:
        dt = meta_values["dt"]
        sig["time"] = np.arange(len(tab.data)) * dt
    else:
        raise InputFileError(p, "no time column and no '# dt:' metadata: one of them is needed",
                             line=tab.header_line)
    if not dt > 0:
        raise InputFileError(p, f"dt {dt:g} s is not positive", line=meta_values.get("dt_line"))
    _validate.check_signals(p, sig, tab.lines)
    if "breath_id" in sig:
        sig["breath_id"] = _validate.check_integral(p, sig["breath_id"], tab.lines, "breath_id")
    meta = ReplayMeta(dt=float(dt), R=meta_values.get("R"), C=meta_values.get("C"),
                      PEEP=meta_values.get("PEEP"), PIP=meta_values.get("PIP"),
                      source=meta_values.get("source", ""), extra=extra)
    extra_cols = {n: tab.column(n).copy() for n in tab.names if n not in SIGNALS}
    arrays = {k: np.ascontiguousarray(v) for k, v in sig.items()}
    return Replay(meta=meta, extra_columns=extra_cols, path=p, format=FORMAT, **arrays)


def _metadata(path: str, comments: list) -> tuple[dict, dict]:
    """Known metadata as numbers (plus ``dt_line``), unknown keys as strings."""
    known, extra = {}, {}
    for line, body in comments:
        key, sep, value = body.partition(":")
        if not sep:
            continue  # a plain comment
        key, value = key.strip(), value.strip()
        if key in NUMERIC_META:
            try:
                known[key] = float(value)
            except ValueError:
                raise InputFileError(path, f"metadata '{key}' is '{value}': expected a number",
                                     line=line) from None
            if not np.isfinite(known[key]):
                raise InputFileError(path, f"metadata '{key}' is '{value}': expected a finite number", line=line)
            if key == "dt":
                known["dt_line"] = line
        elif key == "source":
            known["source"] = value
        else:
            if key == FLOW_SAMPLING_KEY and value not in FLOW_SAMPLINGS:
                raise InputFileError(path, f"metadata '{key}' is '{value}': expected one of "
                                           f"{', '.join(FLOW_SAMPLINGS)}", line=line)
            extra[key] = value
    return known, extra


# ------------------------------------------------------------------------------------ writer
def _fmt_column(name: str, x: np.ndarray) -> list[str]:
    """Text of every value: integers as such, floats by ``repr`` (shortest exact round trip)."""
    x = np.asarray(x)
    if np.issubdtype(x.dtype, np.integer) or np.issubdtype(x.dtype, np.bool_):
        return [str(v) for v in x.astype(np.int64).tolist()]
    x = x.astype(float)
    if name in ("u_out", "breath_id") and np.all(x == np.round(x)):
        return [str(v) for v in x.astype(np.int64).tolist()]
    return [repr(v) for v in x.tolist()]


def _one_line(value) -> str:
    return " ".join(str(value).split())


def format_replay(replay: Replay) -> str:
    """The canonical CSV text of ``replay`` (every present column; values exact to the last bit)."""
    m = replay.meta
    head = [f"# {k}: {float(getattr(m, k))!r}" for k in ("R", "C", "PEEP", "PIP") if getattr(m, k) is not None]
    head.append(f"# dt: {float(m.dt)!r}")
    if m.source:
        head.append(f"# source: {_one_line(m.source)}")
    reserved = set(NUMERIC_META) | {"source"}
    head += [f"# {_one_line(k)}: {_one_line(v)}" for k, v in m.extra.items() if k not in reserved]
    names = [c for c in SIGNALS if getattr(replay, c) is not None]
    clash = [c for c in replay.extra_columns if c in SIGNALS or "," in c]
    if clash:
        raise ValueError(f"extra column names {clash} clash with signal names or contain ','")
    cols = [_fmt_column(c, getattr(replay, c)) for c in names]
    cols += [_fmt_column(c, v) for c, v in replay.extra_columns.items()]
    names += list(replay.extra_columns)
    n = len(replay.time)
    if any(len(c) != n for c in cols):
        raise ValueError("replay columns differ in length")
    rows = map(",".join, zip(*cols))
    return "\n".join(head + [",".join(names), *rows]) + "\n"


def write(replay: Replay, path: str | os.PathLike) -> None:
    """Write ``replay`` as a canonical ventctl CSV, atomically (a temporary file in the same
    directory, then :func:`os.replace`): readers never see a half-written file."""
    p = os.fspath(path)
    text = format_replay(replay)
    d = os.path.dirname(os.path.abspath(p))
    fd, tmp = tempfile.mkstemp(prefix=".tmp-", suffix=".csv", dir=d)
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
        os.chmod(tmp, 0o644)  # mkstemp makes it 0600
        os.replace(tmp, p)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise
