"""The command line: real subcommands end to end, and every user error as one clean line."""

from __future__ import annotations

import json
import os
import signal
import stat
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from backstep.cli import main


def run(capsys, *argv):  # type: ignore[no-untyped-def]
    code = main(list(argv))
    out = capsys.readouterr()
    return code, out.out, out.err


def assert_clean_error(code, err, *needles):  # type: ignore[no-untyped-def]
    assert code == 2, err
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    for n in needles:
        assert n in lines[0], lines[0]


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    assert main(["--quiet", "example-data", "-o", str(d)]) == 0
    return d


@pytest.mark.slow  # 8 subprocess start-ups
def test_help_for_every_subcommand():
    for cmd in ([], ["law"], ["fit"], ["tune"], ["simulate"], ["export-c"], ["reproduce-paper"],
                ["example-data"]):
        proc = subprocess.run([sys.executable, "-m", "backstep.cli", *cmd, "--help"],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and "usage: backstep" in proc.stdout


def test_law_prints_the_derived_law(capsys):
    code, out, _ = run(capsys, "law", "--rig", "paper", "--design-model", "paper",
                       "--no-integral", "--estimator", "observer")
    assert code == 0
    assert "beta1 = 9.00003e+11" in out and "Eq. 29 eigenvalues (4 x 4)" in out
    assert "operation count of u" in out
    # The default: the richest model the rig provides, integral action, spool estimate.
    code, out, _ = run(capsys, "law")
    assert code == 0 and "orifice+leakage+friction, integral action, estimator spool" in out
    assert "Eq. 29 eigenvalues (5 x 5)" in out and "keeps its input" in out


@pytest.mark.slow
@pytest.mark.parametrize(("csv", "model", "extra"), [
    ("case1_volts.csv", "poly", []),
    ("rubber_mm_N.csv", "pwl", ["--low", "0.8", "--high", "2.2", "--units", "mm",
                                "--freq-hz", "20"]),
    # Nominal tunes where the robust one would test nothing more (and costs 5-10x): the
    # robust path is exercised by the first two.
    ("cyclic_hysteresis.csv", "spline", ["--nominal"]),
    ("case1_volts.csv", "linear", ["--force-feedback", "--nominal"]),
])
def test_fit_tune_simulate_export_workflow(capsys, data, tmp_path, csv, model, extra):
    spec = tmp_path / "spec.json"
    code, out, _ = run(capsys, "fit", str(data / csv), "--model", model, "-o", str(spec),
                       "--plot", str(tmp_path / "fit.png"))
    assert code == 0 and spec.exists() and (tmp_path / "fit.png").stat().st_size > 1000
    assert "phi-2prime err" in out
    design = tmp_path / "design.json"
    code, out, err = run(capsys, "--progress", "tune", "--specimen", str(spec), "-o",
                         str(design), "--duration-s", "0.3", *extra)
    assert code == 0, err
    assert "  iteration   1: objective" in err  # progress on stderr, as asked
    assert ("robust" in out) == ("--nominal" not in extra)
    assert "stability margin: with gains x 1.25" in out and "validation plant" in out
    d = json.loads(design.read_text())
    assert d["schema"] == "backstep.design/2" and d["specimen"]["kind"] in (
        "polynomial", "piecewise_linear", "bspline", "linear")
    assert d["controller"]["force_feedback"] == ("--force-feedback" in extra)
    assert d["predicted"]["max_abs_u_V"] <= d["rig"]["limits"]["u_max_V"]
    metrics = tmp_path / "m.json"
    code, out, _ = run(capsys, "simulate", str(design), "--plant", "validation",
                       "--metrics-json", str(metrics), "--plot", str(tmp_path / "sim.png"))
    assert code == 0 and json.loads(metrics.read_text())["plant"] == "validation"
    code, out, _ = run(capsys, "simulate", str(design))
    assert code == 0 and "design file predicted" in out
    code, out, _ = run(capsys, "export-c", str(design), "-o", str(tmp_path / "c"),
                       "--precision", "float32")
    assert code == 0
    proc = subprocess.run(["make", "-C", str(tmp_path / "c"), "check"], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr


@pytest.mark.slow  # a tune (the fast loop keeps test_tune_nominal_opt_out_is_labelled)
def test_tune_from_csv_directly(capsys, data, tmp_path):
    design = tmp_path / "d.json"
    code, _, err = run(capsys, "--quiet", "tune", "--specimen", str(data / "case1_volts.csv"),
                       "--model", "poly", "-o", str(design), "--duration-s", "0.25",
                       "--nominal", "--no-range")
    assert code == 0, err
    doc = json.loads(design.read_text())
    assert doc["provenance"]["input_sha256"] and doc["specimen"]["kind"] == "polynomial"
    assert "monte_carlo" not in doc["validation"]  # --no-range


CSV_ERRORS = [
    ("", "empty file"),
    ("displacement_mm,force_N\n", "header only"),
    ("position_mm,force_N\n1,2\n", "expected one displacement_"),
    ("displacement_in,force_N\n1,2\n2,3\n", "unit must be m, mm or V"),
    ("displacement_mm,force_lbf\n1,2\n2,3\n", "unit must be N, kN or V"),
    ("displacement_mm,force_N\n1,2\n2,abc\n", "line 3: column 'force_N': expected a number"),
    ("displacement_mm,force_N\n1,2\n2,nan\n", "expected a finite number"),
    ("displacement_mm,force_N\n1,2\ninf,3\n", "expected a finite number"),
    ("displacement_mm,force_N\n1,2\n1,3\n1,4\n", "zero displacement span"),
    ("displacement_m,force_N\n1,2\n5,3\n", "wrong unit?"),
    ("displacement_mm,force_kN\n1,2\n2,3e9\n", "wrong unit?"),
    ("displacement_mm,force_N\n1,2\n2,3\n3,5\n", "needs at least 5"),
]


@pytest.mark.parametrize(("text", "needle"), CSV_ERRORS)
def test_fit_bad_data_is_one_line_exit_2_no_output(capsys, tmp_path, text, needle):
    bad = tmp_path / "bad.csv"
    bad.write_text(text)
    out = tmp_path / "spec.json"
    code, _, err = run(capsys, "fit", str(bad), "--model", "poly", "-o", str(out))
    assert_clean_error(code, err, "bad.csv", needle)
    assert not out.exists()
    assert not list(tmp_path.glob(".spec.json*"))


def test_fit_missing_file_and_bad_options(capsys, tmp_path, data):
    out = tmp_path / "s.json"
    code, _, err = run(capsys, "fit", str(tmp_path / "nope.csv"), "-o", str(out))
    assert_clean_error(code, err, "nope.csv", "file not found")
    code, _, err = run(capsys, "fit", str(data / "case1_volts.csv"), "--degree", "40",
                       "-o", str(out))
    assert_clean_error(code, err, "degree")
    code, _, err = run(capsys, "fit", str(data / "case1_volts.csv"), "-o", str(tmp_path / "x.txt"))
    assert_clean_error(code, err, "-o", ".json")
    code, _, err = run(capsys, "fit", str(data / "case1_volts.csv"), "--rig",
                       str(tmp_path / "rig.toml"), "-o", str(out))
    assert_clean_error(code, err, "rig.toml", "file not found")
    assert not out.exists()


@pytest.fixture(scope="module")
def good_design(tmp_path_factory, data):
    d = tmp_path_factory.mktemp("design")
    spec = d / "spec.json"
    assert main(["--quiet", "fit", str(data / "case1_volts.csv"), "-o", str(spec)]) == 0
    design = d / "design.json"
    # A nominal tune: these tests read a valid design file (the robust tune is tested by
    # the workflow test); 0.25 s converges in fewer iterations than 0.2 s.
    assert main(["--quiet", "tune", "--specimen", str(spec), "-o", str(design),
                 "--duration-s", "0.25", "--nominal", "--no-range"]) == 0
    return json.loads(design.read_text())


def _mutate(doc, path, value):  # type: ignore[no-untyped-def]
    import copy

    doc = copy.deepcopy(doc)
    cur = doc
    for key in path[:-1]:
        cur = cur[key]
    if value is KeyError:
        del cur[path[-1]]
    else:
        cur[path[-1]] = value
    return doc


DESIGN_ERRORS = [
    (("controller", "gains", "C2"), -3.0, "controller.gains.C2: expected a positive number"),
    (("controller", "gains", "C4"), KeyError, "controller.gains.C4: missing"),
    (("controller", "gains", "C9"), 300.0, "controller.gains.C9: unknown gain"),
    (("controller", "design_model"), "orifice+turbulence", "controller.design_model"),
    (("controller", "estimator"), "magic", "controller.estimator"),
    (("controller", "schedule"), {"kind": "ramp", "rho0": [0.5, 0.5], "duration_s": 0.01},
     "controller.schedule.rho0: expected 5 entries"),
    (("rig", "actuator", "mass_kg"), KeyError, "mass_kg"),
    (("rig", "actuator", "total_volume_m3"), 0.0, "total_volume_m3 must be a positive"),
    (("rig", "sensors"), KeyError, "rig.sensors: missing"),
    (("schema",), "backstep.design/0", "schema: expected"),
    (("specimen", "kind"), "cubic", "specimen.kind"),
    (("reference", "frequency_Hz"), KeyError, "reference.frequency_Hz is missing"),
    (("initial_state",), [0, 0], "initial_state"),
    (("controller", "delay_samples"), 3, "delay_samples"),
    (("rig", "limits", "u_max_V"), "ten", "rig.limits.u_max_V: expected a finite number"),
]


@pytest.mark.parametrize(("path", "value", "needle"), DESIGN_ERRORS)
def test_simulate_bad_design_is_one_line(capsys, tmp_path, good_design, path, value, needle):
    f = tmp_path / "design.json"
    f.write_text(json.dumps(_mutate(good_design, path, value)))
    metrics = tmp_path / "m.json"
    code, _, err = run(capsys, "simulate", str(f), "--metrics-json", str(metrics))
    assert_clean_error(code, err, "design.json", needle)
    assert not metrics.exists()
    code, _, err = run(capsys, "export-c", str(f), "-o", str(tmp_path / "c"))
    assert_clean_error(code, err, needle)
    assert not (tmp_path / "c").exists()


def test_design_file_not_json_or_empty(capsys, tmp_path):
    for text, needle in (("", "empty file"), ("{nope", "not valid JSON"), ("[1]", "JSON object"),
                         ('{"schema": NaN}', "not a finite number")):
        f = tmp_path / "d.json"
        f.write_text(text)
        code, _, err = run(capsys, "simulate", str(f))
        assert_clean_error(code, err, "d.json", needle)


@pytest.mark.parametrize(("argv", "needle"), [
    (["--low", "1.8", "--high", "0.8"], "expected low < high"),
    (["--freq-hz", "-30"], "--freq-hz"),
    (["--u-max-v", "0"], "--u-max-v"),
    (["--duration-s", "0"], "--duration-s"),
    (["--low", "0", "--high", "100", "--units", "mm"], "outside the actuator stroke"),
    (["--u-max-v", "0.1"], "NOT feasible"),
])
def test_tune_impossible_options(capsys, tmp_path, data, argv, needle):
    out = tmp_path / "d.json"
    code, _, err = run(capsys, "--quiet", "tune", "--specimen", str(data / "case1_volts.csv"),
                       "--model", "poly", "-o", str(out), *argv)
    assert_clean_error(code, err, needle)
    assert not out.exists()


def test_tune_solver_failure_exits_nonzero_and_says_so(capsys, tmp_path, data):
    out = tmp_path / "d.json"
    code, _, err = run(capsys, "--quiet", "tune", "--specimen", str(data / "case1_volts.csv"),
                       "--model", "poly", "-o", str(out), "--max-iter", "1", "--solver", "ipopt",
                       "--duration-s", "0.1", "--nominal")
    assert code == 1
    assert "solver failed" in err and "Maximum_Iterations_Exceeded" in err
    assert not out.exists()


def test_errors_in_a_subprocess_have_no_traceback(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "backstep.cli", "simulate",
                           str(tmp_path / "missing.json")], capture_output=True, text=True)
    assert proc.returncode == 2
    assert proc.stderr.strip().count("\n") == 0 and "Traceback" not in proc.stderr
    assert "missing.json: file not found" in proc.stderr


def test_reproduce_paper_rejects_a_file_as_output(capsys, tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    code, _, err = run(capsys, "reproduce-paper", "-o", str(f))
    assert_clean_error(code, err, "not a directory")
    assert Path(f).read_text() == "x"


@pytest.mark.parametrize("argv", [["tune", "--specimen", "x.json", "-o", "d.json", "--freq-hz", "abc"],
                                  ["export-c", "d.json", "-o", "c", "--precision", "float16"],
                                  ["fit"], ["nonsense"]])
def test_usage_errors_are_one_line_too(capsys, argv):
    with pytest.raises(SystemExit) as exc:
        main(argv)
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert len(err.strip().splitlines()) == 1 and "error:" in err


def test_help_of_every_subcommand_shows_the_defaults():
    import argparse

    from backstep.cli import build_parser

    parser = build_parser()
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(sub.choices) == {"law", "fit", "tune", "simulate", "export-c", "reproduce-paper",
                                "example-data", "excite", "identify", "verify", "program",
                                "accuracy"}
    for name, p in sub.choices.items():
        text = " ".join(p.format_help().split())
        for a in p._actions:
            if a.option_strings and a.nargs != 0 and a.default not in (None, argparse.SUPPRESS):
                assert f"(default: {a.default})" in text or "default" in (a.help or ""), (name, a.dest)
    fit_help = " ".join(sub.choices["fit"].format_help().split())
    assert "(default: poly)" in fit_help and "(default: paper)" in fit_help
    assert "(default: float64)" in sub.choices["export-c"].format_help()
    assert "--force" in sub.choices["export-c"].format_help()


def test_fit_reads_a_lab_export_and_says_what_it_assumed(capsys, tmp_path):
    rows = "".join(f"{x:.3f}".replace(".", ",") + f";{100 + 300 * x:.2f}".replace(".", ",") + "\n"
                   for x in np.linspace(0.8, 1.8, 30))
    data = tmp_path / "lab.csv"
    data.write_bytes(("\ufeff# specimen 4\nDisplacement (mm);Force (N)\n" + rows).encode())
    code, out, err = run(capsys, "fit", str(data), "--model", "linear", "-o", str(tmp_path / "s.json"),
                         "--verbose")
    assert code == 0, err
    assert "assumed encoding: UTF-8 with a byte-order mark" in err
    assert "assumed delimiter: ';'" in err and "assumed decimal comma" in err
    assert "30 points" in out


def test_fit_shows_progress_on_a_terminal_or_with_progress_never_with_quiet(capsys, tmp_path,
                                                                           monkeypatch):
    x = np.random.default_rng(0).uniform(0.8, 1.8, 100_000)
    data = tmp_path / "long.csv"
    np.savetxt(data, np.c_[x, 100 + 300 * x], delimiter=",", header="displacement_mm,force_N",
               comments="", fmt="%.5f")
    code, _, err = run(capsys, "fit", str(data), "-o", str(tmp_path / "s.json"))
    assert code == 0 and err == ""  # stderr is no terminal here: no progress
    code, _, err = run(capsys, "fit", str(data), "-o", str(tmp_path / "s.json"), "--progress")
    assert code == 0 and "read 100,000 rows" in err and "fitting spline (4/4)" in err
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    code, _, err = run(capsys, "fit", str(data), "-o", str(tmp_path / "s.json"))
    assert code == 0 and "read 100,000 rows" in err
    code, _, err = run(capsys, "--quiet", "fit", str(data), "-o", str(tmp_path / "s.json"))
    assert code == 0 and err == ""


def test_a_failing_command_on_a_terminal_still_ends_with_its_error_line(capsys, tmp_path,
                                                                         monkeypatch):
    monkeypatch.setattr("sys.stderr.isatty", lambda: True, raising=False)
    bad = tmp_path / "d.csv"
    bad.write_text("displacement_mm,force_N\n" + "1,2\n" * 5 + "2,n/a\n")
    code, _, err = run(capsys, "fit", str(bad), "-o", str(tmp_path / "s.json"))
    assert code == 2 and err.strip().splitlines()[-1].startswith("backstep fit: error:")


def test_written_files_honour_the_umask(capsys, tmp_path, data):
    old = os.umask(0o027)
    try:
        code, _, err = run(capsys, "--quiet", "fit", str(data / "case1_volts.csv"), "-o",
                           str(tmp_path / "s.json"), "--plot", str(tmp_path / "f.png"))
        code2, _, _ = run(capsys, "--quiet", "example-data", "-o", str(tmp_path / "ex"))
    finally:
        os.umask(old)
    assert code == 0 and code2 == 0, err
    assert stat.S_IMODE((tmp_path / "s.json").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "f.png").stat().st_mode) == 0o640
    assert stat.S_IMODE((tmp_path / "ex").stat().st_mode) == 0o750
    assert stat.S_IMODE((tmp_path / "ex" / "rubber_mm_N.csv").stat().st_mode) == 0o640


def test_folders_the_toolkit_wrote_are_rewritten_others_only_with_force(capsys, tmp_path):
    out = tmp_path / "data"
    assert run(capsys, "--quiet", "example-data", "-o", str(out))[0] == 0
    assert run(capsys, "--quiet", "example-data", "-o", str(out))[0] == 0  # its own folder
    (out / "notes.txt").write_text("mine")
    code, _, err = run(capsys, "example-data", "-o", str(out))
    assert_clean_error(code, err, "notes.txt", "--force")
    assert run(capsys, "--quiet", "example-data", "-o", str(out), "--force")[0] == 0
    assert (out / "notes.txt").read_text() == "mine"


@pytest.mark.parametrize("command", ["fit", "example-data", "reproduce-paper"])
def test_ctrl_c_mid_command_is_130_and_leaves_nothing(capsys, tmp_path, monkeypatch, data, command):
    def interrupt(*_args, **_kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    def write_then_interrupt(folder, *_args, **_kwargs):  # type: ignore[no-untyped-def]
        (Path(folder) / "results.md").write_text("half")
        raise KeyboardInterrupt

    work = tmp_path / "work"
    work.mkdir()
    if command == "fit":  # interrupted while the figure is drawn: the JSON is already written
        monkeypatch.setattr("backstep.plots.save_figure", interrupt)
        argv = ["fit", str(data / "case1_volts.csv"), "-o", str(work / "s.json"), "--plot",
                str(work / "f.png")]
    elif command == "example-data":
        monkeypatch.setattr("backstep.datasets.write_examples", write_then_interrupt)
        argv = ["example-data", "-o", str(work / "out")]
    else:
        monkeypatch.setattr("backstep.paper.reproduce", write_then_interrupt)
        argv = ["reproduce-paper", "-o", str(work / "out")]
    code, _, err = run(capsys, *argv)
    assert code == 130 and err.strip() == f"backstep {command}: interrupted"
    assert list(work.iterdir()) == []  # no output, no temporary file or folder


def test_warnings_do_not_come_before_the_clean_error(capsys, monkeypatch, tmp_path):
    def overflow_then_fail(*_args, **_kwargs):  # type: ignore[no-untyped-def]
        np.float64(1e308) * 10  # numpy: RuntimeWarning, overflow encountered
        raise ValueError("data.csv: column 'force_N': expected below 1e+07 N (wrong unit?)")

    monkeypatch.setattr("backstep.fitting.load_specimen_csv", overflow_then_fail)
    code, _, err = run(capsys, "fit", "data.csv", "-o", str(tmp_path / "s.json"))
    assert_clean_error(code, err, "data.csv", "wrong unit?")
    assert "RuntimeWarning" not in err


STOPS = [(signal.SIGINT, 130, "backstep {}: interrupted"),
         (signal.SIGTERM, 143, "backstep {}: interrupted (SIGTERM)"),
         (signal.SIGHUP, 129, "backstep {}: interrupted (SIGHUP)")]


def _signal_mid_run(argv, folder, sig, started, delay_s=0.0):  # type: ignore[no-untyped-def]
    """Run the CLI in a subprocess in ``folder``, send ``sig`` ``delay_s`` after
    ``started(line)`` holds for a progress line; (exit status, stderr after the signal)."""
    import time

    proc = subprocess.Popen([sys.executable, "-m", "backstep.cli", "--progress", *argv],
                            stderr=subprocess.PIPE, text=True, cwd=folder)
    assert proc.stderr is not None
    try:
        for line in proc.stderr:
            if started(line):
                break
        else:
            raise AssertionError("the command ended before the signal")
        time.sleep(delay_s)
        proc.send_signal(sig)
        rest = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
        proc.wait()
    return proc.returncode, rest


@pytest.mark.slow  # a subprocess and a long fit
@pytest.mark.parametrize(("sig", "status", "line"), STOPS, ids=[s[0].name for s in STOPS])
def test_a_signal_stops_a_long_fit_promptly_and_leaves_nothing(tmp_path, sig, status, line):
    x = np.random.default_rng(0).uniform(0.8, 1.8, 400_000)
    data = tmp_path / "long.csv"
    np.savetxt(data, np.c_[x, 100 + 300 * x], delimiter=",", header="displacement_mm,force_N",
               comments="", fmt="%.5f")
    code, rest = _signal_mid_run(["fit", "long.csv", "-o", "s.json", "--plot", "f.png"], tmp_path,
                                 sig, lambda ln: "read 400,000 rows" in ln)  # the fit has started
    assert code == status and rest.strip().splitlines() == [line.format("fit")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["long.csv"]  # no output, no temp file


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "status", "line"), STOPS[1:], ids=[s[0].name for s in STOPS[1:]])
@pytest.mark.parametrize("solver", ["slsqp", "ipopt"])
def test_a_signal_during_tune_is_one_line(tmp_path, good_design, sig, status, line, solver):
    (tmp_path / "spec.json").write_text(json.dumps(
        {"schema": "backstep.specimen/1", "specimen": good_design["specimen"]}))
    code, rest = _signal_mid_run(["tune", "--specimen", "spec.json", "-o", "t.json", "--solver",
                                  solver, "--nominal"], tmp_path, sig,
                                 lambda ln: "first iteration" in ln)  # after the estimate line
    assert code == status and rest.strip().splitlines() == [line.format("tune")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.json"]


@pytest.mark.slow
@pytest.mark.parametrize(("sig", "status", "line"), STOPS, ids=[s[0].name for s in STOPS])
def test_a_signal_during_identify_is_one_line_and_leaves_nothing(tmp_path_factory, sig, status,
                                                                 line):
    work = tmp_path_factory.mktemp("identify")
    assert main(["--quiet", "excite", "-o", str(work / "exc.json"), "--duration-s", "1"]) == 0
    assert main(["--quiet", "simulate", str(work / "exc.json"), "--plant", "load-pressure",
                 "--log", str(work / "log.csv")]) == 0
    before = sorted(p.name for p in work.iterdir())
    code, rest = _signal_mid_run(["identify", "log.csv", "-o", "r.toml", "--plot", "id.png",
                                  "--report", "id.json"], work, sig,
                                 lambda ln: "multiple shooting" in ln, delay_s=0.5)  # in IPOPT
    assert code == status and rest.strip().splitlines() == [line.format("identify")]
    assert sorted(p.name for p in work.iterdir()) == before


@pytest.mark.slow
@pytest.mark.codegen
@pytest.mark.parametrize(("sig", "status", "line"), STOPS, ids=[s[0].name for s in STOPS])
def test_a_signal_during_export_leaves_no_folder(tmp_path, good_design, sig, status, line):
    import time

    (tmp_path / "d.json").write_text(json.dumps(good_design))
    proc = subprocess.Popen([sys.executable, "-m", "backstep.cli", "export-c", "d.json", "-o",
                             "dsp"], stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        deadline = time.monotonic() + 60
        while not any(p.name.startswith(".dsp.") for p in tmp_path.iterdir()):  # building
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.01)
        proc.send_signal(sig)
        err = proc.communicate(timeout=60)[1]
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == status and err.strip().splitlines() == [line.format("export-c")]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json"]


@pytest.mark.slow
def test_tune_past_max_time_is_a_run_failure_and_writes_nothing(capsys, tmp_path, good_design,
                                                                monkeypatch):
    import time

    from tuning.problem import TuningProblem

    spec = tmp_path / "spec.json"
    spec.write_text(json.dumps({"schema": "backstep.specimen/1",
                                "specimen": good_design["specimen"]}))
    # Every evaluation made 0.25 s slower: in a process where everything is compiled and
    # loaded the robust tune's solve itself can finish within the 1 s (the test failed so in
    # the whole suite on 2026-12-18).
    evaluate = TuningProblem.evaluate

    def slow(self, theta):  # type: ignore[no-untyped-def]
        time.sleep(0.25)
        return evaluate(self, theta)

    monkeypatch.setattr(TuningProblem, "evaluate", slow)
    code, out, err = run(capsys, "tune", "--specimen", str(spec), "-o", str(tmp_path / "t.json"),
                         "--max-time", "1")
    assert code == 1 and out == ""
    assert err.strip().splitlines() == [err.strip()]
    assert "run failed: stopped at --max-time (1 s of wall time)" in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["spec.json"]


def test_building_the_parser_imports_nothing_heavy():
    code = ("import sys\nfrom backstep.cli import build_parser\nbuild_parser()\n"
            "print(sorted(m for m in ('numpy', 'casadi', 'scipy', 'matplotlib') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr


def test_a_file_error_loads_no_scipy():
    code = ("import sys\nfrom backstep.cli import main\n"
            "assert main(['simulate', 'missing.json']) == 2\n"
            "assert main(['tune', '--specimen', 'missing.json', '-o', 't.json']) == 2\n"
            "assert main(['fit', 'missing.csv', '-o', 's.json']) == 2\n"
            "print(sorted(m for m in ('scipy', 'matplotlib') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert proc.returncode == 0 and proc.stdout.strip() == "[]", proc.stderr


def test_the_parser_choices_spelled_out_match_the_library():
    from backstep.commands._common import MODEL_CHOICES
    from backstep.commands._controller_args import ESTIMATOR_CHOICES
    from backstep.controller import ESTIMATORS
    from backstep.fitting import MODEL_KINDS

    assert MODEL_CHOICES == MODEL_KINDS and ESTIMATOR_CHOICES == ESTIMATORS


def test_verify_writes_a_verified_copy_never_over_its_input(capsys, tmp_path, good_design):
    d = tmp_path / "design.json"
    d.write_text(json.dumps(good_design))
    before = d.read_bytes()
    out = tmp_path / "verified.json"
    code, text, err = run(capsys, "verify", str(d), "--samples", "12", "-o", str(out),
                          "--plot", str(tmp_path / "h.png"), "--jobs", "2")
    assert code == 0, err
    assert "95 %" in text and "unstable" in text
    assert "P(unstable) <= 0.221 with 95 % confidence (0 of 12 draws" in text
    v = json.loads(out.read_text())["verification"]
    assert v["samples"] == 12 and v["fraction_unstable"] == 0.0
    assert d.read_bytes() == before
    assert (tmp_path / "h.png").stat().st_size > 1000
    code, _, err = run(capsys, "verify", str(d), "-o", str(d))
    assert_clean_error(code, err, "design.json")
    assert d.read_bytes() == before
    code, _, err = run(capsys, "verify", str(d), "--samples", "0")
    assert_clean_error(code, err, "samples")
    for flag, value in (("--jobs", "0"), ("--max-unstable", "1.5"), ("--confidence", "1")):
        code, _, err = run(capsys, "verify", str(d), flag, value)
        assert_clean_error(code, err, flag)


def test_tune_nominal_opt_out_is_labelled(capsys, tmp_path, data):
    out = tmp_path / "n.json"
    code, text, err = run(capsys, "tune", "--specimen", str(data / "case1_volts.csv"),
                          "--model", "poly", "-o", str(out), "--duration-s", "0.2", "--nominal")
    assert code == 0, err
    assert "(1 scenario(s))" in text and ", robust" not in text
    # The prediction is the Monte-Carlo range; the nominal figures are the detail.
    assert "validation plant, 100 draws  median +-" in text and "P(unstable) <= " in text
    assert text.index("draws  median") < text.index("detail, at the nominal parameters")
    doc = json.loads(out.read_text())
    mc = doc["validation"]["monte_carlo"]
    assert mc["samples"] == 100 and mc["plant"] == "validation_two_chamber"
    assert mc["p95_peak_error_V"] >= mc["p50_peak_error_V"] > 0
    assert doc["tuning"]["scenarios"] == ["nominal"]
    assert doc["stability"]["scenarios"]["nominal"]["meets"] is True
    assert doc["validation"]["metrics"]["steady_state_peak_error_V"] > 0


def test_a_diverging_design_is_a_run_failure_not_a_traceback(capsys, tmp_path, good_design):
    # Gains far too low for this sampled loop: on the load-pressure plant it diverges.
    bad = _mutate(good_design, ("controller", "gains"), {k: 5.0 for k in
                                                         good_design["controller"]["gains"]})
    f = tmp_path / "wild.json"
    f.write_text(json.dumps(bad))
    code, _, err = run(capsys, "--quiet", "simulate", str(f), "--plant", "load-pressure",
                       "--duration-s", "0.5", "--metrics-json", str(tmp_path / "m.json"))
    lines = [ln for ln in err.strip().splitlines() if ln.strip()]
    assert code == 1 and len(lines) == 1 and "Traceback" not in err, err
    assert "run failed" in lines[0] and "diverged at t =" in lines[0]
    assert not (tmp_path / "m.json").exists()
    # Gains far too high (the most a design file may hold): on its own model the design
    # rides the valve limit: a result, said plainly. Beyond that bound: refused.
    wild = _mutate(good_design, ("controller", "gains"), {k: 1e6 for k in
                                                          good_design["controller"]["gains"]})
    f.write_text(json.dumps(wild))
    code, out, _ = run(capsys, "simulate", str(f))
    assert code == 0 and "warning: the command sits on the valve limit" in out
    f.write_text(json.dumps(_mutate(good_design, ("controller", "gains"), {
        k: 1e9 for k in good_design["controller"]["gains"]})))
    code, _, err = run(capsys, "simulate", str(f))
    assert code == 2 and "up to 1e+06 1/s" in err


def test_simulate_says_which_plant_and_units(capsys, tmp_path, good_design):
    f = tmp_path / "d.json"
    f.write_text(json.dumps(good_design))
    code, out, _ = run(capsys, "simulate", str(f), "--units", "mm")
    assert code == 0 and "on its design model" in out and "prediction" in out
    assert " mm (final" in out and "static offset" in out
    code, out, _ = run(capsys, "simulate", str(f), "--plant", "validation", "--seed", "3")
    assert code == 0 and "two-chamber validation plant" in out and "(seed 3)" in out


def test_a_profile_longer_than_the_run_is_warned_about(tmp_path):
    import argparse
    import warnings

    from backstep.rig import paper_rig
    from tuning.commands.tune import _reference_from_args

    p = tmp_path / "p.csv"
    p.write_text("time_s,displacement_mm\n0,1.0\n2.5,1.5\n5,1.0\n")
    args = argparse.Namespace(profile=str(p), units="mm", duration_s=0.5)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _reference_from_args(args, paper_rig())
    assert [str(w.message) for w in caught] == [
        f"--profile {p}: spans 5 s (3 points); the tune simulates its first 0.25 s and predicts"
        " 0.5 s (--duration-s, at most 60 s): the rest is not used"]
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        _reference_from_args(argparse.Namespace(profile=str(p), units="mm", duration_s=6.0),
                             paper_rig())
    assert caught == []


def test_verify_says_why_the_worst_draw_is_infinite():
    import dataclasses

    from backstep.commands.verify import _diverged_note
    from backstep.rig import paper_rig

    rig = paper_rig()
    assert _diverged_note(rig, 0.25) == ("25 % of the draws diverged (worst +-inf): the design is"
                                         " not stable over this uncertainty")
    wide = dataclasses.replace(rig, standard_errors={"mass_kg": 0.8 * rig.actuator.mass_kg,
                                                     "bulk_modulus_Pa": 1e6})
    assert _diverged_note(wide, 0.01).endswith(
        "; the rig file states mass_kg +-0.8x its value (1 sigma): check its standard errors")


def test_export_c_prints_the_operation_counts_as_a_sentence(capsys, tmp_path, monkeypatch,
                                                             good_design):
    import types

    def fake_export(design, out, **_kwargs):  # type: ignore[no-untyped-def]
        return types.SimpleNamespace(files=["a.c"], manifest={
            "operation_counts": {"law": 1234, "measured": 56},
            "static_analysis": {"available": False, "note": "cppcheck not found"}})

    monkeypatch.setattr("backstep.export.export_c", fake_export)
    d = tmp_path / "d.json"
    d.write_text(json.dumps(good_design))
    code, out, err = run(capsys, "export-c", str(d), "-o", str(tmp_path / "dsp"))
    assert code == 0, err
    assert "arithmetic operations per call: law 1,234, measured 56" in out
    assert "{" not in out


def test_an_interrupt_between_two_outputs_leaves_neither(capsys, tmp_path, monkeypatch,
                                                           good_design):
    def interrupt(*_args, **_kwargs):  # type: ignore[no-untyped-def]
        raise KeyboardInterrupt

    d = tmp_path / "d.json"
    d.write_text(json.dumps(good_design))
    monkeypatch.setattr("backstep.io.write_atomic", interrupt)  # the metrics, after the figure
    code, _, err = run(capsys, "simulate", str(d), "--plot", str(tmp_path / "s.png"),
                       "--metrics-json", str(tmp_path / "m.json"), "--duration-s", "0.1")
    assert code == 130 and err.strip() == "backstep simulate: interrupted"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["d.json"]


def test_law_per_mode_states_the_output_and_its_chain(capsys):
    code, out, _ = run(capsys, "law", "--mode", "force")
    assert code == 0
    assert "force control (load cell, N), design model orifice+null+leakage+friction+frame" in out
    assert "relative degree 4, the chain starts at x1" in out
    code, out, _ = run(capsys, "law", "--mode", "force-pressure", "--design-model", "orifice")
    assert code == 0 and "gains C0, C1, C2 = (300, 900, 1000) 1/s" in out
    assert "relative degree 2, the chain starts at x3; x1..x2 are zero dynamics" in out
    assert "Eq. 29 eigenvalues (3 x 3)" in out
    code, out, _ = run(capsys, "law", "--mode", "strain")
    assert code == 0 and "strain control (extensometer, m/m)" in out and "(0.04985 m/m)" in out


@pytest.mark.parametrize(("argv", "needle"), [
    (["--mode", "force", "--units", "mm"], "--units mm: not a unit of force control; allowed: V,"
                                           " N, kN"),
    (["--mode", "force", "--units", "kN", "--low", "1", "--high", "9"],
     "reaches the rig's force capacity P_s A = 7473 N"),
    (["--mode", "strain", "--units", "%", "--low", "-3", "--high", "3"],
     "outside the extensometer's range +-0.02 m/m"),
    (["--mode", "displacement", "--units", "kN"], "--units kN: not a unit of displacement"),
    (["--mode", "force", "--profile", "p.csv"], "and one force_<N|kN|V> column"),
])
def test_tune_mode_misuse_is_one_line(capsys, tmp_path, data, argv, needle):
    if "--profile" in argv:
        (tmp_path / "p.csv").write_text("time_s,displacement_mm\n0,1\n1,1.5\n")
        argv = [a if a != "p.csv" else str(tmp_path / "p.csv") for a in argv]
    code, _, err = run(capsys, "tune", "--specimen", str(data / "case1_volts.csv"), "-o",
                       str(tmp_path / "d.json"), *argv)
    assert_clean_error(code, err, needle)
    assert not (tmp_path / "d.json").exists()


def test_strain_mode_needs_the_rigs_extensometer(capsys, tmp_path, data):
    import tomli_w

    from backstep.rig import paper_rig

    d = paper_rig().to_dict()
    for k in ("extensometer_gauge_length_m", "extensometer_range_m_per_m",
              "strain_noise_m_per_m", "extensometer_adc_bits"):
        del d["sensors"][k]
    (tmp_path / "rig.toml").write_text(tomli_w.dumps(d))
    code, _, err = run(capsys, "law", "--mode", "strain", "--rig", str(tmp_path / "rig.toml"))
    assert_clean_error(code, err, "--mode strain: the rig 'paper' has no extensometer")
