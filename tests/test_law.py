"""The AD-derived backstepping law: Eq. 29, Eq. 30, Eq. 31 and the hand derivation."""

from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest
import scipy.linalg
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backstep.law import (
    derive_backstepping,
    error_matrix,
    hydraulic_law,
    operation_count,
    scheduled_control,
)
from backstep.plant import plant_function
from backstep.rig import coefficients, paper_rig
from backstep.specimen import LinearSpecimen, PolynomialSpecimen

from .paper_hand_law import hand_law

RIG = paper_rig()
P = RIG.parameter_vector()

# Physically scaled random points: states and 30 Hz-like reference derivatives.
x_strategy = st.tuples(
    st.floats(0.5e-3, 2.0e-3),
    st.floats(-0.5, 0.5),
    st.floats(-1.0e7, 1.0e7),
    st.floats(-1.0, 1.0),
)
yr_strategy = st.tuples(
    st.floats(0.5e-3, 2.0e-3),
    st.floats(-0.5, 0.5),
    st.floats(-500.0, 500.0),
    st.floats(-1.0e5, 1.0e5),
    st.floats(-2.0e7, 2.0e7),
)
C_strategy = st.tuples(*[st.floats(10.0, 5000.0)] * 4)
poly_strategy = st.lists(st.floats(-1.0, 1.0), min_size=2, max_size=6)


def _poly_specimen(unit_coefs: list[float]) -> PolynomialSpecimen:
    # Coefficients scaled so that each power contributes ~1e2..1e3 N over the stroke.
    scale = [1e2 * (1e3**k) for k in range(len(unit_coefs))]
    return PolynomialSpecimen(
        valid_range_m=(0.0, 2e-3),
        coefficients_N=tuple(c * s for c, s in zip(unit_coefs, scale, strict=True)),
    )


_LAW1 = hydraulic_law(PolynomialSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(50.0, 2e5, 1e8)))


def _rel_err(a: np.ndarray, b: np.ndarray, scale: np.ndarray) -> float:
    return float(np.max(np.abs(a - b) / scale))


@pytest.mark.slow  # 1,000 hypothesis examples
@settings(max_examples=1000, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=x_strategy, yr=yr_strategy, C=C_strategy, coefs=poly_strategy, ff=st.booleans())
def test_closed_loop_error_dynamics_equal_eq29(x, yr, C, coefs, ff):
    spec = _poly_specimen(coefs)
    law = hydraulic_law(spec, force_feedback=ff)
    # zdot by the chain rule along an *independent* plant Function with u applied. With
    # force feedback the load cell reads the plant's force, phi(x1) along the motion.
    plant = plant_function(spec)
    xs = ca.SX.sym("x", 4)
    ys = ca.SX.sym("y", 5)
    extra = [plant(xs, 0, P)[1]] if ff else []
    out = law.function(xs, ys, C, P, *extra)
    u = out[0]
    z = out[1]
    xdot = plant(xs, u, P)[0]
    zdot = ca.jtimes(z, xs, xdot) + ca.jtimes(z, ys[:4], ys[1:])
    # The size of the terms the chain rule sums (and that cancel): |dz_i/dx_j xdot_j| and
    # |dz_i/dyr_k yr_(k+1)|, where xdot_4 itself is the sum of |a6 x4| and |a7 u|.
    a = coefficients(P)
    xdot_size = ca.vertcat(ca.fabs(xdot[:3]), ca.fabs(a["a6"] * xs[3]) + ca.fabs(a["a7"] * u))
    size = (ca.mtimes(ca.fabs(ca.jacobian(z, xs)), xdot_size)
            + ca.mtimes(ca.fabs(ca.jacobian(z, ys[:4])), ca.fabs(ys[1:])))
    f = ca.Function("f", [xs, ys], [zdot, z, size])
    zdot_v, z_v, size_v = (np.asarray(v).ravel() for v in f(x, yr))
    Az = error_matrix(C) @ z_v
    scale = np.maximum(size_v + np.abs(error_matrix(C)) @ np.abs(z_v), 1e-300)
    assert _rel_err(zdot_v, Az, scale) <= 1e-12


