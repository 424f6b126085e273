"""Cyclic compensation: the commanded waveform's derivatives, the cycle grid, convergence on
a repeatable disturbance, no drift on a non-periodic one, off for aperiodic references,
the learning's stability condition, bounded memory."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backstep.accuracy import accuracy_from_result
from backstep.cyclic import (
    CyclicOff,
    CyclicOptions,
    LearningUnstable,
    cycle_starts,
    cyclic_compensator,
    wrap_samples,
)
from backstep.paper import BEST_STRUCTURE, paper_initial_state, paper_reference
from backstep.reference import SineReference, SweptSineReference
from backstep.simulation import SimulationOptions, simulate
from backstep.specimen import paper_case

FS = 5000.0


@pytest.fixture(scope="module")
def ctrl(rig):
    return BEST_STRUCTURE.controller(paper_case(1, rig), gains=(444.0, 1024.0, 1024.0, 1024.0,
                                                                  1024.0))


@pytest.fixture(scope="module")
def both(rig, ctrl):
    return cyclic_compensator(rig, ctrl, paper_reference(rig), CyclicOptions(method="both"))


def test_cycle_grid_integer_and_float_agree():
    for f in (30.0, 7.0, 33.0):
        ref = SineReference(f, 1e-3, 2e-3)
        w = wrap_samples(ref, FS)
        assert w > 0 and (w * f / FS) == round(w * f / FS)
        a = cycle_starts(20000, FS / f, w)
        b = cycle_starts(20000, FS / f, 0)
        np.testing.assert_array_equal(a, b)
        np.testing.assert_array_equal(a, np.ceil(np.arange(a.size) * FS / f - 1e-9))
    assert wrap_samples(SineReference(math.pi, 1e-3, 2e-3), FS) == 0


def test_commanded_derivatives_are_consistent(both):
    """Each derivative of the commanded reference is the time derivative of the one below
    (central differences), inside the blend and after it, with every correction active."""
    run = both.runner()
    run.g0, run.g = 1.0, 1.03
    run.m0, run.m = 0.0, 2e-6
    run.tau0, run.tau = 0.0, 1.2e-4
    rng = np.random.default_rng(0)
    run.coef0 = 1e-6 * rng.standard_normal(both.n_coefficients)
    run.coef = run.coef0 + 1e-6 * rng.standard_normal(both.n_coefficients)
    F = run.command(0, 167)
    dt = 1.0 / FS
    nb = both.blend_samples
    for d in range(1, 5):
        fd = (F[d - 1, 2:] - F[d - 1, :-2]) / (2 * dt)
        centre = F[d, 1:-1]
        keep = np.abs(np.arange(1, 166) - nb) > 1  # the blend's end: a kink in d >= 1
        scale = np.max(np.abs(F[d]))
        # central differences at 5 kHz on harmonics up to 180 Hz: ~1 % of the scale
        assert np.max(np.abs(fd - centre)[keep]) < 0.02 * scale, d
    # no step in the value at the cycle start: there it is the previous cycle's waveform
    # (the derivatives step by d * ds * (W_new - W_old)^(d-1): the linear blend's slope)
    held = both.runner()
    held.coef0 = held.coef = run.coef0
    assert F[0, 0] == pytest.approx(held.command(0, 1)[0, 0], rel=1e-12)
    # after the blend, the new cycle's waveform
    new = both.runner()
    new.g0, new.g, new.m0, new.m, new.tau0, new.tau = 1.03, 1.03, 2e-6, 2e-6, 1.2e-4, 1.2e-4
    new.coef0 = new.coef = run.coef
    np.testing.assert_allclose(F[:, nb + 1:], new.command(0, 167)[:, nb + 1:], rtol=1e-12,
                               atol=1e-15)


def test_aperiodic_reference_is_off_and_harmless(rig, ctrl):
    ref = SweptSineReference(5.0, 20.0, 1.0, 1.0e-3, 1.6e-3)
    comp = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both"))
    assert isinstance(comp, CyclicOff) and "no period" in comp.reason
    opts = SimulationOptions(duration_s=0.1)
    a = simulate(rig, ctrl, ref, options=opts)
    b = simulate(rig, ctrl, ref, options=opts, cyclic=comp)
    np.testing.assert_array_equal(a.x, b.x)
    assert b.cyclic == {"active": False, "reason": comp.reason}


def _disturbance(t):
    """A repeatable pressure-rate disturbance as a valve-command offset (V): harmonics of
    30 Hz, like friction reversals and null-opening mismatch."""
    w = 2 * math.pi * 30
    return 0.02 * np.sign(np.cos(w * t)) * np.abs(np.cos(w * t)) ** 0.3 + 0.01 * np.sin(3 * w * t)


def test_learning_converges_on_a_repeatable_disturbance(rig, ctrl, both):
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=0.8, initial_state=paper_initial_state(rig))
    t = np.arange(int(0.8 * FS)) / FS
    du = _disturbance(t)
    base = simulate(rig, ctrl, ref, options=opts, input_offset=du)
    ap = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="amplitude_phase"))
    res_ap = simulate(rig, ctrl, ref, options=opts, input_offset=du, cyclic=ap)
    res = simulate(rig, ctrl, ref, options=opts, input_offset=du, cyclic=both)
    acc0 = accuracy_from_result(base, ref)
    acc_ap = accuracy_from_result(res_ap, ref)
    acc = accuracy_from_result(res, ref)
    # amplitude/phase: the fundamental's error goes; learning: the harmonics too
    assert acc_ap.steady()["phase_error_deg"] < 0.2 * acc0.steady()["phase_error_deg"]
    assert res.metrics.steady_state_peak_error_V < 0.25 * base.metrics.steady_state_peak_error_V
    assert acc.steady()["peak_valley_error_pct"] < 0.25 * acc0.steady()["peak_valley_error_pct"]
    assert acc.cycles_to_converge is not None and acc.cycles_to_converge <= 20
    # the law got the corrected waveform; the errors are against the test's reference
    assert res.commanded_reference is not None
    assert not np.allclose(res.commanded_reference[0], res.reference[0])
    np.testing.assert_array_equal(res.reference, base.reference)
    assert len(res.cyclic["amplitude_gain"]) == 24  # one entry per completed cycle (0.8 s)


def test_no_drift_with_a_non_periodic_disturbance(rig, ctrl, both):
    """Incommensurate tones and noise on the command: nothing periodic to learn; the
    learned term stays at the level of the disturbance's leakage and does not grow."""
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=0.6, initial_state=paper_initial_state(rig))
    t = np.arange(int(0.6 * FS)) / FS
    du = 0.02 * np.sin(2 * math.pi * 7.31 * t) + 0.01 * np.sin(2 * math.pi * 101.7 * t) \
        + 0.005 * np.random.default_rng(3).standard_normal(t.size)
    base = simulate(rig, ctrl, ref, options=opts, input_offset=du)
    res = simulate(rig, ctrl, ref, options=opts, input_offset=du, cyclic=both)
    norms = np.array(res.cyclic["learned_norm_m"])
    assert norms.max() < 0.01 * both.range_m  # < 1 % of the range
    assert norms[-6:].mean() < 2.0 * norms[4:10].mean() + 1e-9  # no growth
    # what changes from cycle to cycle is, at worst (alternating each cycle), amplified by
    # the iteration's sensitivity 2 / (2 - gamma) = 1.33 (gamma = 0.5): the stated bound
    assert res.metrics.rms_error_V < 2 / (2 - 0.5) * base.metrics.rms_error_V


