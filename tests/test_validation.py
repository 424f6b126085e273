"""The validation plant: agreement with the design model where it should, and not elsewhere."""

from __future__ import annotations

import casadi as ca
import control
import numpy as np
import pytest

from backstep.validation import (
    VALIDATION_PARAMETER_NAMES,
    ValidationSpecimen,
    model_plant,
    validation_plant,
)


def test_first_order_valve_fits_true_valve_to_100_Hz(rig):
    wn = 2 * np.pi * rig.valve.true_natural_frequency_Hz
    z = rig.valve.true_damping_ratio
    true = control.tf([wn**2], [1, 2 * z * wn, wn**2])
    first = control.tf([1], [rig.valve.time_constant_s, 1])
    w = 2 * np.pi * np.array([10, 30, 100])
    mt, pt, _ = control.frequency_response(true, w)
    mf, pf, _ = control.frequency_response(first, w)
    assert np.max(np.abs(20 * np.log10(mt / mf))) < 1.5  # dB, "good to about 100 Hz"
    assert np.max(np.abs(np.degrees(pt - pf))) < 5.0
    w_hi = 2 * np.pi * 400
    assert abs(np.degrees(control.frequency_response(true, [w_hi])[1][0]
                          - control.frequency_response(first, [w_hi])[1][0])) > 30


def test_validation_plant_reduces_to_model_without_extras(rig, case1):
    vp = validation_plant(rig, ValidationSpecimen(case1, 0.0, 0.0, 1e-3),
                          leakage_m3_per_s_Pa=0.0, coulomb_friction_N=0.0)
    mp = model_plant(rig, case1)
    x = np.array([1.2e-3, 0.05, 1.0e5, 0.01])
    xv = np.r_[x, 0.0, 0.0]
    p = vp.parameters.copy()
    p[VALIDATION_PARAMETER_NAMES.index("supply_pressure_Pa")] = 1e15  # no orifice drop
    fv = np.asarray(vp.rhs(xv, 0.1, p)[0]).ravel()
    fm = np.asarray(mp.rhs(x, 0.1, mp.parameters)[0]).ravel()
    # The orifice root is smoothed within 1 % of P_s: (1 + 1e-4)^(-1/4) - 1 = -2.5e-5.
    np.testing.assert_allclose(fv[:3], fm[:3], rtol=3e-5)


def test_orifice_flow_falls_with_load_and_reverses_past_supply(rig):
    vp = validation_plant(rig, leakage_m3_per_s_Pa=0.0)
    p = vp.parameters
    Ps = rig.supply_pressure_Pa

    def pdot(PL: float, xv: float) -> float:
        return float(vp.rhs(np.array([1e-3, 0, PL, xv, 0, 0]), 0, p)[0][2])

    assert pdot(0.5 * Ps, 0.1) < pdot(0.0, 0.1)
    assert pdot(0.5 * Ps, 0.1) == pytest.approx(pdot(0.0, 0.1) * np.sqrt(0.5), rel=0.02)
    assert pdot(1.5 * Ps, 0.1) < 0  # flow back to supply
    x = ca.SX.sym("x", 6)
    J = ca.Function("J", [x], [ca.jacobian(vp.rhs(x, 0.0, p)[0], x)])
    assert np.all(np.isfinite(np.asarray(J(np.array([1e-3, 0, Ps, 0.0, 0, 0])))))


def test_cyclic_test_shows_hysteresis(rig, case1):
    spec = ValidationSpecimen(case1)
    x, f = spec.cyclic_test(0.8e-3, 1.8e-3, 5.0, cycles=2)
    mid = np.argmin(np.abs(x[: x.size // 4] - 1.3e-3))
    mid_down = x.size // 4 + np.argmin(np.abs(x[x.size // 4: x.size // 2] - 1.3e-3))
    # Loading above unloading (an energy loss): 2 (c v + k_m tau_m v) at speed v.
    v = 2 * (1.8e-3 - 0.8e-3) * 5.0
    loop = 2 * (spec.damping_N_s_per_m + spec.maxwell_stiffness_N_per_m
                * spec.maxwell_time_constant_s) * v
    assert f[mid] - f[mid_down] == pytest.approx(loop, rel=0.05)


def test_initial_state_and_names(rig):
    vp = validation_plant(rig)
    x = vp.initial_state(np.array([1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_array_equal(x, [1, 2, 3, 4, 0, 0])
    assert len(VALIDATION_PARAMETER_NAMES) == vp.parameters.size == 16
