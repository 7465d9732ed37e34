"""The fit's fast path: forward sensitivities of the compiled sample step equal CasADi's algorithmic
differentiation of the plain RK4 rollout, compiled equals the CasADi VM, and the on-disk cache of
compiled functions is used and falls back safely."""

import numpy as np
import pytest

from ventctl import casadi_store
from ventctl.identify import nonlinear
from ventctl.identify.fit import fit
from ventctl.physics.lung import LungModel, flow_slope
from ventctl.sim import rk4
from ventctl.synth import SynthConfig, synthesize

ca = pytest.importorskip("casadi")

DT = 0.01


def reference_rollout(model, mode, n_sub, x0, inputs):
    """``(y, dy/dp, dy/dx0)`` by CasADi's AD of the whole rollout of the model's own RK4 step."""
    nb, nt = inputs[0].shape
    step = rk4.rk4_step(model.base.name, model.effect_names, mode, DT, n_sub)
    nx, npar = step.size1_in(0), step.size1_in(step.n_in() - 1)
    sim = step.mapaccum(nt).map(nb)
    X0, P, S = ca.MX.sym("x0", nx, nb), ca.MX.sym("p", npar), ca.MX.sym("s", nx)
    U = [ca.MX.sym(f"u{i}", 1, nb * nt) for i in range(step.n_in() - 2)]
    _, y = sim(X0 + ca.repmat(S, 1, nb), *U, P)
    yv = ca.reshape(y, nb * nt, 1)
    F = ca.Function("ref", [X0, *U, P, S], [y, ca.jacobian(yv, P), ca.jacobian(yv, S)])
    y, jp, jx = F(x0.T, *[u.reshape(1, -1) for u in inputs], model.param_vector(), np.zeros(nx))
    return (np.asarray(y).reshape(nb, nt), np.asarray(jp).reshape(nb, nt, -1), np.asarray(jx).reshape(nb, nt, nx))