def test_stability_condition_is_checked(rig, ctrl, both):
    assert both.stability is not None and both.stability.stable
    assert both.stability.spectral_radius_model == pytest.approx(0.5, abs=1e-6)  # |1 - gamma|
    with pytest.raises(LearningUnstable, match="margin loop.*lower cutoff_Hz or learning_gain"):
        cyclic_compensator(rig, ctrl, paper_reference(rig),
                           CyclicOptions(method="learning", cutoff_Hz=600.0, learning_gain=1.0))


@pytest.mark.slow
def test_stability_is_checked_on_other_plants(rig, ctrl):
    """At a 400 Hz cut-off the design model's check passes, but the two-chamber plant's
    second-order valve (which the design model does not have) breaks it on the margin
    loop: ``check_plants`` catches that; 300 Hz passes there too."""
    from backstep.validation import ValidationSpecimen, validation_plant

    plant = validation_plant(rig, ValidationSpecimen(backbone=ctrl.specimen),
                             variant="two-chamber")
    ref = paper_reference(rig)
    ok = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both", cutoff_Hz=400.0))
    assert ok.stability.stable
    with pytest.raises(LearningUnstable, match="fails on the validation_two_chamber plant: rho = 1.8"):
        cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both", cutoff_Hz=400.0),
                           check_plants=(plant,))
    good = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both"), check_plants=(plant,))
    assert max(good.stability.checked_plants[plant.name]) < 0.6


