"""Viscoelastic tissue (Kelvin body) as an effect on the single compartment."""

from __future__ import annotations

import numpy as np

from ventctl.lazy import lazy_module
from ventctl.physics.effects._core import Effect, NearEquivalence, Tissue
from ventctl.physics.effects.two_compartment import C2, R2
from ventctl.physics.effects.viscoelastic_lung import (ViscoelasticLung, maxwell_guess, maxwell_plausibility,
                                                      maxwell_tau)

scipy_linalg = lazy_module("scipy.linalg")

#: low-pass time constant of the residual signature (flow filtered like a Maxwell branch), s
SIGNATURE_TAU_S = 0.3
#: a static compliance C below this share of the whole lung's (C + C2) is not a tissue's: it is a small
#: gas volume between two resistances, i.e. tubing (circuit_compliance with Ct = C, R_aw = R2, C_lung = C2)
TUBING_SHARE = 0.2
#: a first resistance R below this share of R2 is near the limit R -> 0, where the model is exactly a
#: circuit compliance (Ct = C in front of the airway R2 and the lung C2)
TUBING_R_SHARE = 0.2
#: a Maxwell time constant longer than this many inspiration times keeps the branch filling through the
#: whole breath: from the airway opening that is a leak (G = 1/R2)
LEAK_TAU_INSPIRATIONS = 2.0


def _static_share(p, data=None) -> float:
    return p["C"] / (p["C"] + p["C2"])


def _tubing(p, data=None) -> bool:
    """The static compliance is too small for a tissue's (plausibility rule)."""
    return _static_share(p) < TUBING_SHARE


def _near_tubing(p, data=None) -> bool:
    """Near the circuit-compliance limit: a tubing-sized static compliance or a vanishing first resistance."""
    return _tubing(p) or p["R"] < TUBING_R_SHARE * p["R2"]


def _leak_like(p, data) -> bool:
    return np.isfinite(data.t_insp) and maxwell_tau(p) > LEAK_TAU_INSPIRATIONS * data.t_insp


class Viscoelastic(Effect, Tissue):
    """Viscoelastic tissue (Kelvin body): a Maxwell element R2–C2 in parallel with the static compliance.

    The flow through the airway splits into the static compliance C (volume V1) and the series
    R2–C2 branch (volume V2, flow ``(V1/C - V2/C2)/R2``): stress relaxation after an end-inspiratory
    occlusion with time constant ``R2 C2 C/(C + C2)``, frequency-dependent resistance and elastance.
    Tissue impedance ``1 / (C s + 1/(R2 + 1/(C2 s)))``. Jonson et al. 1993 (humans): R2 ≈ 3.7
    cmH2O·s/L, C2 ≈ 230 mL/cmH2O (τ ≈ 0.8 s); the defaults here are sized for a test lung.

    Linear part: itself (linear). The vanishing limit is R2 -> inf (no flow into the branch); C2 -> 0
    is the same limit but stiff.
    """

    name = "viscoelastic"
    params = (R2, C2)
    slot = "tissue"
    applies_to = ("single_compartment",)
    physics = "Q_aw = dV1/dt + dV2/dt, dV2/dt = (V1/C - V2/C2)/R2, P_x = V1/C"
    linear_part = "itself (linear)"
    meaning = ("the tissue relaxes (a Maxwell element R2–C2 beside the static compliance; from the airway "
               "opening the same as a parallel two-compartment lung): pressure keeps falling after the flow stops")
    equivalent_to = ("parallel_two_compartment",)
    near_equivalent = (
        NearEquivalence(
            "circuit_compliance",
            regime=f"the static compliance C is below {TUBING_SHARE:.0%} of the lung's C + C2 or the first "
                   f"resistance R below {TUBING_R_SHARE:.0%} of R2 (with R -> 0 it is exactly a circuit compliance)",
            mapping="Ct = C, airway resistance = R2 (+ R), lung compliance = C2",
            experiment="occlude the Y-piece (the ventilator's circuit self-test) to measure the tubing alone, "
                       "or measure pressure at the airway opening: the tubing's compliance disappears there, "
                       "a tissue's does not",
            test=_near_tubing),
        NearEquivalence(
            "leak",
            regime=f"the Maxwell time constant exceeds {LEAK_TAU_INSPIRATIONS:g} inspiration times (the branch "
                   "fills through the whole breath)",
            mapping="G = 1/R2 (the branch takes P/R2 while C2 is far from full)",
            experiment="an end-inspiratory pause several seconds long, or a different PEEP: a leak keeps the "
                       "pressure falling in proportion to the absolute pressure, tissue relaxation stops "
                       "where C and C2 reach the same pressure",
            test=_leak_like),
    )
    vanishing = {"R2": np.inf}
    near_vanishing = {"R2": 10.0, "C2": 0.5}
    states = ViscoelasticLung.states
    equations = staticmethod(ViscoelasticLung.equations)
    rest = staticmethod(ViscoelasticLung.rest)
    compliance = staticmethod(ViscoelasticLung.compliance)

    @classmethod
    def guess(cls, start, data):
        return maxwell_guess(data)

    @classmethod
    def plausibility(cls, params, model, data):
        out = maxwell_plausibility(params, data)
        if _tubing(params):
            out.append(f"static compliance C = {params['C']:.3g} mL/cmH2O is {_static_share(params):.0%} of the "
                       f"lung's {params['C'] + params['C2']:.3g} mL/cmH2O (below {TUBING_SHARE:.0%}): not a tissue "
                       f"but a small gas volume between two resistances, i.e. tubing (circuit_compliance)")
        return out

    @staticmethod
    def signature(sig):
        a = np.exp(-sig["dt"] / SIGNATURE_TAU_S)
        q, bidx = sig["Q"], sig["breath_index"]
        # the first-order lag y[n] = a y[n-1] + (1 - a) q[n], restarted at every breath: one bidiagonal solve
        sub = np.append(np.where(bidx[1:] == bidx[:-1], -a, 0.0), 0.0)
        return scipy_linalg.solve_banded((1, 0), np.vstack([np.ones_like(q), sub]), (1 - a) * q)
