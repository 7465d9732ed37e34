"""Numbers as the CLI prints them: a few significant digits and the unit, '-' (or a stated reason)
when there is no value."""

from __future__ import annotations

import math


def num(x, unit: str = "", digits: int = 3, none: str = "-", signed: bool = False) -> str:
    """``x`` with ``digits`` significant digits (whole numbers above that) and ``unit``.

    ``none`` replaces a missing value (None or NaN); infinities print as 'inf'.
    """
    if x is None or (isinstance(x, float) and math.isnan(x)):
        return none
    x = float(x)
    if math.isinf(x):
        s = "inf" if x > 0 else "-inf"
    elif abs(x) >= 10 ** digits:
        s = f"{x:+.0f}" if signed else f"{x:.0f}"
    else:
        s = f"{x:+.{digits}g}" if signed else f"{x:.{digits}g}"
    return f"{s} {unit}" if unit else s


def params_text(params: dict, digits: int = 4) -> str:
    """Lung-model parameters with their units, e.g. ``R 20.1 cmH2O/(L/s), C 19.8 mL/cmH2O``."""
    from ventctl.physics.effects import PARAMS

    return ", ".join(f"{k} {num(v, PARAMS[k].unit if k in PARAMS else '', digits)}" for k, v in params.items())


def gains_text(g: dict) -> str:
    """PID gains with their units (u_in % per cmH2O of error)."""
    return f"kp {num(g['kp'], '%/cmH2O', 4)}, ki {num(g['ki'], '%/(cmH2O s)', 4)}, kd {num(g['kd'], '% s/cmH2O', 4)}"
