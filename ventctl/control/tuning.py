"""Analytic PID tuning on the whole plant linearised at a consistent operating point.

The plant
---------
:class:`LinearPlant` is :meth:`ventctl.physics.plant.Plant.linearize` (valve + every effect of the
lung, exact CasADi Jacobian) at the plant's own operating point, the quasi-static rise through a
pressure (circuit compliance, Rohrer resistance at the flow it carries, leak, delays included). The
analytic rules work on its single-compartment form at the reference frequency ``w_ref``::

    G(s) ~ k_R + k_I / s = g (R C s + 1) / (C s),     k_R = g R,  k_I = g / C,  tau_z = k_R / k_I

(exact for one compartment; for any other lung the effective R and C the valve sees there), with
``g = valve.gain(u0)`` ((L/s)/%): a resistive feed-through k_R (cmH2O/%) in parallel with an
integrator k_I (cmH2O/(% s)); equivalently an integrator with a lead zero at ``-1/tau_z``. The sampled
loop adds the one-sample computation delay; ``theta = dt`` plus the plant's own pure delays (sensor
delay, valve dead time). The feed-through path reacts within the sample, so the zero-order hold adds
nothing to it.

Every design is then checked on the **exact sampled loop** ``L(z) = K(z) z^-1 P(z)`` with
``P(z)`` the whole linearised plant as the simulators sample it (``Plant.linearize(..., dt=dt)``: zoh
of the delay-free plant, the delays exact on the sample grid -- not the zoh of their Padé
approximations, which is wrong for a delay shorter than a sample) and ``K(z)`` the discrete PID
exactly as :class:`~ventctl.control.pid.PID` implements it (integral of past errors, derivative of the
filtered measurement): margins (gain, phase, delay via ``control.stability_margins``, plus the gain
margin at the Nyquist frequency, where a loop with a resistive feed-through meets -180 deg; disk
margins via ``control.disk_margins``), the sensitivity peak ``Ms = max |1/(1+L)|``, closed-loop poles, and the predicted set-point step (via
``control.step_info``). A design whose sampled loop is unstable is reported as such
(``Margins.stable`` False), never as NaN.

The designs (all PI; ``kd`` stays 0: the plant's own lead makes D unnecessary and it would amplify
sensor noise)
---------------------------------------------------------------------------------------------
- :func:`imc` -- IMC / lambda tuning (Rivera, Morari & Skogestad 1986) with the filter for
  integrating plants ``f = (gamma s + 1)/(lam s + 1)^2``, ``gamma = 2 lam + theta`` (type-2 loop: no
  offset for ramps or input disturbances); with the delay's first-order Taylor expansion the ideal
  controller is ``K*(s) = (gamma s + 1) / (k_I (lam + theta)^2 s (tau_z s + 1))``, a PI times a lag
  that cancels the plant's zero. Assumption: a PI that equals ``K*`` in magnitude and phase at the
  design crossover ``w_c = 1/(lam + theta)`` behaves like it (exact when ``tau_z w_c << 1``, the
  integrating limit ``kp = (2 lam + theta)/(k_I (lam + theta)^2)``, ``Ti = 2 lam + theta``). When
  ``K*`` lags by more than 90 deg at ``w_c`` (slow zero) no PI matches its phase and the design is
  I-only with ``K*``'s magnitude (the IMC rule for a static gain plus delay).
- :func:`simc` -- Skogestad's SIMC (2003): direct synthesis for the set-point response
  ``T = e^{-theta s}/(tau_c s + 1)`` gives ``K*(s) = 1/(k_I (tau_c + theta) (tau_z s + 1))``; the PI
  matched to it at ``w_c = 1/(tau_c + theta)`` is ``kp = Kc/(1 + x^2)``, ``ki = kp x w_c`` with
  ``Kc = 1/(k_I (tau_c + theta))``, ``x = tau_z w_c``. Its limits are SIMC's own rules: the
  integrating process (``x -> 0``: ``kp = 1/(k_I (tau_c + theta))``) and the pure-delay process
  (``x -> oo``: I-only, ``ki = 1/(k_R (tau_c + theta))``). SIMC's integral time for integrating
  processes, ``Ti <= 4 (tau_c + theta)``, is kept as a floor on ``ki``. Default ``tau_c = theta``
  (SIMC's "tight control").
- :func:`pole_placement` -- the second-order model: the delay as a first-order lag,
  ``G2(s) = (k_R s + k_I) / (s (theta s + 1))``; with a PI the closed-loop characteristic polynomial
  ``theta s^3 + (1 + kp k_R) s^2 + (kp k_I + ki k_R) s + ki k_I`` is matched to
  ``theta (s + p3)(s^2 + 2 zeta w s + w^2)``: three equations linear in (kp, ki, p3), solved exactly.
  Assumption: the lag stands for the one-sample delay (valid for ``w theta`` below ~0.5).

Units: gains in %/cmH2O, %/(cmH2O s), % s/cmH2O (command domain). :meth:`TunedPID.pid` with
``feedforward=True`` gives the same design in the flow domain (gains times ``g``) behind the valve's
inverse characteristic (:class:`~ventctl.control.pid.PID` ``valve=``): the static valve nonlinearity
is then cancelled and the linear design holds on the nonlinear plant at every operating point, up to
flow saturation (``0 <= Q <= q_max``). The command-domain PID holds it only while the valve stays
near ``u0``; across a PEEP -> PIP step the tanh valve sweeps from closed to saturated, which is what
:mod:`ventctl.control.schedule` addresses.
"""

