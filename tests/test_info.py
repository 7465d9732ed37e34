"""``ventctl info``: on every real .dat, on canonical and Kaggle files, JSON and table output."""

import json

import numpy as np
import pytest

from ventctl.io import describe, write_replay
from ventctl.io.respiraworks import COVENT_TESTS
from ventctl.replay import Replay, ReplayMeta
from ventctl.synth import SynthConfig, synthesize

from _cli import run

#: folders whose files carry both a measured flow (net_flow) and a volume
FLOW_AND_VOLUME = ("2020-07-31-UFlow-Performance", "2020-06-21-RunForRecord2-AIR")


def test_info_json_on_every_dat(respiraworks, capsys):
    files = sorted(respiraworks.glob("*/*.dat"))
    assert len(files) == 32
    corr = {}
    for f in files:
        code, out, err = run(capsys, "info", str(f), "--json")
        assert code == 0 and err == ""
        d = json.loads(out)  # the whole of stdout is one JSON object
        assert isinstance(d, dict) and out.count("\n") == 1
        t = COVENT_TESTS[int(d["labels"]["covent_test"])]
        assert (d["labels"]["R"], d["labels"]["C"]) == (t["R"], t["C"])
        assert d["format"] == "respiraworks" and d["dt_s"] == pytest.approx(0.01)
        assert d["duration_s"] > 20 and d["breaths"] >= 4
        assert d["ranges"]["pressure"][1] > 0.8 * t["PIP"]
        if f.parent.name in FLOW_AND_VOLUME:
            assert d["flow_source"] == "measured" and "volume" in d["columns"]
            corr[f"{f.parent.name}/{f.name}"] = d["corr_flow_dvolume_dt"]
        elif f.parent.name.startswith("2020-07-01"):
            assert d["mode"] == "flow" and d["flow_source"] == "derived from venturi dp"
            assert d["corr_flow_dvolume_dt"] is None and "cmd_inh_valve" in d["columns"]
        else:
            assert d["flow_source"] == "derived from volume" and d["corr_flow_dvolume_dt"] is None
    assert len(corr) == 16
    assert min(corr.values()) > 0.9, corr


def test_info_table_is_readable(respiraworks, capsys):
    f = respiraworks / "2020-07-31-UFlow-Performance" / "covent_pc_6.dat"
    code, out, err = run(capsys, "info", str(f))
    assert code == 0 and err == ""
    for text in ("respiraworks", "flow-driven", "R 50 cmH2O/(L/s)", "corr(flow, dV/dt)", "volume", "40.068"):
        assert text in out, text
    assert not out.lstrip().startswith("{")


def test_describe_canonical_replay(tmp_path, capsys):
    n = 300
    t = np.arange(n) * 0.01
    u_out = ((t % 1.5) >= 0.5).astype(float)
    r = Replay(time=t, pressure=5 + 10 * (1 - u_out), u_in=30 * (1 - u_out), u_out=u_out,
               meta=ReplayMeta(dt=0.01, R=20, C=10, PEEP=5, source="made here", extra={"rig": "A"}))
    write_replay(r, tmp_path / "r.csv")
    code, out, _ = run(capsys, "info", str(tmp_path / "r.csv"), "--json")
    d = json.loads(out)
    assert code == 0
    assert d["mode"] == "command" and d["flow_source"] is None
    assert d["breaths"] == 2 and d["samples"] == n and d["duration_s"] == pytest.approx(3.0)
    assert d["columns"] == ["time", "pressure", "u_in", "u_out"]
    assert d["ranges"]["u_in"] == [0.0, 30.0]
    assert d["labels"]["R"] == 20 and d["labels"]["PEEP"] == 5 and d["meta_extra"] == {"rig": "A"}


def test_flow_volume_correlation_detects_disagreement():
    t = np.arange(500) * 0.01
    vol = np.sin(2 * np.pi * t)
    good = Replay(time=t, pressure=vol, volume=vol, flow=np.gradient(vol, 0.01), meta=ReplayMeta(dt=0.01))
    bad = good.with_(flow=np.random.default_rng(0).normal(size=500))
    assert describe(good)["corr_flow_dvolume_dt"] == pytest.approx(1.0)
    assert abs(describe(bad)["corr_flow_dvolume_dt"]) < 0.3


def test_info_on_multi_setting_kaggle(tmp_path, capsys):
    rows = ["id,breath_id,R,C,time_step,u_in,u_out,pressure"]
    for b, (R, C) in enumerate([(5, 10), (50, 50)]):
        for i in range(80):
            rows.append(f"{b * 80 + i + 1},{b + 1},{R},{C},{i * 0.0331:.4f},{10 if i < 30 else 0},{int(i >= 30)},6")
    (tmp_path / "k.csv").write_text("\n".join(rows) + "\n")
    code, out, _ = run(capsys, "info", str(tmp_path / "k.csv"), "--json")
    d = json.loads(out)
    assert code == 0 and d["format"] == "kaggle" and d["breaths"] == 2
    assert d["labels"]["settings"] == "R5C10 R50C50" and d["labels"]["R"] is None


def test_info_tells_how_the_flow_is_read_between_samples(tmp_path):
    """A sensor's samples (the independent reference simulator, SYNTHETIC: 15 ms valve lag) are joined
    linearly, with their exhalation onsets and the valve lag read from the recording; ventctl's own
    synthetic data are held over each period; a command-driven replay has no flow to join."""
    from ventctl.testing.suite import simulate_cases, suite_cases

    name = "null R20C20 dt10"
    r = simulate_cases([c for c in suite_cases() if c.name == name])[name].replay
    b = describe(r)["between_samples"]
    assert b["flow_sampling"] == "linear" and b["exhale_onsets"] == len(r.exhale_onsets()) > 3
    assert b["valve_lag_s"] == pytest.approx(0.015, rel=0.05)
    held = describe(synthesize(SynthConfig(R=20, C=20, breaths=3, seed=1)))["between_samples"]
    assert held == {"flow_sampling": "held", "exhale_onsets": None, "valve_lag_s": None}
    assert describe(r.with_(flow=None, volume=None))["between_samples"] is None
