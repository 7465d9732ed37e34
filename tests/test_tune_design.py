"""``ventctl tune`` through the design pipeline: an MPC, a fitted lung with effects."""

import json

import pytest

from ventctl.cli import main
from ventctl.datapaths import PROJECT_ROOT


def _run(args, capsys):
    with pytest.raises(SystemExit) as ex:
        main(args)
    out = capsys.readouterr()
    return ex.value.code, out.out


def test_tune_mpc_from_R_C(capsys):
    code, out = _run(["tune", "--R", "20", "--C", "20", "--method", "mpc", "--json"], capsys)
    d = json.loads(out)
    assert code == 0
    assert {"method", "gains", "margins", "metrics"} <= set(d) and d["method"] == "mpc"
    assert d["metrics"]["stable"] and d["metrics"]["overshoot"] < 5.0   # the MPC knows the step ahead


def test_tune_spec_with_fitted_lung_reports_full_plant_margins(capsys):
    code, out = _run(["tune", str(PROJECT_ROOT / "designs" / "quicklung_R20_C20_pid.yaml"), "--json"], capsys)
    d = json.loads(out)
    assert code == 0
    assert d["lung"] == "single_compartment+rohrer_resistance+circuit_compliance"
    assert all(m["stable"] for m in d["operating_points"].values())
    assert d["margins"]["stable"] and d["margins"]["operating_point_pct"] == 40.0
    # the whole plant at each operating point: the Rohrer resistance at the flow it carries there
    assert d["plant"]["R_eff"] > d["params"]["K1"]
    assert d["gains"]["kp"] > 0 and d["metrics"]["stable"]
