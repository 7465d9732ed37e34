"""Sparse-regression peers of ``ventctl diagnose`` (issues 13 and 17): pysindy (STLSQ) and sysidentpy
(FROLS) given the same physics term library and the same 5 % error gate.

The task is ventctl's: which effect is the single compartment missing? Every peer sees the pressure
equation ``P = R Q + E V + P0_b + sum(theta_j phi_j)`` with one offset per breath (eliminated by
demeaning each breath, as ventctl's stage 1 does) and the term library of the candidate effects
(:func:`library`): each effect's own regressors (:meth:`Component.regressors`: ``Q|Q|``, ``V|V|``,
``Qdot``, the integral of the pressure or of the orifice flow) where it has a regression form, its
residual signature (:meth:`Component.signature`: the filtered flow of a Maxwell element, the derivative
of the pressure a delay shifts, ``-Qdot`` of a tubing compliance) where it has none. Terms the
pressure itself would explain trivially (pointwise functions of the measured pressure: the leaks'
``-R G P`` and ``-R Go sqrt|P|``, the left-hand side) are left out;
identical columns are merged, and a merged column names the effect whose sign it carries (``+Qdot``
inertance, ``-Qdot`` circuit compliance).

The base terms are projected out (every peer keeps them); the peer orders the effect terms:

- **pysindy**: ``pysindy.STLSQ`` (sequentially thresholded least squares, normalised columns) over a
  descending threshold sweep; a term enters at the largest threshold that keeps it;
- **sysidentpy**: ``FROLS.error_reduction_ratio`` (forward-regression orthogonal least squares): the
  order of the error-reduction ratios.

The first term that enters with an effect's sign names that effect; it is recommended when adding its
terms lowers the equation-error MAE by at least ``MIN_IMPROVEMENT`` (ventctl's gate,
:data:`ventctl.identify.diagnose.MIN_IMPROVEMENT`), else ``"none"``.

``python -m bench.diagnose_peers PEER FILE`` runs one peer on one recording as a process (the way a
user would script it) and prints ``{"peer", "recommended", "improvement"}`` as JSON.
"""

from __future__ import annotations

import importlib.util
import json
import sys
from dataclasses import dataclass

import numpy as np

from ventctl.identify.diagnose import MIN_IMPROVEMENT, candidate_effects
from ventctl.identify.fit import breath_volume
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, flow_derivative

PEERS = {"pysindy": "pysindy", "sysidentpy": "sysidentpy"}
#: thresholds of the STLSQ sweep (normalised columns: coefficients in units of the target's norm)
STLSQ_THRESHOLDS = np.geomspace(1.0, 1e-4, 25)
#: two library columns are the same term when their correlation is this close to +-1
SAME_TERM = 1e-9


def missing(peer: str) -> str | None:
    """Why ``peer`` cannot run (its package is not installed), or None."""
    mod = PEERS[peer]
    if importlib.util.find_spec(mod) is None:
        return f"{mod} is not installed (pip install 'ventctl[bench]')"
    return None


@dataclass
class Library:
    """The pressure equation of one recording: target, base columns and effect terms, each breath demeaned.

    ``owners[j]`` maps the sign (+1/-1) of term ``j``'s coefficient to the effect it names."""

    y: np.ndarray
    base: np.ndarray
    terms: np.ndarray
    names: list
    owners: list


def _within(x: np.ndarray, bidx: np.ndarray, counts: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=float)
    return x - (np.bincount(bidx, weights=x) / counts)[bidx]


def library(replay, base: str = "single_compartment") -> Library:
    """The term library of the effects :func:`ventctl.identify.diagnose.candidate_effects` would try."""
    bidx = replay.breath_index()
    counts = np.bincount(bidx).astype(float)
    q, p, dt = replay.flow_or_derived(), replay.pressure, replay.dt
    v = breath_volume(replay, q)
    w = lambda x: _within(x, bidx, counts)  # noqa: E731
    B = np.column_stack([w(q), w(v)])
    y = w(p)
    # the base's equation-error prediction (what a delay's signature differentiates)
    pred = p - (y - B @ np.linalg.lstsq(B, y, rcond=None)[0])
    sig = {"Q": q, "V": v, "Qdot": flow_derivative(q, dt), "P": p, "intP": breath_volume(replay, p),
           "integral": lambda x: breath_volume(replay, x), "prediction": pred, "dt": dt, "breath_index": bidx,
           "breath_starts": replay.breath_starts()}
    base_cols = [sig["Q"], sig["V"]]
    # the same signals with the pressure's samples shuffled: a regressor that follows the shuffle is a
    # pointwise function of the measured pressure (the left-hand side), not a term of the equation
    perm = np.random.default_rng(0).permutation(len(p))
    shuffled = dict(sig, P=p[perm], intP=breath_volume(replay, p[perm]))
    cols, names, owners = [], [], []
    for name in candidate_effects(LungModel(base)):
        cls = fx.EFFECTS[name]
        reg = cls.regressors(sig)
        if reg is not None:
            bounds = cls.coefficient_bounds()
            moved = cls.regressors(shuffled)
            picked = [(n, c, -1 if bounds.get(n, (-np.inf, np.inf))[1] <= 0 else 1) for n, c in reg.items()
                      if not any(np.array_equal(c, b) for b in base_cols)
                      and not np.allclose(moved[n], c[perm])]     # a pointwise function of P: left out
        else:
            s = cls.signature(sig)
            picked = [] if s is None else [(f"signature({name})", s, 1)]
        for n, c, sign in picked:
            c = w(c)
            for j, old in enumerate(cols):
                r = float(c @ old / np.sqrt((c @ c) * (old @ old)))
                if abs(abs(r) - 1.0) < SAME_TERM:
                    owners[j].setdefault(int(np.sign(r)) * sign, name)
                    break
            else:
                cols.append(c)
                names.append(n)
                owners.append({sign: name})
    return Library(y, B, np.column_stack(cols), names, owners)


