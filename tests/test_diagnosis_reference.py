"""``diagnose`` on recordings it was not tuned to: a subset of the independent reference suite (one case
per category: a near-equivalent pair, a null with a drifting pressure sensor, a spiky inertance, a
sub-sample delay, a two-effect recording whose chain must end on both effects) and the real
RespiraWorks recordings. The whole suite's figures are in the bench (``bench/bench_reference.py``).

The candidates are restricted to the true effect and its closest competitors (the ones the full
diagnosis confuses it with) to keep the CPU cost small; the decision rules are the same.
"""

import json

import pytest

from ventctl.cli import main
from ventctl.identify.diagnose import chain_effects, diagnose, diagnose_chain, same_answer
from ventctl.io import read_replays, write_replay
from ventctl.testing.suite import simulate_cases, suite_cases


def _replay(name):
    case = next(c for c in suite_cases() if c.name == name)
    return case, simulate_cases([case])[name].replay


def test_tubing_is_recommended_over_its_viscoelastic_look_alike(tmp_path, capsys):
    """Circuit compliance (Ct 3 mL/cmH2O, R50/C10): viscoelastic fits better with one more parameter
    (its static C takes the tubing, R2 the airway, C2 the lung, the first R -> 0); the answer is the
    parsimonious circuit compliance with viscoelastic in ``ambiguous_with`` and how to separate them."""
    case, rep = _replay("circuit_compliance Ct=3 R50C10 dt10")
    path = tmp_path / "ct3.csv"
    write_replay(rep, path)
    with pytest.raises(SystemExit) as e:
        main(["diagnose", str(path), "--json"])
    out, err = capsys.readouterr()
    assert e.value.code == 0, err
    d = json.loads(out)
    assert set(d) >= {"baseline", "noise_floor", "candidates", "recommended", "ambiguous_with", "artefacts"}
    assert set(d["baseline"]) >= {"model", "mae"}
    for c in d["candidates"]:
        assert set(c) >= {"effect", "mae", "improvement", "params", "plausible", "evidence"}
    assert d["recommended"] == "circuit_compliance"
    assert "viscoelastic" in d["ambiguous_with"]
    amb = {a["effect"]: a for a in d["ambiguities"]}["viscoelastic"]
    assert "occlude" in amb["experiment"] and "Ct = C" in amb["mapping"]
    rec = next(c for c in d["candidates"] if c["effect"] == "circuit_compliance")
    assert rec["params"]["Ct"] == pytest.approx(3.0, rel=0.25)


def test_null_with_a_drifting_pressure_sensor_is_none():
    case, rep = _replay("null R20C20 drift")
    d = diagnose("single_compartment", rep, effects=("leak", "nonlinear_elastance"))
    assert d.recommended == "none"
    assert "no effect earns" in d.why and d.to_dict()["why"] == d.why
    # nothing is plausible-and-earning; every candidate names why
    assert all(c.reason and not c.earns for c in d.candidates)


def test_spiky_inertance_earns_on_strong_evidence():
    """I = 0.01 cmH2O s²/L at R10: the MAE drops by ~7 % only (the effect lives at the flow edges), the
    baseline is within 1.15x of the floor; the ΔBIC on the effective samples and the residual signature
    carry it."""
    case, rep = _replay("inertance I=0.01 R10C20 dt10")
    d = diagnose("single_compartment", rep, effects=("inertance", "leak", "sensor_delay"))
    assert d.recommended == "inertance"
    c = d.best
    assert c.improvement < 0.1 and c.delta_bic < -50 and c.signature > 0.4
    assert "earns" in c.reason


def test_sub_sample_delay_is_kept_when_determined():
    """A 5 ms delay at 10 ms samples: half a sample, well determined."""
    case, rep = _replay("sensor_delay delay=0.005 R20C20 dt10")
    d = diagnose("single_compartment", rep, effects=("sensor_delay", "viscoelastic", "inertance"))
    assert d.recommended == "sensor_delay"
    assert 0.1 * rep.dt < d.best.params["delay"] < rep.dt


def test_two_effect_chain_ends_on_both_true_effects():
    case, rep = _replay("rohrer_resistance+circuit_compliance K2=15 Ct=1.5 R20C20")
    effects = ("rohrer_resistance", "circuit_compliance", "viscoelastic")
    chain = diagnose_chain("single_compartment", rep, effects=effects)
    found = chain_effects(chain)
    assert len(found) == 2 and all(any(same_answer(f, e) for f in found) for e in case.effects), found
    assert chain[-1].recommended == "none"
    assert chain[-1].baseline.mae < 0.5 * chain[0].baseline.mae


# ----------------------------------------------------------------------------- real data
def _uflow(respiraworks, test):
    return next(r for r in read_replays(respiraworks / "2020-07-31-UFlow-Performance")
                if f"covent_pc_{test}" in r.path)


@pytest.mark.parametrize("test", [6, 7])
def test_real_clipping_is_reported_as_an_artefact(respiraworks, test):
    """UFlow tests 6 and 7 hold ~40.07 cmH2O flat for ~240 samples: the pressure sensor saturates."""
    from ventctl.identify.residuals import artefacts

    found = [a for a in artefacts(_uflow(respiraworks, test)) if a.kind == "clipping"]
    assert found and "40.07" in found[0].evidence and found[0].size > 100


def test_real_r50_is_not_given_a_tubing_sized_tissue(respiraworks):
    d = diagnose("single_compartment", _uflow(respiraworks, 6))
    assert "clipping" in [a.kind for a in d.artefacts]
    v = d.candidate("viscoelastic")
    if v.fit is not None and v.fit.params["C"] < 0.2 * (v.fit.params["C"] + v.fit.params["C2"]):
        assert not v.plausible and d.recommended != "viscoelastic"