from __future__ import annotations

import functools
import warnings

from dataclasses import asdict, dataclass

import numpy as np

from ventctl.control.pid import PID
from ventctl.defaults import DT_S, PEEP_CMH2O
from ventctl.errors import TuningError
from ventctl.jsonsafe import jsonable
from ventctl.lazy import lazy_module
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.plant import OperatingPoint, Plant
from ventctl.physics.valve import TanhValve
from ventctl.units import compliance_to_user

control = lazy_module("control")

#: default design point: the tanh valve's steepest command, % (the largest gain: conservative)
U0_DEFAULT_PCT = TanhValve().u_mid
#: default IMC filter time constant, in sample delays (lambda = LAMBDA_THETA * theta)
LAMBDA_THETA = 3.0
#: default SIMC closed-loop time constant, in sample delays (tau_c = TAU_C_THETA * theta)
TAU_C_THETA = 2.0
#: SIMC integral time for integrating processes, in (tau_c + theta)
SIMC_TI_FACTOR = 4.0
#: default pole-placement damping ratio
POLE_ZETA = 0.8
#: default pole-placement natural frequency, in 1/theta
POLE_W_THETA = 0.25
#: factor the default pole-placement frequency shrinks by until a PI realises it
POLE_W_SHRINK = 0.9
#: largest sensitivity peak the automatic pole-placement frequency accepts
POLE_MS_MAX = 1.8
#: frequency grid for disk margins and Ms: decades below and above the Nyquist frequency
FREQ_DECADES_BELOW = 4
#: number of frequency points
FREQ_POINTS = 2000
#: loop gain at the Nyquist frequency below which it is no phase crossover (a delay of half a sample
#: interpolates it to 0), dimensionless
NYQUIST_GAIN_FLOOR = 1e-9
#: time a predicted step response is simulated for, s
STEP_HORIZON_S = 1.0


