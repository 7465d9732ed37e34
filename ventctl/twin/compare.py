"""Breath-by-breath comparison of a recording with a predicted pressure trace (the twin's closed-loop
free run of phase 2, or any other prediction), on :mod:`ventctl.metrics`.

Both traces are cut into the same breath windows (:func:`ventctl.metrics.replay_windows`: from the
recording's set point and phases, never from the pressure), so breath *i* of the prediction is breath
*i* of the recording. Breaths whose onset lies before ``score_from`` (e.g. the breaths the lung was
identified from) are left out of the scores.
"""

from __future__ import annotations

import numpy as np

from ventctl.jsonsafe import jsonable
from ventctl.metrics import replay_metrics
from ventctl.twin.model import TwinError

#: the per-breath metrics compared, and the name each has in the comparison (ventctl.metrics name)
COMPARED = {"overshoot": "overshoot", "rise_time": "rise_time", "ring_crossings": "ring_crossings",
            "plateau_ptp": "ring_ptp", "peep_error": "peep_error"}


def _nanmean_abs(x) -> float:
    x = np.abs(np.asarray(x, float))
    x = x[np.isfinite(x)]
    return float(np.mean(x)) if len(x) else float("nan")


def compare_breaths(replay, predicted_pressure, *, score_from: int = 0, predicted_measured=None) -> dict:
    """Recorded vs predicted metrics per breath, and their summary.

    Parameters
    ----------
    replay : Replay
        The recording (pressure cmH2O, set point).
    predicted_pressure : array (len(replay),)
        Predicted airway pressure at the recording's samples, cmH2O.
    score_from : int
        First sample scored: breaths with an earlier onset, and samples before it, are not scored.
    predicted_measured : array (len(replay),), optional
        The prediction as the sensor reads it (with the sensor's noise), cmH2O: the per-breath
        metrics are taken from it, like the recording's from its noisy sensor; the pressure MAE stays
        on ``predicted_pressure``. Default: ``predicted_pressure``.

    Returns
    -------
    dict
        ``breaths``: list of ``{onset_s, recorded: {overshoot %, rise_time s, ring_crossings,
        plateau_ptp cmH2O, peep_error cmH2O}, predicted: {same}}``; ``summary``: ``pressure_mae``
        (cmH2O, scored samples), ``overshoot_error_pts`` (mean |Δ overshoot|, percentage points of
        the span), ``rise_time_error_s`` and ``rise_time_error_samples`` (mean |Δ rise time|),
        ``ring_crossings_recorded`` / ``ring_crossings_predicted`` (mean per breath),
        ``n_breaths_scored``. NaN metrics (e.g. 90 % never reached) become None and are left out
        of the means.

    Raises
    ------
    TwinError
        A prediction of the wrong length or not finite, or no complete breath to score.
    """
    pred = np.asarray(predicted_pressure, float)
    if pred.shape != (len(replay),):
        raise TwinError(f"predicted pressure has {pred.shape} samples, the recording {len(replay)}")
    if not np.all(np.isfinite(pred)):
        raise TwinError("predicted pressure is not finite (a diverged simulation?)")
    rec = replay_metrics(replay)
    seen = pred if predicted_measured is None else np.asarray(predicted_measured, float)
    if seen.shape != pred.shape or not np.all(np.isfinite(seen)):
        raise TwinError("predicted sensor reading must be finite and as long as the recording")
    prd = replay_metrics(replay.with_(pressure=seen))
    keep = rec.onset >= score_from
    if not keep.any():
        raise TwinError(f"no complete breath starts at or after sample {score_from} "
                           f"(onsets {rec.onset.tolist()})")
    breaths = []
    for i in np.flatnonzero(keep):
        breaths.append({"onset_s": float(rec.onset[i] * replay.dt),
                        "recorded": {k: rec.values[m][i] for k, m in COMPARED.items()},
                        "predicted": {k: prd.values[m][i] for k, m in COMPARED.items()}})
    d = {k: np.asarray(prd.values[m], float)[keep] - np.asarray(rec.values[m], float)[keep]
         for k, m in COMPARED.items()}
    rt_err = _nanmean_abs(d["rise_time"])
    summary = {"pressure_mae": float(np.mean(np.abs(pred - replay.pressure)[score_from:])),
               "overshoot_error_pts": _nanmean_abs(d["overshoot"]),
               "rise_time_error_s": rt_err, "rise_time_error_samples": rt_err / replay.dt,
               "ring_crossings_recorded": float(np.mean(np.asarray(rec.values["ring_crossings"], float)[keep])),
               "ring_crossings_predicted": float(np.mean(np.asarray(prd.values["ring_crossings"], float)[keep])),
               "n_breaths_scored": int(keep.sum())}
    return jsonable({"breaths": breaths, "summary": summary})
