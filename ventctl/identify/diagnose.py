"""Which physical effect is missing: try every effect on top of a base model, refit, rank by evidence.

:func:`diagnose` fits the base model, then adds each effect of the catalogue that fits the base (one at
a time), refits and collects the evidence. The noise floor is estimated from the data: robust second
differences of the residual (:func:`ventctl.identify.residuals.noise_floor`), the lowest over the
baseline and the candidates (a misfit's sharp edges inflate the estimate).

- **error reduction**: ``improvement = 1 - MAE/baseline MAE``;
- **information criterion on the effective number of samples**: a misfit's residual is strongly
  autocorrelated, so its ~2000 samples carry far fewer independent ones; ``n_eff = n (1 - ρ)/(1 + ρ)``
  from the lag-one autocorrelation ρ of the candidate's residual within breaths (AR(1)), and
  ``ΔBIC = n_eff ln(RSS/RSS_base) + Δk ln n_eff`` (negative: the extra parameters pay for themselves).
  Standard errors are inflated by ``√(n/n_eff)`` the same way before a parameter counts as determined;
- **breath by breath**: the share of breaths whose own MAE the candidate lowers (an effect of the lung
  shows in every breath; a fit of one odd breath or of noise does not);
- **physical plausibility**: every fitted parameter inside its bounds and not on one, determined by the
  data, and the effect's own rules (:meth:`Component.plausibility`: a circuit compliance smaller than
  the lung's, a viscoelastic static compliance that is a tissue's and not tubing, a leak larger than
  a flow sensor's tolerance);
- **residual signature**: the partial correlation of the baseline residual with the shape the effect
  would add (:meth:`Component.signature`), after projecting out the base model's own regressors.

A candidate **earns its parameters** when it is plausible, its ΔBIC is below ``-BIC_MARGIN``, it lowers
the MAE of at least ``BREATH_SHARE`` of the breaths, and either improves the MAE by
``MIN_IMPROVEMENT`` with the baseline above ``FLOOR_MARGIN`` × the floor, or has **strong evidence**
(ΔBIC below ``-STRONG_BIC`` and residual signature above ``STRONG_SIGNATURE``: a spiky effect such as
an inertance changes few samples, so its MAE gain is small). The recommendation is the earning
candidate with the lowest BIC (all candidates on the same samples), or ``"none"`` (``why`` says which
gate stopped the best candidate).

**Near-equivalence** (:class:`ventctl.physics.effects.NearEquivalence`, declared on the effect that
contains the other as a limit, e.g. viscoelastic with a tiny static compliance is a circuit
compliance): when two candidates are declared near-equivalent and the fitted one sits in that regime,
the recommendation is the plausible, parsimonious one and ``ambiguous_with`` lists the other with its
evidence and the experiment that would separate them. Components that airway-opening data cannot
tell apart at all (``equivalent_to``) are the same answer (:func:`same_answer`).

**One join for every candidate**: the candidates are fitted with the measured flow joined linearly
at the exhalation onsets too (``fit(..., onset=False)``), not each with its own estimated onset weight
(:attr:`ventctl.identify.fit.FitResult.onset_weight`): a nuisance that every candidate spends its own
way lets a physical effect buy its gain from the sampling. Measured on the 64-case reference suite
(``docs/validation.md``): with the weight estimated per candidate the right first recommendation fell
from 95.3 to 89.1 % and the chain from 92.2 to 87.5 % (a circuit compliance with its own onset weight
mimicked a 5 ms delay; a nonlinear elastance earned on the R5/C10 null at dt 33 ms).

**Search, not greed**: :func:`diagnose_chain` adds effects until none earns, trying the two best first
effects and keeping the recommendation's chain unless the other's final model earns its place over it
by the same gates. **Measurement artefacts** (clipping, drift, flow offset;
:func:`ventctl.identify.residuals.artefacts`) are reported, not explained as lung physics.
Several recordings of one lung are diagnosed together by :func:`combine_replays` (one shared fit).

Everything effect-specific lives in the effect's class (:mod:`ventctl.physics.effects`); this module
loops over the catalogue.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ventctl.errors import FitError, ModelError, VentctlError
from ventctl.identify.fit import FitResult, as_model, breath_volume, fit, fit_data
from ventctl.identify.residuals import artefacts as find_artefacts
from ventctl.identify.residuals import effective_samples, flow_signal, noise_floor
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, flow_rate
from ventctl.replay import Replay
from ventctl.units import ML_PER_L

#: a candidate must lower the ΔBIC (on the effective samples) below minus this (strong evidence on the
#: Kass-Raftery scale)
BIC_MARGIN = 10.0
#: ... and improve the MAE by at least this fraction
MIN_IMPROVEMENT = 0.05
#: ... with the baseline MAE above the noise floor by this factor
FLOOR_MARGIN = 1.15
#: ... or, instead of the last two, strong evidence: ΔBIC below minus this and residual signature above this
STRONG_BIC, STRONG_SIGNATURE = 50.0, 0.4
#: ... and lower the MAE of at least this share of the breaths
BREATH_SHARE = 0.75
#: a parameter whose standard error (inflated to the effective samples) exceeds this share of its
#: value is not determined by the data
MAX_RSE = 0.5
#: a near-equivalent candidate is ambiguous with the recommendation when its MAE is within this factor
AMBIGUOUS_MAE_FACTOR = 1.5
#: longest chain :func:`diagnose_chain` builds, and how many first effects it tries
MAX_CHAIN, CHAIN_BRANCHES = 3, 2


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
        MAE (cmH2O), ``1 - mae/baseline``, ΔBIC on the effective samples, partial correlation of the
        baseline residual with the effect's signature (-1..1).
    plausible : bool
        Fitted parameters physically plausible and determined by the data.
    earns : bool
        Meets every criterion of a recommendation (see the module docstring).
    reasons : list of str
        Why it is implausible or does not earn its parameters (the first is the decisive one).
    meaning : str
        One sentence of physical meaning.
    error : str
        Why the fit failed, if it did.
    n_eff : float
        Effective number of independent samples of its residual.
    breath_share : float
        Share of breaths whose MAE it lowers.
    delta_bic_raw : float
        ΔBIC on all samples (white-noise assumption), for comparison.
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
    n_eff: float = float("nan")
    breath_share: float = float("nan")
    delta_bic_raw: float = float("nan")

    @property
    def params(self) -> dict:
        """Fitted parameters of the effect (and the base's, which change with it), user units."""
        return dict(self.fit.params) if self.fit is not None else {}

    @property
    def reason(self) -> str:
        """The one reason it does (or does not) earn its parameters."""
        if self.fit is None:
            return f"fit failed: {self.error}"
        if self.earns:
            how = ("strong evidence" if self.improvement < MIN_IMPROVEMENT else
                   f"MAE {100 * self.improvement:+.1f} %")
            return f"earns: ΔBIC {self.delta_bic:+.0f} on {self.n_eff:.0f} effective samples, {how}"
        return self.reasons[0] if self.reasons else "does not earn its parameters"

    @property
    def evidence(self) -> str:
        """The evidence in numbers, one line."""
        if self.fit is None:
            return f"fit failed: {self.error}"
        own = {n: self.fit.params[n] for n in fx.EFFECTS[self.effect].param_names}
        parts = ", ".join(f"{n} = {v:.4g} ± {self.fit.stderr.get(n, float('nan')):.2g} {fx.PARAMS[n].unit}"
                          for n, v in own.items())
        s = (f"MAE {self.mae:.3f} cmH2O ({100 * self.improvement:+.1f} %), ΔBIC {self.delta_bic:+.1f} on "
             f"{self.n_eff:.0f} effective samples (ΔBIC {self.delta_bic_raw:+.0f} on all), better on "
             f"{100 * self.breath_share:.0f} % of breaths, residual signature r = {self.signature:+.2f}; {parts}")
        if self.reasons:
            s += "; " + "; ".join(self.reasons)
        return s

    def to_dict(self) -> dict:
        return {"effect": self.effect, "mae": _f(self.mae), "improvement": _f(self.improvement),
                "params": {k: float(v) for k, v in self.params.items()}, "plausible": bool(self.plausible),
                "evidence": self.evidence, "delta_bic": _f(self.delta_bic), "delta_bic_all_samples":
                _f(self.delta_bic_raw), "n_eff": _f(self.n_eff), "breath_share": _f(self.breath_share),
                "signature": _f(self.signature), "earns": bool(self.earns), "reason": self.reason,
                "meaning": self.meaning}


def _f(x):
    x = float(x)
    return x if np.isfinite(x) else None


@dataclass(frozen=True)
class Ambiguity:
    """A candidate the data cannot separate from the recommendation (a declared near-equivalence)."""

    effect: str
    regime: str
    mapping: str
    experiment: str
    evidence: str

    def to_dict(self) -> dict:
        return {"effect": self.effect, "regime": self.regime, "mapping": self.mapping,
                "experiment": self.experiment, "evidence": self.evidence}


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
    ambiguities : list of Ambiguity
        Near-equivalent candidates the data do not separate from the recommendation.
    artefacts : list of ventctl.identify.residuals.Artefact
        Measurement artefacts found in the recording.
    why : str
        Why the recommendation (or "none").
    """

    baseline: FitResult
    noise_floor: float
    candidates: list
    recommended: str
    ambiguities: list = field(default_factory=list)
    artefacts: list = field(default_factory=list)
    why: str = ""

    @property
    def ambiguous_with(self) -> list[str]:
        return [a.effect for a in self.ambiguities]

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
            return f"none: {self.why}"
        c = self.best
        s = f"add {c.effect}: {c.meaning}. Evidence: {c.evidence}"
        for a in self.ambiguities:
            s += (f". The data cannot separate it from {a.effect} ({a.regime}; {a.mapping}); "
                  f"to separate them: {a.experiment}")
        return s

    def to_dict(self) -> dict:
        """The CLI's JSON form (keys of the issue's contract, plus a few extra)."""
        return {"baseline": {"model": self.baseline.model.name, "mae": self.baseline.mae,
                             "mae_thesis": _f(self.baseline.mae_thesis), "criterion": self.baseline.criterion,
                             "params": {k: float(v) for k, v in self.baseline.params.items()},
                             "mode": self.baseline.mode, "bic": self.baseline.bic},
                "noise_floor": _f(self.noise_floor),
                "candidates": [c.to_dict() for c in self.candidates],
                "recommended": self.recommended,
                "ambiguous_with": self.ambiguous_with,
                "ambiguities": [a.to_dict() for a in self.ambiguities],
                "artefacts": [a.to_dict() for a in self.artefacts],
                "why": self.why}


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
    sig = {"Q": q, "V": v, "P": replay.pressure, "Qdot": flow_rate(replay, q),
           "prediction": baseline.prediction, "dt": dt, "breath_index": bidx, "breath_starts": replay.breath_starts()}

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


def delta_bic(res: FitResult, baseline: FitResult, n_eff: float) -> float:
    """ΔBIC of ``res`` against ``baseline`` on ``n_eff`` effective samples."""
    rss = float(res.residual @ res.residual)
    rss0 = float(baseline.residual @ baseline.residual)
    dk = res.n_params - baseline.n_params
    return float(n_eff * np.log(max(rss, 1e-300) / max(rss0, 1e-300)) + dk * np.log(n_eff))


def _evidence(res: FitResult, ref: FitResult, bidx: np.ndarray) -> tuple[float, float, float, float]:
    """``(improvement, n_eff, ΔBIC, breath share)`` of ``res`` against ``ref`` on the same samples: the MAE
    gain, the effective samples of ``res``'s residual, the ΔBIC on them, the share of breaths it lowers."""
    improvement = 1.0 - res.mae / ref.mae if ref.mae > 0 else 0.0
    n_eff = effective_samples(res.residual, bidx)
    ref_breath = np.asarray(ref.breath_mae)
    share = float(np.mean(np.asarray(res.breath_mae) < ref_breath)) if len(ref_breath) else 0.0
    return improvement, n_eff, delta_bic(res, ref, n_eff), share


