"""Every misuse of the command line, as a table: exit status, one stderr line naming file and
field, no traceback, no new file, and every file that was there before byte for byte unchanged.

Each case runs ``backstep.cli.main`` in a fresh folder holding only the files the case
creates. The guard cases of ``tune``, ``simulate`` and ``export-c`` need no valid design:
the guard refuses before anything is read.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from backstep.cli import main
from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.identification.report import rig_toml
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.specimen import paper_case

GOOD_CSV = "displacement_mm,force_N\n" + "".join(
    f"{x:.4f},{100 + 300 * x + 50 * x * x:.4f}\n" for x in np.linspace(0.8, 1.8, 21))
SPEC_JSON = ('{"schema": "backstep.specimen/1", "specimen": {"kind": "linear",'
             ' "coefficients_N": [10.0, 300000.0], "valid_range_m": [0.0008, 0.0018]}}')


RIG = paper_rig()
RIG_TOML = rig_toml(RIG)
DESIGN = Design(RIG, BacksteppingController(paper_case(1, RIG), PAPER_GAINS, PAPER_SCHEDULE),
                paper_reference(RIG), paper_initial_state(RIG)).to_dict()


def _design_json(**gains: float) -> str:
    d = json.loads(json.dumps(DESIGN))
    d["controller"]["gains"].update(gains)
    return json.dumps(d)


def _design_json_reference(**values: float) -> str:
    d = json.loads(json.dumps(DESIGN))
    d["reference"].update(values)
    return json.dumps(d)


def _design_json_with(section: str, value: object) -> str:
    d = json.loads(json.dumps(DESIGN))
    d[section] = value
    return json.dumps(d)


def _rig_line(key: str, value: str) -> str:
    """RIG_TOML with the line ``key = ...`` set to ``value``."""
    lines = [f"{key} = {value}" if ln.split(" = ")[0] == key else ln
             for ln in RIG_TOML.splitlines()]
    assert lines != RIG_TOML.splitlines(), key
    return "\n".join(lines) + "\n"


@dataclass(frozen=True)
class Case:
    """One misuse: the command line, the files made beforehand, what stderr must say."""

    name: str
    argv: tuple[str, ...]
    needles: tuple[str, ...]
    files: dict[str, str | bytes] = field(default_factory=dict)
    links: dict[str, str] = field(default_factory=dict)  # symlink -> target
    hard_links: dict[str, str] = field(default_factory=dict)
    status: int = 2
    absent: tuple[str, ...] = ()  # must not be in the line (a doubled prefix, Python's wording)


CASES = [
    # fit: the data file
    Case("fit missing file", ("fit", "nope.csv", "-o", "s.json"), ("nope.csv: file not found",)),
    Case("fit data is a folder", ("fit", "d", "-o", "s.json"), ("d: is a folder",), {"d/x": ""}),
    Case("fit empty file", ("fit", "d.csv", "-o", "s.json"), ("d.csv", "empty file"), {"d.csv": ""}),
    Case("fit header only", ("fit", "d.csv", "-o", "s.json"), ("d.csv", "header only"),
         {"d.csv": "displacement_mm,force_N\n"}),
    Case("fit unknown column", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "expected one displacement_<m|mm|V>"), {"d.csv": "position_mm,force_N\n1,2\n"}),
    Case("fit unit", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "column 'Force (lbf)'", "unit must be N, kN or V"),
         {"d.csv": "Displacement (mm);Force (lbf)\n1;2\n2;3\n"}),
    Case("fit no unit", ("fit", "d.csv", "-o", "s.json"), ("d.csv", "column 'Displacement': no unit"),
         {"d.csv": "Displacement,force_N\n1,2\n"}),
    Case("fit text cell", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "line 4", "column 'force_N'", "expected a number, got 'n/a'"),
         {"d.csv": "# rig 2\ndisplacement_mm,force_N\n1,2\n2,n/a\n"}),
    Case("fit NaN cell", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "line 3", "column 'force_N'", "expected a finite number, got 'NaN'"),
         {"d.csv": "displacement_mm,force_N\n1,2\n2,NaN\n"}),
    Case("fit short row", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "line 3: missing value in column 'force_N'"),
         {"d.csv": "displacement_mm,force_N\n1,2\n2\n"}),
    Case("fit beyond float", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "line 3", "column 'force_kN'", "beyond the range"),
         {"d.csv": "displacement_mm,force_kN\n1,2\n2,1e306\n"}),
    Case("fit wrong unit", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "column 'force_kN'", "wrong unit?"), {"d.csv": "displacement_mm,force_kN\n1,2\n2,3e9\n"}),
    Case("fit zero span", ("fit", "d.csv", "-o", "s.json"), ("d.csv", "zero displacement span"),
         {"d.csv": "displacement_mm,force_N\n1,2\n1,3\n"}),
    Case("fit sub-nanometre span", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "displacement span 2e-16 m", "at least 1e-09 m"),
         {"d.csv": "displacement_mm,force_N\n1,2\n1.0000000000002,3\n"}),
    Case("fit too few points", ("fit", "d.csv", "-o", "s.json"), ("d.csv", "needs at least 5"),
         {"d.csv": "displacement_mm,force_N\n1,2\n2,3\n3,5\n"}),
    # fit: options and outputs
    Case("fit degree", ("fit", "d.csv", "--degree", "40", "-o", "s.json"), ("--degree", "0..12"),
         {"d.csv": GOOD_CSV}),
    Case("fit segments", ("fit", "d.csv", "--segments", "0", "-o", "s.json"), ("--segments", "1..50"),
         {"d.csv": GOOD_CSV}),
    Case("fit output suffix", ("fit", "d.csv", "-o", "s.txt"), ("-o", ".json"), {"d.csv": GOOD_CSV}),
    Case("fit output folder missing", ("fit", "d.csv", "-o", "out/s.json"), ("-o", "does not exist"),
         {"d.csv": GOOD_CSV}),
    Case("fit output is a folder", ("fit", "d.csv", "-o", "s.json"), ("s.json", "is a directory"),
         {"d.csv": GOOD_CSV, "s.json/keep": "x"}),
    Case("fit over its input", ("fit", "data.json", "-o", "./data.json"),
         ("-o ./data.json: is the input DATA.csv (data.json)",), {"data.json": GOOD_CSV}),
    Case("fit over its input by a symlink", ("fit", "d.json", "-o", "link.json"),
         ("-o link.json: is the input DATA.csv",), {"d.json": GOOD_CSV}, links={"link.json": "d.json"}),
    Case("fit plot over the output", ("fit", "d.csv", "-o", "s.json", "--plot", "s.json"),
         ("--plot s.json: is also the output -o",), {"d.csv": GOOD_CSV}),
    Case("fit rig missing", ("fit", "d.csv", "--rig", "rig.toml", "-o", "s.json"),
         ("rig.toml: file not found",), {"d.csv": GOOD_CSV}),
    Case("fit rig not TOML", ("fit", "d.csv", "--rig", "rig.toml", "-o", "s.json"),
         ("rig.toml: not valid TOML",), {"d.csv": GOOD_CSV, "rig.toml": "[actuator\n"}),
    Case("fit over the rig", ("fit", "d.csv", "--rig", "r.json", "-o", "r.json"),
         ("-o r.json: is the input --rig (r.json)",), {"d.csv": GOOD_CSV, "r.json": "x"}),
    Case("fit usage", ("fit", "d.csv"), ("required: -o/--output",), {"d.csv": GOOD_CSV}),
    # example-data
    Case("example-data onto a file", ("example-data", "-o", "f"), ("-o f", "not a directory"),
         {"f": "mine"}),
    Case("example-data into a user's folder", ("example-data", "-o", "data"),
         ("-o data: holds files the toolkit did not write (notes.txt)", "--force"),
         {"data/notes.txt": "mine"}),
    # reproduce-paper
    Case("reproduce-paper short", ("reproduce-paper", "-o", "r", "--duration-s", "0.1"),
         ("--duration-s", "more than 0.2 s")),
    Case("reproduce-paper nan", ("reproduce-paper", "-o", "r", "--duration-s", "nan"), ("--duration-s",)),
    Case("reproduce-paper unbounded", ("reproduce-paper", "-o", "r", "--duration-s", "1e9"),
         ("--duration-s", "at most 60 s")),
    Case("reproduce-paper no seeds", ("reproduce-paper", "-o", "r", "--beyond-seeds", "0"),
         ("--beyond-seeds", "expected 1..20")),
    Case("reproduce-paper onto a file", ("reproduce-paper", "-o", "r"), ("not a directory",), {"r": "x"}),
    Case("reproduce-paper into a user's folder", ("reproduce-paper", "-o", "r"),
         ("-o r: holds files the toolkit did not write (a/b.png)",), {"r/a/b.png": b"\x89PNG"}),
    # law
    Case("law three gains", ("law", "--no-integral", "--gains", "1,2,3"),
         ("--gains", "4 positive numbers C1,C2,C3,C4")),
    Case("law four gains with integral", ("law", "--integral", "--gains", "1,2,3,4"),
         ("--gains", "5 positive numbers C0,C1,C2,C3,C4")),
    Case("law unknown design model", ("law", "--design-model", "orifice+magic"), ("--design-model",)),
    Case("law text gain", ("law", "--gains", "1,2,x,4"), ("--gains", "comma-separated numbers")),
    Case("law absurd gain", ("law", "--gains", "1e9,1,1,1,1"), ("--gains", "up to 1e+06 1/s")),
    Case("law unknown case", ("law", "--specimen", "case9"), ("--specimen", "case1, case2, case3")),
    Case("law specimen missing", ("law", "--specimen", "s.json"), ("s.json: file not found",)),
    Case("law specimen NaN", ("law", "--specimen", "s.json"),
         ("s.json: specimen.coefficients_N[1]: NaN is not a finite number",),
         {"s.json": SPEC_JSON.replace("300000.0", "NaN")}),
    Case("law specimen kind", ("law", "--specimen", "s.json"), ("s.json", "specimen.kind"),
         {"s.json": SPEC_JSON.replace('"linear"', '"cubic"')}),
    Case("law rig", ("law", "--rig", "r.toml"), ("r.toml", "missing section 'actuator'"),
         {"r.toml": "name = 'x'\n"}),
    # tune, simulate, export-c: the guard refuses before any work
    Case("tune over its specimen", ("tune", "--specimen", "s.json", "-o", "s.json"),
         ("-o s.json: is the input --specimen (s.json)",), {"s.json": SPEC_JSON}),
    Case("tune over its specimen by ./", ("tune", "--specimen", "s.json", "-o", "./s.json"),
         ("-o ./s.json: is the input --specimen",), {"s.json": SPEC_JSON}),
    Case("tune over its specimen by a hard link", ("tune", "--specimen", "s.json", "-o", "h.json"),
         ("-o h.json: is the input --specimen",), {"s.json": SPEC_JSON}, hard_links={"h.json": "s.json"}),
    Case("tune over its profile", ("tune", "--specimen", "s.json", "--profile", "p.json", "-o", "p.json"),
         ("-o p.json: is the input --profile",), {"s.json": SPEC_JSON, "p.json": "time_s,x\n"}),
    Case("tune plot over its rig", ("tune", "--specimen", "s.json", "--rig", "r.png", "-o", "d.json",
                                    "--plot", "r.png"),
         ("--plot r.png: is the input --rig",), {"s.json": SPEC_JSON, "r.png": "x"}),
    Case("simulate over its design", ("simulate", "d.json", "--metrics-json", "d.json"),
         ("--metrics-json d.json: is the input DESIGN.json (d.json)",), {"d.json": "{}"}),
    Case("simulate over its design by a symlink", ("simulate", "d.json", "--metrics-json", "m.json"),
         ("--metrics-json m.json: is the input DESIGN.json",), {"d.json": "{}"}, links={"m.json": "d.json"}),
    Case("simulate plot over its design", ("simulate", "d.png", "--plot", "d.png"),
         ("--plot d.png: is the input DESIGN.json",), {"d.png": "{}"}),
    Case("simulate design with NaN", ("simulate", "d.json"), ("d.json: gains.C2: NaN is not a finite",),
         {"d.json": '{"schema": "backstep.design/1", "gains": {"C1": 1, "C2": NaN}}'}),
    Case("export-c over its design", ("export-c", "d.json", "-o", "d.json"),
         ("-o d.json: is the input DESIGN.json",), {"d.json": "{}"}),
    Case("export-c into a folder with a user's Makefile", ("export-c", "d.json", "-o", "dsp"),
         ("-o dsp: holds files the toolkit did not write (Makefile)", "--force"),
         {"d.json": "{}", "dsp/Makefile": "all:\n\techo mine\n"}),
    # found by an adversarial pass (2026-12-13)
    Case("fit output is a symlink loop", ("fit", "d.csv", "-o", "loop.json"),
         ("loop.json", "symbolic link loop"), {"d.csv": GOOD_CSV}, links={"loop.json": "loop.json"}),
    Case("fit data is a device", ("fit", "/dev/zero", "-o", "s.json"),
         ("/dev/zero: not a regular file",)),
    Case("fit underscore number", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "line 3", "expected a number, got '3_40'"),
         {"d.csv": "displacement_mm,force_N\n1,2\n2,3_40\n"}),
    Case("fit huge cell shortened", ("fit", "d.csv", "-o", "s.json"),
         ("d.csv", "line 3", "(100,000 characters)"),
         {"d.csv": "displacement_mm,force_N\n1,2\n2," + "7" * 99_999 + "x\n"}),
    Case("law rig boolean", ("law", "--rig", "r.toml"),
         ("r.toml", "actuator.mass_kg must be a positive finite number, got True"),
         {"r.toml": _rig_line("mass_kg", "true")}),
    Case("law rig implausible", ("law", "--rig", "r.toml"),
         ("r.toml", "rig.actuator.area_m2 = 1e-300", "plausible range"),
         {"r.toml": _rig_line("area_m2", "1e-300")}),
    Case("law rig unknown section", ("law", "--rig", "r.toml"),
         ("r.toml", "pump: unknown section"), {"r.toml": RIG_TOML + "[pump]\nflow = 1\n"}),
    Case("simulate design gain beyond", ("simulate", "d.json"),
         ("d.json", "controller.gains.C3", "up to 1e+06 1/s"), {"d.json": _design_json(C3=1e300)}),
    Case("tune frequency beyond the sampling", ("tune", "--specimen", "s.json", "--freq-hz", "1e6",
                                                "-o", "t.json"),
         ("--freq-hz", "at most 250 Hz"), {"s.json": SPEC_JSON}),
    Case("simulate design reference the model cannot follow", ("simulate", "d.json"),
         ("d.json: reference (with the file's rig and controller)",),
         {"d.json": _design_json_reference(low_m=0.04, high_m=0.045)}),
    Case("export-c into the folder of its design", ("export-c", "dsp/d.json", "-o", "dsp", "--force"),
         ("-o dsp: holds the input DESIGN.json (dsp/d.json)",), {"dsp/d.json": "{}"}),
]


BIG = "9" * 5000
#: A rig sampling at 1 kHz: its longest accepted profile is 60,000 points.
SLOW_RIG = _rig_line("sample_rate_Hz", "1000.0")
LONG_PROFILE = "time_s,displacement_mm\n" + "".join(
    f"{k / 1000:.3f},{1.3 + 0.5 * np.sin(k / 50):.4f}\n" for k in range(60_001))

CASES += [
    # issue 21: tracebacks, Python's own wording, cut names, doubled prefixes
    Case("export-c empty output", ("export-c", "d.json", "-o", ""),
         ("-o: expected a file or folder name, got an empty one",), {"d.json": "{}"}),
    Case("fit empty output", ("fit", "d.csv", "-o", ""), ("-o: expected a file or folder name",),
         {"d.csv": GOOD_CSV}),
    Case("simulate empty design name", ("simulate", ""), ("DESIGN.json: expected a file",)),
    Case("identify binary log", ("identify", "log.csv", "-o", "r.toml"),
         ("log.csv: binary data", "not a CSV text file"),
         {"log.csv": bytes(range(256)) * 8}),
    Case("fit xlsx", ("fit", "d.xlsx", "-o", "s.json"),
         ("d.xlsx: a ZIP archive (an .xlsx or .ods workbook?)", "export the sheet as CSV"),
         {"d.xlsx": b"PK\x03\x04\x14\x00\x06\x00" + bytes(range(256)) * 4}),
    Case("fit file name with a newline", ("fit", "a\nb.csv", "-o", "s.json"),
         ("a\\nb.csv: file not found",)),
    Case("law specimen duplicate key", ("law", "--specimen", "s.json"),
         ("s.json: the key 'kind' appears twice",),
         {"s.json": SPEC_JSON.replace('"kind": "linear",', '"kind": "linear", "kind": "poly",')}),
    Case("law specimen 5000 digits", ("law", "--specimen", "s.json"),
         ("s.json: specimen.coefficients_N[1]", "is not a finite number"),
         {"s.json": SPEC_JSON.replace("300000.0", BIG)}, absent=("sys.set_int_max_str_digits",)),
    Case("law rig 5000 digits", ("law", "--rig", "r.toml"),
         ("r.toml: a number with thousands of digits",), {"r.toml": _rig_line("mass_kg", BIG)},
         absent=("sys.set_int_max_str_digits",)),
    Case("law rig date", ("law", "--rig", "r.toml"),
         ("r.toml: actuator.mass_kg: a date or time (1979-05-27T07:32:00+00:00), expected a number",),
         {"r.toml": _rig_line("mass_kg", "1979-05-27T07:32:00Z")}, absent=("datetime.",)),
    Case("simulate design nested too deeply", ("simulate", "d.json"),
         ("d.json: nested too deeply",), {"d.json": "[" * 100_000 + "]" * 100_000}),
    Case("simulate design profile reference", ("simulate", "d.json"),
         ("d.json: reference: profile times must start at 0 and increase strictly",),
         {"d.json": _design_json_with("reference", {
             "kind": "profile", "times_s": [0.0, 0.2, 0.1], "values_m": [1e-3, 1.2e-3, 1.1e-3]})},
         absent=("reference: reference:",)),
    # issue 21: bounded work, refused before it starts
    Case("simulate run beyond the sample bound", ("simulate", "d.json", "--duration-s", "1e4"),
         ("--duration-s: 10000 s at the rig's 5000 Hz is 5e+07 samples", "at most 1,000,000"),
         {"d.json": json.dumps(DESIGN)}),
    Case("excite at an absurd sample rate", ("excite", "--rig", "r.toml", "-o", "e.json"),
         ("r.toml: rig: limits.sample_rate_Hz = 1e+09 Hz", "plausible range 100..100000 Hz"),
         {"r.toml": _rig_line("sample_rate_Hz", "1e9")}),
    Case("excite beyond the sample bound", ("excite", "--rig", "r.toml", "-o", "e.json",
                                            "--duration-s", "20"),
         ("--duration-s: 20 s at the rig's 100000 Hz", "at most 1,000,000"),
         {"r.toml": _rig_line("sample_rate_Hz", "1e5")}),
    Case("tune profile beyond any run", ("tune", "--specimen", "s.json", "--rig", "r.toml",
                                         "--profile", "p.csv", "-o", "t.json"),
         ("--profile p.csv: 60,001 points, expected at most 60,000", "1000 Hz"),
         {"s.json": SPEC_JSON, "r.toml": SLOW_RIG, "p.csv": LONG_PROFILE}),
    Case("tune max-time zero", ("tune", "--specimen", "s.json", "--max-time", "0", "-o", "t.json"),
         ("--max-time: expected 1 .. 86400 s",), {"s.json": SPEC_JSON}),
    Case("tune max-time nan", ("tune", "--specimen", "s.json", "--max-time", "nan", "-o", "t.json"),
         ("--max-time",), {"s.json": SPEC_JSON}),
]


def snapshot(root: Path) -> dict[str, str]:
    """Every file and folder under ``root`` (hidden ones too) with its SHA-256."""
    out = {}
    for dirpath, dirs, files in os.walk(root):
        for name in dirs:
            out[os.path.relpath(os.path.join(dirpath, name), root) + "/"] = "dir"
        for name in files:
            p = Path(dirpath) / name
            out[str(p.relative_to(root))] = (f"link->{os.readlink(p)}" if p.is_symlink()
                                             else hashlib.sha256(p.read_bytes()).hexdigest())
    return out


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_misuse_is_one_clean_line_and_touches_nothing(case, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    for name, content in case.files.items():
        Path(name).parent.mkdir(parents=True, exist_ok=True)
        if isinstance(content, bytes):
            Path(name).write_bytes(content)
        else:
            Path(name).write_text(content)
    for link, target in case.links.items():
        os.symlink(target, link)
    for link, target in case.hard_links.items():
        os.link(target, link)
    before = snapshot(tmp_path)
    try:
        status = main(list(case.argv))
    except SystemExit as exc:  # usage errors leave through argparse
        status = exc.code  # type: ignore[assignment]
    captured = capsys.readouterr()
    lines = [ln for ln in captured.err.splitlines() if ln.strip()]
    assert status == case.status, captured.err
    assert len(lines) == 1, captured.err
    assert "Traceback" not in captured.err and "Warning" not in captured.err
    for needle in case.needles:
        assert needle in lines[0], lines[0]
    for needle in case.absent:
        assert needle not in lines[0], lines[0]
    assert snapshot(tmp_path) == before  # no new file, no file changed
