"""Direction-dependent airway resistance: the outflow (expiratory) drop is ``Rratio`` times the inflow one."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import Effect, Param

#: share of a sample over which a sampled flow's convention (held over the sample, or joined linearly to the
#: next) differs: half a sample of volume
HALF_SAMPLE = 0.5

Rratio = Param("Rratio", "1", 0.7, 0.1, 10.0,
               "outflow over inflow airway resistance, R_out/R_in (1: the same both ways)")


def outflow_column(q):
    """``min(Q, 0)`` (L/s): the flow column whose coefficient is ``(Rratio - 1)·R``, the extra outflow
    resistance in cmH2O/(L/s)."""
    return np.minimum(np.asarray(q, dtype=float), 0.0)


class AsymmetricResistance(Effect):
    """An airway resistance that differs between inflow and outflow: ``ΔP_out = Rratio·ΔP_in``.

    The airway drop of the model, ``k1 Q + k2 Q|Q|`` (the base's ``R Q``, or Rohrer's), holds for
    inflow (Q ≥ 0); for outflow it is multiplied by ``Rratio`` = R_out/R_in. So with a linear resistance
    ``ΔP = R Q + (Rratio - 1)·R·min(Q, 0)``: an extra outflow resistance ``dR = (Rratio - 1)·R`` in
    cmH2O/(L/s). A ratio rather than dR is the parameter so that its bounds keep the outflow resistance
    positive whatever R (and it scales a Rohrer resistance's K1 and K2 alike). Physically: a valve-like
    or flap-like airway (a test lung's resistor mounted in a housing whose entry and exit differ, a
    dynamic airway compression in expiration in a patient: Rratio > 1). The vanishing limit is
    Rratio = 1. It fills its own port (:meth:`outflow_ratio`), so it combines with
    ``rohrer_resistance``, which fills the airway-resistance slot.

    Linear part: at rest (Q = 0) the inflow resistance (the linearisation takes the inflow side of the
    kink); about an outward operating flow Q0 < 0 the small-signal resistance is
    ``Rratio·(k1 + 2 k2 |Q0|)``. Regression form: the column ``min(Q, 0)`` with coefficient
    ``(Rratio - 1)·R`` (exact for a linear resistance; with a Rohrer resistance it is the start of the
    nonlinear stage, ``Rratio = 1 + coefficient/K1``).
    """

    name = "asymmetric_resistance"
    params = (Rratio,)
    slot = "outflow_resistance"
    linear = False
    physics = "ΔP_aw = k1·Q_aw + k2·Q_aw·|Q_aw| for Q_aw ≥ 0, Rratio times that for Q_aw < 0"
    linear_part = ("the inflow resistance at Q = 0 (the inflow side of the kink); about an outflow Q0 < 0 "
                   "Rratio·(k1 + 2 k2 |Q0|)")
    meaning = ("the airway resistance differs between inspiration and expiration (the expiratory drop is "
               "Rratio times the inspiratory one at the same flow)")
    vanishing = {"Rratio": 1.0}
    near_vanishing = {"Rratio": 1.0}

    @staticmethod
    def outflow_ratio(p):
        return p["Rratio"]

    @staticmethod
    def regressors(sig):
        return {"dRout": outflow_column(sig["Q"])}

    @classmethod
    def coefficient_bounds(cls):
        return {"dRout": (-np.inf, np.inf)}

    @classmethod
    def from_regression(cls, coef, stderr):
        r = coef.get("K1", coef.get("R"))
        if r is None or not r > 0:
            return {}, {}
        return ({"Rratio": float(np.clip(1.0 + coef["dRout"] / r, Rratio.lower, Rratio.upper))},
                {"Rratio": float(stderr["dRout"] / r)})

    @classmethod
    def plausibility(cls, params, model, data):
        """The asymmetry must exceed what the sampling of the expiratory flow alone makes of it.

        An outflow decays with the lung's expiratory time constant ``tau = Rratio·k1·C`` (k1 the inflow
        resistance at zero flow, C the static compliance). Read as held over each sample or joined linearly
        to the next, the sampled flow differs by half a sample of volume, ``Q·dt/2``: a recoil error
        ``Q·dt/(2C)``, i.e. ``dt/(2 tau)`` of the resistive drop ``R·Q`` — the size of an apparent change
        of the expiratory resistance that the samples alone can make. A smaller ``|Rratio - 1|`` is
        not told from it."""
        rho = params["Rratio"]
        k1 = float(model.equations.resistance(model.param_vector())[0])
        tau = rho * k1 * model.static_compliance()
        if not (np.isfinite(tau) and tau > 0):
            return []
        share = HALF_SAMPLE * data.dt / tau
        if abs(rho - 1.0) < share:
            return [f"Rratio = {rho:.3g}: an asymmetry of {100 * abs(rho - 1):.1f} % is below the {100 * share:.1f} % "
                    f"that half a sample ({1e3 * data.dt:g} ms) of the expiratory flow's decay (time constant "
                    f"{1e3 * tau:.0f} ms) makes of the expiratory resistance"]
        return []

    @staticmethod
    def signature(sig):
        return outflow_column(sig["Q"])