def _breath_data(replay: Replay) -> fx.FitData:
    """:func:`fit_data` plus the breath scale the leak rules need (inspiratory pressure, volume, time)."""
    q = flow_signal(replay)
    data = fit_data(replay, q)
    insp = replay.inspiration()
    bidx = replay.breath_index()
    counts = np.bincount(bidx, weights=insp.astype(float))
    ok = counts > 0
    if not ok.any():
        return data
    p_in = np.bincount(bidx, weights=replay.pressure * insp)[ok] / counts[ok]
    v_in = np.bincount(bidx, weights=np.clip(q, 0.0, None) * insp)[ok] * replay.dt
    return replace(data, p_insp=float(np.median(p_in)), v_insp=float(np.median(v_in)),
                   t_insp=float(np.median(counts[ok])) * replay.dt)


def _plausibility(effect: str, res: FitResult, data: fx.FitData, n_eff: float) -> list[str]:
    """Reasons why the fitted effect is not physically plausible (empty: plausible): any parameter on
    its bound, the effect's own parameters not determined (standard error inflated to the effective
    samples), and the effect's own rules."""
    cls = fx.EFFECTS[effect]
    info = {p.name: p for p in res.model.parameters()}
    out = [w for w in res.warnings if "sits on its bound" in w]
    inflate = np.sqrt(len(res.residual) / max(n_eff, 1.0))
    for n in cls.param_names:
        v, se = res.params[n], res.stderr.get(n, np.nan) * inflate
        if any(w.startswith(n + " ") for w in out):
            continue
        if np.isfinite(se) and abs(v) > 0 and se > MAX_RSE * abs(v):
            out.append(f"{n} = {v:.4g} ± {se:.2g} {info[n].unit} (on the effective samples): not determined "
                       f"by these data")
    return out + cls.plausibility(res.params, res.model, data)


