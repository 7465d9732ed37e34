"""Lung base models and physical effects: the public vocabulary of model descriptions.

A lung model is a **base** (the compartment structure) plus **effects** (one small class each), written
as a chain ``single_compartment+rohrer_resistance+leak``. Every component names its parameters with
unit, bounds and default (:class:`Param`), documents its physics, and contributes one piece of the
equations, written in CasADi so that simulation, exact Jacobians and fitting use the same expressions.
:class:`ventctl.physics.lung.LungModel` assembles the pieces in one fixed topology::

    ventilator flow Q ──▶ sensor node (pressure P measured here)
                            ├── leak:                Q_leak = G·P           (to atmosphere)
                            ├── circuit compliance:  Ct·dP/dt              (tubing, before the airway)
                            └── airway: ΔP = R·Q_aw  [rohrer: K1·Q_aw + K2·Q_aw·|Q_aw|]  + I·dQ/dt
                                  └── tissue node P_x ── compartments (single / Kelvin / parallel / series)

Units follow :mod:`ventctl.units`: pressure cmH2O, flow L/s, volume L, time s; compliances are given
in mL/cmH2O by users and converted to L/cmH2O inside the equations (``Param.scale``).

Each component occupies one **slot** of the topology (``airway_resistance``, ``elastance``, ``tissue``,
``inertance``, ``circuit``, ``leak``, ``sensor``); a chain may fill each slot once.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import MappingProxyType
from typing import ClassVar

import numpy as np

from ventctl.errors import ModelError
from ventctl.lazy import lazy_module
from ventctl.units import ML_PER_L

ca = lazy_module("casadi")

#: internal (L/cmH2O) per user (mL/cmH2O) compliance unit
_ML = 1.0 / ML_PER_L


@dataclass(frozen=True)
class Param:
    """One named model parameter.

    Attributes
    ----------
    name : str
        Public name (CLI, YAML, JSON): ``R``, ``C``, ``P0``, ``K1``, ...
    unit : str
        User-facing unit.
    default, lower, upper : float
        Default value and inclusive physical bounds, in the user unit.
    doc : str
        One-line physical meaning.
    scale : float
        Internal value = user value × scale (1e-3 for compliances in mL/cmH2O -> L/cmH2O).
    """

    name: str
    unit: str
    default: float
    lower: float
    upper: float
    doc: str
    scale: float = 1.0

    def check(self, value, owner: str) -> float:
        """Validated float value; :class:`ModelError` naming the field when it is not valid."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            raise ModelError(f"{owner}: parameter {self.name} must be a number in {self.unit}, "
                             f"not {value!r}") from None
        if not np.isfinite(v) or v < self.lower or v > self.upper:
            raise ModelError(f"{owner}: parameter {self.name} = {v:g} {self.unit} is outside its bounds "
                             f"[{self.lower:g}, {self.upper:g}] {self.unit} ({self.doc})")
        return v


#: every parameter name of the catalogue (user units); components pick theirs from here
PARAMS: dict[str, Param] = {p.name: p for p in (
    Param("R", "cmH2O/(L/s)", 20.0, 0.1, 500.0, "airway resistance"),
    Param("C", "mL/cmH2O", 20.0, 0.5, 2000.0, "lung (static) compliance", _ML),
    Param("P0", "cmH2O", 5.0, -20.0, 60.0, "pressure at zero volume above FRC (end-expiratory)"),
    Param("R1", "cmH2O/(L/s)", 10.0, 0.01, 1000.0, "resistance of compartment 1's own airway"),
    Param("C1", "mL/cmH2O", 10.0, 0.01, 2000.0, "compliance of compartment 1", _ML),
    Param("R2", "cmH2O/(L/s)", 10.0, 0.01, 1000.0, "resistance of the second (slow) branch"),
    Param("C2", "mL/cmH2O", 10.0, 0.001, 2000.0, "compliance of the second (slow) branch", _ML),
    Param("K1", "cmH2O/(L/s)", 10.0, 0.1, 500.0, "laminar (Rohrer) resistance coefficient"),
    Param("K2", "cmH2O/(L/s)^2", 10.0, 0.0, 1000.0, "turbulent (Rohrer) resistance coefficient"),
    Param("E2", "cmH2O/L^2", 10.0, -100.0, 2000.0, "volume-dependence of elastance, E(V) = E1 + E2 V"),
    Param("I", "cmH2O*s^2/L", 0.01, 1e-4, 1.0, "inertance of the gas column (airway + tubing)"),
    Param("Ct", "mL/cmH2O", 2.0, 0.001, 50.0, "compliance of the breathing circuit", _ML),
    Param("G", "L/s/cmH2O", 0.01, 0.0, 0.2, "leak conductance at the airway opening"),
    Param("delay", "s", 0.02, 0.0, 0.5, "pure delay of the measured pressure"),
)}


