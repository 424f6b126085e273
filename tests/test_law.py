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

# Physically scaled random points: states and 30 Hz-like reference derivatives. No
# subnormal numbers (below 2.2e-308: no state of a rig): with a spool at 2.2e-313 the law's
# z4 came out of gradual underflow 6e-9 off the hand derivation's (a CI run, 2026-12-18).
def _real(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_subnormal=False)


x_strategy = st.tuples(
    _real(0.5e-3, 2.0e-3),
    _real(-0.5, 0.5),
    _real(-1.0e7, 1.0e7),
    _real(-1.0, 1.0),
)
yr_strategy = st.tuples(
    _real(0.5e-3, 2.0e-3),
    _real(-0.5, 0.5),
    _real(-500.0, 500.0),
    _real(-1.0e5, 1.0e5),
    _real(-2.0e7, 2.0e7),
)
C_strategy = st.tuples(*[st.floats(10.0, 5000.0)] * 4)
poly_strategy = st.lists(_real(-1.0, 1.0), min_size=2, max_size=6)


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


def _assert_error_dynamics(z, xs, ys, xdot, y_true, Cv, x, yr, integral, unit):  # type: ignore[no-untyped-def]
    """Eq. 29 for an output law: along ``xdot`` (the plant under the law's u) the error
    coordinates ``z`` obey zdot = A(C) z at the point ``x`` (plant state; the integral state
    1e-6 in front when ``integral``) and reference ``yr``, and z1 is the measured tracking
    error (the recursion's front the integral of it)."""
    zdot = ca.jtimes(z, xs, xdot) + ca.jtimes(z, ys[:-1], ys[1:])
    size = ca.mtimes(ca.fabs(ca.jacobian(z, xs)), ca.fabs(xdot)) \
        + ca.mtimes(ca.fabs(ca.jacobian(z, ys[:-1])), ca.fabs(ys[1:]))
    f = ca.Function("f", [xs, ys], [zdot, z, size, y_true])
    xv = np.r_[[1e-6] * integral, x]
    zdot_v, z_v, size_v, y_v = (np.asarray(v).ravel() for v in f(xv, yr))
    assert z_v[int(integral)] == pytest.approx(float(y_v[0]) - yr[0] + (
        Cv[0] * xv[0] if integral else 0.0), rel=1e-9, abs=1e-12 * unit)
    Az = error_matrix(Cv) @ z_v
    scale = np.maximum(size_v + np.abs(error_matrix(Cv)) @ np.abs(z_v), 1e-300)
    assert _rel_err(zdot_v, Az, scale) <= 1e-10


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


# --------------------------------------------------------------------- control modes
from dataclasses import replace as dataclasses_replace  # noqa: E402

from backstep.models import DesignModel  # noqa: E402
from backstep.modes import ControlMode  # noqa: E402

_KF = RIG.value("frame_stiffness_N_per_m")
_LG = RIG.value("extensometer_gauge_length_m")
_SPRINGS = {"elastomer": 0.7e6, "case1-like": 2e6, "steel": 3e8}


def _mode_law(mode: str, model: str, k_s: float, integral: bool, ff: bool = False):
    spec = LinearSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(20.0, k_s))
    m = ControlMode.parse(mode)
    dm = DesignModel.parse(model)
    law = hydraulic_law(spec, model=dm, mode=m, integral=integral, force_feedback=ff)
    p = np.r_[dm.parameters(RIG), [RIG.value(n) for n in m.parameter_names]]
    return spec, dm, law, p


