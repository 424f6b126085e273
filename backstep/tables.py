"""Numeric CSV tables as labs export them, read into SI with every assumption stated.

One reader for every table the toolkit takes (specimen force-displacement data,
reference profiles, identification logs). It accepts:

* UTF-8 with or without a byte-order mark, UTF-16 with a BOM (spreadsheet "Unicode
  text"), and falls back to Latin-1 when the bytes are not UTF-8 (said so);
* ``,``, ``;`` or tab between cells, decided by the header line (it holds names, not
  numbers, so a decimal comma cannot be mistaken for the delimiter, which is what
  :class:`csv.Sniffer` does with ``1,5;2,5`` rows), or by Excel's ``sep=;`` first line;
* decimal commas (``1,25``) in ``;``- or tab-separated files (and in quoted cells);
* ``#`` comment lines and blank lines anywhere, and rows whose cells are all empty;
* headers ``displacement_mm``, ``Displacement (mm)``, ``Displacement [mm]``,
  ``Displacement / mm`` and ``DISPLACEMENT MM`` (name and unit in any case; the last
  form only when the last word is a unit the column accepts), in any column order;
  columns that match no :class:`ColumnSpec` are ignored.

Every failure is a ``ValueError`` naming the file, the line (1-based, as an editor
shows it), the column as written and what was expected. The work is linear in the
row count: cells are split once and converted by numpy (1e6 rows in about a second).

Examples
--------
>>> import tempfile, pathlib
>>> folder = pathlib.Path(tempfile.mkdtemp())
>>> _ = (folder / "d.csv").write_text("# pad 3\\nDisplacement (mm);Force [kN]\\n1,5;0,25\\n2;0,5\\n")
>>> spec = [ColumnSpec("displacement", {"m": 1.0, "mm": 1e-3}),
...         ColumnSpec("force", {"N": 1.0, "kN": 1e3})]
>>> table = read_table(folder / "d.csv", spec)
>>> table.data["displacement"].tolist(), table.data["force"].tolist(), table.units["force"]
([0.0015, 0.002], [250.0, 500.0], 'kN')
>>> [a for a in table.assumptions if a.startswith("decimal")]
["decimal comma: ',' read as the decimal point in 'Displacement (mm)', 'Force [kN]'"]
"""

from __future__ import annotations

import csv
import math
import os
import re
import stat
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from types import MappingProxyType

import numpy as np

__all__ = ["ColumnSpec", "Table", "read_table"]

_DELIMITERS = {"\t": "tab", ";": "';'", ",": "','"}
_BRACKETED = re.compile(r"^(?P<name>.*?)\s*[(\[]\s*(?P<unit>[^()\[\]]*?)\s*[)\]]\s*$")
_SLASHED = re.compile(r"^(?P<name>.+?)\s*/\s*(?P<unit>[^/\s]+)$")
_VOLTS = "V"


def _norm(name: str) -> str:
    """Names compare in lower case with spaces, hyphens and underscores alike."""
    return re.sub(r"[\s_\-]+", "_", name.strip().lower())


