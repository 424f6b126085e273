"""The plant Function against Eq. 1 written out by hand, and its derivatives."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest

from backstep.plant import plant_function


def test_plant_matches_eq1_with_specimen(rig, case1):
    f = plant_function(case1)
    M, b, A, Vt, beta, Kq, tau, K = rig.parameter_vector()
    rng = np.random.default_rng(1)
    for _ in range(20):
        x = np.array([1.3e-3, 0.1, 2e6, 0.2]) * (1 + rng.standard_normal(4))
        u = rng.uniform(-10, 10)
        phi = case1.evaluate(np.array([x[0]]))[0][0]
        expected = [
            x[1],
            (-b * x[1] + A * x[2] - phi) / M,
            4 * beta / Vt * (-A * x[1] + Kq * x[3]),
            -x[3] / tau + K / tau * u,
        ]
        out = f(x=x, u=u, p=rig.parameter_vector())
        np.testing.assert_allclose(np.asarray(out["xdot"]).ravel(), expected, rtol=1e-13)
        assert float(out["force"]) == pytest.approx(phi)


def test_plant_jacobian_against_finite_differences(rig, case1):
    f = plant_function(case1)
    x = ca.SX.sym("x", 4)
    J = ca.Function("J", [x], [ca.jacobian(f(x, 1.0, rig.parameter_vector())[0], x)])
    x0 = np.array([1.3e-3, 0.1, 2e6, 0.2])
    h = np.array([1e-9, 1e-6, 1.0, 1e-7])
    Jn = np.asarray(J(x0))
    for j in range(4):
        e = np.zeros(4)
        e[j] = h[j]
        fd = (np.asarray(f(x0 + e, 1.0, rig.parameter_vector())[0])
              - np.asarray(f(x0 - e, 1.0, rig.parameter_vector())[0])).ravel() / (2 * h[j])
        np.testing.assert_allclose(Jn[:, j], fd, rtol=1e-5, atol=1e-9 * np.abs(Jn).max())


def test_steady_spool_is_K_u(rig, case1):
    f = plant_function(case1)
    K = rig.valve.amplifier_gain_per_V
    out = f(x=[1e-3, 0, 0, K * 3.0], u=3.0, p=rig.parameter_vector())
    assert float(out["xdot"][3]) == pytest.approx(0.0, abs=1e-9)