def _independent_plant(dm: DesignModel, k_s: float, c0: float):
    """Eq. 5 (plus the frame as a closed-form series spring) written out again: the force
    on the piston is k_eff x1 + c0 k_f/(k_f + k_s), the deformation (k_f x1 - c0)/(k_f + k_s)."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    M, b, A, Vt, beta, Kq, tau, K = P
    if dm.frame:
        delta = (_KF * x[0] - c0) / (_KF + k_s)
    else:
        delta = x[0]
    force = c0 + k_s * delta
    xdot = ca.vertcat(x[1], (A * x[2] - b * x[1] - force) / M,
                      4 * beta / Vt * (Kq * x[3] - A * x[1]), (K * u - x[3]) / tau)
    return ca.Function("independent", [x, u], [xdot, force, delta / _LG])


_MODE_CASES = [(mode, model, k, integral)
               for mode, model in [("force", "paper"), ("force", "paper+frame"),
                                   ("force-pressure", "paper"), ("strain", "paper+frame"),
                                   ("strain", "paper")]
               for k in _SPRINGS.values() for integral in (False, True)]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=st.sampled_from(_MODE_CASES), x=x_strategy, seed=st.integers(0, 2**32 - 1),
       C=st.tuples(*[st.floats(10.0, 5000.0)] * 5))
def test_each_mode_obeys_eq29_along_an_independent_plant(case, x, seed, C):
    mode, model, k_s, integral = case
    spec, dm, law, p = _mode_law(mode, model, k_s, integral)
    plant = _independent_plant(dm, k_s, 20.0)
    rng = np.random.default_rng(seed)
    unit = {"force": 1e2, "force-pressure": 1e2, "strain": 1e-3}[mode]
    yr = unit * rng.uniform(-1, 1, law.n_ref) * 200.0 ** np.arange(law.n_ref)
    Cv = np.asarray(C[-law.n:])
    xs = ca.SX.sym("x", law.n_state)
    ys = ca.SX.sym("y", law.n_ref)
    xp = xs[int(integral):]
    _, force, strain = plant(xp, 0)
    # The sensors read the independent plant's force and strain along the motion.
    meas = {"force": force, "strain": strain}
    extra = [ca.vertcat(*[meas[n] for n in law.w_names])] if law.n_w else []
    # With the frame the law's first state is the deformation (the series spring in closed
    # form here); the chain rule below runs in the plant's coordinates.
    x_law = ca.vertcat(xs[:int(integral)], (_KF * xp[0] - 20.0) / (_KF + k_s), xp[1:]) \
        if dm.frame else xs
    out = law.function(x_law, ys, Cv, p, *extra)
    u, z = out[0], out[1]
    y_true = {"force": force, "force-pressure": P[2] * xp[2], "strain": strain}[mode]
    xdot_p = plant(xp, u)[0]
    xdot = ca.vertcat(*([y_true - ys[0]] if integral else []), xdot_p)
    _assert_error_dynamics(z, xs, ys, xdot, y_true, Cv, x, yr, integral, unit)


def test_relative_degree_and_chain_start_come_from_the_output():
    for mode, model, rd, j, w in [("displacement", "paper", 4, 0, ()),
                                  ("force", "paper", 4, 0, ("force",)),
                                  ("force-pressure", "paper", 2, 2, ()),
                                  ("strain", "paper+frame", 4, 0, ("strain",))]:
        _, _, law, _ = _mode_law(mode, model, 2e6, integral=True)
        assert (law.relative_degree, law.chain_start, law.w_names) == (rd, j, w)
        assert law.n == rd + 1 and law.n_state == 5 and law.n_ref == rd + 1
    _, _, law, _ = _mode_law("strain", "paper+frame", 2e6, integral=False, ff=True)
    assert law.w_names == ("force", "strain") and law.n == 4
    # An output that depends on u, or on nothing, is refused.
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    q = ca.SX.sym("p", 1)
    rhs = ca.Function("r", [x, u, q], [ca.vertcat(x[1], u)])
    with pytest.raises(ValueError, match="must not depend on u"):
        derive_backstepping(rhs, output=ca.Function("h", [x, u, q], [x[0] + u]))
    with pytest.raises(ValueError, match="depends on no plant state"):
        derive_backstepping(rhs, output=ca.Function("h", [x, u, q], [q[0]]))


def test_strain_with_the_frame_is_not_displacement_times_a_gain():
    # Without the frame, strain is x1 / L_g; with it, (k_f x1 - c0)/(k_f + k_s) / L_g: the
    # model's strain at the law's state for the piston at x1 says so, for a steel bar.
    for model, expect in [("paper", lambda x1: x1 / _LG),
                          ("paper+frame", lambda x1: (_KF * x1 - 20.0) / (_KF + 3e8) / _LG)]:
        _, dm, law, p = _mode_law("strain", model, 3e8, integral=False)
        for x1 in (2e-5, 1e-4, 3e-4):
            q = law.to_law_state([x1, 0, 0, 0], p)
            w = np.asarray(law.sensors(q, p)).ravel()
            assert w[0] == pytest.approx(expect(x1), rel=1e-12)
            # Back to the piston: x1 = delta + phi(delta)/k_f.
            assert float(law.to_plant_state(q, p)[0]) == pytest.approx(x1, rel=1e-12)


def test_frame_deformation_ad_matches_finite_differences_and_implicit_derivative(case1):
    dm = DesignModel.parse("orifice+frame")
    x = ca.SX.sym("x")
    p = ca.SX.sym("p", len(dm.parameter_names))
    d = dm.specimen_deformation(x, p, case1)
    d1 = ca.jacobian(d, x)
    d2 = ca.jacobian(d1, x)
    f = ca.Function("d", [x, p], [d, d1, d2])
    pv = dm.parameters(RIG)
    for x1 in np.linspace(0.8e-3, 1.8e-3, 6):
        dv, d1v, d2v = (float(v) for v in f(x1, pv))
        phi, dphi, ddphi = (float(v[0]) for v in case1.evaluate(np.array([dv])))
        assert _KF * (x1 - dv) == pytest.approx(phi, rel=1e-12)
        # Implicit function theorem: delta' = k_f/(k_f + phi'), delta'' = -phi'' delta'^3/k_f.
        assert d1v == pytest.approx(_KF / (_KF + dphi), rel=1e-10)
        assert d2v == pytest.approx(-ddphi * d1v**3 / _KF, rel=1e-6)
        h = 1e-7
        fd = (float(f(x1 + h, pv)[0]) - float(f(x1 - h, pv)[0])) / (2 * h)
        assert d1v == pytest.approx(fd, rel=1e-7)


@pytest.mark.parametrize("mode,model", [("force", "orifice+frame"), ("strain", "orifice+frame"),
                                        ("force-pressure", "orifice")])
def test_mode_law_gradient_ad_matches_finite_differences(case1, mode, model):
    m, dm = ControlMode.parse(mode), DesignModel.parse(model)
    law = hydraulic_law(case1, model=dm, mode=m, integral=True)
    p = np.r_[dm.parameters(RIG), [RIG.value(n) for n in m.parameter_names]]
    xs = ca.SX.sym("x", law.n_state)  # the law's coordinates (delta first with the frame)
    w = [np.asarray(law.sensors([1.3e-3, 0, 0, 0], p)).ravel()] if law.n_w else []
    yr = np.r_[{"force": 300.0, "force-pressure": 300.0, "strain": 1e-3}[mode],
               np.zeros(law.n_ref - 1)]
    C = np.r_[300.0, 900.0, 1000.0, 1000.0, 1000.0][-law.n:]
    u = law.function(xs, yr, C, p, *w)[0]
    g = ca.Function("g", [xs], [u, ca.jacobian(u, xs)])
    x0 = np.array([1e-6, 1.3e-3, 0.02, 1.5e6, 0.05])
    grad = np.asarray(g(x0)[1]).ravel()
    step = 1e-6 * np.array([1e-5, 1e-3, 0.1, 1e6, 0.1])
    for i in range(law.n_state):
        e = np.zeros(law.n_state)
        e[i] = step[i]
        fd = (float(g(x0 + e)[0]) - float(g(x0 - e)[0])) / (2 * step[i])
        assert grad[i] == pytest.approx(fd, rel=1e-5, abs=1e-9 * abs(grad).max() * 1e3)


def test_force_from_pressures_zero_dynamics_are_the_loaded_mass_and_stable(case1):
    dm = DesignModel.parse("orifice+leakage+friction")
    law = hydraulic_law(case1, model=dm, mode=ControlMode("force", "pressure"))
    p = dm.parameters(RIG)
    M = RIG.actuator.mass_kg
    zd = law.zero_dynamics
    for x1 in np.linspace(*case1.valid_range_m, 5):
        rate, J = (np.asarray(v) for v in zd([x1, 0.0], [300.0, 0, 0], p))
        # M x1'' = F_r - b x1' - phi(x1) - F_c sgn(x1') (the friction's slope at v = 0).
        phi, dphi, _ = (float(v[0]) for v in case1.evaluate(np.array([x1])))
        assert rate.ravel()[1] == pytest.approx((300.0 - phi) / M, rel=1e-9)
        assert J[1, 0] == pytest.approx(-dphi / M, rel=1e-9)
        assert np.all(np.linalg.eigvals(J).real < 0)
    # Integrated from rest away from equilibrium, x1 settles where phi(x1) = F_r.
    import scipy.integrate

    sol = scipy.integrate.solve_ivp(
        lambda t, s: np.asarray(zd(s, [300.0, 0, 0], p)[0]).ravel(), (0, 0.2),
        [0.9e-3, 0.0], rtol=1e-9, atol=1e-12, method="LSODA")
    assert float(case1.evaluate(sol.y[0, -1:])[0][0]) == pytest.approx(300.0, rel=1e-4)
    assert abs(sol.y[1, -1]) < 1e-6
    # A negative stiffness would make them unstable: the law refuses it, naming why.
    soft = LinearSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(500.0, -1e5))
    with pytest.raises(ValueError, match="positive specimen stiffness.*zero dynamics"):
        hydraulic_law(soft, mode=ControlMode("force", "pressure"))


def test_force_control_refuses_zero_or_negative_stiffness():
    for k in (0.0, -2e5):
        spec = LinearSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(100.0, k))
        with pytest.raises(ValueError, match=r"positive specimen stiffness: phi'\(x1\) = .*"
                                             r"N/m at x1 = .* mm.*divides by it"):
            hydraulic_law(spec, mode=ControlMode("force"))
        # Displacement and strain control do not divide by it.
        hydraulic_law(spec)
        hydraulic_law(spec, mode=ControlMode("strain"), model=DesignModel.parse("paper+frame"))
    # A stiffening curve whose slope turns negative inside the valid range is found too.
    bump = PolynomialSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(0.0, 4e5, -3e8))
    with pytest.raises(ValueError, match="at x1 = 2 mm"):
        hydraulic_law(bump, mode=ControlMode("force"))


def test_mode_reference_state_inverts_the_output(case1):
    for mode, model, yr0 in [("force", "orifice+leakage+friction+frame", 300.0),
                             ("force-pressure", "orifice+leakage+friction", 300.0),
                             ("strain", "orifice+leakage+friction+frame", 1e-3)]:
        m, dm = ControlMode.parse(mode), DesignModel.parse(model)
        law = hydraulic_law(case1, model=dm, mode=m, integral=True)
        p = np.r_[dm.parameters(RIG), [RIG.value(n) for n in m.parameter_names]]
        xr, u, step = (np.asarray(v).ravel() for v in law.reference_state_function(
            np.r_[yr0, np.zeros(law.n_ref - 1)], p))
        assert np.all(step < 1e-9 * np.r_[1, 1e-3, 0.1, 1e6, 0.1])
        # x_ref is the plant's (the piston position); the sensors read the law's state.
        w = np.asarray(law.sensors(law.to_law_state(xr[1:], p), p)).ravel()
        y = P[2] * xr[3] if mode == "force-pressure" else w[0]
        assert y == pytest.approx(yr0, rel=1e-9)
        # At rest: the pressure holds the force the specimen and frame put on the piston.
        force = float(dm.piston_force(case1, p)(xr[1]))
        assert P[2] * xr[3] == pytest.approx(force, rel=1e-3)


@pytest.mark.parametrize("mode", ["force", "strain", "displacement"])
def test_frame_law_in_deformation_coordinates_equals_the_piston_coordinates_law(case1, mode):
    # The +frame law runs on (delta, x2, x3, x4) with x1 = delta + phi(delta)/k_f explicit.
    # Derived again here in the piston's coordinates, with delta(x1) by unrolled Newton
    # inside the AD recursion, the same command comes out (a change of coordinates).
    m, dm = ControlMode.parse(mode), DesignModel.parse("orifice+frame")
    dm = dataclasses_replace(dm, frame_newton_steps=6)
    law = hydraulic_law(case1, model=dm, mode=m)
    names = dm.parameter_names + m.parameter_names
    nm = len(dm.parameter_names)
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u")
    q = ca.SX.sym("p", len(names))
    w = ca.SX.sym("w", 2)
    rhs = dm.rhs(x, u, q[:nm], dm.piston_force(case1, q[:nm]))
    if mode == "force":
        h = dm.piston_force(case1, q[:nm])
        y = w[0] + h(x[0]) - h(w[1])
    elif mode == "strain":
        def h(v):  # type: ignore[no-untyped-def]
            return dm.specimen_deformation(v, q[:nm], case1) / q[nm]

        y = w[0] + h(x[0]) - h(w[1])
    else:
        y = x[0] + 0 * w[0]
    old = derive_backstepping(ca.Function("r", [x, u, q, w], [rhs]),
                              output=ca.Function("h", [x, u, q, w], [y]),
                              frozen_to_state={1: 0})
    p = np.r_[dm.parameters(RIG), [RIG.value(n) for n in m.parameter_names]]
    rng = np.random.default_rng(3)
    for _ in range(20):
        xp = np.array([rng.uniform(0.9e-3, 1.7e-3), rng.uniform(-0.1, 0.1),
                       rng.uniform(-2e6, 4e6), rng.uniform(-0.1, 0.1)])
        q0 = np.asarray(law.to_law_state(xp, p)).ravel()
        meas = float(np.asarray(law.sensors(q0, p)).ravel()[0]) if law.n_w else 0.0
        yr = rng.normal(size=5) * np.r_[100, 1e4, 1e6, 1e8, 1e10] * (
            1e-5 if mode == "strain" else 1e-6 if mode == "displacement" else 1.0)
        C = rng.uniform(200, 2000, 4)
        u_new = law.control(q0, yr, C, p, *([meas] if law.n_w else []))
        u_old = float(old.function(xp, yr, C, p, meas)[0])
        assert u_new == pytest.approx(u_old, rel=1e-6, abs=1e-9)


# ------------------------------------------------------- the quasi-static chain (stiff specimens)
def _reduced_plant(frame: bool, k_s: float, c0: float):
    """The quasi-static chain of Eq. 5 written out again for a linear specimen: the load
    train carries A P_L, so the piston moves as A P_L' / k (k: specimen, in series with the
    frame if it is modelled) and P_L' = 4 beta/V_t K' x4 k / (k + 4 beta A^2 / V_t)."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    M, b, A, Vt, beta, Kq, tau, K = P
    k = k_s * _KF / (k_s + _KF) if frame else k_s
    kh = 4 * beta * A**2 / Vt
    piston = c0 + (k_s * _KF / (k_s + _KF) * x[0] if frame else k_s * x[0])
    xdot = ca.vertcat(x[1], (A * x[2] - b * x[1] - piston) / M,
                      4 * beta / Vt * Kq * x[3] * k / (k + kh), (K * u - x[3]) / tau)
    force = A * x[2]
    return ca.Function("reduced", [x, u], [xdot, force, (force - c0) / k_s / _LG])