def _q_solve(d, k1, k2):
    """Flow q with ``k1 q + k2 q|q| = d`` (k1 > 0, k2 >= 0), stable for k2 -> 0 (CasADi or numpy)."""
    return 2.0 * d / (k1 + ca.sqrt(k1 * k1 + 4.0 * k2 * ca.fabs(d)))


class Component:
    """A piece of a lung model: its parameters (unit, bounds, default) and their values.

    Instantiate with keyword values in user units, e.g. ``leak(G=0.02)``; omitted ones take the
    default. Instances are immutable. Subclasses set ``name``, ``param_names``, ``slot`` and document
    ``physics`` and ``linear_part``.
    """

    name: ClassVar[str] = ""
    param_names: ClassVar[tuple[str, ...]] = ()
    slot: ClassVar[str] = ""
    #: base parameters that this component takes over (Rohrer's K1 replaces R)
    replaces: ClassVar[tuple[str, ...]] = ()
    #: base models this effect can be added to (empty = all)
    applies_to: ClassVar[tuple[str, ...]] = ()
    physics: ClassVar[str] = ""
    linear_part: ClassVar[str] = ""
    #: True when the component's equations are linear (affine) in the states and flow
    linear: ClassVar[bool] = True
    #: parameter defaults that differ from the catalogue's for this component
    defaults: ClassVar[dict[str, float]] = {}

    def __init__(self, **values):
        unknown = sorted(set(values) - set(self.param_names))
        if unknown:
            raise ModelError(f"{self.name}: unknown parameter(s) {', '.join(unknown)}; valid: "
                             f"{', '.join(self.param_names) or 'none'}")
        vals = {}
        for n in self.param_names:
            p = PARAMS[n]
            vals[n] = p.check(values.get(n, self.defaults.get(n, p.default)), self.name)
        self._values = MappingProxyType(vals)

    @classmethod
    def parameters(cls) -> tuple[Param, ...]:
        """The component's parameters (with this component's defaults)."""
        out = []
        for n in cls.param_names:
            p = PARAMS[n]
            if n in cls.defaults:
                p = Param(p.name, p.unit, cls.defaults[n], p.lower, p.upper, p.doc, p.scale)
            out.append(p)
        return tuple(out)

    @property
    def values(self):
        """Parameter values, user units (read-only mapping)."""
        return self._values

    def replace(self, **values) -> "Component":
        """A copy with some parameter values changed."""
        return type(self)(**{**self._values, **values})

    def __eq__(self, other):
        return type(self) is type(other) and dict(self._values) == dict(other._values)

    def __hash__(self):
        return hash((type(self), tuple(self._values.items())))

    def __repr__(self):
        args = ", ".join(f"{k}={v:g}" for k, v in self._values.items())
        return f"{self.name}({args})"

    # ---- regression form: P = sum(theta_i * column_i); None when the effect has none
    @staticmethod
    def regressors(sig: dict) -> dict | None:
        """Columns of the pressure equation that are linear in this component's coefficients.

        ``sig`` holds numpy arrays: ``Q`` (flow into the airway, L/s), ``V`` (volume, L, integral of
        Q), ``Qdot`` (L/s^2), ``P`` (airway pressure, cmH2O), ``intP`` (integral of P, cmH2O·s).
        Returns ``{coefficient name: column}`` in internal units, or None when the component is not
        linear in its parameters.
        """
        return None


