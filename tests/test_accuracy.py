"""Cyclic accuracy: per-cycle peak/valley, fundamental amplitude and phase, convergence,
the class verdict, a simulated run, a rig log through the CLI."""

from __future__ import annotations

import json

import numpy as np
import pytest

from backstep.accuracy import (
    AccuracyOptions,
    accuracy_figure,
    accuracy_from_log,
    accuracy_from_result,
    cycle_accuracy,
    harmonic_fit,
)
from backstep.cli import main
from backstep.design import Design, save_design
from backstep.paper import BEST_STRUCTURE, paper_initial_state, paper_reference
from backstep.reference import ramp_hold
from backstep.simulation import SimulationOptions, simulate

FS = 5000.0
F = 30.0


def _sine(t, amp=0.5e-3, mid=1.3e-3, phase_deg=0.0, f=F):
    return mid + amp * np.sin(2 * np.pi * f * t + np.radians(phase_deg))


def test_known_amplitude_phase_mean_errors():
    t = np.arange(int(FS)) / FS  # 30 cycles of 166.67 samples: not an integer per cycle
    r = _sine(t)
    y = _sine(t, amp=0.5e-3 * 1.02, mid=1.3e-3 + 2e-6, phase_deg=-1.5)
    acc = cycle_accuracy(t, y, r, 1 / F)
    assert acc.n_cycles == 30
    rng = 1.0e-3  # peak minus valley of the reference
    np.testing.assert_allclose(acc.amplitude_ratio_error_pct, 2.0, atol=1e-6)
    np.testing.assert_allclose(acc.amplitude_error_pct, 100 * 0.01e-3 / rng, atol=1e-6)
    np.testing.assert_allclose(acc.phase_error_deg, -1.5, atol=1e-6)
    np.testing.assert_allclose(acc.mean_error_pct, 100 * 2e-6 / rng, atol=1e-6)
    # a pure sine: peak error = mean + amplitude error (fit's maximum on a 400-point grid)
    np.testing.assert_allclose(acc.peak_error_pct, 100 * (2e-6 + 0.01e-3) / rng, atol=2e-3)
    np.testing.assert_allclose(acc.valley_error_pct, 100 * (2e-6 - 0.01e-3) / rng, atol=2e-3)
    # pointwise: max |y - r| over the samples, against a dense direct evaluation
    tt = np.linspace(0, 1 / F, 20001)
    dense = np.max(np.abs(_sine(tt, amp=0.51e-3, mid=1.3e-3 + 2e-6, phase_deg=-1.5) - _sine(tt)))
    assert acc.pointwise_error_si[3] <= dense + 1e-12
    assert acc.pointwise_error_si[3] > 0.99 * dense


def test_harmonic_fit_recovers_coefficients():
    t = np.arange(500) / FS
    v = 1.0 + 0.3 * np.cos(2 * np.pi * F * t) - 0.2 * np.sin(2 * np.pi * 3 * F * t)
    c = harmonic_fit(t, v, 1 / F, 4)
    expect = np.zeros(9)
    expect[[0, 1, 6]] = [1.0, 0.3, -0.2]
    np.testing.assert_allclose(c, expect, atol=1e-10)


def test_harmonic_fit_peaks_are_not_biased_by_noise():
    t = np.arange(int(FS)) / FS
    r = _sine(t)
    y = r + np.random.default_rng(1).normal(0, 1e-6, t.size)  # 0.1 % of range, 1 sigma
    fit = cycle_accuracy(t, y, r, 1 / F)
    raw = cycle_accuracy(t, y, r, 1 / F, AccuracyOptions(peak_detection="raw"))
    # over 30 cycles the fit's mean peak error is within its standard error (~0.007 %);
    # the raw samples' maximum sits high by about half a sigma (0.05 %) and more
    assert abs(np.mean(fit.peak_error_pct)) < 0.02 and abs(np.mean(fit.valley_error_pct)) < 0.02
    assert np.mean(raw.peak_error_pct) > 0.04
    assert np.mean(raw.valley_error_pct) < -0.04


