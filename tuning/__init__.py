"""Tuning of backstepping designs by nonlinear programming (imports backstep, never the reverse)."""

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
