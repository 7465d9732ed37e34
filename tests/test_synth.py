"""Synthetic recordings with hidden effects (issue 3 item 6) and the bundled data set."""

import filecmp

import numpy as np
import pytest

from ventctl.cli import main
from ventctl.datapaths import BUNDLED_DATA
from ventctl.identify.fit import fit
from ventctl.io import read_replay
from ventctl.synth import BUNDLED_EFFECTS, SynthConfig, bundled_configs, synthesize


def test_bundled_set_is_reproduced_byte_for_byte_and_small(tmp_path):
    with pytest.raises(SystemExit) as e:
        main(["synth", "--bundled", str(tmp_path)])
    assert e.value.code == 0
    names = [n for n, _ in bundled_configs()]
    assert len(names) == 9
    for n in names:
        assert filecmp.cmp(tmp_path / n, BUNDLED_DATA / n, shallow=False), n
    assert sum((BUNDLED_DATA / n).stat().st_size for n in names) < 2_000_000


def test_bundled_synthetic_files_say_synthetic_and_list_their_planted_effects():
    """Nobody can take them for recordings: own folder, synth_ names, a SYNTHETIC header naming the effects."""
    for name, cfg in bundled_configs():
        assert name.startswith("synthetic/synth_R") and "quicklung" not in name
        r = read_replay(BUNDLED_DATA / name)
        assert r.meta.source.startswith("SYNTHETIC")
        assert r.meta.extra["synthetic"] == "true"
        planted = r.meta.extra["planted_effects"]
        assert [e for e in BUNDLED_EFFECTS if e in planted] == list(BUNDLED_EFFECTS)
    assert not list(BUNDLED_DATA.glob("quicklung_*.csv"))


def test_bundled_synthetic_and_real_data_sit_in_separate_folders():
    """A spec's `bundled/synthetic/` never reads a real recording, `bundled/respiraworks/` never a synthetic one."""
    from ventctl.io import read_replays
    synth = read_replays(BUNDLED_DATA / "synthetic")
    real = read_replays(BUNDLED_DATA / "respiraworks")
    assert len(synth) == 9 and all(r.meta.extra.get("synthetic") == "true" for r in synth)
    assert len(real) == 3 and all(r.format == "respiraworks" and not r.meta.source.startswith("SYNTHETIC")
                                  for r in real)


def test_bundled_replays_carry_an_orifice_and_tubing_compliance():
    """The single compartment misses them; the model with both effects recovers the reference lung."""
    name, cfg = bundled_configs()[4]          # R20 C20
    r = read_replay(BUNDLED_DATA / name)
    truth = cfg.lung()
    plain = fit("single_compartment", r)
    full = fit("single_compartment+rohrer_resistance+circuit_compliance", r)
    assert full.mae < 0.5 * plain.mae
    for k in ("C", "K1", "K2", "Ct"):
        assert full.params[k] == pytest.approx(truth.params[k], rel=0.15), k


def test_hidden_effect_changes_the_recording_and_is_recovered():
    base = SynthConfig(R=20, C=20, dt=0.01, breaths=4, seed=3)
    with_leak = SynthConfig(R=20, C=20, dt=0.01, breaths=4, seed=3, effects=("leak",), effect_params={"G": 0.01})
    a, b = synthesize(base), synthesize(with_leak)
    assert not np.allclose(a.pressure, b.pressure)
    assert fit("single_compartment+leak", b).params["G"] == pytest.approx(0.01, rel=0.15)


def test_no_flow_recording_is_command_driven():
    r = synthesize(SynthConfig(R=20, C=20, breaths=3, seed=3, effects=("viscoelastic",), with_flow=False))
    assert r.flow is None and r.mode == "command"
