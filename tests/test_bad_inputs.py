"""Every bad input exits 2 with one stderr line naming the file (and line/column), no traceback.

The corpus is ``tests/bad_inputs/``: small files, each named for what is wrong with it.
"""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from ventctl.cli import main

CORPUS = Path(__file__).parent / "bad_inputs"

#: file -> (text the message must contain, 1-based line it must name or None, column or None)
EXPECTED = {
    "empty.csv": ("file is empty", None, None),
    "comments_only.csv": ("no header line", None, None),
    "header_only.csv": ("header only", None, None),
    "dat_header_only.dat": ("header only", None, None),
    "no_pressure_column.csv": ("no pressure column", 1, None),
    "kaggle_no_pressure_column.csv": ("no pressure column", 1, None),
    "no_input_column.csv": ("no input column", 1, None),
    "no_time_column_no_dt.csv": ("no time column", 1, None),
    "non_numeric_cell.csv": ("non-numeric cell 'abc'", 4, "pressure"),
    "dat_non_numeric_cell.dat": ("non-numeric cell '---'", 6, "pressure"),
    "empty_cell.csv": ("empty cell", 3, "pressure"),
    "nan_value.csv": ("not a finite number", 3, "flow"),
    "inf_value.csv": ("not a finite number", 3, "pressure"),
    "time_not_increasing.csv": ("strictly increasing", 4, "time"),
    "time_step_jitter_2pct.csv": ("uniform within 1 %", 5, "time"),
    "dat_time_gap.dat": ("uniform within 1 %", 7, "time(sec)"),
    "meta_dt_disagrees_with_time.csv": ("disagrees with the median time step", 1, None),
    "meta_dt_not_a_number.csv": ("expected a number", 1, None),
    "u_in_above_100.csv": ("outside [0, 100]", 3, "u_in"),
    "u_in_negative.csv": ("outside [0, 100]", 2, "u_in"),
    "dat_cmd_inh_valve_above_1.dat": ("outside [0, 1]", 6, "cmd_inh_valve"),
    "u_out_not_0_or_1.csv": ("not 0 or 1", 3, "u_out"),
    "kaggle_breath_3_rows_not_80.csv": ("breath_id 1 has 3 rows", 2, "breath_id"),
    "kaggle_breath_not_contiguous.csv": ("breath_id 1 appears again", 4, "breath_id"),
    "kaggle_time_step_gap.csv": ("breath_id 7 deviates", 42, "time_step"),
    "dat_unknown_column_set.dat": ("unknown .dat column set [time(sec) pc_setpoint pressure temperature]", 4, None),
    "ragged_row.csv": ("row has 4 fields, the header (line 1) has 3", 3, None),
    "ragged_row_short.csv": ("row has 2 fields", 3, None),
    "dat_ragged_row.dat": ("row has 3 fields", 6, None),
    "duplicate_column.csv": ("duplicate column name(s) pressure", 1, None),
    "breath_id_not_integer.csv": ("not a whole number", 3, "breath_id"),
    "single_row.csv": ("at least 2 samples", 2, None),
    "not_utf8.csv": ("not UTF-8", None, None),
}
#: bad paths that cannot live in the corpus as files
SPECIAL = {
    "does_not_exist.csv": ("no such file", None, None),
    ".": ("is a directory", None, None),
}


def test_corpus_and_expectations_match():
    assert sorted(p.name for p in CORPUS.iterdir()) == sorted(EXPECTED)


def _where(name):
    return CORPUS if name == "." else CORPUS / name


@pytest.mark.parametrize("name", sorted(EXPECTED) + sorted(SPECIAL))
@pytest.mark.parametrize("as_json", [False, True])
def test_bad_input_exits_2_with_one_line(name, as_json, capsys):
    what, line, column = {**EXPECTED, **SPECIAL}[name]
    path = str(_where(name))
    with pytest.raises(SystemExit) as e:
        main(["info", path] + (["--json"] if as_json else []))
    out, err = capsys.readouterr()
    assert e.value.code == 2
    assert out == ""  # nothing on stdout, not even with --json
    assert err.endswith("\n") and err.count("\n") == 1, err
    assert "Traceback" not in err
    where = path + (f":{line}" if line is not None else "")
    assert f"error: {where}: " in err, err
    if column is not None:
        assert f"column '{column}'" in err
    assert what in err


@pytest.mark.parametrize("name", ["dat_unknown_column_set.dat"])
def test_console_script_prints_one_line_and_no_traceback(name):
    exe = Path(sys.executable).parent / "ventctl"
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-c", "from ventctl.cli import main; main()"]
    p = subprocess.run(cmd + ["info", str(CORPUS / name)], capture_output=True, text=True, timeout=60,
                       env={**os.environ, "PYTHONWARNINGS": "default"})
    assert p.returncode == 2
    assert p.stdout == ""
    assert len(p.stderr.splitlines()) == 1 and name in p.stderr and "Traceback" not in p.stderr
