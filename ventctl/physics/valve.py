"""Inspiratory proportional valves: command u_in (%) -> flow (L/s).

Each valve gives its static characteristic :meth:`flow`, its inverse :meth:`inverse` (for
feed-forward linearisation), its small-signal gain :meth:`gain` (L/s per %) at an operating point, its
static characteristic as a CasADi expression (:meth:`casadi_flow`, for the plant's exact Jacobians)
and, for valves with memory, :meth:`flow_sequence` (the flow along a command sequence).

- :class:`TanhValve`: the field's simulator valve.
- :class:`TableValve`: a calibrated SMC PVQ31 table with rising and falling branches (hysteresis).
- :class:`ValveDynamics`: wraps either with first-order dynamics (time constant) and a dead time.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ventctl.datapaths import find_data_dir
from ventctl.errors import DataNotFoundError, InputFileError, ModelError
from ventctl.lazy import lazy_module

ca = lazy_module("casadi")
control = lazy_module("control")
scipy_signal = lazy_module("scipy.signal")

#: slope of the tanh argument per % of command (People's Ventilator Project valve), 1/%
TANH_ARG_PER_PCT = 0.09
#: command at which the tanh argument is zero (steepest point), %
TANH_U_MID_PCT = 130.0 / 3.0
#: flow of the tanh valve at full argument, L/s (tanh + 1 -> 2)
TANH_FLOW_SCALE_LPS = 1.0
#: upper clip of the tanh valve's flow, L/s
TANH_FLOW_MAX_LPS = 1.72
#: valid command range, %
U_MIN_PCT, U_MAX_PCT = 0.0, 100.0
#: percent per unit (PWM duty 0-1 -> command %; setpoint 0-100 % -> fraction)
PCT_PER_UNIT = 100.0
#: calibration table of the SMC PVQ31-5G-23-01N, relative to the real-data directory
TABLE_VALVE_FILE = Path("valves") / "smc_pvq31_5g_23_01n.csv"
#: flow of the table valve at 100 % setpoint, L/s. ASSUMPTION: the calibration gives setpoint (% of
#: full flow) vs duty; the full flow is taken equal to the tanh valve's saturation flow so that both
#: valves drive the same lungs over the same range (the real PVQ31's full flow depends on its supply
#: pressure: calibrate ``q_max`` when it is known)
TABLE_FLOW_FULL_LPS = TANH_FLOW_MAX_LPS
#: default time constant of first-order valve dynamics, s
VALVE_TAU_DEFAULT_S = 0.02


@dataclass(frozen=True)
class TanhValve:
    """The valve used across the field's simulators (PVP -> venti -> deluca).

    ``flow(u) = clip(scale * (tanh(k * (u - u_mid)) + 1), 0, q_max)`` L/s with k = 0.09 /%,
    u_mid = 43.33 %, scale = 1 L/s, q_max = 1.72 L/s: i.e. ``clip(tanh(0.03 (3u - 130)) + 1, 0, 1.72)``.
    Almost closed below u = 25 %, steepest at u = 43.3 % (0.09 L/s per %), saturated above 53.4 %.

    Attributes
    ----------
    k : float
        Slope of the tanh argument, 1/%.
    u_mid : float
        Command at the steepest point, %.
    scale : float
        Flow scale, L/s.
    q_max : float
        Saturation flow, L/s.
    """

    k: float = TANH_ARG_PER_PCT
    u_mid: float = TANH_U_MID_PCT
    scale: float = TANH_FLOW_SCALE_LPS
    q_max: float = TANH_FLOW_MAX_LPS

    name = "tanh"

    def flow(self, u):
        """Static characteristic: flow (L/s) at command ``u`` (%), array-friendly."""
        q = self.scale * (np.tanh(self.k * (np.asarray(u, dtype=float) - self.u_mid)) + 1.0)
        return np.clip(q, 0.0, self.q_max)

    def gain(self, u0):
        """Small-signal gain d(flow)/du at ``u0``, (L/s)/% (0 where the flow is clipped)."""
        u0 = np.asarray(u0, dtype=float)
        a = self.k * (u0 - self.u_mid)
        g = self.scale * self.k / np.cosh(a) ** 2
        q = self.scale * (np.tanh(a) + 1.0)
        return np.where((q > self.q_max) | (q < 0.0), 0.0, g)

    def inverse(self, q):
        """Command (%) that gives flow ``q`` (L/s); flows outside (0, q_max] are clipped first."""
        q = np.clip(np.asarray(q, dtype=float), 1e-12, self.q_max)
        u = self.u_mid + np.arctanh(np.clip(q / self.scale - 1.0, -1 + 1e-15, 1 - 1e-15)) / self.k
        return np.clip(u, U_MIN_PCT, U_MAX_PCT)

    def casadi_flow(self, u):
        """Static characteristic as a CasADi expression of the command ``u`` (%)."""
        q = self.scale * (ca.tanh(self.k * (u - self.u_mid)) + 1.0)
        return ca.fmin(ca.fmax(q, 0.0), self.q_max)


# ============================================================================ calibrated table valve
def _read_table(path: Path):
    rows = []
    with open(path, newline="") as fh:
        lines = [(i + 1, ln) for i, ln in enumerate(fh) if ln.strip() and not ln.lstrip().startswith("#")]
    header = [h.strip() for h in lines[0][1].split(",")]
    need = ["setpoint_pct", "duty_rising", "duty_falling"]
    if header != need:
        raise InputFileError(str(path), f"header must be {','.join(need)}, found {','.join(header)}",
                             line=lines[0][0])
    for lineno, ln in lines[1:]:
        vals = next(csv.reader([ln]))
        try:
            rows.append([float(v) for v in vals])
        except ValueError:
            raise InputFileError(str(path), f"expected three numbers, found {ln.strip()!r}", line=lineno) from None
        if len(vals) != 3:
            raise InputFileError(str(path), f"expected 3 columns, found {len(vals)}", line=lineno)
    a = np.array(rows)
    for j, name in enumerate(need):
        if np.any(np.diff(a[:, j]) <= 0):
            raise InputFileError(str(path), "values must increase strictly down the column", column=name)
    return a


@dataclass(frozen=True, eq=False)
class TableValve:
    """Calibrated proportional valve with hysteresis (SMC PVQ31-5G-23-01N, via deluca's calibration).

    The calibration gives, for each flow setpoint s (% of full flow), the PWM duty that produces it when
    the command rises and when it falls. Mapping: command ``u_in = 100 · duty`` (%), flow
    ``q = s/100 · q_max`` (L/s; ASSUMPTION, see :data:`TABLE_FLOW_FULL_LPS`). The falling branch needs
    less duty for the same flow, so at one command the falling branch gives more flow.

    Static characteristic (:meth:`flow`, :meth:`gain`, :meth:`inverse`, :meth:`casadi_flow`): the branch
    ``branch`` (``"rising"``, ``"falling"`` or their ``"mean"``), piecewise linear in the table; below the
    first non-zero duty the valve interpolates to closed, above the last it gives ``q_max``. With
    history (:meth:`flow_sequence`): a play operator between the branches, ``q_k = clip(q_k-1,
    q_rising(u_k), q_falling(u_k))`` — flow follows the rising branch while the command rises, the
    falling branch while it falls, and holds in between.
    """

    setpoint_pct: np.ndarray
    duty_rising: np.ndarray
    duty_falling: np.ndarray
    q_max: float = TABLE_FLOW_FULL_LPS
    branch: str = "rising"
    source: str = field(default="", compare=False)

    name = "table"

    def __post_init__(self):
        if self.branch not in ("rising", "falling", "mean"):
            raise ModelError(f"table valve: branch must be 'rising', 'falling' or 'mean', not {self.branch!r}")
        if not (self.q_max > 0):
            raise ModelError(f"table valve: q_max must be a positive flow in L/s, not {self.q_max!r}")

    @classmethod
    def from_csv(cls, path=None, q_max: float = TABLE_FLOW_FULL_LPS, branch: str = "rising") -> "TableValve":
        """Read the calibration (default: ``valves/smc_pvq31_5g_23_01n.csv`` in the real-data directory)."""
        if path is None:
            d = find_data_dir()
            if d is None or not (d / TABLE_VALVE_FILE).is_file():
                raise DataNotFoundError(f"valve table {TABLE_VALVE_FILE} not found in the real-data directory "
                                        f"({d}); pass its path or set VENTCTL_DATA")
            path = d / TABLE_VALVE_FILE
        a = _read_table(Path(path))
        return cls(a[:, 0], a[:, 1], a[:, 2], q_max=q_max, branch=branch, source=str(path))

    def curve(self, branch: str | None = None) -> tuple[np.ndarray, np.ndarray]:
        """``(u (%), q (L/s))`` breakpoints of a branch."""
        b = branch or self.branch
        duty = {"rising": self.duty_rising, "falling": self.duty_falling,
                "mean": 0.5 * (self.duty_rising + self.duty_falling)}[b]
        return np.asarray(duty) * PCT_PER_UNIT, np.asarray(self.setpoint_pct) / PCT_PER_UNIT * self.q_max

    def flow(self, u, branch: str | None = None):
        """Static characteristic of a branch: flow (L/s) at command ``u`` (%)."""
        ug, qg = self.curve(branch)
        return np.interp(np.asarray(u, dtype=float), ug, qg, left=0.0, right=self.q_max)

    def gain(self, u0, branch: str | None = None):
        """Small-signal gain (L/s per %) of a branch: the slope of the table segment holding ``u0``
        (0 outside the table)."""
        ug, qg = self.curve(branch)
        slopes = np.diff(qg) / np.diff(ug)
        u0 = np.asarray(u0, dtype=float)
        i = np.clip(np.searchsorted(ug, u0, side="right") - 1, 0, len(slopes) - 1)
        inside = (u0 >= ug[0]) & (u0 < ug[-1])
        return np.where(inside, slopes[i], 0.0)

    def inverse(self, q, branch: str | None = None):
        """Command (%) that gives flow ``q`` (L/s) on a branch (flows clipped to [0, q_max])."""
        ug, qg = self.curve(branch)
        return np.interp(np.clip(np.asarray(q, dtype=float), 0.0, self.q_max), qg, ug)

    def casadi_flow(self, u):
        """Static characteristic of ``self.branch`` as a CasADi expression (linear interpolant)."""
        ug, qg = self.curve()
        f = ca.interpolant(f"valve_{self.branch}", "linear", [ug.tolist()], qg.tolist())
        return f(ca.fmin(ca.fmax(u, ug[0]), ug[-1]))

    def flow_sequence(self, u, dt: float | None = None) -> np.ndarray:
        """Flow (L/s) along command sequences ``u`` (..., n_steps, %) with hysteresis (play operator),
        starting closed; vectorised over the leading axes."""
        u = np.asarray(u, dtype=float)
        lo, hi = self.flow(u, "rising"), self.flow(u, "falling")
        q = np.empty_like(u)
        prev = np.zeros(u.shape[:-1])
        for t in range(u.shape[-1]):
            prev = np.clip(prev, lo[..., t], hi[..., t])
            q[..., t] = prev
        return q


# ============================================================================ valve dynamics wrapper
@dataclass(frozen=True)
class ValveDynamics:
    """A valve with first-order dynamics and a dead time: ``tau dq/dt = q_static(u(t - dead_time)) - q``.

    Attributes
    ----------
    valve
        The static valve (:class:`TanhValve` or :class:`TableValve`).
    tau : float
        Time constant, s (> 0).
    dead_time : float
        Dead time, s (>= 0).

    The static characteristic, gain and inverse are the wrapped valve's; :meth:`transfer` gives the
    small-signal transfer function at an operating point and :meth:`flow_sequence` the flow along a
    sampled command (exact zoh solution of the first-order lag; dead time as a sample shift).
    """

    valve: object = field(default_factory=TanhValve)
    tau: float = VALVE_TAU_DEFAULT_S
    dead_time: float = 0.0

    name = "dynamic"

    def __post_init__(self):
        if not (self.tau > 0):
            raise ModelError(f"valve dynamics: tau must be a positive time constant in s, not {self.tau!r}")
        if not (self.dead_time >= 0):
            raise ModelError(f"valve dynamics: dead_time must be >= 0 s, not {self.dead_time!r}")

    @property
    def q_max(self) -> float:
        return self.valve.q_max

    def flow(self, u, **kw):
        """Static (steady-state) characteristic, L/s."""
        return self.valve.flow(u, **kw)

    def gain(self, u0, **kw):
        """Static small-signal gain, (L/s)/%."""
        return self.valve.gain(u0, **kw)

    def inverse(self, q, **kw):
        return self.valve.inverse(q, **kw)

    def casadi_flow(self, u):
        return self.valve.casadi_flow(u)

    def transfer(self, u0: float, pade_order: int = 3) -> control.TransferFunction:
        """Small-signal command -> flow transfer function at ``u0``: ``k e^{-s T} / (tau s + 1)``
        with the dead time T as a Padé approximation; (L/s)/%."""
        k = float(self.gain(u0))
        tf = control.tf([k], [self.tau, 1.0])
        if self.dead_time > 0.0:
            tf = tf * control.tf(*control.pade(self.dead_time, pade_order))
        return tf

    def flow_sequence(self, u, dt: float) -> np.ndarray:
        """Flow (L/s) along command sequences ``u`` (..., n_steps) sampled every ``dt`` s; each row starts
        in steady state at its first command."""
        from ventctl.sim.delay import shift_delay

        u = shift_delay(np.asarray(u, dtype=float), self.dead_time, dt)
        s = flow_sequence(self.valve, u, dt)
        a = np.exp(-dt / self.tau)
        y, _ = scipy_signal.lfilter([0.0, 1.0 - a], [1.0, -a], s, axis=-1, zi=s[..., :1])
        return y


def flow_sequence(valve, u, dt: float) -> np.ndarray:
    """Flow (L/s) of any valve along command sequences ``u`` (..., n_steps, %): the valve's own
    :meth:`flow_sequence` when it has memory, else its static characteristic."""
    fs = getattr(valve, "flow_sequence", None)
    return fs(u, dt) if fs is not None else valve.flow(u)
