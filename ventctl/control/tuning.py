"""Analytic PID tuning on the lung-plus-valve plant linearised at an operating point.

The plant
---------
A single-compartment lung fed by the inspiratory valve, linearised at the valve command ``u0`` (%)::

    G(s) = g Z(s) = g (R C s + 1) / (C s) = k_R + k_I / s,     k_R = g R,  k_I = g / C,  tau_z = R C

with ``g = valve.gain(u0)`` ((L/s)/%), R in cmH2O/(L/s), C in L/cmH2O: a resistive feed-through k_R
(cmH2O/%) in parallel with an integrator k_I (cmH2O/(% s)); equivalently an integrator with a lead
zero at ``-1/tau_z``. The sampled loop adds the one-sample computation delay ``theta = dt`` (the
command ``u[t]`` is computed from ``p[t-1]``, see :mod:`ventctl.sim.closed_loop`); the feed-through
path reacts within the sample, so the zero-order hold adds nothing to it.

Every design is then checked on the **exact sampled loop** ``L(z) = K(z) z^-1 P(z)`` with
``P(z) = c2d(g Z, dt, zoh)`` and ``K(z)`` the discrete PID exactly as :class:`~ventctl.control.pid.PID`
implements it (integral of past errors, derivative of the filtered measurement): margins (gain,
phase, delay via ``control.stability_margins``; disk margins via ``control.disk_margins``), the
sensitivity peak ``Ms = max |1/(1+L)|``, closed-loop poles, and the predicted set-point step (via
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

Units: gains in %/cmH2O, %/(cmH2O s), % s/cmH2O (command domain). :meth:`Design.pid` with
``feedforward=True`` gives the same design in the flow domain (gains times ``g``) behind the valve's
inverse characteristic (:class:`~ventctl.control.pid.PID` ``valve=``): the static valve nonlinearity
is then cancelled and the linear design holds on the nonlinear plant at every operating point, up to
flow saturation (``0 <= Q <= q_max``). The command-domain PID holds it only while the valve stays
near ``u0``; across a PEEP -> PIP step the tanh valve sweeps from closed to saturated, which is what
:mod:`ventctl.control.schedule` addresses.
"""

from __future__ import annotations

import warnings

from dataclasses import asdict, dataclass

import numpy as np

from ventctl.control.pid import PID
from ventctl.errors import VentctlError
from ventctl.lazy import lazy_module
from ventctl.physics.lung import SingleCompartment
from ventctl.physics.valve import TanhValve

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
#: time a predicted step response is simulated for, s
STEP_HORIZON_S = 1.0


class TuningError(VentctlError):
    """A design that cannot be computed for this plant (e.g. a non-positive gain results)."""


@dataclass(frozen=True)
class LinearPlant:
    """The lung-plus-valve plant linearised at a valve command.

    Attributes
    ----------
    R : float
        Resistance, cmH2O/(L/s).
    C : float
        Compliance, mL/cmH2O.
    u0 : float
        Operating point (valve command), %.
    g : float
        Valve small-signal gain at u0, (L/s)/%.
    dt : float
        Sample period, s.
    """

    R: float
    C: float
    u0: float
    g: float
    dt: float

    @property
    def C_L(self) -> float:
        """Compliance, L/cmH2O."""
        return self.C / 1000.0

    @property
    def k_R(self) -> float:
        """Resistive (instantaneous) gain, cmH2O/%."""
        return self.g * self.R

    @property
    def k_I(self) -> float:
        """Integrating gain, cmH2O/(% s)."""
        return self.g / self.C_L

    @property
    def tau_z(self) -> float:
        """Time constant of the plant's zero, R C, s."""
        return self.R * self.C_L

    @property
    def theta(self) -> float:
        """Loop delay: the one-sample computation delay, s."""
        return self.dt

    def tf(self) -> control.TransferFunction:
        """Continuous plant ``g Z(s)``, %-> cmH2O (no delay)."""
        return self.g * SingleCompartment(self.R, self.C).to_tf()

    def discrete(self) -> control.TransferFunction:
        """Sampled plant from u[t] to p[t] (zoh), ``P(z) = k_R + k_I dt / (z - 1)``."""
        return control.c2d(control.ss(self.tf()), self.dt, method="zoh")


