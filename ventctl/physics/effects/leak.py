"""Linear leak at the airway opening ``Q_leak = G·P``."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import Effect, Param

G = Param("G", "L/s/cmH2O", 0.01, 0.0, 0.2, "leak conductance at the airway opening")
#: a leak that loses less than this share of the inspired volume is within a flow sensor's calibration
#: tolerance (ISO 80601-2-12 allows +-(4 mL + 15 %) of the delivered volume): airway-opening data cannot
#: tell it from a flow-sensor gain error or the integration error of sampled flow
MIN_LEAK_SHARE = 0.05


def leak_share_reasons(leak_flow: float, data, what: str) -> list[str]:
    """Why a leak of ``leak_flow`` (L/s at the mean inspiratory pressure) is too small to be one (empty:
    large enough, or the breath's scale unknown)."""
    if not (np.isfinite(data.p_insp) and np.isfinite(data.v_insp) and np.isfinite(data.t_insp)) or data.v_insp <= 0:
        return []
    share = leak_flow * data.t_insp / data.v_insp
    if share < MIN_LEAK_SHARE:
        return [f"{what} loses {share:.1%} of the inspired volume (below {MIN_LEAK_SHARE:.0%}): within a flow "
                f"sensor's calibration tolerance, not a leak the data can show"]
    return []


def pressure_integral(sig, x):
    """``∫ x dt`` (cmH2O·s...) since each breath's start, with x held over each sample (like V)."""
    inc = np.concatenate([[0.0], x[:-1] * sig["dt"]])
    c = np.cumsum(inc)
    return c - c[sig["breath_starts"]][sig["breath_index"]]


class Leak(Effect):
    """Leak at the airway opening ``Q_leak = G·P`` (P gauge pressure; ISO test leaks 3–10 L/min).

    The lung receives ``Q - G P``: at constant inflow Q0 the pressure settles at ``Q0/G`` instead of
    rising without bound, and the pressure decays during a pause. The model is affine: at rest at P0
    the ventilator must supply ``G·P0`` (the linear part is about that flow).

    Linear part: itself (affine; :meth:`LungModel.to_ss` is in deviations about the rest flow G·P0).
    Regression form: with V the integral of the measured flow, ``P = P0 + R Q + E V - (R G) P -
    (E G) ∫P dt`` is linear in (P0, R, E, R G, E G); G = (E G)/E starts the nonlinear stage.
    """

    name = "leak"
    params = (G,)
    slot = "leak"
    physics = "Q_leak = G·P"
    linear_part = "itself (affine, about the rest flow G·P0)"
    meaning = ("gas escapes at the airway opening (Q_leak = G·P): the lung receives less than the ventilator "
               "delivers, more so at high pressure")
    vanishing = {"G": 0.0}
    near_vanishing = {"G": 1e-4}

    @staticmethod
    def shunt(P, p):
        return p["G"] * P

    @staticmethod
    def regressors(sig):
        return {"RG": -sig["P"], "EG": -sig["intP"]}

    @classmethod
    def coefficient_bounds(cls):
        return {"RG": (0.0, np.inf), "EG": (0.0, np.inf)}

    @classmethod
    def from_regression(cls, coef, stderr):
        return ({"G": float(np.clip(coef["EG"] / coef["E"], G.lower, G.upper))},
                {"G": float(stderr["EG"] / coef["E"])})

    @classmethod
    def plausibility(cls, params, model, data):
        if params["G"] <= 0.0:
            return ["G = 0: no leak"]
        return leak_share_reasons(params["G"] * data.p_insp, data, f"G = {params['G']:.3g} L/s/cmH2O")

    @staticmethod
    def signature(sig):
        p = sig["P"]
        return -np.cumsum(p - p[sig["breath_starts"]][sig["breath_index"]]) * sig["dt"]
