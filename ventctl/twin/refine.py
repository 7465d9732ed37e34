"""The identified lung refined by the criterion a twin is judged on: its closed-loop free run.

:func:`ventctl.twin.model.identify_lung` fits a lung flow-driven (the recorded venturi flow in, the
pressure out), inspiration and expiration alike. In the twin that lung sits in a loop: the recorded
controller drives the valves from the pressure the lung makes, so the flow is no longer the
recording's, and the rise of each breath is set by how the lung's impedance, the valves and the
controller interact. :func:`refine_lung` starts from the flow-driven fit, keeps its structure (the
effects diagnose chose) and adjusts its parameters by bounded least squares
(:func:`scipy.optimize.least_squares`) on the output error of the closed-loop free run over the
*identification breaths only* (the breaths the flow-driven fit saw; the scored breaths stay unseen):
the recorded controller, the valves of the fold that held the recording out, the set point as the only
input, noise-free. Both measured outputs of that loop are matched, the airway pressure and the net
venturi flow, each divided by its RMS error at the start (the maximum-likelihood weighting of two
channels of unknown noise level, evaluated once): a criterion on the pressure alone leaves the
compliance free to trade against the resistance (``docs/twin.md`` section 5: on test 6 it takes C
4.2 mL/cmH2O against a labelled 20 and delivers a quarter of the recorded tidal volume).

The pressure residual over each breath's rise counts :data:`RISE_WEIGHT` times the rest
(:func:`rise_weights`: from the onset to twice the recorded time to 90 % of the breath's span, the
rise and the peak after it, :mod:`ventctl.metrics`): the twin is judged on its rise and overshoot,
which are a few samples of a breath whose plateau and expiration the unweighted criterion is
dominated by (``docs/twin.md`` section 5 gives the sensitivity to the weight and the window).

The parameters move on a log scale (all are positive); the rest pressure ``P0`` is held: the loop
starts at rest at the set point's PEEP, so it does not shape the response. Each evaluation is one
closed-loop simulation, so the number of evaluations is bounded (``max_nfev``).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ventctl.twin.model import LungEntry, head

#: least-squares iterations (function evaluations, the finite-difference Jacobian's not counted) per lung
REFINE_MAX_NFEV = 40
#: finite-difference step of the Jacobian, on the log parameters (2 %)
REFINE_DIFF_STEP = 0.02
#: a parameter whose lower bound is 0 (e.g. Rohrer's K2) is kept above this share of its upper bound
#: (the log scale needs a positive floor)
LOG_FLOOR_SHARE = 1e-6
#: residual of a diverged loop, in RMS units of its channel (far above any stable run's)
DIVERGED_RESIDUAL = 1e3
#: weight of the pressure residual over each breath's rise (1 elsewhere; module docstring)
RISE_WEIGHT = 11.0
#: the rise window, in multiples of the recorded time from the onset to 90 % of the span (t90)
RISE_WINDOW_T90 = 2.0
#: parameters held at their flow-driven value (module docstring)
HELD = ("P0",)


@dataclass(frozen=True)
class Refinement:
    """Evidence of one refinement (plain numbers, written to the twin file).

    Attributes
    ----------
    pressure_mae_before, pressure_mae_after : float
        Free-run pressure MAE on the identification breaths, cmH2O, at the flow-driven and the refined
        parameters.
    flow_mae_before, flow_mae_after : float
        Free-run net flow MAE there, L/s.
    criterion_before, criterion_after : float
        The criterion minimised, the RMS of the weighted, scaled residuals (dimensionless; 1 at the
        start, up to the rise weights).
    nfev : int
        Least-squares iterations.
    free : tuple of str
        The parameters refined.
    """

    pressure_mae_before: float
    pressure_mae_after: float
    flow_mae_before: float
    flow_mae_after: float
    criterion_before: float
    criterion_after: float
    nfev: int
    free: tuple

    def to_dict(self) -> dict:
        return {"criterion": "closed-loop free run, identification breaths, pressure and net flow",
                "pressure_mae_cmh2o": [self.pressure_mae_before, self.pressure_mae_after],
                "flow_mae_lps": [self.flow_mae_before, self.flow_mae_after],
                "criterion_rms": [self.criterion_before, self.criterion_after],
                "nfev": self.nfev, "free": list(self.free)}


def rise_weights(part) -> np.ndarray:
    """Per-sample weights of the pressure residual (one per sample of ``part``): :data:`RISE_WEIGHT` from
    each complete breath's onset for :data:`RISE_WINDOW_T90` x its recorded t90 (s,
    :func:`ventctl.metrics.replay_metrics`; a breath that never reaches 90 % takes the median of the
    others'), 1 elsewhere."""
    from ventctl.metrics import replay_metrics

    w = np.ones(len(part))
    m = replay_metrics(part)
    t90 = np.asarray(m.t90, float)
    if not np.isfinite(t90).any():
        return w
    t90 = np.where(np.isfinite(t90), t90, np.nanmedian(t90))
    for a, t in zip(np.asarray(m.onset, int), t90):
        w[a:a + int(round(RISE_WINDOW_T90 * t / part.dt))] = RISE_WEIGHT
    return w


