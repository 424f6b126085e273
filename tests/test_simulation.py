"""The sampled-data simulator: fixed-step vs cvodes, schedules, delay, divergence, noise."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backstep.reference import InfeasibleReference, SineReference
from backstep.simulation import (
    BacksteppingController,
    IntegratorFailure,
    PIDController,
    Schedule,
    SimulationDiverged,
    SimulationOptions,
    closed_loop_step_function,
    measurement_quantisation,
    schedule_expression,
    schedule_parameters,
    simulate,
    simulate_cvodes,
    velocity_observer,
)
from backstep.validation import model_plant, validation_plant

REF = SineReference(30.0, 0.8e-3, 1.8e-3)
X0 = (0.8e-3, 0.0, 0.0, 0.0)  # at rest, unpressurised: a hard start


@pytest.fixture(scope="module")
def ctrl(case1):
    return BacksteppingController(case1, schedule=Schedule((0.3,) * 4, 0.02))


@pytest.mark.parametrize("plant_kind", ["model", "validation"])
def test_fixed_step_matches_cvodes(rig, ctrl, case1, plant_kind):
    plant = model_plant(rig, case1) if plant_kind == "model" else validation_plant(rig)
    opts = SimulationOptions(duration_s=0.04, initial_state=X0)
    rk = simulate(rig, ctrl, REF, plant=plant, options=opts)
    cv = simulate_cvodes(rig, ctrl, REF, plant=plant, options=opts, abstol=1e-10, reltol=1e-10)
    # RK4 with 4 substeps of 50 us: global error O(h^4); the tolerance is 1e-3 of the
    # signal's range, far above cvodes' 1e-10 and far below the tracking errors studied.
    for name, a, b in [("position", rk.x[0], cv.x[0]), ("pressure", rk.x[2], cv.x[2]),
                       ("u", rk.u_cmd, cv.u_cmd)]:
        span = np.ptp(b)
        assert np.max(np.abs(a - b)) <= 1e-3 * span, name
    assert rk.metrics.max_abs_u_V == pytest.approx(cv.metrics.max_abs_u_V, rel=1e-3)


def test_compiled_and_vm_rollouts_agree(rig, ctrl):
    opts = SimulationOptions(duration_s=0.05, initial_state=X0)
    a = simulate(rig, ctrl, REF, options=opts)
    b = simulate(rig, ctrl, REF, options=dataclasses.replace(opts, compiled=False, chunk=137))
    np.testing.assert_allclose(a.x, b.x, rtol=1e-9, atol=1e-15)
    np.testing.assert_allclose(a.u_cmd, b.u_cmd, rtol=1e-9, atol=1e-12)


def test_model_plant_tracking_improves_with_sample_rate(rig, case1):
    # The sampled-data floor of the continuous-time design shrinks ~linearly with T.
    ctrl = BacksteppingController(case1, estimator="true")
    peaks = []
    for fs in (5000.0, 20000.0):
        r = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, sample_rate_Hz=fs))
        res = simulate(r, ctrl, REF, options=SimulationOptions(duration_s=0.3))
        peaks.append(res.metrics.steady_state_peak_error_V)
    assert peaks[1] < peaks[0] / 2.5


def test_schedule_factors_and_shapes():
    s = Schedule((0.2, 0.5, 1.0, 0.1), 0.01, "linear", "all")
    f = s.factors(np.array([0.0, 0.005, 0.01, 0.02]))
    np.testing.assert_allclose(f[:, 0], [0.2, 0.5, 1.0, 0.1])
    np.testing.assert_allclose(f[0], [0.2, 0.6, 1.0, 1.0])
    sm = Schedule((0.2,) * 4, 0.01, "smoothstep").factors(np.array([0.0025, 0.005]))
    np.testing.assert_allclose(sm[0], 0.2 + 0.8 * np.array([3 * 0.25**2 - 2 * 0.25**3, 0.5]))
    assert not Schedule().active and Schedule().to_dict() == {"kind": "none"}
    assert Schedule.from_dict(s.to_dict()) == s
    for bad in [dict(rho0=(0, 1, 1, 1)), dict(duration_s=-1), dict(shape="cubic"),
                dict(applies_to="both")]:
        with pytest.raises(ValueError, match="schedule"):
            Schedule(**bad)


def test_schedule_variants_reduce_startup_input_differently(rig, case1):
    opts = SimulationOptions(duration_s=0.2, initial_state=X0)
    none = simulate(rig, BacksteppingController(case1), REF, options=opts)
    sched = Schedule((0.3,) * 4, 0.03, "smoothstep", "all")
    red = simulate(rig, BacksteppingController(case1, schedule=sched), REF, options=opts)
    assert red.metrics.max_abs_u_V < 0.7 * none.metrics.max_abs_u_V
    assert red.schedule[0, 0] == pytest.approx(0.3) and red.schedule[0, -1] == 1.0
    # Both converge to the same steady state: the schedule only shapes the transient.
    assert red.metrics.steady_state_peak_error_V == pytest.approx(
        none.metrics.steady_state_peak_error_V, rel=0.05)
    # The literal 'feedback' variant: full-gain feedforward against reduced feedback
    # leaves a large unbalanced term; on this rig it is far worse during the ramp.
    fb = dataclasses.replace(sched, applies_to="feedback")
    try:
        res = simulate(rig, BacksteppingController(case1, schedule=fb), REF, options=opts)
        assert res.metrics.max_abs_u_V > red.metrics.max_abs_u_V
    except SimulationDiverged:
        pass


def test_delay_is_one_sample(rig, case1):
    opts = SimulationOptions(duration_s=0.01, initial_state=X0)
    a = simulate(rig, BacksteppingController(case1), REF, options=opts)
    b = simulate(rig, BacksteppingController(case1, delay_samples=1), REF, options=opts)
    assert b.u_applied[0] == 0.0
    # The applied input lags the (saturated) command by exactly one sample.
    sat = np.clip(b.u_cmd, -rig.limits.u_max_V, rig.limits.u_max_V)
    np.testing.assert_allclose(b.u_applied[1:], sat[:-1], rtol=1e-12)
    np.testing.assert_allclose(a.u_applied, np.clip(a.u_cmd, -10, 10), rtol=1e-12)
    assert not np.allclose(a.x[0], b.x[0])


def test_saturation_and_saturated_fraction(rig, case1):
    tight = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=1.0))
    res = simulate(tight, BacksteppingController(case1), REF,
                   options=SimulationOptions(duration_s=0.1, initial_state=(0.0, 0, 0, 0)))
    assert np.max(np.abs(res.u_applied)) <= 1.0
    assert res.metrics.saturated_fraction > 0
    assert res.metrics.max_abs_u_V > 1.0  # commanded, before the limit


def test_divergence_is_detected_not_returned(rig, case1):
    # Gains far too low for this sampled-data loop: it leaves the envelope of the
    # load-pressure plant. (The two-chamber plant's orifices bound its pressures: the same
    # loop saturates 93 % of the samples pinned at full force, within its envelope; its
    # own envelope is tested in test_validation.py.)
    unstable = BacksteppingController(case1, gains=(5.0, 5.0, 5.0, 5.0))
    with pytest.raises(SimulationDiverged, match="diverged at t = "):
        simulate(rig, unstable, REF, plant=validation_plant(rig, variant="load-pressure"),
                 options=SimulationOptions(duration_s=0.5, initial_state=X0))


def test_infeasible_reference_is_refused_with_numbers(rig, case1):
    fast = SineReference(400.0, 0.0, 5e-3)
    with pytest.raises(InfeasibleReference, match=r"needs \|u\| up to [0-9.]+ V \(limit 10 V"):
        simulate(rig, BacksteppingController(case1), fast,
                 options=SimulationOptions(duration_s=0.05))


def test_noise_is_seeded_and_quantisation_applies(rig, case1):
    ctrl = BacksteppingController(case1)
    o = SimulationOptions(duration_s=0.05, noise=True, quantise=True, seed=7)
    a = simulate(rig, ctrl, REF, plant=validation_plant(rig), options=o)
    b = simulate(rig, ctrl, REF, plant=validation_plant(rig), options=o)
    c = simulate(rig, ctrl, REF, plant=validation_plant(rig),
                 options=dataclasses.replace(o, seed=8))
    np.testing.assert_array_equal(a.u_cmd, b.u_cmd)
    assert not np.array_equal(a.u_cmd, c.u_cmd)
    q = measurement_quantisation(rig)
    steps = a.measured[0] / q[0]
    np.testing.assert_allclose(steps, np.round(steps), atol=1e-6)


def test_velocity_observer_converges_and_tracks(rig, case1):
    Ad, Bd, L = velocity_observer(rig, 200.0)
    eig = np.abs(np.linalg.eigvals(Ad - np.outer(L, [1.0, 0.0]) @ Ad))
    T = 1 / rig.limits.sample_rate_Hz
    np.testing.assert_allclose(np.sort(eig), np.sort(np.exp(-np.array([1, 1.5]) * 2 * np.pi * 200 * T)),
                               rtol=1e-9)
    res = simulate(rig, BacksteppingController(case1), REF, plant=validation_plant(rig),
                   options=SimulationOptions(duration_s=0.2, noise=True))
    late = res.t > 0.05
    v_err = res.velocity_estimate[late] - res.x[1, late]
    assert np.sqrt(np.mean(v_err**2)) < 0.05 * np.max(np.abs(res.x[1, late]))


def test_pid_controller_runs_with_antiwindup(rig, case1):
    pid = PIDController(kp_V_per_m=2000.0, ki_V_per_m_s=1e5)
    res = simulate(rig, pid, REF, plant=model_plant(rig, case1),
                   options=SimulationOptions(duration_s=0.2))
    assert np.isfinite(res.metrics.steady_state_peak_error_V)
    assert res.metrics.steady_state_peak_error_V > 0.01  # a PI lags a 30 Hz sine
    with pytest.raises(ValueError, match="kp_V_per_m"):
        PIDController(kp_V_per_m=-1.0)


def test_step_function_is_named_and_differentiable(rig, ctrl, case1):
    import casadi as ca

    f = closed_loop_step_function(model_plant(rig, case1), ctrl, rig)
    assert f.name() == "closed_loop_step"
    assert f.name_in() == ["xp", "xc", "k", "yr", "noise", "du", "C", "sched", "pc", "pp"]
    # Derivative of the next state w.r.t. the gains against central differences.
    C0 = np.array(ctrl.gains)
    xp = np.array([0.9e-3, 0.01, 1e6, 0.01])
    xc = np.array([0.9e-3, 0.01, 1e6, 80.0, 0.0])
    yr = REF.evaluate(np.array([0.001]))[:, 0]
    args = [xp, xc, 5.0, yr, np.zeros(4), 0.0]
    sched = schedule_parameters(Schedule((0.3,) * 4, 0.01))
    Cs = ca.MX.sym("C", 4)
    J = ca.Function("J", [Cs], [ca.jacobian(f(*args, Cs, sched, rig.parameter_vector(),
                                                rig.parameter_vector())[0], Cs)])
    Jn = np.asarray(J(C0))
    for j in range(4):
        h = 1e-3 * C0[j]
        e = np.zeros(4)
        e[j] = h
        fp = np.asarray(f(*args, C0 + e, sched, rig.parameter_vector(), rig.parameter_vector())[0])
        fm = np.asarray(f(*args, C0 - e, sched, rig.parameter_vector(), rig.parameter_vector())[0])
        np.testing.assert_allclose(Jn[:, j], ((fp - fm) / (2 * h)).ravel(), rtol=1e-4,
                                   atol=1e-9 * np.abs(Jn).max())


def test_symbolic_schedule_matches_numeric():
    import casadi as ca

    t = np.linspace(0, 0.05, 101)
    for sch in [Schedule((0.2, 0.4, 0.6, 0.8), 0.03, "smoothstep"),
                Schedule((0.5,) * 4, 0.02, "linear"), Schedule()]:
        ts = ca.SX.sym("t")
        f = ca.Function("rho", [ts], [schedule_expression(ts, schedule_parameters(sch))])
        np.testing.assert_allclose(np.asarray(f(t.reshape(1, -1))), sch.factors(t), rtol=1e-14)


def test_cvodes_failure_is_reported_not_returned(rig, ctrl):
    with pytest.raises(IntegratorFailure, match="cvodes failed at t = 0 s"):
        simulate_cvodes(rig, ctrl, REF, options=SimulationOptions(duration_s=0.01, initial_state=X0),
                        max_num_steps=2)


def test_result_saves_arrays_without_pickles(rig, ctrl, tmp_path):
    import json

    res = simulate(rig, ctrl, REF, options=SimulationOptions(duration_s=0.02, noise=True))
    res.save(tmp_path / "run.npz")
    data = np.load(tmp_path / "run.npz", allow_pickle=False)
    np.testing.assert_array_equal(data["u_cmd"], res.u_cmd)
    assert data["measured"].shape == (4, res.t.size)
    assert json.loads(str(data["info"]))["metrics"]["max_abs_u_V"] == res.metrics.max_abs_u_V


# --------------------------------------------------------------------- control modes
def _mode_controller(rig, specimen, mode, estimator="kalman", model=None):
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode

    m = ControlMode.parse(mode)
    dm = DesignModel.richest(rig, m) if model is None else DesignModel.parse(model)
    return BacksteppingController(specimen, model=dm, integral=True, estimator=estimator, mode=m)


@pytest.mark.slow
def test_force_control_tracks_the_load_cell_on_the_design_model(rig, case1):
    # The paper's 30 Hz test in force units (100-800 N) with noise and 12-bit ADCs, the
    # paper's gains untuned: the specimen force follows within 1 % of the range.
    ctrl = _mode_controller(rig, case1, "force")
    res = simulate(rig, ctrl, SineReference(30.0, 100.0, 800.0),
                   options=SimulationOptions(duration_s=0.5, noise=True, quantise=True))
    m = res.metrics
    assert m.output_unit == "N" and m.steady_state_peak_error_output < 7.0
    assert m.peak_error_fraction_of_range == pytest.approx(
        m.steady_state_peak_error_output / 700.0)
    # Volts of the load cell, the error against the true specimen force (not the position).
    assert m.steady_state_peak_error_V == pytest.approx(
        m.steady_state_peak_error_output * rig.sensors.force_V_per_N)
    assert res.measured.shape[0] == 4


@pytest.mark.slow
def test_strain_control_reads_the_extensometer(rig):
    from backstep.specimens import aluminium_coupon

    coupon = aluminium_coupon().design
    ctrl = _mode_controller(rig, coupon, "strain")
    assert ctrl.structure.n_measured == 5
    res = simulate(rig, ctrl, SineReference(10.0, -1e-3, 1e-3),
                   options=SimulationOptions(duration_s=0.6, noise=True, quantise=True))
    assert res.measured.shape[0] == 5
    m = res.metrics
    assert m.output_unit == "m/m" and m.peak_error_fraction_of_range < 0.05
    # The plant's true strain is the deformation (not the piston position) over L_g.
    kf, k = rig.value("frame_stiffness_N_per_m"), coupon.coefficients_N[1]
    strain = res.x[0] * kf / (kf + k) / rig.value("extensometer_gauge_length_m")
    np.testing.assert_allclose(res.error_m + res.reference[0], strain, rtol=1e-9, atol=1e-12)


def test_mode_feasibility_checks_force_capacity_and_stroke(rig, case1):
    from backstep.law import ReferenceStateNotConverged
    from backstep.specimen import LinearSpecimen

    bar = LinearSpecimen(valid_range_m=(0.0, 1e-4), coefficients_N=(0.0, 3e8))
    ctrl = _mode_controller(rig, bar, "force", estimator="observer", model="paper+frame")
    # 9 kN is beyond the 7.5 kN force capacity P_s A: the reference is refused with numbers.
    with pytest.raises(InfeasibleReference, match=r"NOT feasible.*MPa \(supply 20.7 MPa: force"
                                                  r" capacity P_s A\)"):
        simulate(rig, ctrl, SineReference(10.0, 100.0, 9000.0),
                 options=SimulationOptions(duration_s=0.03))
    # An elastomer 2 m long would be needed for 300 N on a 0.15 N/mm spring: the stroke.
    soft = LinearSpecimen(valid_range_m=(0.0, 1e-3), coefficients_N=(0.0, 5e3))
    with pytest.raises(InfeasibleReference, match=r"stroke \+-50.8 mm"):
        simulate(rig, _mode_controller(rig, soft, "force", estimator="observer", model="paper"),
                 SineReference(10.0, 100.0, 300.0), options=SimulationOptions(duration_s=0.03))
    # Case 1's quartic never carries 9 kN: the reference state says so.
    with pytest.raises(ReferenceStateNotConverged, match="force output never reaches 9000 N"):
        simulate(rig, _mode_controller(rig, case1, "force", estimator="observer"),
                 SineReference(1.0, 9000.0, 9001.0), options=SimulationOptions(duration_s=0.01))