@dataclass(frozen=True)
class LinearPlant:
    """The whole plant (valve + every effect of the lung) linearised at one operating point, as the
    tuning rules and the loop analysis see it.

    Built by :meth:`from_plant` from :meth:`ventctl.physics.plant.Plant.linearize` at the plant's own
    operating point (:meth:`~ventctl.physics.plant.Plant.operating_point`). The margins are always
    computed on ``sys`` itself (every state, delays as Padé); the analytic rules need the
    single-compartment form ``G(s) ~ k_R + k_I/s``, which is **derived** from the delay-free
    linearisation: for a plant that integrates (no leak) its low-frequency expansion
    ``G(s) = k_I/s + k_R + O(s)`` (k_I = g / static compliance; a circuit compliance Ct in front of
    an airway resistance R_aw gives ``k_R = g R_aw (C/(C + Ct))^2``); otherwise (a leak), or with an
    explicit ``w_ref``, the fit at that frequency, ``k_R = Re G(j w_ref)``, ``k_I = -w_ref Im G(j w_ref)``.
    Both are exact for a single compartment (``k_R = g R``, ``k_I = g / C``). The effective R and C
    are ``k_R / g`` and ``g / k_I``.

    Attributes
    ----------
    sys : control.StateSpace
        Continuous plant, u_in deviation (%) -> P deviation (cmH2O), delays as Padé (Bode plots).
    sysd : control.StateSpace
        The same plant sampled at ``dt`` as the simulators sample it (zoh, delays exact on the sample
        grid): what the loop analysis uses.
    dt : float
        Sample period, s.
    op : OperatingPoint
        Where it was linearised (u0 %, valve gain (L/s)/%, pressure cmH2O, flows L/s).
    delay : float
        The plant's pure delays (sensor delay + valve dead time), s.
    k_R : float
        Resistive (instantaneous) gain, cmH2O/%.
    k_I : float
        Integrating gain, cmH2O/(% s).
    w_ref : float
        Frequency k_R and k_I are taken at, rad/s (0: the low-frequency expansion).
    """

    sys: control.StateSpace
    sysd: control.StateSpace
    dt: float
    op: OperatingPoint
    delay: float
    k_R: float
    k_I: float
    w_ref: float

    @classmethod
    def from_plant(cls, plant: Plant, u0, pressure: float | None = None, dt: float = DT_S,
                   w_ref: float | None = None) -> "LinearPlant":
        """Linearise ``plant`` at command ``u0`` (%) -- or at an :class:`OperatingPoint` -- on the rise
        through ``pressure`` (cmH2O; see :meth:`~ventctl.physics.plant.Plant.operating_point`).

        ``w_ref`` (rad/s): where to take k_R, k_I; default the low-frequency expansion of an integrating
        plant, else the SIMC design crossover ``1/((TAU_C_THETA + 1) theta)``.

        Raises
        ------
        TuningError
            Non-positive dt, u0 outside [0, 100] %, a valve gain of 0 at u0 (closed or saturated
            valve: no linear model to design on), or a plant that does not integrate at ``w_ref``.
        """
        if not (np.isfinite(dt) and dt > 0):
            raise TuningError(f"dt={dt!r} s must be > 0")
        if isinstance(u0, OperatingPoint):
            op = u0
        else:
            if not (0.0 <= u0 <= 100.0):
                raise TuningError(f"operating point u0={u0!r} % must be in [0, 100]")
            g = float(plant.valve.gain(u0))
            if not g > 1e-9:
                raise TuningError(f"the valve's gain at u0={u0:g} % is {g:g} (L/s)/%: no linear plant there; "
                                  f"choose an operating point where the valve is neither closed nor saturated")
            op = plant.operating_point(float(u0), pressure)
        delay = plant.lung.delay + (plant.valve.dead_time if plant.dynamic else 0.0)
        sys0 = plant.linearize(op, delays=False)
        split = None if w_ref is not None else _integrator_split(sys0)
        if split is not None:
            (k_R, k_I), w = split, 0.0
        else:
            w = 1.0 / ((TAU_C_THETA + 1.0) * (dt + delay)) if w_ref is None else float(w_ref)
            G = complex(np.asarray(sys0(1j * w)).ravel()[0])
            k_R, k_I = max(G.real, 0.0), -w * G.imag
        if not k_I > 0:
            raise TuningError(f"plant with {plant.lung.name} at u0={op.u0:g} %: no integrating action "
                              f"(k_I = {k_I:.3g}); the analytic rules need a filling lung")
        return cls(sys=plant.linearize(op), sysd=plant.linearize(op, dt=float(dt)), dt=float(dt), op=op,
                   delay=float(delay), k_R=float(max(k_R, 0.0)), k_I=float(k_I), w_ref=float(w))

    @property
    def u0(self) -> float:
        """Operating point (valve command), %."""
        return self.op.u0

    @property
    def g(self) -> float:
        """Valve small-signal gain at u0, (L/s)/%."""
        return self.op.valve_gain

    @property
    def R(self) -> float:
        """Effective resistance the valve sees, cmH2O/(L/s)."""
        return self.k_R / self.g

    @property
    def C(self) -> float:
        """Effective compliance the valve fills, mL/cmH2O."""
        return compliance_to_user(self.g / self.k_I)

    @property
    def tau_z(self) -> float:
        """Time constant of the plant's zero, ``k_R / k_I`` (R C for one compartment), s."""
        return self.k_R / self.k_I

    @property
    def theta(self) -> float:
        """Loop delay: the one-sample computation delay plus the plant's pure delays, s."""
        return self.dt + self.delay

    def tf(self) -> control.TransferFunction:
        """Continuous plant, %-> cmH2O (delays as Padé)."""
        return control.tf(self.sys)

    def discrete(self) -> control.TransferFunction:
        """Sampled plant from u[t] to the measured p[t] (``sysd``) as a transfer function in z (computed
        once)."""
        return self._discrete

    @functools.cached_property
    def _discrete(self) -> control.TransferFunction:
        return control.ss2tf(self.sysd)