@dataclass(frozen=True)
class ColumnSpec:
    """One quantity a table must (or may) have, and the units it is accepted in.

    Parameters
    ----------
    name : str
        Canonical quantity, e.g. ``"displacement"``; the key of :attr:`Table.data`.
    units : Mapping[str, float]
        Unit as written (matched case-insensitively) -> factor to SI, e.g.
        ``{"m": 1.0, "mm": 1e-3}``. The first unit is the one shown in examples.
    volts_to_si : float or None
        SI units per volt when the column is in ``V`` (a sensor calibration);
        None: volts are not accepted.
    aliases : tuple of str
        Other quantity names accepted for this column, e.g. ``("position",)``.
    required : bool
        False: the column may be absent (then it is absent from the table too).
    dimensionless : str or None
        A header with no unit (``spool``) is read in this unit of ``units`` (e.g. ``"1"``),
        and the table's assumptions say so; None: a unit is required.

    Examples
    --------
    >>> ColumnSpec("time", {"s": 1.0, "ms": 1e-3}).unit_list
    's or ms'
    """

    name: str
    units: Mapping[str, float]
    volts_to_si: float | None = None
    aliases: tuple[str, ...] = ()
    required: bool = True
    dimensionless: str | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not _norm(self.name):
            raise TypeError(f"ColumnSpec.name: expected a non-empty string, got {self.name!r}")
        if not isinstance(self.units, Mapping) or not self.units:
            raise TypeError(f"ColumnSpec.units ({self.name}): expected a non-empty mapping unit -> SI"
                            f" factor, got {self.units!r}")
        if isinstance(self.aliases, str) or not all(isinstance(a, str) for a in self.aliases):
            raise TypeError(f"ColumnSpec.aliases ({self.name}): expected a tuple of strings,"
                            f" got {self.aliases!r}")
        lookup: dict[str, tuple[str, float]] = {}
        for unit, factor in self.units.items():
            if not (isinstance(unit, str) and unit.strip()):
                raise TypeError(f"ColumnSpec.units ({self.name}): expected unit names, got {unit!r}")
            if (isinstance(factor, bool) or not isinstance(factor, int | float)
                    or not math.isfinite(factor) or factor == 0):
                raise ValueError(f"ColumnSpec.units[{unit!r}] ({self.name}): expected a finite,"
                                 f" non-zero factor to SI, got {factor!r}")
            key = unit.strip().lower()
            if key == _VOLTS.lower():
                raise ValueError(f"ColumnSpec.units ({self.name}): volts are a calibration, given"
                                 f" as volts_to_si, not as a unit factor")
            if key in lookup:
                raise ValueError(f"ColumnSpec.units ({self.name}): unit {unit!r} given twice (units"
                                 f" match case-insensitively)")
            lookup[key] = (unit, float(factor))
        v = self.volts_to_si
        if v is not None and (isinstance(v, bool) or not isinstance(v, int | float)
                              or not math.isfinite(v) or v == 0):
            raise ValueError(f"ColumnSpec.volts_to_si ({self.name}): expected a finite, non-zero"
                             f" calibration (SI per V) or None, got {v!r}")
        object.__setattr__(self, "aliases", tuple(self.aliases))
        if self.dimensionless is not None and self.factor(self.dimensionless) is None:
            raise ValueError(f"ColumnSpec.dimensionless ({self.name}): {self.dimensionless!r} is"
                             f" not one of its units")
        object.__setattr__(self, "units", MappingProxyType(dict(self.units)))  # no later mutation

    @property
    def names(self) -> tuple[str, ...]:
        """The normalised quantity names this column answers to."""
        return tuple(_norm(n) for n in (self.name, *self.aliases))

    @property
    def unit_list(self) -> str:
        """The accepted units in words: ``'m, mm or V'``."""
        units = [*self.units, *([_VOLTS] if self.volts_to_si is not None else [])]
        return units[0] if len(units) == 1 else f"{', '.join(units[:-1])} or {units[-1]}"

    @property
    def pattern(self) -> str:
        """``displacement_<m|mm|V>``, as error messages show it."""
        units = [*self.units, *([_VOLTS] if self.volts_to_si is not None else [])]
        return f"{self.name}_<{'|'.join(units)}>"

    def factor(self, unit: str) -> tuple[str, float] | None:
        """(unit as the spec writes it, factor to SI) for a unit as written, or None."""
        key = unit.strip().lower()
        if key == _VOLTS.lower():
            return None if self.volts_to_si is None else (_VOLTS, float(self.volts_to_si))
        return next(((u, float(f)) for u, f in self.units.items() if u.strip().lower() == key), None)

    def knows_unit(self, unit: str) -> bool:
        """Whether ``unit`` is one of this column's units or V (calibrated or not)."""
        key = unit.strip().lower()
        return key == _VOLTS.lower() or any(u.strip().lower() == key for u in self.units)


@dataclass(frozen=True)
class Table:
    """The columns a caller asked for, in SI, and what the reader assumed to get them."""

    path: Path
    data: dict[str, np.ndarray]
    units: dict[str, str]
    header: dict[str, str]
    rows: int
    assumptions: tuple[str, ...]


