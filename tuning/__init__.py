"""Tuning of backstepping designs by nonlinear programming (imports backstep, never the reverse)."""

from tuning.nlp import (
    Scenario,
    TuningFailed,
    TuningOptions,
    TuningResult,
    build_problem,
    robust_scenarios,
    tune,
)

__all__ = ["Scenario", "TuningFailed", "TuningOptions", "TuningResult", "build_problem",
           "robust_scenarios", "tune"]