def test_memory_is_bounded_and_stated(both):
    # mean and fundamental by amplitude/phase; harmonics 2..10 (up to 300 Hz) learned
    assert [h for h, _ in both.learn_index] == [h for h in range(2, 11) for _ in (0, 1)]
    assert both.memory_bytes_float32 == 4 * 2 * 18
    d = both.to_dict()
    assert d["memory_bytes_float32"] == 144 and d["stability"]["stable"]


@pytest.mark.parametrize(("field", "value"), [
    ("method", "ilc"), ("amplitude_from", "peaks"), ("gain", 0.0), ("gain", 1.5),
    ("learning_gain", float("nan")), ("cutoff_Hz", -1.0), ("forgetting", 0.0),
    ("blend_fraction", 2.0), ("start_cycles", -1), ("max_phase_deg", 120.0),
])
def test_options_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        CyclicOptions(**{field: value})


def test_gains_default_per_control_mode(rig, ctrl, both):
    # displacement keeps 0.5 / 0.5; a force loop learns more slowly (its sensors' noise is
    # the size of the 0.2 % target); given values are kept
    from backstep.controller import BacksteppingController
    from backstep.modes import ControlMode

    assert CyclicOptions().resolved("displacement").gains == (0.5, 0.5)
    assert CyclicOptions().resolved("force").gains == (0.2, 0.2)
    assert CyclicOptions(gain=0.7, learning_gain=0.4).resolved("force").gains == (0.7, 0.4)
    assert both.options.gains == (0.5, 0.5)
    with pytest.raises(ValueError, match="resolved"):
        _ = CyclicOptions().gains
    with pytest.raises(ValueError, match="mode"):
        CyclicOptions().resolved("torque")
    fctrl = BacksteppingController(paper_case(1, rig), integral=True, mode=ControlMode("force"))
    comp = cyclic_compensator(rig, fctrl, SineReference(30.0, 100.0, 800.0), CyclicOptions())
    assert comp.options.gains == (0.2, 0.2)
    assert comp.to_dict()["options"]["gain"] == 0.2
    # the run uses the resolved gain: a 10 % amplitude error moves g by 0.2 x 10 %
    run = comp.runner()
    run._r1[:] = [0.0, 0.0, -0.5 * 350.0 * 100]  # 100 samples of R1 = 350 N sin
    run._e1[:] = [0.0, 0.0, -0.5 * 35.0 * 100]   # 10 % short
    run._n, run._cycle = 100, 1
    run._end_of_cycle()
    assert run.g == pytest.approx(1.0 + 0.2 * (1 / 0.9 - 1.0))


def test_cutoff_below_the_fundamental_is_refused(rig, ctrl):
    with pytest.raises(ValueError, match="cutoff_Hz"):
        cyclic_compensator(rig, ctrl, paper_reference(rig),
                           CyclicOptions(method="learning", cutoff_Hz=10.0))