def _restart(model: LungModel, effect: str, baseline: FitResult) -> dict:
    """Start of a refit of ``model + effect`` at the effect's near-vanishing point, the base at its fit:
    a parameter the effect replaces hands its value to the effect's first parameter (R -> K1)."""
    cls = fx.EFFECTS[effect]
    start = {**baseline.params, **cls.near_vanishing}
    for r in cls.replaces:
        if r in baseline.params:
            start[cls.param_names[0]] = baseline.params[r]
    return start


def combine_replays(replays) -> Replay:
    """Several recordings of one lung as one replay (a fit shared across files): the samples one after
    the other, each file's breaths kept as breaths (every breath has its own offset in the fit anyway).

    Raises
    ------
    FitError
        When the recordings differ in sample period or in the signals they carry.
    """
    replays = list(replays)
    if len(replays) == 1:
        return replays[0]
    first = replays[0]
    names = [r.path or r.meta.source or f"recording {i + 1}" for i, r in enumerate(replays)]
    for r, name in zip(replays[1:], names[1:]):
        if not np.isclose(r.dt, first.dt, rtol=1e-6):
            raise FitError(f"{name}: sample period {r.dt:g} s differs from {names[0]}'s {first.dt:g} s; "
                           f"recordings diagnosed together must share dt")
        cols, cols0 = [c for c in r.columns() if c != "breath_id"], [c for c in first.columns() if c != "breath_id"]
        if cols != cols0:
            raise FitError(f"{name}: columns {', '.join(cols)} differ from {names[0]}'s {', '.join(cols0)}; "
                           f"recordings diagnosed together must carry the same signals")
    changes = {}
    offset = 0
    bids = []
    for r in replays:
        bids.append(r.breath_index() + offset)
        offset = bids[-1][-1] + 1
    for col in ("pressure", "flow", "volume", "u_in", "u_out", "target"):
        if getattr(first, col, None) is not None:
            changes[col] = np.concatenate([getattr(r, col) for r in replays])
    changes["time"] = np.arange(sum(len(r) for r in replays)) * first.dt + first.time[0]
    changes["breath_id"] = np.concatenate(bids)
    return first.with_(**changes)