@settings(max_examples=200, deadline=None)
@given(x=x_strategy, yr=yr_strategy, C=C_strategy)
def test_lyapunov_derivative_is_negative_definite(x, yr, C):
    law = _LAW1
    zdot, _ = (np.asarray(v).ravel() for v in law.error_rates(x, yr, C, P))
    z = np.asarray(law.function(x, yr, C, P)[1]).ravel()
    vdot = z @ zdot
    expected = -np.sum(np.asarray(C) * z**2)  # Eq. 30
    # V' is a sum of cross terms that cancel pairwise: compare at their size.
    cross = np.sum(np.abs(z * zdot))
    assert abs(vdot - expected) <= 1e-9 * cross
    assert expected <= 0


@settings(max_examples=300, deadline=None)
@given(x=x_strategy, yr=yr_strategy, C=C_strategy, coefs=poly_strategy)
def test_ad_law_matches_hand_derivation(x, yr, C, coefs):
    spec = _poly_specimen(coefs)
    law = hydraulic_law(spec)
    phi, d1, d2 = (float(v[0]) for v in spec.evaluate(np.array([x[0]])))
    u_hand, z_hand, alpha_hand = hand_law(x, yr, C, coefficients(P), phi, d1, d2)
    out = law.function(x, yr, C, P)
    u, z, alpha = (np.asarray(v).ravel() for v in out[:3])
    # u is a difference of large terms: compare against their size, not against u.
    terms = np.abs(np.asarray(law.function(x, yr, C, P)[3])).ravel()[0] + np.abs(u[0])
    terms += abs(float(out[4]))
    assert abs(u[0] - u_hand) <= 1e-9 * terms
    np.testing.assert_allclose(z, z_hand, rtol=1e-9, atol=1e-9 * np.max(np.abs(z_hand)))
    np.testing.assert_allclose(alpha, alpha_hand, rtol=1e-9, atol=1e-9 * np.max(np.abs(alpha_hand)))


@settings(max_examples=100, deadline=None)
@given(C=C_strategy)
def test_feedforward_coefficients_are_characteristic_polynomial(C):
    beta = _LAW1.feedforward_coefficients(np.array(C), P)
    charpoly = np.poly(error_matrix(C))[::-1]  # ascending powers, numpy's oracle
    np.testing.assert_allclose(beta, charpoly, rtol=1e-10)


def test_feedforward_split_is_exact(case1):
    law = hydraulic_law(case1)
    rng = np.random.default_rng(0)
    C = np.array([900.0, 1000, 1000, 1000])
    for _ in range(20):
        x = [1.3e-3 + 1e-4 * rng.standard_normal(), 0.1 * rng.standard_normal(), 1e6, 0.1]
        yr = [1.3e-3, 0.09, -10.0, -1e3, 1e5] * (1 + 0.1 * rng.standard_normal(5))
        u, _, _, u_ff, u_fb = law.function(x, yr, C, P)
        assert float(u) == pytest.approx(float(u_ff + u_fb), rel=1e-9, abs=1e-9)
        assert float(law.function(x, np.zeros(5), C, P)[0]) == pytest.approx(float(u_fb), rel=1e-12)


def test_paper_eq31_beta2_has_duplicated_terms():
    # The printed beta2 lists C1C3C4 and C1C2C4 twice; the right value has each once.
    C1, C2, C3, C4 = 900.0, 1000.0, 1100.0, 1200.0
    printed = (
        2 * C1 + C2 + C3 + 2 * C4 + C1 * C2 * C3 + C2 * C3 * C4 + 2 * C1 * C3 * C4 + 2 * C1 * C2 * C4
    )
    right = np.poly(error_matrix([C1, C2, C3, C4]))[::-1][1]
    assert printed != pytest.approx(right, rel=1e-3)
    assert 2 * C1 + C2 + C3 + 2 * C4 + C1 * C2 * C3 + C2 * C3 * C4 + C1 * C3 * C4 + C1 * C2 * C4 == (
        pytest.approx(right, rel=1e-12)
    )


