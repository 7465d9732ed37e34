"""ventctl metrics / tune, on real RespiraWorks recordings and on bad input."""

import json
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from ventctl.cli import main
from ventctl.cli.app import cli
from ventctl.cli.metrics import metrics_report

ROOT = Path(__file__).resolve().parent.parent
#: every per-breath metric that must be reported (a number; settling/damping may be null with reason)
ALWAYS = ("peep", "pip", "rise_time", "t90", "overshoot", "sse", "ring_crossings", "ring_ptp", "ring_band",
          "noise_std", "peep_error", "l1", "rings")


def run_main(args, capsys):
    """Run the console entry point in-process; returns (exit code, stdout, stderr)."""
    with pytest.raises(SystemExit) as e:
        main(list(args))
    out = capsys.readouterr()
    return e.value.code, out.out, out.err


def test_metrics_on_every_respiraworks_recording(respiraworks):
    files = sorted(Path(respiraworks).rglob("*.dat"))
    assert len(files) >= 32
    for f in files:
        doc = metrics_report(str(f))
        assert doc["summary"]["n_breaths"] >= 3, f
        for b in doc["breaths"]:
            for k in ALWAYS:
                assert b[k] is not None, (f, b["breath"], k)
            assert (b["settling_5"] is None) == (not b["settled_5"])
            assert b["damping"] is None or -1.0 <= b["damping"] <= 1.0
        json.dumps(doc, allow_nan=False)


def _uflow(respiraworks, n):
    return metrics_report(str(Path(respiraworks) / "2020-07-31-UFlow-Performance" / f"covent_pc_{n}.dat"))


def test_uflow_test7_rings_and_test1_only_carries_noise(respiraworks):
    t7, t1 = _uflow(respiraworks, 7), _uflow(respiraworks, 1)
    c7 = np.array([b["ring_crossings"] for b in t7["breaths"]])
    c1 = np.array([b["ring_crossings"] for b in t1["breaths"]])
    p7 = np.array([b["ring_ptp"] for b in t7["breaths"]])
    p1 = np.array([b["ring_ptp"] for b in t1["breaths"]])
    assert np.all(c7 >= 6) and np.all(c1 == 0)                      # every test-7 breath rings, no test-1 breath
    assert all(b["rings"] for b in t7["breaths"]) and not any(b["rings"] for b in t1["breaths"])
    assert np.median(p7) > 5 * np.median(p1)                          # ~34 vs ~3 cmH2O peak to peak
    assert np.median(p7) > 25.0                                      # swinging ~6..40 cmH2O on a 35 target
    # the noise estimate is far below the band: the band, not luck, keeps noise out
    assert all(b["ring_band"] > 4 * b["noise_std"] for b in t1["breaths"])


def test_runforrecord2_tests_1_and_7_do_not_ring(respiraworks):
    for n in (1, 7):
        doc = metrics_report(str(Path(respiraworks) / "2020-06-21-RunForRecord2-AIR" / f"covent_pc_{n}.dat"))
        assert doc["summary"]["n_ringing"] == 0
        assert all(b["ring_crossings"] <= 1 for b in doc["breaths"])


def test_metrics_cli_json_and_table(respiraworks):
    f = str(Path(respiraworks) / "2020-07-31-UFlow-Performance" / "covent_pc_1.dat")
    r = CliRunner().invoke(cli, ["metrics", f, "--json"])
    assert r.exit_code == 0
    doc = json.loads(r.output)
    assert set(doc) >= {"breaths", "summary", "units"}
    r = CliRunner().invoke(cli, ["metrics", f])
    assert r.exit_code == 0 and "summary" in r.output


@pytest.mark.parametrize("method", ["imc", "simc", "pole", "grid"])
def test_tune_json_keys(method):
    r = CliRunner().invoke(cli, ["tune", "--R", "20", "--C", "20", "--method", method, "--json"])
    assert r.exit_code == 0, r.output
    doc = json.loads(r.output)
    assert {"method", "gains", "margins", "metrics"} <= set(doc)
    assert set(doc["gains"]) == {"kp", "ki", "kd"}
    assert doc["metrics"]["stable"] is True
    if method == "grid":
        # the thesis grid's best is chosen on L1 alone: its loop linearised at the valve's steepest point
        # may be unstable (held by saturation on the nonlinear plant); that is reported, not hidden
        assert doc["constraints_met"] == doc["margins"]["stable"] or not doc["constraints_met"]
    else:
        assert doc["margins"]["stable"] is True
    for k in ("gain_margin", "phase_margin_deg", "delay_margin_s", "disk_margin", "ms"):
        assert doc["margins"][k] is not None


def test_tune_unstable_gains_are_reported_unstable():
    r = CliRunner().invoke(cli, ["tune", "--R", "20", "--C", "20", "--kp", "50", "--ki", "100", "--json"])
    assert r.exit_code == 0
    doc = json.loads(r.output)
    assert doc["margins"]["stable"] is False
    assert doc["margins"]["max_pole_radius"] > 1.0


@pytest.mark.parametrize("args", [["tune", "--R", "20", "--C", "20", "--kp", "-1"],
                                  ["tune", "--R", "-5", "--C", "20"],
                                  ["tune", "--R", "20", "--C", "20", "--pip", "3"],
                                  ["metrics", "/nonexistent/file.dat"]])
def test_bad_input_exits_2_with_one_line(args, capsys):
    code, out, err = run_main(args, capsys)
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
