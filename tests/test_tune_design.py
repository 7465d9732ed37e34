"""``ventctl tune`` through the design pipeline: an MPC, a fitted lung with effects."""

import json

import numpy as np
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


def test_bode_margins_differ_by_operating_point(tmp_path, capsys):
    """Issue 11: with circuit compliance + Rohrer the plant is linearised at each point's own airway
    flow, so the effective R and the margins differ from point to point (main printed one PM for all)."""
    spec = tmp_path / "rohrer.yaml"
    spec.write_text("""\
name: rohrer + circuit
lung:
  model: single_compartment+rohrer_resistance+circuit_compliance
  params: {C: 20, P0: 5, K1: 8, K2: 25, Ct: 1}
operating_points: [35, 40, 45]
target: {peep: 5, pip: [15, 25, 35], breaths: 1}
controller: {type: pid, gains: {kp: 0.47, ki: 5.0}, feedforward: true}
""")
    code, out = _run(["bode", str(spec), "--out", str(tmp_path / "b.png")], capsys)
    assert code in (0, None)
    lines = [ln for ln in out.splitlines() if ln.startswith("u_in")]
    assert len(lines) == 3
    pms = [float(ln.split("PM ")[1].split(" deg")[0]) for ln in lines]
    reff = [float(ln.split("R_eff ")[1].split(" ")[0]) for ln in lines]
    assert np.all(np.diff(reff) > 5.0)            # K1 + 2 K2 |Q_aw| grows with the valve flow
    assert np.all(np.diff(pms) < -3.0)            # more feed-through at higher flow: less phase margin
    assert (tmp_path / "b.png").stat().st_size > 1000
