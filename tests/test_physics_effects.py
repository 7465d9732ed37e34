"""Effects catalogue: names, bounds, chains, and each effect's behaviour derived from its physics."""

import control
import numpy as np
import pytest

from ventctl.errors import ModelError
from ventctl.physics import effects as fx
from ventctl.physics.lung import LungModel, SingleCompartment
from ventctl.sim.openloop import flow_driven_batch

DT = 0.01
ML = 1e-3  # L per mL
W = np.logspace(-1, 2, 40)  # rad/s


def freq(sys, w=W):
    """Complex frequency response of a SISO system."""
    return np.asarray(sys(1j * w)).ravel()


def z_single(R, C, w=W):
    s = 1j * w
    return R + 1.0 / (C * ML * s)


# ------------------------------------------------------------------ vocabulary
def test_registry_has_the_public_names():
    assert set(fx.EFFECTS) == {"rohrer_resistance", "nonlinear_elastance", "inertance", "viscoelastic",
                               "circuit_compliance", "leak", "orifice_leak", "sensor_delay", "asymmetric_resistance"}
    assert set(fx.BASES) == {"single_compartment", "parallel_two_compartment", "series_two_compartment",
                             "viscoelastic"}
    units = {p.name: p.unit for c in fx.EFFECTS.values() for p in c.parameters()}
    assert units == {"K1": "cmH2O/(L/s)", "K2": "cmH2O/(L/s)^2", "E2": "cmH2O/L^2", "I": "cmH2O*s^2/L",
                     "R2": "cmH2O/(L/s)", "C2": "mL/cmH2O", "Ct": "mL/cmH2O", "G": "L/s/cmH2O", "Go": "L/s/cmH2O^0.5",
                     "delay": "s", "Rratio": "1"}
    for c in list(fx.EFFECTS.values()) + list(fx.BASES.values()):
        assert c.__doc__ and c.physics and c.linear_part and c.meaning
        for p in c.parameters():
            assert p.lower <= p.default <= p.upper


def test_chain_parsing_and_errors():
    m = LungModel.from_chain("single_compartment+rohrer_resistance+leak")
    assert m.name == "single_compartment+rohrer_resistance+leak"
    assert set(m.params) == {"C", "P0", "K1", "K2", "G"}  # Rohrer's K1 replaces R
    with pytest.raises(ModelError, match="unknown effect 'lek'.*rohrer_resistance"):
        LungModel.from_chain("single_compartment+lek")
    with pytest.raises(ModelError, match="must start with a base model"):
        LungModel.from_chain("balloon+leak")
    with pytest.raises(ModelError, match=r"G = 5 L/s/cmH2O is outside its bounds \[0, 0.2\]"):
        LungModel.from_chain("single_compartment+leak", {"G": 5})
    with pytest.raises(ModelError, match="parameter R is replaced by rohrer_resistance"):
        LungModel.from_chain("single_compartment+rohrer_resistance", {"R": 5})
    with pytest.raises(ModelError, match="unknown parameter 'Ct'"):
        LungModel.from_chain("single_compartment", {"Ct": 2})
    with pytest.raises(ModelError, match="at most once"):
        LungModel.from_chain("single_compartment+leak+leak")
    with pytest.raises(ModelError, match="applies only to"):
        LungModel.from_chain("parallel_two_compartment+nonlinear_elastance")


def test_models_are_immutable_and_compose():
    m = SingleCompartment(20, 20, 5)
    m2 = m + fx.Leak(G=0.02)
    assert m.name == "single_compartment" and m2.name == "single_compartment+leak"
    assert m2.params["G"] == 0.02 and m2.R == 20 and m2.C == 20
    with pytest.raises(TypeError):
        m2.params["G"] = 1.0
    assert m2.with_params(G=0.03).params["G"] == 0.03 and m2.params["G"] == 0.02
    assert (m + "leak").without("leak") == m