# ============================================================================ bases
class Tissue:
    """Mixin of the components that define the states behind the airway (bases and ``viscoelastic``).

    ``equations(x, q, p, recoil)`` returns ``(dx/dt, P_x)``: the state derivative and the pressure at the
    tissue node behind the airway resistance, above P0, for airway flow q (CasADi, internal units; P_x
    must be affine in q). ``recoil(V)`` is the elastic recoil of the (static) compliance, E1·V unless
    :class:`nonlinear_elastance` changes it. ``rest(dp, v, volume)`` gives the states at rest with every
    compartment at ``dp`` above P0 (numpy, vectorised; ``volume(dp)`` inverts ``recoil``).
    ``compliance(v)`` is the static compliance (L/cmH2O) at rest.
    """

    states: ClassVar[tuple[str, ...]] = ()


class Base(Component, Tissue):
    """A compartment structure: airway resistance + tissue (the states behind the airway)."""

    slot: ClassVar[str] = "tissue"


class single_compartment(Base):
    """Single compartment, the equation of motion ``P = R Q + V / C + P0``.

    One balloon (state V, volume above FRC, L) behind one airway resistance R. Impedance
    ``Z(s) = R + 1/(C s)``; time constant R C. An IngMar QuickLung is physically this (a bellows behind
    an orifice, whose flow dependence is :class:`rohrer_resistance`).
    """

    name = "single_compartment"
    param_names = ("R", "C", "P0")
    physics = "P = R·Q + V/C + P0, dV/dt = Q"
    linear_part = "itself (linear)"
    states = ("V",)

    @staticmethod
    def equations(x, q, p, recoil):
        return ca.vertcat(q), recoil(x[0])

    @staticmethod
    def rest(dp, v, volume):
        return [volume(dp)]

    @staticmethod
    def compliance(v):
        return v["C"] * _ML

    @staticmethod
    def regressors(sig):
        return {"P0": np.ones_like(sig["Q"]), "R": sig["Q"], "E": sig["V"]}


class _TwoCompliances(Base):
    """Bases with two compliances C1 and C2 that both rest at the same pressure."""

    @staticmethod
    def rest(dp, v, volume):
        return [v["C1"] * _ML * dp, v["C2"] * _ML * dp]

    @staticmethod
    def compliance(v):
        return (v["C1"] + v["C2"]) * _ML


class parallel_two_compartment(_TwoCompliances):
    """Two R–C branches in parallel behind a common airway (gas redistribution, Otis / Bates).

    ``Z(s) = R + 1 / (1/(R1 + 1/(C1 s)) + 1/(R2 + 1/(C2 s)))``. Common airway R, branch i: airway
    resistance Ri and compliance Ci; states V1, V2 (L). The node behind R is at
    ``P_x = (Q + V1/(R1 C1) + V2/(R2 C2)) / (1/R1 + 1/R2)``. From airway-opening data it cannot be told
    from :class:`viscoelastic_lung` (see :func:`parallel_to_viscoelastic`).
    """

    name = "parallel_two_compartment"
    param_names = ("R", "R1", "C1", "R2", "C2", "P0")
    defaults = {"R1": 2.0, "C1": 10.0, "R2": 10.0, "C2": 10.0, "R": 10.0}
    physics = "Q = Q1 + Q2, Qi = (P_x - Vi/Ci)/Ri, P = P_x + R Q + P0"
    linear_part = "itself (linear)"
    states = ("V1", "V2")

    @staticmethod
    def equations(x, q, p, recoil):
        r1, c1, r2, c2 = p["R1"], p["C1"], p["R2"], p["C2"]
        px = (q + x[0] / (r1 * c1) + x[1] / (r2 * c2)) / (1.0 / r1 + 1.0 / r2)
        return ca.vertcat((px - x[0] / c1) / r1, (px - x[1] / c2) / r2), px


