"""Why a closed-loop requirement cannot be met: the actuator's bound and the PI frontier of a design.

Two computed answers, both on the design's own plant (lung, valve, exhalation limb) and target breaths,
through the one closed-loop driver (:func:`ventctl.sim.closed_loop.simulate_closed_loop`) and the one
metric definitions (:mod:`ventctl.metrics`):

- :func:`actuator_bound`: every target breath with the inspiratory valve **fully open** (u_in =
  ``U_MAX_PCT``) through inspiration, the exhalation valve as the target says (shut). A passive lung
  fills no faster than with the most flow the valve gives at every instant, so the time to 90 % of the
  step (``t90``) of this breath bounds every controller's from below: a rise requirement under it
  cannot be met by any controller (actuator saturation).
- :func:`pi_frontier`: a scan of PI candidates (``kp`` and ``ki`` on logarithmic grids around the
  design's own gains, set-point weights :data:`FRONTIER_B`), each behind the design's valve handling
  (feed-forward through the valve inverse or not), run as one batch on the design's lung, with each
  candidate's lowest phase margin over the design's operating points (the same linearisations the
  margin requirement is checked on). It says what the best candidate that keeps the phase-margin
  requirement reaches on each closed-loop requirement, and whether one meets them all together.

:func:`limiting_causes` turns both into one sentence per failed closed-loop requirement (the
evaluation's ``Requirement.cause``). Nothing here prints.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ventctl.control import tuning
from ventctl.control.pid import U_MAX_PCT
from ventctl.metrics import closed_loop_metrics
from ventctl.sim.closed_loop import simulate_closed_loop

#: factors on the design's kp and ki scanned by the PI frontier (logarithmic, 1 = the design's own)
FRONTIER_FACTORS = (0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: set-point weights scanned by the PI frontier
FRONTIER_B = (0.5, 1.0)
#: phase margin the frontier keeps when the spec asks for none, deg (the clinical target of issue 15)
FRONTIER_DEFAULT_PM_DEG = 45.0
#: closed-loop requirements the frontier scores: spec key -> metric key of :mod:`ventctl.metrics`
FRONTIER_METRICS = {"max_overshoot_pct": "overshoot", "max_rise_time_s": "rise_time",
                    "max_plateau_error_cmh2o": "sse"}


class _FullOpen:
    """A controller that opens the inspiratory valve fully during inspiration (batch-first protocol)."""

    def init(self, n: int):
        return None

    def step(self, state, r, y, active):
        return np.where(active, U_MAX_PCT, 0.0)


@dataclass(frozen=True)
class ActuatorBound:
    """The fastest breath the actuator allows at one PIP level.

    Attributes
    ----------
    pip : float
        Target PIP, cmH2O.
    t90 : float
        Time from the breath's onset to 90 % of the PEEP -> PIP step with the valve fully open, s
        (inf when it never gets there: the valve cannot reach PIP during inspiration).
    rise_time : float
        10-90 % rise time of that breath, s (inf when it never gets there).
    peak_flow : float
        Largest valve flow of that breath, L/s.
    """

    pip: float
    t90: float
    rise_time: float
    peak_flow: float

    def to_dict(self) -> dict:
        return {"pip": self.pip, "t90_s": _finite(self.t90), "rise_time_s": _finite(self.rise_time),
                "peak_flow_l_per_s": self.peak_flow}


def _finite(x: float) -> float | None:
    return float(x) if np.isfinite(x) else None


def _batch(design, controller, pressure, u_out):
    spec = design.spec
    return simulate_closed_loop(design.lung, controller, pressure, u_out, spec.dt, valve=design.valve,
                                peep=spec.target.peep, r_exhale=spec.r_exhale)


def actuator_bound(design) -> list[ActuatorBound]:
    """One :class:`ActuatorBound` per PIP level of ``design`` (see the module docstring)."""
    tg = design.targets
    levels, first = np.unique(tg.pip, return_index=True)
    res = _batch(design, _FullOpen(), tg.pressure[first], tg.u_out[first])
    m = closed_loop_metrics(res)
    out = []
    for k, pip in enumerate(levels):
        t90, rise = float(m.t90[k]), float(m.rise_time[k])
        insp = res.phase[k] < 0.5
        out.append(ActuatorBound(float(pip), t90 if np.isfinite(t90) else np.inf,
                                 rise if np.isfinite(rise) else np.inf, float(np.max(res.flow[k][insp]))))
    return out


@dataclass(frozen=True)
class Frontier:
    """What the scanned PI candidates reach (worst breath of each candidate), see :func:`pi_frontier`.

    Attributes
    ----------
    kp, ki, b : ndarray (n,)
        Candidates: command-domain gains (%/cmH2O, %/(cmH2O s)) and set-point weight.
    min_pm_deg : ndarray (n,)
        Lowest phase margin over the design's operating points, deg (-inf: unstable there).
    metrics : dict of ndarray (n,)
        Worst breath per candidate: ``overshoot`` (%), ``rise_time`` (s, inf when not measurable),
        ``sse`` (|plateau error|, cmH2O, inf when not measurable).
    pm_required : float
        The phase margin the frontier keeps, deg.
    """

    kp: np.ndarray
    ki: np.ndarray
    b: np.ndarray
    min_pm_deg: np.ndarray
    metrics: dict
    pm_required: float

    @property
    def n(self) -> int:
        return len(self.kp)

    @property
    def robust(self) -> np.ndarray:
        """Candidates that keep the phase margin at every operating point."""
        return self.min_pm_deg >= self.pm_required

    def meets(self, limits: dict, robust: bool = True) -> np.ndarray:
        """Candidates meeting every ``limits`` (spec key -> limit) and, with ``robust``, the phase margin."""
        ok = self.robust.copy() if robust else np.ones(self.n, bool)
        for key, lim in limits.items():
            ok &= self.metrics[FRONTIER_METRICS[key]] <= lim
        return ok

    def best(self, key: str, others: dict) -> tuple[float, int | None]:
        """Lowest value of requirement ``key`` among robust candidates meeting the ``others`` limits:
        ``(value, index)``; ``(inf, None)`` when none does."""
        ok = self.meets(others)
        if not ok.any():
            return np.inf, None
        v = np.where(ok, self.metrics[FRONTIER_METRICS[key]], np.inf)
        i = int(np.argmin(v))
        return float(v[i]), i

    def gains(self, i: int) -> str:
        """Candidate ``i``'s gains and its lowest phase margin, as text."""
        return (f"kp {self.kp[i]:.3g} %/cmH2O, ki {self.ki[i]:.3g} %/(cmH2O s), b {self.b[i]:g}, "
                f"PM {self.min_pm_deg[i]:.0f} deg")


