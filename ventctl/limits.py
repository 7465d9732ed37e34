"""Bounds on every size and period a user can give, so that no input can start unbounded work.

One home for them: the CLI options (``ventctl tune --dt``, ``synth --breaths``, ...) and the design
spec (:mod:`ventctl.spec`) both check against these, before any work starts. A value outside its
bound raises :class:`LimitError` (a :class:`~ventctl.errors.VentctlError`: one line, exit code 2)
naming the option or field, the value, and the valid range.

The physical bounds are what a ventilator's pressure loop can mean; the memory bound caps the
largest batch of simulated samples (rows x steps) one command holds at once.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from ventctl.errors import VentctlError


class LimitError(VentctlError):
    """A size or period outside its bound (see :mod:`ventctl.limits`)."""


@dataclass(frozen=True)
class Bound:
    """A closed interval ``[lo, hi]`` in ``unit``, with the reason for it.

    Attributes
    ----------
    lo, hi : float
        Smallest and largest valid value, in ``unit``.
    unit : str
        Unit of the value ('' for a count).
    why : str
        Why the bound is there (printed with the error).
    integer : bool
        The value is a count.
    """

    lo: float
    hi: float
    unit: str
    why: str
    integer: bool = False

    def _fmt(self, x: float) -> str:
        s = f"{x:g}"
        return f"{s} {self.unit}" if self.unit else s

    def problem(self, value) -> str | None:
        """What is wrong with ``value`` (None when it is valid)."""
        try:
            v = float(value)
        except (TypeError, ValueError):
            return f"{value!r} is not a number; valid: {self._fmt(self.lo)} to {self._fmt(self.hi)}"
        if not math.isfinite(v) or not self.lo <= v <= self.hi or (self.integer and v != int(v)):
            kind = "an integer " if self.integer else ""
            return f"{self._fmt(v)} is outside the valid range: {kind}{self._fmt(self.lo)} to {self._fmt(self.hi)} ({self.why})"
        return None

    def check(self, value, name: str):
        """Return ``value`` when valid, else raise :class:`LimitError` naming ``name``."""
        msg = self.problem(value)
        if msg is not None:
            raise LimitError(f"{name}: {msg}")
        return value


#: breaths of one item of a Kaggle file in ``ventctl batch diagnose``: a fit needs two; a part of 8,400
#: breaths (one whole (R, C) setting of the 75,000-breath file) peaked at 1.7 GB of one worker, a
#: part of 2,000 stays near 0.65 GB (0.16 MB per breath above the worker's 0.33 GB)
KAGGLE_ITEM_BREATHS = Bound(2, 2000, "breaths", "one item stays under 1 GB of one worker", integer=True)

#: control / sample period, s: 1 kHz is the fastest ventilator pressure loop; 0.1 s still puts
#: ten samples in a 1 s inspiration (coarser cannot resolve a 0.15 s rise)
DT = Bound(1e-3, 0.1, "s", "1 kHz to 10 Hz control period")
#: respiratory rate, breaths/min (sets the breath period 60/rr s, hence the steps per breath)
RR = Bound(4.0, 60.0, "breaths/min", "respiratory rates of mechanical ventilation")
#: inspiratory time, s
TI = Bound(0.1, 10.0, "s", "inspiratory times of mechanical ventilation")
#: PIP levels (target breath sets) of one design or tuning run
PIP_LEVELS = Bound(1, 20, "", "PIP levels per design", integer=True)
#: breaths per PIP level in a design's closed-loop check
BREATHS_PER_PIP = Bound(1, 100, "", "breaths simulated per PIP level", integer=True)
#: breaths of a synthetic recording (``ventctl synth --breaths``)
SYNTH_BREATHS = Bound(1, 1000, "", "breaths of one synthetic recording (50 min at 20/min)", integer=True)
#: MPC prediction horizon, steps (beyond one breath the prediction is a different breath)
MPC_HORIZON = Bound(1, 100, "steps", "3 s at dt 0.03 s, a whole breath", integer=True)
#: seconds to wait for one download request (``ventctl data fetch --timeout``)
REQUEST_TIMEOUT = Bound(0.1, 600.0, "s", "a stalled server is given up within 10 min")
#: largest batch of simulated samples (rows x steps) one command holds at once; measured peak
#: resident memory is about 450 bytes a sample (state, outputs, targets, metric temporaries) -- the
#: 21 x 21 grid on 7 PIP levels at dt 1 ms (9.3 M samples) peaked at 4.5 GB -- so 2 M samples ~ 1 GB
MAX_BATCH_SAMPLES = 2_000_000
#: controller steps (one QP solve each) of an MPC closed-loop run, rows x steps: at up to 1 ms a
#: solve (horizon 100) about a minute
MAX_MPC_SOLVES = 50_000
#: candidates per batch of the search tuners (the 21 x 21 grid of ventctl.control.search)
GRID_CANDIDATES = 441


def steps_per_breath(rr: float, dt: float) -> int:
    """Samples in one breath of period 60/rr s at period dt s."""
    return int(round(60.0 / rr / dt))


def check_batch(rows: int, rr: float, dt: float, what: str, remedy: str, limit: int = MAX_BATCH_SAMPLES,
                bound: str = f"memory bound of {MAX_BATCH_SAMPLES:,} samples") -> None:
    """Raise :class:`LimitError` when ``rows`` breaths at ``rr`` 1/min and ``dt`` s exceed ``limit``
    samples (default :data:`MAX_BATCH_SAMPLES`); the message says the smallest dt that would fit and
    what else to change (``remedy``)."""
    steps = steps_per_breath(rr, dt)
    if rows * steps > limit:
        dt_min = rows * 60.0 / rr / limit
        fix = f"use dt >= {dt_min:.2g} s or {remedy}" if dt_min <= DT.hi else remedy
        raise LimitError(f"{what}: {rows} breaths x {steps} steps (dt {dt:g} s, rr {rr:g}/min) = {rows * steps:,} "
                         f"exceeds the {bound}; {fix}")
