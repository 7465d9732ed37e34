"""RespiraWorks ``.dat`` recordings (``../shared/data/README.md``).

Three ``#`` lines, a whitespace-separated header (``time(sec)`` ...), whitespace-separated numbers,
one CoVent pressure-control test per file (ISO 80601-2-12 Table 201.105), sampled every 10 ms.
Conversions to ventctl units: volume mL -> L, net_flow mL/s -> L/s, and in the files that carry
actuator commands pressure kPa -> cmH2O and ``cmd_inh_valve`` 0-1 -> ``u_in`` %.
"""

from __future__ import annotations

import os
import re

import numpy as np

from ventctl.errors import InputFileError
from ventctl.io import _table, _validate
from ventctl.replay import Replay, ReplayMeta
from ventctl.units import CMH2O_PER_KPA, ML_PER_L, PERCENT_PER_FRACTION

FORMAT = "respiraworks"

#: the known column sets, by the upstream folders that use them
COLUMN_SETS = {
    "setpoint+pressure+volume+net_flow (2020-07-31-UFlow-Performance, 2020-06-21-RunForRecord2-AIR)":
        ("time(sec)", "pc_setpoint", "pressure", "volume", "net_flow"),
    "setpoint+pressure+volume (2020-06-17-covent-tests-QuickLung)":
        ("time(sec)", "pc_setpoint", "pressure", "volume"),
    "setpoint+pressure(kPa)+actuator commands (2020-07-01-Control-Tests-AIR)":
        ("time(sec)", "pc_setpoint", "pressure", "dp_inhale", "dp_exhale", "cmd_inh_valve", "cmd_exh_valve",
         "cmd_psol"),
}

#: CoVent tests (ISO 80601-2-12 Table 201.105) as run on the QuickLung: labelled C mL/cmH2O,
#: R cmH2O/(L/s) (test 8 asks for R10; the QuickLung has none, R20 was used), RR 1/min, Ti s,
#: PIP and PEEP cmH2O
COVENT_TESTS = {
    1: dict(C=50, R=5, RR=20, Ti=1, PIP=15, PEEP=5),
    2: dict(C=50, R=20, RR=12, Ti=1, PIP=25, PEEP=10),
    3: dict(C=20, R=5, RR=20, Ti=1, PIP=30, PEEP=5),
    4: dict(C=20, R=20, RR=20, Ti=1, PIP=35, PEEP=10),
    5: dict(C=20, R=20, RR=20, Ti=1, PIP=20, PEEP=5),
    6: dict(C=20, R=50, RR=12, Ti=1, PIP=35, PEEP=10),
    7: dict(C=10, R=50, RR=20, Ti=1, PIP=35, PEEP=5),
    8: dict(C=10, R=20, RR=20, Ti=1, PIP=35, PEEP=10),
}
_TEST_RE = re.compile(r"covent_pc_(\d+)\.dat$", re.IGNORECASE)
#: ``meta.extra`` key saying where ``Replay.flow`` came from
FLOW_SOURCE_KEY = "flow_source"
FLOW_DERIVED = "derived: np.gradient(volume, dt)"
FLOW_MEASURED = "measured: net_flow"


def covent_test(path: str | os.PathLike) -> int | None:
    """The CoVent test number in a file name ``...covent_pc_<n>.dat``, or None."""
    m = _TEST_RE.search(os.path.basename(os.fspath(path)))
    return int(m.group(1)) if m else None


def column_set(names: list[str]) -> str | None:
    """Name of the known column set ``names`` is (any order), or None."""
    for key, cols in COLUMN_SETS.items():
        if sorted(cols) == sorted(names):
            return key
    return None


def read(path: str | os.PathLike, text: str | None = None) -> Replay:
    """Read a RespiraWorks ``.dat`` as a replay in ventctl units.

    ``pc_setpoint`` becomes ``target`` (cmH2O); ``volume`` (L) and ``flow`` (L/s) come from the mL
    columns; without ``net_flow`` the flow is ``np.gradient(volume, dt)`` and
    ``meta.extra["flow_source"]`` says so. In the actuator-command set pressure is converted from kPa,
    ``cmd_inh_valve`` becomes ``u_in`` (%), and the other columns are kept as extra columns in their
    file units. The CoVent test number in the file name gives the labelled R, C, PEEP, PIP (RR and Ti
    go to ``meta.extra``).

    Raises
    ------
    InputFileError
        An unknown column set (naming the columns found and the known sets), and every check of
        the other formats (time, finite numbers, u_in range, ...).
    """
    p = os.fspath(path)
    text = _table.read_text(p) if text is None else text
    _, hline, header = _table.head(text)
    names = _table.split_names(header, None) if hline else []
    key = column_set(names)
    if key is None:
        known = "; ".join(f"[{' '.join(c)}]" for c in COLUMN_SETS.values())
        raise InputFileError(p, f"unknown .dat column set [{' '.join(names)}]: known sets are {known}",
                             line=hline or None)
    tab = _table.parse(p, text, None, "a RespiraWorks header, e.g. 'time(sec) pc_setpoint pressure volume'")
    col = tab.column
    _validate.check_time(p, col("time(sec)"), tab.lines, column="time(sec)")
    t = col("time(sec)")
    dt = float((t[-1] - t[0]) / (len(t) - 1))  # uniform (checked): the span is the least noisy estimate
    extra = {"column_set": key}
    sig = {"time": col("time(sec)").copy(), "target": col("pc_setpoint").copy()}
    if tab.has("cmd_inh_valve"):
        sig["pressure"] = col("pressure") * CMH2O_PER_KPA
        extra["pressure_unit_in_file"] = "kPa"
        _validate.check_range(p, col("cmd_inh_valve"), tab.lines, "cmd_inh_valve", 0.0, 1.0)
        sig["u_in"] = col("cmd_inh_valve") * PERCENT_PER_FRACTION
        used = {"time(sec)", "pc_setpoint", "pressure", "cmd_inh_valve"}
    else:
        sig["pressure"] = col("pressure").copy()
        sig["volume"] = col("volume") / ML_PER_L
        if tab.has("net_flow"):
            sig["flow"] = col("net_flow") / ML_PER_L
            extra[FLOW_SOURCE_KEY] = FLOW_MEASURED
        else:
            sig["flow"] = np.gradient(sig["volume"], dt)
            extra[FLOW_SOURCE_KEY] = FLOW_DERIVED
        used = {"time(sec)", "pc_setpoint", "pressure", "volume", "net_flow"}
    extra_cols = {n: col(n).copy() for n in tab.names if n not in used}
    labels = {}
    n = covent_test(p)
    if n in COVENT_TESTS:
        t = COVENT_TESTS[n]
        labels = dict(R=float(t["R"]), C=float(t["C"]), PEEP=float(t["PEEP"]), PIP=float(t["PIP"]))
        extra.update(covent_test=str(n), RR=str(t["RR"]), Ti=str(t["Ti"]))
    folder = os.path.basename(os.path.dirname(os.path.abspath(p)))
    meta = ReplayMeta(dt=dt, source=f"RespiraWorks {folder}/{os.path.basename(p)}", extra=extra, **labels)
    return Replay(meta=meta, extra_columns=extra_cols, path=p, format=FORMAT, **sig)
