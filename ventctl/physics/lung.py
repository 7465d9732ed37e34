"""Lung models: a base compartment structure plus physical effects, as CasADi equations and
python-control systems.

:class:`LungModel` assembles the pieces of :mod:`ventctl.physics.effects` in one fixed topology (see
there). Its **flow-driven form** is written once, symbolically, in CasADi::

    dx/dt = f(x, Q, dQ/dt)        P = h(x, Q, dQ/dt)

with x the states (compartment volumes in L, the circuit pressure in cmH2O, the airway flow in L/s),
Q the flow delivered by the ventilator (L/s, what a flow sensor at the ventilator measures) and P the
airway pressure at the sensor (cmH2O, absolute gauge, before the sensor delay). ``dQ/dt`` only enters
with an inertance and no circuit compliance. The same expressions give simulation
(:mod:`ventctl.sim.openloop`), exact Jacobians (:meth:`LungModel.linearize`, :mod:`ventctl.physics.plant`)
and fitting.

The **linear part** (:meth:`LungModel.to_ss`, :meth:`LungModel.to_tf`) is the exact Jacobian at rest:
every compartment at P0 (zero volume above FRC), zero airway flow, the ventilator supplying only the leak
flow ``G·P0``. Input is the flow deviation from that rest flow, output ``P - P0``. For linear effects
this is the model itself; Rohrer contributes K1 (its slope at zero flow) and the nonlinear elastance E1 =
1/C (its slope at zero volume); :meth:`LungModel.linearize` gives the Jacobian anywhere else. The
sensor delay is a Padé approximation in continuous time and an exact sample shift in discrete time
(:meth:`LungModel.c2d`).
"""

from __future__ import annotations

import functools
import sys
from dataclasses import dataclass
from types import MappingProxyType

import numpy as np

from ventctl.casadi_store import source_key, stored
from ventctl.errors import ModelError
from ventctl.lazy import lazy_module
from ventctl.replay import FLOW_SAMPLINGS
from ventctl.physics import effects as fx
from ventctl.sim.delay import delay_split
from ventctl.units import compliance_to_internal

ca = lazy_module("casadi")
control = lazy_module("control")

#: default order of the Padé approximation of the sensor delay in continuous time
PADE_ORDER_DEFAULT = 3
#: Newton iterations that solve the flow/pressure loop of the exhalation path (converges quadratically;
#: exact after one for a linear or circuit-compliance model)
N_NEWTON = 8
#: RK4 sub-step size target: |lambda_max| * h (fastest mode times sub-step), dimensionless
RK4_RHO_H = 0.25


#: :func:`constant_for_derivatives` splits a value into two parts of this many bits each
_SPLIT_BITS = 26


def constant_for_derivatives(v):
    """``v`` (a CasADi SX expression) with every derivative zero, its value kept to 2⁻⁵² (absolute below 1,
    relative above; for |v| < 2²⁶): two floors, whose derivatives CasADi takes as zero (CasADi's own
    ``no_grad`` is for MX graphs only)."""
    k = float(2 ** _SPLIT_BITS)
    hi = ca.floor(v * k) / k
    return hi + ca.floor((v - hi) * (k * k)) / (k * k)


# ============================================================================ symbolic assembly
@dataclass(frozen=True)
class Equations:
    """CasADi functions of one model structure (parameters are an input, internal units).

    Attributes
    ----------
    param_names, state_names : tuple of str
    f : casadi.Function
        ``f(x, Q, Qdot, p) -> dx/dt``.
    h : casadi.Function
        ``h(x, Q, Qdot, p) -> P`` (airway pressure at the sensor, cmH2O, undelayed).
    q_aw : casadi.Function
        ``q_aw(x, Q, Qdot, p) -> airway flow`` (into the lung, L/s).
    jac : casadi.Function
        ``jac(x, Q, Qdot, p) -> (df/dx, df/dQ, dh/dx, dh/dQ, dh/dQdot)``.
    f_cmd, h_cmd, q_cmd : casadi.Function
        Command-driven form, ``(x, Q_valve, g, PEEP, Qdot, p) -> ...``: the flow at the sensor is
        ``Q = Q_valve - g (P - PEEP)`` (g = u_out / r_exhale, L/s/cmH2O), solved by Newton (assembled
        on first use: a flow-driven fit never needs it).
    resistance : casadi.Function
        ``resistance(p) -> (k1, k2)``: the airway pressure drop ``k1 q + k2 q|q|`` including the
        tissue's instantaneous resistance.
    improper : bool
        The output depends on dQ/dt (inertance without circuit compliance).
    shunt : casadi.Function
        ``shunt(P, p) -> Q_shunt``: the flow (L/s) the leaks take from the sensor node at pressure P.
    drop : casadi.Function
        ``drop(q, p) -> ΔP``: the airway pressure drop (cmH2O) at airway flow q (L/s), in both directions
        (``resistance``'s for inflow, times the outflow ratio for q < 0).
    circuit : bool
        The sensor sits on a circuit compliance (the pressure is a state).
    """

    param_names: tuple
    state_names: tuple
    f: ca.Function
    h: ca.Function
    q_aw: ca.Function
    jac: ca.Function
    resistance: ca.Function
    improper: bool
    shunt: ca.Function
    drop: ca.Function
    circuit: bool

    @functools.cached_property
    def _command(self) -> tuple:
        return _command_form(self.f, self.h, self.circuit)

    f_cmd = property(lambda self: self._command[0])
    h_cmd = property(lambda self: self._command[1])
    q_cmd = property(lambda self: self._command[2])


