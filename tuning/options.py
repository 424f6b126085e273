"""What a tune is asked: the NLP's options, its stability margin, the finished design's
predictions, and how a tune fails (:class:`TuningFailed`).

Examples
--------
>>> TuningOptions(duration_s=0.15).margin.gain_scale
1.25
>>> PredictionOptions(duration_s=0.5).validation
True
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

from backstep.controller import Schedule
from backstep.errors import RunFailed
from backstep.stability import EXTRA_DELAY, GAIN_SCALE, SIGMA_MIN_PER_S
from tuning.scenarios import Scenario

__all__ = ["Solver", "TuningFailed", "MarginOptions", "TuningOptions", "PredictionOptions",
           "MAX_PREDICTION_S", "RANGE_MAX_DRAWS", "RANGE_MAX_DURATION_S"]

Solver = Literal["auto", "ipopt", "slsqp"]

#: The longest prediction a tune simulates (the command line's ``--duration-s`` bound).
MAX_PREDICTION_S = 60.0
#: The Monte-Carlo range simulates at most this long per draw (its work is bounded by
#: draws x this: 100 draws of 2 s are ~2.2 s of one core here, at ~11 ms of CPU per
#: simulated second).
RANGE_MAX_DURATION_S = 2.0
#: At most this many draws for the range (``verify`` runs more).
RANGE_MAX_DRAWS = 1000


class TuningFailed(RunFailed):
    """The solver did not converge, or the optimum failed one of its checks."""

    def __init__(self, message: str, status: str = "", stats: dict[str, Any] | None = None):
        super().__init__(message)
        self.status = status
        self.stats = stats or {}


@dataclass(frozen=True)
class MarginOptions:
    """The stability-margin constraint (see :mod:`backstep.stability`).

    In every scenario, the loop with every gain times ``gain_scale`` and ``extra_delay``
    more samples of computation delay than the controller is designed for
    (:func:`tuning.problem.margin_delay`) must keep a decay rate of ``sigma_min_per_s``.
    ``scenarios``: names of the scenarios whose margin loop is in the NLP from the start;
    every other scenario's margin is checked at the optimum and added if it fails.
    """

    enabled: bool = True
    gain_scale: float = GAIN_SCALE
    extra_delay: int = EXTRA_DELAY
    sigma_min_per_s: float = SIGMA_MIN_PER_S
    scenarios: tuple[str, ...] = ("nominal", "second-order valve, zeta 0.7")

    def __post_init__(self) -> None:
        if not (math.isfinite(self.gain_scale) and self.gain_scale >= 1.0):
            raise ValueError(f"MarginOptions.gain_scale must be >= 1, got {self.gain_scale!r}")
        if self.extra_delay not in (0, 1):
            raise ValueError(f"MarginOptions.extra_delay must be 0 or 1, got {self.extra_delay!r}")
        if not (math.isfinite(self.sigma_min_per_s) and self.sigma_min_per_s > 0):
            raise ValueError("MarginOptions.sigma_min_per_s must be positive")

    def definition(self) -> str:
        """The margin's definition in words (the design file's ``stability.definition``)."""
        return (f"decay rate (1/s) of deviations from the steady-state orbit, from the"
                f" closed-loop transition matrix over the final 5 reference periods,"
                f" with every gain x {self.gain_scale:g} and {self.extra_delay} more"
                f" sample(s) of computation delay; required >= {self.sigma_min_per_s:g}"
                " 1/s in every scenario (backstep.stability); the same loop started"
                " from the initial state under the schedule keeps |u| <= u_margin"
                " u_max (startup_max_abs_u_V)")


@dataclass(frozen=True)
class TuningOptions:
    """Options of the tuning NLP (SI units). ``scenarios=None``: the robust default.

    ``transient_weight``: the weight of the samples before the steady-state window in the
    objective, relative to the window's (0: only the error the test measures; the start-up
    is then held by the limits alone, docs/tuning.md measures both). ``schedule_anchor``: a
    quadratic pull of the schedule's variables towards ``schedule_start`` (for
    ``transient_weight=0``, where the objective hardly depends on the schedule).
    ``max_time_s``: a bound on the wall time, checked at each solver iteration (and
    before each solve); past it the tune ends with :class:`TuningFailed` ("stopped at
    --max-time"), never with an unchecked design.
    """

    duration_s: float = 0.25
    scenarios: tuple[Scenario, ...] | None = None
    C_min: float = 10.0
    C_max: float | None = None
    tune_schedule: bool = True
    schedule_start: Schedule = Schedule((0.3, 0.3, 0.3, 0.3), 0.02, "smoothstep", "all")
    max_iter: int = 100
    tol: float = 1e-5
    acceptable_tol: float = 1e-3
    u_margin: float = 0.98
    solver: Solver = "auto"
    margin: MarginOptions = MarginOptions()
    ks_sharpness: float = 200.0
    transient_weight: float = 0.1
    schedule_anchor: float = 0.0
    max_rounds: int = 3
    seed: int = 0
    ipopt_options: dict[str, Any] = field(default_factory=dict)
    max_time_s: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and 0.02 <= self.duration_s <= 2.0):
            raise ValueError(f"TuningOptions.duration_s must be in [0.02, 2] s, got"
                             f" {self.duration_s!r}")
        if self.scenarios is not None and not self.scenarios:
            raise ValueError("TuningOptions.scenarios must not be empty")
        if not 0 < self.u_margin <= 1:
            raise ValueError("TuningOptions.u_margin must be in (0, 1]")
        if self.solver not in ("auto", "ipopt", "slsqp"):
            raise ValueError(f"TuningOptions.solver must be 'auto', 'ipopt' or 'slsqp', got"
                             f" {self.solver!r}")
        if not (isinstance(self.max_iter, int) and 1 <= self.max_iter <= 10_000):
            raise ValueError("TuningOptions.max_iter must be an integer in 1..10000")
        if not (0 < self.C_min and (self.C_max is None or self.C_max > self.C_min)):
            raise ValueError("TuningOptions: expected 0 < C_min < C_max")
        if not (math.isfinite(self.transient_weight) and 0 <= self.transient_weight <= 1):
            raise ValueError(f"TuningOptions.transient_weight must be in [0, 1], got"
                             f" {self.transient_weight!r}")
        if not (math.isfinite(self.schedule_anchor) and self.schedule_anchor >= 0):
            raise ValueError(f"TuningOptions.schedule_anchor must be >= 0, got"
                             f" {self.schedule_anchor!r}")
        if not (isinstance(self.max_rounds, int) and self.max_rounds >= 1):
            raise ValueError("TuningOptions.max_rounds must be a positive integer")
        if self.max_time_s is not None and not (
                isinstance(self.max_time_s, int | float) and not isinstance(self.max_time_s, bool)
                and math.isfinite(self.max_time_s) and self.max_time_s > 0):
            raise ValueError(f"TuningOptions.max_time_s must be a positive number of seconds or"
                             f" None, got {self.max_time_s!r}")


@dataclass(frozen=True)
class PredictionOptions:
    """What the finished design predicts besides the NLP horizon's re-simulation.

    ``duration_s``: the prediction's length on the design model (None: the NLP horizon,
    i.e. the re-simulation itself). It is cut from a run the tune's checks make anyway
    (the run beyond the horizon, or that run lengthened to ``duration_s``): the design
    model is not simulated a third time. ``validation``: also run the design on the
    two-chamber validation plant (noise and quantisation, seed 0) for as long.
    ``range_draws``: the prediction's range, a Monte-Carlo of that many draws on the
    validation plant (:func:`tuning.result.prediction_range`; 0: none; it needs the
    validation run, and is skipped if that diverged).
    """

    duration_s: float | None = None
    validation: bool = True
    range_draws: int = 0

    def __post_init__(self) -> None:
        d = self.duration_s
        if d is not None and (isinstance(d, bool) or not isinstance(d, int | float)
                              or not (math.isfinite(d) and 0 < d <= MAX_PREDICTION_S)):
            raise ValueError(f"PredictionOptions.duration_s must be in (0, {MAX_PREDICTION_S:g}]"
                             f" s or None, got {d!r}")
        r = self.range_draws
        if isinstance(r, bool) or not isinstance(r, int) or not 0 <= r <= RANGE_MAX_DRAWS:
            raise ValueError(f"PredictionOptions.range_draws must be an integer in 0 .."
                             f" {RANGE_MAX_DRAWS}, got {r!r}")
        if r and not self.validation:
            raise ValueError("PredictionOptions.range_draws: the range runs on the validation"
                             " plant; expected validation=True")