_QS_CASES = [(mode, model, k, integral)
             for mode in ("force", "force-pressure", "strain")
             for model in ("paper+quasistatic", "paper+frame+quasistatic")
             for k in (_SPRINGS["case1-like"], _SPRINGS["steel"]) for integral in (False, True)]


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(case=st.sampled_from(_QS_CASES), x=x_strategy, seed=st.integers(0, 2**32 - 1),
       C=st.tuples(*[st.floats(10.0, 5000.0)] * 3))
def test_quasi_static_chain_obeys_eq29_along_an_independent_reduced_plant(case, x, seed, C):
    mode, model, k_s, integral = case
    spec, dm, law, p = _mode_law(mode, model, k_s, integral)
    assert (law.relative_degree, law.chain_start, law.n) == (2, 2, 2 + integral)
    plant = _reduced_plant(dm.frame, k_s, 20.0)
    rng = np.random.default_rng(seed)
    unit = {"force": 1e2, "force-pressure": 1e2, "strain": 1e-3}[mode]
    yr = unit * rng.uniform(-1, 1, law.n_ref) * 200.0 ** np.arange(law.n_ref)
    Cv = np.asarray(C[-law.n:])
    xs = ca.SX.sym("x", law.n_state)
    ys = ca.SX.sym("y", law.n_ref)
    xp = xs[int(integral):]
    _, force, strain = plant(xp, 0)
    meas = {"force": force, "strain": strain}
    extra = [ca.vertcat(*[meas[n] for n in law.w_names])] if law.n_w else []
    out = law.function(xs, ys, Cv, p, *extra)
    u, z = out[0], out[1]
    # The law reads neither the position nor the velocity.
    assert not ca.depends_on(u, xp[0]) and not ca.depends_on(u, xp[1])
    y_true = {"force": force, "force-pressure": force, "strain": strain}[mode]
    xdot = ca.vertcat(*([y_true - ys[0]] if integral else []), plant(xp, u)[0])
    _assert_error_dynamics(z, xs, ys, xdot, y_true, Cv, x, yr, integral, unit)