def linearize(R: float, C: float, u0: float = U0_DEFAULT_PCT, dt: float = 0.03, valve=None) -> LinearPlant:
    """The single-compartment lung behind ``valve`` (default tanh) linearised at command ``u0`` (%).

    Raises
    ------
    TuningError
        Non-positive R, C or dt, or a valve gain of 0 at u0 (closed or saturated valve: no linear
        model to design on).
    """
    if not (R > 0 and C > 0 and dt > 0):
        raise TuningError(f"R={R!r} cmH2O/(L/s), C={C!r} mL/cmH2O and dt={dt!r} s must all be > 0")
    if not (0.0 <= u0 <= 100.0):
        raise TuningError(f"operating point u0={u0!r} % must be in [0, 100]")
    valve = valve or TanhValve()
    g = float(valve.gain(u0))
    if not g > 1e-9:
        raise TuningError(f"the valve's gain at u0={u0:g} % is {g:g} (L/s)/%: no linear plant there; "
                          f"choose an operating point where the valve is neither closed nor saturated")
    return LinearPlant(R=float(R), C=float(C), u0=float(u0), g=g, dt=float(dt))


# ----------------------------------------------------------------------------- designs
@dataclass(frozen=True)
class Design:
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
        if feedforward:
            g = self.plant.g
            return PID(kp=self.kp * g, ki=self.ki * g, kd=self.kd * g, dt=self.plant.dt,
                       valve=valve or TanhValve(), **kw)
        return PID(kp=self.kp, ki=self.ki, kd=self.kd, dt=self.plant.dt, **kw)

    def gains(self) -> dict:
        return {"kp": self.kp, "ki": self.ki, "kd": self.kd}


def _pi_match(K, w: float) -> tuple[float, float]:
    """The PI ``kp + ki/s`` equal to the complex value ``K`` of a controller at frequency w."""
    kp = float(np.real(K))
    ki = float(-w * np.imag(K))
    return kp, ki


def imc(plant: LinearPlant, lam: float | None = None) -> Design:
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


def simc(plant: LinearPlant, tau_c: float | None = None) -> Design:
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


def pole_placement(plant: LinearPlant, zeta: float = POLE_ZETA, w: float | None = None) -> Design:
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


def design(method: str, plant: LinearPlant, **kw) -> Design:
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
        """JSON-friendly: infinities as the string "inf"."""
        out = {}
        for k, v in asdict(self).items():
            if isinstance(v, bool):
                out[k] = v
            elif v is None or not np.isfinite(v):
                out[k] = "inf" if (v is not None and np.isposinf(v)) else None
            else:
                out[k] = float(v)
        return out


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


def loop(kp: float, ki: float, kd: float, plant: LinearPlant, tf: float | None = None) -> control.TransferFunction:
    """Sampled loop transfer function ``L(z) = K(z) z^-1 P(z)``."""
    P = control.ss2tf(plant.discrete())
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


def setpoint_tf(kp: float, ki: float, kd: float, plant: LinearPlant, b: float = 1.0, tf: float | None = None):
    """Linear closed loop from the set-point r to the airway pressure p (deviations from PEEP):
    ``P (b kp + ki dt/(z-1)) / (1 + K z^-1 P)`` -- the derivative acts on the measurement only."""
    P = control.ss2tf(plant.discrete())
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


def _finish(method: str, kp: float, ki: float, kd: float, plant: LinearPlant, params: dict) -> Design:
    if not (np.isfinite(kp) and np.isfinite(ki) and ki >= 0):
        raise TuningError(f"{method}: the design gives non-finite or negative gains kp={kp!r}, ki={ki!r}")
    m, pred = analyse(kp, ki, kd, plant)
    return Design(method=method, kp=float(kp), ki=float(ki), kd=float(kd), plant=plant, params=params,
                  margins=m, predicted=pred)
