"""``ventctl twin fit`` (bad inputs, a real two-recording twin and its YAML) and the per-breath
comparison phase 2 will call."""

import json

import numpy as np
import pytest

from ventctl.io import read_replay
from ventctl.twin.compare import compare_breaths
from ventctl.twin.model import load_twin

from _cli import run, one_line_exit_2

CONTROL = "2020-07-01-Control-Tests-AIR"


def test_missing_input_file(tmp_path, capsys):
    code, out, err = run(capsys, "twin", "fit", str(tmp_path / "nope.dat"), "--out", str(tmp_path / "t.yaml"))
    one_line_exit_2(code, out, err, "nope.dat")
    assert not (tmp_path / "t.yaml").exists()


@pytest.mark.parametrize("out,needle", [("t.json", ".yaml or .yml"), ("missing/t.yaml", "does not exist")])
def test_bad_output_path_is_caught_before_any_work(respiraworks, tmp_path, capsys, out, needle):
    f = respiraworks / CONTROL / "covent_pc_1.dat"
    code, o, err = run(capsys, "twin", "fit", str(f), "--out", str(tmp_path / out))
    one_line_exit_2(code, o, err, needle)
    assert list(tmp_path.iterdir()) == []


def test_recording_without_commands_is_rejected(respiraworks, tmp_path, capsys):
    f = respiraworks / "2020-07-31-UFlow-Performance" / "covent_pc_1.dat"
    code, out, err = run(capsys, "twin", "fit", str(f), "--out", str(tmp_path / "t.yaml"))
    one_line_exit_2(code, out, err, "covent_pc_1.dat", "cmd_inh_valve")
    assert list(tmp_path.iterdir()) == []


def test_twin_fit_writes_a_twin_that_loads_back(respiraworks, tmp_path, capsys):
    files = [str(respiraworks / CONTROL / f"covent_pc_{n}.dat") for n in (4, 7)]
    out = tmp_path / "twin.yaml"
    figs = tmp_path / "figs"
    figs.mkdir()
    code, o, err = run(capsys, "twin", "fit", *files, "--out", str(out), "--no-cv", "--lung-breaths", "2",
                       "--figures", str(figs), "--json")
    assert code == 0, err
    d = json.loads(o)
    assert d["out"] == str(out) and d["ventctl_twin"] == 1
    twin = load_twin(out)
    assert len(twin.lungs) == 2 and sorted(p.name for p in tmp_path.iterdir()) == ["figs", "twin.yaml"]
    assert sorted(p.name for p in figs.iterdir()) == ["actuators.png", "reconstruction.png"]
    assert all(p.stat().st_size > 10_000 for p in figs.iterdir())
    for e, rec in zip(twin.lungs, twin.reconstruction):
        c_label = e.labels["C"]
        # the compliance the lung model reaches from the airway (C, or C + C2 for a two-compartment one)
        c = e.model.params["C"] + e.model.params.get("C2", 0.0)
        assert abs(c / c_label - 1) < 0.25, (e.model.name, e.model.params)
        assert rec["inhale_median_abs_error"] <= 0.02
        assert e.breaths_fitted == 2
        # refined by default on the closed-loop free run of its 2 breaths: its criterion never worse than
        # at the flow-driven start (the pressure MAE alone may rise: the criterion weights the rise)
        before, after = e.refinement["criterion_rms"]
        assert after <= before and "P0" not in e.refinement["free"]
    assert twin.lung("7").pip == 35 and twin.lung("7").controller().ki == 20
    assert twin.actuators.inhale.supply_cmh2o > 35


def test_bad_twin_file_is_one_error(tmp_path):
    from ventctl.twin.model import TwinError

    (tmp_path / "t.yaml").write_text("name: not a twin\n")
    with pytest.raises(TwinError, match="not a ventctl twin"):
        load_twin(tmp_path / "t.yaml")


# --------------------------------------------------------------------------- per-breath comparison
@pytest.fixture(scope="module")
def rec4(respiraworks):
    return read_replay(respiraworks / CONTROL / "covent_pc_4.dat")


def test_a_perfect_prediction_has_zero_errors(rec4):
    c = compare_breaths(rec4, rec4.pressure)
    s = c["summary"]
    assert s["pressure_mae"] == 0 and s["overshoot_error_pts"] == 0 and s["rise_time_error_s"] == 0
    assert s["ring_crossings_recorded"] == s["ring_crossings_predicted"]
    assert all(b["recorded"] == b["predicted"] for b in c["breaths"])
    assert s["n_breaths_scored"] == len(c["breaths"]) >= 5