def pi_frontier(design, pm_required: float | None = None) -> Frontier:
    """Scan PI candidates around the design's gains (see the module docstring).

    Raises
    ------
    ValueError
        The design is not a fixed-gain PID (a schedule or an MPC has no single (kp, ki) to scan around).
    """
    info = design.info
    if info.type != "pid" or not info.gains:
        raise ValueError(f"the PI frontier scans around a fixed-gain PID, not a {info.type} design")
    spec = design.spec
    pm = FRONTIER_DEFAULT_PM_DEG if pm_required is None else float(pm_required)
    f = np.asarray(FRONTIER_FACTORS)
    kp0 = max(info.gains["kp"], 1e-3)
    ki0 = max(info.gains["ki"], 1e-3)
    KP, KI, B = np.meshgrid(kp0 * f, ki0 * f, np.asarray(FRONTIER_B), indexing="ij")
    kp, ki, b = KP.ravel(), KI.ravel(), B.ravel()
    n = len(kp)
    ff_gain = design.linear.g if info.feedforward else None
    tg = design.targets
    nb = tg.pressure.shape[0]
    # candidate-major batch: candidate j runs every target breath (rows j*nb ... j*nb + nb - 1)
    rep = lambda a: np.repeat(a, nb)         # noqa: E731
    ctrl = tuning.make_pid({"kp": rep(kp), "ki": rep(ki)}, spec.dt, ff_gain, design.valve,
                           b=rep(b), bias=spec.controller.bias)
    res = _batch(design, ctrl, np.tile(tg.pressure, (n, 1)), np.tile(tg.u_out, (n, 1)))
    m = closed_loop_metrics(res)

    def worst(x, absolute=False):
        x = np.asarray(x, float).reshape(n, nb)
        x = np.abs(x) if absolute else x
        return np.where(np.isfinite(x), x, np.inf).max(axis=1)

    metrics = {"overshoot": worst(m.overshoot), "rise_time": worst(m.rise_time), "sse": worst(m.sse, True)}
    metrics = {k: np.where(res.stable.reshape(n, nb).all(axis=1), v, np.inf) for k, v in metrics.items()}
    min_pm = np.full(n, np.inf)
    for op in design.operating_points:
        if op.plant is None:
            continue
        stable, pm_op = tuning.pi_loop_pm(op.plant, kp, ki, scale=op.scale)
        min_pm = np.minimum(min_pm, np.where(stable, pm_op, -np.inf))
    return Frontier(kp, ki, b, min_pm, metrics, pm)