class series_two_compartment(_TwoCompliances):
    """Series (Mead) two-compartment model: central airway R, a central compliance C1 (gas compression
    and airway-wall shunt), a peripheral resistance R2 and the alveolar compliance C2.

    States V1 (central, L), V2 (alveolar, L); ``P_x = V1/C1``, ``dV2/dt = (V1/C1 - V2/C2)/R2``.
    ``Z(s) = R + 1 / (C1 s + 1/(R2 + 1/(C2 s)))``: the same circuit as the viscoelastic model with the
    roles of the compliances exchanged (C1 small and central here, large and static there).
    """

    name = "series_two_compartment"
    param_names = ("R", "C1", "R2", "C2", "P0")
    defaults = {"C1": 2.0, "R2": 5.0, "C2": 20.0, "R": 10.0}
    physics = "dV1/dt = Q - Q2, Q2 = (V1/C1 - V2/C2)/R2, dV2/dt = Q2, P = R Q + V1/C1 + P0"
    linear_part = "itself (linear)"
    states = ("V1", "V2")

    @staticmethod
    def equations(x, q, p, recoil):
        px = x[0] / p["C1"]
        q2 = (px - x[1] / p["C2"]) / p["R2"]
        return ca.vertcat(q - q2, q2), px


class viscoelastic_lung(Base):
    """Viscoelastic (Kelvin body, Bates / Similowski) lung: airway R, static compliance C, and a Maxwell
    element R2–C2 in parallel with C (states V1 in C, V2 in C2). Same as
    ``single_compartment+viscoelastic``; registered as the base model ``viscoelastic``.
    ``Z(s) = R + 1 / (C s + 1/(R2 + 1/(C2 s)))``."""

    name = "viscoelastic"
    param_names = ("R", "C", "P0", "R2", "C2")
    defaults = {"R2": 10.0, "C2": 10.0}
    physics = single_compartment.physics + " with a Maxwell element R2–C2 in parallel with C"
    linear_part = "itself (linear)"
    states = ("V1", "V2")

    @staticmethod
    def equations(x, q, p, recoil):
        px = recoil(x[0])
        q2 = (px - x[1] / p["C2"]) / p["R2"]
        return ca.vertcat(q - q2, q2), px

    @staticmethod
    def rest(dp, v, volume):
        return [volume(dp), v["C2"] * _ML * dp]

    @staticmethod
    def compliance(v):
        return (v["C"] + v["C2"]) * _ML


# ============================================================================ effects
class Effect(Component):
    """A physical effect added on top of a base model."""


class rohrer_resistance(Effect):
    """Flow-dependent (Rohrer) airway resistance ``ΔP = K1·Q + K2·Q·|Q|``.

    Laminar (K1) plus turbulent / orifice (K2) pressure drop across the airway; test-lung resistors are
    orifices, so K2 dominates on a QuickLung. Replaces the base's airway resistance R (K1 plays its
    role; R is not a parameter of the combined model). The limit K2 = 0, K1 = R is the plain model.

    Linear part: linearised at zero flow the resistance is K1 (``dΔP/dQ = K1 + 2 K2 |Q|``).
    """

    name = "rohrer_resistance"
    param_names = ("K1", "K2")
    slot = "airway_resistance"
    replaces = ("R",)
    linear = False
    physics = "ΔP_aw = K1·Q_aw + K2·Q_aw·|Q_aw|"
    linear_part = "K1 (the slope at zero flow); at flow Q0 the small-signal resistance is K1 + 2 K2 |Q0|"

    @staticmethod
    def coefficients(p: dict):
        """``(k1, k2)`` of ``ΔP = k1 Q + k2 Q|Q|`` from the symbolic parameters (internal units)."""
        return p["K1"], p["K2"]

    @staticmethod
    def regressors(sig):
        return {"K1": sig["Q"], "K2": sig["Q"] * np.abs(sig["Q"])}