def _integrator_split(sys: control.StateSpace):
    """``(k_R, k_I)`` of the low-frequency expansion ``G(s) = k_I/s + k_R + O(s)`` of an integrating
    plant (one pole at 0), from its transfer function ``N(s) / (s D(s))``: ``k_I = N(0)/D(0)``,
    ``k_R = (N'(0) - k_I D'(0)) / D(0)``; None when the plant does not integrate (a leak)."""
    G = control.tf(sys)
    num, den = (np.atleast_1d(np.asarray(c[0][0], float)) for c in (G.num, G.den))
    scale = np.max(np.abs(den))
    if abs(den[-1]) > 1e-10 * scale or len(den) < 2:
        return None
    D = den[:-1]
    if abs(D[-1]) <= 1e-12 * scale:
        return None  # a double integrator: no single-compartment form
    n0 = num[-1]
    n1 = num[-2] if len(num) > 1 else 0.0
    d1 = D[-2] if len(D) > 1 else 0.0
    k_I = n0 / D[-1]
    return (n1 - k_I * d1) / D[-1], k_I


def single_compartment_plant(R: float, C: float, u0: float = U0_DEFAULT_PCT, dt: float = DT_S, valve=None,
                             peep: float = PEEP_CMH2O) -> LinearPlant:
    """:class:`LinearPlant` of the single compartment (R cmH2O/(L/s), C mL/cmH2O, rest at ``peep``)
    behind ``valve`` (default tanh) at command ``u0`` (%): a shorthand of :meth:`LinearPlant.from_plant`.

    Raises
    ------
    TuningError
        Non-positive R or C (and see :meth:`LinearPlant.from_plant`).
    """
    if not (R > 0 and C > 0):
        raise TuningError(f"R={R!r} cmH2O/(L/s) and C={C!r} mL/cmH2O must both be > 0")
    # a single compartment's linearisation does not depend on the pressure of the rise
    return LinearPlant.from_plant(Plant(SingleCompartment(R, C, peep), valve), u0, pressure=peep, dt=dt)


# ----------------------------------------------------------------------------- designs
@dataclass(frozen=True)
class TunedPID:
    """A tuned PID and its analysis on the sampled linear loop.

    Attributes
    ----------
    method : str
    kp, ki, kd : float
        Gains, %/cmH2O, %/(cmH2O s), % s/cmH2O.
    plant : LinearPlant
    params : dict
        Design parameters (lambda, tau_c, zeta, w, ... in s, rad/s).
    margins : Margins
    predicted : dict
        Predicted linear set-point step response: ``overshoot`` (%), ``rise_time`` (s, 10-90 %),
        ``settling_time`` (s, 2 %), from ``control.step_info`` (NaN-free: None when unstable).
    """

    method: str
    kp: float
    ki: float
    kd: float
    plant: LinearPlant
    params: dict
    margins: "Margins"
    predicted: dict

    def pid(self, feedforward: bool = False, valve=None, **kw) -> PID:
        """The :class:`PID` with these gains at the plant's dt (keyword arguments pass through).

        With ``feedforward`` the flow-domain PID (gains times the valve gain g at u0) behind the
        valve's inverse characteristic (``valve``, default tanh)."""
        return make_pid(self.gains(), self.plant.dt, self.plant.g if feedforward else None,
                        valve or TanhValve(), **kw)

    def gains(self) -> dict:
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}


def make_pid(gains: dict, dt: float, ff_gain: float | None = None, valve=None, **kw) -> PID:
    """The :class:`PID` with command-domain ``gains`` (kp %/cmH2O, ki %/(cmH2O s), kd % s/cmH2O).

    With ``ff_gain`` (the valve gain at the design point, (L/s)/%) it is the same loop in the flow
    domain behind ``valve``'s inverse characteristic: gains times ``ff_gain`` (then ``bias`` is
    dropped: the inverse replaces it). Keyword arguments (b, bias, tf, ...) pass through."""
    kp, ki, kd = gains["kp"], gains["ki"], gains.get("kd", 0.0)
    if ff_gain is not None:
        kw.pop("bias", None)
        g = float(ff_gain)
        return PID(kp=kp * g, ki=ki * g, kd=kd * g, dt=dt, valve=valve or TanhValve(), **kw)
    return PID(kp=kp, ki=ki, kd=kd, dt=dt, **kw)


def feedforward_scale(plant: LinearPlant, ff_gain: float | None) -> float:
    """Loop-gain factor of a PID behind the valve inverse designed at valve gain ``ff_gain``, on a plant
    linearised where the valve gain is ``plant.g``: the inverse makes the loop see ``ff_gain / g`` times
    the plant (1 without feed-forward)."""
    return 1.0 if ff_gain is None else float(ff_gain) / plant.g


