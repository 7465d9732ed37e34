"""What the two-compliance bases share: two compliances C1 and C2 that rest at the same pressure."""

from __future__ import annotations

from ventctl.physics.effects._core import ML, Base, Param

R1 = Param("R1", "cmH2O/(L/s)", 10.0, 0.01, 1000.0, "resistance of compartment 1's own airway")
C1 = Param("C1", "mL/cmH2O", 10.0, 0.01, 2000.0, "compliance of compartment 1", ML)
R2 = Param("R2", "cmH2O/(L/s)", 10.0, 0.01, 1000.0, "resistance of the second (slow) branch")
C2 = Param("C2", "mL/cmH2O", 10.0, 0.001, 2000.0, "compliance of the second (slow) branch", ML)


class TwoCompliances(Base):
    """Bases with two compliances C1 and C2 that both rest at the same pressure (not registered)."""

    has_static_compliance = False

    @staticmethod
    def rest(dp, v, volume):
        return [v["C1"] * ML * dp, v["C2"] * ML * dp]

    @staticmethod
    def compliance(v):
        return (v["C1"] + v["C2"]) * ML

    @classmethod
    def regression_base(cls):
        from ventctl.physics.effects.single_compartment import SingleCompartment
        return SingleCompartment