def _components(base_name: str, effect_names: tuple[str, ...]):
    base = fx.base_class(base_name)
    effs = [fx.effect_class(n) for n in effect_names]
    replaced = {r for e in effs for r in e.replaces}
    names = [n for n in base.param_names if n not in replaced] + [n for e in effs for n in e.param_names]
    return base, effs, tuple(names)


def _port(comps, port: str, *args):
    """Contributions of the components to one port of the topology (None where they have none)."""
    return [v for v in (getattr(c, port)(*args) for c in comps) if v is not None]


def structure_sources(base_name: str, effect_names: tuple[str, ...]) -> tuple:
    """The code a structure's equations are built from: this module, the components' framework and
    units, and each component's own module (a user's effect included)."""
    base, effs, _ = _components(base_name, effect_names)
    return (sys.modules[__name__], fx.Component, compliance_to_internal, base, *effs)


@functools.lru_cache(maxsize=256)
def equations(base_name: str, effect_names: tuple[str, ...]) -> Equations:
    """The CasADi equations of a structure (:func:`assemble_equations`), cached in process and in
    :mod:`ventctl.casadi_store` (a fresh process loads them instead of assembling them again)."""
    key = source_key(*structure_sources(base_name, effect_names), detail=repr((base_name, effect_names)))
    fields = Equations.__dataclass_fields__

    def build():
        eq = assemble_equations(base_name, effect_names)
        return {n: getattr(eq, n) for n in fields}
    d = stored("equations", key, build)
    return Equations(**{n: d[n] if isinstance(d[n], (bool, ca.Function)) else tuple(d[n]) for n in fields})


