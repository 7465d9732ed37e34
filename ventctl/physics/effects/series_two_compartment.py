"""The series (Mead) two-compartment lung: a central compliance before a peripheral resistance."""

from __future__ import annotations


from ventctl.physics.effects.single_compartment import P0, R
from ventctl.physics.effects.two_compartment import C1, C2, R2, TwoCompliances
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")


class SeriesTwoCompartment(TwoCompliances):
    """Series (Mead) two-compartment model: central airway R, a central compliance C1 (gas compression
    and airway-wall shunt), a peripheral resistance R2 and the alveolar compliance C2.

    States V1 (central, L), V2 (alveolar, L); ``P_x = V1/C1``, ``dV2/dt = (V1/C1 - V2/C2)/R2``.
    ``Z(s) = R + 1 / (C1 s + 1/(R2 + 1/(C2 s)))``: the same circuit as the viscoelastic model with the
    roles of the compliances exchanged (C1 small and central here, large and static there).
    """

    name = "series_two_compartment"
    params = (R.with_default(10.0), C1.with_default(2.0), R2.with_default(5.0), C2.with_default(20.0), P0)
    physics = "dV1/dt = Q - Q2, Q2 = (V1/C1 - V2/C2)/R2, dV2/dt = Q2, P = R Q + V1/C1 + P0"
    linear_part = "itself (linear)"
    meaning = "a small central compliance in front of a peripheral resistance and the alveoli"
    states = ("V1", "V2")

    @staticmethod
    def equations(x, q, p, recoil):
        px = x[0] / p["C1"]
        q2 = (px - x[1] / p["C2"]) / p["R2"]
        return ca.vertcat(q - q2, q2), px

    @classmethod
    def guess(cls, start, data):
        return {"R": data.R, "C1": 0.1 * data.C, "R2": 0.5 * data.R, "C2": 0.9 * data.C}
