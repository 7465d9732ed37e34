"""The reference validation suite (cases made by :mod:`ventctl.testing.reference`, with their truth) and
the measurement harness that scores ventctl's identification and diagnosis on it (issues 12 and 13).

Every case is a seeded :class:`~ventctl.testing.reference.Config` plus its truth: the true model as a
ventctl chain and its parameters in ventctl's names and units. :func:`reference_suite` simulates them
(vectorised over the cases that share the record length and fine step; each recording cached on disk, keyed by
its configuration and the simulator's source). :func:`measure` fits, on one case, the true model (parameter
recovery, MAE against the noise floor), the single compartment, and runs the diagnosis; its figures are
what ``tests/test_validation_reference.py`` judges and ``bench/bench_reference.py`` reports.

Unlike :mod:`ventctl.testing.reference`, this module uses ventctl's public identification API (that is
what it measures): :func:`ventctl.identify.fit.fit`, :meth:`ventctl.physics.lung.LungModel.from_chain`,
:func:`ventctl.identify.residuals.noise_floor` and :func:`ventctl.identify.diagnose.diagnose`.
"""

from __future__ import annotations

import hashlib
import inspect
import os
import pickle
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ventctl.errors import VentctlError
from ventctl.testing import reference as ref
from ventctl.testing.reference import Config, Lung, Protocol, Sensors

#: the sample periods of the suite, s (33 ms is the Kaggle ventilator data's)
SUITE_DTS = (0.005, 0.01, 0.02, 0.033)
#: record length of every case, s
CASE_DURATION_S = 15.0
#: environment variable naming the directory of the on-disk cache (default: the user cache directory)
CACHE_ENV = "VENTCTL_REFERENCE_CACHE"
#: acceptance targets of issue 12: parameter recovery (%), true model and null single compartment
#: MAE as a multiple of the noise floor
RECOVERY_TARGET_PCT, FLOOR_RATIO_TARGET = 10.0, 1.1

#: truth parameter names (ventctl's) per reference-lung field, for the effects ventctl can model
_EFFECT_PARAMS = {"rohrer_resistance": ("K2",), "nonlinear_elastance": ("E2",), "viscoelastic": ("R2", "C2"),
                  "inertance": ("I",), "circuit_compliance": ("Ct",), "leak": ("G",), "orifice_leak": ("Go",),
                  "sensor_delay": ("delay",)}
#: the reference simulator's name of a ventctl parameter, where they differ
_REFERENCE_NAMES = {"Go": "G_orifice"}


@dataclass(frozen=True)
class Case:
    """One named recording of the suite and its truth.

    Attributes
    ----------
    name : str
        Unique, descriptive (``"circuit_compliance Ct3 R50C10 dt10"``).
    config : Config
        What the reference simulator is given.
    kind : {"null", "effect", "pair"}
        No effect, one effect, two effects.
    """

    name: str
    config: Config
    kind: str

    @property
    def lung(self) -> Lung:
        return self.config.lung

    @property
    def effects(self) -> tuple[str, ...]:
        """True effects in ventctl's vocabulary (the reference's orifice leak, ``G_orifice sqrt(P)``, is
        ventctl's ``orifice_leak``, ``Go sqrt(P)``)."""
        return tuple(self.lung.effects())

    @property
    def modelled(self) -> bool:
        """True when ventctl's catalogue holds the exact true model (every effect of the reference)."""
        return all(e in _EFFECT_PARAMS for e in self.effects)

    @property
    def chain(self) -> str:
        """The true model as a ventctl chain."""
        return "+".join(("single_compartment",) + self.effects)

    def first_right(self, found: str) -> bool:
        """A first recommendation ``found`` is right: ``"none"`` on a null, else one of the true effects
        (or an effect input-output equivalent to it)."""
        from ventctl.identify.diagnose import same_answer

        return found == "none" if self.kind == "null" else any(same_answer(found, e) for e in self.effects)

    def chain_right(self, found) -> bool:
        """A chain ``found`` (the adopted effects) ends on exactly the true effects."""
        from ventctl.identify.diagnose import same_answer

        return found is not None and len(found) == len(self.effects) and all(
            any(same_answer(f, e) for f in found) for e in self.effects)

    @property
    def dt(self) -> float:
        return self.config.protocol.dt

    @property
    def breath_type(self) -> str:
        return self.config.protocol.breath_type

    def true_params(self) -> dict:
        """True parameters in ventctl's names and user units (R is K1 with a Rohrer resistance, the
        orifice coefficient G_orifice is Go)."""
        L = self.lung
        out = {("K1" if "rohrer_resistance" in self.effects else "R"): L.R, "C": L.C}
        for e in self.effects:
            if e == "leak" and not L.G:
                continue
            for n in _EFFECT_PARAMS[e]:
                out[n] = getattr(L, _REFERENCE_NAMES.get(n, n))
        return out


