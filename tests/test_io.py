"""Readers and writer of ventctl.io: canonical round trip, Kaggle, RespiraWorks .dat, detection."""

import os
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from ventctl.errors import InputFileError
from ventctl.io import detect_format, read_replay, read_replays, write_replay
from ventctl.io.canonical import SIGNALS
from ventctl.io.respiraworks import COVENT_TESTS, FLOW_VENTURI, tidal_volume_ratio, venturi_flow
from ventctl.replay import Replay, ReplayMeta
from ventctl.units import CMH2O_PER_KPA

# ------------------------------------------------------------------------------ canonical
finite = st.floats(allow_nan=False, allow_infinity=False, width=64)
words = st.text(alphabet="abcdefghijklmnopqrstuvwxyz0123456789 ._-()/", max_size=30)
ident = st.from_regex(r"[a-z][a-z0-9_]{0,10}", fullmatch=True)


@st.composite
def replays(draw):
    n = draw(st.integers(2, 40))
    dt = draw(st.floats(1e-3, 1.0))
    t0 = draw(st.floats(0.0, 100.0))
    arr = lambda elems: np.array(draw(st.lists(elems, min_size=n, max_size=n)), dtype=float)  # noqa: E731
    cols = {"pressure": arr(finite)}
    for name in ("flow", "volume", "target"):
        if draw(st.booleans()):
            cols[name] = arr(finite)
    if draw(st.booleans()) or not cols.keys() & {"flow", "volume"}:
        cols["u_in"] = arr(st.floats(0.0, 100.0))
    if draw(st.booleans()):
        cols["u_out"] = arr(st.sampled_from([0.0, 1.0]))
    if draw(st.booleans()):
        cols["breath_id"] = np.sort(np.array(draw(st.lists(st.integers(-5, 10**9), min_size=n, max_size=n))))
    extra_names = draw(st.lists(ident.filter(lambda s: s not in SIGNALS), max_size=3, unique=True))
    extra_cols = {k: arr(finite) for k in extra_names}
    label = st.none() | st.floats(0.1, 1000.0)
    meta_extra = draw(st.dictionaries(ident.filter(lambda s: s not in ("R", "C", "PEEP", "PIP", "dt", "source")),
                                      words.map(lambda s: " ".join(s.split())), max_size=3))
    meta = ReplayMeta(dt=dt, R=draw(label), C=draw(label), PEEP=draw(label), PIP=draw(label),
                      source=" ".join(draw(words).split()), extra=meta_extra)
    return Replay(time=t0 + np.arange(n) * dt, meta=meta, extra_columns=extra_cols, **cols)


def _assert_same(a: Replay, b: Replay):
    assert a.columns() == b.columns()
    for c in a.columns():
        x, y = getattr(a, c), getattr(b, c)
        np.testing.assert_allclose(y, x, rtol=1e-9, atol=1e-9, err_msg=c)
    assert list(a.extra_columns) == list(b.extra_columns)
    for c in a.extra_columns:
        np.testing.assert_allclose(b.extra_columns[c], a.extra_columns[c], rtol=1e-9, atol=1e-9, err_msg=c)
    for k in ("dt", "R", "C", "PEEP", "PIP", "source", "extra"):
        assert getattr(b.meta, k) == getattr(a.meta, k), k


