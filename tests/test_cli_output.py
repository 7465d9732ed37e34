"""What the commands print: numbers to a few significant digits with their units, no Python
reprs (None, long floats), one line per PIP level in ``ventctl step``."""

import re

import pytest

from ventctl.cli import main
from ventctl.cli.fmt import num

#: a float printed at full precision (e.g. 9.678431252422286) or a Python None
RAW = re.compile(r"\d\.\d{5,}|\d{7,}|\bNone\b|\bnan\b")


def _run(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    return e.value.code, out, err


def test_num_significant_digits_units_and_missing():
    assert num(9.678431252422286) == "9.68"
    assert num(0.10316347691556055, "s") == "0.103 s"
    assert num(31.904875981289464, "%") == "31.9 %"
    assert num(12345.6, "cmH2O") == "12346 cmH2O"
    assert num(None, "s", none="not settled") == "not settled"
    assert num(float("nan")) == "-"
    assert num(float("inf"), "dB") == "inf dB"
    assert num(-1.74, "cmH2O", signed=True) == "-1.74 cmH2O"


def test_tune_prints_rounded_numbers_with_units(capsys):
    code, out, _ = _run(["tune", "--R", "20", "--C", "20"], capsys)
    assert code == 0
    assert not RAW.search(out), out
    for unit in ("%/cmH2O", "%/(cmH2O s)", "deg", "dB", "cmH2O s", " s,", "%"):
        assert unit in out, (unit, out)


def test_tune_unstable_gains_print_no_margins(capsys):
    code, out, _ = _run(["tune", "--R", "20", "--C", "20", "--kp", "50", "--ki", "100"], capsys)
    assert code == 0
    assert "UNSTABLE linearised loop" in out and "PM inf" not in out


@pytest.fixture()
def quick_spec(tmp_path, quick_spec_text):
    p = tmp_path / "quick.yaml"
    p.write_text(quick_spec_text.replace("pip: [25], breaths: 1", "pip: [15, 25], breaths: 3"))
    return p


def test_step_prints_one_line_per_pip_level(quick_spec, tmp_path, capsys):
    code, out, _ = _run(["step", str(quick_spec), "--out", str(tmp_path / "s.png")], capsys)
    assert code == 0
    lines = [ln for ln in out.splitlines() if ln.startswith("PIP ")]
    assert [ln.split()[1] for ln in lines] == ["15", "25"]  # 3 breaths each, printed once
    assert not RAW.search(out), out
    assert all(" s, overshoot " in ln and " %, plateau error " in ln and " cmH2O, settling (5 %) " in ln for ln in lines), out


def test_bode_prints_margins_with_units(quick_spec, tmp_path, capsys):
    code, out, _ = _run(["bode", str(quick_spec), "--out", str(tmp_path / "b.png")], capsys)
    assert code == 0
    rows = [ln for ln in out.splitlines() if ln.startswith("u_in ")]
    assert rows and all(" deg, GM " in ln and " dB, Ms " in ln for ln in rows), out
    assert not RAW.search(out), out
