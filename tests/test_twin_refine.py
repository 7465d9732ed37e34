"""The twin's closed-loop refinement of a flow-driven lung (:func:`ventctl.twin.refine.refine_lung`) and
the twin's adoption of a viscoelastic fit as the circuit's gas volume (:func:`ventctl.twin.model._adopt`).

SYNTHETIC data throughout: the "recordings" are closed-loop free runs of a known lung behind known
valves (the recorded controller at PIP 25 / PEEP 5 cmH2O in the loop, seeing a sensor noise), with
white noise on the recorded net flow. Units: pressure cmH2O, flow L/s, R cmH2O/(L/s), K2
cmH2O/(L/s)^2, C mL/cmH2O, time s.
"""

from dataclasses import replace
from types import SimpleNamespace

import numpy as np
import pytest

from ventctl.physics.actuators import ExhalePinchValve, InhalePinchValve, VentilatorActuators
from ventctl.physics.lung import LungModel
from ventctl.replay import Replay, ReplayMeta
from ventctl.twin.model import LungEntry, Twin, head, load_twin, write_twin

DT = 0.01
PIP, PEEP = 25.0, 5.0
#: the valves the synthetic recordings were made with (and the refinement is given): a pinch valve
#: on a 50 cmH2O supply and an exhale valve, both with a first-order lag and a 2-sample delay
ACT = VentilatorActuators(
    InhalePinchValve(knots=(0.05, 0.5, 1.0), opening=(0.01, 0.08, 0.2), supply_cmh2o=50.0, tau_s=0.015,
                     delay_steps=2),
    ExhalePinchValve(knots=(0.05, 0.3, 0.6), opening=(0.05, 0.1, 0.17), exponent=0.5, tau_s=0.01, delay_steps=2),
    dt=DT)
#: sensor noise of the synthetic recordings: pressure (the controller sees it too), cmH2O; net flow, L/s
SIGMA_P, SIGMA_Q = 0.1, 0.01
#: breaths the lung is "identified" and refined on (the recording has one more complete breath)
BREATHS = 2
#: the flow-driven start the refinement is given: resistances x1.4, compliance x0.7, and a rest
#: pressure P0 away from the truth's (held: it does not shape a loop that starts at rest at PEEP)
R_FACTOR, C_FACTOR, P0_START = 1.4, 0.7, 3.0
#: recovery tolerance on R, C (relative). The noise is 0.1 cmH2O on a 20 cmH2O swing and 0.01 L/s on
#: a ~1 L/s peak flow over ~500 samples: the estimates scatter by ~1 % over noise seeds; the start is 30-40 % off
REL_TOL = 0.05
#: the refined free-run MAEs are those at the true lung (the noise floor) within this factor: the
#: criterion weights the rise (refine.RISE_WEIGHT), so its optimum is not the unweighted MAEs' (measured
#: up to 1.07 on the net flow)
FLOOR_FACTOR = 1.1

SINGLE = LungModel("single_compartment", (), {"R": 20.0, "C": 20.0, "P0": PEEP})
#: an orifice: effective resistance K1 + K2 * 0.5 L/s = 20 cmH2O/(L/s) at 0.5 L/s
ROHRER = LungModel("single_compartment", ("rohrer_resistance",), {"K1": 8.0, "K2": 24.0, "C": 20.0, "P0": PEEP})


def _entry(lung: LungModel) -> LungEntry:
    return LungEntry(file="synthetic.dat", model=lung, labels={"R": None, "C": 20.0}, mae=0.0,
                     breaths_fitted=BREATHS, diagnosis="synthetic", pip=PIP, peep=PEEP)


def _shell(n_breaths: int = BREATHS + 1, period_s: float = 2.5, ti_s: float = 1.0, lead_s: float = 0.5) -> Replay:
    """SYNTHETIC set point: 0.5 s of PEEP, then square PIP/PEEP breaths; u_out the phase (1 expiration)."""
    t = np.arange(int((lead_s + n_breaths * period_s) / DT)) * DT
    insp = (t >= lead_s) & ((t - lead_s) % period_s < ti_s)
    return Replay(time=t, pressure=np.full(len(t), PEEP), target=np.where(insp, PIP, PEEP),
                  u_out=(~insp).astype(float), meta=ReplayMeta(dt=DT, PIP=PIP, PEEP=PEEP, source="synthetic"),
                  path="synthetic.dat")