def assemble_equations(base_name: str, effect_names: tuple[str, ...]) -> Equations:
    """Assemble the CasADi equations of a structure (parameters are symbolic inputs).

    The components fill the ports of the one topology (:mod:`ventctl.physics.effects`): the airway
    resistance of the last component that gives one (an effect replaces the base's), the recoil
    ``V/C`` plus every ``recoil_extra``, the product of the ``outflow_ratio`` factors (the drop of an
    outward flow), the sum of the shunt flows (leaks), of the node compliances and
    of the series inertances, and the states of the tissue component.
    """
    base, effs, names = _components(base_name, effect_names)
    comps = [base] + effs
    P = {n: ca.SX.sym(n) for n in names}
    pvec = ca.vertcat(*[P[n] for n in names])
    tissue = next((e for e in effs if issubclass(e, fx.Tissue)), base)
    k1, k2 = next(r for r in (c.resistance(P) for c in reversed(comps)) if r is not None)

    def recoil(V):
        return sum(_port(comps, "recoil_extra", V, P), V / P["C"] if "C" in P else 0.0)
    pn = ca.SX.sym("P_node")
    shunt_expr = sum(_port(comps, "shunt", pn, P), ca.SX(0.0))
    shunt = ca.Function("shunt", [pn, pvec], [shunt_expr], ["P", "p"], ["Q_shunt"])
    dshunt = ca.Function("dshunt", [pn, pvec], [ca.jacobian(shunt_expr, pn)])
    shunt_affine = not ca.depends_on(ca.jacobian(shunt_expr, pn), pn)
    cts = _port(comps, "node_compliance", P)
    inerts = _port(comps, "series_inertance", P)
    inert = sum(inerts, ca.SX(0.0))
    P0 = P["P0"]
    circuit = bool(cts)
    inert_state = circuit and bool(inerts)
    nt = len(tissue.states)
    state_names = tuple(tissue.states) + (("P_c",) if circuit else ()) + (("Q_aw",) if inert_state else ())
    x = ca.SX.sym("x", len(state_names))
    q, qd, qs = ca.SX.sym("Q"), ca.SX.sym("Qdot"), ca.SX.sym("q_aw")
    dxt_s, px_s = tissue.equations(x[:nt], qs, P, recoil)
    a_t = ca.jacobian(px_s, qs)               # instantaneous (flow-proportional) part of the tissue
    px0 = ca.substitute(px_s, qs, ca.SX(0.0))
    kk = k1 + a_t
    ratios = _port(comps, "outflow_ratio", P)

    def coefficients(s):
        """``(k1, k2)`` of the airway drop for a flow (or a drop: same sign) s: scaled for outflow."""
        if not ratios:
            return kk, k2
        rho = functools.reduce(lambda a, b: a * b, ratios)
        out = s < 0
        return ca.if_else(out, rho * kk, kk), ca.if_else(out, rho * k2, k2)

    def drop(qa):
        a1, a2 = coefficients(qa)
        return a1 * qa + a2 * qa * ca.fabs(qa)
    if not circuit:
        # P = P0 + px0 + kk q_aw + k2 q_aw|q_aw| + I dQ/dt with q_aw = Q - shunt(P): closed form for an
        # affine shunt s0 + G P (exact), Newton from the shunt's tangent at zero airway flow otherwise
        p_still = P0 + px0 + inert * qd
        G = dshunt(p_still, pvec)
        s0 = shunt(p_still, pvec) - G * p_still
        r = q - s0 - G * p_still
        c1, c2 = coefficients(r)              # the airway flow has the sign of r
        a, b = G * c2, 1.0 + G * c1
        qaw = 2.0 * r / (b + ca.sqrt(b * b + 4.0 * a * ca.fabs(r)))
        def newton(qa):
            pq = p_still + drop(qa)
            res = qa - q + shunt(pq, pvec)
            c1, c2 = coefficients(qa)
            return qa - res / (1.0 + dshunt(pq, pvec) * (c1 + 2.0 * c2 * ca.fabs(qa)))
        if not shunt_affine:
            for _ in range(N_NEWTON):
                qaw = newton(qaw)
            # the iterations carry the value; one more step from that value, held constant, carries the
            # derivative: at the root it is the implicit-function derivative -(∂r/∂θ)/(∂r/∂q_aw), and
            # the sensitivities do not differentiate the N_NEWTON iterations
            qaw = newton(constant_for_derivatives(qaw))
        pout = p_still + drop(qaw)
        dx = ca.substitute(dxt_s, qs, qaw)
    else:
        pc, ct = x[nt], sum(cts)
        if inert_state:
            qaw = x[nt + 1]
            dqaw = (pc - P0 - px0 - drop(qaw)) / inert
        else:
            qaw = fx.q_solve(pc - P0 - px0, *coefficients(pc - P0 - px0))
        dx = ca.vertcat(ca.substitute(dxt_s, qs, qaw), (q - shunt(pc, pvec) - qaw) / ct)
        if inert_state:
            dx = ca.vertcat(dx, dqaw)
        pout = pc
    args = [x, q, qd, pvec]
    f = ca.Function("f", args, [dx], ["x", "Q", "Qdot", "p"], ["dx"])
    h = ca.Function("h", args, [pout], ["x", "Q", "Qdot", "p"], ["P"])
    q_aw = ca.Function("q_aw", args, [qaw])
    jac = ca.Function("jacobians", args, [ca.jacobian(dx, x), ca.jacobian(dx, q), ca.jacobian(pout, x),
                                    ca.jacobian(pout, q), ca.jacobian(pout, qd)])
    resistance = ca.Function("resistance", [pvec], [kk, k2 + 0.0 * P0])
    drop_f = ca.Function("drop", [qs, pvec], [drop(qs)], ["q", "p"], ["dP"])
    improper = (not circuit) and bool(inerts)
    return Equations(names, state_names, f, h, q_aw, jac, resistance, improper, shunt, drop_f, circuit)


def _command_form(f: ca.Function, h: ca.Function, circuit: bool) -> tuple:
    """``(f_cmd, h_cmd, q_cmd)`` of :class:`Equations`: the flow at the sensor ``Q = Qv - g (h(x, Q) -
    PEEP)`` by Newton on the scalar loop (dh/dQ >= 0; exact after one step with a circuit compliance)."""
    x, q, qd, pvec = h.sx_in()
    pout = h(x, q, qd, pvec)
    hq = ca.Function("hq", [x, q, qd, pvec], [pout, ca.jacobian(pout, q)])
    qv, g, peep = ca.SX.sym("Qv"), ca.SX.sym("g"), ca.SX.sym("PEEP")
    Q = qv
    for _ in range(N_NEWTON if not circuit else 1):
        pq, dpq = hq(x, Q, qd, pvec)
        Q = Q - (Q - qv + g * (pq - peep)) / (1.0 + g * dpq)
    cargs = [x, qv, g, peep, qd, pvec]
    return (ca.Function("f_cmd", cargs, [f(x, Q, qd, pvec)]), ca.Function("h_cmd", cargs, [h(x, Q, qd, pvec)]),
            ca.Function("q_cmd", cargs, [Q]))


