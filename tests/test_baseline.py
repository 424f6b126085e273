"""The baselines designed with python-control: the PI position loop and the PIDF force loop."""

from __future__ import annotations

import dataclasses
import math
import warnings

import control
import numpy as np
import pytest
import scipy.signal

from backstep.baseline import (
    PIDFForceController,
    _sampled_force_loop,
    linearised_force_plant,
    linearised_plant,
    tune_pi,
    tune_pidf,
)
from backstep.reference import SineReference
from backstep.simulation import SimulationOptions, simulate
from backstep.specimen import LinearSpecimen
from backstep.specimens import paper_case1
from backstep.validation import validation_plant


def test_linearised_plant_dc_gain_and_order(rig, case1):
    sys = linearised_plant(rig, case1, 1.3e-3)
    assert sys.nstates == 4
    # Spool x4 -> K u, flow K' x4 = A x2 at steady state: the position integrates.
    poles = control.poles(sys)
    assert np.sum(np.abs(poles) < 1e-6) == 1


@pytest.mark.slow  # a PI design search with margins
def test_pi_meets_margins_and_is_the_largest(rig, case1):
    tuning = tune_pi(rig, case1, 1.3e-3)
    assert tuning.gain_margin_dB >= 6 and tuning.phase_margin_deg >= 45
    assert tuning.crossover_Hz > 5
    with pytest.raises(ValueError, match="margins"):
        tune_pi(rig, case1, 1.3e-3, phase_margin_deg=89.9, gain_margin_dB=80)


# --- the PIDF force baseline -------------------------------------------------------------





@pytest.fixture(scope="module")
def pidf(rig, case1):  # type: ignore[no-untyped-def]
    return tune_pidf(rig, case1, 450.0)


def test_force_plant_integrates_with_the_series_stiffness(rig, case1):
    sys = linearised_force_plant(rig, case1, 450.0)
    k = float(np.asarray(sys.C)[0, 0])
    d = 1.0e-3  # Case 1's stiffness where it carries 450 N, by finite differences
    for _ in range(30):
        phi, dphi, _ = case1.evaluate(np.array([d]))
        d -= (phi[0] - 450.0) / dphi[0]
    assert k == pytest.approx(float(case1.evaluate(np.array([d]))[1][0]), rel=1e-9)
    # One integrator (valve flow -> velocity -> force): G0 = K K' k / (A (1 + k / k_h)),
    # the flow that goes into the ramping oil column's compression (k_h = 4 beta A^2 / V_t)
    # not moving the piston.
    assert np.sum(np.abs(control.poles(sys)) < 1e-6) == 1
    s = 1e-4
    G0 = float(np.real(s * control.evalfr(sys[0, 0], s)))
    A = rig.actuator.area_m2
    k_h = 4 * rig.fluid.bulk_modulus_Pa * A**2 / rig.actuator.total_volume_m3
    assert G0 == pytest.approx(rig.valve.amplifier_gain_per_V * rig.valve.flow_gain_m3_per_s * k
                               / (A * (1 + k / k_h)), rel=1e-4)
    kf = 5e6
    stiff = linearised_force_plant(rig, case1, 450.0, frame_stiffness_N_per_m=kf)
    assert float(np.asarray(stiff.C)[0, 0]) == pytest.approx(1 / (1 / k + 1 / kf), rel=1e-12)
    with pytest.raises(ValueError, match="positive stiffness"):
        linearised_force_plant(rig, LinearSpecimen(valid_range_m=(0, 1e-3), coefficients_N=(450.0, -1e5)),
                               450.0)


def test_pidf_margins_agree_with_python_control(rig, case1, pidf):
    """The tuner's grid margins against python-control's on the same sampled loop."""
    c = pidf.controller
    assert pidf.gain_margin_dB >= 6 and pidf.phase_margin_deg >= 45
    T = 1 / rig.limits.sample_rate_Hz
    A, B, C = _sampled_force_loop(rig, linearised_force_plant(rig, case1, 450.0), 0, c.kdp_V_per_Pa,
                                  c.dp_highpass_Hz)
    inner = control.ss2tf(control.ss(A, B, C, 0.0, T))
    z = control.tf([1, 0], [1], T)
    a = math.exp(-2 * math.pi * c.derivative_filter_Hz * T)
    pidf_tf = c.kp_V_per_N + c.ki_V_per_N_s * T * z / (z - 1) \
        + c.kd_V_s_per_N * (1 - a) * (z - 1) / (T * (z - a))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, _, _, wc, _ = control.stability_margins(pidf_tf * inner)
    assert 20 * math.log10(gm) == pytest.approx(pidf.gain_margin_dB, abs=0.05)
    assert pm == pytest.approx(pidf.phase_margin_deg, abs=0.2)
    assert wc / (2 * math.pi) == pytest.approx(pidf.crossover_Hz, rel=2e-3)
    # The largest crossover by the grid: the next kp step up breaks a margin.
    assert pidf.crossover_Hz > 30  # faster than the 30 Hz test
    # Feed-forward: the inverse of the integrating gain.
    s = 1e-4
    G0 = float(np.real(s * control.evalfr(linearised_force_plant(rig, case1, 450.0)[0, 0], s)))
    assert c.kff_V_s_per_N == pytest.approx(1 / G0, rel=1e-3)
    with pytest.raises(ValueError, match="margins"):
        tune_pidf(rig, case1, 450.0, gain_margin_dB=60.0, phase_margin_deg=89.0)