def _recording(lung: LungModel, seed: int = 1) -> Replay:
    """SYNTHETIC recording of ``lung`` in the twin's loop: the sensor reading (noise the controller
    sees) as the pressure and the loop's net flow plus white noise as the flow."""
    from ventctl.twin.predict import free_run

    shell = _shell()
    res = free_run(None, shell, actuators=ACT, lung=lung, controller=_entry(lung).controller(dt=DT),
                   noise_std=SIGMA_P, seed=seed)
    assert res.stable[0]
    q = res.flow[0] + np.random.default_rng(seed + 100).normal(0.0, SIGMA_Q, len(shell))
    return shell.with_(pressure=res.measured[0], flow=q)


def _start(lung: LungModel) -> LungModel:
    """The perturbed flow-driven start of the refinement."""
    f = {"R": R_FACTOR, "K1": R_FACTOR, "K2": R_FACTOR, "C": C_FACTOR}
    return lung.with_params(**{k: v * f.get(k, 1.0) for k, v in lung.params.items() if k != "P0"}, P0=P0_START)


def _floor(lung: LungModel, rec: Replay) -> tuple[float, float]:
    """The refinement's criterion (free-run pressure MAE cmH2O, net flow MAE L/s on the refined
    breaths) at the TRUE lung: what noise alone leaves."""
    from ventctl.twin.predict import free_run

    part = head(rec, BREATHS)
    res = free_run(None, part, actuators=ACT, lung=lung, controller=_entry(lung).controller(dt=DT), noise_std=0.0)
    return (float(np.mean(np.abs(res.pressure[0] - part.pressure))),
            float(np.mean(np.abs(res.flow[0] - part.flow))))


@pytest.fixture(scope="module", params=[SINGLE, ROHRER], ids=["single_compartment", "rohrer_resistance"])
def refined(request):
    """(truth, recording, start entry, refined entry, Refinement)."""
    from ventctl.twin.refine import refine_lung

    truth = request.param
    rec = _recording(truth)
    start = _entry(_start(truth))
    out, ev = refine_lung(start, rec, ACT)
    return truth, rec, start, out, ev


def _effective_r(p: dict) -> float:
    """Resistance at 0.5 L/s, cmH2O/(L/s) (R, or K1 + K2 * 0.5 L/s for an orifice)."""
    from ventctl.physics.effects.rohrer_resistance import NOMINAL_FLOW

    return p["R"] if "R" in p else p["K1"] + p["K2"] * NOMINAL_FLOW


def test_refinement_recovers_the_true_lung(refined):
    truth, _, start, out, ev = refined
    p, p0 = out.model.params, truth.params
    assert out.model.name == truth.name == start.model.name          # the structure is kept
    assert abs(_effective_r(start.model.params) / _effective_r(p0) - 1) > 0.3   # the start is far off
    assert _effective_r(p) == pytest.approx(_effective_r(p0), rel=REL_TOL), p
    assert p["C"] == pytest.approx(p0["C"], rel=REL_TOL), p
    if "K2" in p0:   # the orifice's flow dependence itself, not only its resistance at one flow
        assert p["K2"] == pytest.approx(p0["K2"], rel=2 * REL_TOL), p
        assert p["K1"] == pytest.approx(p0["K1"], rel=2 * REL_TOL), p
    assert ev.free == tuple(n for n in truth.params if n != "P0") and ev.nfev >= 1


def test_refined_criterion_reaches_the_noise_floor(refined):
    """Pressure and net-flow free-run MAE on the refined breaths: far above the noise floor at the start,
    at it (the criterion at the true lung) after."""
    truth, rec, _, out, ev = refined
    floor_p, floor_q = _floor(truth, rec)
    # the floor is the sensor noise: MAE of white noise is sigma sqrt(2/pi), the loop's reaction adds a little
    assert 0.7 * SIGMA_P < floor_p < 1.3 * SIGMA_P and 0.7 * SIGMA_Q < floor_q < 1.1 * SIGMA_Q
    assert ev.pressure_mae_before > 5 * floor_p and ev.flow_mae_before > 5 * floor_q
    assert ev.pressure_mae_after <= FLOOR_FACTOR * floor_p
    assert ev.flow_mae_after <= FLOOR_FACTOR * floor_q
    # the evidence is the entry's, in the twin file's form
    assert out.refinement == ev.to_dict()
    assert out.refinement["pressure_mae_cmh2o"] == [ev.pressure_mae_before, ev.pressure_mae_after]