#: File signatures of what users give in place of a CSV (workbooks, archives).
_NOT_CSV = ((b"PK\x03\x04", "a ZIP archive (an .xlsx or .ods workbook?)"),
            (b"\xd0\xcf\x11\xe0\xa1\xb1\x1a\xe1", "an old Excel (.xls) workbook"),
            (b"%PDF", "a PDF document"), (b"\x1f\x8b", "a gzip archive"),
            (b"\x89HDF", "an HDF5 file"), (b"\x93NUMPY", "a NumPy .npy file"))
#: Bytes no text CSV holds (C0 controls but tab, newline, carriage return; DEL).
_BINARY = bytes(b for b in range(32) if b not in (9, 10, 13)) + b"\x7f"


def _refuse_binary(path: Path, raw: bytes) -> None:
    """A workbook, an archive or other binary data given as a CSV: one line saying so."""
    for magic, what in _NOT_CSV:
        if raw.startswith(magic):
            raise ValueError(f"{path}: {what}, not a CSV text file; export the sheet as CSV")
    head = raw[:65536]
    if head and sum(head.count(bytes([b])) for b in _BINARY) > max(2, len(head) // 100):
        raise ValueError(f"{path}: binary data (control bytes in the first {len(head):,} bytes),"
                         f" not a CSV text file")


def _decode(path: Path, raw: bytes) -> tuple[str, str]:
    head = raw[:4096]
    if not raw.startswith((b"\xff\xfe", b"\xfe\xff")) and len(head) >= 4 and head.count(0) > 0:
        # UTF-16 without a byte-order mark: every other byte of ASCII text is zero
        even, odd = head[0::2], head[1::2]
        for zeros, codec in ((odd, "utf-16-le"), (even, "utf-16-be")):
            if zeros.count(0) >= 0.9 * len(zeros):
                try:
                    return raw.decode(codec), f"encoding: {codec.upper()} without a byte-order mark"
                except UnicodeDecodeError:
                    break
    if not raw.startswith((b"\xff\xfe", b"\xfe\xff", b"\xef\xbb\xbf")):
        _refuse_binary(path, raw)
    if raw.startswith(b"\xef\xbb\xbf"):
        return raw[3:].decode("utf-8", errors="strict"), "encoding: UTF-8 with a byte-order mark"
    if raw.startswith((b"\xff\xfe", b"\xfe\xff")):
        try:
            return raw.decode("utf-16"), "encoding: UTF-16 with a byte-order mark"
        except UnicodeDecodeError as exc:
            raise ValueError(f"{path}: starts with a UTF-16 byte-order mark but is not UTF-16"
                             f" ({exc.reason} at byte {exc.start})") from None
    try:
        return raw.decode("utf-8"), "encoding: UTF-8"
    except UnicodeDecodeError as exc:
        line = raw.count(b"\n", 0, exc.start) + 1
        return raw.decode("latin-1"), (f"encoding: not UTF-8 (byte 0x{raw[exc.start]:02x} on line"
                                       f" {line}), read as Latin-1 (ISO 8859-1)")


def _split_header_cell(cell: str, specs: Sequence[ColumnSpec]) -> tuple[str, str | None]:
    """(normalised name, unit as written or None) of one header cell."""
    text = cell.strip().strip('"').strip()
    m = _BRACKETED.match(text) or _SLASHED.match(text)
    if m and m.group("name"):
        return _norm(m.group("name")), m.group("unit").strip()
    if "_" in text:
        name, unit = text.rsplit("_", 1)
        return _norm(name), unit.strip()
    parts = text.rsplit(None, 1)
    # "DISPLACEMENT MM": only when the last word is a unit the named column accepts, so
    # that "Force sensor" is a column named "force sensor", not force in "sensor".
    if len(parts) == 2 and any(_norm(parts[0]) in s.names and s.knows_unit(parts[1]) for s in specs):
        return _norm(parts[0]), parts[1]
    return _norm(text), None


def _example(specs: Sequence[ColumnSpec], delimiter: str = ",") -> str:
    return delimiter.join(f"{s.name}_{next(iter(s.units))}" for s in specs if s.required)


def _expected_columns(specs: Sequence[ColumnSpec]) -> str:
    req = [f"one {s.pattern}" for s in specs if s.required]
    words = req[0] if len(req) == 1 else f"{', '.join(req[:-1])} and {req[-1]}"
    return f"expected {words} column (e.g. '{_example(specs)}')"


def _delimiter(header_line: str, declared: str | None) -> tuple[str, str]:
    if declared is not None:
        return declared, f"delimiter: {_DELIMITERS.get(declared, repr(declared))} (from the 'sep=' line)"
    counts = {d: header_line.count(d) for d in _DELIMITERS}
    # Tab and ';' first: a header may use ',' inside a name ("Force, kN") but a
    # ;-separated file with decimal commas never has ';' inside a number.
    for d in ("\t", ";", ","):
        if counts[d]:
            return d, f"delimiter: {_DELIMITERS[d]} (from the header line)"
    return ",", "delimiter: none in the header line (one column)"


def require_regular_file(path: Path, what: str) -> None:
    """ValueError unless ``path`` is missing (the reader says so) or a regular file: a FIFO
    or a device (``/dev/zero``) would block or never end."""
    try:
        mode = os.stat(path).st_mode
    except OSError:
        return
    if not (stat.S_ISREG(mode) or stat.S_ISDIR(mode)):
        raise ValueError(f"{path}: not a regular file (a pipe or a device), expected {what}")


def _shown(cell: str, limit: int = 40) -> str:
    """A cell for an error message: quoted, at most ``limit`` characters."""
    return repr(cell) if len(cell) <= limit else f"{cell[:limit]!r}... ({len(cell):,} characters)"


def _convert(path: Path, name: str, cells: list[str], line_numbers: np.ndarray, factor: float,
             unit: str) -> np.ndarray:
    try:
        if "_" in "".join(cells):  # float() reads 3_40 as 340; no lab CSV means that
            raise ValueError("underscore")
        values = np.array(cells, dtype=np.float64)
    except ValueError:
        for k, cell in enumerate(cells):  # the error path only: find the first bad cell
            try:
                if "_" in cell:
                    raise ValueError(cell)
                float(cell)
            except ValueError:
                raise ValueError(f"{path}: line {line_numbers[k]}: column {name!r}: expected a"
                                 f" number, got {_shown(cell)}") from None
        raise
    bad = ~np.isfinite(values)
    if bad.any():
        k = int(np.argmax(bad))
        raise ValueError(f"{path}: line {line_numbers[k]}: column {name!r}: expected a finite"
                         f" number, got {_shown(cells[k])}")
    if factor != 1.0:
        with np.errstate(over="ignore", under="ignore"):
            values = values * factor
        bad = ~np.isfinite(values)
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"{path}: line {line_numbers[k]}: column {name!r}: {cells[k]} {unit}"
                             f" is beyond the range of a floating-point number in SI")
    return values


