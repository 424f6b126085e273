"""CSV dialects: the same numbers from every form a lab exports, and one clear error for each defect."""

from __future__ import annotations

import numpy as np
import pytest

from backstep.tables import ColumnSpec, read_table

SPECS = (ColumnSpec("displacement", {"m": 1.0, "mm": 1e-3}, volts_to_si=1e-3),
         ColumnSpec("force", {"N": 1.0, "kN": 1e3}))
X_M = [0.0015, 0.002, 0.0025]
F_N = [250.0, 500.0, 1250.0]

DIALECTS = {
    "plain": "displacement_mm,force_N\n1.5,250\n2,500\n2.5,1250\n",
    "crlf, reversed columns, extra column": "force_N,note,displacement_mm\r\n250,a,1.5\r\n500,b,2\r\n"
                                            "1250,c,2.5\r\n",
    "semicolon, decimal comma, brackets": "Displacement [mm];Force (kN)\n1,5;0,25\n2;0,5\n2,5;1,25\n",
    "tab, decimal comma, upper case": "DISPLACEMENT MM\tFORCE N\n1,5\t250\n2\t500\n2,5\t1250\n",
    "slash units, comments, blank lines": "# specimen 7\n# operator A\n\nDisplacement / mm,Force / N\n"
                                          "1.5,250\n\n# pause\n2,500\n,\n2.5,1250\n",
    "volts through the calibration": "displacement_V,force_kN\n1.5,0.25\n2.0,0.5\n2.5,1.25\n",
    "quoted decimal commas": 'displacement_mm,force_N\n"1,5","250"\n"2","500"\n"2,5","1250"\n',
    "Excel sep line": "sep=;\ndisplacement_mm;force_N\n1,5;250\n2;500\n2,5;1250\n",
    "unit case": "Displacement_MM,force_n\n1.5,250\n2,500\n2.5,1250\n",
}


@pytest.mark.parametrize("text", DIALECTS.values(), ids=DIALECTS.keys())
def test_every_dialect_gives_the_same_si_values(tmp_path, text):
    p = tmp_path / "d.csv"
    p.write_text(text)
    table = read_table(p, SPECS)
    np.testing.assert_allclose(table.data["displacement"], X_M, rtol=1e-12)
    np.testing.assert_allclose(table.data["force"], F_N, rtol=1e-12)
    assert table.rows == 3 and table.path == p
    assert all(v.dtype == np.float64 for v in table.data.values())


def test_encodings_are_detected_and_said(tmp_path):
    text = "Displacement (mm);Force (N);Température (°C)\n1,5;250;21\n2;500;21\n2,5;1250;22\n"
    cases = {"utf-8-sig": "UTF-8 with a byte-order mark", "utf-16": "UTF-16",
             "latin-1": "read as Latin-1", "utf-8": "encoding: UTF-8"}
    for codec, said in cases.items():
        p = tmp_path / f"{codec}.csv"
        p.write_bytes(text.encode(codec))
        table = read_table(p, SPECS)
        np.testing.assert_allclose(table.data["force"], F_N)
        assert said in table.assumptions[0], (codec, table.assumptions)
        assert any("ignored column(s): 'Température (°C)'" in a for a in table.assumptions)