def _pi_match(K, w: float) -> tuple[float, float]:
    """The PI ``kp + ki/s`` equal to the complex value ``K`` of a controller at frequency w."""
    kp = float(np.real(K))
    ki = float(-w * np.imag(K))
    return kp, ki


def imc(plant: LinearPlant, lam: float | None = None) -> TunedPID:
    """IMC / lambda PI (see the module docstring); ``lam`` the filter time constant, s
    (default ``LAMBDA_THETA * theta``)."""
    th = plant.theta
    lam = LAMBDA_THETA * th if lam is None else float(lam)
    if not lam > 0:
        raise TuningError(f"IMC lambda must be > 0 s, got {lam!r}")
    gamma = 2 * lam + th
    wc = 1.0 / (lam + th)
    s = 1j * wc
    K = (gamma * s + 1) / (plant.k_I * (lam + th) ** 2 * s * (plant.tau_z * s + 1))
    kp, ki = _pi_match(K, wc)
    if kp < 0:
        # K* has more than 90 deg of lag at w_c (slow zero, tau_z w_c >> 1): no PI matches its phase;
        # keep its magnitude with an I-only controller (the IMC rule for a static gain + delay)
        kp, ki = 0.0, float(wc * abs(K))
    return _finish("imc", kp, ki, 0.0, plant, {"lambda_s": lam, "gamma_s": gamma, "w_c_rad_s": wc})


def simc(plant: LinearPlant, tau_c: float | None = None) -> TunedPID:
    """SIMC PI (see the module docstring); ``tau_c`` the desired closed-loop time constant, s
    (default ``TAU_C_THETA * theta``)."""
    th = plant.theta
    tau_c = TAU_C_THETA * th if tau_c is None else float(tau_c)
    if not tau_c > 0:
        raise TuningError(f"SIMC tau_c must be > 0 s, got {tau_c!r}")
    wc = 1.0 / (tau_c + th)
    Kc = 1.0 / (plant.k_I * (tau_c + th))
    x = plant.tau_z * wc
    kp = Kc / (1 + x * x)
    ki = max(kp * x * wc, kp / (SIMC_TI_FACTOR * (tau_c + th)))
    return _finish("simc", kp, ki, 0.0, plant, {"tau_c_s": tau_c, "w_c_rad_s": wc, "x": x})


def pole_placement(plant: LinearPlant, zeta: float = POLE_ZETA, w: float | None = None) -> TunedPID:
    """PI pole placement on the second-order model (see the module docstring).

    Parameters
    ----------
    zeta : float
        Damping ratio of the dominant pair.
    w : float, optional
        Natural frequency of the dominant pair, rad/s (default: ``POLE_W_THETA / theta``, lowered
        by ``POLE_W_SHRINK`` steps until the PI gains are non-negative and the exact sampled loop has
        ``Ms <= POLE_MS_MAX``: with a slow plant zeros
        (large R C) a PI cannot place a fast pair, the third pole would need kp < 0).

    Raises
    ------
    TuningError
        When the requested poles need a negative gain or a non-positive third pole.
    """
    th = plant.theta
    auto = w is None
    w = POLE_W_THETA / th if w is None else float(w)
    kp, ki, p3 = _place(plant, zeta, w)

    def bad(kp, ki, p3):
        if kp < -1e-12 or ki <= 0 or p3 <= 0:
            return True
        m = margins(loop(max(kp, 0.0), ki, 0.0, plant))
        return not m.stable or m.ms > POLE_MS_MAX

    # default w: the fastest dominant pair up to POLE_W_THETA/theta that a PI realises (kp >= 0) and
    # that keeps the exact sampled loop robust (Ms <= POLE_MS_MAX: the lag model of the delay holds)
    while auto and bad(kp, ki, p3) and w > 1e-3 / th:
        w *= POLE_W_SHRINK
        kp, ki, p3 = _place(plant, zeta, w)
    if kp < -1e-12 or ki <= 0 or p3 <= 0:
        raise TuningError(f"pole placement zeta={zeta:g}, w={w:g} rad/s needs kp={kp:.3g}, ki={ki:.3g}, "
                          f"third pole {p3:.3g} rad/s: not realisable with a PI; lower w")
    return _finish("pole", max(float(kp), 0.0), float(ki), 0.0, plant,
                   {"zeta": zeta, "w_rad_s": w, "p3_rad_s": float(p3)})


