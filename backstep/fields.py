"""Reading values out of parsed JSON/TOML: one ValueError naming the field, or the value.

Shared by the design file (:mod:`backstep.design`) and the controller's own
:meth:`~backstep.controller.BacksteppingController.from_dict`.
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["number", "section", "boolean"]


def number(where: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    """``value`` as a finite float (positive or non-negative if asked), else a ValueError."""
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{where}: expected a positive number, got {value!r}")
    if nonneg and value < 0:
        raise ValueError(f"{where}: expected a non-negative number, got {value!r}")
    return float(value)


def section(data: dict[str, Any], key: str, where: str = "") -> dict[str, Any]:
    """``data[key]``, which must be an object; ``where`` prefixes the field in the error."""
    if key not in data:
        raise ValueError(f"{where}{key}: missing")
    if not isinstance(data[key], dict):
        raise ValueError(f"{where}{key}: expected an object")
    return data[key]


def boolean(where: str, value: Any) -> bool:
    """``value`` if it is a bool (true/false in the file), else a ValueError."""
    if not isinstance(value, bool):
        raise ValueError(f"{where}: expected true or false, got {value!r}")
    return value
