"""STAND-IN for :mod:`backstep.tables` (being written in another branch) - to be replaced.

Same API as the agreed ``backstep.tables`` (``ColumnSpec``, ``Table``, ``read_table``), minimal:
comma-separated text, a header row ``name_unit`` (or ``name`` alone when the column's units
allow ``""``), UTF-8. When ``backstep.tables`` lands, :mod:`backstep.identification.log`
switches by changing its one import line and this file is deleted.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

__all__ = ["ColumnSpec", "Table", "read_table"]


@dataclass(frozen=True)
class ColumnSpec:
    """One column to read: canonical ``name``, allowed ``units`` (unit -> factor to SI),
    ``volts_to_si`` when a ``_V`` column is allowed, other accepted names."""

    name: str
    units: Mapping[str, float]
    volts_to_si: float | None = None
    aliases: tuple[str, ...] = ()
    required: bool = True


@dataclass(frozen=True)
class Table:
    """Columns read from a file: canonical name -> SI float64 values (finite)."""

    path: Path
    data: dict[str, np.ndarray]
    units: dict[str, str]
    header: dict[str, str]
    rows: int
    assumptions: tuple[str, ...]


def _match(cell: str, spec: ColumnSpec) -> str | None:
    """The unit of header ``cell`` for ``spec``, or None if the cell is not this column."""
    for base in (spec.name, *spec.aliases):
        if cell == base and "" in spec.units:
            return ""
        if cell.startswith(base + "_"):
            unit = cell[len(base) + 1:]
            if unit in spec.units or (unit == "V" and spec.volts_to_si is not None):
                return unit
    return None


def _expected(spec: ColumnSpec) -> str:
    units = [u for u in spec.units if u] + (["V"] if spec.volts_to_si is not None else [])
    names = ([spec.name] if "" in spec.units else []) + [f"{spec.name}_{u}" for u in units]
    return ", ".join(names)


def read_table(path: str | Path, columns: Sequence[ColumnSpec], *,
               max_rows: int | None = None) -> Table:
    """Read the ``columns`` of a CSV file in SI. ValueError naming file, line and column."""
    path = Path(path)
    rows: list[list[str]] = []
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            for r in csv.reader(fh):
                if any(c.strip() for c in r):
                    rows.append(r)
                    if max_rows is not None and len(rows) > max_rows + 1:
                        raise ValueError(f"{path}: more than {max_rows} data rows; at most"
                                         f" {max_rows} allowed")
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    if not rows:
        raise ValueError(f"{path}: empty file, expected a header row")
    header = [h.strip() for h in rows[0]]
    found: dict[str, tuple[int, str]] = {}
    for spec in columns:
        hits = [(i, u) for i, h in enumerate(header) if (u := _match(h, spec)) is not None]
        if len(hits) > 1:
            raise ValueError(f"{path}: header: columns {[header[i] for i, _ in hits]} are all"
                             f" {spec.name}; expected one")
        if hits:
            found[spec.name] = hits[0]
        elif spec.required:
            raise ValueError(f"{path}: header: column {spec.name!r} missing; expected one of"
                             f" {_expected(spec)}")
    if len(rows) < 2:
        raise ValueError(f"{path}: header only, expected data rows below it")
    data: dict[str, np.ndarray] = {}
    units: dict[str, str] = {}
    names: dict[str, str] = {}
    assumptions: list[str] = []
    for spec in columns:
        if spec.name not in found:
            continue
        idx, unit = found[spec.name]
        values = np.empty(len(rows) - 1)
        for n, row in enumerate(rows[1:], start=2):
            try:
                v = float(row[idx])
            except IndexError:
                raise ValueError(f"{path}: line {n}: missing value in column {header[idx]!r}"
                                 ) from None
            except ValueError:
                raise ValueError(f"{path}: line {n}: column {header[idx]!r}: expected a number,"
                                 f" got {row[idx]!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"{path}: line {n}: column {header[idx]!r}: expected a finite"
                                 f" number, got {row[idx]!r}")
            values[n - 2] = v
        if unit == "V" and "V" not in spec.units:
            assert spec.volts_to_si is not None
            factor = spec.volts_to_si
            assumptions.append(f"{header[idx]}: volts converted with {factor:g} SI/V")
        else:
            factor = spec.units[unit]
        data[spec.name] = values * factor
        units[spec.name] = unit
        names[spec.name] = header[idx]
    return Table(path, data, units, names, len(rows) - 1, tuple(assumptions))
