"""Test programs: segments and their counts, PROGRAM.toml validation (units in field names,
one-line errors naming file and field), ``backstep program`` and ``simulate --program``."""

from __future__ import annotations

import json
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest

from backstep.cli import main as cli_main
from backstep.controller import BacksteppingController
from backstep.design import Design, save_design
from backstep.models import DesignModel
from backstep.paper import paper_initial_state, paper_reference
from backstep.program import (
    MAX_PHASE_MODULUS,
    Program,
    Segment,
    load_program_file,
    phase_fraction,
)
from backstep.rig import paper_rig
from backstep.specimen import paper_case

PROGRAM = """\
[station]
modes = [{name = "disp", design = "disp.json", safe_level_m = 1.0e-3},
         {name = "soft", design = "soft.json"}]
hold_mode = "disp"
blend_time_s = 0.01
ramp_time_s = 0.2

[[limit]]
signal = "position"
lower_m = -0.02
upper_m = 0.02
action = "fault"

[[limit]]
kind = "stuck"
time_s = 0.01
action = "displacement-hold"

[[limit]]
kind = "drop"
signal = "force"
fraction = 0.5
window_s = 0.002
min_peak_N = 300
action = "displacement-hold"

[[segment]]
kind = "ramp"
mode = "disp"
level_m = 1.4e-3
time_s = 0.05

[[segment]]
kind = "cyclic"
mean_m = 1.4e-3
amplitude_m = 0.4e-3
frequency_Hz = 10
cycles = 2

[[segment]]
kind = "cyclic"
mode = "soft"
mean_m = 1.4e-3
amplitude_m = 0.4e-3
frequency_Hz = 10
cycles = 2

[[segment]]
kind = "hold"
mode = "disp"
time_s = 0.02

[[segment]]
kind = "end"
"""


@pytest.fixture(scope="module")
def folder(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("program")
    rig = paper_rig()
    spec = paper_case(1, rig)
    model = DesignModel.parse("orifice")
    a = BacksteppingController(spec, gains=(900.0,) * 5, integral=True, estimator="spool",
                               model=model)
    b = BacksteppingController(spec, gains=(600.0, 700.0, 700.0, 700.0, 700.0), integral=True,
                               estimator="observer", model=model)
    save_design(Design(rig, a, paper_reference(rig), paper_initial_state(rig)), out / "disp.json")
    save_design(Design(rig, b, paper_reference(rig), paper_initial_state(rig)), out / "soft.json")
    (out / "prog.toml").write_text(PROGRAM)
    return out


def test_phase_fraction_is_exact_for_rational_rates() -> None:
    assert phase_fraction(30.0, 5000.0) == (3, 500)
    assert phase_fraction(0.1, 5000.0) == (1, 50000)
    step, mod = phase_fraction(2**0.5 * 10, 5000.0)  # irrational: the closest bounded one
    assert mod <= MAX_PHASE_MODULUS
    # Off by < 1e-12 Hz: over 10^8 cycles (7e6 s at 14 Hz) less than 1e-5 of a cycle.
    assert abs(Fraction(step, mod) * 5000 - Fraction(2**0.5 * 10)) < Fraction(1, 10**12)


def test_segments_and_program_are_validated() -> None:
    with pytest.raises(ValueError, match="waveform: expected one of sine, triangle, trapezoid"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=1,
                waveform="square")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="corner_fraction: expected a positive fraction"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=1, waveform="triangle")
    with pytest.raises(ValueError, match="hold_fraction: a triangle does not hold"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=1, waveform="triangle",
                corner_fraction=0.05, hold_fraction=0.1)
    with pytest.raises(ValueError, match="hold_fraction: expected a positive fraction"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=1, waveform="trapezoid",
                corner_fraction=0.05)
    with pytest.raises(ValueError, match="must leave room for the ramps"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=1, waveform="trapezoid",
                corner_fraction=0.2, hold_fraction=0.1)
    with pytest.raises(ValueError, match="a sine has no corners"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=1, corner_fraction=0.1)
    with pytest.raises(ValueError, match="cycles: expected an integer"):
        Segment("cyclic", "m", amplitude=1.0, frequency_Hz=1.0, cycles=0)
    with pytest.raises(ValueError, match="time_s: expected a positive duration"):
        Segment("hold", "m")
    with pytest.raises(ValueError, match="the last segment must be 'end'"):
        Program((Segment("hold", "m", duration_s=1.0),))
    with pytest.raises(ValueError, match="'end' only as the last"):
        Program((Segment("end", "m"), Segment("end", "m")))