# ------------------------------------------------------------------ Rohrer
def test_rohrer_constant_flow_is_the_orifice_law_plus_a_ramp():
    K1, K2, C, P0 = 8.0, 25.0, 20.0, 5.0
    m = LungModel.from_chain("single_compartment+rohrer_resistance", {"K1": K1, "K2": K2, "C": C, "P0": P0})
    t = np.arange(150) * DT
    for q0 in (0.6, -0.4):
        y = flow_driven_batch(m, np.full((1, t.size), q0), None, DT, x0=m.state_at_pressure(P0))[0]
        expect = P0 + K1 * q0 + K2 * q0 * abs(q0) + q0 * t / (C * ML)
        np.testing.assert_allclose(y, expect, rtol=0, atol=1e-9)
    assert m.to_ss().D[0, 0] == pytest.approx(K1)                       # linear part at zero flow
    assert m.linearize(Q=0.5).D[0, 0] == pytest.approx(K1 + 2 * K2 * 0.5)


def test_rohrer_vanishing_limit_is_the_single_compartment():
    rng = np.random.default_rng(1)
    q = np.cumsum(rng.normal(0, 0.05, (3, 300)), axis=1)
    plain = SingleCompartment(12.0, 30.0, 4.0)
    rohrer = LungModel.from_chain("single_compartment+rohrer_resistance", {"K1": 12.0, "K2": 0.0, "C": 30.0, "P0": 4.0})
    p0 = np.array([4.0, 6.0, 9.0])
    np.testing.assert_allclose(flow_driven_batch(rohrer, q, p0, DT), flow_driven_batch(plain, q, p0, DT), atol=1e-9)


# ------------------------------------------------------------------ asymmetric (direction-dependent) resistance
@pytest.mark.parametrize("chain, drop", [
    ("single_compartment", lambda q: 8.0 * q),
    ("single_compartment+rohrer_resistance", lambda q: 3.0 * q + 20.0 * q * abs(q))])
def test_asymmetric_resistance_scales_the_outflow_drop_only(chain, drop):
    """Constant flow from rest: inflow meets the inflow drop, outflow Rratio times it (ΔP = (R + dR) Q with
    dR = (Rratio - 1) R for a linear resistance), plus the volume ramp Q t / C."""
    C, P0, rho = 20.0, 5.0, 0.6
    res = {"R": 8.0} if chain == "single_compartment" else {"K1": 3.0, "K2": 20.0}
    m = LungModel.from_chain(chain + "+asymmetric_resistance", {**res, "C": C, "P0": P0, "Rratio": rho})
    t = np.arange(150) * DT
    for q0 in (0.6, -0.4):
        y = flow_driven_batch(m, np.full((1, t.size), q0), None, DT, x0=m.state_at_pressure(P0))[0]
        expect = P0 + (1.0 if q0 > 0 else rho) * drop(q0) + q0 * t / (C * ML)
        np.testing.assert_allclose(y, expect, rtol=0, atol=1e-9)
    # the linear part at rest is the inflow side; about an outflow the scaled slope
    k1 = res.get("R", res.get("K1"))
    assert m.to_ss().D[0, 0] == pytest.approx(k1)
    k2 = res.get("K2", 0.0)
    assert m.linearize(Q=-0.5).D[0, 0] == pytest.approx(rho * (k1 + 2 * k2 * 0.5))
    assert m.linearize(Q=0.5).D[0, 0] == pytest.approx(k1 + 2 * k2 * 0.5)
    # the breath start reads its pressure for an outflow too (the quasi-static state inverts the drop)
    x = m.state_at_output(np.array([12.0, 12.0]), np.array([0.5, -0.5]))
    assert [m.pressure(xi, qi) for xi, qi in zip(x, (0.5, -0.5))] == pytest.approx([12.0, 12.0], abs=1e-12)