def test_cycles_to_converge_and_class_verdict():
    t = np.arange(int(FS)) / FS
    r = _sine(t)
    # amplitude error 5 % of range decaying by half per cycle: below 1 % after 3 cycles
    y = r + 0.05e-3 * 0.5 ** (t * F) * np.sin(2 * np.pi * F * t)
    acc = cycle_accuracy(t, y, r, 1 / F)
    pv = acc.peak_valley_error_pct
    first_inside = int(np.argmax(pv <= 1.0))
    assert acc.cycles_to_converge == first_inside
    assert 1 <= first_inside <= 4 and np.all(pv[first_inside:] <= 1.0)
    assert acc.passed
    strict = cycle_accuracy(t, y, r, 1 / F, AccuracyOptions(class_percent=1e-9))
    assert not strict.passed and strict.cycles_to_converge is None
    # a phase limit adds to the convergence test
    lagged = cycle_accuracy(t, _sine(t, phase_deg=-0.5), r, 1 / F,
                            AccuracyOptions(phase_limit_deg=0.2))
    assert lagged.cycles_to_converge is None and lagged.passed  # peaks fine, phase not


def test_converge_window_smooths_single_cycle_crossings():
    t = np.arange(int(2 * FS)) / FS
    r = _sine(t)
    # peak/valley errors of 0.05 % of range, and one late cycle at 0.25 %
    bump = np.where((t * F >= 40) & (t * F < 41), 2.5e-6, 0.5e-6)
    y = r + bump * np.sin(2 * np.pi * F * t)
    strict = cycle_accuracy(t, y, r, 1 / F, AccuracyOptions(converge_percent=0.2))
    assert strict.cycles_to_converge == 41
    mean5 = cycle_accuracy(t, y, r, 1 / F, AccuracyOptions(converge_percent=0.2,
                                                           converge_window=5))
    assert mean5.cycles_to_converge == 0  # (4 x 0.05 + 0.25) / 5 = 0.09 % <= 0.2 %


def test_fixed_range_scales_errors():
    t = np.arange(2000) / FS
    r = _sine(t)
    y = _sine(t, amp=0.51e-3)
    a = cycle_accuracy(t, y, r, 1 / F)
    b = cycle_accuracy(t, y, r, 1 / F, AccuracyOptions(range_si=2e-3))
    np.testing.assert_allclose(b.peak_error_pct, 0.5 * a.peak_error_pct, rtol=1e-6)  # range 1e-3 by the peak refinement


@pytest.mark.parametrize(("field", "value"), [
    ("class_percent", 0.0), ("class_percent", float("nan")), ("steady_cycles", 0),
    ("converge_window", 0),
    ("harmonics", 100), ("peak_detection", "max"), ("range_si", -1.0), ("phase_limit_deg", True),
])
def test_options_are_validated(field, value):
    with pytest.raises(ValueError, match=field):
        AccuracyOptions(**{field: value})


def test_bad_inputs_are_refused():
    t = np.arange(100) / FS
    with pytest.raises(ValueError, match="no complete cycle"):
        cycle_accuracy(t, _sine(t), _sine(t), 1 / F)
    with pytest.raises(ValueError, match="one length"):
        cycle_accuracy(t, _sine(t)[:-1], _sine(t), 1 / F)
    t = np.arange(1000) / FS
    with pytest.raises(ValueError, match="no range"):
        cycle_accuracy(t, 0 * t, 0 * t, 1 / F)


@pytest.fixture(scope="module")
def design(rig):
    from backstep.specimen import paper_case

    ctrl = BEST_STRUCTURE.controller(paper_case(1, rig), gains=(444.0, 1024.0, 1024.0, 1024.0,
                                                                 1024.0))
    return Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig),
                  simulation_duration_s=0.3)