class nonlinear_elastance(Effect):
    """Volume-dependent elastance ``E(V) = E1 + E2·V`` (overdistension when E2 > 0, recruitment < 0).

    The elastic recoil pressure of the (static) compliance becomes ``P_el = E1·V + E2·V·|V|`` with
    E1 = 1/C (the volume V above FRC is positive in normal breathing, where this is ``E1 V + E2 V²``;
    the ``|V|`` keeps the recoil odd so that the static characteristic stays invertible below FRC).

    Linear part: at zero volume above FRC the elastance is E1 = 1/C; at volume V0 it is E1 + 2 E2 |V0|.
    """

    name = "nonlinear_elastance"
    param_names = ("E2",)
    slot = "elastance"
    applies_to = ("single_compartment", "viscoelastic")
    linear = False
    physics = "P_el = E1·V + E2·V·|V|, E1 = 1/C"
    linear_part = "E1 = 1/C (at V = 0); E1 + 2 E2 |V0| at volume V0"

    @staticmethod
    def recoil(V, E1, p):
        """Elastic recoil pressure (cmH2O) of volume V (L), CasADi or numpy."""
        return E1 * V + p["E2"] * V * ca.fabs(V)

    @staticmethod
    def volume(dp, E1, E2):
        """Inverse of :meth:`recoil` (numpy): volume (L) at recoil pressure ``dp`` (cmH2O)."""
        dp = np.asarray(dp, dtype=float)
        disc = np.maximum(E1 * E1 + 4.0 * E2 * np.abs(dp), 0.0)
        return 2.0 * dp / (E1 + np.sqrt(disc))

    @staticmethod
    def regressors(sig):
        return {"E2": sig["V"] * np.abs(sig["V"])}


class inertance(Effect):
    """Inertance of the gas column ``ΔP = I·dQ/dt`` (airway plus tubing; adults ≈ 0.01 cmH2O·s²/L).

    With a :class:`circuit_compliance` the airway flow is a state and ``I dQ_aw/dt = P_c - P_x - ΔP_R``
    is exact. Without it the pressure drop uses the derivative of the measured (flow-driven) or valve
    (command-driven) flow: ``P = ... + I dQ/dt`` — exact without a leak; with a leak it neglects the
    inertia of the leak flow (``I G dP/dt``). The flow -> pressure impedance is then improper
    (``Z = R + I s + 1/(C s)``): :meth:`LungModel.to_tf` returns it, :meth:`LungModel.to_ss` cannot.

    Linear part: itself (linear).
    """

    name = "inertance"
    param_names = ("I",)
    slot = "inertance"
    physics = "ΔP = I·dQ/dt"
    linear_part = "itself (linear)"

    @staticmethod
    def regressors(sig):
        return {"I": sig["Qdot"]}


