"""SYNTHETIC files in the shape of the Kaggle "ventilator pressure prediction" CSV, of any size.

The real Kaggle file (75,450 breaths, 6 M rows) is not available here; this writes a file with its
columns, 80 rows per breath at about 33 ms, R in {5, 20, 50} cmH2O/(L/s) and C in {10, 20, 50}
mL/cmH2O drawn per breath, for tests and benchmarks of the Kaggle reader and of batch jobs. Every
file starts with a ``#`` line saying it is synthetic (the Kaggle reader skips ``#`` lines).

Each breath is one breath of :func:`ventctl.synth.synthesize`: a single compartment (R, C) (plus
optional hidden effects; none by default, which keeps the linear fast path: a 75,000-breath file,
259 MB, in 100 s on a loaded 2-core machine) under a per-breath random PI with command excitation and sensor noise, simulated at
the nominal step. The recorded ``time_step`` gets
a seeded per-step jitter (:data:`TIME_JITTER`, the Kaggle rig's loop timing varies by a few %).
The file is written in chunks of breaths: memory stays bounded whatever the size.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from ventctl.errors import VentctlError
from ventctl.io import kaggle
from ventctl.synth import QUICKLUNG_C, QUICKLUNG_R, SynthConfig, synthesize

#: nominal sample period of the Kaggle recordings, s
KAGGLE_DT_S = 0.033
#: inspiratory time (u_out = 0), s: the Kaggle breaths open the expiratory valve after about 1 s
KAGGLE_TI_S = 1.0
#: relative standard deviation of the recorded time-step jitter (the reader accepts up to 50 %)
TIME_JITTER = 0.02
#: breaths simulated and written per chunk
CHUNK_BREATHS = 2000
#: the first line of every synthetic file
LABEL = "# SYNTHETIC Kaggle-shaped ventilator file written by ventctl.synth_kaggle (not the Kaggle data)"
HEADER = "id,breath_id,R,C,time_step,u_in,u_out,pressure"


def _chunk(first_breath: int, n: int, rng: np.random.Generator, seed: int, effects: tuple,
           effect_params: dict) -> np.ndarray:
    """Rows (n * 80, 8) of breaths ``first_breath .. first_breath + n - 1`` (0-based)."""
    L = kaggle.BREATH_LEN
    settings = [(r, c) for r in QUICKLUNG_R for c in QUICKLUNG_C]
    which = rng.integers(len(settings), size=n)
    rows = np.empty((n, L, 8))
    rr = 60.0 / (L * KAGGLE_DT_S)
    for k, (R, C) in enumerate(settings):
        sel = np.flatnonzero(which == k)
        if not sel.size:
            continue
        cfg = SynthConfig(R=R, C=C, dt=KAGGLE_DT_S, ti=KAGGLE_TI_S, rr=rr, breaths=int(sel.size), with_flow=False,
                          effects=tuple(effects), effect_params=dict(effect_params),
                          seed=int(rng.integers(2**31)) ^ seed)
        rep = synthesize(cfg)
        rows[sel, :, 2] = R
        rows[sel, :, 3] = C
        rows[sel, :, 5] = np.clip(rep.u_in.reshape(-1, L), 0.0, 100.0)
        rows[sel, :, 6] = rep.u_out.reshape(-1, L)
        rows[sel, :, 7] = rep.pressure.reshape(-1, L)
    steps = KAGGLE_DT_S * (1.0 + TIME_JITTER * rng.standard_normal((n, L - 1)))
    rows[:, 0, 4] = 0.0
    rows[:, 1:, 4] = np.cumsum(steps, axis=1)
    bid = first_breath + 1 + np.arange(n)
    rows[:, :, 1] = bid[:, None]
    rows[:, :, 0] = (first_breath * L + 1 + np.arange(n * L)).reshape(n, L)
    return rows.reshape(-1, 8)


def write_kaggle_synthetic(path: str | os.PathLike, n_breaths: int, seed: int = 0,
                           chunk_breaths: int = CHUNK_BREATHS, effects=(), effect_params=None) -> Path:
    """Write a SYNTHETIC Kaggle-shaped CSV of ``n_breaths`` breaths (80 rows each) to ``path``.

    ``effects`` / ``effect_params``: hidden effects of every breath's lung, as in
    :class:`ventctl.synth.SynthConfig` (nonlinear effects take the RK4 path: about 20 ms per breath).

    Deterministic for a given ``(n_breaths, seed, chunk_breaths)``. Written to a temporary file
    beside ``path`` and renamed: an interrupted run leaves nothing half-written.

    Raises
    ------
    VentctlError
        ``n_breaths`` < 1 or a directory that does not exist.
    """
    if n_breaths < 1:
        raise VentctlError(f"synth-kaggle: N_BREATHS {n_breaths}: must be >= 1")
    p = Path(path)
    if not p.parent.is_dir():
        raise VentctlError(f"{p}: directory {p.parent} does not exist")
    rng = np.random.default_rng(seed)
    tmp = p.with_name(p.name + ".tmp")
    fmt = "%d,%d,%g,%g,%.6f,%.3f,%d,%.3f"
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(f"{LABEL}\n# breaths {n_breaths}, seed {seed}\n{HEADER}\n")
            for start in range(0, n_breaths, chunk_breaths):
                rows = _chunk(start, min(chunk_breaths, n_breaths - start), rng, seed, effects, effect_params or {})
                np.savetxt(f, rows, fmt=fmt, delimiter=",")
        os.replace(tmp, p)
    finally:
        if tmp.exists():
            tmp.unlink()
    return p