def fit_nested(model, effect: str, replay: Replay, baseline: FitResult, **fit_kw) -> FitResult:
    """Fit ``model + effect`` (model first, data second, as :func:`~ventctl.identify.fit.fit`); a nested
    model cannot be worse than its base, so a nonlinear fit that ends above ``baseline`` (the fit of
    ``model``, same criterion) is restarted from the base at the effect's near-vanishing point and the
    better of the two is returned."""
    model = as_model(model)
    res = fit(model + effect, replay, mode=baseline.mode, **fit_kw)
    if res.stage == "nonlinear" and res.mae > baseline.mae:
        res2 = fit(model + effect, replay, mode=baseline.mode, start=_restart(model, effect, baseline), **fit_kw)
        res = res2 if res2.mae < res.mae else res
    return res


def _fit_candidates(model, replay, baseline, names, progress, fit_kw) -> dict:
    fits: dict[str, FitResult | str] = {}
    for name in names:
        try:
            fits[name] = fit_nested(model, name, replay, baseline, **fit_kw)
        except VentctlError as e:
            fits[name] = str(e)
        if progress is not None:
            progress(name)
    return fits


def diagnose(base, replay, *, mode: str | None = None, effects=None, progress=None, **fit_kw) -> Diagnosis:
    """Try every effect on top of ``base``, refit, and rank by evidence (see the module docstring).

    Parameters
    ----------
    base : LungModel or str
        The model to extend (a base or a chain: diagnose finds the next missing effect), e.g.
        ``"single_compartment"``. Model first, data second, as :func:`~ventctl.identify.fit.fit`.
    replay : Replay or sequence of Replay
        The recording, or several recordings of one lung (one fit shared across them,
        :func:`combine_replays`).
    mode : {"flow", "command"}, optional
        Default: the replay's (flow when it carries flow or volume).
    effects : sequence of str, optional
        Candidates to try (default: every applicable effect of the catalogue).
    progress : callable, optional
        Called with each candidate's name once it is fitted (for progress bars).
    **fit_kw
        Passed to :func:`ventctl.identify.fit.fit` (``valve``, ``r_exhale``, ...). ``onset`` defaults
        to False: the candidates are compared under the linear join at the exhalation onsets (see the
        module docstring).
    """
    model = as_model(base)
    replay = replay if isinstance(replay, Replay) else combine_replays(replay)
    fit_kw.setdefault("onset", False)
    baseline = fit(model, replay, mode=mode, **fit_kw)
    names = candidate_effects(model) if effects is None else [e for e in effects if e in candidate_effects(model)]
    fits = _fit_candidates(model, replay, baseline, names, progress, fit_kw)
    return decide(replay, baseline, fits)