def _project(lib: Library):
    """Target and terms with the base columns projected out (the base is always in the model)."""
    P = np.linalg.pinv(lib.base)
    r = lib.y - lib.base @ (P @ lib.y)
    T = lib.terms - lib.base @ (P @ lib.terms)
    return r, T


def order_stlsq(r: np.ndarray, T: np.ndarray) -> list[tuple[int, float]]:
    """Terms in the order they enter pysindy's STLSQ as the threshold falls, with their coefficient."""
    import warnings

    import pysindy as ps

    scale = np.linalg.norm(T, axis=0)
    Tn, rn = T / scale, r / np.linalg.norm(r)
    out: dict[int, float] = {}
    for th in STLSQ_THRESHOLDS:
        opt = ps.STLSQ(threshold=float(th), alpha=0.0, normalize_columns=False)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")      # "eliminated all coefficients" at the top of the sweep
            opt.fit(Tn, rn)
        coef = np.ravel(opt.coef_)
        for j in np.argsort(-np.abs(coef)):
            if coef[j] != 0.0 and j not in out:
                out[int(j)] = float(coef[j])
        if len(out) == T.shape[1]:
            break
    return list(out.items())


def order_frols(r: np.ndarray, T: np.ndarray) -> list[tuple[int, float]]:
    """Terms in sysidentpy's FROLS order (largest error-reduction ratio first), with the sign of their
    least-squares coefficient in the model built up to them."""
    from sysidentpy.model_structure_selection import FROLS

    m = FROLS(ylag=1, xlag=1)
    m.max_lag = 0                      # the library is given: no lagged regressors
    _, piv, _ = m.error_reduction_ratio(T, r[:, None], T.shape[1])
    out = []
    for k, j in enumerate(piv):
        sel = list(piv[:k + 1])
        coef = np.linalg.lstsq(T[:, sel], r, rcond=None)[0]
        out.append((int(j), float(coef[-1])))
    return out


ORDER = {"pysindy": order_stlsq, "sysidentpy": order_frols}


#: most effects a peer's chain selects (as ventctl's ``diagnose_chain``)
MAX_CHAIN = 3


def recommend(peer: str, replay, base: str = "single_compartment") -> dict:
    """The peer's answer on ``replay``: ``{"recommended": effect or "none", "improvement", "term",
    "chain"}``. ``chain``: the effects the peer selects, in its term order, each kept when adding its
    terms lowers the MAE by the same gate (``MIN_IMPROVEMENT``) against the effects already kept (at
    most ``MAX_CHAIN``), the sparse-regression counterpart of ``ventctl diagnose --chain``."""
    lib = library(replay, base)
    r, T = _project(lib)
    base_mae = float(np.mean(np.abs(r)))

    def mae_with(effects):
        sel = [k for k, o in enumerate(lib.owners) if set(o.values()) & set(effects)]
        res = r - T[:, sel] @ np.linalg.lstsq(T[:, sel], r, rcond=None)[0] if sel else r
        return float(np.mean(np.abs(res)))
    first, chain, current = None, [], base_mae
    for j, c in ORDER[peer](r, T):
        effect = lib.owners[j].get(int(np.sign(c)))
        if effect is None or effect in chain:
            continue
        m = mae_with(chain + [effect])
        improvement = 1.0 - m / current if current > 0 else 0.0
        if first is None:
            first = {"recommended": effect if improvement >= MIN_IMPROVEMENT else "none",
                     "improvement": improvement, "term": lib.names[j]}
        if improvement >= MIN_IMPROVEMENT:
            chain.append(effect)
            current = m
            if len(chain) == MAX_CHAIN:
                break
    out = first or {"recommended": "none", "improvement": 0.0, "term": ""}
    return {**out, "chain": chain if out["recommended"] != "none" else []}


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if len(argv) != 2 or argv[0] not in PEERS:
        print(f"usage: python -m bench.diagnose_peers {{{','.join(PEERS)}}} FILE", file=sys.stderr)
        return 2
    from ventctl.io import read_replay

    peer, path = argv
    print(json.dumps({"peer": peer, **recommend(peer, read_replay(path))}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
