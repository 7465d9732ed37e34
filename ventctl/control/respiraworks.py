"""The RespiraWorks ventilator's pressure controller (firmware of 2020-07-01) as a ventctl controller.

Checked against RespiraWorks/Ventilator at commit 8c17f209 (the "Built at revision 8c17f20" the
2020-07-01 Control-Tests files name), ``controller/lib/core/controller.cpp`` (``Controller::Run``) and
``controller/lib/pid/pid.cpp`` (``PID::Compute``, adapted from the Arduino PID library). The law, per
10 ms loop (``LOOP_PERIOD``), air (blower) mode::

    e    = (set point − patient pressure)          in kPa (Compute is called with .kPa() values)
    S   <- clamp(S + ki · e · dt, 0, 1)             (dt = 0 on the first call after a reset)
    out  = clamp(S + kp · e, 0, 1)                  (kd = 0: no derivative term)
    inhale pinch valve = clamp(out + 0.05, 0, 1)    exhale pinch valve = 1 − 0.55 · out − 0.4
    blower power = 1

with ``kp = 0.04`` (1/kPa, debug variable ``blower_valve_kp``) and the gain-scheduled
``ki = clamp(PIP − PEEP − 5, 10, 20)`` (1/(kPa·s); PIP, PEEP in cmH2O, from the breath's desired
state). The integrator is clamped on its own (anti-windup by clamping, not by conditional
integration), and it is reset (``PID::Reset``) only when the ventilator is off (no pressure set point):
the loop runs through inspiration *and* expiration (the PEEP phase is regulated too). The exhale
command is not clamped by the controller. The oxygen (PSOL) mode of the same file uses ``ki = 20``,
``psol = clamp(out + 0.05, 0, 1)`` and ``exhale = 1 − 0.6 · out − 0.4`` (:data:`PSOL_MAPPING`).

Because the error is in kPa, the gains per cmH2O are ``kp / 10.197`` and ``ki / 10.197``.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.errors import VentctlError
from ventctl.units import CMH2O_PER_KPA, PERCENT_PER_FRACTION

#: proportional gain, 1/kPa (controller.cpp ``dbg_blower_valve_kp`` default, also the PSOL's)
KP_PER_KPA = 0.04
#: the integral-gain schedule, 1/(kPa·s): ki = clamp(PIP − PEEP − KI_OFFSET_CMH2O, KI_MIN, KI_MAX)
KI_OFFSET_CMH2O, KI_MIN, KI_MAX = 5.0, 10.0, 20.0
#: the PSOL (oxygen) loop's fixed integral gain, 1/(kPa·s)
KI_PSOL = 20.0
#: controller loop period, s (controller.cpp ``LOOP_PERIOD``)
LOOP_PERIOD_S = 0.01
#: a firmware gain (1/kPa, or 1/(kPa·s), on the 0-1 output) per ventctl PID gain unit (%/cmH2O, or
#: %/(cmH2O s)): the error is in kPa, the output a fraction
FIRMWARE_PER_PCT_GAIN = CMH2O_PER_KPA / PERCENT_PER_FRACTION


@dataclass(frozen=True)
class ValveMapping:
    """From the PID output ``out`` (0-1) to the valve commands (0-1): inhale = clamp(out + offset, 0, 1),
    exhale = exhale_open − exhale_slope · out (unclamped, as in the firmware)."""

    inhale_offset: float = 0.05
    exhale_open: float = 1.0 - 0.4
    exhale_slope: float = 0.55

    def inhale(self, out: np.ndarray) -> np.ndarray:
        return np.clip(out + self.inhale_offset, 0.0, 1.0)

    def exhale(self, out: np.ndarray) -> np.ndarray:
        return self.exhale_open - self.exhale_slope * out

    def output_from_inhale(self, cmd: np.ndarray) -> np.ndarray:
        """The PID output a recorded inhale command implies (exact where unclamped)."""
        return np.clip(np.asarray(cmd, float) - self.inhale_offset, 0.0, 1.0)


#: air mode: blower valve (controller.cpp: ``blower_valve + 0.05f``, ``1.0f - 0.55f * blower_valve - 0.4f``)
BLOWER_MAPPING = ValveMapping()
#: oxygen mode: PSOL (controller.cpp: ``psol_valve + 0.05f``, ``1.0f - 0.6f * psol_valve - 0.4f``)
PSOL_MAPPING = ValveMapping(exhale_slope=0.6)


class ControllerSettingsError(VentctlError, ValueError):
    """PIP/PEEP or gains that the RespiraWorks controller cannot run with."""


def scheduled_ki(pip_cmh2o, peep_cmh2o) -> np.ndarray:
    """The firmware's gain schedule ki = clamp(PIP − PEEP − 5, 10, 20), 1/(kPa·s); PIP, PEEP cmH2O."""
    return np.clip(np.asarray(pip_cmh2o, float) - np.asarray(peep_cmh2o, float) - KI_OFFSET_CMH2O, KI_MIN, KI_MAX)