def _linear_closed_loop(C: np.ndarray) -> control.StateSpace:
    spec = LinearSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(-30.0, 7.0e5))
    law = hydraulic_law(spec)
    plant = plant_function(spec)
    x = ca.SX.sym("x", 4)
    y = ca.SX.sym("y")
    yr = ca.vertcat(y, ca.DM.zeros(4))
    xdot = plant(x, law.function(x, yr, C, P)[0], P)[0]
    A = np.asarray(ca.evalf(ca.substitute(ca.jacobian(xdot, x), ca.vertcat(x, y), ca.DM.zeros(5))))
    B = np.asarray(ca.evalf(ca.substitute(ca.jacobian(xdot, y), ca.vertcat(x, y), ca.DM.zeros(5))))
    return control.ss(A, B, np.array([[1.0, 0, 0, 0]]), 0)


def test_linearised_closed_loop_has_eq29_eigenvalues():
    C = np.array([900.0, 1000.0, 1100.0, 1300.0])
    sys = _linear_closed_loop(C)
    poles = np.sort_complex(control.poles(sys))
    expected = np.sort_complex(np.linalg.eigvals(error_matrix(C)))
    np.testing.assert_allclose(poles, expected, rtol=1e-6)
    # The Eq. 31 feedforward makes a constant reference a zero-error equilibrium.
    assert control.dcgain(sys) == pytest.approx(1.0, rel=1e-6)


def test_eigenvalues_approach_minus_C_for_large_gains():
    gaps = []
    for k in (1.0, 10.0, 100.0):
        C = k * np.array([10.0, 20.0, 30.0, 40.0])
        poles = np.sort(np.real(control.poles(_linear_closed_loop(C))))
        gaps.append(np.max(np.abs(poles / -np.sort(C)[::-1] - 1)))
    assert gaps[0] > gaps[1] > gaps[2]
    assert gaps[2] < 1e-3


def test_closed_loop_trajectory_follows_matrix_exponential(case1):
    # Integrate the nonlinear plant under the law (cvodes, tight tolerances) tracking a
    # sine; z(t) must equal expm(A t) z(0).
    law = hydraulic_law(case1)
    plant = plant_function(case1)
    C = np.array([300.0, 400.0, 500.0, 600.0])
    w = 2 * np.pi * 30
    x = ca.SX.sym("x", 4)
    t = ca.SX.sym("t")
    yr = 1.3e-3 + 0.5e-3 * ca.vertcat(ca.sin(w * t), w * ca.cos(w * t), -(w**2) * ca.sin(w * t),
                                       -(w**3) * ca.cos(w * t), w**4 * ca.sin(w * t))
    yr[1:] = yr[1:] - 1.3e-3
    u = law.function(x, yr, C, P)[0]
    scale = np.array([1e-3, 1e-1, 1e6, 1e-1])
    xs = ca.SX.sym("xs", 4)
    xdot = plant(xs * scale, ca.substitute(u, x, xs * scale), P)[0] / scale
    dae = {"x": ca.vertcat(xs, t), "ode": ca.vertcat(ca.substitute(xdot, x, xs * scale), 1)}
    T = 0.01
    integ = ca.integrator("cl", "cvodes", dae, 0, np.linspace(0, T, 11)[1:],
                          {"abstol": 1e-12, "reltol": 1e-12})
    x0 = np.array([1.1e-3, 0.0, 0.5e6, 0.0])
    res = np.asarray(integ(x0=np.r_[x0 / scale, 0.0])["xf"])
    zf = ca.Function("z", [x, t], [law.function(x, yr, C, P)[1]])
    z0 = np.asarray(zf(x0, 0.0)).ravel()
    A = error_matrix(C)
    for k in range(res.shape[1]):
        tk = res[4, k]
        zk = np.asarray(zf(res[:4, k] * scale, tk)).ravel()
        np.testing.assert_allclose(zk, scipy.linalg.expm(A * tk) @ z0, rtol=1e-5,
                                   atol=1e-7 * np.abs(z0).max())