def batch(model, mode, nb=3, nt=60, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(nb * nt) * DT
    q = (0.6 * np.sin(2 * np.pi * t / 1.5) + 0.05 * rng.standard_normal(t.size)).reshape(nb, nt)
    qd = np.gradient(q, DT, axis=1)
    x0 = np.tile(model.state_at_pressure(5.0), (nb, 1))
    if mode == "flow":   # the flow joined linearly between samples (the fold carries its ramp)
        return x0, [q, qd, flow_slope(q, DT, "linear", axis=1)]
    g = np.where(np.arange(nt) > nt // 2, 0.2, 0.0)[None, :].repeat(nb, 0)
    return x0, [np.abs(q), g, np.full_like(q, 5.0), qd]


CASES = [("single_compartment+viscoelastic", "flow", 4), ("single_compartment+orifice_leak", "flow", 1),
         ("single_compartment+nonlinear_elastance", "flow", 2),
         ("single_compartment+circuit_compliance", "command", 2),
         ("single_compartment+inertance+circuit_compliance", "command_continuous", 3),
         ("single_compartment+rohrer_resistance+leak", "command", 1)]


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


@pytest.mark.parametrize("chain,mode,n_sub", CASES)
def test_sensitivities_equal_ad_of_the_rollout(chain, mode, n_sub):
    """The chain rule through the discrete rollout is exact: the forward sensitivities of the sample step
    give CasADi's Jacobian of the whole rollout, nonlinear models and both command modes included."""
    m = LungModel.from_chain(chain)
    x0, inputs = batch(m, mode)
    y0, jp0, jx0 = reference_rollout(m, mode, n_sub, x0, inputs)
    y, jp, jx = nonlinear.simulate_with_jacobian(m, mode, DT, n_sub, x0, inputs, exact=False)
    assert _rel(y, y0) < 1e-12
    assert _rel(jp, jp0) < 1e-9 and _rel(jx, jx0) < 1e-9
    assert _rel(nonlinear.simulate(m, mode, DT, n_sub, x0, inputs, exact=False), y0) < 1e-12


@pytest.mark.parametrize("chain,mode", [("single_compartment+rohrer_resistance+nonlinear_elastance", "flow"),
                                        ("single_compartment+orifice_leak", "flow"),
                                        ("single_compartment+rohrer_resistance+orifice_leak", "command")])
def test_sensitivities_match_finite_differences(chain, mode):
    """An independent check of the derivative: central differences of the plain rollout. The orifice
    leak's node pressure is solved by Newton iterations whose derivative is taken from the root (the
    implicit-function derivative), not through the iterations: the differences check that too."""
    m = LungModel.from_chain(chain, {"Go": 0.03} if "orifice" in chain else None)
    x0, inputs = batch(m, mode)
    _, jp, _ = nonlinear.simulate_with_jacobian(m, mode, DT, 2, x0, inputs, exact=False)
    for k, name in enumerate(m.params):
        if name == "P0":
            continue
        v = m.params[name]
        h = 1e-6 * max(abs(v), 1e-3)
        scale = m.param_vector()[k] / v if v else 1.0
        up = nonlinear.simulate(m.with_params(**{name: v + h}), mode, DT, 2, x0, inputs, exact=False)
        dn = nonlinear.simulate(m.with_params(**{name: v - h}), mode, DT, 2, x0, inputs, exact=False)
        fd = (up - dn) / (2 * h) / scale
        assert np.allclose(jp[..., k], fd, rtol=1e-5, atol=1e-6 * np.max(np.abs(fd)) + 1e-12), name


@pytest.fixture
def fresh_compile(tmp_path, monkeypatch):
    """An empty compile cache and no function built yet in this process."""
    monkeypatch.setenv(casadi_store.COMPILE_CACHE_ENV, str(tmp_path))

    def clear():
        for f in (nonlinear._step, nonlinear.rollout, rk4._compiler):
            f.cache_clear()
    clear()
    yield tmp_path
    clear()


def test_compiled_fit_equals_the_vm_fit(fresh_compile, monkeypatch):
    """A cold compile (empty cache) gives the same fit as CasADi's VM on a nonlinear model, to 1e-6
    relative; the warm run loads the library without compiling again."""
    r = synthesize(SynthConfig(R=15, C=25, dt=0.01, rr=20, breaths=3, seed=3, effects=("rohrer_resistance",),
                               flow_noise=0.002))
    model = "single_compartment+rohrer_resistance+leak"     # not affine: the compiled RK4 path
    fast = fit(model, r)
    libs = sorted(fresh_compile.glob("*.so"))
    assert libs, "the cold run compiled nothing"
    stamps = [p.stat().st_mtime_ns for p in libs]
    nonlinear._step.cache_clear()
    nonlinear.rollout.cache_clear()
    warm = fit(model, r)
    assert [p.stat().st_mtime_ns for p in sorted(fresh_compile.glob("*.so"))] == stamps
    monkeypatch.setenv(casadi_store.COMPILE_ENV, "0")
    nonlinear._step.cache_clear()
    nonlinear.rollout.cache_clear()
    vm = fit(model, r)
    assert fast.stage == vm.stage == "nonlinear"
    for n, v in vm.params.items():
        assert fast.params[n] == pytest.approx(v, rel=1e-6, abs=1e-9), n
        assert warm.params[n] == pytest.approx(v, rel=1e-6, abs=1e-9), n
    assert fast.mae == pytest.approx(vm.mae, rel=1e-6)


def test_no_compiler_falls_back_to_the_vm(fresh_compile, monkeypatch):
    monkeypatch.setenv("CC", str(fresh_compile / "no-such-compiler"))
    f = nonlinear.sample_step("single_compartment", ("leak",), "flow", DT, 1, True)
    assert rk4.compiled(f) is f
    assert not list(fresh_compile.glob("*.so"))


def test_compiled_function_evaluates_like_the_original(fresh_compile):
    f = nonlinear.sample_step("single_compartment", ("rohrer_resistance",), "flow", DT, 3, False)
    g = rk4.compiled(f)
    assert g is not f and g.class_name() == "External"
    args = [np.array([0.1]), 0.4, 1.0, 2.5, LungModel.from_chain("single_compartment+rohrer_resistance").param_vector()]
    for a, b in zip(f(*args), g(*args)):
        assert np.allclose(np.asarray(a), np.asarray(b), rtol=1e-14, atol=0)


def test_cached_step_loads_without_being_built(fresh_compile, monkeypatch):
    """Once compiled, a step is found by what it is built from: a process that has not built it loads the
    library without tracing its sensitivities (sample_step is not called) and evaluates the same."""
    m = LungModel.from_chain("single_compartment+rohrer_resistance+leak")
    x0, inputs = batch(m, "flow")
    first = nonlinear.simulate_with_jacobian(m, "flow", DT, 2, x0, inputs)
    assert len(list(fresh_compile.glob("*.so"))) == 1
    nonlinear._step.cache_clear()
    nonlinear.rollout.cache_clear()

    def no_build(*a, **k):
        raise AssertionError("the step was built again")
    monkeypatch.setattr(nonlinear, "sample_step", no_build)
    again = nonlinear.simulate_with_jacobian(m, "flow", DT, 2, x0, inputs)
    for a, b in zip(first, again):
        assert np.array_equal(a, b)
    # another period is another function: built (and refused here)
    with pytest.raises(AssertionError, match="built again"):
        nonlinear.simulate_with_jacobian(m, "flow", 2 * DT, 2, x0, inputs)


def test_fit_runs_blas_on_one_thread_and_restores_it(monkeypatch):
    """A fit's linear algebra is a few states wide: BLAS runs on FIT_BLAS_THREADS threads inside it
    (numpy's and scipy's OpenBLAS both), and the caller's setting is back afterwards."""
    threadpoolctl = pytest.importorskip("threadpoolctl")
    import ventctl.identify.fit as fitmod

    def blas():
        return {i["filepath"]: i["num_threads"] for i in threadpoolctl.threadpool_info() if i["user_api"] == "blas"}
    seen = []
    orig = fitmod.simulate_with_jacobian

    def spy(*a, **k):
        seen.append(blas())
        return orig(*a, **k)
    monkeypatch.setattr(fitmod, "simulate_with_jacobian", spy)
    r = synthesize(SynthConfig(R=15, C=25, dt=0.01, rr=20, breaths=3, seed=3, flow_noise=0.002))
    before = blas()
    fit("single_compartment+leak", r)
    assert seen and all(set(d.values()) == {fitmod.FIT_BLAS_THREADS} for d in seen), seen
    assert len(seen[0]) == len(before) >= 1
    assert blas() == before