def _match_header(path: Path, header: list[str], specs: Sequence[ColumnSpec]
                  ) -> dict[str, tuple[int, str, float]]:
    """Column index, unit (as the spec writes it) and SI factor of each quantity found."""
    found: dict[str, list[tuple[int, str | None]]] = {s.name: [] for s in specs}
    by_name = {n: s for s in specs for n in s.names}
    for idx, cell in enumerate(header):
        name, unit = _split_header_cell(cell, specs)
        if name in by_name:
            found[by_name[name].name].append((idx, unit))
    chosen: dict[str, tuple[int, str, float]] = {}
    for s in specs:
        cands = found[s.name]
        if len(cands) > 1:
            names = " and ".join(repr(header[i]) for i, _ in cands)
            raise ValueError(f"{path}: header {header}: columns {names} are all {s.name};"
                             f" expected one {s.pattern} column")
        if not cands:
            if s.required:
                raise ValueError(f"{path}: header {header}: {_expected_columns(specs)}")
            continue
        idx, unit = cands[0]
        if not unit and s.dimensionless is not None:
            unit = s.dimensionless
        if not unit:
            raise ValueError(f"{path}: column {header[idx]!r}: no unit, expected {s.pattern} or"
                             f" '{s.name.capitalize()} ({next(iter(s.units))})'")
        hit = s.factor(unit)
        if hit is None:
            if unit.strip().lower() == _VOLTS.lower():
                raise ValueError(f"{path}: column {header[idx]!r}: unit V needs the rig's {s.name}"
                                 f" calibration, none given; expected {s.unit_list}")
            raise ValueError(f"{path}: column {header[idx]!r}: unit must be {s.unit_list}")
        chosen[s.name] = (idx, hit[0], hit[1])
    return chosen