# ============================================================================ the model
def _as_component(item, kind: str):
    table = fx.BASES if kind == "base" else fx.EFFECTS
    if isinstance(item, fx.Component):
        return item
    if isinstance(item, type) and issubclass(item, fx.Component):
        return item()
    if isinstance(item, str):
        cls = fx.base_class(item) if kind == "base" else fx.effect_class(item)
        return cls()
    raise ModelError(f"{kind} must be a name ({', '.join(table)}) or a component, not {item!r}")


class LungModel:
    """A lung model: a base compartment structure plus physical effects (immutable).

    Parameters
    ----------
    base : str or Base
        ``single_compartment``, ``parallel_two_compartment``, ``series_two_compartment`` or
        ``viscoelastic`` (a name, class or instance of :mod:`ventctl.physics.effects`).
    effects : sequence of str or Effect
        Effects by name, class or instance (``Leak(G=0.02)``); each slot at most once.
    params : dict, optional
        Parameter values in user units (R cmH2O/(L/s), C mL/cmH2O, P0 cmH2O, K1, K2, E2, I, R2, C2,
        Ct, G, delay; see :data:`ventctl.physics.effects.PARAMS`); they override the components' values.
    pade_order : int
        Order of the Padé approximation of ``sensor_delay`` in :meth:`to_ss` / :meth:`to_tf`.

    Raises
    ------
    ModelError
        Unknown names, parameters out of bounds, an effect twice, an effect on a base it does not fit.

    Notes
    -----
    ``model + effect`` returns a new model with the effect added (``model + "leak"``,
    ``model + Leak(G=0.02)``); :meth:`with_params` a new model with changed values. Parameters are
    readable as attributes (``model.R``, ``model.C``, ``model.P0``).
    """

    def __init__(self, base="single_compartment", effects=(), params: dict | None = None, *,
                 pade_order: int = PADE_ORDER_DEFAULT):
        base = _as_component(base, "base")
        effs = [_as_component(e, "effect") for e in effects]
        params = dict(params or {})
        seen: dict[str, str] = {}
        for e in effs:
            if e.slot in seen:
                raise ModelError(f"model {self._chain(base, effs)}: {e.name} fills the '{e.slot}' slot "
                                 f"already taken by {seen[e.slot]}; use each effect at most once")
            seen[e.slot] = e.name
            if e.applies_to and base.name not in e.applies_to:
                raise ModelError(f"model {self._chain(base, effs)}: {e.name} applies only to "
                                 f"{', '.join(e.applies_to)}, not to {base.name}")
        replaced = {r: e.name for e in effs for r in e.replaces}
        owners = {n: c for c in [base] + effs for n in c.param_names if n not in replaced}
        for n in params:
            if n in replaced:
                raise ModelError(f"model {self._chain(base, effs)}: parameter {n} is replaced by "
                                 f"{replaced[n]} (use {', '.join(fx.EFFECTS[replaced[n]].param_names)})")
            if n not in owners:
                raise ModelError(f"model {self._chain(base, effs)}: unknown parameter {n!r}; valid: "
                                 f"{', '.join(owners)}")
        comps = []
        for c in [base] + effs:
            mine = {n: params[n] for n in c.param_names if n in params}
            comps.append(c.replace(**mine) if mine else c)
        self._base, self._effects = comps[0], tuple(comps[1:])
        self._pade_order = int(pade_order)
        _, _, names = _components(self._base.name, self.effect_names)
        vals = {}
        for c in comps:
            vals.update({n: v for n, v in c.values.items() if n in names})
        self._params = MappingProxyType({n: vals[n] for n in names})

    # ------------------------------------------------------------ construction
    @classmethod
    def from_chain(cls, chain: str, params: dict | None = None, **kw) -> "LungModel":
        """Model from a chain string ``single_compartment+rohrer_resistance+leak`` (user-unit params)."""
        base, effs = fx.parse_chain(chain)
        return cls(base, effs, params, **kw)

    @staticmethod
    def _chain(base, effs) -> str:
        return "+".join([base.name] + [e.name for e in effs])

    def __add__(self, effect) -> "LungModel":
        e = _as_component(effect, "effect")
        # parameters the effect takes over are dropped (Rohrer's K1 replaces R)
        params = {k: v for k, v in self._params.items() if k not in e.replaces}
        return LungModel(self._base, self._effects + (e,), params, pade_order=self._pade_order)

    def with_params(self, **values) -> "LungModel":
        """A copy with some parameters changed (user units)."""
        return LungModel(self._base, self._effects, {**self._params, **values}, pade_order=self._pade_order)

    def without(self, effect_name: str) -> "LungModel":
        """A copy without the named effect."""
        effs = [e for e in self._effects if e.name != effect_name]
        if len(effs) == len(self._effects):
            raise ModelError(f"model {self.name} has no effect {effect_name!r}")
        keep = {k: v for k, v in self._params.items() if k not in fx.EFFECTS[effect_name].param_names}
        return LungModel(self._base, effs, keep, pade_order=self._pade_order)

    # ------------------------------------------------------------ description
    @property
    def name(self) -> str:
        """The chain string, e.g. ``single_compartment+rohrer_resistance+leak``."""
        return self._chain(self._base, self._effects)

    @property
    def base(self) -> fx.Base:
        return self._base

    @property
    def effects(self) -> tuple:
        return self._effects

    @property
    def effect_names(self) -> tuple[str, ...]:
        return tuple(e.name for e in self._effects)

    @property
    def params(self):
        """Parameter values, user units (read-only mapping, in model order)."""
        return self._params

    def parameters(self) -> tuple[fx.Param, ...]:
        """The model's parameters (name, unit, bounds, default) in model order."""
        out = {}
        for c in (self._base,) + self._effects:
            for p in c.parameters():
                if p.name in self._params:
                    out[p.name] = p
        return tuple(out[n] for n in self._params)

    def has(self, effect_name: str) -> bool:
        return effect_name in self.effect_names

    def __getattr__(self, item):
        params = self.__dict__.get("_params")
        if params is not None and item in params:
            return params[item]
        raise AttributeError(f"{type(self).__name__} {self.__dict__.get('_base', '')!r} has no attribute {item!r}")

    @property
    def C_L(self) -> float:
        """Static lung compliance at rest, L/cmH2O (C for one compartment, the sum for two)."""
        return self.tissue.compliance(self._params)

    @property
    def tissue(self):
        """The component class that defines the states behind the airway (the base, or an effect such as
        ``viscoelastic`` that takes over the tissue)."""
        return next((type(e) for e in self._effects if isinstance(e, fx.Tissue)), type(self._base))

    @property
    def delay(self) -> float:
        """Delay of the measured pressure, s (0 without a component that delays it)."""
        return float(sum(c.output_delay(self._params) for c in (self._base,) + self._effects))

    @property
    def is_linear(self) -> bool:
        """True when every component is linear (affine) in the states and flow."""
        return all(e.linear for e in self._effects)

    @property
    def equations(self) -> Equations:
        """The CasADi functions of this structure (parameters as input: :meth:`param_vector`)."""
        return equations(self._base.name, self.effect_names)

    @property
    def state_names(self) -> tuple[str, ...]:
        return self.equations.state_names

    def param_vector(self) -> np.ndarray:
        """Parameter values in internal units (compliances in L/cmH2O), model order."""
        scale = {p.name: p.scale for p in self.parameters()}
        return np.array([v * scale[n] for n, v in self._params.items()])

    def __eq__(self, other):
        return isinstance(other, LungModel) and self.name == other.name and dict(self._params) == dict(other._params)

    def __hash__(self):
        return hash((self.name, tuple(self._params.items())))

    def __repr__(self):
        return f"LungModel({self.name!r}, {dict(self._params)})"

    # ------------------------------------------------------------ rest states
    def _internal(self) -> dict:
        """Parameter values in internal units, by name."""
        return dict(zip(self._params, self.param_vector()))

    def state_at_pressure(self, p) -> np.ndarray:
        """Resting states with every compartment at pressure ``p`` (cmH2O), no airway flow; (..., nx).

        For one compartment ``V = C (p - P0)`` (inverting the recoil when a component changes it); the
        circuit pressure is p; the airway flow state (if any) is 0.

        Raises
        ------
        ModelError
            When the model cannot rest at ``p``: the recoil never reaches it on its rising branch (a
            nonlinear elastance with E2 < 0 whose recoil peaks below ``p``).
        """
        p = np.asarray(p, dtype=float)
        v = self._params
        dp = p - v["P0"]
        e1 = 1.0 / compliance_to_internal(v["C"]) if "C" in v else None
        comps = (self._base,) + self._effects
        inverses = [c for c in comps if c.recoil_volume is not fx.Component.recoil_volume]

        def volume(d):
            if e1 is None:
                return d * 0.0
            return inverses[0].recoil_volume(d, e1, v) if inverses else np.asarray(d, dtype=float) / e1
        cols = self.tissue.rest(dp, v, volume)
        if e1 is not None and inverses:
            vol = np.asarray(volume(dp), dtype=float)
            bad = ~np.isfinite(vol)
            if np.any(bad):
                raise ModelError(f"model {self.name}: no resting state at {np.asarray(p)[bad].ravel()[0]:g} cmH2O: "
                                 f"the elastic recoil never reaches it while rising with volume ({self._params})")
        names = self.state_names
        if "P_c" in names:
            cols.append(p * 1.0)
        if "Q_aw" in names:
            cols.append(np.zeros_like(dp))
        return np.stack(np.broadcast_arrays(*cols), axis=-1)

    def state_at_output(self, p, Q=0.0, Q_before=None) -> np.ndarray:
        """States at which the model reads pressure ``p`` (cmH2O) while the ventilator delivers flow ``Q``
        (L/s), quasi-statically: the airway carries ``Q_aw = Q - Q_shunt(p)``, every compartment sits at
        the alveolar pressure ``p`` less the airway drop at ``Q_aw`` (``k1 Q_aw + k2 Q_aw |Q_aw|``, scaled
        by an outflow ratio when ``Q_aw < 0``); (..., nx).

        With a circuit compliance the sensor reads the circuit node, which does not jump with the flow:
        the airway carries the flow that reached the node *before* the instant, ``Q_before`` (L/s, the
        node quasi-steady: its charging current ``Ct dp/dt`` is neglected), ``Q_aw = Q_before -
        Q_shunt(p)``; without it, or where it is NaN, the airway flow is 0 (a breath that starts from
        rest, before the node has passed any flow on). With ``Q = Q_shunt(p)`` this is
        :meth:`state_at_pressure`. Used to start each simulated breath consistently with its first
        measured sample (exact for models without a circuit compliance: ``h(x, Q) = p``).
        """
        p, Q = np.broadcast_arrays(np.asarray(p, dtype=float), np.asarray(Q, dtype=float))
        q_aw = Q - self.rest_flow(p)
        if "P_c" in self.state_names:
            qb = np.broadcast_to(np.nan if Q_before is None else np.asarray(Q_before, dtype=float), p.shape)
            q_aw = np.where(np.isnan(qb), 0.0, qb - self.rest_flow(p))
        drop = np.asarray(self.equations.drop.map(q_aw.size)(q_aw.reshape(1, -1), self.param_vector()),
                          dtype=float).reshape(q_aw.shape)
        x = np.array(self.state_at_pressure(p - drop), dtype=float)
        names = self.state_names
        if "P_c" in names:
            x[..., names.index("P_c")] = p
        if "Q_aw" in names:
            x[..., names.index("Q_aw")] = q_aw
        return x

    def rest_flow(self, p=None):
        """Ventilator flow (L/s) that holds the model at rest at pressure ``p`` (default P0): what the
        leaks take (``G p`` for a linear leak)."""
        p = np.asarray(self._params["P0"] if p is None else p, dtype=float)
        flat = p.reshape(1, -1)
        out = np.asarray(self.equations.shunt.map(flat.shape[1])(flat, self.param_vector())).reshape(p.shape)
        return out if out.ndim else float(out)

    def static_compliance(self) -> float:
        """Total static compliance at rest (lung + circuit), L/cmH2O."""
        internal = self._internal()
        return self.C_L + sum(float(c) for c in _port((self._base,) + self._effects, "node_compliance", internal))

    # ------------------------------------------------------------ numeric evaluation
    def derivative(self, x, Q, Qdot=0.0) -> np.ndarray:
        """State derivative f(x, Q, Qdot) (numpy, one point)."""
        return np.asarray(self.equations.f(x, Q, Qdot, self.param_vector())).ravel()

    def pressure(self, x, Q, Qdot=0.0) -> float:
        """Airway pressure h(x, Q, Qdot), cmH2O, undelayed (one point)."""
        return float(self.equations.h(x, Q, Qdot, self.param_vector()))

    # ------------------------------------------------------------ linear part
    def jacobians(self, x=None, Q=None, Qdot=0.0):
        """Exact Jacobians ``(A, B, C, D, Dqdot)`` of the flow-driven form at (x, Q, Qdot) (default: rest)."""
        x = self.state_at_pressure(self._params["P0"]) if x is None else np.asarray(x, dtype=float)
        Q = float(self.rest_flow()) if Q is None else float(Q)
        out = self.equations.jac(x, Q, Qdot, self.param_vector())
        return tuple(np.atleast_2d(np.asarray(m, dtype=float)) for m in out)

    def _pade(self):
        num, den = control.pade(self.delay, self._pade_order)
        return control.ss(control.tf(num, den))

    def linearize(self, x=None, Q=None, Qdot=0.0, delay: bool = True) -> control.StateSpace:
        """Exact (CasADi) linearisation at state x and flow Q (default: rest at P0 with flow G·P0).

        Input: flow deviation (L/s); output: pressure deviation (cmH2O). With ``delay`` and a
        ``sensor_delay``, a Padé approximation is appended to the output.

        Raises
        ------
        ModelError
            For an improper model (inertance without circuit compliance: ``Z(s)`` grows like ``I s``);
            use :meth:`to_tf`.
        """
        A, B, C, D, Dq = self.jacobians(x, Q, Qdot)
        if self.equations.improper and abs(Dq[0, 0]) > 0.0:
            raise ModelError(f"model {self.name}: the flow -> pressure impedance is improper (inertance "
                             f"I·s without circuit_compliance); use to_tf(), or add circuit_compliance")
        sys = control.ss(A, B, C, D)
        if delay and self.delay > 0.0:
            sys = control.series(sys, self._pade())
        n = sys.nstates
        states = list(self.state_names) + [f"pade{i}" for i in range(n - len(self.state_names))]
        return control.ss(sys.A, sys.B, sys.C, sys.D, states=states, inputs=["Q"], outputs=["P"],
                          name=self.name)

    def to_ss(self) -> control.StateSpace:
        """Linear part as :class:`control.StateSpace`: input Q (L/s, about the rest flow G·P0), output
        P - P0 (cmH2O); the sensor delay as a Padé approximation."""
        return self.linearize()

    def to_tf(self) -> control.TransferFunction:
        """Impedance ``Z(s)`` (cmH2O per L/s) of the linear part; improper (``+ I s``) with an inertance
        and no circuit compliance. Padé for the sensor delay."""
        A, B, C, D, Dq = self.jacobians()
        z = control.tf(control.ss(A, B, C, D))
        if abs(Dq[0, 0]) > 0.0:
            z = z + control.tf([Dq[0, 0], 0.0], [1.0])
        if self.delay > 0.0:
            z = z * control.tf(*control.pade(self.delay, self._pade_order))
        num, den = (_clean(np.asarray(c[0][0], dtype=float)) for c in (z.num, z.den))
        return control.tf(num, den, inputs="Q", outputs="P", name=self.name)

    def c2d(self, dt: float, method: str = "zoh") -> control.StateSpace:
        """Discrete linear part with sample time ``dt`` (s): ``control.c2d`` of the delay-free part and an
        exact delay chain (``delay/dt`` samples; a fractional remainder interpolates linearly)."""
        sysd = control.c2d(self.linearize(delay=False), dt, method=method)
        if self.delay > 0.0:
            sysd = control.series(sysd, control.ss(delay_tf(self.delay, dt)))
        return control.ss(sysd.A, sysd.B, sysd.C, sysd.D, dt, inputs=["Q"], outputs=["P"], name=self.name)

    # ------------------------------------------------------------ integration
    def substeps(self, dt: float, g: float = 0.0) -> int:
        """RK4 sub-steps per sample period ``dt`` so that ``|lambda_max| h <= RK4_RHO_H`` at rest
        (``g`` = exhalation conductance, L/s/cmH2O, for the command-driven form)."""
        A, B, C, D, _ = self.jacobians()
        if g > 0.0:
            k = 1.0 / (1.0 + g * D[0, 0])
            A = A - k * g * B @ C
        rho = float(np.max(np.abs(np.linalg.eigvals(A)))) if A.size else 0.0
        return max(1, int(np.ceil(dt * rho / RK4_RHO_H)))


