"""``ventctl fit`` on the 2020-07-01 Control-Tests, whose flow the reader derives from the venturi dps
(real data: skipped when absent)."""

import json

import pytest

from ventctl.cli import main

CONTROL_TESTS = "2020-07-01-Control-Tests-AIR"
#: relative error on the labelled compliance the issue accepts
C_TOLERANCE = 0.15


def run(capsys, *argv):
    with pytest.raises(SystemExit) as e:
        main(list(argv))
    out, err = capsys.readouterr()
    return e.value.code, out, err


@pytest.mark.parametrize("test", [1, 3, 4, 5, 7, 8])  # 2 and 6 (tau = RC ~ 1 s) reach no plateau
def test_fit_finds_the_labelled_compliance(respiraworks, capsys, test):
    f = respiraworks / CONTROL_TESTS / f"covent_pc_{test}.dat"
    code, out, err = run(capsys, "fit", str(f), "--json")
    assert code == 0, err
    d = json.loads(out)
    assert d["mode"] == "flow"
    from ventctl.io.respiraworks import COVENT_TESTS

    c_label = COVENT_TESTS[test]["C"]
    assert abs(d["params"]["C"] / c_label - 1) <= C_TOLERANCE, (d["params"], c_label)