class viscoelastic(Effect, Tissue):
    """Viscoelastic tissue (Kelvin body): a Maxwell element R2–C2 in parallel with the static compliance.

    The flow through the airway splits into the static compliance C (volume V1) and the series
    R2–C2 branch (volume V2, flow ``(V1/C - V2/C2)/R2``): stress relaxation after an end-inspiratory
    occlusion with time constant ``R2 C2 C/(C + C2)``, frequency-dependent resistance and elastance.
    Tissue impedance ``1 / (C s + 1/(R2 + 1/(C2 s)))``. Jonson et al. 1993 (humans): R2 ≈ 3.7
    cmH2O·s/L, C2 ≈ 230 mL/cmH2O (τ ≈ 0.8 s); the defaults here are sized for a test lung.

    Linear part: itself (linear). The vanishing limit is C2 -> 0 (or R2 -> inf).
    """

    name = "viscoelastic"
    param_names = ("R2", "C2")
    slot = "tissue"
    applies_to = ("single_compartment",)
    defaults = {"R2": 10.0, "C2": 10.0}
    physics = "Q_aw = dV1/dt + dV2/dt, dV2/dt = (V1/C - V2/C2)/R2, P_x = V1/C"
    linear_part = "itself (linear)"
    states = viscoelastic_lung.states
    equations = staticmethod(viscoelastic_lung.equations)
    rest = staticmethod(viscoelastic_lung.rest)

    @staticmethod
    def compliance(v):
        return (v["C"] + v["C2"]) * _ML


class circuit_compliance(Effect):
    """Compliance of the breathing circuit between the pressure sensor and the airway resistance.

    Tubing and humidifier store gas: ``Ct dP/dt = Q - Q_leak - Q_aw`` where P, the circuit pressure, is
    what the sensor reads (a state). A flow step then gives no instantaneous pressure jump (the R·Q step
    of the plain model is smoothed with time constant ``R·Ct·C/(C + Ct)``), and part of the delivered
    volume never reaches the lung. A few mL/cmH2O in adult circuits. The vanishing limit is Ct -> 0.

    Linear part: itself (linear).
    """

    name = "circuit_compliance"
    param_names = ("Ct",)
    slot = "circuit"
    physics = "Ct·dP/dt = Q - Q_leak - Q_aw"
    linear_part = "itself (linear)"


class leak(Effect):
    """Leak at the airway opening ``Q_leak = G·P`` (P gauge pressure; ISO test leaks 3–10 L/min).

    The lung receives ``Q - G P``: at constant inflow Q0 the pressure settles at ``Q0/G`` instead of
    rising without bound, and the pressure decays during a pause. The model is affine: at rest at P0
    the ventilator must supply ``G·P0`` (the linear part is about that flow).

    Linear part: itself (affine; :meth:`LungModel.to_ss` is in deviations about the rest flow G·P0).
    Regression form: with V the integral of the measured flow, ``P = P0 + R Q + E V - (R G) P -
    (E G) ∫P dt`` is linear in (P0, R, E, R G, E G).
    """

    name = "leak"
    param_names = ("G",)
    slot = "leak"
    physics = "Q_leak = G·P"
    linear_part = "itself (affine, about the rest flow G·P0)"

    @staticmethod
    def regressors(sig):
        return {"RG": -sig["P"], "EG": -sig["intP"]}


class sensor_delay(Effect):
    """Pure delay of the measured pressure (transport in the sensing line, filtering, sampling).

    ``P_meas(t) = P(t - delay)``. Exact in discrete time: a shift by ``delay/dt`` samples (a fractional
    remainder interpolates linearly between the two neighbouring samples). In continuous time,
    :meth:`LungModel.to_ss` uses a Padé approximation (``control.pade``). It only changes what is
    *measured*: the exhalation path and the lung see the true pressure.

    Linear part: ``exp(-s·delay)`` (Padé in continuous time).
    """

    name = "sensor_delay"
    param_names = ("delay",)
    slot = "sensor"
    physics = "P_meas(t) = P(t - delay)"
    linear_part = "exp(-s·delay), Padé in continuous time, exact shift in discrete time"


# ============================================================================ registry
#: base model name -> class
BASES: dict[str, type[Base]] = {c.name: c for c in (
    single_compartment, parallel_two_compartment, series_two_compartment, viscoelastic_lung)}
#: effect name -> class
EFFECTS: dict[str, type[Effect]] = {c.name: c for c in (
    rohrer_resistance, nonlinear_elastance, inertance, viscoelastic, circuit_compliance, leak,
    sensor_delay)}