def test_an_offset_prediction_shows_as_pressure_and_peep_error(rec4):
    c = compare_breaths(rec4, rec4.pressure + 1.5)
    assert c["summary"]["pressure_mae"] == pytest.approx(1.5)
    for b in c["breaths"]:
        assert b["predicted"]["peep_error"] == pytest.approx(b["recorded"]["peep_error"] + 1.5)
        assert b["predicted"]["overshoot"] >= b["recorded"]["overshoot"]  # raised pressure: more overshoot


def test_a_delayed_prediction_keeps_its_rise_time_and_scoring_skips_early_breaths(rec4):
    onset1 = int(compare_breaths(rec4, rec4.pressure)["breaths"][1]["onset_s"] / rec4.dt)
    late = compare_breaths(rec4, rec4.pressure, score_from=onset1)
    every = compare_breaths(rec4, rec4.pressure)["summary"]["n_breaths_scored"]
    assert late["summary"]["n_breaths_scored"] == every - 1
    shifted = np.r_[np.full(3, rec4.pressure[0]), rec4.pressure[:-3]]  # 3 samples late
    s = compare_breaths(rec4, shifted)["summary"]
    assert s["rise_time_error_samples"] < 1.0  # a delay moves the rise, it does not stretch it
    assert s["pressure_mae"] > 0


# --------------------------------------------------------------------------- --no-refine
def _stub_twin(files):
    """A twin of ``files`` without fitting (synthetic numbers): the first lung refined (its closed-loop
    evidence: free-run pressure MAE 0.6 -> 0.08 cmH2O), the others the flow-driven fits."""
    from ventctl.physics.lung import LungModel
    from ventctl.twin.model import LungEntry, Twin
    from ventctl.twin.refine import Refinement
    from test_twin_refine import ACT

    ev = Refinement(0.6, 0.08, 0.07, 0.008, 1.0, 0.2, 9, ("R", "C")).to_dict()
    lungs = [LungEntry(file=f, model=LungModel("single_compartment", (), {"R": 20.0, "C": 20.0, "P0": 5.0}),
                       labels={"C": 20.0}, mae=0.1, breaths_fitted=3, diagnosis="synthetic", pip=25.0, peep=5.0,
                       refinement=ev if i == 0 else {}) for i, f in enumerate(files)]
    return Twin(lungs=lungs, actuators=ACT, reconstruction=[{"inhale_median_abs_error": 0.01}] * len(files))


def test_no_refine_reaches_fit_twin_and_the_output_names_the_refinement(tmp_path, capsys, monkeypatch):
    """``--no-refine`` is passed on as ``refine=False`` (default ``refine=True``); a refined lung's line
    names its closed-loop free-run MAE before -> after, an unrefined one's does not (fit_twin
    stubbed: the wiring, not the fit, is tested here; SYNTHETIC bundled recordings as inputs)."""
    from pathlib import Path

    import ventctl.twin.model as model

    data = Path(__file__).resolve().parent.parent / "data" / "synthetic"
    files = [str(data / "synth_R20_C20.csv"), str(data / "synth_R05_C50.csv")]
    seen = []

    def fake_fit_twin(replays, **kw):
        seen.append(kw)
        return _stub_twin([r.path for r in replays])

    monkeypatch.setattr(model, "fit_twin", fake_fit_twin)
    out = tmp_path / "twin.yaml"
    code, o, err = run(capsys, "twin", "fit", *files, "--out", str(out), "--no-refine", "--no-cv", "--json")
    assert code == 0, err
    assert seen[-1]["refine"] is False and seen[-1]["cross_validate"] is False
    assert json.loads(o)["lungs"][0]["closed_loop_refinement"]["pressure_mae_cmh2o"] == [0.6, 0.08]
    code, o, err = run(capsys, "twin", "fit", *files, "--out", str(out))
    assert code == 0, err
    assert seen[-1]["refine"] is True
    lines = [s for s in o.splitlines() if s.startswith("  synth_")]
    assert len(lines) == 2
    assert "closed-loop free-run MAE 0.600 -> 0.080 cmH2O (refined)" in lines[0]
    assert "refined" not in lines[1]
    assert load_twin(out).lungs[0].refinement["nfev"] == 9
