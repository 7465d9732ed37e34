"""The fit's exact path for affine flow-driven structures (ventctl.identify.nonlinear): the pressure and
its parameter and initial-state derivatives equal the RK4 rollout in the limit of small sub-steps
(fourth-order convergence), the zero-order hold equals python-control's c2d, the lifted response equals
the plain recursion, and the structures that are not affine are refused (they keep the RK4 path)."""

import numpy as np
import pytest

from ventctl.identify import nonlinear
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, flow_slope
from ventctl.sim.exact import lti_response, output_powers, zoh

DT = 0.01
AFFINE = ["single_compartment+leak", "single_compartment+circuit_compliance", "single_compartment+viscoelastic",
          "single_compartment+inertance", "single_compartment+sensor_delay",
          "single_compartment+leak+circuit_compliance"]


def _rel(a, b):
    return float(np.max(np.abs(a - b)) / max(np.max(np.abs(b)), 1e-300))


def _batch(model, nb=3, nt=150, seed=0):
    rng = np.random.default_rng(seed)
    t = np.arange(nb * nt) * DT
    q = (0.6 * np.sin(2 * np.pi * t / 1.5) + 0.05 * rng.standard_normal(t.size)).reshape(nb, nt)
    x0 = np.tile(model.state_at_pressure(5.0), (nb, 1)) + 0.1 * rng.standard_normal((nb, len(model.state_names)))
    # the flow joined linearly between samples (its slope the third input), as the fit feeds a sensor's flow
    return x0, [q, np.gradient(q, DT, axis=1), flow_slope(q, DT, "linear", axis=1)]


@pytest.mark.parametrize("chain", AFFINE)
def test_exact_path_is_the_limit_of_rk4(chain):
    """RK4's error falls like h^4 towards the exact path (pressure, dP/dp, dP/dx0): halving the sub-step
    divides the distance by about 16, and at 32 sub-steps it is below 1e-9 relative."""
    m = LungModel.from_chain(chain)
    x0, inputs = _batch(m)
    assert nonlinear.affine_system(m.base.name, m.effect_names) is not None
    exact = nonlinear.simulate_with_jacobian(m, "flow", DT, 1, x0, inputs)
    assert _rel(nonlinear.simulate(m, "flow", DT, 1, x0, inputs), exact[0]) < 1e-12
    dist = []
    for n_sub in (2, 4, 32):
        rk4 = nonlinear.simulate_with_jacobian(m, "flow", DT, n_sub, x0, inputs, exact=False)
        dist.append(max(_rel(a, b) for a, b in zip(rk4, exact)))
    assert dist[2] < 1e-9, dist
    if dist[0] > 1e-11:                     # above rounding: the fourth order shows
        assert dist[0] / dist[1] > 10, dist


def test_not_affine_structures_keep_rk4():
    for name in ("rohrer_resistance", "nonlinear_elastance", "orifice_leak"):
        m = LungModel.from_chain("single_compartment+" + name)
        assert nonlinear.affine_system(m.base.name, m.effect_names) is None, name
    # every effect the catalogue declares linear gets the exact path
    for name, cls in fx.EFFECTS.items():
        if cls.linear and (not cls.applies_to or "single_compartment" in cls.applies_to):
            m = LungModel.from_chain("single_compartment+" + name)
            assert nonlinear.affine_system(m.base.name, m.effect_names) is not None, name


def test_zoh_equals_control_c2d():
    control = pytest.importorskip("control")
    m = LungModel.from_chain("single_compartment+viscoelastic+leak")
    A, B, C, D, _ = m.jacobians()
    Ad, Bd = zoh(A, B, 0.02)
    ref = control.c2d(control.ss(A, B, C, D), 0.02, method="zoh")
    assert np.allclose(Ad, ref.A, rtol=1e-13, atol=1e-15) and np.allclose(Bd, ref.B, rtol=1e-13, atol=1e-15)


def test_lti_response_equals_the_recursion():
    rng = np.random.default_rng(1)
    nz, nu, ny, nb, nt = 5, 3, 2, 4, 97
    F = rng.standard_normal((nz, nz))
    F *= 0.95 / np.max(np.abs(np.linalg.eigvals(F)))
    G, H, D = rng.standard_normal((nz, nu)), rng.standard_normal((ny, nz)), rng.standard_normal((ny, nu))
    z0, u = rng.standard_normal((nb, nz)), rng.standard_normal((nb, nt, nu))
    ref = np.empty((nb, nt, ny))
    z = z0.copy()
    for k in range(nt):
        ref[:, k] = z @ H.T + u[:, k] @ D.T
        z = z @ F.T + u[:, k] @ G.T
    assert _rel(lti_response(F, G, H, D, z0, u), ref) < 1e-12
    O = output_powers(H, F, 11)
    assert np.allclose(O[10], H @ np.linalg.matrix_power(F, 10), rtol=1e-12, atol=1e-14)


def test_zoh_ramp_is_the_first_order_hold():
    """A flow joined linearly to the next sample: the slope's input matrix is ∫ e^{a(dt-t)} b t dt =
    b (e^{a dt} - 1 - a dt)/a² for a scalar lung, and a ramped input sampled finely converges to it."""
    a, b, dt = -2.5, 0.8, 0.05
    Ad, Bd = zoh([[a]], [[b], [0.3]][:1], dt, ramp=(0,))
    assert Bd.shape == (1, 2)
    assert Ad[0, 0] == pytest.approx(np.exp(a * dt), rel=1e-14)
    assert Bd[0, 0] == pytest.approx(b * (np.exp(a * dt) - 1) / a, rel=1e-13)
    assert Bd[0, 1] == pytest.approx(b * (np.exp(a * dt) - 1 - a * dt) / a ** 2, rel=1e-12)


def test_exact_path_with_a_flow_slope_equals_fine_held_steps():
    """The exact path's third input (the flow's slope within each sample) equals the exact held path on
    the flow sampled k times finer along the same ramps, to O(1/k) of what the slope changes."""
    m = LungModel.from_chain("single_compartment+viscoelastic")
    x0, (q, qd, _) = _batch(m, nb=2, nt=60)
    qs = np.concatenate([np.diff(q, axis=1) / DT, np.zeros((q.shape[0], 1))], axis=1)
    y = nonlinear.simulate(m, "flow", DT, 1, x0, [q, np.zeros_like(q), qs])
    held = nonlinear.simulate(m, "flow", DT, 1, x0, [q, np.zeros_like(q)])
    effect = np.max(np.abs(y - held))
    assert effect > 1e-3 * np.max(np.abs(y))                        # the slope matters
    for k in (32, 128):
        t = np.arange(k) / k * DT
        qf = (q[:, :, None] + qs[:, :, None] * t).reshape(q.shape[0], -1)
        yf = nonlinear.simulate(m, "flow", DT / k, 1, x0, [qf, np.zeros_like(qf)])[:, ::k]
        assert np.max(np.abs(y - yf)) < 2.0 / k * effect, k