def test_program_duration_counts_samples_and_cycles() -> None:
    prog = Program((Segment("ramp", "m", level=1.0, duration_s=0.05),
                    Segment("cyclic", "m", amplitude=1.0, frequency_Hz=30.0, cycles=3),
                    Segment("end", "m")))
    # 250 samples, then 3 cycles of 500/3 samples: the last closes at sample 500.
    assert prog.duration_s(5000.0) == (250 + 500) / 5000.0


def test_program_file_loads(folder: Path) -> None:
    pf = load_program_file(folder / "prog.toml")
    assert [m.name for m in pf.station.modes] == ["disp", "soft"]
    assert pf.station.modes[0].safe_level == 1.0e-3
    assert pf.station.modes[1].safe_level == paper_initial_state(paper_rig())[0]
    assert [d.kind for d in pf.station.detectors] == ["range", "stuck", "drop"]
    assert [s.kind for s in pf.program.segments] == ["ramp", "cyclic", "cyclic", "hold", "end"]
    assert [s.mode for s in pf.program.segments] == ["disp", "disp", "soft", "disp", "disp"]


@pytest.mark.parametrize("edit, message", [
    (("level_m = 1.4e-3", "level_N = 1.4e-3"), "segment[0].level_N: expected level_m"),
    (("cycles = 2\n\n[[segment]]\nkind = \"cyclic\"", "cycles = 0\n\n[[segment]]\nkind = \"cyclic\""),
     "segment[1]: cycles: expected an integer"),
    (("mode = \"soft\"", "mode = \"force\""), "segment[2].mode: expected one of"),
    (("[[segment]]\nkind = \"end\"\n", ""), "the last segment must be 'end'"),
    (("action = \"fault\"", "action = \"explode\""), "limit[0].action: expected one of"),
    (("min_peak_N = 300", "min_peak_m = 300"), "limit[2].min_peak_m: expected min_peak_N"),
    (("window_s = 0.002", "window_s = 0.02"), "a drop window of at most 32 samples"),
    (("design = \"soft.json\"", "design = \"missing.json\""),
     "station.modes[1].design: "),
    (("hold_mode = \"disp\"", "hold_mode = \"nope\""), "station.hold_mode: expected one of"),
    (("blend_time_s = 0.01", "blend_time_s = 0.01\ncolour = 1"),
     "station.colour: unknown field"),
    (("frequency_Hz = 10\ncycles = 2\n\n[[segment]]\nkind = \"cyclic\"\nmode",
      "frequency_Hz = 400\ncycles = 2\n\n[[segment]]\nkind = \"cyclic\"\nmode"),
     "segment[1].frequency_Hz: expected below fs/20"),
])
def test_program_file_errors_name_the_file_and_field(folder: Path, tmp_path: Path,
                                                     edit: tuple[str, str], message: str) -> None:
    for name in ("disp.json", "soft.json"):
        (tmp_path / name).write_text((folder / name).read_text())
    assert edit[0] in PROGRAM
    bad = tmp_path / "bad.toml"
    bad.write_text(PROGRAM.replace(edit[0], edit[1], 1))
    with pytest.raises(ValueError) as info:
        load_program_file(bad)
    text = str(info.value)
    assert text.startswith(f"{bad}: ") and message in text, text


def test_not_toml_is_one_line(tmp_path: Path) -> None:
    bad = tmp_path / "x.toml"
    bad.write_text("[station\n")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_program_file(bad)


