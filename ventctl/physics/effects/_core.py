"""The component protocol every base model and effect implements, its parameters, and the registry.

A component is one class in one module of :mod:`ventctl.physics.effects`. It owns everything about
itself: its parameters (:class:`Param`: unit, bounds, default, meaning), its contribution to the
equations through the **ports** of the one topology (see :mod:`ventctl.physics.effects`), its
least-squares regressors where it is linear in its parameters, its start values from data
(:meth:`Component.guess`), its vanishing limit, its residual signature, its plausibility rules and its
one-sentence meaning. Defining a subclass with a ``name`` registers it (``__init_subclass__``);
:mod:`ventctl.physics.effects` imports every module of the package, so a new file is a new effect.

Ports (CasADi expressions in internal units; ``p`` maps parameter names to symbols or numbers; a
component returns None from the ports it does not use):

- :meth:`Component.resistance` ``(k1, k2)`` of the airway drop ``k1 q + k2 q|q|`` (an effect that
  returns it replaces the base's);
- :meth:`Component.outflow_ratio` a factor on that drop for outflow (``q < 0``): a direction-dependent
  airway resistance;
- :meth:`Component.recoil_extra` a term added to the elastic recoil ``V/C`` of the static compliance;
- :meth:`Component.shunt` a flow from the sensor node to atmosphere at node pressure P (leaks);
- :meth:`Component.node_compliance` a compliance at the sensor node (P becomes a state);
- :meth:`Component.series_inertance` an inertance in series with the airway;
- :meth:`Component.output_delay` a pure delay of the measured pressure (s, numeric);
- tissue components (:class:`Tissue`) define the states behind the airway.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from types import MappingProxyType
from typing import ClassVar

import numpy as np

from ventctl.errors import ModelError
from ventctl.units import ML_PER_L
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")

#: internal (L/cmH2O) per user (mL/cmH2O) compliance unit
ML = 1.0 / ML_PER_L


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

    def with_default(self, default: float) -> "Param":
        return replace(self, default=float(default))


#: every parameter name of the catalogue (user units), filled as components register
PARAMS: dict[str, Param] = {}
#: base model name -> class, effect name -> class (filled as components register)
BASES: dict[str, type] = {}
EFFECTS: dict[str, type] = {}


def _register(cls) -> None:
    table = BASES if cls.kind == "base" else EFFECTS
    old = table.get(cls.name)
    if old is not None and old is not cls and old.__qualname__ != cls.__qualname__:
        # a re-definition of the same class (a reload, a notebook cell, a documentation block) replaces it
        raise TypeError(f"{cls.kind} name {cls.name!r} registered twice ({table[cls.name].__name__}, {cls.__name__})")
    for p in cls.params:
        known = PARAMS.get(p.name)
        if known is not None and replace(known, default=p.default) != p:
            raise TypeError(f"{cls.__name__}: parameter {p.name} differs from its earlier definition {known}")
        PARAMS.setdefault(p.name, p)
    table[cls.name] = cls


@dataclass(frozen=True)
class FitData:
    """What :meth:`Component.guess` and :meth:`Component.plausibility` may use of the recording.

    Attributes
    ----------
    dt, duration : float
        Sample period and record length, s.
    volume_range : (float, float)
        Lowest and highest volume above the breath start, L (integral of the flow).
    shift_s : float
        Sensor delay (s) that the whole-sample scan of the linear stage found (0 without a scan).
    R, C : float
        The linear stage's single-compartment resistance (cmH2O/(L/s); K1 with a Rohrer resistance)
        and compliance (mL/cmH2O): the scale of the start values of the other components.
    """

    dt: float
    duration: float
    volume_range: tuple = (0.0, 0.0)
    shift_s: float = 0.0
    R: float = float("nan")
    C: float = float("nan")
    #: mean pressure over inspiration, cmH2O, and inspired volume per breath, L (median over breaths):
    #: the scale of a leak's share of the tidal volume (nan when unknown)
    p_insp: float = float("nan")
    v_insp: float = float("nan")
    t_insp: float = float("nan")


@dataclass(frozen=True)
class NearEquivalence:
    """A structural near-equivalence between two effects, declared on the effect that contains the other
    as a limit (or re-parametrisation) of its parameters.

    Attributes
    ----------
    other : str
        The effect it mimics in this regime.
    regime : str
        When (in the declaring effect's parameters), one sentence.
    mapping : str
        How the declaring effect's parameters map onto the other's.
    experiment : str
        The measurement that separates them.
    test : callable
        ``test(params, data) -> bool``: True when fitted values (user units, :class:`FitData`) sit in
        the regime.
    """

    other: str
    regime: str
    mapping: str
    experiment: str
    test: object

    def holds(self, params: dict, data: "FitData") -> bool:
        try:
            return bool(self.test(params, data))
        except (KeyError, ZeroDivisionError, ValueError):
            return False


class _ParamNames:
    """``param_names``: the names of ``params``, on the class and on instances."""

    def __get__(self, obj, cls):
        return tuple(p.name for p in cls.params)


class Component:
    """A piece of a lung model: its parameters (unit, bounds, default), their values and its physics.

    Instantiate with keyword values in user units, e.g. ``Leak(G=0.02)``; omitted ones take the
    default. Instances are immutable. A subclass that sets ``name`` is registered.
    """

    #: chain name (``single_compartment``, ``rohrer_resistance``, ...)
    name: ClassVar[str] = ""
    #: "base" or "effect"
    kind: ClassVar[str] = "effect"
    params: ClassVar[tuple[Param, ...]] = ()
    param_names = _ParamNames()
    #: the place of the topology it fills; a chain fills each slot at most once
    slot: ClassVar[str] = ""
    #: base parameters that this component takes over (Rohrer's K1 replaces R)
    replaces: ClassVar[tuple[str, ...]] = ()
    #: base models this effect can be added to (empty = all)
    applies_to: ClassVar[tuple[str, ...]] = ()
    #: equations in one line, and what the linear part (``to_ss``) makes of it
    physics: ClassVar[str] = ""
    linear_part: ClassVar[str] = ""
    #: one sentence of physical meaning (diagnosis reports)
    meaning: ClassVar[str] = ""
    #: True when the component's equations are linear (affine) in the states and flow
    linear: ClassVar[bool] = True
    #: parameter values (user units) at which the component reduces exactly to the model without it
    vanishing: ClassVar[dict] = {}
    #: nearly vanishing values inside the bounds and easy to integrate: the restart point of a refit
    near_vanishing: ClassVar[dict] = {}
    #: the regressors (:meth:`regressors`) determine the parameters exactly (no nonlinear stage needed)
    exact_regression: ClassVar[bool] = False
    #: components that airway-opening data cannot tell from this one (the same answer in a diagnosis)
    equivalent_to: ClassVar[tuple[str, ...]] = ()
    #: effects that this one reduces to in a regime of its parameters (:class:`NearEquivalence`): the
    #: diagnosis reports them as ``ambiguous_with`` when the data cannot separate the two
    near_equivalent: ClassVar[tuple] = ()
    #: longest sensor delay (s) the linear stage scans in whole samples for this component (None: no scan)
    delay_scan_max_s: ClassVar[float | None] = None

    def __init_subclass__(cls, **kw):
        super().__init_subclass__(**kw)
        if cls.__dict__.get("name"):
            _register(cls)

    def __init__(self, **values):
        names = self.param_names
        unknown = sorted(set(values) - set(names))
        if unknown:
            raise ModelError(f"{self.name}: unknown parameter(s) {', '.join(unknown)}; valid: "
                             f"{', '.join(names) or 'none'}")
        self._values = MappingProxyType({p.name: p.check(values.get(p.name, p.default), self.name)
                                         for p in self.params})

    # ------------------------------------------------------------ parameters
    @classmethod
    def parameters(cls) -> tuple[Param, ...]:
        """The component's parameters (with this component's defaults)."""
        return tuple(cls.params)

    @classmethod
    def param(cls, name: str) -> Param:
        for p in cls.params:
            if p.name == name:
                return p
        raise ModelError(f"{cls.name}: no parameter {name!r}; valid: {', '.join(cls.param_names)}")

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
        return f"{type(self).__name__}({args})"

    # ------------------------------------------------------------ ports of the topology (CasADi)
    @staticmethod
    def resistance(p):
        """``(k1, k2)`` of the airway pressure drop ``k1 q + k2 q|q|`` (None: not this component's)."""
        return None

    @staticmethod
    def outflow_ratio(p):
        """Factor (> 0, dimensionless) on the airway drop ``k1 q + k2 q|q|`` when the airway flow is
        outward (``q < 0``, expiration); the inflow drop is unchanged (None: the same both ways)."""
        return None

    @staticmethod
    def recoil_extra(V, p):
        """Term added to the elastic recoil ``V/C`` of the static compliance, cmH2O (None: none)."""
        return None

    @staticmethod
    def recoil_volume(dp, E1, values):
        """Inverse of the recoil with this component's ``recoil_extra`` (numpy): volume (L) at recoil
        pressure ``dp`` (cmH2O) for ``E1 = 1/C`` (cmH2O/L) and user-unit ``values``; nan where the
        recoil does not reach ``dp`` on its rising branch. Required with ``recoil_extra``."""
        return None

    @staticmethod
    def shunt(P, p):
        """Flow (L/s) leaving the sensor node to atmosphere at node pressure P, cmH2O (None: none)."""
        return None

    @staticmethod
    def node_compliance(p):
        """Compliance at the sensor node, L/cmH2O (None: none; with one, P is a state)."""
        return None

    @staticmethod
    def series_inertance(p):
        """Inertance in series with the airway, cmH2O·s²/L (None: none)."""
        return None

    @staticmethod
    def output_delay(values) -> float:
        """Pure delay of the measured pressure, s (numeric, user-unit ``values``)."""
        return 0.0

    @classmethod
    def from_labels(cls, params: dict) -> dict:
        """The model's parameters (user units) when this component joins a lung described by a base's
        labelled values (a QuickLung's R and C): ``params`` holds the labels and any values the user
        gave; the component replaces what it takes over and fills what it needs. Default: unchanged."""
        return params

    # ------------------------------------------------------------ identification
    @staticmethod
    def regressors(sig: dict) -> dict | None:
        """Columns of the pressure equation that are linear in this component's coefficients.

        ``sig`` holds numpy arrays: ``Q`` (flow into the airway, L/s), ``V`` (volume, L, integral of
        Q), ``Qdot`` (L/s², :func:`ventctl.physics.lung.flow_derivative`), ``P`` (airway pressure,
        cmH2O), ``intP`` (integral of P, cmH2O·s) and ``integral`` (a function: the integral of any
        signal since each breath's start, held like V). Returns ``{coefficient name: column}`` in internal
        units, or None when the component has no regression form.
        """
        return None

    @classmethod
    def coefficient_bounds(cls) -> dict:
        """Bounds ``{coefficient: (lower, upper)}`` of the regression coefficients (default: the
        parameters' own bounds for coefficients named like a parameter)."""
        return {p.name: (p.lower, p.upper) for p in cls.params}

    @classmethod
    def from_regression(cls, coef: dict, stderr: dict) -> tuple[dict, dict]:
        """Parameter values and standard errors (user units) from the regression coefficients of the
        whole model (``coef`` holds every component's, ``E`` is the base's elastance, cmH2O/L)."""
        own = [n for n in cls.param_names if n in coef]
        return {n: float(coef[n]) for n in own}, {n: float(stderr[n]) for n in own}

    @classmethod
    def guess(cls, start: dict, data: FitData) -> dict:
        """Start values (user units) of the nonlinear stage for this component's parameters, given the
        current ``start`` of the whole model (stage 1's values where it gave them); like lmfit's
        ``Model.guess``. Default: what is already in ``start``."""
        return {}

    @classmethod
    def plausibility(cls, params: dict, model, data: FitData) -> list[str]:
        """Reasons why fitted values (user units) are not physically plausible (empty: plausible)."""
        return []

    @staticmethod
    def signature(sig: dict) -> np.ndarray | None:
        """The shape (one value per sample) this effect adds to the base model's residual.

        ``sig``: ``Q``, ``V``, ``P``, ``Qdot``, ``prediction`` (the base fit, cmH2O), ``dt``,
        ``breath_index``, ``breath_starts``. None: no signature.
        """
        return None


class Tissue:
    """Mixin of the components that define the states behind the airway (bases and ``viscoelastic``).

    ``equations(x, q, p, recoil)`` returns ``(dx/dt, P_x)``: the state derivative and the pressure at
    the tissue node behind the airway resistance, above P0, for airway flow q (CasADi, internal units;
    P_x must be affine in q). ``recoil(V)`` is the elastic recoil of the (static) compliance. ``rest(dp,
    v, volume)`` gives the states at rest with every compartment at ``dp`` above P0 (numpy, vectorised;
    ``volume(dp)`` inverts ``recoil``). ``compliance(v)`` is the static compliance (L/cmH2O) at rest.
    """

    states: ClassVar[tuple[str, ...]] = ()
    #: the static compliance whose recoil ``recoil_extra`` changes is named C (False for two-compliance bases)
    has_static_compliance: ClassVar[bool] = True


class Base(Component, Tissue):
    """A compartment structure: airway resistance + tissue (the states behind the airway)."""

    kind: ClassVar[str] = "base"
    slot: ClassVar[str] = "tissue"

    @staticmethod
    def resistance(p):
        return p["R"], 0.0

    @classmethod
    def regression_base(cls) -> type:
        """The base whose regressors give the linear stage's start values (the single compartment
        for the bases that have no regression form of their own)."""
        return cls


class Effect(Component):
    """A physical effect added on top of a base model."""

    kind: ClassVar[str] = "effect"


def effect_class(name: str) -> type:
    """The effect class registered under ``name`` (ModelError listing the valid names otherwise)."""
    try:
        return EFFECTS[name]
    except KeyError:
        raise ModelError(f"unknown effect {name!r}; valid effects: {', '.join(EFFECTS)}") from None


def base_class(name: str) -> type:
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


def q_solve(d, k1, k2):
    """Flow q with ``k1 q + k2 q|q| = d`` (k1 > 0, k2 >= 0), stable for k2 -> 0 (CasADi or numpy)."""
    return 2.0 * d / (k1 + ca.sqrt(k1 * k1 + 4.0 * k2 * ca.fabs(d)))
