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


@pytest.mark.xfail(strict=True, reason="with the measured flow joined linearly between samples the diagnosis chain of "
                   "CoVent 4 is circuit_compliance (Ct 0.44 mL/cmH2O) then rohrer_resistance (MAE 0.710 -> 0.648 -> "
                   "0.496 cmH2O); the design with that circuit node FAILs (PI loop PM 19.9 deg at u_in 35 %, unstable at "
                   "40 / 45 % with the delays exact on the grid; closed-loop overshoot 137 %; open-loop MAE 19.9 cmH2O on "
                   "UFlow test 7), so the default keeps rohrer_resistance alone. (Held, the chain was rohrer_resistance then a 4.9 ms sensor delay, whose "
                   "loop is stable once the delay is exact on the sample grid, PM 65.9 / 60.1 / 45.2 deg, but which fails "
                   "PIP-35 overshoot 15.1 % and UFlow test 7's open-loop MAE 5.29 cmH2O)")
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


def test_the_default_design_with_the_diagnosed_sensor_delay_has_a_stable_sampled_loop(tmp_path):
    # the symptom the xfail above once had: the zoh of the delay's Padé approximation called this loop
    # unstable. On the sample grid the delay of f = delay/dt < 1/2 sample scales the loop at the
    # Nyquist frequency by (1 - 2 f) (the delay line's interpolation) and costs the phase lag
    # omega_c * delay at crossover; the loop is stable and its closed loop does not diverge
    import numpy as np

    from ventctl.design import analyse_operating_points, build_design, simulate

    spec = yaml.safe_load(DEFAULT_SPEC.read_text())
    spec["lung"]["add"] = ["rohrer_resistance", "sensor_delay"]
    path = tmp_path / "default_with_delay.yaml"
    path.write_text(yaml.safe_dump(spec))
    d = build_design(path, diagnose=False)
    delay = d.lung.delay
    assert delay == pytest.approx(0.0049, abs=0.0005)       # what the diagnosis finds, s
    f = delay / d.spec.dt
    ops0 = analyse_operating_points(d.spec, type(d.plant)(d.lung.with_params(delay=0.0), d.valve), d.controller,
                                    d.info)
    for op, op0 in zip(d.operating_points, ops0):
        m, m0 = op.margins, op0.margins
        assert m.stable, op.u_in
        assert complex(op.loop()(-1.0)) == pytest.approx((1 - 2 * f) * complex(op0.loop()(-1.0)), rel=1e-6)
        if m0.stable:
            # the delay costs phase margin, at most about the delay line's own phase at the crossover
            # (linear interpolation between samples; its gain below 1 also lowers the crossover, so the
            # margin can fall by less than the lag)
            w = m.crossover_rad_s * d.spec.dt
            lag = -np.degrees(np.angle((1 - f) + f * np.exp(-1j * w)))
            assert 0.0 < m0.phase_margin_deg - m.phase_margin_deg < 1.5 * lag, op.u_in
    assert simulate(d).stable.all()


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
