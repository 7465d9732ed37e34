"""Viscoelastic tissue (Kelvin body) as an effect on the single compartment."""

from __future__ import annotations

import numpy as np

from ventctl.physics.effects._core import Effect, Tissue
from ventctl.physics.effects.two_compartment import C2, R2
from ventctl.physics.effects.viscoelastic_lung import ViscoelasticLung, maxwell_guess, maxwell_plausibility

#: low-pass time constant of the residual signature (flow filtered like a Maxwell branch), s
SIGNATURE_TAU_S = 0.3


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
        return maxwell_plausibility(params, data)

    @staticmethod
    def signature(sig):
        a = np.exp(-sig["dt"] / SIGNATURE_TAU_S)
        q, bidx = sig["Q"], sig["breath_index"]
        y = np.empty_like(q)
        for b in np.unique(bidx):
            m = bidx == b
            from scipy.signal import lfilter

            y[m] = lfilter([1 - a], [1, -a], q[m])
        return y