def _column_cells(path: Path, header: list[str], body: list[str], numbers: np.ndarray,
                  delimiter: str, wanted: dict[str, int]) -> dict[str, list[str]]:
    """The cells of the ``wanted`` columns (name -> index), one per data line."""
    if not any('"' in ln for ln in body):
        counts = np.fromiter((ln.count(delimiter) for ln in body), np.int64, len(body))
        if counts.min() == counts.max():
            # Every row has the same cells: one split of the whole body, then strided
            # slices - the cells csv.reader gives for unquoted text, in C.
            width = int(counts[0]) + 1
            flat = delimiter.join(body).split(delimiter) if width > 1 else body
            missing = [n for n, i in wanted.items() if i >= width]
            if missing:
                raise ValueError(f"{path}: line {numbers[0]}: missing value in column"
                                 f" {header[wanted[missing[0]]]!r}")
            return {n: flat[i::width] for n, i in wanted.items()}
        rows = [ln.split(delimiter) for ln in body]
    else:
        reader = csv.reader(body, delimiter=delimiter)
        rows = []
        try:
            for row in reader:
                rows.append(row)
                if reader.line_num != len(rows):
                    raise ValueError(f"{path}: line {numbers[len(rows) - 1]}: a quoted cell spans"
                                     f" lines; expected one row per line")
        except csv.Error as exc:
            raise ValueError(f"{path}: line {numbers[min(reader.line_num, len(body)) - 1]}:"
                             f" {exc}") from None
    cells: dict[str, list[str]] = {}
    for name, idx in wanted.items():
        try:
            cells[name] = [r[idx] for r in rows]
        except IndexError:
            k = next(k for k, r in enumerate(rows) if len(r) <= idx)
            raise ValueError(f"{path}: line {numbers[k]}: missing value in column"
                             f" {header[idx]!r}") from None
    return cells