def decide(replay: Replay, baseline: FitResult, fits: dict) -> Diagnosis:
    """The evidence and the recommendation from the baseline and the candidates' fits (``effect ->
    FitResult`` or the error message of a failed fit): the decision part of :func:`diagnose`."""
    bidx = replay.breath_index()
    sig = signatures(replay, baseline)
    # the noise floor is a property of the data: the best estimate comes from the residual with the
    # fewest sharp model errors (second differences of a misfit at flow edges inflate it)
    floor = min([noise_floor(baseline.residual, bidx)] +
                [noise_floor(f.residual, bidx) for f in fits.values() if isinstance(f, FitResult)])
    above_floor = baseline.mae > FLOOR_MARGIN * floor
    data = _breath_data(replay)
    cands = []
    for name, res in fits.items():
        if isinstance(res, str):
            cands.append(Candidate(name, None, float("nan"), float("nan"), float("nan"), sig.get(name, 0.0),
                                   False, False, [res], fx.EFFECTS[name].meaning, error=res))
            continue
        improvement, n_eff, dbic, share = _evidence(res, baseline, bidx)
        s = sig.get(name, 0.0)
        reasons = _plausibility(name, res, data, n_eff)
        strong = dbic < -STRONG_BIC and s > STRONG_SIGNATURE
        why = []
        if dbic > -BIC_MARGIN:
            why.append(f"ΔBIC {dbic:+.1f} on {n_eff:.0f} effective samples does not pay for the parameters")
        if share < BREATH_SHARE:
            why.append(f"lowers the MAE of only {100 * share:.0f} % of the breaths (at least "
                       f"{100 * BREATH_SHARE:.0f} % needed)")
        if not strong:
            if not above_floor:
                why.append(f"baseline already at the noise floor ({baseline.mae:.3f} vs {floor:.3f} cmH2O) and "
                           f"no strong evidence (ΔBIC {dbic:+.0f}, signature {s:+.2f})")
            elif improvement < MIN_IMPROVEMENT:
                why.append(f"MAE improves by only {100 * improvement:.1f} % and no strong evidence "
                           f"(ΔBIC {dbic:+.0f}, signature {s:+.2f})")
        plausible = not reasons
        earns = plausible and not why
        cands.append(Candidate(name, res, res.mae, improvement, dbic, s, plausible, earns, reasons + why,
                               fx.EFFECTS[name].meaning, n_eff=n_eff, breath_share=share,
                               delta_bic_raw=res.bic - baseline.bic))
    # ranked on the same samples for every candidate (their effective samples differ)
    earning = sorted((c for c in cands if c.earns), key=lambda c: c.fit.bic)
    rest = sorted((c for c in cands if not c.earns), key=lambda c: (np.inf if c.fit is None else c.mae))
    recommended, ambiguities = _resolve(earning, cands, data)
    if recommended is not None:
        earning = [recommended] + [c for c in earning if c is not recommended]
        why = f"{recommended.effect} {recommended.reason}"
    elif rest and rest[0].fit is not None:
        why = (f"no effect earns its parameters; the best candidate {rest[0].effect} (MAE {rest[0].mae:.3f} "
               f"cmH2O): {rest[0].reason}; {baseline.model.name} MAE {baseline.mae:.3f} cmH2O, noise floor "
               f"{floor:.3f} cmH2O")
    else:
        why = f"no candidate could be fitted; {baseline.model.name} MAE {baseline.mae:.3f} cmH2O"
    return Diagnosis(baseline=baseline, noise_floor=floor, candidates=earning + rest,
                     recommended=recommended.effect if recommended is not None else "none",
                     ambiguities=ambiguities, why=why,
                     artefacts=find_artefacts(replay, baseline.model.static_compliance() * ML_PER_L))


