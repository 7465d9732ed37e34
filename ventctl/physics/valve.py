"""Inspiratory proportional valves: command u_in (%) -> flow (L/s).

Each valve gives its static characteristic :meth:`flow`, its inverse :meth:`inverse` (for
feed-forward linearisation) and its small-signal gain :meth:`gain` (L/s per %) at an operating point.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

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
