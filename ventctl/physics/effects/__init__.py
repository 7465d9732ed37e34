"""Lung base models and physical effects: the public vocabulary of model descriptions.

A lung model is a **base** (the compartment structure) plus **effects**, written as a chain
``single_compartment+rohrer_resistance+leak``. Each base and each effect is **one class in one module
of this package** (``single_compartment.py``, ``rohrer_resistance.py``, ``leak.py``, ...) that owns
everything about itself: parameters with unit, bounds and meaning (:class:`Param`), its contribution
to the equations (written in CasADi, so that simulation, exact Jacobians and fitting use the same
expressions), its regressors, start values, vanishing limit, residual signature, plausibility rules and
one-sentence meaning (see :class:`Component`). Importing this package imports every module in it; a
class with a ``name`` registers itself, so **adding an effect is adding a file** (docs/adding-an-effect.md).

:class:`ventctl.physics.lung.LungModel` assembles the components in one fixed topology, through its
ports (:mod:`ventctl.physics.effects._core`)::

    ventilator flow Q ──▶ sensor node (pressure P measured here, then delayed: output_delay)
                            ├── shunts to atmosphere:  Q_leak(P)            (leak G·P, orifice_leak G_o·√P)
                            ├── node compliance:       Ct·dP/dt            (circuit_compliance)
                            └── airway: ΔP = k1·Q_aw + k2·Q_aw·|Q_aw|  + I·dQ/dt   (resistance, series_inertance)
                                  (× Rratio for Q_aw < 0: outflow_ratio, asymmetric_resistance)
                                  └── tissue node P_x ── compartments (the base, or viscoelastic)
                                        recoil V/C + recoil_extra(V)    (nonlinear_elastance)

Units follow :mod:`ventctl.units`: pressure cmH2O, flow L/s, volume L, time s; compliances are given
in mL/cmH2O by users and converted to L/cmH2O inside the equations (``Param.scale``). A chain may fill
each ``slot`` of the topology once. Class names are CamelCase (``SingleCompartment``, ``Leak``); the
chain names (``single_compartment``, ``leak``) are the user-facing names.
"""

from __future__ import annotations

import importlib
import pkgutil

from ventctl.physics.effects._core import (BASES, EFFECTS, PARAMS, Base, Component, Effect, FitData,
                                           NearEquivalence, Param, Tissue, base_class, effect_class, parse_chain,
                                           q_solve)

for _m in pkgutil.iter_modules(__path__):
    if not _m.name.startswith("_"):
        importlib.import_module(f"{__name__}.{_m.name}")

from ventctl.physics.effects.parallel_two_compartment import (parallel_impedance_coefficients,  # noqa: E402
                                                              parallel_to_viscoelastic)
from ventctl.physics.effects.viscoelastic_lung import viscoelastic_impedance_coefficients  # noqa: E402

#: every registered component class by its CamelCase class name (``fx.Leak``, ``fx.SingleCompartment``)
COMPONENTS = {c.__name__: c for c in (*BASES.values(), *EFFECTS.values())}
globals().update(COMPONENTS)

__all__ = ["BASES", "EFFECTS", "PARAMS", "COMPONENTS", "Base", "Component", "Effect", "FitData", "NearEquivalence",
           "Param", "Tissue", "base_class", "effect_class", "parse_chain", "q_solve", "parallel_impedance_coefficients",
           "parallel_to_viscoelastic", "viscoelastic_impedance_coefficients", *COMPONENTS]
