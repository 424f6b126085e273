"""References: analytic derivatives, the prefilter's exact derivatives, CSV, feasibility."""

from __future__ import annotations

import numpy as np
import pytest

from backstep.law import hydraulic_law
from backstep.reference import (
    FilteredProfile,
    SineReference,
    SweptSineReference,
    check_feasibility,
    profile_from_csv,
    ramp_hold,
    reference_from_dict,
    trapezoid,
    triangle,
)


def test_sine_derivatives_are_analytic():
    ref = SineReference(30.0, 0.8e-3, 1.8e-3, 0.3)
    t = np.linspace(0, 0.1, 57)
    w = 2 * np.pi * 30
    ph = w * t + 0.3
    amp = 0.5e-3
    expected = np.vstack([1.3e-3 + amp * np.sin(ph), amp * w * np.cos(ph),
                          -amp * w**2 * np.sin(ph), -amp * w**3 * np.cos(ph), amp * w**4 * np.sin(ph)])
    np.testing.assert_allclose(ref.evaluate(t), expected, rtol=1e-12, atol=1e-15)
    assert ref.period_s == pytest.approx(1 / 30)


def test_swept_sine_derivatives_against_differences():
    ref = SweptSineReference(5.0, 50.0, 1.0, 0.8e-3, 1.8e-3)
    t = np.linspace(0.1, 0.9, 33)
    h = 1e-6
    y, yp, ym = ref.evaluate(t), ref.evaluate(t + h), ref.evaluate(t - h)
    for k in range(4):
        np.testing.assert_allclose(y[k + 1], (yp[k] - ym[k]) / (2 * h), rtol=1e-5,
                                   atol=1e-6 * np.abs(y[k + 1]).max())


def test_swept_sine_holds_f1_after_the_sweep():
    ref = SweptSineReference(5.0, 50.0, 1.0, 0.8e-3, 1.8e-3)
    t = np.linspace(1.0, 1.2, 2001)
    y = ref.evaluate(t)
    amp, mid = 0.5e-3, 1.3e-3
    # y = mid + amp sin(theta): the phase rate is 2 pi f1 everywhere after the sweep.
    rate = np.hypot(y[1], 2 * np.pi * 50.0 * (y[0] - mid))
    np.testing.assert_allclose(rate, 2 * np.pi * 50.0 * amp, rtol=1e-9)
    # Continuous across the junction (value and first derivative).
    a, b = ref.evaluate(np.array([1.0 - 1e-9])), ref.evaluate(np.array([1.0 + 1e-9]))
    np.testing.assert_allclose(a[:2], b[:2], rtol=1e-6, atol=1e-9)


@pytest.mark.parametrize("profile", [
    ramp_hold(0.8e-3, 1.8e-3, 0.05, 0.1),
    triangle(0.8e-3, 1.8e-3, 10.0, 2),
    trapezoid(0.8e-3, 1.8e-3, 5.0, 2),
])
def test_prefiltered_profiles_have_consistent_bounded_derivatives(profile):
    t = np.arange(0, 0.2, 1e-4)
    y = profile.evaluate(t)
    assert np.all(np.isfinite(y))
    # Each row is the derivative of the previous one (trapezoidal integration check).
    for k in range(4):
        integrated = y[k, 0] + np.concatenate([[0], np.cumsum(0.5 * (y[k + 1, 1:] + y[k + 1, :-1]) * 1e-4)])
        np.testing.assert_allclose(integrated, y[k], atol=2e-3 * (np.ptp(y[k]) + 1e-12))
    # Critically damped: no overshoot beyond the profile's levels.
    lo, hi = min(profile.values_m), max(profile.values_m)
    assert y[0].max() <= hi + 1e-9 and y[0].min() >= lo - 1e-9
    # The 4th derivative is continuous: its largest increment shrinks with the step.
    fine = profile.evaluate(np.arange(0, 0.2, 1e-5))
    assert np.abs(np.diff(fine[4])).max() < 0.2 * np.abs(np.diff(y[4])).max()


def test_prefilter_settles_to_the_hold_value():
    ref = ramp_hold(0.0, 1e-3, 0.01, 0.2, smoothing_Hz=100)
    y = ref.evaluate(np.array([0.0, 0.1, 0.2]))
    assert y[0, -1] == pytest.approx(1e-3, rel=1e-6)
    assert abs(y[1, -1]) < 1e-9


