"""The finished design a tune returns, and what it predicts.

:class:`TuningResult` holds the optimum (gains, schedule, objective, the solver's record)
and everything a design file needs from it: the tuned controller, the stability margin
of every scenario, the re-simulation over the NLP horizon, the prediction on the design
model (cut from the re-simulations, :func:`tuning.checks.resimulate`) and, when asked
(:class:`tuning.options.PredictionOptions`), the run on the two-chamber validation plant
(:class:`ValidationPrediction`, with what a richer design would need when the two
disagree: :class:`ValidationHints`). :meth:`TuningResult.design` is the design file's
:class:`backstep.design.Design`; :func:`prediction_range` the Monte-Carlo range of its
prediction (:func:`backstep.verification.verify`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from backstep.controller import BacksteppingController, Schedule
from backstep.design import Design
from backstep.models import DesignModel
from backstep.reference import Reference
from backstep.rig import Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    SimulationResult,
    mode_validation_plant,
    simulate,
)
from backstep.verification import VerificationOptions, VerificationResult, available_cores, verify
from tuning.options import RANGE_MAX_DRAWS, RANGE_MAX_DURATION_S, MarginOptions

__all__ = ["TuningResult", "ValidationPrediction", "ValidationHints", "validation_prediction",
           "prediction_range", "MISMATCH_RATIO"]

#: The validation plant's steady-state peak error beyond this many times the design
#: model's: the design model misses what the validation plant has (see the hints).
MISMATCH_RATIO = 2.0


@dataclass(frozen=True)
class ValidationHints:
    """What a design whose validation error is far from its model's could add:
    ``richer_model`` (the richest design model the rig provides, if not the design's),
    ``integral`` (integral action, if off) and ``identify_rig`` (the rig has no
    identified parameters)."""

    richer_model: str | None = None
    integral: bool = False
    identify_rig: bool = False

    @property
    def any(self) -> bool:
        return self.richer_model is not None or self.integral or self.identify_rig


@dataclass(frozen=True)
class ValidationPrediction:
    """The design on the validation plant (two chambers, noise and quantisation, seed 0):
    its ``run``, or the message of its divergence (``diverged``); ``error_ratio``: its
    steady-state peak error over the design model's."""

    run: SimulationResult | None
    diverged: str | None = None
    error_ratio: float | None = None
    hints: ValidationHints = field(default_factory=ValidationHints)

    @property
    def mismatch(self) -> bool:
        """The validation error exceeds :data:`MISMATCH_RATIO` times the model's."""
        return self.error_ratio is not None and self.error_ratio > MISMATCH_RATIO

    def to_dict(self) -> dict[str, Any]:
        """The design file's ``validation`` (without the Monte-Carlo range)."""
        if self.run is None:
            return {"plant": "two-chamber validation plant", "diverged": self.diverged}
        return {"plant": "two-chamber validation plant, noise and quantisation, seed 0",
                "metrics": self.run.metrics.to_dict()}


def validation_prediction(rig: Rig, controller: BacksteppingController, reference: Reference,
                          model_run: SimulationResult, duration_s: float,
                          initial_state: tuple[float, ...] | None) -> ValidationPrediction:
    """Run ``controller`` on its mode's validation plant and compare with ``model_run``."""
    plant = mode_validation_plant(rig, controller, controller.specimen, "two-chamber")
    try:
        run = simulate(rig, controller, reference, plant=plant, options=SimulationOptions(
            duration_s=duration_s, noise=True, quantise=True, seed=0,
            initial_state=initial_state))
    except SimulationDiverged as exc:
        return ValidationPrediction(None, str(exc))
    m, v = model_run.metrics, run.metrics
    ratio = v.steady_state_peak_error_V / max(m.steady_state_peak_error_V, 1e-12)
    richest = DesignModel.richest(rig, controller.mode, controller.specimen)
    hints = ValidationHints(richer_model=None if controller.model == richest else richest.name,
                            integral=not controller.integral,
                            identify_rig=not rig.standard_errors)
    return ValidationPrediction(run, None, ratio, hints)


@dataclass(frozen=True)
class TuningResult:
    """An optimised design, re-checked and re-simulated. Never built from a failed solve.

    ``controller``: the tuned controller; ``resimulation``: the simulator's run over the
    NLP horizon; ``prediction``: the design model's run over ``prediction_duration_s``
    (the re-simulation itself unless a longer one was asked); ``validation``: the run on
    the validation plant (None unless asked); ``monte_carlo``: the prediction's range on
    it (None unless asked); ``margin``: the stability margin of every
    noise-free scenario, checked with ``margin_options``.
    """

    gains: tuple[float, ...]
    gain_names: tuple[str, ...]
    schedule: Schedule
    objective: float
    objective_start: float
    u_margin_V: dict[str, float]
    margin: dict[str, dict[str, Any]]
    status: str
    iterations: int
    evaluations: int
    rounds: int
    wall_time_s: float
    resimulation: SimulationResult
    scenarios: tuple[str, ...]
    solver: str
    controller: BacksteppingController = field(repr=False)
    prediction: SimulationResult = field(repr=False)
    prediction_duration_s: float
    margin_options: MarginOptions
    rig: Rig = field(repr=False)
    reference: Reference = field(repr=False)
    initial_state: tuple[float, ...] | None = None
    validation: ValidationPrediction | None = field(default=None, repr=False)
    monte_carlo: VerificationResult | None = field(default=None, repr=False)
    stats: dict[str, Any] = field(repr=False, default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The design file's ``tuning`` record."""
        return {
            "gains": dict(zip(self.gain_names, self.gains, strict=True)),
            "schedule": self.schedule.to_dict(),
            "objective_V2": self.objective,
            "objective_start_V2": self.objective_start,
            "u_margin_V": self.u_margin_V,
            "solver": self.solver,
            "status": self.status,
            "iterations": self.iterations,
            "evaluations": self.evaluations,
            "rounds": self.rounds,
            "wall_time_s": self.wall_time_s,
            "scenarios": list(self.scenarios),
            "stability_margin": self.margin,
            "resimulated": self.resimulation.metrics.to_dict(),
        }

    def stability_record(self) -> dict[str, Any]:
        """The design file's ``stability``: the margin's definition and every scenario's."""
        mo = self.margin_options
        return {"definition": mo.definition(), "gain_scale": mo.gain_scale,
                "extra_delay_samples": mo.extra_delay, "sigma_min_per_s": mo.sigma_min_per_s,
                "enabled": mo.enabled, "scenarios": self.margin}

    def slowest_margin(self) -> tuple[str, float] | None:
        """The scenario whose margin loop decays slowest, and its decay rate (1/s); None
        without a margin."""
        if not (self.margin_options.enabled and self.margin):
            return None
        name, m = min(self.margin.items(), key=lambda kv: kv[1]["decay_rate_per_s"] or -1e9)
        return name, m["decay_rate_per_s"]

    def startup_max_abs_u_V(self) -> float | None:
        """The largest command of the margin loops' start-ups (None unless every scenario
        has one: one that diverged has none)."""
        ups = [m.get("startup_max_abs_u_V") for m in self.margin.values()]
        vals = [float(u) for u in ups if isinstance(u, float)]
        return max(vals) if vals and len(vals) == len(ups) else None

    def _validation_record(self) -> dict[str, Any]:
        if self.validation is None:
            return {}
        if self.monte_carlo is None:
            return self.validation.to_dict()
        return {**self.validation.to_dict(), "monte_carlo": self.monte_carlo.to_dict()}

    def design(self, *, display_unit: str | None = None,
               provenance: dict[str, Any] | None = None) -> Design:
        """The design file: the tuned controller, its predictions, margin and record."""
        if self.initial_state is None:
            raise ValueError("initial_state: the design file needs the tune's initial state"
                             " (tune(..., initial_state=...))")
        x0 = tuple(float(v) for v in self.initial_state)
        return Design(
            rig=self.rig, controller=self.controller, reference=self.reference,
            initial_state=(x0[0], x0[1], x0[2], x0[3]), display_unit=display_unit,
            simulation_duration_s=self.prediction_duration_s,
            predicted=self.prediction.metrics.to_dict(),
            validation=self._validation_record(),
            stability=self.stability_record(), tuning=self.to_dict(),
            provenance=provenance or {})


def prediction_range(design: Design, draws: int,
                     progress: Callable[[str], None] | None = None) -> VerificationResult:
    """The design's Monte-Carlo on the validation plant (``verify``, every core, seed 0),
    as the prediction's range: ``draws`` draws of the design's duration, at most
    :data:`RANGE_MAX_DURATION_S` each."""
    if not (isinstance(draws, int) and 1 <= draws <= RANGE_MAX_DRAWS):
        raise ValueError(f"draws: expected 1 .. {RANGE_MAX_DRAWS}, got {draws!r}")
    duration = min(design.simulation_duration_s, RANGE_MAX_DURATION_S)
    if progress:
        first = (f", the first {duration:g} s of each"
                 if duration < design.simulation_duration_s else "")
        progress(f"Monte-Carlo range: {draws} draws on the validation plant{first},"
                 f" {available_cores()} core(s)")
    return verify(dataclasses.replace(design, simulation_duration_s=duration),
                  VerificationOptions(samples=draws, plant="validation", seed=0,
                                      duration_s=duration))
