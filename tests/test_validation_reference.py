"""Issue 12's acceptance targets, judged on the independent reference simulator (ventctl.testing),
never on synth.py data.

At dt 5, 10 and 33 ms:

- each effect's own model recovers every parameter within 10 % (inertance, circuit compliance and a
  5 ms sensor delay included);
- the true model reaches <= 1.1x the noise floor (ventctl.identify.residuals.noise_floor of its residual);
- the single compartment on null recordings reaches <= 1.1x the floor at R5/C10 and R20/C20.

Where today's ventctl misses a target the test is marked ``xfail(strict=True)`` with the figure measured
on this suite: the target stays as it is, and the mark turns red (XPASS) when a fix reaches it, which is
how a fix is seen. The fits are shared by a module-scoped fixture (one fit per case).
"""

import numpy as np
import pytest

from ventctl.testing.suite import FLOOR_RATIO_TARGET, RECOVERY_TARGET_PCT, measure, simulate_cases, suite_cases, target_cases

TARGETS = target_cases()

#: misses measured today (flow joined linearly between samples, the exhalation onsets' join estimated
#: with the model, the flow's slope at the samples read with the recording's valve lag and exhale limb,
#: a sensor delay read along the flow's curves between samples, each breath's start estimated): worst
#: parameter error of the true model's fit
RECOVERY_MISSES = {
    "inertance I=0.03 R10C20 dt33": "I -67.9 %",
    "sensor_delay delay=0.005 R20C20 dt33": "delay +10.8 %",
}
#: true model's MAE / noise floor
TRUE_FLOOR_MISSES = {
    "inertance I=0.03 R10C20 dt33": "1.32x",
    "circuit_compliance Ct=3 R50C10 dt10": "1.12x",
    "circuit_compliance Ct=3 R50C10 dt33": "1.99x",
    "sensor_delay delay=0.005 R20C20 dt10": "1.11x",
}
#: single compartment's MAE / noise floor on null recordings
NULL_FLOOR_MISSES = {
    "null R5C10 dt33": "1.42x",
    "null R20C20 dt33": "1.12x",
}


def _params(names, misses, target):
    out = []
    for n in names:
        marks = ()
        if n in misses:
            marks = pytest.mark.xfail(strict=True, reason=f"issue 12: measured {misses[n]} vs target {target}")
        out.append(pytest.param(n, marks=marks, id=n))
    return out


@pytest.fixture(scope="module")
def measured():
    """ventctl's fits on every case a target names (no diagnosis: that is the bench's), by case name."""
    names = set(TARGETS["recovery"]) | set(TARGETS["true_floor"]) | set(TARGETS["null_floor"])
    cases = [c for c in suite_cases() if c.name in names]
    recs = simulate_cases(cases)
    return {c.name: measure(c, recs[c.name], run_diagnosis=False) for c in cases}


def test_the_targets_are_judged_on_reference_data(measured):
    # every case is the independent simulator's, labelled synthetic, and covers dt 5, 10 and 33 ms
    recs = simulate_cases([c for c in suite_cases() if c.name in measured])
    assert all(r.replay.meta.source.startswith("reference simulator (synthetic)") for r in recs.values())
    assert {round(1000 * m.dt) for m in measured.values()} == {5, 10, 33}
    assert not [m.error for m in measured.values() if m.error]


@pytest.mark.parametrize("name", _params(TARGETS["recovery"], RECOVERY_MISSES, f"{RECOVERY_TARGET_PCT:g} %"))
def test_own_model_recovers_every_parameter_within_10_percent(measured, name):
    m = measured[name]
    assert m.recovery and all(np.isfinite(v) for v in m.recovery.values())
    assert m.max_recovery <= RECOVERY_TARGET_PCT, m.recovery


@pytest.mark.parametrize("name", _params(TARGETS["true_floor"], TRUE_FLOOR_MISSES, f"{FLOOR_RATIO_TARGET:g}x"))
def test_true_model_reaches_the_noise_floor(measured, name):
    m = measured[name]
    assert m.true_ratio <= FLOOR_RATIO_TARGET, (m.true_mae, m.true_floor)


@pytest.mark.parametrize("name", _params(TARGETS["null_floor"], NULL_FLOOR_MISSES, f"{FLOOR_RATIO_TARGET:g}x"))
def test_single_compartment_reaches_the_noise_floor_on_nulls(measured, name):
    m = measured[name]
    assert m.sc_ratio <= FLOOR_RATIO_TARGET, (m.sc_mae, m.true_floor)