@pytest.mark.parametrize("mode", ["force", "strain", "force-pressure"])
def test_quasi_static_law_gradient_ad_matches_finite_differences(mode):
    # A progressive specimen (its inverse is unrolled Newton) on the richest chain.
    spec = PolynomialSpecimen(valid_range_m=(0.0, 3e-5), coefficients_N=(0.0, 1e8, 5e12))
    m, dm = ControlMode.parse(mode), DesignModel.parse(
        "orifice+null+leakage+friction+frame+quasistatic")
    law = hydraulic_law(spec, model=dm, mode=m, integral=True)
    p = np.r_[dm.parameters(RIG), [RIG.value(n) for n in m.parameter_names]]
    xs = ca.SX.sym("x", law.n_state)
    w = [np.asarray(law.sensors([1e-5, 0, 0, 0], p)).ravel()] if law.n_w else []
    yr = np.r_[{"force": 900.0, "force-pressure": 900.0, "strain": 1e-4}[mode], 1e3, 1e5][
        :law.n_ref]
    C = np.array([300.0, 900.0, 1000.0])
    u = law.function(xs, yr, C, p, *w)[0]
    g = ca.Function("g", [xs], [u, ca.jacobian(u, xs)])
    x0 = np.array([1e-6, 1e-5, 1e-3, 2.5e6, 3e-3])
    grad = np.asarray(g(x0)[1]).ravel()
    assert grad[1] == 0 and grad[2] == 0  # position and velocity: not read
    step = np.array([1e-2, 0.0, 0.0, 1.0, 1e-7])  # xi (N s), P_L (Pa), spool
    for i in (0, 3, 4):
        e = np.zeros(law.n_state)
        e[i] = step[i]
        fd = (float(g(x0 + e)[0]) - float(g(x0 - e)[0])) / (2 * step[i])
        assert grad[i] == pytest.approx(fd, rel=1e-5)


