"""Which physical effect is missing: try every effect on top of a base model, refit, rank by evidence.

:func:`diagnose` fits the base model, then adds each effect of the catalogue
that fits the base (one at a time), refits and collects the evidence:

The noise floor is estimated from the data: robust second differences of the residual
(:func:`ventctl.identify.residuals.noise_floor`), the lowest over the baseline and the candidates (a
misfit's sharp edges inflate the estimate; the best model's residual is closest to white noise).

- **error reduction**: ``improvement = 1 - MAE/baseline MAE``;
- **information criterion**: ``ΔBIC = BIC(candidate) - BIC(baseline)`` (negative: the extra parameters
  pay for themselves; each costs ln n);
- **physical plausibility**: fitted parameters inside their bounds and not pinned to one, determined
  by the data (relative standard error), and the effect's own rules (:meth:`Component.plausibility`:
  e.g. a circuit compliance smaller than the lung's);
- **residual signature**: the partial correlation of the baseline residual with the shape the effect
  would add (:meth:`Component.signature`, e.g. ``Q|Q|`` for Rohrer), computed after projecting out the
  base model's own regressors.

Everything effect-specific (meaning, vanishing limit for restarts, plausibility, signature, models it
cannot be told from) lives in the effect's class (:mod:`ventctl.physics.effects`); this module loops
over the catalogue.

A candidate **earns its parameters** when it is plausible, lowers the BIC by more than
``BIC_MARGIN``, improves the MAE by at least ``MIN_IMPROVEMENT``, and the baseline is not already at
the noise floor (MAE above ``FLOOR_MARGIN`` × floor). The recommendation is the earning candidate with
the lowest BIC, or ``"none"``. Components that cannot be told apart from airway-opening data
(``equivalent_to``: viscoelastic and parallel_two_compartment) are the same answer (:func:`same_answer`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from ventctl.errors import FitError, ModelError, VentctlError
from ventctl.identify.fit import FitResult, as_model, breath_volume, fit, fit_data
from ventctl.identify.residuals import flow_signal, noise_floor
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, flow_derivative
from ventctl.replay import Replay

#: a candidate must lower the BIC by more than this (strong evidence on the Kass-Raftery scale)
BIC_MARGIN = 10.0
#: ... and improve the MAE by at least this fraction
MIN_IMPROVEMENT = 0.05
#: ... and the baseline MAE must exceed the noise floor by this factor
FLOOR_MARGIN = 1.15

@dataclass(frozen=True)
class Candidate:
    """One effect tried on top of the base model.

    Attributes
    ----------
    effect : str
        Effect name.
    fit : FitResult or None
        The refit of ``base + effect`` (None when it failed: see ``error``).
    mae, improvement, delta_bic, signature : float
        MAE (cmH2O), ``1 - mae/baseline``, ΔBIC, partial correlation of the baseline residual with
        the effect's signature (-1..1; positive when the residual looks like what the effect adds).
    plausible : bool
        Fitted parameters physically plausible and determined by the data.
    earns : bool
        Meets every criterion of a recommendation (see the module docstring).
    reasons : list of str
        Why it is implausible or does not earn its parameters.
    meaning : str
        One sentence of physical meaning.
    error : str
        Why the fit failed, if it did.
    """

    effect: str
    fit: FitResult | None
    mae: float
    improvement: float
    delta_bic: float
    signature: float
    plausible: bool
    earns: bool
    reasons: list = field(default_factory=list)
    meaning: str = ""
    error: str = ""

    @property
    def params(self) -> dict:
        """Fitted parameters of the effect (and the base's, which change with it), user units."""
        return dict(self.fit.params) if self.fit is not None else {}

    @property
    def evidence(self) -> str:
        """The evidence in numbers, one line."""
        if self.fit is None:
            return f"fit failed: {self.error}"
        own = {n: self.fit.params[n] for n in fx.EFFECTS[self.effect].param_names}
        parts = ", ".join(f"{n} = {v:.4g} ± {self.fit.stderr.get(n, float('nan')):.2g} {fx.PARAMS[n].unit}"
                          for n, v in own.items())
        s = (f"MAE {self.mae:.3f} cmH2O ({100 * self.improvement:+.1f} %), ΔBIC {self.delta_bic:+.1f}, "
             f"residual signature r = {self.signature:+.2f}; {parts}")
        if self.reasons:
            s += "; " + "; ".join(self.reasons)
        return s

    def to_dict(self) -> dict:
        return {"effect": self.effect, "mae": _f(self.mae), "improvement": _f(self.improvement),
                "params": {k: float(v) for k, v in self.params.items()}, "plausible": bool(self.plausible),
                "evidence": self.evidence, "delta_bic": _f(self.delta_bic), "signature": _f(self.signature),
                "earns": bool(self.earns), "meaning": self.meaning}


def _f(x):
    x = float(x)
    return x if np.isfinite(x) else None


@dataclass(frozen=True)
class Diagnosis:
    """Result of :func:`diagnose`.

    Attributes
    ----------
    baseline : FitResult
        The base model's fit.
    noise_floor : float
        MAE a perfect model would reach on these data (white noise only), cmH2O.
    candidates : list of Candidate
        Ranked: earning candidates first (by BIC), then the rest by MAE.
    recommended : str
        Effect name, or ``"none"``.
    """

    baseline: FitResult
    noise_floor: float
    candidates: list
    recommended: str

    def candidate(self, effect: str) -> Candidate:
        for c in self.candidates:
            if c.effect == effect:
                return c
        raise ModelError(f"effect {effect!r} was not a candidate; candidates: "
                         f"{', '.join(c.effect for c in self.candidates)}")

    @property
    def best(self) -> Candidate | None:
        """The recommended candidate (None for "none")."""
        return None if self.recommended == "none" else self.candidate(self.recommended)

    def summary(self) -> str:
        """One sentence: the recommendation and why."""
        if self.recommended == "none":
            return (f"none: {self.baseline.model.name} is at the noise floor or no effect earns its parameters "
                    f"(MAE {self.baseline.mae:.3f} cmH2O, noise floor {self.noise_floor:.3f} cmH2O)")
        c = self.best
        return f"add {c.effect}: {c.meaning}. Evidence: {c.evidence}"

    def to_dict(self) -> dict:
        """The CLI's JSON form (keys of the issue's contract, plus a few extra)."""
        return {"baseline": {"model": self.baseline.model.name, "mae": self.baseline.mae,
                             "mae_thesis": _f(self.baseline.mae_thesis), "criterion": self.baseline.criterion,
                             "params": {k: float(v) for k, v in self.baseline.params.items()},
                             "mode": self.baseline.mode, "bic": self.baseline.bic},
                "noise_floor": _f(self.noise_floor),
                "candidates": [c.to_dict() for c in self.candidates],
                "recommended": self.recommended}


def candidate_effects(model: LungModel) -> list[str]:
    """Effects that can be added to ``model``: not present, slot free, applicable to its base."""
    taken = {e.slot for e in model.effects}
    if model.tissue is not type(model.base):
        taken.add("tissue")
    out = []
    for name, cls in fx.EFFECTS.items():
        if name in model.effect_names or cls.slot in taken:
            continue
        if cls.applies_to and model.base.name not in cls.applies_to:
            continue
        out.append(name)
    return out


def signatures(replay: Replay, baseline: FitResult) -> dict[str, float]:
    """Partial correlation of the baseline residual with each effect's signature
    (:meth:`Component.signature`), after projecting out the base model's own regressors (flow, volume)."""
    dt = replay.dt
    bidx = replay.breath_index()
    counts = np.bincount(bidx).astype(float)
    q = flow_signal(replay)
    v = breath_volume(replay, q)
    sig = {"Q": q, "V": v, "P": replay.pressure, "Qdot": flow_derivative(q, dt), "prediction": baseline.prediction,
           "dt": dt, "breath_index": bidx, "breath_starts": replay.breath_starts()}

    def within(x):
        return x - (np.bincount(bidx, weights=x) / counts)[bidx]
    X = np.column_stack([within(q), within(v)])
    r = within(baseline.residual)
    out = {}
    for name, cls in fx.EFFECTS.items():
        s = cls.signature(sig)
        if s is None:
            continue
        s = within(np.asarray(s, dtype=float))
        s = s - X @ np.linalg.lstsq(X, s, rcond=None)[0]
        den = np.sqrt((s @ s) * (r @ r))
        out[name] = float(s @ r / den) if den > 0 else 0.0
    return out


def _plausibility(effect: str, res: FitResult, data: fx.FitData) -> list[str]:
    """Reasons why the fitted effect is not physically plausible (empty: plausible): its parameters'
    warnings (on a bound, poorly determined) and the effect's own rules."""
    cls = fx.EFFECTS[effect]
    reasons = [w for w in res.warnings if any(w.startswith(n + " ") for n in cls.param_names)]
    return reasons + cls.plausibility(res.params, res.model, data)


def _restart(model: LungModel, effect: str, baseline: FitResult) -> dict:
    """Start of a refit of ``model + effect`` at the effect's near-vanishing point, the base at its fit:
    a parameter the effect replaces hands its value to the effect's first parameter (R -> K1)."""
    cls = fx.EFFECTS[effect]
    start = {**baseline.params, **cls.near_vanishing}
    for r in cls.replaces:
        if r in baseline.params:
            start[cls.param_names[0]] = baseline.params[r]
    return start


def diagnose(base, replay: Replay, *, mode: str | None = None, effects=None, progress=None,
             **fit_kw) -> Diagnosis:
    """Try every effect on top of ``base``, refit, and rank by evidence (see the module docstring).

    Parameters
    ----------
    base : LungModel or str
        The model to extend (a base or a chain: diagnose finds the next missing effect), e.g.
        ``"single_compartment"``. Model first, data second, as :func:`~ventctl.identify.fit.fit`.
    replay : Replay
        The recording.
    mode : {"flow", "command"}, optional
        Default: the replay's (flow when it carries flow or volume).
    effects : sequence of str, optional
        Candidates to try (default: every applicable effect of the catalogue).
    progress : callable, optional
        Called with each candidate's name once it is fitted (for progress bars).
    **fit_kw
        Passed to :func:`ventctl.identify.fit.fit` (``valve``, ``r_exhale``, ...).
    """
    model = as_model(base)
    baseline = fit(model, replay, mode=mode, **fit_kw)
    bidx = replay.breath_index()
    names = candidate_effects(model) if effects is None else list(effects)
    sig = signatures(replay, baseline)
    fits: dict[str, FitResult | str] = {}
    for name in names:
        try:
            res = fit(model + name, replay, mode=baseline.mode, **fit_kw)
            if res.stage == "nonlinear" and res.mae > baseline.mae:
                # a nested model cannot be worse than its base: restart from the base at the effect's
                # vanishing limit
                res2 = fit(model + name, replay, mode=baseline.mode, start=_restart(model, name, baseline), **fit_kw)
                res = res2 if res2.mae < res.mae else res
            fits[name] = res
        except VentctlError as e:
            fits[name] = str(e)
        if progress is not None:
            progress(name)
    # the noise floor is a property of the data: the best estimate comes from the residual with the
    # fewest sharp model errors (second differences of a misfit at flow edges inflate it)
    floor = min([noise_floor(baseline.residual, bidx)] +
                [noise_floor(f.residual, bidx) for f in fits.values() if isinstance(f, FitResult)])
    at_floor = baseline.mae <= FLOOR_MARGIN * floor
    data = fit_data(replay, flow_signal(replay))
    cands = []
    for name, res in fits.items():
        if isinstance(res, str):
            cands.append(Candidate(name, None, float("nan"), float("nan"), float("nan"), sig.get(name, 0.0),
                                   False, False, [res], fx.EFFECTS[name].meaning, error=res))
            continue
        improvement = 1.0 - res.mae / baseline.mae if baseline.mae > 0 else 0.0
        dbic = res.bic - baseline.bic
        reasons = _plausibility(name, res, data)
        plausible = not reasons
        why = []
        if at_floor:
            why.append(f"baseline already at the noise floor ({baseline.mae:.3f} vs {floor:.3f} cmH2O)")
        if dbic > -BIC_MARGIN:
            why.append(f"ΔBIC {dbic:+.1f} does not pay for the parameters")
        if improvement < MIN_IMPROVEMENT:
            why.append(f"MAE improves by only {100 * improvement:.1f} %")
        earns = plausible and not why
        cands.append(Candidate(name, res, res.mae, improvement, dbic, sig.get(name, 0.0), plausible, earns,
                               reasons + (why if plausible else []), fx.EFFECTS[name].meaning))
    earning = sorted((c for c in cands if c.earns), key=lambda c: c.fit.bic)
    rest = sorted((c for c in cands if not c.earns), key=lambda c: (np.inf if c.fit is None else c.mae))
    ranked = earning + rest
    return Diagnosis(baseline=baseline, noise_floor=floor, candidates=ranked,
                     recommended=earning[0].effect if earning else "none")


@dataclass(frozen=True)
class Adoption:
    """Before/after of adopting an effect: the two fits and their errors."""

    effect: str
    before: FitResult
    after: FitResult

    @property
    def improvement(self) -> float:
        """``1 - MAE_after / MAE_before``."""
        return 1.0 - self.after.mae / self.before.mae if self.before.mae > 0 else 0.0

    def to_dict(self) -> dict:
        def one(f):
            return {"model": f.model.name, "mae": f.mae, "rmse": f.rmse, "mae_inspiration": f.mae_inspiration,
                    "bic": f.bic, "params": {k: float(v) for k, v in f.params.items()}}
        return {"effect": self.effect, "before": one(self.before), "after": one(self.after),
                "improvement": self.improvement}


def adopt(model, replay: Replay, effect, *, before: FitResult | None = None, **fit_kw) -> Adoption:
    """Add ``effect`` to ``model`` (``model + effect``), refit to ``replay``, and return the before/after
    fits (model first, data second, as :func:`~ventctl.identify.fit.fit`).

    Repeatable: pass ``adoption.after.model`` back in to add the next effect.
    """
    model = as_model(model)
    if isinstance(effect, str):
        fx.effect_class(effect)
    before = before or fit(model, replay, **fit_kw)
    try:
        new = model + effect
    except ModelError:
        raise
    after = fit(new, replay, mode=before.mode, **fit_kw)
    name = effect if isinstance(effect, str) else getattr(effect, "name", str(effect))
    return Adoption(name, before, after)


def _equivalents(name: str) -> tuple[str, ...]:
    cls = fx.EFFECTS.get(name) or fx.BASES.get(name)
    return (name,) + (tuple(cls.equivalent_to) if cls is not None else ())


def same_answer(found: str, truth: str) -> bool:
    """True when ``found`` names the effect ``truth`` or one input-output equivalent to it."""
    return found in _equivalents(truth) or truth in _equivalents(found)


__all__ = ["diagnose", "adopt", "Diagnosis", "Candidate", "Adoption", "candidate_effects", "signatures",
           "same_answer", "FitError"]