# ============================================================================ the suite
def _cfg(R=20.0, C=20.0, dt=0.01, breath_type="pressure", seed=0, lung=None, sensors=None, protocol=None) -> Config:
    return Config(lung=Lung(R=R, C=C, **(lung or {})), sensors=Sensors(**(sensors or {})),
                  protocol=Protocol(breath_type=breath_type, dt=dt, duration=CASE_DURATION_S, **(protocol or {})),
                  seed=seed)


def _ms(dt: float) -> str:
    return f"dt{1000 * dt:g}"


def suite_cases() -> list[Case]:
    """The named cases (at least 40): nulls, every effect alone at three strengths and at dt 5, 10 and
    33 ms, an orifice leak, ten two-effect pairs, both breath types. Deterministic seeds."""
    cases: list[Case] = []
    seed = iter(range(1000, 2000))

    def add(name, kind, **kw):
        cases.append(Case(name, _cfg(seed=next(seed), **kw), kind))

    # --- nulls
    for R, C in ((5, 10), (20, 20), (50, 50), (50, 10), (5, 50)):
        add(f"null R{R}C{C} dt10", "null", R=R, C=C)
    for dt in (0.005, 0.02, 0.033):
        add(f"null R20C20 {_ms(dt)}", "null", dt=dt)
    add("null R5C10 dt33", "null", R=5, C=10, dt=0.033)
    add("null R20C20 volume-control", "null", breath_type="volume")
    add("null R20C20 drift", "null", sensors={"pressure_drift": 0.03})
    add("null R20C20 heavy noise", "null", sensors={"pressure_noise": 0.3, "flow_noise": 0.01})
    add("null R20C20 coloured noise", "null", sensors={"noise_correlation_time": 0.05})
    add("null R20C20 filtered sensors", "null", sensors={"pressure_filter_tau": 0.005, "flow_filter_tau": 0.005})
    # --- every effect alone, three strengths (dt 10 ms)
    strengths = {
        "rohrer_resistance": [dict(lung={"K2": k}) for k in (5.0, 15.0, 40.0)],
        "nonlinear_elastance": [dict(lung={"E2": e}) for e in (20.0, 60.0, 150.0)],
        "viscoelastic": [dict(lung={"R2": 30.0, "C2": c}) for c in (5.0, 15.0, 30.0)],
        "inertance": [dict(R=10, lung={"I": i}) for i in (0.01, 0.03, 0.1)],
        "circuit_compliance": [dict(lung={"Ct": 1.0}), dict(R=50, C=10, lung={"Ct": 3.0}),
                               dict(R=5, C=50, lung={"Ct": 8.0})],
        "leak": [dict(lung={"G": g}) for g in (0.005, 0.01, 0.02)],
        "sensor_delay": [dict(lung={"delay": d}) for d in (0.005, 0.02, 0.05)],
    }
    for effect, variants in strengths.items():
        for kw in variants:
            add(f"{effect} {_label(kw)} dt10", "effect", **kw)
    # --- every effect at dt 5 and 33 ms (middle strength; the delay at 5 ms, as issue 12 names it)
    for dt in (0.005, 0.033):
        for effect, variants in strengths.items():
            kw = variants[0] if effect == "sensor_delay" else variants[1]
            add(f"{effect} {_label(kw)} {_ms(dt)}", "effect", dt=dt, **kw)
    add("orifice_leak G_orifice=0.03 R20C20 dt10", "effect", lung={"G_orifice": 0.03})
    # --- volume-control breaths with effects
    add("circuit_compliance Ct=3 R20C20 volume-control", "effect", breath_type="volume", lung={"Ct": 3.0})
    add("viscoelastic R2=30 C2=15 R20C20 volume-control pause", "effect", breath_type="volume",
        lung={"R2": 30.0, "C2": 15.0}, protocol={"pause": 0.3})
    add("inertance I=0.03 R10C20 volume-control", "effect", breath_type="volume", R=10, lung={"I": 0.03})
    # --- ten two-effect pairs
    pairs = [
        ("rohrer_resistance+circuit_compliance", dict(lung={"K2": 15.0, "Ct": 1.5})),
        ("rohrer_resistance+leak", dict(lung={"K2": 15.0, "G": 0.01})),
        ("viscoelastic+leak", dict(lung={"R2": 30.0, "C2": 15.0, "G": 0.01})),
        ("inertance+circuit_compliance", dict(R=10, lung={"I": 0.03, "Ct": 2.0})),
        ("rohrer_resistance+nonlinear_elastance", dict(lung={"K2": 15.0, "E2": 60.0})),
        ("viscoelastic+circuit_compliance", dict(lung={"R2": 30.0, "C2": 15.0, "Ct": 2.0})),
        ("leak+sensor_delay", dict(lung={"G": 0.01, "delay": 0.02})),
        ("rohrer_resistance+inertance", dict(R=10, lung={"K2": 15.0, "I": 0.03})),
        ("nonlinear_elastance+leak", dict(lung={"E2": 60.0, "G": 0.01})),
        ("circuit_compliance+sensor_delay", dict(lung={"Ct": 2.0, "delay": 0.02}, dt=0.005)),
    ]
    for name, kw in pairs:
        add(f"{name} {_label(kw)}", "pair", **kw)
    # --- added later (at the end, so that the seeds of the cases above stay as they were)
    add("null R5C10 dt5", "null", R=5, C=10, dt=0.005)
    names = [c.name for c in cases]
    assert len(set(names)) == len(names), "suite case names must be unique"
    return cases