def test_asymmetric_resistance_with_a_leak_and_a_circuit_splits_the_flow_consistently():
    """With an orifice leak the node loop is solved by Newton: the airway flow it returns satisfies
    Q = Q_aw + Go·√P with the direction's drop; with a circuit compliance the airway flow follows the drop."""
    rho, go = 0.5, 0.03
    m = LungModel.from_chain("single_compartment+asymmetric_resistance+orifice_leak",
                             {"R": 10.0, "C": 20.0, "P0": 5.0, "Rratio": rho, "Go": go})
    eq, pv = m.equations, m.param_vector()
    x = m.state_at_pressure(15.0)
    for q in (0.4, -0.4):
        p, qaw = float(eq.h(x, q, 0.0, pv)), float(eq.q_aw(x, q, 0.0, pv))
        assert qaw + fx.orifice_leak.orifice_flow(p, go) == pytest.approx(q, abs=1e-10)
        assert p - 15.0 == pytest.approx((1.0 if qaw > 0 else rho) * 10.0 * qaw, abs=1e-10)
    mc = LungModel.from_chain("single_compartment+asymmetric_resistance+circuit_compliance",
                              {"R": 10.0, "C": 20.0, "P0": 5.0, "Rratio": rho, "Ct": 2.0})
    xc = mc.state_at_pressure(15.0)
    xc[mc.state_names.index("P_c")] = 12.0          # circuit 3 cmH2O below the lung: outflow
    assert float(mc.equations.q_aw(xc, 0.0, 0.0, mc.param_vector())) == pytest.approx(-3.0 / (rho * 10.0))


@pytest.mark.parametrize("lung, chain", [
    (dict(R=20.0, C=20.0, R_out=12.0), "single_compartment+asymmetric_resistance"),
    (dict(R=4.0, K2=15.0, C=30.0, R_out=2.4, K2_out=9.0), "single_compartment+rohrer_resistance+asymmetric_resistance")])
def test_asymmetric_resistance_is_recovered_from_the_reference_simulator(lung, chain):
    """Data of the independent reference simulator (synthetic, its own outflow resistor R_out, K2_out =
    0.6 times the inflow one, pressure-control breaths, sensor noise): the fit recovers Rratio = 0.6, and
    the model without the effect fits several times worse."""
    from ventctl.identify.fit import fit
    from ventctl.testing.reference import Config, Lung, Protocol, Sensors, simulate

    rec = simulate(Config(lung=Lung(**lung), sensors=Sensors(pressure_noise=0.05, flow_noise=0.005),
                          protocol=Protocol(dt=0.01, duration=12.0), seed=2))
    res = fit(chain, rec.replay)
    assert res.params["Rratio"] == pytest.approx(0.6, rel=0.05)
    assert res.params["C"] == pytest.approx(lung["C"], rel=0.03)
    without = fit(chain.replace("+asymmetric_resistance", ""), rec.replay)
    assert without.mae > 4 * res.mae


@pytest.mark.parametrize("r_out", [12.0, 24.0])
def test_diagnose_finds_the_reference_simulators_outflow_resistor(r_out):
    """Diagnosis on the independent reference simulator's data (synthetic, default sensor noise): a lung
    whose outflow meets R_out = 12 or 24 instead of R = 20 is diagnosed as asymmetric_resistance with
    Rratio = R_out/R within 3 %."""
    from ventctl.identify.diagnose import diagnose
    from ventctl.testing.reference import Config, Lung, Protocol, simulate

    rec = simulate(Config(lung=Lung(R=20.0, C=20.0, R_out=r_out), protocol=Protocol(dt=0.01, duration=20.0), seed=4))
    d = diagnose("single_compartment", rec.replay)
    assert d.recommended == "asymmetric_resistance", d.summary()
    assert d.best.fit.params["Rratio"] == pytest.approx(r_out / 20.0, rel=0.03)