def _clean(c: np.ndarray, rel: float = 1e-12) -> np.ndarray:
    """Polynomial coefficients with round-off (below ``rel`` times the largest) set to zero."""
    c = c.copy()
    c[np.abs(c) < rel * np.max(np.abs(c))] = 0.0
    return c


def delay_tf(delay: float, dt: float) -> control.TransferFunction:
    """Discrete delay of ``delay`` seconds at sample time ``dt``: ``z^-n ((1-f) + f z^-1)`` with
    ``n + f = delay/dt`` (exact for a whole number of samples)."""
    n, f = delay_split(delay, dt)
    if f == 0.0:
        return control.tf([1.0], [1.0] + [0.0] * n, dt)
    return control.tf([1.0 - f, f], [1.0] + [0.0] * (n + 1), dt)


def flow_derivative(q, dt: float, axis: int = -1, lag: float | None = None) -> np.ndarray:
    """dQ/dt (L/s²) of sampled flows ``q`` (L/s) along ``axis``: the one derivative convention of ventctl.

    The backward difference ``(Q_k - Q_k-1)/dt``, the only one a causal (closed-loop) simulation can
    use, so that the fit, the open-loop and the closed-loop simulators and the regressors agree. The
    first sample takes the slope of the first interval (the record says nothing about what came before).

    ``lag`` (s, :meth:`Replay.valve_lag`): the flow follows a first-order lag of that time constant
    within each sample period (a valve answering a held command), so its slope at the sample, where the
    pressure is read, is the backward difference times ``x e^-x / (1 - e^-x)``, ``x = dt / lag`` (1 for a
    lag long against dt, 0 for a flow that steps at the start of each period and then holds).
    """
    q = np.asarray(q, dtype=float)
    if q.shape[axis] < 2:
        return np.zeros_like(q)
    d = np.diff(q, axis=axis) / dt
    first = np.take(d, [0], axis=axis)
    d = np.concatenate([first, d], axis=axis)
    if lag is None or lag <= 0:
        return d
    x = dt / lag
    return d * (x * np.exp(-x) / -np.expm1(-x))