def refine_lung(entry: LungEntry, replay, actuators, *, max_nfev: int = REFINE_MAX_NFEV) -> tuple[LungEntry, Refinement]:
    """Refine ``entry``'s lung on the closed-loop free run of its identification breaths (module docstring).

    Parameters
    ----------
    entry : LungEntry
        The flow-driven lung of ``replay`` (:func:`~ventctl.twin.model.identify_lung`).
    replay : Replay
        The recording; only its first ``entry.breaths_fitted`` breaths are used.
    actuators : VentilatorActuators
        The valves the twin predicts this recording with (its leave-one-test-out fold).
    max_nfev : int
        Bound on the least-squares iterations.

    Returns
    -------
    (LungEntry, Refinement or None)
        The entry with the refined model (its structure, ``mae`` and diagnosis unchanged) and the
        evidence; ``(entry, None)`` unchanged when the free run with the flow-driven lung diverges
        (there is nothing to refine from: :func:`~ventctl.twin.predict.predict` reports it).
    """
    from scipy.optimize import least_squares

    from ventctl.twin.predict import free_run

    part = head(replay, entry.breaths_fitted)
    ctl = entry.controller(dt=replay.dt)
    m0 = entry.model
    info = {p.name: p for p in m0.parameters()}
    free = tuple(n for n in m0.params if n not in HELD)
    lo = np.log([max(info[n].lower, LOG_FLOOR_SHARE * info[n].upper) for n in free])
    hi = np.log([info[n].upper for n in free])
    x0 = np.clip(np.log(np.maximum([m0.params[n] for n in free], np.exp(lo))), lo, hi)
    p_rec = np.asarray(part.pressure, float)
    q_rec = np.asarray(part.flow_or_derived(), float)
    w = rise_weights(part)

    def lung(x):
        return m0.with_params(**dict(zip(free, np.exp(x))))

    def run(x):
        res = free_run(None, part, actuators=actuators, lung=lung(x), controller=ctl, noise_std=0.0)
        if not res.stable[0]:
            return None
        return res.pressure[0] - p_rec, res.flow[0] - q_rec

    e0 = run(x0)
    if e0 is None:   # nothing to refine from; predict reports the diverged run
        return entry, None
    scale = (float(np.sqrt(np.mean(e0[0] ** 2))), float(np.sqrt(np.mean(e0[1] ** 2))))

    def weighted(e):
        return np.concatenate([w * e[0] / scale[0], e[1] / scale[1]])

    def residual(x):
        e = run(x)
        return np.full(2 * len(p_rec), DIVERGED_RESIDUAL) if e is None else weighted(e)

    # the trust-region steps only accept a lower cost, so the result is never worse than the start
    sol = least_squares(residual, x0, bounds=(lo, hi), diff_step=REFINE_DIFF_STEP, max_nfev=max_nfev)
    e1 = run(sol.x)
    rms = [float(np.sqrt(np.mean(weighted(e) ** 2))) for e in (e0, e1)]
    ev = Refinement(float(np.mean(np.abs(e0[0]))), float(np.mean(np.abs(e1[0]))), float(np.mean(np.abs(e0[1]))),
                    float(np.mean(np.abs(e1[1]))), *rms, int(sol.nfev), free)
    return replace(entry, model=lung(sol.x), refinement=ev.to_dict()), ev