def _place(plant: LinearPlant, zeta: float, w: float):
    th, kR, kI = plant.theta, plant.k_R, plant.k_I
    # unknowns (kp, ki, p3)
    A = np.array([[kR, 0.0, -th],
                  [kI, kR, -2 * th * zeta * w],
                  [0.0, kI, -th * w * w]])
    b = np.array([2 * th * zeta * w - 1.0, th * w * w, 0.0])
    return np.linalg.solve(A, b)


METHODS = {"imc": imc, "simc": simc, "pole": pole_placement}


def design(method: str, plant: LinearPlant, **kw) -> TunedPID:
    """Run the analytic ``method`` (``imc``, ``simc``, ``pole``) on ``plant``."""
    if method not in METHODS:
        raise TuningError(f"unknown analytic method {method!r}; valid: {', '.join(METHODS)}")
    return METHODS[method](plant, **kw)


# ----------------------------------------------------------------------------- analysis
@dataclass(frozen=True)
class Margins:
    """Robustness of a sampled loop ``L(z) = K(z) z^-1 P(z)``.

    Attributes
    ----------
    stable : bool
        Every closed-loop pole inside the unit circle.
    gain_margin : float
        Upper gain margin: the factor the loop gain may grow by (inf when no phase crossover limits it).
    gain_margin_db : float
        The same in dB.
    lower_gain_margin : float
        Lower gain margin of a conditionally stable loop: the factor the loop gain may shrink to
        (0 when any reduction is tolerated). The type-2 loops here (plant integrator + PI) start at
        -180 deg at low frequency, so an I-dominated design has one.
    phase_margin_deg : float
        Phase margin, degrees.
    delay_margin_s : float
        Extra loop delay that destabilises the loop, ``pm / w_gc``, s.
    crossover_rad_s : float
        Gain-crossover frequency, rad/s.
    disk_margin : float
        Balanced disk margin alpha (skew 0).
    disk_gain_margin : float
        Disk-based gain margin, factor.
    disk_phase_margin_deg : float
        Disk-based phase margin, degrees.
    ms : float
        Sensitivity peak ``max |1/(1+L)|`` (1/ms is the distance of the Nyquist curve to -1).
    max_pole_radius : float
        Largest closed-loop pole modulus (>= 1: unstable).
    """

    stable: bool
    gain_margin: float
    gain_margin_db: float
    lower_gain_margin: float
    phase_margin_deg: float
    delay_margin_s: float
    crossover_rad_s: float
    disk_margin: float
    disk_gain_margin: float
    disk_phase_margin_deg: float
    ms: float
    max_pole_radius: float

    def to_dict(self) -> dict:
        """JSON-friendly (:func:`ventctl.jsonsafe.jsonable`): +inf as the string "inf", NaN as None."""
        return jsonable(asdict(self))


def controller_tf(kp: float, ki: float, kd: float, dt: float, tf: float | None = None) -> control.TransferFunction:
    """Feedback part of :class:`PID` as a discrete transfer function from e = -y to u.

    ``kp + ki dt/(z - 1) + kd (1 - z^-1)/dt * alpha/(1 - (1 - alpha) z^-1)`` with
    ``alpha = dt/(tf + dt)`` (default tf = 2 dt): exactly the PID's update order (the integral used at
    step t holds the errors before t).
    """
    tf = 2.0 * dt if tf is None else tf
    a = dt / (tf + dt)
    z = control.TransferFunction([1, 0], [1], dt)
    K = kp + ki * dt / (z - 1)
    if kd:
        K = K + (kd / dt) * a * (z - 1) / (z - (1 - a))
    return K


def loop(kp: float, ki: float, kd: float, plant: LinearPlant, tf: float | None = None,
         scale: float = 1.0) -> control.TransferFunction:
    """Sampled loop transfer function ``L(z) = K(z) z^-1 scale P(z)``: the PID exactly as implemented,
    the one-sample computation delay and the zoh-sampled whole plant (``scale``: see
    :func:`feedforward_scale`)."""
    P = plant.discrete() * scale
    delay = control.TransferFunction([1], [1, 0], plant.dt)
    return control.minreal(controller_tf(kp, ki, kd, plant.dt, tf) * delay * P, verbose=False)