def test_asymmetric_resistance_below_the_half_sample_share_is_implausible():
    """An asymmetry smaller than dt/(2 tau) of the expiratory time constant tau = Rratio·R·C is what the
    sampled flow's convention alone makes: R 20, C 20 mL/cmH2O (tau ≈ 0.4 s) sampled at 33 ms allows
    4 %, so a fitted 2 % is refused and 40 % accepted; at 10 ms 2 % passes."""
    cls = fx.AsymmetricResistance
    m = LungModel.from_chain("single_compartment+asymmetric_resistance", {"R": 20.0, "C": 20.0})
    coarse, fine = fx.FitData(dt=0.033, duration=30.0), fx.FitData(dt=0.01, duration=30.0)
    assert cls.plausibility({"Rratio": 0.98}, m.with_params(Rratio=0.98), coarse)
    assert not cls.plausibility({"Rratio": 0.6}, m.with_params(Rratio=0.6), coarse)
    assert not cls.plausibility({"Rratio": 0.98}, m.with_params(Rratio=0.98), fine)


# ------------------------------------------------------------------ nonlinear elastance
def test_nonlinear_elastance_quadratic_recoil_under_constant_flow():
    R, C, E2, P0, q0 = 10.0, 25.0, 40.0, 5.0, 0.5
    m = LungModel.from_chain("single_compartment+nonlinear_elastance", {"R": R, "C": C, "E2": E2, "P0": P0})
    t = np.arange(200) * DT
    y = flow_driven_batch(m, np.full((1, t.size), q0), None, DT, x0=m.state_at_pressure(P0))[0]
    V = q0 * t
    np.testing.assert_allclose(y, P0 + R * q0 + V / (C * ML) + E2 * V ** 2, atol=1e-9)
    # the rest state inverts the recoil; the linear part is E1 = 1/C at V = 0, E1 + 2 E2 V0 at V0
    for p in (7.0, 20.0):
        assert m.pressure(m.state_at_pressure(p), 0.0) == pytest.approx(p, abs=1e-12)
    assert m.to_ss().C[0, 0] == pytest.approx(1 / (C * ML))
    assert m.linearize(x=[0.3]).C[0, 0] == pytest.approx(1 / (C * ML) + 2 * E2 * 0.3)
    plain = LungModel.from_chain("single_compartment+nonlinear_elastance", {"R": R, "C": C, "E2": 0.0, "P0": P0})
    np.testing.assert_allclose(flow_driven_batch(plain, np.full((1, t.size), q0), None, DT, x0=plain.state_at_pressure(P0))[0],
                               P0 + R * q0 + V / (C * ML), atol=1e-9)


# ------------------------------------------------------------------ inertance
def test_inertance_adds_I_times_flow_acceleration():
    R, C, I, P0, a = 15.0, 20.0, 0.05, 5.0, 2.0     # flow ramp a L/s^2, sampled and held
    t = np.arange(100) * DT
    q = (a * t)[None, :]
    m = LungModel.from_chain("single_compartment+inertance", {"R": R, "C": C, "I": I, "P0": P0})
    y = flow_driven_batch(m, q, None, DT, x0=m.state_at_pressure(P0))[0]
    V = a * t ** 2 / 2 - a * t * DT / 2               # volume of the held (staircase) ramp
    np.testing.assert_allclose(y, P0 + R * a * t + V / (C * ML) + I * a, atol=1e-9)
    # improper impedance R + I s + 1/(C s)
    np.testing.assert_allclose(freq(m.to_tf()), z_single(R, C) + 1j * W * I, rtol=1e-9)
    with pytest.raises(ModelError, match="improper"):
        m.to_ss()


def test_inertance_with_circuit_compliance_is_the_exact_series_circuit():
    R, C, I, Ct = 10.0, 20.0, 0.02, 3.0
    m = LungModel.from_chain("single_compartment+inertance+circuit_compliance", {"R": R, "C": C, "I": I, "Ct": Ct})
    s = 1j * W
    z_lung = R + I * s + 1.0 / (C * ML * s)
    np.testing.assert_allclose(freq(m.to_ss()), 1.0 / (Ct * ML * s + 1.0 / z_lung), rtol=1e-9)