def _near(a: Candidate, b: Candidate, data) -> fx.NearEquivalence | None:
    """The declared near-equivalence between candidates ``a`` and ``b`` whose regime holds at the
    declaring candidate's fitted values (either direction), or None."""
    for x, y in ((a, b), (b, a)):
        for ne in fx.EFFECTS[x.effect].near_equivalent:
            if ne.other == y.effect and x.fit is not None and ne.holds(x.fit.params, data):
                return ne
    return None


def _resolve(earning: list, cands: list, data) -> tuple[Candidate | None, list]:
    """The recommendation among the earning candidates and the near-equivalent candidates the data do
    not separate from it: of a near-equivalent pair that both earn, the parsimonious one (fewer
    parameters) is recommended; a near-equivalent that does not earn is listed when its MAE is within
    ``AMBIGUOUS_MAE_FACTOR`` of the recommendation's."""
    if not earning:
        return None, []

    def pairs(x):
        out = []
        for c in cands:
            if c is x or c.fit is None:
                continue
            ne = _near(x, c, data)
            if ne is not None and (c.earns or c.mae <= AMBIGUOUS_MAE_FACTOR * x.mae):
                out.append((c, ne))
        return out
    top = earning[0]
    group = [top] + [c for c, _ in pairs(top) if c.earns]
    rec = min(group, key=lambda c: (len(fx.EFFECTS[c.effect].param_names), c.fit.bic))
    return rec, [Ambiguity(c.effect, ne.regime, ne.mapping, ne.experiment, c.evidence) for c, ne in pairs(rec)]


