"""A plain-data summary of a replay (what ``ventctl info`` shows)."""

from __future__ import annotations

import math

import numpy as np

from ventctl.io.respiraworks import FLOW_SOURCE_KEY, FLOW_VENTURI
from ventctl.replay import Replay

#: the ``meta.extra`` keys reported as labels besides R, C, PEEP, PIP
LABEL_KEYS = ("covent_test", "RR", "Ti", "settings")


def _num(x) -> float | None:
    x = float(x)
    return x if math.isfinite(x) else None


def flow_derived(replay: Replay) -> bool:
    """True when ``replay.flow`` was computed from volume rather than measured."""
    return str(replay.meta.extra.get(FLOW_SOURCE_KEY, "")).startswith("derived")


def flow_volume_correlation(replay: Replay) -> float | None:
    """Pearson correlation of the measured flow (L/s) with d(volume)/dt (L/s), or None when the replay
    lacks a measured flow or a volume (a flow derived from volume would agree by construction)."""
    if replay.flow is None or replay.volume is None or flow_derived(replay) or len(replay) < 3:
        return None
    dvdt = np.gradient(replay.volume, replay.dt)
    if np.std(dvdt) == 0 or np.std(replay.flow) == 0:
        return None
    return _num(np.corrcoef(replay.flow, dvdt)[0, 1])


def describe(replay: Replay) -> dict:
    """Summary of ``replay`` as JSON-ready plain data.

    Keys: ``format``, ``path``, ``source``, ``samples``, ``duration_s``, ``dt_s``, ``breaths``,
    ``complete_breaths``, ``columns`` (signals then extra columns), ``mode`` (``"flow"`` or
    ``"command"``), ``flow_source`` (``"measured"``, ``"derived from volume"``,
    ``"derived from venturi dp"`` or None), ``labels``
    (R cmH2O/(L/s), C mL/cmH2O, PEEP and PIP cmH2O, CoVent test, RR 1/min, Ti s, Kaggle settings;
    None when unlabelled), ``ranges`` (column -> [min, max] in ventctl units; extra columns in file
    units), ``corr_flow_dvolume_dt`` (see :func:`flow_volume_correlation`), ``between_samples`` (how the
    fit joins the flow's samples: ``flow_sampling`` ``"linear"`` or ``"held"``, :attr:`Replay.flow_sampling`;
    ``exhale_onsets``, the exhalations whose flow swings within one sample, :meth:`Replay.exhale_onsets`
    (None for a held flow, where they do not matter);
    ``valve_lag_s``, the inspiratory valve's lag read from the command and flow, :meth:`Replay.valve_lag`,
    None where not pinned; None without flow) and ``meta_extra``.
    """
    m = replay.meta
    labels = {k: (None if getattr(m, k) is None else float(getattr(m, k))) for k in ("R", "C", "PEEP", "PIP")}
    labels.update({k: m.extra.get(k) for k in LABEL_KEYS})
    arrays = {c: getattr(replay, c) for c in replay.columns()}
    arrays.update(replay.extra_columns)
    ranges = {c: [_num(np.min(x)), _num(np.max(x))] for c, x in arrays.items()}
    if replay.flow is None:
        flow_source = None
    else:
        src = str(replay.meta.extra.get(FLOW_SOURCE_KEY, ""))
        flow_source = ("derived from venturi dp" if src == FLOW_VENTURI else
                       "derived from volume" if flow_derived(replay) else "measured")
    return {
        "format": replay.format,
        "path": replay.path,
        "source": m.source,
        "samples": len(replay),
        "duration_s": _num(replay.duration),
        "dt_s": _num(replay.dt),
        "breaths": len(replay.breaths()),
        "complete_breaths": len(replay.complete_breaths()),
        "columns": list(arrays),
        "mode": replay.mode,
        "flow_source": flow_source,
        "labels": labels,
        "ranges": ranges,
        "corr_flow_dvolume_dt": flow_volume_correlation(replay),
        "between_samples": None if replay.mode != "flow" else {
            "flow_sampling": replay.flow_sampling,
            "exhale_onsets": int(len(replay.exhale_onsets())) if replay.flow_sampling == "linear" else None,
            "valve_lag_s": None if (lag := replay.valve_lag()) is None else _num(lag)},
        "meta_extra": {k: v for k, v in m.extra.items() if k not in LABEL_KEYS},
    }