def read_table(path: str | Path, columns: Sequence[ColumnSpec], *,
               max_rows: int | None = None) -> Table:
    """Read the ``columns`` of a CSV file into SI (float64), validated.

    Parameters
    ----------
    path : str or Path
        The CSV file.
    columns : sequence of ColumnSpec
        The quantities wanted; other columns of the file are ignored.
    max_rows : int or None
        A work bound: a file with more data rows than this is refused (ValueError)
        before any conversion. None: no bound.

    Returns
    -------
    Table
        The requested columns (absent optional ones left out), all values finite.

    Raises
    ------
    ValueError
        Naming the file, and where it applies the line, the column as written and
        what was expected: missing file, empty file, header only, no or two columns
        for a quantity, a unit not accepted, a missing, non-numeric or non-finite cell.
    TypeError
        ``columns`` is not a sequence of :class:`ColumnSpec`.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "p.csv"
    >>> _ = p.write_text("time_s,displacement_V,note\\n0,0.8,start\\n0.1,1.8,\\n")
    >>> t = read_table(p, [ColumnSpec("time", {"s": 1.0}),
    ...                    ColumnSpec("displacement", {"m": 1.0}, volts_to_si=1e-3)])
    >>> t.rows, t.data["displacement"].round(6).tolist(), t.header["displacement"]
    (2, [0.0008, 0.0018], 'displacement_V')
    """
    if not isinstance(path, str | Path):
        raise TypeError(f"path: expected a file name (str or Path), got {type(path).__name__}")
    specs = tuple(columns) if not isinstance(columns, ColumnSpec | str) else ()
    if not specs or not all(isinstance(s, ColumnSpec) for s in specs):
        raise TypeError(f"columns: expected a non-empty sequence of ColumnSpec, got {columns!r}")
    seen: dict[str, str] = {}
    for s in specs:
        for n in s.names:
            if n in seen:
                raise ValueError(f"columns: the name {n!r} is given for both {seen[n]} and {s.name}")
            seen[n] = s.name
    if max_rows is not None and (isinstance(max_rows, bool) or not isinstance(max_rows, int)
                                 or max_rows < 1):
        raise ValueError(f"max_rows: expected a positive integer or None, got {max_rows!r}")
    path = Path(path)
    require_regular_file(path, "a CSV file")
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except IsADirectoryError:
        raise ValueError(f"{path}: is a folder, expected a CSV file") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    text, encoding = _decode(path, raw)
    assumptions = [encoding]
    lines = text.replace("\r\n", "\n").replace("\r", "\n").split("\n")
    if lines[-1] == "":
        lines.pop()  # the newline ending the last line
    content = [i for i, ln in enumerate(lines) if (st := ln.lstrip()) and st[0] != "#"]
    comments = sum(1 for ln in lines if ln.lstrip().startswith("#")) if "#" in text else 0
    blanks = len(lines) - len(content) - comments
    declared = None
    if content and (sep := re.fullmatch(r'\s*"?sep=(.)"?\s*', lines[content[0]])):
        declared = sep.group(1)  # Excel's first line naming the delimiter
        content = content[1:]
    if not content:
        raise ValueError(f"{path}: empty file, expected a header like '{_example(specs)}'")
    header_index = content[0]
    delimiter, how = _delimiter(lines[header_index], declared)
    assumptions.append(how)
    header = [h.strip() for h in next(csv.reader([lines[header_index]], delimiter=delimiter))]
    chosen = _match_header(path, header, specs)

    empty_cells = " \t\"" + delimiter
    data_lines = [i for i in content[1:] if lines[i].strip(empty_cells)]
    blanks += len(content) - 1 - len(data_lines)  # rows of empty cells (",,") are blank too
    if not data_lines:
        raise ValueError(f"{path}: header only, expected data rows below {header}")
    if max_rows is not None and len(data_lines) > max_rows:
        raise ValueError(f"{path}: {len(data_lines)} data rows, expected at most {max_rows}")
    numbers = np.asarray(data_lines, dtype=np.int64) + 1
    cells = _column_cells(path, header, [lines[i] for i in data_lines], numbers, delimiter,
                          {name: idx for name, (idx, _, _) in chosen.items()})
    if any("," in "".join(col) for col in cells.values()):
        for name in cells:
            cells[name] = [c.replace(",", ".") for c in cells[name]]
        assumptions.append("decimal comma: ',' read as the decimal point in "
                           + ", ".join(repr(header[chosen[n][0]]) for n in cells))
    skipped = [f"{n} {what}" for n, what in ((comments, "comment line(s) ('#')"),
                                             (blanks, "blank line(s)")) if n]
    if skipped:
        assumptions.append("skipped " + " and ".join(skipped))
    assumptions.append(f"header on line {header_index + 1}: " + ", ".join(
        f"{name} from {header[idx]!r} in {unit}" for name, (idx, unit, _) in chosen.items()))
    assumptions += [f"{name} in V through the calibration {factor:.6g} SI units per V"
                    for name, (_, unit, factor) in chosen.items() if unit == _VOLTS]
    by_name = {sp.name: sp for sp in specs}
    assumptions += [f"column {header[idx]!r} has no unit: read as dimensionless ({unit})"
                    for name, (idx, unit, _) in chosen.items()
                    if by_name[name].dimensionless is not None
                    and _split_header_cell(header[idx], specs)[1] is None]
    used = {idx for idx, _, _ in chosen.values()}
    ignored = [h for i, h in enumerate(header) if i not in used]
    if ignored:
        assumptions.append("ignored column(s): " + ", ".join(repr(h) for h in ignored))

    data = {name: _convert(path, header[idx], cells[name], numbers, factor, unit)
            for name, (idx, unit, factor) in chosen.items()}
    return Table(path=path, data=data, units={n: chosen[n][1] for n in data},
                 header={n: header[chosen[n][0]] for n in data}, rows=len(data_lines),
                 assumptions=tuple(assumptions))