def test_refinement_holds_p0_and_keeps_the_rest_of_the_entry(refined):
    """P0 stays the start's (3 cmH2O, not the truth's 5) and is not among the refined parameters; the
    entry's other fields (the flow-driven fit's MAE, diagnosis, breaths, settings) are unchanged."""
    _, _, start, out, ev = refined
    assert "P0" not in ev.free
    assert out.model.params["P0"] == start.model.params["P0"] == P0_START
    assert replace(out, model=start.model, refinement={}) == start


def test_rise_weights_cover_each_breath_rise():
    """The pressure residual is weighted over each breath from its onset for twice its recorded time to
    90 % of the span, and nowhere else: on a SYNTHETIC first-order rise (tau 0.1 s: t90 = tau ln 10 =
    0.23 s after the onset), the weighted samples are the 2 x t90 after each onset."""
    from ventctl.metrics import replay_metrics
    from ventctl.twin.refine import RISE_WEIGHT, RISE_WINDOW_T90, rise_weights

    shell = _shell(n_breaths=3)
    on = np.flatnonzero(np.diff(shell.target) > 0) + 1
    t = np.arange(len(shell)) * DT
    p = np.full(len(shell), PEEP)
    for a in on:                  # each breath rises exponentially to PIP and falls back at its end
        k = np.arange(a, len(shell))
        insp = shell.target[k] > PEEP
        stop = k[np.argmin(insp)] if not insp.all() else len(shell)
        p[a:stop] = PIP - (PIP - PEEP) * np.exp(-(t[a:stop] - t[a]) / 0.1)
    rec = shell.with_(pressure=p)
    w = rise_weights(rec)
    t90 = np.asarray(replay_metrics(rec).t90)
    assert t90 == pytest.approx(0.1 * np.log(10), abs=DT)
    expect = np.ones(len(rec))
    for a, t9 in zip(on, t90):
        expect[a:a + int(round(RISE_WINDOW_T90 * t9 / DT))] = RISE_WEIGHT
    np.testing.assert_array_equal(w, expect)
    assert np.count_nonzero(w == RISE_WEIGHT) == pytest.approx(len(on) * 2 * 0.23 / DT, abs=len(on))


def test_a_diverged_start_is_returned_unchanged(monkeypatch):
    """When the loop with the flow-driven lung diverges there is nothing to refine from: ``(entry,
    None)``, the entry itself, after one free run (the divergence is made by marking the run
    unstable: the valves' bounded supply keeps a physical lung's pressure finite)."""
    import ventctl.twin.predict as predict
    from ventctl.twin.refine import refine_lung

    real, calls = predict.free_run, []

    def diverging(*a, **kw):
        calls.append(kw["lung"])
        res = real(*a, **kw)
        return replace(res, stable=np.zeros_like(res.stable))

    monkeypatch.setattr(predict, "free_run", diverging)
    start = _entry(_start(SINGLE))
    shell = _shell()
    out, ev = refine_lung(start, shell.with_(flow=np.zeros(len(shell))), ACT)
    assert out is start and ev is None
    assert len(calls) == 1      # the start's run (its parameters through the log scale)
    assert calls[0].params == pytest.approx(start.model.params, rel=1e-12)


def test_the_twin_file_keeps_the_refinement(refined, tmp_path):
    _, _, start, out, ev = refined
    path = write_twin(Twin(lungs=[out, replace(start, file="plain.dat")], actuators=ACT), tmp_path / "twin.yaml")
    back = load_twin(path)
    a, b = back.lungs
    assert a.refinement == out.refinement == ev.to_dict()
    assert a.refinement["pressure_mae_cmh2o"][1] < a.refinement["pressure_mae_cmh2o"][0]
    assert a.model.name == out.model.name
    for k, v in out.model.params.items():
        assert a.model.params[k] == pytest.approx(v, rel=1e-12)
    assert b.refinement == {} and b.model.params == start.model.params