def diagnose_chain(base, replay, *, max_effects: int = MAX_CHAIN, branches: int = CHAIN_BRANCHES,
                   **kw) -> list[Diagnosis]:
    """Add effects one at a time until none earns its parameters (or ``max_effects`` are added), trying
    the ``branches`` best first effects (the recommendation, the effects ambiguous with it, the next
    earning candidates). The recommendation's chain is kept unless another branch's final model earns
    its place over it by the candidates' own gates (:func:`_beats`): a wrong first pick that dead-ends
    is replaced, a branch that only adds parameters is not.

    Returns the diagnoses along the kept chain, one per step: the first is the diagnosis of ``base``
    (its ``recommended`` is the branch's first effect), the last recommends ``"none"`` unless the chain
    stopped at ``max_effects``; :func:`chain_effects` lists the adopted effects.
    """
    model = as_model(base)
    replay = replay if isinstance(replay, Replay) else combine_replays(replay)
    first = diagnose(model, replay, **kw)
    if first.recommended == "none" or max_effects < 1:
        return [first]
    # branches start from effects that earn their parameters (an ambiguous alternative the first
    # diagnosis found implausible, e.g. a "tissue" of tubing size, is the recommendation's behaviour
    # in another parametrisation, not a different path)
    starts = [first.recommended] + [a for a in first.ambiguous_with if first.candidate(a).earns] + \
        [c.effect for c in first.candidates if c.earns and c.effect != first.recommended]
    starts = list(dict.fromkeys(starts))[:max(1, branches)]
    bidx = replay.breath_index()
    best = None
    for s in starts:
        chain = [first if s == first.recommended else replace(first, recommended=s, ambiguities=[])]
        m = model + s
        while len(chain) < max_effects:
            d = diagnose(m, replay, **kw)
            chain.append(d)
            if d.recommended == "none":
                break
            m = m + d.recommended
        final = chain[-1].baseline if chain[-1].recommended == "none" else chain[-1].best.fit
        if best is None or _beats(final, best[0], bidx):
            best = (final, chain)
    return best[1]


def _beats(res: FitResult, ref: FitResult, bidx: np.ndarray) -> bool:
    """True when the final model of one chain earns its place over another chain's (the recommendation's
    branch is the reference): the evidence gates of a candidate against its baseline, ΔBIC below
    ``-BIC_MARGIN`` on the effective samples, the MAE lower by ``MIN_IMPROVEMENT`` and on at least
    ``BREATH_SHARE`` of the breaths. A chain that only ends on more parameters, or on an effect the data
    cannot tell from the recommendation's, does not replace it."""
    improvement, _, dbic, share = _evidence(res, ref, bidx)
    return dbic < -BIC_MARGIN and improvement >= MIN_IMPROVEMENT and share >= BREATH_SHARE


def chain_effects(chain: list) -> list[str]:
    """The effects a :func:`diagnose_chain` result adopts, in order."""
    return [d.recommended for d in chain if d.recommended != "none"]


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


__all__ = ["diagnose", "decide", "diagnose_chain", "fit_nested", "chain_effects", "combine_replays", "adopt", "Diagnosis",
           "Candidate", "Ambiguity", "Adoption", "candidate_effects", "signatures", "effective_samples",
           "delta_bic", "same_answer", "FitError"]