@dataclass
class RespiraWorksState:
    """Per-loop state: integrator sum S (0-1), whether the next step is the first after a reset, and
    the last commands (inhale and exhale valve, 0-1)."""

    integral: np.ndarray
    fresh: np.ndarray
    inhale: np.ndarray
    exhale: np.ndarray


@dataclass(frozen=True)
class RespiraWorksPI:
    """The RespiraWorks PI pressure controller (module docstring), batch-first.

    Follows ventctl's controller protocol (``init(n)`` / ``step(state, r, y, active) -> u``, see
    :class:`ventctl.control.pid.PID`) with two differences a driver must know: the loop is meant to
    run in *both* phases (``active`` False means "ventilator off": reset, inhale valve closed, exhale
    open), and it commands two valves: ``step`` returns the inhale command in % and leaves the exhale
    command (0-1) in ``state.exhale``.

    Attributes
    ----------
    ki : float or ndarray
        Integral gain, 1/(kPa·s) (shape (n,) for a batch); see :func:`scheduled_ki`.
    kp : float or ndarray
        Proportional gain, 1/kPa (shape (n,) for a batch).
    dt : float
        Loop period, s.
    mapping : ValveMapping
        PID output -> valve commands (air: :data:`BLOWER_MAPPING`).
    """

    ki: float | np.ndarray
    kp: float | np.ndarray = KP_PER_KPA
    dt: float = LOOP_PERIOD_S
    mapping: ValveMapping = BLOWER_MAPPING
    #: integrator sum (0-1) a loop starts with when :meth:`init` is given none (0: after a reset;
    #: a loop that starts in a steady expiration: the PEEP-holding output)
    integral_start: float = 0.0

    name = "respiraworks_pi"
    #: the loop regulates PEEP too: drivers keep it active through expiration
    always_on = True
    #: the exhale-valve command (0-1) is left in ``state.exhale`` for the driver's actuator
    commands_exhale = True

    def __post_init__(self):
        g, k = np.asarray(self.ki, float), np.asarray(self.kp, float)
        if not (np.all(np.isfinite(g)) and np.all(g >= 0) and np.all(np.isfinite(k)) and np.all(k >= 0)):
            raise ControllerSettingsError(f"RespiraWorks PI gains must be finite and >= 0, got kp={self.kp!r}, "
                                          f"ki={self.ki!r}")
        if not (self.dt > 0):
            raise ControllerSettingsError(f"RespiraWorks PI dt must be > 0 s, got {self.dt!r}")

    @classmethod
    def for_settings(cls, pip_cmh2o, peep_cmh2o, **kw) -> "RespiraWorksPI":
        """The controller with the firmware's scheduled ki for PIP and PEEP (cmH2O; arrays for a batch)."""
        pip, peep = np.asarray(pip_cmh2o, float), np.asarray(peep_cmh2o, float)
        if not (np.all(np.isfinite(pip)) and np.all(np.isfinite(peep)) and np.all(pip > peep)):
            raise ControllerSettingsError(f"PIP must exceed PEEP (cmH2O), got PIP={pip_cmh2o!r}, PEEP={peep_cmh2o!r}")
        ki = scheduled_ki(pip, peep)
        return cls(ki=float(ki) if ki.ndim == 0 else ki, **kw)

    def init(self, n: int, integral0=None) -> RespiraWorksState:
        """State for ``n`` loops after a reset, or, to join a running loop, with the integrator sum
        ``integral0`` (0-1) it had *after* the first step's integration (the first step then adds none,
        like the first call after a reset)."""
        z = np.zeros(n)
        integral0 = self.integral_start if integral0 is None and self.integral_start else integral0
        s = z.copy() if integral0 is None else np.clip(np.broadcast_to(np.asarray(integral0, float), (n,)), 0.0, 1.0)
        return RespiraWorksState(integral=s.copy(), fresh=np.ones(n, bool), inhale=z.copy(), exhale=np.ones(n))

    def step(self, state: RespiraWorksState, r: np.ndarray, y: np.ndarray, active: np.ndarray) -> np.ndarray:
        """One loop for every controller; updates ``state`` and returns the inhale command, % (0-100).

        Parameters
        ----------
        r, y : ndarray (n,)
            Set point and measured airway pressure, cmH2O (converted to kPa as the firmware's error).
        active : ndarray of bool (n,)
            Ventilator on. Off loops are reset and command inhale 0 %, exhale 1.
        """
        e = (np.asarray(r, float) - np.asarray(y, float)) / CMH2O_PER_KPA  # kPa
        dt = np.where(state.fresh, 0.0, self.dt)
        s = np.clip(state.integral + np.asarray(self.ki) * e * dt, 0.0, 1.0)
        out = np.clip(s + self.kp * e, 0.0, 1.0)
        state.integral = np.where(active, s, 0.0)
        state.fresh = ~np.asarray(active, bool)
        state.inhale = np.where(active, self.mapping.inhale(out), 0.0)
        state.exhale = np.where(active, self.mapping.exhale(out), 1.0)
        return state.inhale * PERCENT_PER_FRACTION