def test_csv_profile_units_and_errors(tmp_path):
    good = tmp_path / "p.csv"
    good.write_text("time_s,displacement_mm\n0,0.8\n0.1,1.8\n0.2,1.8\n")
    p = profile_from_csv(good)
    assert p.values_m == pytest.approx((0.8e-3, 1.8e-3, 1.8e-3))
    volts = tmp_path / "v.csv"
    volts.write_text("time_s,displacement_V\n0,0.8\n0.1,1.8\n")
    assert profile_from_csv(volts, displacement_V_per_m=1000.0).values_m[1] == pytest.approx(1.8e-3)
    cases = {
        "": "empty file",
        "t,x\n0,1\n": "time_s",
        "time_s,displacement_in\n0,1\n1,2\n": "unit must be m or mm",  # V only with a calibration
        "time_s,displacement_mm\n0,1\n1,abc\n": "line 3",
        "time_s,displacement_mm\n0,1\n": "at least 2 data rows",
        "time_s,displacement_mm\n0,1\n0,2\n": "increase strictly",
    }
    for text, match in cases.items():
        f = tmp_path / "bad.csv"
        f.write_text(text)
        with pytest.raises(ValueError, match=match):
            profile_from_csv(f)
    with pytest.raises(ValueError, match="calibration"):
        profile_from_csv(volts)
    with pytest.raises(ValueError, match="missing.csv: file not found"):
        profile_from_csv(tmp_path / "missing.csv")


def test_reference_dict_round_trip_and_validation():
    for ref in [SineReference(30.0, 0.8e-3, 1.8e-3), triangle(0.0, 1e-3, 5.0, 1),
                SweptSineReference(1.0, 10.0, 1.0, 0.0, 1e-3)]:
        again = reference_from_dict(ref.to_dict())
        t = np.linspace(0, 0.3, 11)
        np.testing.assert_allclose(again.evaluate(t), ref.evaluate(t))
    with pytest.raises(ValueError, match="low .* must be below high"):
        SineReference(30.0, 1e-3, 1e-3)
    with pytest.raises(ValueError, match="frequency_Hz must be a positive"):
        SineReference(-1.0, 0.0, 1e-3)
    with pytest.raises(ValueError, match="reference.kind"):
        reference_from_dict({"kind": "square"})
    with pytest.raises(ValueError, match="frequency_Hz is missing"):
        reference_from_dict({"kind": "sine", "low_m": 0, "high_m": 1})
    with pytest.raises(ValueError, match="start at 0"):
        FilteredProfile((0.1, 0.2), (0.0, 1.0))


def test_feasibility_is_the_plant_inverse(rig, case1):
    law = hydraulic_law(case1)
    p = rig.parameter_vector()
    ref = SineReference(30.0, 0.8e-3, 1.8e-3)
    t = np.arange(0, 0.1, 2e-4)
    rep = check_feasibility(law, ref, p, t, 10.0, rig.supply_pressure_Pa)
    assert rep.feasible and 0.1 < rep.max_abs_u_V < 10
    # The inverse by hand: x3 = (M y'' + b y' + phi(y))/A, x4 = (Vt/(4 beta) x3' + A y')/K',
    # u = (tau x4' + x4)/K.
    M, b, A, Vt, beta, Kq, tau, K = p
    y = ref.evaluate(t)
    phi, d1, _ = case1.evaluate(y[0])
    x3 = (M * y[2] + b * y[1] + phi) / A
    x3d = (M * y[3] + b * y[2] + d1 * y[1]) / A
    x4 = (Vt / (4 * beta) * x3d + A * y[1]) / Kq
    assert rep.max_abs_spool == pytest.approx(np.max(np.abs(x4)), rel=1e-9)
    assert rep.max_abs_pressure_Pa == pytest.approx(np.max(np.abs(x3)), rel=1e-9)
    bad = check_feasibility(law, SineReference(300.0, 0.0, 8e-3), p, t, 10.0,
                            rig.supply_pressure_Pa)
    assert not bad.feasible and "NOT feasible" in bad.message


def test_csv_profile_in_a_lab_dialect(tmp_path):
    p = tmp_path / "p.csv"
    p.write_text("# block loading\nTime (ms)\tDisplacement [V]\n0\t0,8\n100\t1,8\n200\t1,8\n")
    prof = profile_from_csv(p, displacement_V_per_m=1000.0)
    assert prof.times_s == pytest.approx((0.0, 0.1, 0.2))
    assert prof.values_m == pytest.approx((0.8e-3, 1.8e-3, 1.8e-3))
    p.write_text("time_s,displacement_in\n0,1\n1,2\n")
    with pytest.raises(ValueError, match="unit must be m, mm or V"):  # V with a calibration
        profile_from_csv(p, displacement_V_per_m=1000.0)