@settings(max_examples=60, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(r=replays())
def test_canonical_write_read_round_trip(r, tmp_path):
    p = tmp_path / "r.csv"
    write_replay(r, p)
    back = read_replay(p)
    assert back.format == "canonical" and back.path == str(p)
    _assert_same(r, back)
    # exact, in fact: repr round-trips every float
    assert np.array_equal(back.pressure, r.pressure)


def test_writer_is_atomic_and_leaves_no_temp_files(tmp_path):
    r = Replay(time=np.arange(5) * 0.01, pressure=np.ones(5), flow=np.zeros(5), meta=ReplayMeta(dt=0.01))
    p = tmp_path / "out.csv"
    p.write_text("old content")
    write_replay(r, p)
    assert sorted(os.listdir(tmp_path)) == ["out.csv"]
    assert p.read_text().splitlines()[:2] == ["# dt: 0.01", "time,pressure,flow"]


def test_canonical_reads_formats_md_example_with_free_column_order_and_extras(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("# R: 20\n# C: 20\n# PEEP: 5\n# dt: 0.01\n# source: test-lung replay\n# rig: bench 3\n"
                 "u_out,time,pressure,flow,target,u_in,breath_id,temp\n"
                 "0,0.00000,4.93902,-0.01288,5.00000,0.00000,0,21.5\n"
                 "0,0.01000,4.99473,0.01100,6.66667,5.12112,0,21.6\n")
    r = read_replay(p)
    assert (r.meta.R, r.meta.C, r.meta.PEEP, r.meta.dt) == (20, 20, 5, 0.01)
    assert r.meta.source == "test-lung replay" and r.meta.extra == {"rig": "bench 3"}
    assert r.u_in[1] == pytest.approx(5.12112) and r.flow[0] == pytest.approx(-0.01288)
    assert r.breath_id.dtype.kind == "i" and list(r.extra_columns) == ["temp"]
    assert r.mode == "flow"


def test_canonical_without_time_column_uses_dt(tmp_path):
    p = tmp_path / "x.csv"
    p.write_text("# dt: 0.02\npressure,u_in\n5,10\n6,20\n7,30\n")
    r = read_replay(p)
    np.testing.assert_allclose(r.time, [0, 0.02, 0.04])
    assert r.mode == "command"


# --------------------------------------------------------------------------------- kaggle
def _kaggle_text(settings_per_breath, flow=False, seed=0, jitter=0.03):
    rng = np.random.default_rng(seed)
    head = "id,breath_id,R,C,time_step,u_in,u_out,pressure" + (",flow" if flow else "")
    rows, k = [head], 1
    for b, (R, C) in enumerate(settings_per_breath, start=1):
        steps = 0.0331 * (1 + rng.uniform(-jitter, jitter, 79))
        ts = np.concatenate([[0.0], np.cumsum(steps)])
        for i in range(80):
            u_in, u_out = (rng.uniform(0, 100), 0) if i < 30 else (0.0, 1)
            row = f"{k},{b * 3},{R},{C},{ts[i]:.7f},{u_in:.6f},{u_out},{5 + rng.uniform(0, 30):.6f}"
            rows.append(row + (f",{rng.normal():.6f}" if flow else ""))
            k += 1
    return "\n".join(rows) + "\n"


def test_kaggle_single_setting_with_flow(tmp_path):
    p = tmp_path / "train.csv"
    p.write_text(_kaggle_text([(20, 50)] * 3, flow=True))
    assert detect_format(p) == "kaggle"
    r = read_replay(p)
    assert r.format == "kaggle" and (r.meta.R, r.meta.C) == (20, 50)
    assert len(r) == 240 and len(r.breaths()) == 3 and len(r.complete_breaths()) == 3
    assert list(np.unique(r.breath_id)) == [3, 6, 9]
    steps = np.diff(r.time)
    assert np.allclose(steps, r.dt) and r.dt == pytest.approx(0.0331, rel=0.01)
    assert r.flow is not None and r.mode == "flow"
    assert {"id", "time_step"} <= set(r.extra_columns)
    assert r.extra_columns["time_step"][80] == 0.0  # the recorded clock, restarting each breath


def test_kaggle_several_settings_split_into_one_replay_each(tmp_path):
    p = tmp_path / "mixed.csv"
    p.write_text(_kaggle_text([(20, 50), (5, 10), (20, 50), (50, 20)]))
    whole = read_replay(p)
    assert whole.meta.R is None and whole.meta.extra["settings"] == "R20C50 R5C10 R50C20"
    parts = read_replays(p)
    assert [(q.meta.R, q.meta.C) for q in parts] == [(20, 50), (5, 10), (50, 20)]
    assert [len(q) for q in parts] == [160, 80, 80]
    assert list(np.unique(parts[0].breath_id)) == [3, 9]
    assert np.allclose(np.diff(parts[0].time), whole.dt) and parts[0].mode == "command"
    assert all("R" not in q.extra_columns for q in parts)


def test_kaggle_size_file_reads_whole_with_every_row(tmp_path):
    """A Kaggle-size file (160,000 rows) reads whole; its speed is a bench figure, not a timed test."""
    p = tmp_path / "big.csv"
    p.write_text(_kaggle_text([(20, 50), (5, 20)] * 1000))  # 160,000 rows
    assert p.stat().st_size / 1e6 > 6
    r = read_replay(p)
    assert len(r) == 160_000
    assert len(r.breaths()) == 2000


# -------------------------------------------------------------------------- respiraworks
def _dat_files(rw: Path) -> list[Path]:
    return sorted(rw.glob("*/*.dat"))


def test_every_dat_file_reads_in_ventctl_units(respiraworks):
    files = _dat_files(respiraworks)
    assert len(files) == 32
    for f in files:
        r = read_replay(f)
        assert r.format == "respiraworks" and r.dt == pytest.approx(0.01)
        assert f.parent.name in r.meta.source and f.name in r.meta.source
        test = int(r.meta.extra["covent_test"])
        t = COVENT_TESTS[test]
        assert (r.meta.R, r.meta.C, r.meta.PEEP, r.meta.PIP) == (t["R"], t["C"], t["PEEP"], t["PIP"])
        # pressure in cmH2O (kPa files converted): it reaches near the setpoint's PIP
        assert np.max(r.pressure) > 0.8 * t["PIP"], f
        assert np.percentile(r.pressure, 5) > 0.5 * t["PEEP"], f
        assert np.max(r.target) == t["PIP"]
        n_expected = r.duration * t["RR"] / 60
        assert abs(len(r.breaths()) - n_expected) <= 2, f
        if r.volume is not None:  # L, not mL: a few hundred mL at most
            assert np.ptp(r.volume) < 2.0 and r.mode == "flow"
            assert np.max(np.abs(r.flow)) < 5.0  # L/s


def test_dat_folders_map_columns(respiraworks):
    cmd = read_replay(respiraworks / "2020-07-01-Control-Tests-AIR" / "covent_pc_4.dat")
    assert cmd.mode == "flow" and cmd.flow is not None and cmd.volume is None
    assert cmd.meta.extra["flow_source"] == FLOW_VENTURI and "flow" in cmd.meta.extra["derived_columns"]
    assert 0 <= cmd.u_in.min() and cmd.u_in.max() <= 100 and cmd.u_in.max() > 1  # %, not a fraction
    assert set(cmd.extra_columns) == {"dp_inhale", "dp_exhale", "cmd_inh_valve", "cmd_exh_valve", "cmd_psol",
                                      "flow_inhale", "flow_exhale"}
    raw = np.loadtxt(cmd.path, comments="#", skiprows=4)
    np.testing.assert_allclose(cmd.pressure, raw[:, 2] * CMH2O_PER_KPA)
    np.testing.assert_allclose(cmd.extra_columns["cmd_exh_valve"], raw[:, 6])  # commands kept, 0-1
    np.testing.assert_allclose(cmd.flow, cmd.extra_columns["flow_inhale"] - cmd.extra_columns["flow_exhale"])

    derived = read_replay(next((respiraworks / "2020-06-17-covent-tests-QuickLung").glob("*covent_pc_1.dat")))
    assert derived.meta.extra["flow_source"].startswith("derived")
    np.testing.assert_allclose(derived.flow, np.gradient(derived.volume, derived.dt))

    measured = read_replay(respiraworks / "2020-07-31-UFlow-Performance" / "covent_pc_1.dat")
    raw = np.loadtxt(measured.path, comments="#", skiprows=4)
    np.testing.assert_allclose(measured.flow, raw[:, 4] / 1000)
    np.testing.assert_allclose(measured.volume, raw[:, 3] / 1000)
    assert measured.meta.extra["flow_source"].startswith("measured")


def test_read_replays_on_a_directory_is_sorted_and_skips_non_replays(respiraworks):
    rs = read_replays(respiraworks)
    assert len(rs) == 32  # README.md files skipped
    paths = [r.path for r in rs]
    assert paths == sorted(paths)


def test_dat_round_trips_through_canonical(respiraworks, tmp_path):
    r = read_replay(respiraworks / "2020-07-01-Control-Tests-AIR" / "covent_pc_2.dat")
    write_replay(r, tmp_path / "c.csv")
    back = read_replay(tmp_path / "c.csv")
    _assert_same(r, back)
    assert back.extra_columns.keys() == r.extra_columns.keys()


# ------------------------------------------------------------------------------ detection
def test_format_is_chosen_by_content_not_extension(tmp_path):
    (tmp_path / "a.dat").write_text("time,pressure,flow\n0,1,2\n0.1,1,2\n")
    (tmp_path / "b.txt").write_text(_kaggle_text([(5, 50)]))
    (tmp_path / "c.csv").write_text("# x\ntime(sec) pc_setpoint pressure volume\n0.00 5 5 1\n0.01 5 5 2\n")
    assert detect_format(tmp_path / "a.dat") == "canonical"
    assert detect_format(tmp_path / "b.txt") == "kaggle"
    assert detect_format(tmp_path / "c.csv") == "respiraworks"
    assert read_replay(tmp_path / "c.csv").meta.R is None  # no covent_pc_<n>.dat in the name


def test_explicit_unknown_format_is_an_input_error(tmp_path):
    (tmp_path / "a.csv").write_text("time,pressure,flow\n0,1,2\n0.1,1,2\n")
    with pytest.raises(InputFileError, match="unknown format 'xls'.*canonical, kaggle, respiraworks"):
        read_replay(tmp_path / "a.csv", fmt="xls")


def test_error_on_a_late_bad_line_names_that_line(tmp_path):
    lines = ["time,pressure,flow"] + [f"{i * 0.01:.2f},5,0.1" for i in range(5000)]
    lines[4321] = "43.20,5,oops"
    (tmp_path / "late.csv").write_text("\n".join(lines) + "\n")
    with pytest.raises(InputFileError) as e:
        read_replay(tmp_path / "late.csv")
    assert e.value.line == 4322 and e.value.column == "flow" and "oops" in str(e.value)


# ------------------------------------------------- venturi flow and units of the command files
def test_venturi_flow_is_bernoulli():
    # a wide port (A1 >> A2) leaves the orifice law Q = Cd A2 sqrt(2 dp / rho); the flow is odd in dp and
    # scales with sqrt(dp)
    dp = np.array([-400.0, -100.0, 0.0, 100.0, 400.0])  # Pa
    q = venturi_flow(dp, port_m=1.0, choke_m=0.01, cd=1.0, rho=1.2)
    np.testing.assert_allclose(q, np.sign(dp) * np.pi / 4 * 0.01 ** 2 * np.sqrt(2 * np.abs(dp) / 1.2) * 1000)
    np.testing.assert_allclose(q[4] / q[3], 2.0)
    np.testing.assert_allclose(q[:2], -q[[4, 3]])


def _rescaled_copy(src: Path, dst: Path, columns: tuple, factor: float) -> Path:
    lines = src.read_text().splitlines()
    out = lines[:4]
    for ln in lines[4:]:
        f = ln.split()
        for c in columns:
            f[c] = f"{float(f[c]) * factor:.6f}"
        out.append(" ".join(f))
    dst.write_text("\n".join(out) + "\n")
    return dst


@pytest.mark.parametrize("test", [1, 4, 7])
def test_command_files_units_are_inferred_from_the_data(respiraworks, tmp_path, test):
    src = respiraworks / "2020-07-01-Control-Tests-AIR" / f"covent_pc_{test}.dat"
    ref = read_replay(src)
    assert ref.meta.extra["pressure_unit_in_file"] == "kPa" and ref.meta.extra["dp_unit_in_file"] == "cmH2O"
    # the same file with its pressure logged in cmH2O: same replay (the name and folder did not change)
    cm = read_replay(_rescaled_copy(src, tmp_path / f"covent_pc_{test}.dat", (2,), CMH2O_PER_KPA))
    assert cm.meta.extra["pressure_unit_in_file"] == "cmH2O"
    np.testing.assert_allclose(cm.pressure, ref.pressure, atol=1e-5)
    # dp logged in kPa: below the sensor's kPa full scale, decided by the labelled tidal volume
    (tmp_path / "kpa").mkdir()
    kpa = read_replay(_rescaled_copy(src, tmp_path / "kpa" / f"covent_pc_{test}.dat", (3, 4), 1 / CMH2O_PER_KPA))
    assert kpa.meta.extra["dp_unit_in_file"] == "kPa", kpa.meta.extra["dp_unit_evidence"]
    np.testing.assert_allclose(kpa.flow, ref.flow, atol=2e-3)  # L/s (file rounding)


@pytest.mark.parametrize("test", [1, 3, 4, 5, 7, 8])
def test_derived_flow_gives_the_labelled_tidal_volume(respiraworks, test):
    # the inspired volume is C_label x (plateau - PEEP) within 6 % on the tests that reach a plateau
    r = read_replay(respiraworks / "2020-07-01-Control-Tests-AIR" / f"covent_pc_{test}.dat")
    ratio = tidal_volume_ratio(dict(target=r.target, pressure=r.pressure, flow=r.flow, dt=r.dt), r.meta.C)
    assert abs(ratio - 1) < 0.06, ratio


def test_pressure_that_follows_no_unit_is_rejected(respiraworks, tmp_path):
    src = respiraworks / "2020-07-01-Control-Tests-AIR" / "covent_pc_4.dat"
    bad = _rescaled_copy(src, tmp_path / "covent_pc_4.dat", (2,), 3.0)  # neither cmH2O nor kPa
    with pytest.raises(InputFileError, match="does not follow pc_setpoint"):
        read_replay(bad)
