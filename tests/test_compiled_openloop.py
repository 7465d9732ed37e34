"""The compiled command-driven replay (ventctl.sim.compiled) gives the numpy path's pressures and errors
and python-control's forced_response of the exact phase systems, to 1e-9."""

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

import ventctl.sim.compiled as vc
from ventctl.metrics import prediction_errors
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.physics.valve import TableValve, TanhValve
from ventctl.replay import Replay, ReplayMeta
from ventctl.sim.openloop import simulate_command_driven
from ventctl.sim.plant import command_phase_systems

DT, PEEP, R_EX = 0.03, 5.0, 5.0
TOL = 1e-9


def _replay(lengths, insp, seed=0, u_hi=100.0, pressure=None):
    """Breaths of the given lengths, inspiration first (``insp`` samples each), commands 0..u_hi % (the
    tanh valve is closed below 25 % and saturated above 53.4 %: both ends are covered)."""
    rng = np.random.default_rng(seed)
    n = int(sum(lengths))
    bid = np.repeat(np.arange(len(lengths)), lengths)
    step = np.concatenate([np.arange(m) for m in lengths])
    is_insp = step < insp
    u_in = np.where(is_insp, rng.uniform(0.0, u_hi, n), 0.0)
    p = rng.uniform(4.0, 30.0, n) if pressure is None else pressure
    return Replay(time=np.arange(n) * DT, pressure=p, meta=ReplayMeta(dt=DT, PEEP=PEEP), u_in=u_in,
                  u_out=(~is_insp).astype(float), breath_id=bid)


def _both(monkeypatch, lung, replay, compiled=True, **kw):
    """(compiled, numpy path) results; checks that the compiled path ran (or, ``compiled=False``, declined)."""
    ran = []
    real = vc.command_replay
    monkeypatch.setattr(vc, "command_replay", lambda *a: ran.append(real(*a)) or ran[-1])
    monkeypatch.setattr(vc, "worth_compiling", lambda n: True)
    fast = simulate_command_driven(lung, replay, **kw)
    assert len(ran) == 1 and (ran[0] is not None) == compiled
    monkeypatch.setattr(vc, "worth_compiling", lambda n: False)
    ref = simulate_command_driven(lung, replay, **kw)
    return fast, ref


def _assert_same(fast, ref):
    np.testing.assert_allclose(fast.pressure, ref.pressure, rtol=0, atol=TOL)
    assert fast.mae == pytest.approx(ref.mae, abs=TOL)
    assert fast.mae_inspiration == pytest.approx(ref.mae_inspiration, abs=TOL)
    np.testing.assert_allclose(fast.breath_mae, ref.breath_mae, rtol=0, atol=TOL)


VISCO = LungModel("viscoelastic", (), {"R": 10.0, "C": 30.0, "P0": 5.0, "R2": 15.0, "C2": 20.0})
LEAKY = LungModel("single_compartment", ("leak",), {"R": 15.0, "C": 25.0, "P0": 5.0, "G": 0.02})
DELAYED = LungModel("single_compartment", ("sensor_delay",), {"R": 20.0, "C": 20.0, "P0": 5.0, "delay": 0.05})


@pytest.mark.parametrize("lung", [SingleCompartment(R=20, C=20, P0=5.0), VISCO, LEAKY, DELAYED],
                         ids=["single", "viscoelastic", "leak", "fractional_delay"])
@pytest.mark.parametrize("reset", ["breath", "none"])
def test_compiled_replay_equals_numpy_path(monkeypatch, lung, reset):
    replay = _replay([80, 61, 95, 80, 7], insp=30)     # ragged breaths, a short last one
    fast, ref = _both(monkeypatch, lung, replay, valve=TanhValve(), reset=reset)
    assert fast.pressure.flags.c_contiguous and fast.pressure.shape == (len(replay),)
    _assert_same(fast, ref)


def test_compiled_replay_other_valve_uses_its_flow(monkeypatch):
    valve = TableValve(np.array([0.0, 20.0, 60.0, 100.0]), np.array([0.1, 0.3, 0.6, 0.9]),
                       np.array([0.05, 0.25, 0.55, 0.85]))           # hysteresis over the whole record
    fast, ref = _both(monkeypatch, SingleCompartment(R=10, C=30, P0=5.0), _replay([80] * 6, insp=25), valve=valve)
    _assert_same(fast, ref)


