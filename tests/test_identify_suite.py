"""The hidden-effect suite of issue 4: synthetic recordings (PI controller in the loop, sensor noise)
from a single compartment plus one hidden effect -- or none -- and ``diagnose`` must name it.

For every effect of the catalogue except inertance, and for "no effect": 5 recordings with different
seeds, (R, C) settings and effect parameter values, flow-driven; plus 5 command-driven recordings
without a flow column for viscoelastic and rohrer_resistance. Targets: the right effect in >= 90 %
(viscoelastic and parallel_two_compartment count as the same answer), "none" on >= 90 % of the
no-effect recordings, and after adopting the effect (``--add``: ``fit(base + effect)``) the MAE falls
by >= 50 % and ends within 1.5x the noise floor.
"""

import numpy as np
import pytest

from ventctl.identify.diagnose import diagnose, same_answer
from ventctl.synth import SynthConfig, synthesize

SETTINGS = [(5, 20), (20, 10), (20, 50), (50, 20), (20, 20)]
#: command-driven: the valve's flow into a high resistance is slow, and tissue relaxation hides behind it
SETTINGS_COMMAND = [(5, 20), (20, 10), (5, 50), (20, 20), (5, 10)]
DT = 0.01          # s, as the RespiraWorks recordings (flow-driven)
DT_COMMAND = 0.02  # s, command-driven recordings (every candidate is a nonlinear fit there)
BREATHS = 6        # short recordings keep the suite fast
NOISE = 0.1        # cmH2O pressure sensor noise
FLOW_NOISE = 0.002  # L/s


def effect_values(effect: str, R: float, C: float, rng) -> dict:
    """Random, clearly visible parameter values of ``effect`` on a lung (R, C) (user units)."""
    E1 = 1000.0 / C
    if effect == "rohrer_resistance":
        return {"K1": rng.uniform(0.2, 0.5) * R, "K2": rng.uniform(0.5, 1.0) * R}
    if effect == "nonlinear_elastance":
        return {"E2": rng.uniform(0.02, 0.04) * E1 * E1}
    if effect == "viscoelastic":
        c2, tau = rng.uniform(0.6, 1.0) * C, rng.uniform(0.3, 0.8)
        return {"C2": c2, "R2": tau * (C + c2) / (C * c2) * 1000.0}
    if effect == "circuit_compliance":
        return {"Ct": rng.uniform(1.5, 4.0)}
    if effect == "leak":
        return {"G": rng.uniform(0.005, 0.015)}
    if effect == "sensor_delay":
        return {"delay": rng.uniform(0.03, 0.08)}
    return {}


def recording(effect: str, i: int, with_flow: bool = True):
    R, C = (SETTINGS if with_flow else SETTINGS_COMMAND)[i % len(SETTINGS)]
    rng = np.random.default_rng(1000 + 37 * i + len(effect))
    effects = () if effect == "none" else (effect,)
    cfg = SynthConfig(R=R, C=C, dt=DT if with_flow else DT_COMMAND, breaths=BREATHS, effects=effects,
                      effect_params=effect_values(effect, R, C, rng), seed=200 + i + 10 * len(effect),
                      pressure_noise=NOISE, flow_noise=FLOW_NOISE, with_flow=with_flow)
    return synthesize(cfg)


FLOW_EFFECTS = ["rohrer_resistance", "nonlinear_elastance", "viscoelastic", "circuit_compliance", "leak",
                "sensor_delay"]
COMMAND_EFFECTS = ["viscoelastic", "rohrer_resistance"]
N_EACH = 5


def _run(effect, with_flow):
    out = []
    for i in range(N_EACH):
        r = recording(effect, i, with_flow)
        d = diagnose("single_compartment", r)
        row = {"recommended": d.recommended, "baseline": d.baseline.mae, "floor": d.noise_floor}
        if effect != "none":
            # --add EFFECT is fit(base + effect): diagnose has just done exactly that refit
            after = d.candidate(effect).fit
            row["after"] = after.mae
            row["fall"] = 1.0 - after.mae / d.baseline.mae
        out.append(row)
    return out


@pytest.fixture(scope="module")
def suite():
    res = {("flow", e): _run(e, True) for e in FLOW_EFFECTS + ["none"]}
    res.update({("command", e): _run(e, False) for e in COMMAND_EFFECTS})
    return res


def test_the_right_effect_is_recommended_in_90_percent(suite):
    rows = [(e, r) for (m, e), rs in suite.items() if e != "none" for r in rs]
    hits = [same_answer(r["recommended"], e) for e, r in rows]
    assert len(rows) == N_EACH * (len(FLOW_EFFECTS) + len(COMMAND_EFFECTS))
    misses = [(e, r["recommended"]) for (e, r), h in zip(rows, hits) if not h]
    assert np.mean(hits) >= 0.9, misses


def test_none_on_90_percent_of_the_no_effect_recordings(suite):
    rows = suite[("flow", "none")]
    assert np.mean([r["recommended"] == "none" for r in rows]) >= 0.9, rows


@pytest.mark.parametrize("key", [("flow", e) for e in FLOW_EFFECTS] + [("command", e) for e in COMMAND_EFFECTS])
def test_adding_the_effect_halves_the_error_down_to_the_noise_floor(suite, key):
    for r in suite[key]:
        assert r["fall"] >= 0.5, (key, r)
        assert r["after"] <= 1.5 * r["floor"], (key, r)


def test_the_noise_floor_estimate_matches_the_sensor_noise(suite):
    # white Gaussian noise of sd 0.1 cmH2O has MAE 0.08; the flow noise adds R x 0.002 L/s in quadrature
    for r in suite[("flow", "none")]:
        assert 0.07 <= r["floor"] <= 0.13, r