@pytest.mark.codegen
@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("method", ["both", "amplitude_phase", "learning"])
def test_c_export_matches_the_python_mirror(rig, ctrl, tmp_path, precision, method):
    import json
    import subprocess

    from backstep.design import Design
    from backstep.export import export_c

    design = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
    out = tmp_path / "c"
    exp = export_c(design, out, precision=precision, cyclic=CyclicOptions(method=method),
                   analyse=False)
    assert {"bs_cyclic.c", "bs_cyclic.h", "golden_bs_cyclic.h", "test_bs_cyclic.c"} <= set(
        exp.files)
    cy = json.loads((out / "manifest.json").read_text())["cyclic"]
    # both: 18 coefficients, learning 21 (the mean too); one slot per learned harmonic (both
    # 2..10, learning 1..10) padded to the vector width (2 doubles, 4 floats), 12 reals a slot:
    # cos/sin, sums, the coefficients, pre-scaled, and their changes; the mean's 3 and the
    # fundamental's cos/sin; 22 for amplitude/phase, its shift, sums and peaks
    n_coef, n_slot = {"both": (18, (10, 12)), "learning": (21, (10, 12)),
                      "amplitude_phase": (0, (2, 4))}[method]
    n_slot_p = n_slot[precision == "float32"]
    assert cy["state_reals"] == max(1, n_coef) + 12 * n_slot_p + 5 + 22
    assert method == "amplitude_phase" or cy["stability"]["stable"]
    # the controller's API is untouched: its header does not know the compensator
    assert "cyclic" not in (out / "bs_controller.h").read_text()
    proc = subprocess.run(["make", "-s", "check"], cwd=out, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "cyclic self-check passed" in proc.stdout and "15 cycles" in proc.stdout


@pytest.mark.codegen
@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_c_export_without_the_harmonic_table(rig, ctrl, tmp_path, monkeypatch, precision):
    """A wrap longer than the table limit: harmonics by libm and angle addition, not the
    table and the per-sample turn; still within the tolerance of the Python mirror."""
    import subprocess

    import backstep.cyclic_export as cyclic_export
    from backstep.design import Design
    from backstep.export import export_c

    monkeypatch.setattr(cyclic_export, "MAX_TABLE_SAMPLES", 0)
    design = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
    out = tmp_path / "c"
    export_c(design, out, precision=precision, cyclic=CyclicOptions(method="learning"),
             analyse=False)
    src = (out / "bs_cyclic.c").read_text()
    assert "#define CYC_TABLE 0" in src and " cyc_cos_table[500] = {" not in src
    proc = subprocess.run(["make", "-s", "check"], cwd=out, capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "cyclic self-check passed" in proc.stdout


def test_c_export_refuses_what_it_cannot_run(rig, ctrl, tmp_path):
    from backstep.design import Design
    from backstep.export import export_c

    ref = SweptSineReference(5.0, 20.0, 1.0, 1.0e-3, 1.6e-3)
    design = Design(rig, ctrl, ref, paper_initial_state(rig))
    with pytest.raises(ValueError, match="--cyclic: the swept_sine reference has no period"):
        export_c(design, tmp_path / "c", cyclic=CyclicOptions(), analyse=False)
    assert not (tmp_path / "c").exists()


def test_cli_simulate_with_cyclic_compensation(capsys, rig, ctrl, tmp_path):
    import json

    from backstep.cli import main
    from backstep.design import Design, save_design

    dfile = tmp_path / "d.json"
    save_design(Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig)), dfile)
    mj = tmp_path / "m.json"
    assert main(["simulate", str(dfile), "--duration-s", "0.3", "--cyclic", "amplitude-phase",
                 "--metrics-json", str(mj)]) == 0
    out = capsys.readouterr().out
    assert "cyclic compensation (amplitude-phase): final amplitude gain" in out
    assert "cyclic accuracy (9 cycles" in out
    doc = json.loads(mj.read_text())
    assert doc["cyclic"]["active"] and len(doc["cyclic"]["amplitude_gain"]) == 9
    assert doc["cyclic_accuracy"]["n_cycles"] == 9


def test_verify_draws_parameter_errors_while_the_compensator_runs(rig, ctrl, both):
    from backstep.design import Design
    from backstep.verification import VerificationOptions, verify

    design = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig),
                    simulation_duration_s=0.4)
    opts = VerificationOptions(samples=3, plant="model", seed=1)
    plain = verify(design, opts)
    comp = verify(design, opts, cyclic=both)
    assert comp.fraction_unstable == 0.0
    assert comp.p95_peak_error_V < 0.5 * plain.p95_peak_error_V