def test_quasi_static_zero_dynamics_are_the_loaded_mass_and_stable():
    # M x1'' + b x1' + F_c(x1') + phi_s(x1) = F_r on z1 = 0: Hurwitz for phi' > 0.
    spec = LinearSpecimen(valid_range_m=(2e-6, 25e-6), coefficients_N=(-300.0, 3e8))
    dm = DesignModel.parse("orifice+null+leakage+friction+frame+quasistatic")
    for mode in ("force", "force-pressure"):
        law = hydraulic_law(spec, model=dm, mode=ControlMode.parse(mode), integral=True)
        assert law.zero_dynamics is not None
        p = dm.parameters(RIG)
        for F in (700.0, 3700.0, 6700.0):
            x_ref, _, _ = (np.asarray(v) for v in law.reference_state_function(
                np.r_[F, 0.0, 0.0], p))
            x1 = float(x_ref.ravel()[1])
            rate, J = (np.asarray(v) for v in law.zero_dynamics([x1, 0.0], np.r_[F, 0, 0], p))
            assert np.abs(rate).max() < 1e-6 * F
            eig = np.linalg.eigvals(J)
            assert eig.real.max() < 0
            # Series stiffness of the bar (300 MN/m) and the frame (50 MN/m): k_s/M.
            k_s = 3e8 * _KF / (3e8 + _KF)
            assert np.prod(eig).real == pytest.approx(k_s / RIG.value("mass_kg"), rel=1e-3)


def test_quasi_static_chain_is_refused_where_it_does_not_apply():
    spec = LinearSpecimen(valid_range_m=(0, 2e-5), coefficients_N=(0.0, 3e8))
    dm = DesignModel.parse("orifice+quasistatic")
    with pytest.raises(ValueError, match="quasi-static chain is for force and strain control"):
        hydraulic_law(spec, model=dm)
    with pytest.raises(ValueError, match="force feedback is a displacement-law option"):
        hydraulic_law(spec, model=dm, mode=ControlMode("force"), force_feedback=True)
    negative = LinearSpecimen(valid_range_m=(0, 2e-5), coefficients_N=(0.0, -3e8))
    with pytest.raises(ValueError, match="positive specimen stiffness"):
        hydraulic_law(negative, model=dm, mode=ControlMode("force"))