def test_assumptions_name_delimiter_decimal_comma_skips_and_header(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("# rig 2\n\nDisplacement [mm];Force (kN);Cycle\n1,5;0,25;1\n2;0,5;1\n;;\n2,5;1,25;2\n")
    table = read_table(p, SPECS)
    text = "\n".join(table.assumptions)
    assert "delimiter: ';'" in text
    assert "decimal comma" in text and "'Force (kN)'" in text
    assert "1 comment line(s)" in text and "2 blank line(s)" in text
    assert "header on line 3: displacement from 'Displacement [mm]' in mm, force from 'Force (kN)' in kN" in text
    assert "ignored column(s): 'Cycle'" in text
    assert table.units == {"displacement": "mm", "force": "kN"}
    assert table.header == {"displacement": "Displacement [mm]", "force": "Force (kN)"}


def test_aliases_and_optional_columns(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("Position (mm),Time (ms)\n1,0\n2,10\n")
    specs = [ColumnSpec("displacement", {"m": 1.0, "mm": 1e-3}, aliases=("position",)),
             ColumnSpec("time", {"s": 1.0, "ms": 1e-3}),
             ColumnSpec("force", {"N": 1.0}, required=False)]
    table = read_table(p, specs)
    assert set(table.data) == {"displacement", "time"}
    np.testing.assert_allclose(table.data["time"], [0.0, 0.01])


def test_a_name_that_only_starts_like_a_quantity_is_another_column(tmp_path):
    p = tmp_path / "d.csv"
    p.write_text("Force sensor,displacement_mm,force_N\nok,1,2\nok,2,3\n")
    table = read_table(p, SPECS)
    assert table.header["force"] == "force_N"


ERRORS = [
    ("", "empty file, expected a header like 'displacement_m,force_N'"),
    ("# only a comment\n\n", "empty file"),
    ("displacement_mm,force_N\n", "header only, expected data rows below"),
    ("displacement_mm,force_N\n,\n", "header only"),
    ("position_mm,force_N\n1,2\n",
     "expected one displacement_<m|mm|V> and one force_<N|kN> column (e.g. 'displacement_m,force_N')"),
    ("displacement_mm,Displacement (V),force_N\n1,2,3\n", "'displacement_mm' and 'Displacement (V)' are all"),
    ("Displacement,force_N\n1,2\n", "column 'Displacement': no unit"),
    ("displacement_in,force_N\n1,2\n", "column 'displacement_in': unit must be m, mm or V"),
    ("displacement_mm,force_lbf\n1,2\n", "column 'force_lbf': unit must be N or kN"),
    ("displacement_mm,force_V\n1,2\n", "column 'force_V': unit V needs the rig's force calibration"),
    ("# c\ndisplacement_mm,force_N\n1,2\n\n2,abc\n", "line 5: column 'force_N': expected a number, got 'abc'"),
    ("displacement_mm,force_N\n1,2\n2,\n", "line 3: column 'force_N': expected a number, got ''"),
    ("displacement_mm,force_N\n1,2\n2,nan\n", "line 3: column 'force_N': expected a finite number, got 'nan'"),
    ("displacement_mm,force_N\n-inf,2\n", "line 2: column 'displacement_mm': expected a finite number"),
    ("displacement_mm,force_N\n1,1e400\n", "expected a finite number, got '1e400'"),
    ("displacement_mm,force_kN\n1,1e306\n", "line 2: column 'force_kN': 1e306 kN is beyond the range"),
    ("displacement_mm,force_N\n1,2\n3\n", "line 3: missing value in column 'force_N'"),
    ("displacement_mm;force_N\n1;2\n1.234,5;3\n", "line 3: column 'displacement_mm': expected a number, got '1.234.5'"),
    ('displacement_mm,force_N\n1,"2\n3"\n', "line 2: a quoted cell spans lines"),
]


@pytest.mark.parametrize(("text", "needle"), ERRORS)
def test_each_defect_is_one_error_naming_file_line_and_column(tmp_path, text, needle):
    p = tmp_path / "bad.csv"
    p.write_text(text)
    with pytest.raises(ValueError) as exc:
        read_table(p, SPECS)
    msg = str(exc.value)
    assert msg.startswith(f"{p}: ") and needle in msg and "\n" not in msg


def test_files_that_cannot_be_read(tmp_path):
    with pytest.raises(ValueError, match="missing.csv: file not found"):
        read_table(tmp_path / "missing.csv", SPECS)
    with pytest.raises(ValueError, match="is a folder"):
        read_table(tmp_path, SPECS)
    p = tmp_path / "big.csv"
    p.write_text("displacement_mm,force_N\n" + "1,2\n" * 11)
    with pytest.raises(ValueError, match="11 data rows, expected at most 10"):
        read_table(p, SPECS, max_rows=10)
    assert read_table(p, SPECS, max_rows=11).rows == 11


@pytest.mark.parametrize(("call", "error", "needle"), [
    (lambda p: read_table(p, [("displacement", {"m": 1.0})]), TypeError, "columns: expected"),
    (lambda p: read_table(p, SPECS[0]), TypeError, "columns: expected"),
    (lambda p: read_table(3, SPECS), TypeError, "path: expected a file name"),
    (lambda p: read_table(p, SPECS, max_rows=0), ValueError, "max_rows"),
    (lambda p: read_table(p, [SPECS[0], ColumnSpec("x", {"m": 1.0}, aliases=("displacement",))]),
     ValueError, "given for both displacement and x"),
    (lambda p: ColumnSpec("force", {}), TypeError, "ColumnSpec.units"),
    (lambda p: ColumnSpec("force", {"N": float("nan")}), ValueError, "ColumnSpec.units\\['N'\\]"),
    (lambda p: ColumnSpec("force", {"N": 1.0, "n": 2.0}), ValueError, "given twice"),
    (lambda p: ColumnSpec("force", {"V": 1.0}), ValueError, "volts_to_si"),
    (lambda p: ColumnSpec("force", {"N": 1.0}, volts_to_si=0.0), ValueError, "volts_to_si"),
    (lambda p: ColumnSpec("force", {"N": 1.0}, aliases="load"), TypeError, "aliases"),
    (lambda p: ColumnSpec("", {"N": 1.0}), TypeError, "ColumnSpec.name"),
])
def test_misuse_of_the_api(tmp_path, call, error, needle):
    p = tmp_path / "d.csv"
    p.write_text("displacement_mm,force_N\n1,2\n")
    with pytest.raises(error, match=needle):
        call(p)


def test_large_files_take_the_fast_path_and_agree_with_the_slow_one(tmp_path):
    rng = np.random.default_rng(0)
    x, f = rng.uniform(0, 3, 5000), rng.normal(0, 1e3, 5000)
    fast, slow = tmp_path / "fast.csv", tmp_path / "slow.csv"
    rows = [f"{a!r},{b!r}" for a, b in zip(x.tolist(), f.tolist(), strict=True)]
    fast.write_text("displacement_mm,force_N\n" + "\n".join(rows) + "\n")
    rows[7] += ",extra"  # ragged: every row split on its own
    slow.write_text("displacement_mm,force_N\n" + "\n".join(rows) + "\n")
    for p in (fast, slow):
        t = read_table(p, SPECS)
        np.testing.assert_array_equal(t.data["displacement"], x * 1e-3)
        np.testing.assert_array_equal(t.data["force"], f)


def test_workbooks_binary_data_and_utf16_without_a_bom(tmp_path):
    specs = (ColumnSpec("displacement", {"mm": 1e-3}), ColumnSpec("force", {"N": 1.0}))
    (tmp_path / "w.xlsx").write_bytes(b"PK\x03\x04" + bytes(range(256)))
    with pytest.raises(ValueError, match="w.xlsx: a ZIP archive .* not a CSV text file"):
        read_table(tmp_path / "w.xlsx", specs)
    (tmp_path / "b.csv").write_bytes(bytes(range(256)) * 4)
    with pytest.raises(ValueError, match="b.csv: binary data"):
        read_table(tmp_path / "b.csv", specs)
    text = "displacement_mm,force_N\n1,2\n2,3\n"
    for codec in ("utf-16-le", "utf-16-be"):
        (tmp_path / "u.csv").write_bytes(text.encode(codec))
        table = read_table(tmp_path / "u.csv", specs)
        assert table.data["force"].tolist() == [2.0, 3.0]
        assert f"{codec.upper()} without a byte-order mark" in table.assumptions[0]
    # Latin-1 text with a few accented letters is still text
    (tmp_path / "l.csv").write_bytes("# Prüfung für Gummi\n".encode("latin-1") + text.encode())
    assert read_table(tmp_path / "l.csv", specs).data["force"].tolist() == [2.0, 3.0]