def test_needs_the_compiled_loop(rig, ctrl):
    comp = cyclic_compensator(rig, ctrl, paper_reference(rig), CyclicOptions())
    with pytest.raises(ValueError, match="compiled loop"):
        simulate(rig, ctrl, paper_reference(rig), cyclic=comp,
                 options=SimulationOptions(duration_s=0.05, compiled=False))


@pytest.mark.slow
def test_force_control_is_compensated_on_the_load_cell(rig):
    """The same compensator on a force design: it measures the load cell (the test's
    output), and the lifted loop is the force's. The Kalman estimate and the force mode's
    default gains (0.2 / 0.2) reach the issue's 0.2 % of range within 20 cycles."""
    from backstep.accuracy import AccuracyOptions
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.validation import ValidationSpecimen, validation_plant

    mode = ControlMode("force")
    ctrl = BacksteppingController(paper_case(1, rig), model=DesignModel.richest(rig, mode),
                                  integral=True, estimator="kalman", mode=mode)
    ref = SineReference(30.0, 100.0, 800.0)
    plant = validation_plant(rig, ValidationSpecimen(backbone=paper_case(1, rig)),
                             variant="two-chamber")
    comp = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both"))
    assert comp.options.gains == (0.2, 0.2)
    opts = SimulationOptions(duration_s=1.0, noise=True, quantise=True)
    base = simulate(rig, ctrl, ref, plant=plant, options=opts)
    res = simulate(rig, ctrl, ref, plant=plant, options=opts, cyclic=comp)
    a0 = accuracy_from_result(base, ref, signal="true")
    a = accuracy_from_result(res, ref, signal="true")
    assert a.signal == "force" and a.unit == "N"
    # measured (seed 0, the force mode's richest model with the valve's null opening):
    # peak/valley 0.52 % -> 0.097 % of range, pointwise +-12.3 N -> +-2.0 N (before +null
    # in the model: 1.72 % -> 0.087 %); the 5-cycle mean within 0.2 % within 20 cycles
    assert a.steady()["peak_valley_error_pct"] < 0.15
    assert a.steady()["peak_valley_error_pct"] < 0.25 * a0.steady()["peak_valley_error_pct"]
    mean5 = accuracy_from_result(res, ref, AccuracyOptions(converge_percent=0.2,
                                                           converge_window=5), signal="true")
    assert mean5.cycles_to_converge is not None and mean5.cycles_to_converge <= 20
    assert res.metrics.steady_state_peak_error_output < 0.25 * base.metrics.steady_state_peak_error_output


@pytest.mark.slow
def test_strain_control_is_compensated_on_the_extensometer(rig):
    # Strain mode once through the compensator: the extensometer (y[4]) is the measured
    # output, the lifted loop differentiates the strain, the accuracy is stated in strain.
    # Without noise the loop's error is repeatable and the compensator removes it (measured:
    # peak/valley 0.625 % -> 0.000 % of range); with noise (Kalman estimate) the untuned
    # strain loop's error wanders 0.5-2.3 % from cycle to cycle, which no per-cycle
    # correction can remove: there it must be harmless.
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.specimens import aluminium_coupon

    coupon = aluminium_coupon().design
    mode = ControlMode("strain")
    ctrl = BacksteppingController(coupon, model=DesignModel.richest(rig, mode), integral=True,
                                  estimator="kalman", mode=mode)
    ref = SineReference(30.0, -1e-3, 1e-3)
    comp = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both"))
    assert comp.stability is not None and comp.stability.stable
    steady = {}
    for noisy in (False, True):
        opts = SimulationOptions(duration_s=0.8, noise=noisy, quantise=noisy)
        for c in (None, comp):
            res = simulate(rig, ctrl, ref, options=opts, cyclic=c)
            acc = accuracy_from_result(res, ref, signal="true")
            assert acc.signal == "strain" and acc.unit == "m/m"
            steady[noisy, c is not None] = acc.steady()
    clean_base, clean = steady[False, False], steady[False, True]
    assert clean_base["peak_valley_error_pct"] > 0.3
    assert clean["peak_valley_error_pct"] < 0.05
    assert clean["pointwise_error_pct"] < 0.05 * clean_base["pointwise_error_pct"]
    assert steady[True, True]["pointwise_error_pct"] < 1.5 * steady[True, False]["pointwise_error_pct"]