@pytest.mark.parametrize(("call", "error", "needle"), [
    (lambda p: SineReference("30", 0.0, 1e-3), TypeError, "frequency_Hz must be a positive"),
    (lambda p: SineReference(True, 0.0, 1e-3), TypeError, "frequency_Hz"),
    (lambda p: SineReference(30.0, "0", 1e-3), TypeError, "low must be a finite number"),
    (lambda p: SineReference(30.0, 0.0, 1e-3, float("nan")), ValueError, "phase_rad must be a finite"),
    (lambda p: SweptSineReference(1.0, 10.0, float("inf"), 0.0, 1e-3), ValueError, "sweep_s"),
    (lambda p: SineReference(30.0, 0.0, 1e-3).evaluate("0.1"), TypeError, "t: expected times"),
    (lambda p: FilteredProfile(("0", "1"), (0.0, 1.0)), TypeError, "times_s and values_m"),
    (lambda p: FilteredProfile((0.0, 1.0), (0.0, 1.0), period=-1.0), ValueError, "period_s"),
    (lambda p: FilteredProfile((0.0, 1.0), (0.0, 1.0), kind="square"), ValueError, "reference.kind"),
    (lambda p: FilteredProfile(((0.0, 1.0), (2.0, 3.0)), ((0.0, 1.0), (2.0, 3.0))), ValueError,
     ">= 2 \\(time, value\\) pairs"),
    (lambda p: ramp_hold(0.0, 1e-3, 0.01, 0.1).evaluate([0.0, float("nan")]), ValueError,
     "evaluation times must be finite"),
    (lambda p: ramp_hold(0.0, float("nan"), 0.01, 0.1), ValueError, "target_m must be a finite"),
    (lambda p: triangle(0.0, 1e-3, 10.0, 0), ValueError, "cycles must be 1..100000"),
    (lambda p: triangle(0.0, 1e-3, 10.0, 1.5), TypeError, "cycles must be a positive integer"),
    (lambda p: trapezoid(0.0, 1e-3, 10.0, 10**9), ValueError, "cycles must be 1..100000"),
    (lambda p: trapezoid(0.0, 1e-3, 10.0, 2, rise_fraction="0.1"), TypeError, "rise_fraction"),
    (lambda p: profile_from_csv(p, smoothing_Hz=0.0), ValueError, "smoothing_Hz must be a positive"),
    (lambda p: profile_from_csv(p, displacement_V_per_m=-1.0), ValueError,
     "displacement_V_per_m must be a positive"),
    (lambda p: profile_from_csv(None), TypeError, "path: expected a file name"),
    (lambda p: reference_from_dict(["sine"]), ValueError, "reference: expected an object"),
    (lambda p: reference_from_dict({"kind": ["sine"]}), ValueError, "reference.kind must be"),
])
def test_misuse_names_the_argument(tmp_path, call, error, needle):
    p = tmp_path / "p.csv"
    p.write_text("time_s,displacement_mm\n0,0.8\n0.1,1.8\n")
    with pytest.raises(error, match=needle):
        call(p)


def test_profile_csv_in_force_and_strain_units(tmp_path):
    from backstep.reference import profile_from_csv

    p = tmp_path / "f.csv"
    p.write_text("Time (ms);Force (kN)\n0;0,1\n100;0,8\n")
    prof = profile_from_csv(p, quantity="force")
    assert prof.values_m == pytest.approx((100.0, 800.0))
    p.write_text("time_s,strain_ue\n0,0\n1,1000\n")
    assert profile_from_csv(p, quantity="strain").values_m == pytest.approx((0.0, 1e-3))
    p.write_text("time_s,force_V\n0,1\n1,2\n")
    assert profile_from_csv(p, quantity="force", volts_to_si=100.0).values_m == \
        pytest.approx((100.0, 200.0))
    with pytest.raises(ValueError, match="force"):
        p.write_text("time_s,displacement_mm\n0,1\n1,2\n")
        profile_from_csv(p, quantity="force")
    with pytest.raises(ValueError, match="quantity: expected one of displacement, force, strain"):
        profile_from_csv(p, quantity="torque")


@pytest.mark.slow  # builds a strain law
def test_a_strain_reference_beyond_the_extensometer_s_range_is_refused(rig):  # type: ignore[no-untyped-def]
    import dataclasses

    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.reference import InfeasibleReference, SineReference
    from backstep.simulation import SimulationOptions, output_full_scale, simulate
    from backstep.specimens import aluminium_coupon

    mode = ControlMode("strain")
    kf = float(rig.values(("frame_stiffness_N_per_m",))[0])
    spec = aluminium_coupon().gauge_model(kf)[0]
    ctrl = BacksteppingController(spec, model=DesignModel.richest(rig, mode, spec),
                                  integral=True, estimator="spool", mode=mode)
    ref = SineReference(10.0, -1e-3, 1e-3)
    assert output_full_scale(rig, mode) == rig.sensors.extensometer_range_m_per_m
    simulate(rig, ctrl, ref, options=SimulationOptions(duration_s=0.01))  # within +-2 %
    small = dataclasses.replace(rig, sensors=dataclasses.replace(
        rig.sensors, extensometer_range_m_per_m=5e-4))
    with pytest.raises(InfeasibleReference, match=r"sensor's full scale \+-0.0005"):
        simulate(small, ctrl, ref, options=SimulationOptions(duration_s=0.01))
    assert output_full_scale(rig, ControlMode("force")) is None