# ------------------------------------------------------------------ viscoelastic
def test_viscoelastic_step_response_and_impedance():
    R, C, R2, C2, P0, q0 = 5.0, 20.0, 20.0, 10.0, 5.0, 0.5
    m = LungModel.from_chain("single_compartment+viscoelastic", {"R": R, "C": C, "R2": R2, "C2": C2, "P0": P0})
    s = 1j * W
    z = R + 1.0 / (C * ML * s + 1.0 / (R2 + 1.0 / (C2 * ML * s)))
    np.testing.assert_allclose(freq(m.to_tf()), z, rtol=1e-9)
    r_inf, A, B, p = fx.viscoelastic_impedance_coefficients(R, C, R2, C2)
    t = np.arange(300) * DT
    y = flow_driven_batch(m, np.full((1, t.size), q0), None, DT, x0=m.state_at_pressure(P0))[0]
    np.testing.assert_allclose(y, P0 + q0 * (r_inf + A * t + B / p * (1 - np.exp(-p * t))), atol=1e-9)
    # the vanishing limit C2 -> 0 is the single compartment
    tiny = m.with_params(C2=1e-3)
    np.testing.assert_allclose(freq(tiny.to_tf()), z_single(R, C), rtol=1e-4)
    # the base model 'viscoelastic' is the same thing
    base = LungModel.from_chain("viscoelastic", {"R": R, "C": C, "R2": R2, "C2": C2, "P0": P0})
    np.testing.assert_allclose(freq(base.to_tf()), z, rtol=1e-9)


