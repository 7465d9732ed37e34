"""The thesis criterion (issue 12): ``fit(..., criterion="thesis")`` starts every breath in the model's
physical state at its first measured sample and minimises that free run, so what it minimises is the
thesis's open-loop test (``mae_thesis``); it recovers R and C on the independent reference simulator,
and on real recordings it is no worse than the thesis's 20 x 20 (R, C) grid by the same criterion."""

import json
from pathlib import Path

import numpy as np
import pytest

from bench.bench_thesis import grid_best
from ventctl.cli import main
from ventctl.errors import FitError
from ventctl.identify.fit import fit, thesis_mae
from ventctl.io import read_replay
from ventctl.sim.openloop import simulate_flow_driven
from ventctl.testing.reference import Config, Lung, Protocol, simulate

ROOT = Path(__file__).resolve().parent.parent
BUNDLED = ROOT / "data" / "respiraworks" / "2020-06-21-RunForRecord2-AIR" / "covent_pc_4.dat"


@pytest.fixture(scope="module")
def null_r20c20():
    """A reference-simulator null recording (SYNTHETIC): R20/C20, no effect, breaths not all at rest."""
    return simulate(Config(lung=Lung(R=20, C=20), protocol=Protocol(dt=0.01, duration=15.0), seed=3))


@pytest.mark.parametrize("R, C", [(20, 20), (50, 10)])
def test_thesis_fit_recovers_r_and_c_on_reference_null(R, C, null_r20c20):
    rec = null_r20c20 if (R, C) == (20, 20) else simulate(
        Config(lung=Lung(R=R, C=C), protocol=Protocol(dt=0.01, duration=15.0), seed=4))
    res = fit("single_compartment", rec.replay, criterion="thesis")
    assert res.criterion == "thesis" and res.stage == "nonlinear"
    assert res.params["R"] == pytest.approx(R, rel=0.10)
    assert res.params["C"] == pytest.approx(C, rel=0.10)


def test_thesis_fit_minimises_the_free_run_from_the_first_sample(null_r20c20):
    """The fit's own prediction is the open-loop simulator's free run (same start state, no offsets):
    its MAE is mae_thesis; an offsets fit reports the same free run's MAE (each with the exhalation
    onsets' join it estimated)."""
    r = null_r20c20.replay
    th = fit("single_compartment", r, criterion="thesis")
    free_run = simulate_flow_driven(th.model, r, onset_weight=th.onset_weight)
    assert np.max(np.abs(th.prediction - free_run.pressure)) < 1e-3  # cmH2O (RK4 vs exact zoh)
    assert th.mae == pytest.approx(th.mae_thesis, rel=1e-3)
    assert th.n_params == len(th.free) + 1  # no per-breath offsets; the onset weight
    off = fit("single_compartment", r)
    assert off.mae_thesis == pytest.approx(thesis_mae(off.model, r, onset_weight=off.onset_weight))
    # a nonlinear chain nests the single compartment: no worse on the criterion it minimises
    ch = fit("single_compartment+rohrer_resistance", r, criterion="thesis")
    assert ch.mae == pytest.approx(ch.mae_thesis, rel=1e-3)
    assert ch.mae_thesis <= th.mae_thesis * 1.001


def test_unknown_criterion_is_a_fit_error(null_r20c20):
    with pytest.raises(FitError, match="criterion must be one of offsets, thesis"):
        fit("single_compartment", null_r20c20.replay, criterion="l1")


@pytest.mark.parametrize("folder, name", [("2020-06-21-RunForRecord2-AIR", "covent_pc_2.dat"),
                                          ("2020-07-31-UFlow-Performance", "covent_pc_6.dat")])
def test_real_thesis_fit_no_worse_than_the_grid(respiraworks, folder, name):
    """On the real recordings where the grid comes closest (RunForRecord2 test 2: R20/C50; UFlow test 6:
    R50/C20) the thesis-criterion fit beats the 20 x 20 grid's best by the same free run, and the
    offsets fit's free run."""
    replay = read_replay(respiraworks / folder / name)
    g_mae, g_R, g_C = grid_best(replay)
    res = fit("single_compartment", replay, criterion="thesis")
    assert res.mae_thesis <= g_mae, (res.params, g_R, g_C)
    assert res.mae_thesis < fit("single_compartment", replay).mae_thesis


def _cli(argv, capsys):
    with pytest.raises(SystemExit) as e:
        main(argv)
    out, err = capsys.readouterr()
    return e.value.code, out, err


def test_cli_fit_criterion(capsys):
    code, out, err = _cli(["fit", str(BUNDLED), "--criterion", "thesis", "--json"], capsys)
    assert code == 0, err
    d = json.loads(out)
    assert d["criterion"] == "thesis" and d["mae"] == pytest.approx(d["mae_thesis"], rel=1e-3)
    code, out, err = _cli(["fit", str(BUNDLED), "--json"], capsys)
    d = json.loads(out)
    assert d["criterion"] == "offsets" and d["mae_thesis"] > d["mae"]  # the offsets absorb model error
    code, out, err = _cli(["fit", str(BUNDLED)], capsys)
    assert code == 0 and "MAE thesis" in out


@pytest.mark.parametrize("command", ["fit", "diagnose"])
def test_cli_bad_criterion_is_one_line_exit_2(command, capsys):
    code, out, err = _cli([command, str(BUNDLED), "--criterion", "l1"], capsys)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and "--criterion" in err and "offsets" in err and "thesis" in err, err


@pytest.mark.parametrize("folder, name", [("2020-06-21-RunForRecord2-AIR", "covent_pc_4.dat"),
                                          ("2020-07-31-UFlow-Performance", "covent_pc_6.dat")])
def test_real_circuit_compliance_free_run_nests_the_single_compartment(respiraworks, folder, name):
    """A circuit compliance nests the single compartment on the free run too: its node starts with the
    flow before each breath in the airway (these breaths start mid-flow), so the thesis-criterion fit
    is no worse than its base (started with no airway flow it was 2.8x and 6.4x worse)."""
    replay = read_replay(respiraworks / folder / name)
    base = fit("single_compartment", replay, criterion="thesis")
    cc = fit("single_compartment+circuit_compliance", replay, criterion="thesis")
    assert cc.mae_thesis <= base.mae_thesis * 1.001
