"""Files: rigs (TOML), specimen models (JSON), atomic writes.

Every loader raises ``ValueError`` with the file name and the offending field, so the
CLI can print it as one line.
"""

from __future__ import annotations

import json
import math
import os
import tempfile
import tomllib
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from backstep.rig import Rig, paper_rig
from backstep.specimen import SpecimenModel, specimen_from_dict

__all__ = ["load_rig", "load_specimen", "load_json", "write_atomic", "atomic_directory",
           "SPECIMEN_SCHEMA"]

SPECIMEN_SCHEMA = "backstep.specimen/1"


def write_atomic(path: str | Path, data: str | bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same folder and rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    mode = "wb" if isinstance(data, bytes) else "w"
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            fh.write(data)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


@contextmanager
def atomic_directory(path: str | Path) -> Iterator[Path]:
    """Build files in a temporary sibling folder; move them into ``path`` only on success."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", dir=path.parent))
    try:
        yield tmp
        path.mkdir(exist_ok=True)
        for item in sorted(tmp.rglob("*")):
            target = path / item.relative_to(tmp)
            if item.is_dir():
                target.mkdir(exist_ok=True)
            else:
                os.replace(item, target)
    finally:
        for item in sorted(tmp.rglob("*"), reverse=True):
            item.rmdir() if item.is_dir() else item.unlink()
        tmp.rmdir()


def load_json(path: str | Path) -> dict[str, Any]:
    path = Path(path)
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except OSError as exc:
        raise ValueError(f"{path}: cannot read ({exc.strerror})") from None
    if not text.strip():
        raise ValueError(f"{path}: empty file, expected a JSON object")
    try:
        data = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path}: not valid JSON (line {exc.lineno}: {exc.msg})") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a JSON object at the top level")
    return data


def _reject_constant(name: str) -> float:
    raise ValueError(f"{name} is not a finite number")


def load_rig(spec: str | Path) -> Rig:
    """``"paper"`` for the built-in preset, or a RIG.toml with the sections of Rig.to_dict."""
    if str(spec) == "paper":
        return paper_rig()
    path = Path(spec)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found (expected 'paper' or a RIG.toml)") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    try:
        return Rig.from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def load_specimen(path: str | Path, rig: Rig | None = None) -> SpecimenModel:
    """A specimen JSON written by ``backstep fit`` (or a design file's ``specimen``)."""
    data = load_json(path)
    if "specimen" in data and isinstance(data["specimen"], dict):
        data = data["specimen"]
    try:
        model = specimen_from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    lo, hi = model.valid_range_m
    if not (math.isfinite(lo) and math.isfinite(hi)):
        raise ValueError(f"{path}: specimen.valid_range_m must be finite")
    return model