def test_parallel_two_compartment_equals_mapped_viscoelastic():
    par = dict(R=4.0, R1=3.0, C1=15.0, R2=25.0, C2=8.0)
    m_par = LungModel.from_chain("parallel_two_compartment", {**par, "P0": 5.0})
    s = 1j * W
    z_br = lambda r, c: r + 1.0 / (c * ML * s)  # noqa: E731
    np.testing.assert_allclose(freq(m_par.to_tf()),
                               par["R"] + 1.0 / (1.0 / z_br(par["R1"], par["C1"]) + 1.0 / z_br(par["R2"], par["C2"])),
                               rtol=1e-9)
    ve = fx.parallel_to_viscoelastic(**par)
    assert all(v > 0 for v in ve.values())
    m_ve = LungModel.from_chain("viscoelastic", {**ve, "P0": 5.0})
    a, b = m_par.to_tf(), m_ve.to_tf()
    na, da = np.asarray(a.num[0][0]) / a.den[0][0][0], np.asarray(a.den[0][0]) / a.den[0][0][0]
    nb, db = np.asarray(b.num[0][0]) / b.den[0][0][0], np.asarray(b.den[0][0]) / b.den[0][0][0]
    np.testing.assert_allclose(na, nb, rtol=1e-9)
    np.testing.assert_allclose(da, db, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(freq(a), freq(b), rtol=1e-9)


def test_series_two_compartment_impedance():
    R, C1, R2, C2 = 8.0, 2.0, 5.0, 25.0
    m = LungModel.from_chain("series_two_compartment", {"R": R, "C1": C1, "R2": R2, "C2": C2})
    s = 1j * W
    np.testing.assert_allclose(freq(m.to_tf()), R + 1.0 / (C1 * ML * s + 1.0 / (R2 + 1.0 / (C2 * ML * s))), rtol=1e-9)
    # DC: the compliances add up
    assert m.C_L == pytest.approx((C1 + C2) * ML)


# ------------------------------------------------------------------ circuit compliance
def test_circuit_compliance_smooths_the_resistive_jump():
    R, C, Ct, P0, q0 = 20.0, 20.0, 4.0, 5.0, 0.5
    m = LungModel.from_chain("single_compartment+circuit_compliance", {"R": R, "C": C, "Ct": Ct, "P0": P0})
    t = np.arange(200) * DT
    y = flow_driven_batch(m, np.full((1, t.size), q0), None, DT, x0=m.state_at_pressure(P0))[0]
    cl, ct = C * ML, Ct * ML
    tau = R * cl * ct / (cl + ct)
    b = R * cl - tau
    np.testing.assert_allclose(y, P0 + q0 / (cl + ct) * (t + b * (1 - np.exp(-t / tau))), atol=1e-9)
    assert y[0] == pytest.approx(P0)      # no instantaneous jump (the plain model jumps by R q0)
    tiny = m.with_params(Ct=1e-3)
    np.testing.assert_allclose(freq(tiny.to_tf(), W[:20]), z_single(R, C, W[:20]), rtol=1e-4)


# ------------------------------------------------------------------ leak
def test_leak_settles_at_Q_over_G_with_the_leak_time_constant():
    R, C, G, P0, q1 = 10.0, 30.0, 0.02, 5.0, 0.3
    m = LungModel.from_chain("single_compartment+leak", {"R": R, "C": C, "G": G, "P0": P0})
    t = np.arange(800) * DT
    y = flow_driven_batch(m, np.full((1, t.size), q1), None, DT, x0=m.state_at_pressure(P0))[0]
    p_inf, tau = q1 / G, C * ML * (1 + R * G) / G
    p_0 = (P0 + R * q1) / (1 + R * G)
    np.testing.assert_allclose(y, p_inf + (p_0 - p_inf) * np.exp(-t / tau), atol=1e-9)
    # at rest at P0 the ventilator supplies G P0; DC gain of the linear part is 1/G
    assert m.rest_flow() == pytest.approx(G * P0)
    assert m.to_tf()(0.0).real == pytest.approx(1.0 / G)
    no_leak = m.with_params(G=0.0)
    np.testing.assert_allclose(freq(no_leak.to_tf()), z_single(R, C), rtol=1e-12)


# ------------------------------------------------------------------ sensor delay
def test_sensor_delay_is_a_sample_shift_and_pade_in_continuous_time():
    rng = np.random.default_rng(3)
    q = np.cumsum(rng.normal(0, 0.05, (2, 300)), axis=1)
    base = SingleCompartment(20.0, 20.0, 5.0)
    m = base + fx.SensorDelay(delay=0.05)
    p0 = np.array([5.0, 8.0])
    y0, y1 = flow_driven_batch(base, q, p0, DT), flow_driven_batch(m, q, p0, DT)
    np.testing.assert_allclose(y1[:, 5:], y0[:, :-5], atol=1e-12)
    half = base + fx.SensorDelay(delay=0.055)
    np.testing.assert_allclose(flow_driven_batch(half, q, p0, DT)[:, 6:],
                               0.5 * (y0[:, 1:-5] + y0[:, :-6]), atol=1e-12)
    # Padé keeps the magnitude and has phase -w T at low frequency
    w = np.array([0.5, 1.0, 2.0])
    za, zb = freq(base.to_tf(), w), freq(m.to_tf(), w)
    np.testing.assert_allclose(np.abs(zb), np.abs(za), rtol=1e-9)
    np.testing.assert_allclose(np.angle(zb / za), -w * 0.05, atol=1e-9)
    # discrete: exact delay chain of 5 samples
    u = np.zeros(60)
    u[3:] = 0.4
    ra = control.forced_response(base.c2d(DT), U=u).outputs
    rb = control.forced_response(m.c2d(DT), U=u).outputs
    np.testing.assert_allclose(rb[5:], ra[:-5], atol=1e-12)


# ------------------------------------------------------------------ discrete-time nesting
def _raw_run(base: str, effects: tuple, values: dict, q: np.ndarray, x0, n_sub: int = 4,
             sampling: str = "held") -> np.ndarray:
    """Flow-driven RK4 run of a structure at raw parameter values (vanishing limits may lie outside the
    fitting bounds, e.g. I = 0 or R2 = inf), undelayed pressure then the structure's delay."""
    from ventctl.physics.lung import _components, flow_derivative, flow_slope
    from ventctl.sim.delay import shift_delay
    from ventctl.sim.rk4 import rk4_step

    _, comps, names = _components(base, effects)
    scale = {p.name: p.scale for c in [fx.BASES[base], *comps] for p in c.params}
    pvec = np.array([values[n] * scale[n] for n in names])
    step = rk4_step(base, effects, "flow", DT, n_sub).mapaccum(q.size)
    _, y = step(x0, q[None, :], flow_derivative(q, DT)[None, :], flow_slope(q, DT, sampling)[None, :], pvec)
    delay = sum(c.output_delay(values) for c in comps)
    return shift_delay(np.asarray(y).ravel(), delay, DT)


def _raw_exact_run(base: str, effects: tuple, values: dict, q: np.ndarray, x0) -> np.ndarray:
    """Flow-driven exact run (zoh of the affine equations, the flow joined linearly between samples) at raw
    parameter values: a stiff circuit node (Ct -> 0, time constant R Ct far below a sample) needs the
    matrix exponential, which RK4 would need millions of sub-steps for."""
    from ventctl.identify.nonlinear import affine_system
    from ventctl.physics.lung import _components, flow_derivative, flow_slope
    from ventctl.sim.exact import lti_response, zoh

    _, comps, names = _components(base, effects)
    scale = {p.name: p.scale for c in [fx.BASES[base], *comps] for p in c.params}
    F, G, H, D = (np.asarray(m, dtype=float) for m in affine_system(base, effects)(
        np.array([values[n] * scale[n] for n in names])))
    nx = len(x0)
    Fd, Gd = zoh(F[:nx, :nx], G[:nx], DT, ramp=(0,))
    u = np.stack([q, flow_derivative(q, DT), np.ones_like(q), flow_slope(q, DT, "linear")], axis=-1)[None]
    return lti_response(Fd, Gd, H[:1, :nx], np.hstack([D[:1], np.zeros((1, 1))]), np.asarray(x0)[None], u)[0, :, 0]


#: effects whose vanishing value is singular (a capacitance of 0: Ct dP/dt = ...): their limit is taken
#: by a sequence of small values (test below), not at the value itself
SINGULAR_LIMITS = ("circuit_compliance",)


@pytest.mark.parametrize("effect", [e for e in sorted(fx.EFFECTS) if e not in SINGULAR_LIMITS])
def test_every_effect_at_its_vanishing_limit_is_the_base_model_in_discrete_time(effect):
    """The nested-model property the diagnosis relies on, in discrete time (to 1e-6 cmH2O)."""
    cls = fx.EFFECTS[effect]
    rng = np.random.default_rng(7)
    q = np.cumsum(rng.normal(0, 0.05, 300))
    base = SingleCompartment(12.0, 30.0, 4.0)
    values = {**base.params, **{p.name: p.default for p in cls.params}, **cls.vanishing}
    for r in cls.replaces:
        values[cls.param_names[0]] = values.pop(r)      # Rohrer's K1 takes over R
    rest = LungModel("single_compartment", (effect,), {"P0": 4.0}).state_at_pressure(4.0)  # volumes 0
    y_base = _raw_run("single_compartment", (), dict(base.params), q, base.state_at_pressure(4.0))
    y_eff = _raw_run("single_compartment", (effect,), values, q, rest)
    np.testing.assert_allclose(y_eff, y_base, atol=1e-6)


def test_circuit_compliance_tends_to_the_base_model_when_the_flow_is_joined_linearly():
    """Ct -> 0 converges to the single compartment at the continuous-time rate when the measured flow is
    joined linearly between samples: the circuit node lags the airway by about R Ct (and stores Ct P), so
    the difference is first order in Ct and halves with it. Held over each sample, the circuit pressure (a state) sees the flow
    step at the sample that the base model reads at once: the difference stays at R times that step."""
    rng = np.random.default_rng(7)
    q = np.cumsum(rng.normal(0, 0.05, 300))
    R, C = 12.0, 30.0
    base = SingleCompartment(R, C, 4.0)
    y_base = {s: _raw_run("single_compartment", (), dict(base.params), q, base.state_at_pressure(4.0), sampling=s)
              for s in ("linear", "held")}
    rest = LungModel("single_compartment", ("circuit_compliance",), {"P0": 4.0}).state_at_pressure(4.0)
    err = {}
    for s in ("linear", "held"):
        for ct in (0.04, 0.02, 0.01):
            m = LungModel("single_compartment", ("circuit_compliance",), {"R": R, "C": C, "P0": 4.0, "Ct": ct})
            y = _raw_run("single_compartment", ("circuit_compliance",), dict(m.params), q, rest,
                         n_sub=m.substeps(DT), sampling=s)
            err[s, ct] = np.max(np.abs(y[5:] - y_base[s][5:]))
    # linear: first order in Ct (the node's lag), towards 0
    assert err["linear", 0.02] == pytest.approx(err["linear", 0.04] / 2, rel=0.05)
    assert err["linear", 0.01] == pytest.approx(err["linear", 0.02] / 2, rel=0.05)
    assert err["linear", 0.01] < 0.1
    # held: no convergence, the step R (Q[k] - Q[k-1]) remains
    assert err["held", 0.01] > 0.9 * err["held", 0.04] > 0.5 * R * np.max(np.abs(np.diff(q)))


def test_circuit_compliance_at_a_vanishing_Ct_is_the_base_model_in_discrete_time():
    """The nesting to 1e-6 cmH2O for the singular limit Ct -> 0. With the flow joined linearly and the node
    discretised exactly, the difference from the single compartment is first order in Ct (ten times smaller
    Ct, ten times smaller difference: the node's lag R Ct and its stored volume Ct P), and the limit of
    that sequence (Richardson's 2 y(Ct/2) - y(Ct), which removes the first-order term) is the base model
    within 1e-6 cmH2O at every sample. The sequence is taken through Ct of 1e-3 to 1e-5 mL/cmH2O: far
    smaller, the node's 1/Ct entries put the matrix exponential's rounding above 1e-6."""
    rng = np.random.default_rng(7)
    q = np.cumsum(rng.normal(0, 0.05, 300))
    base = SingleCompartment(12.0, 30.0, 4.0)
    y_base = _raw_exact_run("single_compartment", (), dict(base.params), q, base.state_at_pressure(4.0))
    start = np.array([0.0, 4.0 + 12.0 * q[0]])   # V = 0, the node at the base's first reading (R Q[0] above P0)
    y = {ct: _raw_exact_run("single_compartment", ("circuit_compliance",), {**base.params, "Ct": ct}, q, start)
         for ct in (1e-3, 5e-4, 1e-4, 1e-5)}
    err = {ct: np.max(np.abs(v - y_base)) for ct, v in y.items()}
    assert err[1e-4] == pytest.approx(err[1e-3] / 10, rel=0.05)
    assert err[1e-5] == pytest.approx(err[1e-4] / 10, rel=0.05)
    np.testing.assert_allclose(2 * y[5e-4] - y[1e-3], y_base, atol=1e-6)


# ------------------------------------------------------------------ physical guards
def test_unreachable_rest_pressure_is_an_error_not_a_wrong_state():
    """E2 = -100 cmH2O/L^2 with C = 50 mL/cmH2O: the recoil E1 V + E2 V^2 peaks 1 cmH2O above P0, so no
    resting state reads P0 + 10 (it silently returned one that read -75 cmH2O)."""
    m = LungModel.from_chain("single_compartment+nonlinear_elastance", {"R": 10.0, "C": 50.0, "E2": -100.0, "P0": 5.0})
    x = m.state_at_pressure(5.9)                       # below the peak: fine, and it reads 5.9
    assert m.pressure(x, 0.0) == pytest.approx(5.9, abs=1e-9)
    with pytest.raises(ModelError, match="no resting state at 15 cmH2O"):
        m.state_at_pressure(15.0)


def test_negative_elastance_over_the_recorded_volume_is_implausible():
    ne = fx.NonlinearElastance
    data = fx.FitData(dt=0.01, duration=10.0, volume_range=(0.0, 0.5))
    assert ne.plausibility({"C": 50.0, "E2": -100.0}, None, data)   # E1 + 2 E2 V = 20 - 100 < 0 at 0.5 L
    assert not ne.plausibility({"C": 50.0, "E2": 10.0}, None, data)