def test_cli_program_validates(folder: Path, capsys: pytest.CaptureFixture[str],
                               tmp_path: Path) -> None:
    assert cli_main(["program", str(folder / "prog.toml")]) == 0
    out = capsys.readouterr().out
    assert "2 mode(s), 3 limit(s), 5 segment(s)" in out and out.rstrip().endswith("valid")
    assert "f/fs = 1/500 exactly" in out
    bad = tmp_path / "bad.toml"
    bad.write_text(PROGRAM.replace("disp.json", str(folder / "disp.json"))
                   .replace("soft.json", str(folder / "soft.json")).replace("cycles = 2",
                                                                            "cycles = -1", 1))
    assert cli_main(["program", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "segment[1]: cycles" in err[0] and "Traceback" not in err[0]


@pytest.mark.codegen
def test_cli_program_exports_the_station(folder: Path, tmp_path: Path,
                                         capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "c"
    assert cli_main(["program", str(folder / "prog.toml"), "--export-c", str(out),
                     "--precision", "float32"]) == 0
    names = {p.name for p in out.iterdir()}
    assert {"bs_station.c", "bs_station.h", "bs_station_casadi.c", "bs_program.c",
            "station_manifest.json"} <= names
    manifest = json.loads((out / "station_manifest.json").read_text())
    assert [m["name"] for m in manifest["modes"]] == ["disp", "soft"]
    assert "const int bs_station_n_segments = 5;" in (out / "bs_program.c").read_text()


@pytest.mark.codegen
def test_cli_simulate_program_prints_events(folder: Path, tmp_path: Path,
                                            capsys: pytest.CaptureFixture[str]) -> None:
    events = tmp_path / "events.json"
    plot = tmp_path / "program.png"
    assert cli_main(["simulate", "--program", str(folder / "prog.toml"), "--plant",
                     "validation", "--events-json", str(events), "--plot", str(plot)]) == 0
    out = capsys.readouterr().out
    assert "switch   mode disp -> soft" in out and "program done: 4 cycle(s) counted" in out
    doc = json.loads(events.read_text())
    kinds = [e["kind"] for e in doc["events"]]
    assert kinds.count("switch") == 2 and kinds.count("count") == 2 and "end" in kinds
    assert len(doc["peak_valley"]) == 4 and plot.stat().st_size > 10_000
    # A design file and a program together: one-line error, exit 2, nothing written.
    again = tmp_path / "again.json"
    assert cli_main(["simulate", str(folder / "disp.json"), "--program",
                     str(folder / "prog.toml"), "--events-json", str(again)]) == 2
    assert "with --program the designs come from" in capsys.readouterr().err
    assert not again.exists()
    # Never over an input: the modes' design files are inputs too.
    before = (folder / "soft.json").read_text()
    assert cli_main(["simulate", "--program", str(folder / "prog.toml"), "--events-json",
                     str(folder / "soft.json")]) == 2
    assert "refusing to write over an input" in capsys.readouterr().err
    assert (folder / "soft.json").read_text() == before


@pytest.mark.codegen
def test_cli_simulate_program_with_a_breaking_specimen(folder: Path,
                                                       capsys: pytest.CaptureFixture[str]
                                                       ) -> None:
    prog = folder / "high.toml"
    prog.write_text(PROGRAM.replace("amplitude_m = 0.4e-3", "amplitude_m = 0.45e-3")
                    .replace("mean_m = 1.4e-3", "mean_m = 1.45e-3"))
    assert cli_main(["simulate", "--program", str(prog), "--plant", "validation",
                     "--break-force-N", "800"]) == 0
    out = capsys.readouterr().out
    assert "detector 2 (drop force) tripped; action displacement-hold" in out
    assert "program done" not in out


def test_stiffness_limit_parses(folder: Path, tmp_path: Path) -> None:
    for name in ("disp.json", "soft.json"):
        (tmp_path / name).write_text((folder / name).read_text())
    extra = ('[[limit]]\nkind = "stiffness"\nwindow_s = 0.002\nmin_stiffness_N_per_m = 5.0e4\n'
             'min_motion_m = 2.0e-5\naction = "displacement-hold"\n\n')
    good = tmp_path / "stiff.toml"
    good.write_text(PROGRAM.replace("[[segment]]", extra + "[[segment]]", 1))
    d = load_program_file(good).station.detectors[-1]
    assert (d.kind, d.signal, d.min_stiffness_N_per_m, d.min_motion_m) == (
        "stiffness", "force", 5.0e4, 2.0e-5)
    bad = tmp_path / "bad.toml"
    bad.write_text(good.read_text().replace("window_s = 0.002\nmin_stiffness",
                                            "window_s = 0.004\nmin_stiffness"))
    with pytest.raises(ValueError, match="a stiffness window of at most 16 samples"):
        load_program_file(bad)
    bad.write_text(good.read_text().replace("min_motion_m = 2.0e-5\n", ""))
    with pytest.raises(ValueError, match=r"limit\[3\].min_motion_m: expected a finite number"):
        load_program_file(bad)


def _with_limits(folder: Path, tmp_path: Path, limits: list[dict]) -> Path:  # type: ignore[type-arg]
    """The example program beside a copy of its designs, disp.json carrying ``limits``."""
    data = json.loads((folder / "disp.json").read_text())
    data["limits"] = limits
    (tmp_path / "disp.json").write_text(json.dumps(data))
    (tmp_path / "soft.json").write_text((folder / "soft.json").read_text())
    (tmp_path / "prog.toml").write_text(PROGRAM)
    return tmp_path / "prog.toml"


RIG_LIMITS = [{"signal": "position", "lower_m": -0.04, "upper_m": 0.04, "action": "fault"},
              {"signal": "pressure", "upper_Pa": 2.0e7, "action": "ramp"},
              {"kind": "constant", "signal": "force", "time_s": 0.05, "action": "hold"}]


def test_design_file_limits_join_the_station(folder: Path, tmp_path: Path,
                                             capsys: pytest.CaptureFixture[str]) -> None:
    from backstep.design import design_hash, load_design

    prog = _with_limits(folder, tmp_path, RIG_LIMITS)
    d = load_design(tmp_path / "disp.json")
    assert d.limits == tuple(RIG_LIMITS)
    # The interlocks are no part of the controller: the hash stays; saved, they stay.
    assert design_hash(d) == design_hash(load_design(folder / "disp.json"))
    save_design(d, tmp_path / "again.json")
    assert load_design(tmp_path / "again.json").limits == tuple(RIG_LIMITS)
    pf = load_program_file(prog)
    dets = pf.station.detectors
    assert [(x.kind, x.signal, x.action) for x in dets[:3]] == [
        ("range", "position", "fault"), ("range", "pressure", "ramp"),
        ("constant", "force", "hold")]
    assert dets[1].upper == 2.0e7 and dets[1].lower is None and dets[2].time_s == 0.05
    assert [x.kind for x in dets[3:]] == ["range", "stuck", "drop"]  # then the program's
    assert pf.limit_sources[0] == f"{tmp_path / 'disp.json'} limits[0]"
    assert pf.limit_sources[3] == f"{prog} limit[0]"
    assert cli_main(["program", str(prog)]) == 0
    out = capsys.readouterr().out
    assert "6 limit(s)" in out and f"-> ramp ({tmp_path / 'disp.json'} limits[1])" in out


@pytest.mark.parametrize("limit, message", [
    ({"signal": "position", "upper_N": 1.0, "action": "fault"},
     "limits[0].upper_N: expected upper_m (this output is in m)"),
    ({"signal": "position", "upper_m": 1.0, "action": "explode"},
     "limits[0].action: expected one of indicate, hold, ramp"),
    ({"signal": "error", "upper_m": 1e-3, "action": "hold"},
     "limits[0].signal: 'error' is the active mode's tracking error"),
    ({"kind": "drop", "signal": "force", "fraction": 0.5, "window_s": 1e-3, "action": "hold"},
     "limits[0].min_peak_N: missing"),
    ({"signal": "strain", "upper_m_per_m": 0.01, "action": "fault"},
     "limits[0].signal: 'strain' reads the extensometer"),
])
def test_design_file_limit_errors_are_one_line(folder: Path, tmp_path: Path,
                                               capsys: pytest.CaptureFixture[str],
                                               limit: dict, message: str) -> None:  # type: ignore[type-arg]
    prog = _with_limits(folder, tmp_path, [limit])
    assert cli_main(["program", str(prog)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip().splitlines()
    assert captured.out == ""
    assert len(err) == 1 and str(tmp_path / "disp.json") in err[0] and message in err[0], err


@pytest.mark.codegen
def test_design_file_limit_trips_in_closed_loop(folder: Path, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    """A position limit in disp.json below the cycles' peak (1.8 mm): the station runs it
    as detector 0 and its hold action pauses the program at the crossing."""
    prog = _with_limits(folder, tmp_path, [{"signal": "position", "upper_m": 1.7e-3,
                                            "action": "hold"}])
    events = tmp_path / "events.json"
    assert cli_main(["simulate", "--program", str(prog), "--plant", "validation",
                     "--events-json", str(events)]) == 0
    out = capsys.readouterr().out
    assert "detector 0 (range position) tripped; action hold" in out
    assert "program done" not in out
    doc = json.loads(events.read_text())
    trip = [e for e in doc["events"] if e["kind"] == "trip"]
    assert len(trip) == 1 and trip[0]["sample"] > 250  # in the first cyclic segment


@pytest.mark.parametrize("kind, corner, hold", [("triangle", 0.05, 0.0),
                                                ("trapezoid", 0.04, 0.1)])
def test_smoothed_waveforms_have_continuous_derivatives(kind: str, corner: float,
                                                        hold: float) -> None:
    """w in [-1, 1], w(0) = 0 rising, each derivative the finite difference of the one
    before (so none jumps: the corners are smoothed), the second half the first negated."""
    from backstep.program import waveform

    th = np.linspace(0.0, 1.0, 40001)[:-1]
    w = np.array([waveform(kind, t, corner, hold) for t in th])
    assert w[0, 0] == 0.0 and w[0, 1] > 0
    assert np.max(w[:, 0]) == pytest.approx(1.0, abs=1e-12)
    assert np.min(w[:, 0]) == pytest.approx(-1.0, abs=1e-12)
    d = th[1] - th[0]
    for k in range(4):
        fd = np.diff(w[:, k]) / d
        mid = 0.5 * (w[1:, k + 1] + w[:-1, k + 1])
        assert np.max(np.abs(fd - mid)) < 1e-4 * np.max(np.abs(w[:, k + 1]))
    scale = np.max(np.abs(w), axis=0)
    assert np.max(np.abs(w[20000:] + w[:20000]) / scale) < 1e-9


def test_program_file_reads_smoothed_waveforms(folder: Path, tmp_path: Path) -> None:
    for name in ("disp.json", "soft.json"):
        (tmp_path / name).write_text((folder / name).read_text())
    text = PROGRAM.replace('mode = "soft"\n', 'mode = "soft"\nwaveform = "trapezoid"\n'
                           'corner_fraction = 0.04\nhold_fraction = 0.1\n', 1)
    (tmp_path / "p.toml").write_text(text)
    seg = load_program_file(tmp_path / "p.toml").program.segments[2]
    assert (seg.waveform, seg.corner_fraction, seg.hold_fraction) == ("trapezoid", 0.04, 0.1)
    (tmp_path / "p.toml").write_text(text.replace("hold_fraction = 0.1", "hold_fraction = 0.45"))
    with pytest.raises(ValueError, match=r"segment\[2\]: corner_fraction: 4 corners and 2 holds"):
        load_program_file(tmp_path / "p.toml")


@pytest.mark.codegen
def test_cli_runs_a_strain_program(folder: Path, tmp_path: Path,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    """A station with a strain mode from its design file: `backstep program` reads its levels
    in m/m (`_m_per_m`) and a strain limit; `simulate --program` runs it on the two-chamber
    plant with the frame's compliance and the extensometer, the limit tripping there."""
    from backstep.modes import ControlMode
    from backstep.reference import SineReference

    rig = paper_rig()
    lg = rig.value("extensometer_gauge_length_m")
    mode = ControlMode.parse("strain")
    ctrl = BacksteppingController(paper_case(1, rig), integral=True, estimator="spool",
                                  model=DesignModel.richest(rig, mode), mode=mode)
    save_design(Design(rig, ctrl, SineReference(10.0, 1.0e-3 / lg, 1.8e-3 / lg),
                       paper_initial_state(rig)), tmp_path / "strain.json")
    (tmp_path / "disp.json").write_text((folder / "disp.json").read_text())
    (tmp_path / "s.toml").write_text(f"""\
[station]
modes = [{{name = "disp", design = "disp.json"}},
         {{name = "strain", design = "strain.json", safe_level_m_per_m = {1.0e-3 / lg}}}]

[[limit]]
signal = "strain"
upper_m_per_m = {1.7e-3 / lg}
action = "indicate"

[[segment]]
kind = "ramp"
mode = "disp"
level_m = 1.4e-3
time_s = 0.05

[[segment]]
kind = "cyclic"
mode = "strain"
mean_m_per_m = {1.4e-3 / lg}
amplitude_m_per_m = {0.4e-3 / lg}
frequency_Hz = 10
cycles = 2

[[segment]]
kind = "end"
""")
    assert cli_main(["program", str(tmp_path / "s.toml")]) == 0
    out = capsys.readouterr().out
    assert "mode 1 strain: y[4] strain in m_per_m" in out and out.rstrip().endswith("valid")
    assert cli_main(["simulate", "--program", str(tmp_path / "s.toml"), "--plant",
                     "validation"]) == 0
    out = capsys.readouterr().out
    assert "switch   mode disp -> strain" in out
    assert "detector 0 (range strain) tripped; action indicate" in out
    assert "program done: 2 cycle(s) counted" in out  # indicate: the program goes on
    assert cli_main(["simulate", "--program", str(tmp_path / "s.toml"), "--plant",
                     "load-pressure"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--plant load-pressure: a station with a strain mode" in err[0]
