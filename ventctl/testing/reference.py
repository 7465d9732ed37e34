"""An independent reference simulator of a ventilator, its breathing circuit and a lung (synthetic data).

It exists to judge ventctl's identification and diagnosis on data ventctl did not make: its equations are
written here from the respiratory-mechanics literature, it integrates them with its own fine-step RK4 (or
``scipy.integrate.solve_ivp``), and it samples the way instruments sample. It imports nothing from
:mod:`ventctl.physics`, :mod:`ventctl.sim`, :mod:`ventctl.identify` or :mod:`ventctl.synth` (only
:mod:`ventctl.replay` to package its output); ``tests/test_reference_sim.py`` checks that.

Topology and equations (continuous time; pressures cmH2O gauge, flows L/s, volumes L, time s;
compliances are given in mL/cmH2O and used in L/cmH2O)::

    supply ─▶ inspiratory valve ─▶ [flow sensor Q, pressure sensor P] = circuit node P_c ─┬─ leak
                                               ▲                                         ├─ tubing Ct
                          exhalation valve ◀───┘                                         └─ airway ─▶ lung

- **Inspiratory valve** (proportional, supplied from a high-pressure source, so a flow source): command
  ``u`` (%) with a dead zone ``u_dz``; opening ``a`` follows ``a* = clip((u - u_dz)/(100 - u_dz), 0, 1)``
  with a first-order lag ``tau_v da/dt = a* - a``; flow ``Q_in = Q_max a``.
- **Exhalation valve** (PEEP valve into the exhale limb, resistance ``R_exh``) with its own lag: the
  exhale flow follows ``u_out max(P_c - PEEP, 0)/R_exh`` with ``tau_e dQ_ex/dt = (that) - Q_ex``.
  During expiration the ventilator supplies a bias flow (``bias_flow``, L/s) that the PEEP valve vents.
- Measured (net) flow at the ventilator: ``Q = Q_in - Q_ex``.
- **Leak** at the circuit node: linear ``G P_c`` and orifice ``G_o sqrt(max(P_c, 0))`` (Bernoulli:
  flow through a fixed orifice grows with the square root of the pressure drop).
- **Circuit (tubing) compliance** before the airway: ``Ct dP_c/dt = Q - Q_leak - Q_aw``. Without it
  (Ct = 0) the node is algebraic: ``Q_aw = Q - Q_leak(P_c)``.
- **Airway**: Rohrer's flow-dependent resistance ``ΔP_R = R Q_aw + K2 Q_aw |Q_aw|`` (Rohrer 1915;
  laminar plus turbulent/orifice term) and the **inertance** of the gas column ``I dQ_aw/dt``:
  ``P_c = P_alv + ΔP_R(Q_aw) + I dQ_aw/dt``. The resistor may differ with the direction of the flow
  (a valve-like or flap-like airway, dynamic compression in expiration): with ``R_out > 0`` outflow
  (``Q_aw < 0``) meets its own resistor ``R_out Q_aw + K2_out Q_aw |Q_aw|``. With a circuit compliance Q_aw is a state
  (``I dQ_aw/dt = P_c - P_alv - ΔP_R``); without one Q_aw is the net flow and the equation gives P_c
  (a leak together with an inertance then needs a circuit compliance, see :class:`Lung`).
- **Lung**: static compliance C with **volume-dependent elastance** ``E(V) = E1 + E2 |V|``
  (E1 = 1/C; recoil ``P_el = E1 V + E2 V|V|``: overdistension for E2 > 0), and a **viscoelastic**
  (Kelvin) tissue: a Maxwell element R2–C2 in parallel with C (Bates et al. 1988, Jonson et al. 1993):
  ``dV1/dt = Q_aw - q2``, ``dV2/dt = q2``, ``q2 = (P_el(V1) - V2/C2)/R2``, ``P_alv = P0 + P_el(V1)``.
  The lung rests at ``P0 = PEEP``.
- **Sensors**: the pressure sensor reads P_c, the flow sensor Q; each optionally through a first-order
  filter ``tau ds/dt = x - s`` (anti-alias / sensor dynamics); the pressure reading is delayed by
  ``delay`` (transport in the sensing line). Samples are taken every ``dt`` (instantaneous values of the
  filtered or unfiltered signal), then white or AR(1)-coloured noise and an optional slow pressure
  drift (a ramp, cmH2O/s) are added.
- **Controllers** run at the sample rate on the sampled signals and hold their command over the next
  interval (zero-order hold): pressure-control breaths under a PI controller (anti-windup by conditional
  integration, a random command excitation during inspiration), or volume-control breaths with a square
  inspiratory flow (the valve command that gives that flow through the valve's static characteristic).
  Breath timing is random per breath; short expirations leave volume in the lung, so breaths do not all
  start at rest.

The state is advanced with a fixed-step classical RK4 at a step of at most ``FINE_STEP_S`` (smaller when
a time constant of the case is short: ``RK4_STEP_PER_TAU`` × the fastest one), or with
``scipy.integrate.solve_ivp`` (LSODA, tight tolerances) between sample times; both integrate the
same right-hand side, and many cases are integrated at once (vectorised over cases).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, field, replace

import numpy as np
import scipy.integrate

from ventctl.errors import ModelError
from ventctl.replay import Replay, ReplayMeta

#: internal compliance unit per user unit: L/cmH2O per mL/cmH2O
L_PER_ML = 1e-3
#: largest fine integration step, s
FINE_STEP_S = 1e-3
#: fine step as a fraction of the fastest time constant of a case (local RK4 error ~ (0.25)^5/120 ≈ 1e-5 relative per step)
RK4_STEP_PER_TAU = 0.25
#: Newton iterations of the algebraic circuit node (no circuit compliance, with a leak)
NODE_NEWTON_ITERATIONS = 6
#: pressure below which the orifice leak's slope is evaluated at this value (avoids sqrt's infinite slope), cmH2O
ORIFICE_SLOPE_FLOOR = 0.1
#: solve_ivp tolerances of the reference integration (relative, absolute)
SOLVE_IVP_RTOL, SOLVE_IVP_ATOL = 1e-9, 1e-11
#: what every replay's ``meta.source`` starts with
SOURCE = "reference simulator (synthetic)"

# state indices (rows of the state array, one column per case)
_V1, _V2, _PC, _QAW, _A, _QEX, _SP, _SQ, _VDEL, _VLEAK = range(10)
N_STATES = 10
STATE_NAMES = ("V1", "V2", "P_c", "Q_aw", "valve_opening", "Q_ex", "P_sensor_state", "Q_sensor_state",
               "V_delivered", "V_leaked")


@dataclass(frozen=True)
class Lung:
    """The true lung and breathing circuit. Every effect is absent at its default (zero).

    Attributes
    ----------
    R : float
        Laminar airway resistance (Rohrer's first coefficient), cmH2O/(L/s).
    C : float
        Static lung compliance, mL/cmH2O.
    K2 : float
        Turbulent (Rohrer) coefficient, cmH2O/(L/s)^2.
    E2 : float
        Volume dependence of the elastance, ``E = 1/C + E2 |V|``, cmH2O/L^2.
    R2, C2 : float
        Maxwell branch of the viscoelastic (Kelvin) tissue: resistance cmH2O/(L/s) and compliance
        mL/cmH2O (C2 = 0: no viscoelastic tissue).
    I : float
        Inertance of the gas column, cmH2O·s²/L.
    Ct : float
        Circuit (tubing) compliance before the airway, mL/cmH2O.
    G : float
        Linear leak conductance, L/s/cmH2O.
    G_orifice : float
        Orifice leak coefficient, L/s/cmH2O^0.5 (``Q = G_orifice sqrt(P)``).
    delay : float
        Delay of the pressure sensor, s.
    R_out, K2_out : float
        Airway resistor met by outflow (expiration), laminar cmH2O/(L/s) and turbulent
        cmH2O/(L/s)^2; ``R_out = 0``: outflow meets the inflow resistor (R, K2).
    """

    R: float = 20.0
    C: float = 20.0
    K2: float = 0.0
    E2: float = 0.0
    R2: float = 0.0
    C2: float = 0.0
    I: float = 0.0
    Ct: float = 0.0
    G: float = 0.0
    G_orifice: float = 0.0
    delay: float = 0.0
    R_out: float = 0.0
    K2_out: float = 0.0

    def validate(self) -> None:
        """Raise :class:`ModelError` naming the first parameter out of its physical range."""
        for name in ("R", "C"):
            if not getattr(self, name) > 0:
                raise ModelError(f"reference lung: {name} = {getattr(self, name)!r} must be > 0")
        for name in ("K2", "E2", "R2", "C2", "I", "Ct", "G", "G_orifice", "delay", "R_out", "K2_out"):
            if not getattr(self, name) >= 0:
                raise ModelError(f"reference lung: {name} = {getattr(self, name)!r} must be >= 0")
        if self.K2_out > 0 and not self.R_out > 0:
            raise ModelError("reference lung: an outflow resistor (K2_out > 0) needs its laminar part R_out > 0")
        if self.C2 > 0 and not self.R2 > 0:
            raise ModelError("reference lung: a viscoelastic tissue (C2 > 0) needs R2 > 0")
        if self.I > 0 and self.Ct == 0 and (self.G > 0 or self.G_orifice > 0):
            raise ModelError("reference lung: an inertance with a leak needs a circuit compliance Ct > 0 "
                             "(without one the leak flow's inertia makes the circuit node implicit)")

    def effects(self) -> tuple[str, ...]:
        """Names of the effects present, in ventctl's vocabulary."""
        present = [("rohrer_resistance", self.K2 > 0), ("nonlinear_elastance", self.E2 > 0),
                   ("viscoelastic", self.C2 > 0), ("inertance", self.I > 0), ("circuit_compliance", self.Ct > 0),
                   ("leak", self.G > 0), ("orifice_leak", self.G_orifice > 0), ("sensor_delay", self.delay > 0),
                   ("asymmetric_resistance", self.R_out > 0)]
        return tuple(n for n, on in present if on)

    def params(self) -> dict:
        """Every parameter, user units (see the attributes)."""
        return asdict(self)


@dataclass(frozen=True)
class Ventilator:
    """The ventilator's valves.

    Attributes
    ----------
    peep : float
        PEEP valve setting, cmH2O (also the lung's rest pressure P0).
    q_max : float
        Inspiratory valve flow fully open, L/s.
    dead_zone : float
        Inspiratory valve dead zone, % of command.
    valve_tau : float
        Inspiratory valve time constant, s.
    r_exhale : float
        Exhale-limb resistance, cmH2O/(L/s).
    exhale_tau : float
        Exhalation valve (opening and closing) time constant, s.
    bias_flow : float
        Flow the ventilator supplies during expiration, L/s.
    """

    peep: float = 5.0
    q_max: float = 2.0
    dead_zone: float = 5.0
    valve_tau: float = 0.015
    r_exhale: float = 6.0
    exhale_tau: float = 0.02
    bias_flow: float = 0.03


@dataclass(frozen=True)
class Sensors:
    """How the instruments sample.

    Attributes
    ----------
    pressure_noise, flow_noise : float
        Noise standard deviations, cmH2O and L/s.
    noise_correlation_time : float
        0: white noise; > 0: AR(1) noise with this correlation time, s (coefficient ``exp(-dt/τ)``,
        stationary standard deviation as given).
    pressure_filter_tau, flow_filter_tau : float
        First-order sensor filter time constants, s (0: instantaneous samples).
    pressure_drift : float
        Slow pressure-sensor drift, cmH2O/s (a ramp from 0 at the start of the record).
    """

    pressure_noise: float = 0.05
    flow_noise: float = 0.002
    noise_correlation_time: float = 0.0
    pressure_filter_tau: float = 0.0
    flow_filter_tau: float = 0.0
    pressure_drift: float = 0.0


@dataclass(frozen=True)
class Protocol:
    """The breaths.

    Attributes
    ----------
    breath_type : {"pressure", "volume"}
        Pressure control (PI controller on the sampled pressure) or volume control (square flow).
    dt : float
        Sample period of the instruments and the controller, s.
    duration : float
        Record length, s (cut at the end of the last whole breath).
    ti : (float, float)
        Range of the inspiratory time per breath, s.
    te : (float, float)
        Range of the expiratory time per breath, s (short ones leave volume in the lung).
    pip : (float, float)
        Pressure control: range of the target PIP per breath, cmH2O. Volume control: the tidal volume
        of each breath raises the elastic pressure from PEEP to a value drawn from this range
        (see :func:`schedule`).
    kp, ki : (float, float)
        PI gains per breath, normalised: ``kp`` is the proportional loop gain through the airway
        resistance (dimensionless), ``ki`` the integral corner frequency, 1/s (see :func:`schedule`).
    excitation_std : float
        Random command excitation during pressure-control inspiration, % (standard deviation).
    excitation_hold : float
        Hold time of each excitation level, s.
    pause : float
        End-inspiratory pause of volume-control breaths, s (valves closed).
    """

    breath_type: str = "pressure"
    dt: float = 0.01
    duration: float = 15.0
    ti: tuple = (0.8, 1.2)
    te: tuple = (0.7, 2.0)
    pip: tuple = (15.0, 30.0)
    kp: tuple = (0.4, 0.9)
    ki: tuple = (4.0, 12.0)
    excitation_std: float = 3.0
    excitation_hold: float = 0.1
    pause: float = 0.0

    def validate(self) -> None:
        if self.breath_type not in ("pressure", "volume"):
            raise ModelError(f"reference protocol: breath_type {self.breath_type!r} must be 'pressure' or 'volume'")
        if not self.dt > 0 or not self.duration > self.dt:
            raise ModelError(f"reference protocol: dt = {self.dt!r} s and duration = {self.duration!r} s must "
                             f"satisfy 0 < dt < duration")
        if not (0 < self.ti[0] <= self.ti[1] and 0 < self.te[0] <= self.te[1]):
            raise ModelError(f"reference protocol: ti {self.ti} and te {self.te} must be positive ranges, s")


@dataclass(frozen=True)
class Config:
    """One reference recording: lung, ventilator, sensors, protocol and the random seed."""

    lung: Lung = field(default_factory=Lung)
    ventilator: Ventilator = field(default_factory=Ventilator)
    sensors: Sensors = field(default_factory=Sensors)
    protocol: Protocol = field(default_factory=Protocol)
    seed: int = 0

    def validate(self) -> None:
        self.lung.validate()
        self.protocol.validate()

    def with_(self, lung: dict | None = None, ventilator: dict | None = None, sensors: dict | None = None,
              protocol: dict | None = None, **changes) -> "Config":
        """A copy with fields of the parts replaced, e.g. ``cfg.with_(lung={"Ct": 3.0}, seed=2)``."""
        return replace(self, lung=replace(self.lung, **(lung or {})),
                       ventilator=replace(self.ventilator, **(ventilator or {})),
                       sensors=replace(self.sensors, **(sensors or {})),
                       protocol=replace(self.protocol, **(protocol or {})), **changes)

    def fine_step(self, max_step: float = FINE_STEP_S) -> float:
        """RK4 step of this case, s: the sample period divided into equal steps of at most ``max_step`` and
        at most ``RK4_STEP_PER_TAU`` × the fastest time constant."""
        h = min(max_step, RK4_STEP_PER_TAU * self.fastest_time_constant())
        return self.protocol.dt / max(1, int(np.ceil(self.protocol.dt / h - 1e-9)))

    def fastest_time_constant(self) -> float:
        """Shortest time constant of the continuous dynamics, s (sets the RK4 step)."""
        L, v, s = self.lung, self.ventilator, self.sensors
        c, ct, c2 = L.C * L_PER_ML, L.Ct * L_PER_ML, L.C2 * L_PER_ML
        r = min(L.R, L.R_out) if L.R_out > 0 else L.R       # the smaller of the two airway resistors
        taus = [v.valve_tau, v.exhale_tau, c * r]
        taus += [t for t in (s.pressure_filter_tau, s.flow_filter_tau) if t > 0]
        if c2 > 0:
            taus.append(L.R2 * c2 * c / (c + c2))
        if ct > 0:
            taus.append(r * ct * c / (c + ct))
            if L.I > 0:
                taus += [L.I / max(L.R, L.R_out), np.sqrt(L.I * ct)]
        return float(min(taus))


@dataclass(frozen=True)
class Schedule:
    """Per-sample command schedule of one recording (arrays of length n, breath by breath)."""

    breath_id: np.ndarray
    u_out: np.ndarray
    target: np.ndarray          # pressure-control target, cmH2O (PEEP in expiration)
    flow_set: np.ndarray        # volume-control inspiratory flow, L/s (0 where not inspiring)
    excitation: np.ndarray      # command excitation, %
    kp: np.ndarray              # %/cmH2O
    ki: np.ndarray              # %/(cmH2O s)
    breath_start: np.ndarray    # bool


@dataclass(frozen=True)
class Recording:
    """A reference recording: the replay ventctl sees and the truth it does not.

    Attributes
    ----------
    replay : Replay
        Sampled, noisy signals as an instrument records them, labelled synthetic.
    truth : dict
        Noise-free signals at the sample times: ``pressure`` (circuit node, undelayed, cmH2O),
        ``pressure_sensed`` (what the sensor reads before noise and drift: filtered, delayed),
        ``flow`` (net flow, L/s), ``flow_sensed`` (filtered), ``airway_flow`` (L/s), ``V1``, ``V2``,
        ``delivered_volume``, ``leaked_volume`` (L), ``pressure_noise`` (cmH2O, what was added).
    config : Config
    """

    replay: Replay
    truth: dict
    config: Config

    def write(self, path) -> None:
        """Write the replay as a canonical ventctl CSV (its labels and the truth in the metadata)."""
        from ventctl.io import canonical

        canonical.write(self.replay, path)


# ============================================================================ schedule
def _gain_per_percent(vent: Ventilator) -> float:
    """Static valve flow per % of command above the dead zone, L/s/%."""
    return vent.q_max / (100.0 - vent.dead_zone)


def schedule(cfg: Config, n: int, rng: np.random.Generator) -> Schedule:
    """Random breaths filling ``n`` samples.

    Pressure control: PIP uniform in ``protocol.pip``; PI gains ``kp = kp_n / (g (R + R_GAIN_REF))`` %/cmH2O
    (g the valve's flow per %, kp_n uniform in ``protocol.kp``: the proportional loop gain through the
    airway resistance stays below 1 for every R) and ``ki = kp ω_i`` (ω_i uniform in ``protocol.ki``, 1/s).
    Volume control: inspiratory flow ``C ΔP / ti`` with ΔP uniform in ``protocol.pip`` minus PEEP (a tidal
    volume that raises the elastic pressure by ΔP), at most ``VC_MAX_FLOW_SHARE`` of the valve's flow and at
    most ``VC_MAX_RESISTIVE_DROP / R``.
    """
    p, v, L = cfg.protocol, cfg.ventilator, cfg.lung
    dt = p.dt
    bid = np.full(n, -1)
    u_out = np.ones(n)
    target = np.full(n, v.peep)
    flow_set = np.zeros(n)
    exc = np.zeros(n)
    kp = np.zeros(n)
    ki = np.zeros(n)
    start = np.zeros(n, bool)
    g = _gain_per_percent(v)
    k, b = 0, 0
    while True:
        ti = rng.uniform(*p.ti)
        te = rng.uniform(*p.te)
        ni, ne = max(2, int(round(ti / dt))), max(2, int(round(te / dt)))
        npause = int(round(p.pause / dt)) if p.breath_type == "volume" else 0
        if k + ni + npause + ne > n:
            break
        sl = slice(k, k + ni + npause + ne)
        bid[sl] = b
        start[k] = True
        u_out[k:k + ni + npause] = 0.0
        pip = rng.uniform(*p.pip)
        if p.breath_type == "pressure":
            target[k:k + ni] = pip
            kp_b = rng.uniform(*p.kp) / (g * (L.R + R_GAIN_REF))
            kp[sl], ki[sl] = kp_b, kp_b * rng.uniform(*p.ki)
            hold = max(1, int(round(p.excitation_hold / dt)))
            lv = rng.normal(0.0, p.excitation_std, size=-(-ni // hold))
            exc[k:k + ni] = np.repeat(lv, hold)[:ni]
        else:
            q = min(L.C * L_PER_ML * (pip - v.peep) / (ni * dt), VC_MAX_FLOW_SHARE * v.q_max,
                    VC_MAX_RESISTIVE_DROP / L.R)
            flow_set[k:k + ni] = q
        k += ni + npause + ne
        b += 1
    if b < 2:
        raise ModelError(f"reference protocol: duration {p.duration:g} s holds {b} breath(s); at least 2 needed")
    return Schedule(bid, u_out, target, flow_set, exc, kp, ki, start)


#: resistance added to R when sizing the PI gain, cmH2O/(L/s) (keeps the gain finite at small R)
R_GAIN_REF = 10.0
#: largest volume-control flow as a share of the valve's full flow
VC_MAX_FLOW_SHARE = 0.8
#: largest resistive pressure drop R·Q a volume-control flow is allowed to cause, cmH2O
VC_MAX_RESISTIVE_DROP = 15.0


# ============================================================================ right-hand side
class _Params:
    """Per-case parameters as column vectors (internal units), shared by the RHS and the outputs."""

    def __init__(self, cfgs: list[Config]):
        def col(get):
            return np.array([float(get(c)) for c in cfgs])
        self.R = col(lambda c: c.lung.R)
        self.K2 = col(lambda c: c.lung.K2)
        own_out = col(lambda c: c.lung.R_out) > 0
        self.R_out = np.where(own_out, col(lambda c: c.lung.R_out), self.R)
        self.K2_out = np.where(own_out, col(lambda c: c.lung.K2_out), self.K2)
        self.E1 = 1.0 / col(lambda c: c.lung.C * L_PER_ML)
        self.E2 = col(lambda c: c.lung.E2)
        self.R2 = col(lambda c: c.lung.R2)
        self.C2 = col(lambda c: c.lung.C2 * L_PER_ML)
        self.I = col(lambda c: c.lung.I)
        self.Ct = col(lambda c: c.lung.Ct * L_PER_ML)
        self.G = col(lambda c: c.lung.G)
        self.Go = col(lambda c: c.lung.G_orifice)
        self.peep = col(lambda c: c.ventilator.peep)
        self.qmax = col(lambda c: c.ventilator.q_max)
        self.dz = col(lambda c: c.ventilator.dead_zone)
        self.tau_v = col(lambda c: c.ventilator.valve_tau)
        self.r_exh = col(lambda c: c.ventilator.r_exhale)
        self.tau_e = col(lambda c: c.ventilator.exhale_tau)
        self.tau_sp = col(lambda c: c.sensors.pressure_filter_tau)
        self.tau_sq = col(lambda c: c.sensors.flow_filter_tau)
        self.kelvin = self.C2 > 0
        self.circuit = self.Ct > 0
        self.inert_state = self.circuit & (self.I > 0)
        self.inert_alg = (~self.circuit) & (self.I > 0)
        one = np.ones_like(self.R)
        self.safe_C2 = np.where(self.kelvin, self.C2, one)
        self.safe_R2 = np.where(self.kelvin, self.R2, one)
        self.safe_Ct = np.where(self.circuit, self.Ct, one)
        self.safe_I = np.where(self.I > 0, self.I, one)
        self.safe_tsp = np.where(self.tau_sp > 0, self.tau_sp, one)
        self.safe_tsq = np.where(self.tau_sq > 0, self.tau_sq, one)
        leaky = (self.G > 0) | (self.Go > 0)
        self.any_leak = bool(leaky.any())
        self.any_node_leak = bool((leaky & ~self.circuit & (self.I == 0)).any())
        self.any_kelvin, self.any_circuit = bool(self.kelvin.any()), bool(self.circuit.any())
        self.any_inert_state, self.any_inert_alg = bool(self.inert_state.any()), bool(self.inert_alg.any())
        self.any_filter = bool(((self.tau_sp > 0) | (self.tau_sq > 0)).any())


def _resistor(P, x):
    """Laminar and turbulent coefficients of the resistor that a flow (or a drop) of sign x meets:
    the inflow resistor for x >= 0, the outflow one for x < 0."""
    out = x < 0
    return np.where(out, P.R_out, P.R), np.where(out, P.K2_out, P.K2)


def _drop(P, q):
    """Airway pressure drop of Rohrer's resistance, cmH2O, at airway flow q (L/s)."""
    r, k2 = _resistor(P, q)
    return r * q + k2 * q * np.abs(q)


def _flow_at_drop(P, d):
    """Inverse of :func:`_drop`: the flow (L/s) that gives the pressure drop d (cmH2O)."""
    r, k2 = _resistor(P, d)
    return 2.0 * d / (r + np.sqrt(r * r + 4.0 * k2 * np.abs(d)))


def _leak(P, pc):
    """Leak flow at circuit pressure pc (cmH2O): linear plus orifice, L/s; and its slope, L/s/cmH2O."""
    pos = np.maximum(pc, 0.0)
    flow = P.G * pc + P.Go * np.sqrt(pos)
    slope = P.G + P.Go * 0.5 / np.sqrt(np.maximum(pos, ORIFICE_SLOPE_FLOOR))
    return flow, slope


def _rhs(P: _Params, y: np.ndarray, a_cmd: np.ndarray, u_out: np.ndarray, bias: np.ndarray):
    """State derivative (N_STATES, n_cases), circuit pressure P_c (cmH2O), net flow Q and airway flow (L/s).

    ``a_cmd``: commanded valve opening (0..1); ``u_out``: exhalation valve 0/1; ``bias``: bias flow, L/s.
    Only the branches some case of the batch needs are computed.
    """
    v1, qex, a = y[_V1], y[_QEX], y[_A]
    p_el = P.E1 * v1 + P.E2 * v1 * np.abs(v1)
    p_alv = P.peep + p_el
    q_in = P.qmax * a + bias
    q_net = q_in - qex
    # circuit node, three cases
    # (3) no circuit compliance, no inertance: P_c = P_alv + ΔP_R(Q - Q_leak(P_c)), monotone: Newton
    pc = p_alv + _drop(P, q_net)
    if P.any_node_leak:
        pc = p_alv + _drop(P, q_net - _leak(P, p_alv)[0])
        for _ in range(NODE_NEWTON_ITERATIONS):
            lk, dlk = _leak(P, pc)
            q = q_net - lk
            r, k2 = _resistor(P, q)
            pc = pc - (pc - p_alv - _drop(P, q)) / (1.0 + (r + 2.0 * k2 * np.abs(q)) * dlk)
    # (2) no circuit compliance, an inertance (no leak): Q_aw = Q, P_c = P_alv + ΔP_R + I dQ/dt, where
    #     dQ/dt = dQ_in/dt - dQ_ex/dt and dQ_ex/dt depends on P_c through the PEEP valve (solved exactly)
    if P.any_inert_alg:
        A = p_alv + _drop(P, q_net) + P.I * (P.qmax * (a_cmd - a) / P.tau_v + qex / P.tau_e)
        k = P.I * u_out / (P.tau_e * P.r_exh)
        pc = np.where(P.inert_alg, np.where(A > P.peep, (A + k * P.peep) / (1.0 + k), A), pc)
    # (1) a circuit compliance: P_c is a state; Q_aw is a state with an inertance, else from the drop
    if P.any_circuit:
        pc = np.where(P.circuit, y[_PC], pc)
    lk = _leak(P, pc)[0] if P.any_leak else 0.0
    qaw = q_net - lk
    if P.any_circuit:
        qc = _flow_at_drop(P, pc - p_alv)
        if P.any_inert_state:
            qc = np.where(P.inert_state, y[_QAW], qc)
        qaw = np.where(P.circuit, qc, qaw)
    dy = np.zeros_like(y)
    dy[_V1] = qaw
    if P.any_kelvin:
        q2 = np.where(P.kelvin, (p_el - y[_V2] / P.safe_C2) / P.safe_R2, 0.0)
        dy[_V1] -= q2
        dy[_V2] = q2
    if P.any_circuit:
        dy[_PC] = np.where(P.circuit, (q_net - lk - qaw) / P.safe_Ct, 0.0)
    if P.any_inert_state:
        dy[_QAW] = np.where(P.inert_state, (pc - p_alv - _drop(P, qaw)) / P.safe_I, 0.0)
    dy[_A] = (a_cmd - a) / P.tau_v
    dy[_QEX] = (u_out * np.maximum(pc - P.peep, 0.0) / P.r_exh - qex) / P.tau_e
    if P.any_filter:
        dy[_SP] = np.where(P.tau_sp > 0, (pc - y[_SP]) / P.safe_tsp, 0.0)
        dy[_SQ] = np.where(P.tau_sq > 0, (q_net - y[_SQ]) / P.safe_tsq, 0.0)
    dy[_VDEL] = q_net
    dy[_VLEAK] = lk
    return dy, pc, q_net, qaw


# ============================================================================ integration
def _initial_state(P: _Params) -> np.ndarray:
    """At rest at PEEP: empty above FRC, valves closed, sensors reading the rest values."""
    y = np.zeros((N_STATES, len(P.R)))
    y[_PC] = P.peep
    y[_SP] = P.peep
    return y


def _noise(rng, sigma: float, n: int, dt: float, corr_time: float) -> np.ndarray:
    """White (corr_time 0) or stationary AR(1) noise of standard deviation sigma."""
    w = rng.normal(0.0, 1.0, size=n)
    if sigma == 0.0:
        return np.zeros(n)
    if corr_time <= 0.0:
        return sigma * w
    phi = np.exp(-dt / corr_time)
    e = np.empty(n)
    e[0] = w[0]
    s = np.sqrt(1.0 - phi * phi)
    for i in range(1, n):
        e[i] = phi * e[i - 1] + s * w[i]
    return sigma * e


def simulate_many(cfgs: list[Config], integrator: str = "rk4", max_step: float = FINE_STEP_S) -> list[Recording]:
    """Simulate several recordings, vectorised over the cases that share the record length and the fine
    integration step (:meth:`Config.fine_step`; their sample periods may differ). Each case's result does
    not depend on the others.

    Parameters
    ----------
    cfgs : list of Config
        The recordings.
    integrator : {"rk4", "solve_ivp"}
        Fixed-step classical RK4 (default), or ``scipy.integrate.solve_ivp`` (LSODA, rtol
        ``SOLVE_IVP_RTOL``) between consecutive sample times.
    max_step : float
        Largest fine step, s (RK4 step; solve_ivp's ``max_step`` and the grid the delay line reads).

    Raises
    ------
    ModelError
        Invalid configurations.
    """
    if integrator not in ("rk4", "solve_ivp"):
        raise ModelError(f"integrator {integrator!r} must be 'rk4' or 'solve_ivp'")
    for c in cfgs:
        c.validate()
    groups: dict[tuple, list[int]] = {}
    for i, c in enumerate(cfgs):
        groups.setdefault((c.protocol.duration, c.fine_step(max_step)), []).append(i)
    out: list = [None] * len(cfgs)
    for (_, h), members in groups.items():
        for i, rec in zip(members, _simulate_group([cfgs[i] for i in members], h, integrator)):
            out[i] = rec
    return out


def _simulate_group(cfgs: list[Config], h: float, integrator: str) -> list[Recording]:
    """Simulate cases that share the record length and the fine step ``h`` (s), vectorised over cases."""
    dur = cfgs[0].protocol.duration
    m = len(cfgs)
    dts = np.array([c.protocol.dt for c in cfgs])
    nsub = np.array([int(round(c.protocol.dt / h)) for c in cfgs])
    ns = np.array([int(round(dur / c.protocol.dt)) for c in cfgs])
    n_max, n_fine = int(ns.max()), int((ns * nsub).max())
    P = _Params(cfgs)
    rngs = [np.random.default_rng(c.seed) for c in cfgs]
    sch = [schedule(c, n, r) for c, n, r in zip(cfgs, ns, rngs)]

    def padded(arrays, fill=0.0):
        out = np.full((n_max, m), fill, dtype=np.result_type(*arrays))
        for c_i, a_i in enumerate(arrays):
            out[:len(a_i), c_i] = a_i
        return out
    S = {f: padded([getattr(s_, f) for s_ in sch]) for f in Schedule.__dataclass_fields__}
    pn = padded([_noise(r, c.sensors.pressure_noise, n, c.protocol.dt, c.sensors.noise_correlation_time)
                 for c, n, r in zip(cfgs, ns, rngs)])
    qn = padded([_noise(r, c.sensors.flow_noise, n, c.protocol.dt, c.sensors.noise_correlation_time)
                 for c, n, r in zip(cfgs, ns, rngs)])
    drift = np.array([c.sensors.pressure_drift for c in cfgs])
    delay_steps = np.array([c.lung.delay for c in cfgs]) / h
    bias_flow = np.array([c.ventilator.bias_flow for c in cfgs])
    vc = np.array([c.protocol.breath_type == "volume" for c in cfgs])
    g = P.qmax / (100.0 - P.dz)

    y = _initial_state(P)
    hist = np.empty((n_fine + 1, m))       # sensed pressure (filtered or not) on the fine grid
    out = {k: np.zeros((n_max, m)) for k in ("pc", "q", "qaw", "sp", "sq", "v1", "v2", "vdel", "vleak")}
    u_rec, meas_p, meas_q = np.zeros((n_max, m)), np.zeros((n_max, m)), np.zeros((n_max, m))
    integ = np.zeros(m)
    # inputs held over the current sample interval of each case (at rest before the first sample)
    a_cmd, uo, bias = np.zeros(m), np.ones(m), np.zeros(m)
    sample_steps = np.unique(np.concatenate([np.arange(n) * k for n, k in zip(ns, nsub)] + [[n_fine]]))
    for i0, i1 in zip(sample_steps[:-1], sample_steps[1:]):
        # --- left limits at fine step i0 (the held commands still acting): the sensed pressure, and what
        #     the cases that sample now read
        _, pc, q, qaw = _rhs(P, y, a_cmd, uo, bias)
        hist[i0] = np.where(P.tau_sp > 0, y[_SP], pc)
        idx = np.flatnonzero((i0 % nsub == 0) & (i0 // nsub < ns))
        k = i0 // nsub[idx]
        pos = np.maximum(i0 - delay_steps[idx], 0.0)
        j = np.minimum(np.floor(pos).astype(int), i0)
        f = pos - j
        sensed = (1.0 - f) * hist[j, idx] + f * hist[np.minimum(j + 1, i0), idx]
        mp = sensed + pn[k, idx] + (k * dts[idx]) * drift[idx]
        q_sensed = np.where(P.tau_sq[idx] > 0, y[_SQ, idx], q[idx])
        meas_p[k, idx], meas_q[k, idx] = mp, q_sensed + qn[k, idx]
        for key, val in (("pc", pc[idx]), ("q", q[idx]), ("qaw", qaw[idx]), ("sp", sensed), ("sq", q_sensed),
                         ("v1", y[_V1, idx]), ("v2", y[_V2, idx]), ("vdel", y[_VDEL, idx]),
                         ("vleak", y[_VLEAK, idx])):
            out[key][k, idx] = val
        # --- controllers of the sampling cases (zero-order hold until their next sample)
        sk = {name: S[name][k, idx] for name in ("u_out", "breath_start", "target", "kp", "ki", "excitation",
                                                 "flow_set")}
        dt_i, dz = dts[idx], P.dz[idx]
        insp = sk["u_out"] < 0.5
        it = np.where(sk["breath_start"], 0.0, integ[idx])
        e = sk["target"] - mp
        u_try = sk["kp"] * e + sk["ki"] * (it + e * dt_i) + dz + sk["excitation"]
        # anti-windup: integrate only while the command is not saturated in the direction of the error
        ok = insp & ~(((u_try > 100.0) & (e > 0)) | ((u_try < 0.0) & (e < 0)))
        it = np.where(ok, it + e * dt_i, it)
        integ[idx] = it
        u_pc = np.clip(sk["kp"] * e + sk["ki"] * it + dz + sk["excitation"], 0.0, 100.0)
        u_vc = np.where(sk["flow_set"] > 0, dz + sk["flow_set"] / g[idx], 0.0)
        u = np.where(insp, np.where(vc[idx], u_vc, u_pc), 0.0)
        u_rec[k, idx] = u
        a_cmd[idx] = np.clip((u - dz) / (100.0 - dz), 0.0, 1.0)
        uo[idx] = sk["u_out"]
        bias[idx] = np.where(insp, 0.0, bias_flow[idx])
        # --- advance the continuous state to the next sample time of any case
        if integrator == "rk4":
            for i in range(i0, i1):
                k1, pc_s, _, _ = _rhs(P, y, a_cmd, uo, bias)
                if i > i0:
                    hist[i] = np.where(P.tau_sp > 0, y[_SP], pc_s)
                k2 = _rhs(P, y + 0.5 * h * k1, a_cmd, uo, bias)[0]
                k3 = _rhs(P, y + 0.5 * h * k2, a_cmd, uo, bias)[0]
                k4 = _rhs(P, y + h * k3, a_cmd, uo, bias)[0]
                y = y + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
        else:
            def fun(_t, yy):
                return _rhs(P, yy.reshape(N_STATES, m), a_cmd, uo, bias)[0].ravel()
            n_int = int(i1 - i0)
            sol = scipy.integrate.solve_ivp(fun, (0.0, n_int * h), y.ravel(), method="LSODA",
                                            t_eval=np.arange(1, n_int + 1) * h, rtol=SOLVE_IVP_RTOL,
                                            atol=SOLVE_IVP_ATOL, max_step=h)
            if not sol.success:
                raise ModelError(f"reference simulation failed at t = {i0 * h:g} s: {sol.message}")
            for s in range(1, n_int):
                ys = sol.y[:, s - 1].reshape(N_STATES, m)
                hist[i0 + s] = np.where(P.tau_sp > 0, ys[_SP], _rhs(P, ys, a_cmd, uo, bias)[1])
            y = sol.y[:, -1].reshape(N_STATES, m)
    if not np.all(np.isfinite(y)):
        raise ModelError("reference simulation diverged (non-finite state)")
    recs = []
    for c_i, cfg in enumerate(cfgs):
        last = np.flatnonzero(S["breath_id"][:ns[c_i], c_i] >= 0)[-1] + 1
        recs.append(_package(cfg, cfg.protocol.dt, slice(0, last), c_i, S, meas_p, meas_q, u_rec, out, pn))
    return recs


def _package(cfg, dt, sl, c, S, meas_p, meas_q, u_rec, out, pn) -> Recording:
    n = sl.stop
    L = cfg.lung
    flow = meas_q[sl, c]
    # the ventilator's volume signal: trapezoidal integral of its measured flow, reset at each breath start
    vol = np.concatenate([[0.0], np.cumsum(0.5 * (flow[1:] + flow[:-1]) * dt)])
    starts = np.flatnonzero(S["breath_start"][sl, c])
    vol = vol - vol[starts][np.cumsum(S["breath_start"][sl, c]) - 1]
    pc_type = cfg.protocol.breath_type == "pressure"
    pips = S["target"][sl, c][S["u_out"][sl, c] < 0.5]
    meta = ReplayMeta(
        dt=dt, R=L.R, C=L.C, PEEP=cfg.ventilator.peep, PIP=float(np.mean(pips)) if pc_type else None,
        source=f"{SOURCE}: {describe(cfg)}",
        extra={"synthetic": "true", "generator": "ventctl.testing.reference",
               "true_model": "+".join(("single_compartment",) + L.effects()),
               "true_params": json.dumps(L.params(), sort_keys=True),
               "breath_type": cfg.protocol.breath_type, "seed": str(cfg.seed),
               "sampling": _sampling_text(cfg.sensors)})
    replay = Replay(time=np.round(np.arange(n) * dt, 12), pressure=meas_p[sl, c].copy(), flow=flow.copy(),
                    volume=vol, target=S["target"][sl, c].copy() if pc_type else None, u_in=u_rec[sl, c].copy(),
                    u_out=S["u_out"][sl, c].copy(), breath_id=S["breath_id"][sl, c].copy(), meta=meta)
    truth = {"pressure": out["pc"][sl, c].copy(), "pressure_sensed": out["sp"][sl, c].copy(),
             "flow": out["q"][sl, c].copy(), "flow_sensed": out["sq"][sl, c].copy(),
             "airway_flow": out["qaw"][sl, c].copy(), "V1": out["v1"][sl, c].copy(), "V2": out["v2"][sl, c].copy(),
             "delivered_volume": out["vdel"][sl, c].copy(), "leaked_volume": out["vleak"][sl, c].copy(),
             "pressure_noise": pn[sl, c].copy()}
    return Recording(replay, truth, cfg)


def _sampling_text(s: Sensors) -> str:
    parts = ["filtered" if s.pressure_filter_tau > 0 or s.flow_filter_tau > 0 else "instantaneous",
             f"pressure noise {s.pressure_noise:g} cmH2O", f"flow noise {s.flow_noise:g} L/s",
             "white" if s.noise_correlation_time <= 0 else f"AR(1) {s.noise_correlation_time:g} s"]
    if s.pressure_drift:
        parts.append(f"drift {s.pressure_drift:g} cmH2O/s")
    return ", ".join(parts)


def describe(cfg: Config) -> str:
    """One line: the true model with its parameters, the breaths and the sampling."""
    L = cfg.lung
    shown = {k: v for k, v in L.params().items() if v or k in ("R", "C")}
    params = " ".join(f"{k}={v:g}" for k, v in shown.items())
    model = "+".join(("single_compartment",) + L.effects())
    return (f"{model} ({params}); {cfg.protocol.breath_type}-control breaths, dt {cfg.protocol.dt:g} s; "
            f"{_sampling_text(cfg.sensors)}; seed {cfg.seed}")


def simulate(cfg: Config, integrator: str = "rk4", max_step: float = FINE_STEP_S) -> Recording:
    """Simulate one reference recording (see :func:`simulate_many`)."""
    return simulate_many([cfg], integrator=integrator, max_step=max_step)[0]


__all__ = ["Lung", "Ventilator", "Sensors", "Protocol", "Config", "Recording", "simulate", "simulate_many",
           "describe", "schedule", "SOURCE"]