def target_cases() -> dict[str, list[str]]:
    """Names of the cases each target of issue 12 is judged on.

    ``recovery`` / ``true_floor``: every effect ventctl models, at dt 5, 10 and 33 ms (the middle strength;
    the 5 ms delay); ``null_floor``: the null recordings at R5/C10 and R20/C20 at those sample periods.
    """
    effect = ("rohrer_resistance K2=15 R20C20", "nonlinear_elastance E2=60 R20C20", "viscoelastic R2=30 C2=15 R20C20",
              "inertance I=0.03 R10C20", "circuit_compliance Ct=3 R50C10", "leak G=0.01 R20C20",
              "sensor_delay delay=0.005 R20C20")
    dts = ("dt5", "dt10", "dt33")
    eff = [f"{e} {d}" for e in effect for d in dts]
    nulls = [f"null {rc} {d}" for rc in ("R5C10", "R20C20") for d in dts]
    return {"recovery": eff, "true_floor": eff, "null_floor": nulls}


def _label(kw: dict) -> str:
    lung = kw.get("lung", {})
    parts = [f"{k}={v:g}" for k, v in lung.items()]
    return " ".join(parts + [f"R{kw.get('R', 20):g}C{kw.get('C', 20):g}"])


def _cache_dir() -> Path:
    env = os.environ.get(CACHE_ENV)
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "ventctl" / "reference"


def _key(cfg: Config, integrator: str) -> str:
    src = inspect.getsource(ref)
    return hashlib.sha256((src + integrator + repr(cfg)).encode()).hexdigest()[:24]


def _load(path: Path | None):
    if path is None or not path.exists():
        return None
    try:
        return pickle.loads(path.read_bytes())
    except Exception:  # a stale or truncated cache file is simply simulated again
        return None


def _store(path: Path | None, rec) -> None:
    if path is None:
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(f".{os.getpid()}.tmp")
    tmp.write_bytes(pickle.dumps(rec))
    os.replace(tmp, path)


def simulate_cases(cases: list[Case], cache: bool | str | os.PathLike = True) -> dict[str, "ref.Recording"]:
    """Simulate ``cases`` (those not cached, with :func:`ventctl.testing.reference.simulate_many`).

    ``cache``: True (default directory: ``$VENTCTL_REFERENCE_CACHE`` or the user cache directory), a
    directory, or False. Each recording is cached under a key of its configuration and the simulator's
    source, so any change to either simulates it again.
    """
    cache_dir = None if cache is False else (_cache_dir() if cache is True else Path(cache))
    paths = {c.name: None if cache_dir is None else cache_dir / f"{_key(c.config, 'rk4')}.pkl" for c in cases}
    out: dict[str, ref.Recording] = {}
    missing = []
    for c in cases:
        rec = _load(paths[c.name])
        if rec is None:
            missing.append(c)
        else:
            out[c.name] = rec
    for c, rec in zip(missing, ref.simulate_many([c.config for c in missing])):
        _store(paths[c.name], rec)
        out[c.name] = rec
    return {c.name: out[c.name] for c in cases}