def _chain(n: int) -> ca.Function:
    # A generic n-state chain with state-dependent f_i and g_i.
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", 1)
    rows = []
    for i in range(n - 1):
        rows.append(p[0] * ca.sin(x[i]) + (2 + ca.cos(x[0])) * x[i + 1])
    rows.append(-x[n - 1] ** 3 + (1.5 + x[0] ** 2) * u)
    return ca.Function("chain", [x, u, p], [ca.vertcat(*rows)])


@pytest.mark.parametrize("n", [1, 2, 3, 5])
def test_generic_chains_obey_eq29(n):
    law = derive_backstepping(_chain(n))
    assert law.n == n
    rng = np.random.default_rng(n)
    for _ in range(20):
        x = rng.uniform(-1, 1, n)
        yr = rng.uniform(-1, 1, n + 1)
        C = rng.uniform(1, 10, n)
        zdot, Az = (np.asarray(v).ravel() for v in law.error_rates(x, yr, C, [0.7]))
        np.testing.assert_allclose(zdot, Az, rtol=1e-9, atol=1e-9 * (1 + np.abs(Az).max()))


def test_non_strict_feedback_plant_is_rejected():
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", 1)
    bad = ca.Function("bad", [x, u, p], [ca.vertcat(x[2], x[2], u)])
    with pytest.raises(ValueError, match="xdot\\[0\\] depends on x\\[2\\]"):
        derive_backstepping(bad)
    missing = ca.Function("ms", [x, u, p], [ca.vertcat(x[0], x[2], u)])
    with pytest.raises(ValueError, match="xdot\\[0\\] does not depend on x\\[1\\]"):
        derive_backstepping(missing)
    not_affine_in_u = ca.Function("nu", [x, u, p], [ca.vertcat(x[1], x[2], u**3)])
    with pytest.raises(ValueError, match="not affine in u"):
        derive_backstepping(not_affine_in_u)
    early_u = ca.Function("eu", [x, u, p], [ca.vertcat(x[1] + u, x[2], u)])
    with pytest.raises(ValueError, match="xdot\\[0\\] depends on u"):
        derive_backstepping(early_u)


def test_schedule_variants_agree_at_full_gain(case1):
    law = hydraulic_law(case1)
    C = np.array([900.0, 1000, 1000, 1000])
    x = np.array([1.2e-3, 0.05, 1e6, 0.1])
    yr = np.array([1.3e-3, 0.09, -10.0, -1e3, 1e5])
    u_all = float(scheduled_control(law, x, yr, C, np.ones(4), P, variant="all"))
    u_fb = float(scheduled_control(law, x, yr, C, np.ones(4), P, variant="feedback"))
    assert u_all == pytest.approx(u_fb, rel=1e-9)
    rho = np.full(4, 0.2)
    assert float(scheduled_control(law, x, yr, C, rho, P, variant="all")) != pytest.approx(
        float(scheduled_control(law, x, yr, C, rho, P, variant="feedback")), rel=1e-3
    )
    with pytest.raises(ValueError, match="variant"):
        scheduled_control(law, x, yr, C, rho, P, variant="both")  # type: ignore[arg-type]


def test_operation_count_and_generated_c_roundtrip(case1, tmp_path):
    law = hydraulic_law(case1)
    assert 50 < law.operations < 400
    assert operation_count(law.function) >= law.operations
    # Triad, third leg: generated C, compiled and loaded, agrees with the VM.
    import subprocess

    src = tmp_path / "law.c"
    cg = ca.CodeGenerator(str(src.name), {"with_header": False})
    cg.add(law.function)
    cg.generate(str(tmp_path) + "/")
    so = tmp_path / "law.so"
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", str(src), "-o", str(so)], check=True)
    ext = ca.external("backstepping_law", str(so))
    rng = np.random.default_rng(3)
    C = np.array([900.0, 1000, 1000, 1000])
    for _ in range(50):
        x = [1.3e-3 * (1 + 0.1 * rng.standard_normal()), 0.1 * rng.standard_normal(), 1e6, 0.1]
        yr = [1.3e-3, 0.09, -10.0, -1e3, 1e5]
        assert float(ext(x, yr, C, P)[0]) == pytest.approx(float(law.function(x, yr, C, P)[0]),
                                                           rel=1e-12, abs=1e-12)
