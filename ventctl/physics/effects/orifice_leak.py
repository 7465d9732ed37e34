"""Orifice leak at the airway opening ``Q_leak = G_o·√P``: a cuff or mask leak."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import Effect, NearEquivalence, Param
from ventctl.physics.effects.leak import leak_share_reasons
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: below about this gauge pressure the orifice flow is laminar (linear in P), cmH2O; it keeps the law
#: smooth and invertible at P = 0 (√P has an infinite slope there)
LAMINAR_BELOW_CMH2O = 0.1

Go = Param("Go", "L/s/cmH2O^0.5", 0.02, 0.0, 0.1, "orifice leak coefficient, Q_leak = Go·√P")


def orifice_flow(P, go, p_lam=LAMINAR_BELOW_CMH2O):
    """Orifice flow (L/s) at gauge pressure P (cmH2O): ``go·P/(P² + p_lam²)^¼`` — ``go·√P`` for
    ``P ≫ p_lam``, odd in P, linear near 0 (CasADi or numpy)."""
    if isinstance(P, (ca.SX, ca.MX, ca.DM)):
        return go * P / ca.sqrt(ca.sqrt(P * P + p_lam * p_lam))     # two roots: cheaper than a power
    P = np.asarray(P, dtype=float)
    return go * P / (P * P + p_lam * p_lam) ** 0.25


class OrificeLeak(Effect):
    """Leak through an orifice at the airway opening ``Q_leak = G_o·√P`` (a cuff or mask leak).

    Gas escapes through a small opening: by Bernoulli the flow grows with the square root of the
    pressure drop, ``Q = Cd·A·√(2ΔP/ρ)`` = ``G_o·√P`` for gauge pressure P. Beside the linear
    :class:`Leak` (a porous / laminar leak, ``G·P``) it leaks relatively more at low pressure: at
    constant inflow Q0 the pressure settles at ``(Q0/G_o)²``. The law is regularised below
    ``LAMINAR_BELOW_CMH2O`` (laminar there) so that it stays smooth through P = 0.

    Linear part: at rest at P0 the ventilator supplies ``G_o·√P0`` and the small-signal leak
    conductance is ``G_o/(2√P0)`` (:meth:`LungModel.to_ss` is about that point). Regression form: with
    V the integral of the measured flow, ``P = P0 + R Q + E V - (R G_o) √P - (E G_o) ∫√P dt`` is linear
    in (R, E, R G_o, E G_o); G_o = (E G_o)/E starts the nonlinear stage.
    """

    name = "orifice_leak"
    params = (Go,)
    slot = "leak"
    linear = False
    physics = "Q_leak = Go·√P"
    linear_part = "conductance Go/(2√P0) about the rest flow Go·√P0"
    meaning = ("gas escapes through an orifice at the airway opening (Q_leak = Go·√P, a cuff or mask leak): "
               "the lung receives less than the ventilator delivers, relatively more so at low pressure")
    near_equivalent = (
        NearEquivalence(
            "leak",
            regime="over the recorded pressures (PEEP to PIP) Go·√P is close to a line through the origin: the "
                   "two leaks differ only by the curvature of the leak flow against pressure",
            mapping="G = Go/√P at the mean inspiratory pressure P",
            experiment="breaths at a different PEEP or PIP (or a long pause): a linear leak's flow doubles with "
                       "the pressure, an orifice's grows by √2",
            test=lambda p, data: True),
    )
    vanishing = {"Go": 0.0}
    near_vanishing = {"Go": 1e-4}

    @staticmethod
    def shunt(P, p):
        return orifice_flow(P, p["Go"])

    @staticmethod
    def regressors(sig):
        s = orifice_flow(sig["P"], 1.0)
        return {"RGo": -s, "EGo": -sig["integral"](s)}

    @classmethod
    def coefficient_bounds(cls):
        return {"RGo": (0.0, np.inf), "EGo": (0.0, np.inf)}

    @classmethod
    def from_regression(cls, coef, stderr):
        return ({"Go": float(np.clip(coef["EGo"] / coef["E"], Go.lower, Go.upper))},
                {"Go": float(stderr["EGo"] / coef["E"])})

    @classmethod
    def plausibility(cls, params, model, data):
        if params["Go"] <= 0.0:
            return ["Go = 0: no leak"]
        return leak_share_reasons(params["Go"] * np.sqrt(max(data.p_insp, 0.0)), data,
                                  f"Go = {params['Go']:.3g} L/s/cmH2O^0.5")

    @staticmethod
    def signature(sig):
        s = orifice_flow(sig["P"], 1.0)
        return -np.cumsum(s - s[sig["breath_starts"]][sig["breath_index"]]) * sig["dt"]
