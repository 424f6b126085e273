"""Tuning of backstepping designs by nonlinear programming (imports backstep, never the reverse).

The modules: :mod:`tuning.options` (what a tune is asked), :mod:`tuning.problem` (the NLP
and its typed terms), :mod:`tuning.solvers` (SLSQP, IPOPT), :mod:`tuning.checks` (the
re-checks of an optimum), :mod:`tuning.result` (the finished design), :mod:`tuning.tuner`
(``tune``: the rounds), with :mod:`tuning.scenarios`, :mod:`tuning.sensitivity`,
:mod:`tuning.margin` and :mod:`tuning.derivative_free`. The names below load their module
(CasADi, SciPy) on first use, so that importing :mod:`tuning.commands` to build the
command line costs nothing.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from tuning.options import MarginOptions, PredictionOptions, TuningFailed, TuningOptions
    from tuning.problem import TuningProblem, build_problem
    from tuning.result import TuningResult
    from tuning.scenarios import NOMINAL, Scenario, robust_scenarios
    from tuning.tuner import tune

#: Where each public name lives.
_HOMES = {
    "MarginOptions": "tuning.options", "PredictionOptions": "tuning.options",
    "TuningFailed": "tuning.options", "TuningOptions": "tuning.options",
    "TuningProblem": "tuning.problem", "build_problem": "tuning.problem",
    "TuningResult": "tuning.result",
    "NOMINAL": "tuning.scenarios", "Scenario": "tuning.scenarios",
    "robust_scenarios": "tuning.scenarios",
    "tune": "tuning.tuner",
}

__all__ = ["NOMINAL", "MarginOptions", "PredictionOptions", "Scenario", "TuningFailed",
           "TuningOptions", "TuningProblem", "TuningResult", "build_problem", "robust_scenarios",
           "tune"]


def __getattr__(name: str) -> Any:
    if name in _HOMES:
        return getattr(importlib.import_module(_HOMES[name]), name)
    raise AttributeError(f"module 'tuning' has no attribute {name!r}")
