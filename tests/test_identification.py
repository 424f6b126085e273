"""Identification: the model against the validation plant, derivatives, parameter recovery
from simulated logs (two off-preset rigs, two seeds, noise and 12-bit quantisation), every
log defect, the unidentifiable cases, the rig file, the command line.

Logs are 0.5 s (fit 0.4 s, held out 0.1 s) to keep the module short; the 2 s figures are in
``bench/bench_identify.py``.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib

import casadi as ca
import numpy as np
import pytest

from backstep.cli import main
from backstep.errors import SolverFailed
from backstep.excitation import ExcitationOptions, design_experiment, run_experiment
from backstep.identification import (
    ExperimentLog,
    IdentificationOptions,
    LogDefect,
    check_log,
    identify,
    read_log,
    write_log,
)
from backstep.identification.model import (
    IDENTIFIED_NAMES,
    PARAMETERS,
    design_model,
    hydraulic_model,
    interval_functions,
    physical_model,
    rig_parameters,
    spec_of,
)
from backstep.identification.report import report_lines, rig_toml
from backstep.identification.truths import off_preset_rig, truth_values
from backstep.io import load_rig
from backstep.plant import plant_rhs
from backstep.reference import MultisineReference
from backstep.rig import paper_rig
from backstep.specimen import paper_case
from backstep.validation import validation_plant

#: Parameters whose effect is small against the sensors' noise: their standard error from
#: 0.5 s is 1-8 % (see the bench), so they are held to their standard error, not to 3 %.
SMALL_EFFECT = ("leakage_m3_per_s_Pa", "coulomb_friction_N")


@pytest.fixture(scope="module")
def preset():
    return paper_rig()


@pytest.fixture(scope="module")
def experiment(preset):
    return design_experiment(preset, ExcitationOptions(duration_s=0.5))


@pytest.fixture(scope="module")
def log_a(experiment):
    return run_experiment(experiment, rig=off_preset_rig("A"), plant="load-pressure", seed=0)


@pytest.fixture(scope="module")
def result_a(log_a, preset):
    return identify(log_a, preset)


def _random_states(rng, n):
    return np.vstack([rng.uniform(0.8e-3, 1.8e-3, n), rng.uniform(-0.2, 0.2, n),
                      rng.uniform(-15e6, 15e6, n), rng.uniform(-0.5, 0.5, n),
                      rng.uniform(-200, 200, n), rng.uniform(-50, 50, n)])


def test_physical_model_is_the_validation_plant_with_measured_force():
    # Oracle: the validation plant itself, its force output fed to the model as F.
    rig = off_preset_rig("B")
    plant = validation_plant(rig, variant="load-pressure")
    p = np.array([v or 0.0 for v in rig_parameters(rig).values()])  # no bias, no asymmetry
    Vt = rig.actuator.total_volume_m3
    x = _random_states(np.random.default_rng(3), 40)
    for k in range(x.shape[1]):
        u = 3.0 * math.sin(k)
        xdot, y, _ = plant.rhs(x[:, k], u, plant.parameters)
        ours = physical_model().rhs(x[:5, k], u, float(y[3]), p, Vt)
        np.testing.assert_allclose(np.asarray(ours).ravel(), np.asarray(xdot).ravel()[:5],
                                   rtol=1e-12, atol=1e-9)
        hyd = hydraulic_model().rhs(x[2:5, k], u, x[1, k], p, Vt)
        np.testing.assert_allclose(np.asarray(hyd).ravel(), np.asarray(xdot).ravel()[2:5],
                                   rtol=1e-12, atol=1e-9)


def test_design_model_is_eq5_with_tau_from_the_valve():
    rig = paper_rig()
    spec = paper_case(1, rig)
    p = np.array([v or 0.0 for v in rig_parameters(rig).values()])
    x = _random_states(np.random.default_rng(4), 10)[:4]
    for k in range(x.shape[1]):
        force = float(spec.evaluate(np.array([x[0, k]]))[0][0])
        ours = design_model().rhs(x[:, k], 1.5, force, p, rig.actuator.total_volume_m3)
        # paper_rig's tau is 2 zeta / w_n of its valve: the reduction the design model makes.
        ref = plant_rhs(ca.DM(x[:, k]), 1.5, ca.DM(rig.parameter_vector()), spec.force_expr)
        np.testing.assert_allclose(np.asarray(ours).ravel(), np.asarray(ref).ravel(), rtol=1e-12)


def test_interval_derivatives_against_finite_differences():
    blocks = interval_functions(physical_model(), 10, 2e-4)
    rng = np.random.default_rng(5)
    nz = blocks.n_z
    z = np.r_[0.05 * rng.standard_normal(len(PARAMETERS)), rng.standard_normal(5)]
    rig = paper_rig()
    p_ref = np.array([v or spec_of(n).scale_si for n, v in rig_parameters(rig).items()])
    args = [rng.uniform(-2, 2, 10), rng.uniform(100, 400, 11), rng.standard_normal(30),
            np.array([1 / 2e-6, 1 / 2e4, 1 / 2e-3]), p_ref, np.array([1e-3, 0.05, 1e6, 0.05, 50.0]),
            rig.actuator.total_volume_m3]
    cost, x_end = (np.asarray(v).ravel() for v in blocks.value(z, *args))
    grad = np.asarray(blocks.gradient(z, *args)).ravel()
    jac = np.asarray(blocks.jacobian(z, *args))
    h = 1e-6
    for i in range(nz):
        dz = np.zeros(nz)
        dz[i] = h
        cp, xp = (np.asarray(v).ravel() for v in blocks.value(z + dz, *args))
        cm, xm = (np.asarray(v).ravel() for v in blocks.value(z - dz, *args))
        assert grad[i] == pytest.approx((cp - cm)[0] / (2 * h), rel=1e-5, abs=1e-6 * abs(cost[0]))
        np.testing.assert_allclose(jac[:, i], (xp - xm) / (2 * h), rtol=1e-5, atol=1e-7)
    gn = np.asarray(blocks.gauss_newton(z, *args))
    np.testing.assert_allclose(gn, gn.T, rtol=1e-12, atol=1e-9 * np.abs(gn).max())
    assert np.all(np.linalg.eigvalsh(gn) > -1e-9 * np.abs(gn).max())


def _check_recovery(result, truth, start, tol):
    expected = truth_values(truth, start)
    assert result.fit.status == "Solve_Succeeded"
    assert 0.9 < result.cost_per_residual < 1.1  # residuals at the sensor noise
    for p in result.parameters:
        assert p.status == "identified", (p.name, p.reason)
        if spec_of(p.name).scaling == "offset":  # null bias, asymmetry: none in this plant
            assert abs(p.value) < 3.5 * p.standard_error and p.relative_error < 0.1, p.name
            continue
        err = p.value / expected[p.name] - 1
        if p.name in SMALL_EFFECT:
            assert p.relative_error < 0.1
            assert abs(p.value - expected[p.name]) < 3.5 * p.standard_error, p.name
        else:
            assert abs(err) < tol, (p.name, err)


def test_recovers_every_parameter_of_rig_a(result_a, preset):
    # From 0.5 s of log, starting at the paper preset, every value 3-20 % away.
    _check_recovery(result_a, off_preset_rig("A"), preset, 0.03)


@pytest.mark.parametrize(("which", "seed"), [("A", 1), ("B", 0), ("B", 1)])
def test_recovers_every_parameter_other_rig_and_seeds(experiment, preset, which, seed):
    truth = off_preset_rig(which)
    log = run_experiment(experiment, rig=truth, plant="load-pressure", seed=seed)
    _check_recovery(identify(log, preset), truth, preset, 0.03)


def test_standard_errors_are_consistent_with_the_errors(result_a, preset):
    expected = truth_values(off_preset_rig("A"), preset)
    z = [(p.value - expected[p.name]) / p.standard_error for p in result_a.parameters]
    # Errors measured in standard errors: none far out, and not all tiny (errors not inflated).
    assert max(abs(v) for v in z) < 3.5
    assert np.sqrt(np.mean(np.square(z))) > 0.3


def test_held_out_part_shows_the_physical_model_beats_the_design_model(result_a):
    held = result_a.held_out
    assert 0.8 < held.cost_per_residual < 1.25
    phys = {f.signal: f for f in held.fits["physical"]}
    design = {f.signal: f for f in held.fits["design"]}
    for signal in ("position", "pressure", "spool"):
        assert phys[signal].fit_percent > 90
        assert phys[signal].rms_residual < 1.5 * phys[signal].noise
        # The 4th-order model (first-order valve, no orifice, leakage or friction) misses
        # what the physical model explains: several times the residual.
        assert design[signal].rms_residual > 2.5 * phys[signal].rms_residual, signal


def test_identified_rig_file_round_trips(result_a, preset, tmp_path):
    rig = result_a.rig(preset)
    path = tmp_path / "rig.toml"
    path.write_text(rig_toml(rig))
    back = load_rig(path)
    assert back == rig
    assert back.standard_errors == pytest.approx(rig.standard_errors)
    in_rig = {n for n in IDENTIFIED_NAMES if spec_of(n).in_rig}
    assert set(back.standard_errors) == in_rig | {"valve_time_constant_s"}
    assert "no field of the rig file" in back.notes["spool_null_bias"]
    zeta, fn = back.valve.true_damping_ratio, back.valve.true_natural_frequency_Hz
    assert back.valve.time_constant_s == pytest.approx(2 * zeta / (2 * math.pi * fn))
    assert back.actuator.total_volume_m3 == preset.actuator.total_volume_m3
    assert "beta_e/V_t" in back.notes["total_volume_m3"]
    assert back.actuator.mass_kg == pytest.approx(result_a.value("mass_kg"))
    text = "\n".join(report_lines(result_a))
    assert "per residual" in text and "held-out fit, design model" in text


def _log_with(log: ExperimentLog, **changes) -> ExperimentLog:
    return dataclasses.replace(log, **changes)


def _defect_columns(log, rig):
    return [(i.column, i.problem) for i in check_log(log, rig).defects]


def test_a_good_log_has_no_issue(log_a, preset):
    assert check_log(log_a, preset).issues == ()


@pytest.mark.parametrize(("case", "column", "words"), [
    ("jitter", "time_s", "not uniformly sampled"),
    ("gap", "time_s", "gap"),
    ("backwards", "time_s", "not increasing"),
    ("slow", "time_s", "need at least"),
    ("short", "time_s", "at least 0.25 s"),
    ("saturated", "command_V", "limit"),
    ("clipped", "pressure_MPa", "clipped"),
    ("full_scale", "force_N", "full scale"),
    ("constant", "spool_1", "constant"),
])
def test_every_log_defect_names_its_column(log_a, preset, case, column, words):
    t, u = log_a.time_s.copy(), log_a.command_V.copy()
    if case == "jitter":
        t[100:110] += 0.3 * log_a.sample_period_s
        log = _log_with(log_a, time_s=t)
    elif case == "gap":
        keep = np.r_[0:1000, 1003:log_a.n_samples]
        log = ExperimentLog(t[keep], u[keep], log_a.position_m[keep], log_a.pressure_Pa[keep],
                            log_a.spool[keep], log_a.force_N[keep])
    elif case == "backwards":
        t[500] = t[498]
        log = _log_with(log_a, time_s=t)
    elif case == "slow":
        log = ExperimentLog(t[::5], u[::5], log_a.position_m[::5], log_a.pressure_Pa[::5],
                            log_a.spool[::5], log_a.force_N[::5])
    elif case == "short":
        log = log_a.segment(0, 1000)
    elif case == "saturated":
        u[200:230] = preset.limits.u_max_V
        log = _log_with(log_a, command_V=u)
    elif case == "clipped":
        p = log_a.pressure_Pa
        log = _log_with(log_a, pressure_Pa=np.clip(p, -np.inf, 0.6 * p.max()))
    elif case == "full_scale":
        f = log_a.force_N.copy()
        f[300:305] = 10.0 / preset.sensors.force_V_per_N
        log = _log_with(log_a, force_N=f)
    else:
        log = _log_with(log_a, spool=np.full(log_a.n_samples, 0.01))
    found = _defect_columns(log, preset)
    assert any(c == column and words in prob for c, prob in found), found
    with pytest.raises(LogDefect, match=column):
        identify(log, preset)


def test_a_plain_low_frequency_sine_says_what_it_lacks(experiment, preset):
    sine = dataclasses.replace(experiment, duration_s=1.0,
                               reference=MultisineReference(1.3e-3, (5.0,), (0.4e-3,), (0.0,)),
                               dither=experiment.dither.scaled(0.0))
    log = run_experiment(sine, rig=off_preset_rig("A"), plant="load-pressure", seed=0)
    check = check_log(log, preset)
    assert check.defects == ()
    lacking = {name for issue in check.lacks for name in issue.parameters}
    assert {"valve_natural_frequency_Hz", "valve_damping_ratio", "supply_pressure_Pa"} <= lacking
    with pytest.raises(LogDefect, match="dither"):
        identify(log, preset)
    partial = identify(log, preset, IdentificationOptions(partial=True))
    for name in lacking:
        est = partial.estimate(name)
        assert est.status == "not identified" and "lacked" in est.reason
        assert est.value == preset.value(name)  # the rig's value kept, not a fitted number
    rig = partial.rig(preset)
    assert rig.valve.true_natural_frequency_Hz == preset.valve.true_natural_frequency_Hz
    assert "not identified" in rig.notes["valve_natural_frequency_Hz"]
    assert "valve_natural_frequency_Hz" not in rig.standard_errors


def test_without_a_load_cell_only_ratios(log_a, preset):
    res = identify(log_a.without("force"), preset)
    assert res.model == "hydraulic"
    truth = truth_values(off_preset_rig("A"), preset)
    for name in ("mass_kg", "damping_N_s_per_m", "coulomb_friction_N"):
        assert res.estimate(name).status == "not identified"
        assert "load cell" in res.estimate(name).reason
    assert res.estimate("area_m2").status == "fixed"
    A = preset.actuator.area_m2
    # What is identifiable: K'/A and beta_e A (for the rig's V_t), and the valve.
    assert res.value("flow_gain_m3_per_s") / A == pytest.approx(
        truth["flow_gain_m3_per_s"] / truth["area_m2"], rel=0.03)
    assert res.value("bulk_modulus_Pa") * A == pytest.approx(
        truth["bulk_modulus_Pa"] * truth["area_m2"], rel=0.03)
    assert res.value("valve_gain_per_V") == pytest.approx(truth["valve_gain_per_V"], rel=0.03)
    assert "design" not in res.held_out.fits
    rig = res.rig(preset)
    assert rig.actuator.mass_kg == preset.actuator.mass_kg
    assert "mass_kg" not in rig.standard_errors


def test_without_a_spool_signal_only_the_product_of_the_valve_gains(log_a, preset):
    res = identify(log_a.without("spool"), preset)
    truth = truth_values(off_preset_rig("A"), preset)
    assert res.estimate("valve_gain_per_V").status == "fixed"
    assert res.value("valve_gain_per_V") == preset.valve.amplifier_gain_per_V
    product = res.value("valve_gain_per_V") * res.value("flow_gain_m3_per_s")
    assert product == pytest.approx(truth["valve_gain_per_V"] * truth["flow_gain_m3_per_s"],
                                    rel=0.03)
    assert res.value("mass_kg") == pytest.approx(truth["mass_kg"], rel=0.03)
    assert [f.signal for f in res.residuals] == ["position", "pressure"]


def test_a_solve_that_does_not_converge_is_reported(log_a, preset):
    with pytest.raises(SolverFailed, match="did not converge"):
        identify(log_a, preset, IdentificationOptions(max_iter=2))


def test_options_are_validated():
    with pytest.raises(ValueError, match="holdout_fraction"):
        IdentificationOptions(holdout_fraction=0.7)
    with pytest.raises(ValueError, match="max_iter"):
        IdentificationOptions(max_iter=0)


def test_log_csv_round_trip_and_units(log_a, preset, tmp_path):
    path = tmp_path / "log.csv"
    write_log(path, log_a)
    back = read_log(path, preset)
    for name in ("time_s", "command_V", "position_m", "pressure_Pa", "spool", "force_N"):
        np.testing.assert_allclose(getattr(back, name), getattr(log_a, name), rtol=1e-9,
                                   atol=1e-12)
    n = 50
    sd, sf = preset.sensors.displacement_V_per_m, preset.sensors.force_V_per_N
    rows = np.column_stack([log_a.time_s[:n] * 1e3, log_a.command_V[:n], log_a.position_m[:n] * sd,
                            log_a.pressure_Pa[:n] / 1e5, log_a.spool[:n] * 10,
                            log_a.force_N[:n] * sf])
    other = tmp_path / "other.csv"
    np.savetxt(other, rows, delimiter=",", comments="", fmt="%.12g",
               header="time_ms,command_V,position_V,pressure_bar,spool_V,force_V")
    back = read_log(other, preset)
    np.testing.assert_allclose(back.position_m, log_a.position_m[:n], rtol=1e-9)
    np.testing.assert_allclose(back.pressure_Pa, log_a.pressure_Pa[:n], rtol=1e-9, atol=1e-6)
    np.testing.assert_allclose(back.spool, log_a.spool[:n], rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(back.force_N, log_a.force_N[:n], rtol=1e-9)
    assert back.column("pressure") == "pressure_bar"


@pytest.mark.parametrize(("text", "words"), [
    ("time_s,command_V,pressure_MPa\n0,1,2\n", "expected one time_<s|ms>"),
    ("time_s,command_V,position_mm,pressure_MPa\n0,1,x,2\n", "line 2: column 'position_mm'"),
    ("time_s,command_V,position_mm,pressure_psi\n0,1,1,2\n", "unit must be Pa, kPa, MPa or bar"),
    ("time_s,command_V,position_mm,pressure_MPa,spool\n0,1,1,2,0\n", "'spool': no unit"),
    ("time_s,command_V,position_mm,pressure_MPa\n0,1,nan,2\n", "finite"),
])
def test_bad_log_files_are_one_clear_error(tmp_path, preset, text, words):
    path = tmp_path / "bad.csv"
    path.write_text(text)
    with pytest.raises(ValueError, match=words):
        read_log(path, preset)


@pytest.mark.slow  # excite, a 2 s log and identify
def test_command_line_excite_simulate_identify(tmp_path, capsys, preset):
    exc, csv, log, out, plot = (tmp_path / n for n in ("exc.json", "exc.csv", "log.csv",
                                                        "rig.toml", "id.png"))
    assert main(["--quiet", "excite", "--duration-s", "0.5", "-o", str(exc), "--csv", str(csv)]) == 0
    assert csv.read_text().splitlines()[0] == "time_s,reference_m,dither_V"
    assert main(["--quiet", "simulate", str(exc), "--plant", "load-pressure", "--log", str(log)]) == 0
    assert read_log(log, preset).n_samples == 2500
    capsys.readouterr()
    assert main(["identify", str(log), "-o", str(out), "--plot", str(plot)]) == 0
    printed = capsys.readouterr().out
    assert "Solve_Succeeded" in printed and "per residual" in printed
    rig = load_rig(out)
    assert "flow_gain_m3_per_s" in rig.standard_errors
    assert tomllib.loads(out.read_text())["notes"]["total_volume_m3"].startswith("not identified")
    assert plot.stat().st_size > 10_000


def _one_line_error(code, err, *needles):
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    for n in needles:
        assert n in lines[0], lines[0]


def test_command_line_errors(tmp_path, capsys, log_a, preset):
    good = tmp_path / "log.csv"
    write_log(good, log_a)
    bad = tmp_path / "saturated.csv"
    u = log_a.command_V.copy()
    u[100:120] = -preset.limits.u_max_V
    write_log(bad, dataclasses.replace(log_a, command_V=u))
    out = tmp_path / "rig.toml"
    code = main(["--quiet", "identify", str(bad), "-o", str(out)])
    _one_line_error(code, capsys.readouterr().err, "saturated.csv", "command_V", "limit")
    assert not out.exists()
    rig_in = tmp_path / "in.toml"
    rig_in.write_text(rig_toml(preset))
    before = rig_in.read_bytes(), good.read_bytes()
    code = main(["--quiet", "identify", str(good), "--rig", str(rig_in), "-o", str(rig_in)])
    _one_line_error(code, capsys.readouterr().err, "-o", "refusing to write over an input")
    code = main(["--quiet", "identify", str(good), "-o", str(tmp_path / "x.json")])
    _one_line_error(code, capsys.readouterr().err, "-o", ".toml")
    assert (rig_in.read_bytes(), good.read_bytes()) == before
    code = main(["--quiet", "identify", str(good), "-o", str(out), "--max-iter", "2"])
    err = capsys.readouterr().err
    assert code == 1 and "did not converge" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code = main(["--quiet", "simulate", str(good), "--log", str(tmp_path / "l.csv")])
    _one_line_error(code, capsys.readouterr().err, "log.csv")


def test_ctrl_c_during_the_solve_is_an_interrupt(experiment, preset):
    import os
    import signal
    import threading

    log = run_experiment(experiment, rig=off_preset_rig("A"), plant="load-pressure",
                         duration_s=2.0)

    def progress(msg):
        if msg.startswith("multiple shooting"):
            threading.Timer(0.2, os.kill, (os.getpid(), signal.SIGINT)).start()

    with pytest.raises(KeyboardInterrupt):
        identify(log, preset, progress=progress)


@pytest.mark.slow  # a robust tune
def test_tune_takes_the_identified_rig(tmp_path, capsys, result_a, preset):
    rig_file = tmp_path / "rig_id.toml"
    rig_file.write_text(rig_toml(result_a.rig(preset)))
    assert main(["--quiet", "example-data", "-o", str(tmp_path / "data")]) == 0
    design = tmp_path / "design.json"
    code = main(["--quiet", "tune", "--rig", str(rig_file), "--specimen",
                 str(tmp_path / "data" / "case1_volts.csv"), "--model", "poly", "--duration-s", "0.1",
                 "-o", str(design)])
    assert code == 0, capsys.readouterr().err
    from backstep.design import load_design

    tuned = load_design(design)
    assert tuned.rig.actuator.mass_kg == pytest.approx(result_a.value("mass_kg"))
    assert tuned.rig.valve.time_constant_s == pytest.approx(
        result_a.rig(preset).valve.time_constant_s)


def test_log_length_is_bounded(log_a, preset, tmp_path):
    path = tmp_path / "log.csv"
    write_log(path, log_a)
    with pytest.raises(ValueError, match="expected at most 100"):
        read_log(path, preset, max_rows=100)


@pytest.mark.slow  # subprocess start-ups
def test_help_of_the_new_subcommands():
    import subprocess
    import sys

    for cmd in ("excite", "identify"):
        proc = subprocess.run([sys.executable, "-m", "backstep.cli", cmd, "--help"],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and "usage: backstep" in proc.stdout
    proc = subprocess.run([sys.executable, "-m", "backstep.cli", "simulate", "--help"],
                          capture_output=True, text=True)
    assert "--log" in proc.stdout