def flow_rate(replay, q=None) -> np.ndarray:
    """dQ/dt (L/s²) of a replay's flow at its samples, where the pressure is read: the slope an
    inertance sees (:func:`flow_derivative`). A measured flow's is read with the recording's own valve
    dynamics (below); without a measured flow (command-driven replays), the backward difference of
    ``q`` (L/s, the flow estimated from the command).

    In inspiration, the backward difference with the valve lag (:meth:`Replay.valve_lag`); from the
    first expiratory interval on, while the exhalation valve is open over the interval before the
    sample, the exhale limb's response to the sampled pressure (:meth:`Replay.exhale_limb`): right after
    the onset the flow turns within a sample period, and its slope there is not its backward difference.
    Each falls back to the plain backward difference where the recording does not pin it down (and
    so does a flow derived from a measured volume).
    """
    if replay.mode != "flow":
        return flow_derivative(q, replay.dt)
    q = replay.flow_or_derived()
    d = flow_derivative(q, replay.dt, lag=replay.valve_lag())
    limb = replay.exhale_limb()
    if limb is not None:
        exp = ~replay.inspiration()
        k = np.flatnonzero(exp[:-1]) + 1               # the valve open over the interval before sample k
        d[k] = limb.slope(replay.pressure[k], q[k])
    return d