def limiting_causes(design, requirements: list) -> dict:
    """One sentence per failed closed-loop requirement (spec key -> cause), from the actuator bound and,
    for a fixed-gain PID, the PI frontier. Empty when every closed-loop requirement passes."""
    req = design.spec.requirements
    failed = {r.name for r in requirements if not r.passed and r.name in FRONTIER_METRICS}
    if not failed:
        return {}
    limits = {k: getattr(req, k) for k in FRONTIER_METRICS if getattr(req, k) is not None}
    causes = {}
    bounds = actuator_bound(design)
    slowest = max(bounds, key=lambda a: a.t90)
    if "max_rise_time_s" in failed and slowest.t90 > limits["max_rise_time_s"]:
        causes["max_rise_time_s"] = (
            f"cannot be met by any controller (actuator saturation): with the inspiratory valve fully open "
            f"(peak {slowest.peak_flow:.2f} L/s) the pressure takes {_s(slowest.t90)} to reach 90 % of the "
            f"step at PIP {slowest.pip:g} cmH2O")
    if design.info.type != "pid" or not design.info.gains:
        for k in failed - set(causes):
            causes[k] = (f"the actuator allows a 90 % time of {_s(slowest.t90)} (valve fully open); "
                         f"not scanned further for a {design.info.type} design")
        return causes
    pm = req.min_phase_margin_deg if req.min_phase_margin_deg is not None else FRONTIER_DEFAULT_PM_DEG
    fr = pi_frontier(design, pm)
    together = fr.meets(limits)
    scan = f"the {fr.n} PIs scanned around the design's gains with PM >= {pm:g} deg at every operating point"
    if together.any():
        i = int(np.flatnonzero(together)[np.argmin(fr.metrics["overshoot"][together])])
        for k in failed - set(causes):
            causes[k] = (f"controller-limited, not the plant: of {scan}, {fr.gains(i)} meets every closed-loop "
                         f"target")
        return causes
    names = {"max_overshoot_pct": ("overshoot", "%"), "max_rise_time_s": ("rise", "s"),
             "max_plateau_error_cmh2o": ("|plateau error|", "cmH2O")}
    for k in failed - set(causes):
        others = {o: v for o, v in limits.items() if o != k}
        v, i = fr.best(k, others)
        label, unit = names[k]
        other_txt = " and ".join(f"{names[o][0]} <= {lim:g} {names[o][1]}" for o, lim in others.items())
        if i is None:
            alone, j = fr.best(k, {})
            causes[k] = (f"none of {scan} meets {other_txt or 'the other targets'}; the best {label} of any "
                         f"of them is {_fmt(alone, unit)}" + (f" ({fr.gains(j)})" if j is not None else
                                                              " (none keeps the phase margin)"))
        else:
            causes[k] = (f"none of {scan} meets it together with {other_txt}: their best {label} is "
                         f"{_fmt(v, unit)} ({fr.gains(i)})")
        causes[k] += "; " + _beyond_pm(fr, limits)
    return causes


def _beyond_pm(fr: Frontier, limits: dict) -> str:
    """Whether the phase-margin requirement is what stops the scan: do PIs meeting every closed-loop
    target exist when the margin is ignored?"""
    loose = fr.meets(limits, robust=False) & np.isfinite(fr.min_pm_deg)
    if loose.any():
        i = int(np.flatnonzero(loose)[np.argmax(fr.min_pm_deg[loose])])
        return (f"the phase-margin requirement is the limit: PIs of the scan that meet every closed-loop target "
                f"keep at most PM {fr.min_pm_deg[i]:.0f} deg ({fr.gains(i)})")
    return ("no PI of the scan meets every closed-loop target even without the phase-margin requirement: "
            "the PI structure is the limit (the MPC, a feed-forward of the target, or a relaxed target)")


def _s(t: float) -> str:
    return f"{t:.3g} s" if np.isfinite(t) else "longer than the inspiration"


def _fmt(v: float, unit: str) -> str:
    return f"{v:.3g} {unit}" if np.isfinite(v) else "not measurable"


__all__ = ["ActuatorBound", "Frontier", "actuator_bound", "limiting_causes", "pi_frontier",
           "FRONTIER_FACTORS", "FRONTIER_B", "FRONTIER_DEFAULT_PM_DEG"]