def effect_class(name: str) -> type[Effect]:
    """The effect class registered under ``name`` (ModelError listing the valid names otherwise)."""
    try:
        return EFFECTS[name]
    except KeyError:
        raise ModelError(f"unknown effect {name!r}; valid effects: {', '.join(EFFECTS)}") from None


def base_class(name: str) -> type[Base]:
    """The base model class registered under ``name`` (ModelError listing the valid names otherwise)."""
    try:
        return BASES[name]
    except KeyError:
        raise ModelError(f"unknown base model {name!r}; valid base models: {', '.join(BASES)}") from None


def parse_chain(chain: str) -> tuple[str, list[str]]:
    """Split ``base+effect+effect`` into ``(base name, [effect names])``, validating every name.

    The first token is a base model; a chain that starts with an effect name is read as
    ``single_compartment+...``. Whitespace around tokens is ignored.
    """
    if not isinstance(chain, str) or not chain.strip():
        raise ModelError(f"model chain must be a non-empty string like 'single_compartment+leak', not {chain!r}")
    tokens = [t.strip() for t in chain.split("+")]
    if any(not t for t in tokens):
        raise ModelError(f"model chain {chain!r} has an empty name between '+' signs")
    if tokens[0] in BASES:
        base, rest = tokens[0], tokens[1:]
    elif tokens[0] in EFFECTS:
        base, rest = "single_compartment", tokens
    else:
        raise ModelError(f"model chain {chain!r}: unknown name {tokens[0]!r}; it must start with a base "
                         f"model ({', '.join(BASES)}) or an effect ({', '.join(EFFECTS)})")
    for t in rest:
        if t in BASES and t not in EFFECTS:
            raise ModelError(f"model chain {chain!r}: {t!r} is a base model and can only come first")
        effect_class(t)
    return base, rest


# ============================================================================ equivalences
def viscoelastic_impedance_coefficients(R, C, R2, C2):
    """``(R_inf, A, B, p)`` of ``Z(s) = R_inf + A/s + B/(s + p)`` for the viscoelastic lung.

    User units in (C, C2 in mL/cmH2O); A in cmH2O/L, B in cmH2O/L/s, p in 1/s.
    """
    c1, c2 = C * _ML, C2 * _ML
    cs = c1 + c2
    return R, 1.0 / cs, c2 / (c1 * cs), cs / (c1 * R2 * c2)


def parallel_impedance_coefficients(R, R1, C1, R2, C2):
    """``(R_inf, A, B, p)`` of ``Z(s) = R_inf + A/s + B/(s + p)`` for the parallel two-compartment lung."""
    c1, c2 = C1 * _ML, C2 * _ML
    t1, t2 = R1 * c1, R2 * c2
    k = c1 * t2 + c2 * t1
    p = (c1 + c2) / k
    r_inf = R + R1 * R2 / (R1 + R2)
    B = (1.0 - p * t1) * (1.0 - p * t2) / (-p * k)
    return r_inf, 1.0 / (c1 + c2), B, p


def parallel_to_viscoelastic(R, R1, C1, R2, C2) -> dict:
    """Parameters (user units) of the viscoelastic lung with the same flow -> pressure impedance as a
    parallel two-compartment lung (R common airway, Ri–Ci branches).

    Both impedances have the form ``R_inf + A/s + B/(s + p)``; matching the four coefficients gives
    ``R = R_inf``, ``C + C2 = 1/A``, ``C2/C = B/A``, ``R2 = (C + C2)/(C C2 p)``. Airway-opening data
    therefore cannot tell the two models apart.
    """
    r_inf, A, B, p = parallel_impedance_coefficients(R, R1, C1, R2, C2)
    cs = 1.0 / A
    c1 = cs / (1.0 + B / A)
    c2 = cs - c1
    return {"R": r_inf, "C": c1 / _ML, "R2": cs / (c1 * c2 * p), "C2": c2 / _ML}