@dataclass(frozen=True)
class Reconstruction:
    """The recorded controller re-run on a recording's own pressure and set point.

    Attributes
    ----------
    inhale, exhale : ndarray
        Reconstructed commands, 0-1.
    inhale_recorded, exhale_recorded : ndarray
        The recorded ``cmd_inh_valve`` and ``cmd_exh_valve``, 0-1.
    ki : float
        Integral gain used, 1/(kPa·s).
    median_abs_error, mean_abs_error, max_abs_error : float
        Inhale-command errors, 0-1 scale.
    median_abs_error_exhale : float
        Exhale-command median absolute error, 0-1 scale.
    """

    inhale: np.ndarray
    exhale: np.ndarray
    inhale_recorded: np.ndarray
    exhale_recorded: np.ndarray
    ki: float
    median_abs_error: float
    mean_abs_error: float
    max_abs_error: float
    median_abs_error_exhale: float

    def to_dict(self) -> dict:
        return {"ki_per_kpa_s": self.ki, "inhale_median_abs_error": self.median_abs_error,
                "inhale_mean_abs_error": self.mean_abs_error, "inhale_max_abs_error": self.max_abs_error,
                "exhale_median_abs_error": self.median_abs_error_exhale}


def replay_settings(replay) -> tuple[float, float]:
    """(PIP, PEEP) a recording ran at, cmH2O: its labels, else its set point's range."""
    m = replay.meta
    if m.PIP is not None and m.PEEP is not None:
        return float(m.PIP), float(m.PEEP)
    return float(np.max(replay.target)), float(np.min(replay.target))


def reconstruct_commands(replay, controller: RespiraWorksPI | None = None) -> Reconstruction:
    """Re-run the recorded controller on a recording's measured pressure and set point.

    The recording starts with the ventilator running, so the integrator is not at its reset value:
    it is started from the first recorded inhale command (``S0 = cmd − 0.05 − kp·e0``, what the
    firmware's ``PID::Observe`` does to join a running loop). Everything after is the law alone.

    Parameters
    ----------
    replay : Replay
        With ``target`` and the commands ``cmd_inh_valve``/``cmd_exh_valve`` among its extra columns
        (RespiraWorks 2020-07-01 Control-Tests).
    controller : RespiraWorksPI, optional
        Default: the firmware's law with ki scheduled from the labelled PIP/PEEP (else the set point's
        range).

    Raises
    ------
    ControllerSettingsError
        The replay has no set point or no recorded commands.
    """
    cols = replay.extra_columns
    if replay.target is None or "cmd_inh_valve" not in cols or "cmd_exh_valve" not in cols:
        raise ControllerSettingsError(f"{replay.path or 'replay'}: command reconstruction needs the set point and the "
                                      "recorded cmd_inh_valve / cmd_exh_valve columns (RespiraWorks Control-Tests)")
    ctl = controller or RespiraWorksPI.for_settings(*replay_settings(replay), dt=replay.dt)
    rec_in, rec_ex = np.asarray(cols["cmd_inh_valve"], float), np.asarray(cols["cmd_exh_valve"], float)
    r, y = replay.target, replay.pressure
    e0 = (r[0] - y[0]) / CMH2O_PER_KPA
    state = ctl.init(1, integral0=ctl.mapping.output_from_inhale(rec_in[0]) - ctl.kp * e0)
    on = np.ones(1, bool)
    inh, exh = np.empty(len(r)), np.empty(len(r))
    for k in range(len(r)):
        inh[k] = ctl.step(state, r[k:k + 1], y[k:k + 1], on)[0] / PERCENT_PER_FRACTION
        exh[k] = state.exhale[0]
    err = np.abs(inh - rec_in)
    return Reconstruction(inhale=inh, exhale=exh, inhale_recorded=rec_in, exhale_recorded=rec_ex,
                          ki=float(np.mean(ctl.ki)), median_abs_error=float(np.median(err)),
                          mean_abs_error=float(np.mean(err)), max_abs_error=float(np.max(err)),
                          median_abs_error_exhale=float(np.median(np.abs(exh - rec_ex))))
