"""The main job on real data (issue 15): `ventctl evaluate` with no argument identifies the default
design's lung from the REAL bundled RespiraWorks recording (no ../shared/data needed), the report says
so with source and licence, and the open-loop test keeps the real recordings and the SYNTHETIC set apart."""

import json

import pytest
import yaml

from ventctl.cli import main
from ventctl.datapaths import BUNDLED_REAL, find_data_dir
from ventctl.evaluation import DEFAULT_SPEC
from ventctl.identify.diagnose import diagnose
from ventctl.io import read_replay

CO_VENT_4 = BUNDLED_REAL / "2020-06-21-RunForRecord2-AIR" / "covent_pc_4.dat"


@pytest.mark.xfail(strict=True, reason="the diagnosis chain of CoVent 4 is now circuit_compliance (Ct 0.44 "
                   "mL/cmH2O) then rohrer_resistance (MAE 0.710 -> 0.648 -> 0.496 cmH2O) with the measured flow joined "
                   "linearly between samples; adopting the circuit node in designs/default.yaml makes the loop "
                   "linearise unstable at u_in 40/45 % and overshoot 137 %, so the default keeps rohrer_resistance "
                   "alone until that closed loop is checked")
def test_the_default_design_adds_what_the_diagnosis_finds_in_its_real_recording():
    spec = yaml.safe_load(DEFAULT_SPEC.read_text())
    assert spec["lung"]["fit_from"] == "bundled/respiraworks/2020-06-21-RunForRecord2-AIR/covent_pc_4.dat"
    replay = read_replay(CO_VENT_4)
    assert replay.format == "respiraworks" and replay.flow is not None and replay.meta.dt == pytest.approx(0.01)
    added = []
    d = diagnose(spec["lung"]["model"], replay)
    while d.recommended not in (None, "none"):
        added.append(d.recommended)
        d = diagnose("+".join([spec["lung"]["model"], *added]), replay)
    assert added == spec["lung"]["add"]


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """`ventctl evaluate --out DIR` with no spec and no real-data directory (a fresh clone)."""
    out = tmp_path_factory.mktemp("main") / "report"
    mp = pytest.MonkeyPatch()
    mp.setenv("VENTCTL_DATA", str(out.parent / "no-shared-data"))
    assert find_data_dir() is None
    try:
        with pytest.raises(SystemExit) as e:
            main(["evaluate", "--out", str(out)])
    finally:
        mp.undo()
    return e.value.code, json.loads((out / "results.json").read_text()), (out / "report.html").read_text()


def test_evaluate_identifies_the_lung_of_the_real_recording_without_shared_data(default_run):
    code, res, html = default_run
    assert code == (0 if res["passed"] else 1)
    lung = res["lung"]
    assert lung["source"] == "fit:covent_pc_4.dat" and lung["model"] == "single_compartment+rohrer_resistance"
    # the QuickLung is labelled C20 and the recording runs at PEEP 10: recovered from real data
    assert lung["params"]["C"] == pytest.approx(20.0, rel=0.1)
    assert lung["params"]["P0"] == pytest.approx(10.0, abs=1.5)
    assert lung["params"]["K2"] > 0
    assert "identified from a REAL recording, respiraworks/2020-06-21-RunForRecord2-AIR/covent_pc_4.dat" in html
    assert "Apache License 2.0" in html and "RespiraWorks/Ventilator" in html


def test_open_loop_runs_on_the_real_recordings_and_separately_on_the_synthetic_set(default_run):
    _, res, html = default_run
    names = [r["name"] for r in res["open_loop"]]
    # the two flow-carrying real recordings (the Control-Tests one has another actuator: the twin's)
    assert sum(n.endswith(".dat") for n in names) == 2
    assert sorted(n for n in names if n.endswith(".csv")) == sorted(
        f"synth_R{r:02d}_C{c:02d}.csv" for r in (5, 20, 50) for c in (10, 20, 50))
    real_at, synth_at = html.index("<h2>Real recordings</h2>"), html.index("<h2>SYNTHETIC replays")
    assert real_at < synth_at and "covent_pc_7.dat" in html[real_at:synth_at]
    assert "synth_R" not in html[real_at:synth_at] and "recovers the planted effects" in html[synth_at:]
    assert "Nadeem" in html