def flow_slope(q, dt: float, sampling: str = "held", axis: int = -1, end_weight=None) -> np.ndarray:
    """Slope (L/s²) of the flow within each sample period, as the flow-driven RK4 and exact steps take it.

    ``sampling="linear"`` (instantaneous samples of a continuous flow, :attr:`Replay.flow_sampling`):
    the forward difference ``(Q_k+1 - Q_k)/dt``, the flow joined linearly between samples (a
    first-order hold; the last sample's slope is 0: nothing after it is simulated). ``"held"``: zero,
    the flow constant over the period (the zero-order hold of ventctl's synthetic data).

    ``end_weight`` (same shape as ``q``, :meth:`Replay.flow_join`), when given, replaces ``sampling``:
    the weight ``w_k`` of each interval's end sample in the flow's mean over it. The slope is then
    ``2 w_k (Q_k+1 - Q_k)/dt``, a ramp from ``Q_k`` that carries the interval's volume
    ``dt ((1 - w_k) Q_k + w_k Q_k+1)`` (0.5: the linear join; 0: held).
    """
    q = np.asarray(q, dtype=float)
    if sampling not in FLOW_SAMPLINGS:
        raise ValueError(f"sampling must be one of {', '.join(FLOW_SAMPLINGS)}, not {sampling!r}")
    if (end_weight is None and sampling == "held") or q.shape[axis] < 2:
        return np.zeros_like(q)
    d = np.diff(q, axis=axis) / dt
    d = np.concatenate([d, np.zeros_like(np.take(d, [0], axis=axis))], axis=axis)
    return d if end_weight is None else 2.0 * np.asarray(end_weight, dtype=float) * d


def SingleCompartment(R: float, C: float, P0: float = 0.0) -> LungModel:
    """The single-compartment equation of motion ``P = R Q + V / C + P0`` as a :class:`LungModel`.

    Parameters
    ----------
    R : float
        Airway resistance, cmH2O/(L/s).
    C : float
        Compliance, mL/cmH2O.
    P0 : float
        Pressure at zero volume above FRC (end-expiratory), cmH2O.
    """
    return LungModel("single_compartment", (), {"R": R, "C": C, "P0": P0})