def reference_suite(cache: bool | str | os.PathLike = True) -> list[tuple[Case, "ref.Recording"]]:
    """Every case of :func:`suite_cases` with its simulated recording, in order."""
    cases = suite_cases()
    recs = simulate_cases(cases, cache=cache)
    return [(c, recs[c.name]) for c in cases]


# ============================================================================ the harness
@dataclass(frozen=True)
class Measurement:
    """ventctl's identification and diagnosis on one case.

    Attributes
    ----------
    case : str
    kind : str
    dt : float
        s.
    breath_type : str
    truth : str
        True chain.
    recovery : dict
        Parameter -> signed error of the true model's fit, % of the true value.
    true_mae, true_floor : float
        MAE (cmH2O) of the true model's fit and the noise floor of its residual
        (:func:`ventctl.identify.residuals.noise_floor`), cmH2O.
    sc_mae, sc_floor : float
        The same for the single compartment.
    known_floor : float
        MAE of the pressure noise actually added, cmH2O (the floor a perfect model reaches, flow noise
        apart).
    recommended : str
        Diagnosis's first recommendation ("" when not run).
    diagnosis_right : bool or None
        The recommendation names a true effect (``"none"`` on a null).
    fit_s, diagnose_s : float
        Wall time of the fits and of the diagnosis, s.
    error : str
        Why the true model's fit failed, if it did.
    extra : dict
        The diagnosis's details (see :func:`measure`).
    """

    case: str
    kind: str
    dt: float
    breath_type: str
    truth: str
    modelled: bool
    recovery: dict
    true_mae: float
    true_floor: float
    sc_mae: float
    sc_floor: float
    known_floor: float
    recommended: str = ""
    diagnosis_right: bool | None = None
    fit_s: float = 0.0
    diagnose_s: float = 0.0
    error: str = ""
    extra: dict = field(default_factory=dict)

    @property
    def true_ratio(self) -> float:
        """True model's MAE / noise floor."""
        return self.true_mae / self.true_floor if self.true_floor > 0 else float("nan")

    @property
    def sc_ratio(self) -> float:
        """Single compartment's MAE / noise floor (the floor of the true model's residual)."""
        return self.sc_mae / self.true_floor if self.true_floor > 0 else float("nan")

    @property
    def max_recovery(self) -> float:
        """Largest absolute parameter error, %."""
        return max((abs(v) for v in self.recovery.values()), default=float("nan"))

    def row(self) -> dict:
        return {"case": self.case, "kind": self.kind, "dt": self.dt, "breath_type": self.breath_type,
                "truth": self.truth, "recovery_pct": self.recovery, "max_recovery_pct": self.max_recovery,
                "true_mae": self.true_mae, "noise_floor": self.true_floor, "true_ratio": self.true_ratio,
                "sc_mae": self.sc_mae, "sc_ratio": self.sc_ratio, "known_floor": self.known_floor,
                "recommended": self.recommended, "diagnosis_right": self.diagnosis_right, "error": self.error}


def _gauss_mae(x: np.ndarray) -> float:
    return float(np.sqrt(2.0 / np.pi) * np.std(x))


def fit_true_model(case: Case, replay) -> dict:
    """Fit the case's true chain to ``replay`` (any replay of that lung: the reference recording or a
    ``synth.py`` twin): ``recovery`` (parameter -> signed error, %), ``mae`` and ``floor`` (the noise
    floor of its residual), cmH2O, and ``error`` (why the fit failed, else "")."""
    from ventctl.identify.fit import fit
    from ventctl.identify.residuals import noise_floor
    from ventctl.physics.lung import LungModel

    try:
        res = fit(LungModel.from_chain(case.chain), replay)
    except VentctlError as e:
        return {"recovery": {}, "mae": float("nan"), "floor": float("nan"), "error": str(e)}
    return {"recovery": _recovery(case, res.params), "mae": res.mae,
            "floor": noise_floor(res.residual, replay.breath_index()), "error": ""}


