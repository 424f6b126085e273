"""Tuning of backstepping designs by nonlinear programming (imports backstep, never the reverse).

The names below load :mod:`tuning.nlp` (CasADi, SciPy) on first use, so that importing
:mod:`tuning.commands` to build the command line costs nothing.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tuning.nlp import (
        NOMINAL,
        MarginOptions,
        Scenario,
        TuningFailed,
        TuningOptions,
        TuningProblem,
        TuningResult,
        build_problem,
        robust_scenarios,
        tune,
    )

__all__ = ["NOMINAL", "MarginOptions", "Scenario", "TuningFailed", "TuningOptions",
           "TuningProblem", "TuningResult", "build_problem", "robust_scenarios", "tune"]


def __getattr__(name: str) -> Any:
    if name in __all__:
        return getattr(importlib.import_module("tuning.nlp"), name)
    raise AttributeError(f"module 'tuning' has no attribute {name!r}")
