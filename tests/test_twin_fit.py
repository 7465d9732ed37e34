"""``ventctl fit`` on the 2020-07-01 Control-Tests, whose flow the reader derives from the venturi dps
(real data: skipped when absent)."""

import json

import numpy as np

import pytest

from _cli import run

CONTROL_TESTS = "2020-07-01-Control-Tests-AIR"
#: relative error on the labelled compliance the issue accepts
C_TOLERANCE = 0.15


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


def _square_breaths(q_offset: float, n_breaths: int = 4, period_s: float = 3.0, dt: float = 0.01):
    """A synthetic replay (labelled synthetic): square PEEP 5 / PIP 25 breaths, a net flow of +0.5 L/s
    for 0.5 s then -0.5 L/s for 0.5 s each breath (in = out) plus a constant ``q_offset`` L/s."""
    from ventctl.replay import Replay, ReplayMeta

    t = np.arange(int(n_breaths * period_s / dt)) * dt
    ph = t % period_s
    u_out = (ph >= 1.0).astype(float)
    q = np.where(ph < 0.5, 0.5, np.where((ph >= 1.0) & (ph < 1.5), -0.5, 0.0)) + q_offset
    return Replay(time=t, pressure=np.where(u_out > 0, 5.0, 25.0), flow=q, u_out=u_out,
                  meta=ReplayMeta(dt=dt, PEEP=5.0, PIP=25.0, source="synthetic"))


def test_a_leak_may_not_draw_more_than_the_net_flow_loses():
    """The volume-balance rule of the twin's lung choice: a sealed circuit's net flow integrates to zero
    per breath, so a leak that draws tens of mL per breath is contradicted; the same leak is what a
    circuit losing that volume shows."""

    from ventctl.physics.lung import LungModel
    from ventctl.twin.model import LEAK_VOLUME_TOLERANCE_ML, _contradicted_leak, leak_volume, net_volume_lost

    sealed = _square_breaths(0.0)
    assert net_volume_lost(sealed) == pytest.approx(0.0, abs=1e-9)
    g = 0.01   # L/s/cmH2O: at 25 cmH2O for 1 s and 5 cmH2O for 2 s per breath, 0.35 L
    leaky = LungModel("single_compartment", ("leak",), {"R": 10.0, "C": 20.0, "P0": 5.0, "G": g})
    assert leak_volume(leaky, sealed) == pytest.approx(g * (25.0 * 1.0 + 5.0 * 2.0), rel=1e-6)
    q_peep = g * 5.0           # the end-expiratory flow a real leak of this size would show
    why = _contradicted_leak(leaky, 5.0, q_peep, sealed)
    assert why is not None and "350 mL" in why
    losing = _square_breaths(leak_volume(leaky, sealed) / 3.0)   # loses exactly that volume per breath
    assert net_volume_lost(losing) == pytest.approx(0.35, rel=1e-6)
    assert _contradicted_leak(leaky, 5.0, q_peep, losing) is None
    small = leaky.with_params(G=0.9 * LEAK_VOLUME_TOLERANCE_ML / 1000.0 / 35.0)   # within the tolerance
    assert _contradicted_leak(small, 5.0, small.rest_flow(5.0), sealed) is None
    assert _contradicted_leak(LungModel("single_compartment", (), {"R": 10.0, "C": 20.0}), 5.0, 0.0, sealed) is None