# --------------------------------------------------------------------------- circuit gas volume
def _cand(effect, params, reasons=(), earns=False, mae=0.1):
    """A diagnose candidate around a fake fit (params in user units, no warnings)."""
    from ventctl.identify.diagnose import Candidate

    base = {"R": 10.0, "C": 20.0, "P0": 5.0}
    effs = () if effect == "none" else (effect,)
    p = {**base, **params}
    if effect == "rohrer_resistance":
        p.pop("R")
    fit = SimpleNamespace(params=p, warnings=[], model=LungModel("single_compartment", effs, p), mae=mae)
    return Candidate(effect, fit, mae, 0.2, -50.0, 0.5, not reasons, earns, list(reasons))


def _diagnosis(*cands, recommended="none"):
    by = {c.effect: c for c in cands}
    return SimpleNamespace(recommended=recommended, ambiguous_with=[], candidates=list(cands),
                           candidate=lambda n: by[n])


TUBING_REASON = "static compliance C = 2 mL/cmH2O is 9 % of the lung's 22 mL/cmH2O (below 20 %): tubing"


def test_circuit_volume_rule():
    """A viscoelastic fit whose one objection is its tubing-sized static compliance C (share of C + C2
    below TUBING_SHARE) is the circuit's gas volume; another objection, a larger share, or another
    effect is not."""
    from ventctl.physics.effects.viscoelastic import TUBING_SHARE
    from ventctl.twin.model import _circuit_volume

    def visco(share, reasons):
        c_total = 22.0
        return _cand("viscoelastic", {"R": 3.0, "C": share * c_total, "R2": 15.0, "C2": (1 - share) * c_total},
                     reasons)

    assert _circuit_volume(visco(0.5 * TUBING_SHARE, [TUBING_REASON]))
    assert _circuit_volume(visco(0.99 * TUBING_SHARE, [TUBING_REASON]))
    assert not _circuit_volume(visco(0.5 * TUBING_SHARE, [TUBING_REASON, "ΔBIC +3.0 does not pay for the parameters"]))
    assert not _circuit_volume(visco(1.01 * TUBING_SHARE, ["R2 sits on its bound (500 cmH2O/(L/s))"]))
    assert not _circuit_volume(visco(0.5, [TUBING_REASON]))
    assert not _circuit_volume(replace(visco(0.5 * TUBING_SHARE, [TUBING_REASON]), effect="circuit_compliance"))
    failed = visco(0.1, ["fit failed: singular"])
    assert not _circuit_volume(replace(failed, fit=None))


def test_the_circuit_volume_is_adopted_after_the_earners_only():
    from ventctl.physics.effects.viscoelastic import TUBING_SHARE
    from ventctl.twin.model import _adopt

    baseline = SimpleNamespace(params={"R": 10.0, "C": 20.0, "P0": 5.0}, warnings=[], mae=0.5,
                               model=LungModel("single_compartment", (), {"R": 10.0, "C": 20.0, "P0": 5.0}))
    share = 0.5 * TUBING_SHARE
    tubing = _cand("viscoelastic", {"R": 3.0, "C": 22 * share, "R2": 15.0, "C2": 22 * (1 - share)}, [TUBING_REASON])
    notes = []
    assert _adopt(_diagnosis(tubing), baseline, notes, PEEP, 0.0, None) is tubing.fit
    assert notes and notes[-1].startswith("Adopted as the circuit's gas volume: viscoelastic")
    # a second objection: the baseline stays
    twice = replace(tubing, reasons=[TUBING_REASON, "lowers the MAE of only 40 % of the breaths"])
    assert _adopt(_diagnosis(twice), baseline, [], PEEP, 0.0, None) is baseline
    # a tissue-sized static compliance with one (other) objection: the baseline stays
    tissue = _cand("viscoelastic", {"R": 3.0, "C": 11.0, "R2": 15.0, "C2": 11.0}, ["R2 sits on its bound"])
    assert _adopt(_diagnosis(tissue), baseline, [], PEEP, 0.0, None) is baseline
    # an earning candidate goes first, recommended or not
    earner = _cand("rohrer_resistance", {"K1": 4.0, "K2": 12.0}, earns=True)
    assert _adopt(_diagnosis(tubing, earner), baseline, [], PEEP, 0.0, None) is earner.fit
    assert _adopt(_diagnosis(earner, tubing, recommended="rohrer_resistance"), baseline, [], PEEP, 0.0,
                  None) is earner.fit
