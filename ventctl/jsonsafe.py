"""Plain JSON from results: numpy scalars to Python, tuples to lists, +inf to ``"inf"`` (an infinite
gain margin is information), NaN and -inf to ``null``."""

from __future__ import annotations

import math

import numpy as np


def jsonable(x):
    """A JSON-ready copy of ``x`` (dicts, lists, tuples, arrays, numpy and Python scalars)."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return jsonable(x.tolist())
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        x = float(x)
        if x == math.inf:
            return "inf"
        return x if math.isfinite(x) else None
    return x