def test_from_a_simulated_run(design):
    res = simulate(design.rig, design.controller, design.reference,
                   options=SimulationOptions(duration_s=0.3, noise=True, quantise=True,
                                             initial_state=design.initial_state))
    acc = accuracy_from_result(res, design.reference)
    true = accuracy_from_result(res, design.reference, signal="true")
    assert acc.n_cycles == 9
    # the start-up cycle is far out; the design model's steady state well inside 1 %
    assert acc.peak_valley_error_pct[0] > 5.0
    assert acc.passed and acc.cycles_to_converge is not None and acc.cycles_to_converge <= 3
    # the measured signal (noise, ADC) and the true position agree to the noise level
    np.testing.assert_allclose(acc.phase_error_deg[3:], true.phase_error_deg[3:], atol=0.2)
    d = acc.to_dict()
    assert d["n_cycles"] == 9 and len(d["cycles"]["peak_error_pct"]) == 9
    json.dumps(d)
    with pytest.raises(ValueError, match="no period"):
        accuracy_from_result(res, ramp_hold(1.3e-3, 1.5e-3, 0.1, 0.1))
    fig = accuracy_figure(acc, "test")
    assert fig.axes[0].get_ylabel().startswith("position error [% of range]")


def _write_log(path, t, y_mm, ref_mm=None):
    cols = [t, y_mm] + ([] if ref_mm is None else [ref_mm])
    header = "time_s,position_mm" + ("" if ref_mm is None else ",setpoint_mm")
    np.savetxt(path, np.column_stack(cols), delimiter=",", header=header, comments="",
               fmt="%.10g")


def test_cli_accuracy_of_a_log(capsys, design, tmp_path):
    dfile = tmp_path / "d.json"
    save_design(design, dfile)
    t = np.arange(int(0.5 * FS)) / FS
    ref = design.reference.evaluate(t)[0]
    y = ref + 0.015e-3 * np.sin(2 * np.pi * F * t)  # +3 % amplitude
    log = tmp_path / "log.csv"
    _write_log(log, t, 1e3 * y)
    out_json, out_png = tmp_path / "a.json", tmp_path / "a.png"
    code = main(["accuracy", str(log), "--design", str(dfile), "--json", str(out_json),
                 "--plot", str(out_png)])
    out = capsys.readouterr().out
    assert code == 0
    assert "FAIL against the 1 % class" in out and "15 cycles" in out
    doc = json.loads(out_json.read_text())
    assert not doc["passed"]
    np.testing.assert_allclose(doc["steady"]["amplitude_ratio_error_pct"], 3.0, atol=0.05)
    assert out_png.stat().st_size > 10_000
    assert accuracy_from_log(log, design).n_cycles == 15
    assert main(["accuracy", str(log), "--design", str(dfile), "--fail-exit", "--quiet"]) == 1
    # a setpoint column is used instead of the design's reference (here: the output itself)
    _write_log(log, t, 1e3 * y, 1e3 * y)
    assert main(["accuracy", str(log), "--design", str(dfile), "--fail-exit", "--quiet"]) == 0


def _clean_error(code, err, *needles):
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]


def test_cli_errors_are_one_line(capsys, design, tmp_path):
    dfile = tmp_path / "d.json"
    save_design(design, dfile)
    log = tmp_path / "log.csv"
    log.write_text("time_s,force_N\n0,1\n0.001,2\n")
    _clean_error(main(["accuracy", str(log), "--design", str(dfile)]),
                 capsys.readouterr().err, "position")
    t = np.arange(50) / FS
    _write_log(log, t, 1.3 + 0 * t)
    _clean_error(main(["accuracy", str(log), "--design", str(dfile)]),
                 capsys.readouterr().err, str(log), "no complete cycle")
    _clean_error(main(["accuracy", str(log), "--design", str(dfile), "--json", str(log)]),
                 capsys.readouterr().err, "refusing to write over an input")
    _clean_error(main(["accuracy", str(log), "--design", str(dfile), "--steady-cycles", "0"]),
                 capsys.readouterr().err, "steady_cycles")
    assert not (tmp_path / "a.json").exists()