def measure(case: Case, recording, *, run_diagnosis: bool = True, run_chain: bool = False) -> Measurement:
    """Fit the true model and the single compartment to ``recording`` and diagnose it (see :class:`Measurement`).

    ``run_chain``: build the whole chain (:func:`ventctl.identify.diagnose.diagnose_chain`); ``extra`` then
    holds ``chain`` (the adopted effects) and ``chain_right`` (exactly the true effects). ``extra`` always
    holds ``ambiguous_with``, ``artefacts`` and, for effect cases, ``ambiguous_right`` (a wrong first
    recommendation with the truth among the near-equivalent candidates)."""
    from ventctl.identify.diagnose import chain_effects, diagnose, diagnose_chain, same_answer
    from ventctl.identify.fit import fit
    from ventctl.identify.residuals import noise_floor
    from ventctl.physics.lung import LungModel

    replay = recording.replay
    t0 = time.perf_counter()
    sc = fit(LungModel.from_chain("single_compartment"), replay)
    true = fit_true_model(case, replay)
    fit_s = time.perf_counter() - t0
    recommended, right, diag_s, extra = "", None, 0.0, {}
    if run_diagnosis:
        t1 = time.perf_counter()
        try:
            if run_chain:
                chain = diagnose_chain("single_compartment", replay)
                d = chain[0]
                found = chain_effects(chain)
                extra["chain"] = found
                extra["chain_right"] = case.chain_right(found)
            else:
                d = diagnose("single_compartment", replay)
            recommended = d.recommended
            extra["ambiguous_with"] = d.ambiguous_with
            extra["artefacts"] = [a.kind for a in d.artefacts]
        except VentctlError as e:
            recommended = f"error: {e}"
        diag_s = time.perf_counter() - t1
        right = case.first_right(recommended)
        if case.kind != "null":
            extra["ambiguous_right"] = (not right and any(same_answer(a, e) for a in extra.get("ambiguous_with", [])
                                                           for e in case.effects))
    return Measurement(case=case.name, kind=case.kind, dt=case.dt, breath_type=case.breath_type, truth=case.chain,
                       modelled=case.modelled, recovery=true["recovery"], true_mae=true["mae"],
                       true_floor=true["floor"], sc_mae=sc.mae, sc_floor=noise_floor(sc.residual, replay.breath_index()),
                       known_floor=_gauss_mae(recording.truth["pressure_noise"]), recommended=recommended,
                       diagnosis_right=right, fit_s=fit_s, diagnose_s=diag_s, error=true["error"], extra=extra)


def _recovery(case: Case, fitted: dict) -> dict:
    return {n: 100.0 * (fitted[n] - v) / v for n, v in case.true_params().items() if n in fitted and v}


def measure_suite(cases=None, *, run_diagnosis: bool = True, run_chain: bool = False, cache=True,
                  progress=None) -> list[Measurement]:
    """:func:`measure` on every case (default: the whole suite)."""
    cases = suite_cases() if cases is None else list(cases)
    recs = simulate_cases(cases, cache=cache)
    out = []
    for c in cases:
        out.append(measure(c, recs[c.name], run_diagnosis=run_diagnosis, run_chain=run_chain))
        if progress is not None:
            progress(out[-1])
    return out


def markdown_table(rows: list[Measurement]) -> str:
    """The measured table: per case, recovery (%), MAE / floor, diagnosis."""
    lines = ["| case | dt ms | breaths | truth | recovery % (each parameter) | true MAE / floor | true MAE / "
             "added noise | single comp. MAE / floor | diagnosis |",
             "|---|---|---|---|---|---|---|---|---|"]
    for m in rows:
        rec = ", ".join(f"{k} {v:+.1f}" for k, v in m.recovery.items()) or (m.error[:60] if m.error else "–")
        diag = m.recommended + ("" if m.diagnosis_right is None else (" ✓" if m.diagnosis_right else " ✗"))
        lines.append(f"| {m.case} | {1000 * m.dt:g} | {m.breath_type[:3]} | {m.truth.replace('single_compartment', 'sc')} "
                     f"| {rec} | {m.true_ratio:.2f} | {m.true_mae / m.known_floor:.2f} | {m.sc_ratio:.2f} | {diag} |")
    return "\n".join(lines) + "\n"