def test_pidf_step_is_the_law_it_was_tuned_as(rig):
    """The CasADi step against scipy filters of the PIDF, feed-forward and Delta-P terms."""
    c = PIDFForceController(2e-3, 0.15, 1e-6, 4e-6, 1e-8, derivative_filter_Hz=400.0,
                            dp_highpass_Hz=10.0)
    st = c.structure
    step = st.step_function(rig, saturate=False)
    T = 1 / rig.limits.sample_rate_Hz
    rng = np.random.default_rng(1)
    n = 400
    force, dp = 100 * rng.standard_normal(n), 1e5 * rng.standard_normal(n)
    ref = np.zeros((5, n))
    ref[0], ref[1] = 50 * rng.standard_normal(n), 1e4 * rng.standard_normal(n)
    xc = st.initial_state(np.array([0.0, 0.0, 0.0, 0.0]), np.zeros(5))
    xc[1] = 0.0  # e_prev = 0: a causal filter from rest
    u = np.zeros(n)
    for k in range(n):
        y = np.array([0.0, dp[k], 0.0, force[k]])
        xc, _, uk, _ = (np.asarray(v).ravel() for v in step(xc, y, 0.0, ref[:, k], np.ones(5),
                                                             c.gain_vector(), np.zeros(0)))
        u[k] = uk[0]
    e = ref[0] - force
    a_d, a_h = math.exp(-2 * math.pi * 400.0 * T), math.exp(-2 * math.pi * 10.0 * T)
    i_term = scipy.signal.lfilter([T], [1, -1], e)
    d_term = scipy.signal.lfilter([(1 - a_d) / T, -(1 - a_d) / T], [1, -a_d], e)
    dp0 = np.r_[0.0, dp]  # the filter starts from the first reading (dp_prev = 0 here)
    h = scipy.signal.lfilter([a_h, -a_h], [1, -a_h], dp0)[1:]
    oracle = c.kp_V_per_N * e + c.ki_V_per_N_s * i_term + c.kd_V_s_per_N * d_term \
        + c.kff_V_s_per_N * ref[1] - c.kdp_V_per_Pa * h
    np.testing.assert_allclose(u, oracle, rtol=1e-9, atol=1e-12)


@pytest.mark.parametrize("bad", [{"kp_V_per_N": -1.0}, {"kdp_V_per_Pa": float("nan")},
                                 {"dp_highpass_Hz": 0.0}, {"delay_samples": 2}])
def test_pidf_refuses_bad_values(bad):  # type: ignore[no-untyped-def]
    field = next(iter(bad))
    with pytest.raises(ValueError, match=f"PIDFForceController.{field}"):
        PIDFForceController(**{"kp_V_per_N": 1e-3, **bad})


def test_pidf_tracks_force_on_the_validation_plant(rig, pidf):
    """30 Hz, 100-800 N on the two-chamber plant with Case 1's truth, noise and ADCs: the
    tuned loop is stable and within its limits, and the feed-forward is what makes it track
    (without it the error is several times larger)."""
    entry = paper_case1(rig)
    plant = validation_plant(rig, entry.truth)
    ref = SineReference(30.0, 100.0, 800.0)
    F0 = float(ref.evaluate(np.array([0.0]))[0, 0])
    x0 = (entry.deformation_at(F0), 0.0, F0 / rig.actuator.area_m2, 0.0)
    opts = SimulationOptions(duration_s=0.3, noise=True, quantise=True, initial_state=x0)

    def peak(ctrl):  # type: ignore[no-untyped-def]
        res = simulate(rig, ctrl, ref, plant=plant, options=opts)
        force = np.asarray(plant.load_train.map(res.t.size)(res.x, plant.parameters)[0]).ravel()
        sel = res.t >= 0.3 - 5 / 30
        assert np.max(np.abs(res.u_cmd)) < rig.limits.u_max_V
        return np.max(np.abs(force - res.reference[0])[sel]) / 700.0

    with_ff = peak(pidf.controller)
    without = peak(dataclasses.replace(pidf.controller, kff_V_s_per_N=0.0))
    assert 0.01 < with_ff < 0.3
    assert without > 2 * with_ff