def margins(L: control.TransferFunction) -> Margins:
    """Margins, disk margins, Ms and stability of the unit negative feedback around ``L``."""
    dt = L.dt
    cl = control.feedback(L, 1)
    poles = control.poles(cl)
    rmax = float(np.max(np.abs(poles))) if len(poles) else 0.0
    stable = rmax < 1.0 - 1e-9
    w_nyq = np.pi / dt
    omega = np.logspace(np.log10(w_nyq) - FREQ_DECADES_BELOW, np.log10(w_nyq * 0.999), FREQ_POINTS)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        # python-control falls back from its polynomial to its frequency-response method when the
        # polynomial one is ill-conditioned (high-order sampled loops): that is the right choice here
        warnings.filterwarnings("ignore", message="stability_margins: Falling back", category=UserWarning)
        gms, pms, _sms, _wpcs, wgcs, _wms = control.stability_margins(L, returnall=True)
        gms, pms, wgcs = (np.atleast_1d(np.asarray(a, float)) for a in (gms, pms, wgcs))
        # at the Nyquist frequency (z = -1) a real-coefficient L is real; on the negative real axis it
        # is a phase crossover that stability_margins does not report (the band edge): a sampled loop
        # with a resistive feed-through (kp k_R) reaches -180 deg exactly there
        l_nyq = complex(np.asarray(L(-1.0)).ravel()[0])
        if np.isfinite(l_nyq) and l_nyq.real < -NYQUIST_GAIN_FLOOR:
            gms = np.append(gms, 1.0 / abs(l_nyq.real))
        up = gms[gms > 1.0]
        low = gms[(gms < 1.0) & (gms > 0.0)]
        gm = float(np.min(up)) if len(up) else np.inf
        gm_low = float(np.max(low)) if len(low) else 0.0
        if len(pms):
            i = int(np.argmin(np.abs(pms)))
            pm, wgc = float(pms[i]), float(wgcs[i])
        else:
            pm, wgc = np.inf, None
        Lw = L(np.exp(1j * omega * dt))
        ms = float(np.max(np.abs(1.0 / (1.0 + Lw))))
        try:
            dm, dgm, dpm = control.disk_margins(L, omega, skew=0.0)
        except Exception:  # pragma: no cover - python-control versions without disk_margins
            dm = dgm = dpm = np.nan
    wgc = float(wgc) if wgc is not None else np.nan
    dmargin = np.deg2rad(pm) / wgc if (np.isfinite(wgc) and wgc > 0 and pm > 0) else (np.inf if not np.isfinite(wgc) else 0.0)
    return Margins(stable=bool(stable), gain_margin=gm, gain_margin_db=float(20 * np.log10(gm)),
                   lower_gain_margin=gm_low,
                   phase_margin_deg=pm, delay_margin_s=float(dmargin), crossover_rad_s=wgc,
                   disk_margin=float(dm), disk_gain_margin=float(dgm), disk_phase_margin_deg=float(dpm), ms=ms,
                   max_pole_radius=rmax)


def _pi_loop_response(plant: LinearPlant, kp, ki, n_freq: int, scale: float):
    """Stability and frequency response of the PI loops of :func:`pi_loop_ms` (one row per candidate)."""
    kp = np.atleast_1d(np.asarray(kp, float))
    ki = np.atleast_1d(np.asarray(ki, float))
    dt = plant.dt
    P = plant.discrete()
    N, D = (np.atleast_1d(np.asarray(c[0][0], float)) for c in (P.num, P.den))
    N, D = scale * N / D[0], D / D[0]
    base = np.polymul([1.0, -1.0, 0.0], D)
    pa, pb = np.polymul([1.0, -1.0], N), dt * N
    n = len(base)
    pad = lambda c: np.concatenate([np.zeros(n - len(c)), c])  # noqa: E731
    coef = base[None, :] + kp[:, None] * pad(pa)[None, :] + ki[:, None] * pad(pb)[None, :]
    comp = np.zeros((len(kp), n - 1, n - 1))
    comp[:, 0, :] = -coef[:, 1:] / coef[:, :1]
    comp[:, np.arange(1, n - 1), np.arange(n - 2)] = 1.0
    stable = np.max(np.abs(np.linalg.eigvals(comp)), axis=1) < 1.0 - 1e-9
    w = np.logspace(np.log10(np.pi / dt) - FREQ_DECADES_BELOW, np.log10(0.999 * np.pi / dt), n_freq)
    z = np.exp(1j * w * dt)
    Pz = np.polyval(N, z) / np.polyval(D, z)
    L = (kp[:, None] + ki[:, None] * dt / (z[None, :] - 1)) / z[None, :] * Pz[None, :]
    return stable, w, L