def test_fractional_u_out_takes_the_general_path(monkeypatch):
    replay = _replay([80] * 4, insp=30)
    u_out = replay.u_out.copy()
    u_out[40:60] = 0.5                                  # a half-open limb: not one of the two phases
    replay = Replay(time=replay.time, pressure=replay.pressure, meta=replay.meta, u_in=replay.u_in, u_out=u_out,
                    breath_id=replay.breath_id)
    fast, ref = _both(monkeypatch, SingleCompartment(R=20, C=20, P0=5.0), replay, compiled=False)
    _assert_same(fast, ref)


def test_compiled_scores_are_prediction_errors(monkeypatch):
    lung = SingleCompartment(R=20, C=20, P0=5.0)
    replay = _replay([80, 70, 90], insp=30, seed=3)
    monkeypatch.setattr(vc, "worth_compiling", lambda n: True)
    res = simulate_command_driven(lung, replay)
    e = prediction_errors(replay, res.pressure)
    assert res.mae == pytest.approx(e["mae"], abs=1e-12)
    assert res.mae_inspiration == pytest.approx(e["mae_inspiration"], abs=1e-12)
    np.testing.assert_allclose(res.breath_mae, e["breath_mae"], atol=1e-12)


def test_compiled_replay_equals_forced_response_of_the_phase_systems(monkeypatch):
    """python-control's forced_response of the two exact phase systems, breath by breath (inspiration
    from the state that reads the first measured pressure, expiration from where inspiration ended)."""
    import control

    lung, valve = VISCO, TanhValve()
    replay = _replay([80, 66, 90], insp=28, seed=5)
    monkeypatch.setattr(vc, "worth_compiling", lambda n: True)
    res = simulate_command_driven(lung, replay, valve=valve, r_exhale=R_EX)
    systems = command_phase_systems(lung, DT, PEEP, R_EX, "held")
    qv = valve.flow(replay.u_in)
    for br in replay.breaths():
        a, b = br.start, br.stop
        x = lung.state_at_output(replay.pressure[a], qv[a])
        p_ref = []
        for ph, (i, j) in ((0, (a, a + 28)), (1, (a + 28, b))):
            u = np.vstack([qv[i:j], np.ones(j - i)])
            r = control.forced_response(systems[ph], T=np.arange(j - i) * DT, U=u, X0=x, return_x=True)
            p_ref.append(np.asarray(r.outputs).ravel() + lung.P0)
            # the state after the phase's last sample
            x = np.asarray(systems[ph].A) @ r.states[:, -1] + np.asarray(systems[ph].B) @ u[:, -1]
        np.testing.assert_allclose(res.pressure[a:b], np.concatenate(p_ref), rtol=0, atol=TOL)


def test_saturated_valve_gives_the_analytic_ramp(monkeypatch):
    """Valve saturated (u 100 %) into a closed single compartment: p = p0 + R q_max + q_max t / C."""
    lung, valve = SingleCompartment(R=20, C=20, P0=5.0), TanhValve()
    n = 40
    replay = Replay(time=np.arange(n) * DT, pressure=np.full(n, 5.0) + valve.q_max * 20.0,
                    meta=ReplayMeta(dt=DT, PEEP=PEEP), u_in=np.full(n, 100.0), u_out=np.zeros(n),
                    breath_id=np.zeros(n, int))
    monkeypatch.setattr(vc, "worth_compiling", lambda n: True)
    p = simulate_command_driven(lung, replay, valve=valve).pressure
    expected = 5.0 + 20.0 * valve.q_max + valve.q_max * np.arange(n) * DT / lung.C_L
    np.testing.assert_allclose(p, expected, rtol=0, atol=1e-9)


@settings(max_examples=25, deadline=None)
@given(R=st.floats(2.0, 40.0), C=st.floats(5.0, 80.0), insp=st.integers(1, 60), u_hi=st.floats(1.0, 100.0),
       r_ex=st.floats(0.5, 20.0), seed=st.integers(0, 1000))
def test_compiled_replay_equals_numpy_path_hypothesis(R, C, insp, u_hi, r_ex, seed):
    lung = SingleCompartment(R=R, C=C, P0=PEEP)
    replay = _replay([70, 80, 65], insp=insp, seed=seed, u_hi=u_hi)
    keep = vc.worth_compiling
    try:
        vc.worth_compiling = lambda n: True
        fast = simulate_command_driven(lung, replay, r_exhale=r_ex)
        vc.worth_compiling = lambda n: False
        ref = simulate_command_driven(lung, replay, r_exhale=r_ex)
    finally:
        vc.worth_compiling = keep
    _assert_same(fast, ref)


def test_worth_compiling_threshold():
    assert not vc.worth_compiling(0)
    assert vc.worth_compiling(vc.MIN_COMPILED_SAMPLES)