def pi_loop_ms(plant: LinearPlant, kp, ki, n_freq: int = 400, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised over PI candidates: (stable, Ms) of :func:`loop` with kd = 0 on ``plant``.

    With the sampled plant ``P(z) = N(z)/D(z)`` the loop is ``(kp (z-1) + ki dt) N / (z (z-1) D)``;
    stability from the roots of the closed-loop characteristic polynomial
    ``z (z-1) D + (kp (z-1) + ki dt) scale N`` (one companion matrix per candidate); ``Ms`` the peak of
    ``|1/(1+L)|`` on a log frequency grid up to the Nyquist frequency.
    """
    stable, _, L = _pi_loop_response(plant, kp, ki, n_freq, scale)
    return stable, np.max(np.abs(1.0 / (1.0 + L)), axis=1)


def pi_loop_pm(plant: LinearPlant, kp, ki, n_freq: int = 4000, scale: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Vectorised over PI candidates: (stable, phase margin in deg) of :func:`loop` with kd = 0.

    The phase margin is the smallest angular distance of ``L`` from -1 where ``|L|`` crosses 1 on the
    frequency grid of :func:`pi_loop_ms` (inf without a crossover): a screening figure, equal to
    :func:`margins` to the grid's resolution (check the chosen candidate with :func:`margins`).
    """
    stable, _, L = _pi_loop_response(plant, kp, ki, n_freq, scale)
    mag = np.abs(L)
    cross = (mag[:, :-1] - 1.0) * (mag[:, 1:] - 1.0) <= 0.0
    dist = 180.0 - np.abs(np.angle(L[:, :-1], deg=True))
    pm = np.where(cross, dist, np.inf).min(axis=1)
    return stable, pm


def setpoint_tf(kp: float, ki: float, kd: float, plant: LinearPlant, b: float = 1.0, tf: float | None = None):
    """Linear closed loop from the set-point r to the airway pressure p (deviations from PEEP):
    ``P (b kp + ki dt/(z-1)) / (1 + K z^-1 P)`` -- the derivative acts on the measurement only."""
    P = plant.discrete()
    Kr = b * kp + ki * plant.dt / (control.TransferFunction([1, 0], [1], plant.dt) - 1)
    L = loop(kp, ki, kd, plant, tf)
    return control.minreal(P * Kr / (1 + L), verbose=False)


def predict_step(kp: float, ki: float, kd: float, plant: LinearPlant, horizon: float = STEP_HORIZON_S,
                 b: float = 1.0, tf: float | None = None) -> dict:
    """Predicted linear set-point step (final value 1 on a type-1 loop): ``control.step_info`` of the
    closed loop; ``{"overshoot": %, "rise_time": s, "settling_time": s}`` (None when unstable)."""
    T = setpoint_tf(kp, ki, kd, plant, b, tf)
    if np.max(np.abs(control.poles(T)), initial=0.0) >= 1.0:
        return {"overshoot": None, "rise_time": None, "settling_time": None}
    t = np.arange(int(round(horizon / plant.dt)) + 1) * plant.dt
    resp = control.step_response(T, T=t)
    y = np.asarray(resp.outputs, float).ravel()
    if y.max() < 0.9:
        # step_info needs the 90 % level to be reached within the horizon
        return {"overshoot": 0.0, "rise_time": None, "settling_time": None}
    info = control.step_info(y, T=resp.time, yfinal=1.0)
    return {"overshoot": float(info["Overshoot"]), "rise_time": float(info["RiseTime"]),
            "settling_time": float(info["SettlingTime"]) if np.isfinite(info["SettlingTime"]) else None}


def analyse(kp: float, ki: float, kd: float, plant: LinearPlant, tf: float | None = None) -> tuple[Margins, dict]:
    """Margins and predicted step of a gain set on ``plant``."""
    for name, v in (("kp", kp), ("ki", ki), ("kd", kd)):
        if not (np.isfinite(v) and v >= 0):
            raise TuningError(f"gain {name}={v!r} must be finite and >= 0")
    m = margins(loop(kp, ki, kd, plant, tf))
    return m, predict_step(kp, ki, kd, plant, tf=tf)


def _finish(method: str, kp: float, ki: float, kd: float, plant: LinearPlant, params: dict) -> TunedPID:
    if not (np.isfinite(kp) and np.isfinite(ki) and ki >= 0):
        raise TuningError(f"{method}: the design gives non-finite or negative gains kp={kp!r}, ki={ki!r}")
    m, pred = analyse(kp, ki, kd, plant)
    return TunedPID(method=method, kp=float(kp), ki=float(ki), kd=float(kd), plant=plant, params=params,
                  margins=m, predicted=pred)
