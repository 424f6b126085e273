"""Monte-Carlo verification of a design before it runs on the rig.

Each draw runs the design on a plant (the two-chamber validation plant by default) whose
parameters are drawn from their uncertainty, with its own sensor-noise realisation:

* with identified standard errors in the rig (``Rig.standard_errors``), each parameter
  that has one is drawn from N(value, sigma^2) (truncated to stay positive);
* otherwise from the default relative uncertainties of :data:`DEFAULT_RELATIVE_SIGMA`
  (1 sigma, log-normal): what a rig's data sheet and a hand identification leave;
* the specimen's stiffness about its model, at three levels (-1, 0, +1 sigma of
  ``specimen_sigma``), one third of the draws each (each level is a plant of its own).

It reports the steady-state peak error's median, 95th percentile and worst, the static
offset, the fraction of draws that are unstable (diverged, or lost the reference: a
steady-state peak error above the reference's own span), and the fraction in which the
command saturated in the steady-state window. All draws are bounded (the simulator's
envelope check; a diverging draw stops early and counts as unstable).

Examples
--------
>>> from backstep.controller import BacksteppingController
>>> from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> from backstep.design import Design
>>> rig = paper_rig()
>>> d = Design(rig, BacksteppingController(paper_case(1, rig), PAPER_GAINS, PAPER_SCHEDULE),
...            paper_reference(rig), paper_initial_state(rig), simulation_duration_s=0.3)
>>> v = verify(d, VerificationOptions(samples=6, plant="model"))
>>> v.samples, v.fraction_unstable, v.p95_peak_error_V > v.p50_peak_error_V
(6, 0.0, True)
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from backstep.design import Design
from backstep.rig import RIG_PARAMETERS, Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    default_plant,
    mode_validation_plant,
    simulate,
    volts_per_output_unit,
)
from backstep.specimen import ScaledSpecimen, SpecimenModel
from backstep.validation import PlantModel, ValidationSpecimen, validation_plant

__all__ = ["VerificationOptions", "VerificationResult", "verify", "DEFAULT_RELATIVE_SIGMA",
           "PlantKind"]

PlantKind = Literal["validation", "load-pressure", "model"]

#: Relative 1-sigma uncertainty of each rig parameter when the rig has no standard errors.
DEFAULT_RELATIVE_SIGMA: dict[str, float] = {
    "mass_kg": 0.05,
    "damping_N_s_per_m": 0.2,
    "area_m2": 0.01,
    "total_volume_m3": 0.05,
    "bulk_modulus_Pa": 0.1,
    "flow_gain_m3_per_s": 0.03,
    "valve_time_constant_s": 0.1,
    "valve_gain_per_V": 0.02,
    "supply_pressure_Pa": 0.05,
    "leakage_m3_per_s_Pa": 0.3,
    "coulomb_friction_N": 0.3,
    "valve_natural_frequency_Hz": 0.1,
    "valve_damping_ratio": 0.1,
}

#: Work bound: draws per run.
MAX_SAMPLES = 100_000


@dataclass(frozen=True)
class VerificationOptions:
    """How to verify: draws, plant, seed, the specimen's stiffness uncertainty."""

    samples: int = 1000
    plant: PlantKind = "validation"
    seed: int = 0
    specimen_sigma: float = 0.075
    duration_s: float | None = None

    def __post_init__(self) -> None:
        if isinstance(self.samples, bool) or not isinstance(self.samples, int) or not (
                1 <= self.samples <= MAX_SAMPLES):
            raise ValueError(f"samples: expected an integer 1..{MAX_SAMPLES}, got {self.samples!r}")
        if self.plant not in ("validation", "load-pressure", "model"):
            raise ValueError(f"plant: expected validation, load-pressure or model, got"
                             f" {self.plant!r}")
        if not (isinstance(self.seed, int) and self.seed >= 0):
            raise ValueError(f"seed: expected a non-negative integer, got {self.seed!r}")
        if not (math.isfinite(self.specimen_sigma) and 0 <= self.specimen_sigma < 0.5):
            raise ValueError(f"specimen_sigma: expected 0 <= sigma < 0.5, got"
                             f" {self.specimen_sigma!r}")
        if self.duration_s is not None and not (math.isfinite(self.duration_s)
                                                and 0.05 <= self.duration_s <= 10):
            raise ValueError(f"duration_s: expected 0.05 .. 10 s, got {self.duration_s!r}")


@dataclass(frozen=True)
class VerificationResult:
    """The Monte-Carlo statistics (errors in displacement-sensor volts)."""

    samples: int
    plant: str
    p50_peak_error_V: float
    p95_peak_error_V: float
    worst_peak_error_V: float
    p95_abs_offset_V: float
    fraction_unstable: float
    fraction_saturated: float
    uncertainty: str
    wall_time_s: float
    peaks_V: np.ndarray = field(repr=False)
    draws: dict[str, np.ndarray] = field(repr=False, default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready (an infinite statistic, from unstable draws, is written as null)."""
        finite = self.peaks_V[np.isfinite(self.peaks_V)]
        hist, edges = (np.histogram(finite, bins=20) if finite.size else (np.zeros(0), np.zeros(0)))
        out = {
            "samples": self.samples, "plant": self.plant,
            "p50_peak_error_V": self.p50_peak_error_V, "p95_peak_error_V": self.p95_peak_error_V,
            "worst_peak_error_V": self.worst_peak_error_V,
            "p95_abs_offset_V": self.p95_abs_offset_V,
            "fraction_unstable": self.fraction_unstable,
            "fraction_saturated": self.fraction_saturated,
            "uncertainty": self.uncertainty, "wall_time_s": self.wall_time_s,
            "histogram": {"counts": hist.tolist(), "edges_V": edges.tolist()},
        }
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in out.items()}


def _sigmas(rig: Rig, names: tuple[str, ...]) -> tuple[dict[str, float], str]:
    """Relative 1-sigma of each of the plant's parameters that has one."""
    values = {n: rig.value(n) for n in names if n in RIG_PARAMETERS}
    if rig.standard_errors:
        rel = {n: rig.standard_errors[n] / abs(v) for n, v in values.items()
               if v and n in rig.standard_errors}
        return rel, "the rig's identified standard errors"
    rel = {n: DEFAULT_RELATIVE_SIGMA[n] for n, v in values.items()
           if v and n in DEFAULT_RELATIVE_SIGMA}
    return rel, "default relative uncertainties (no standard errors in the rig)"


def _plant(design: Design, kind: PlantKind, specimen: SpecimenModel) -> PlantModel:
    if kind == "model":
        return default_plant(design.rig, dataclasses.replace(design.controller,
                                                             specimen=specimen))
    if design.controller.mode.kind != "displacement":
        return mode_validation_plant(design.rig, design.controller, specimen,
                                     "two-chamber" if kind == "validation" else "load-pressure")
    return validation_plant(design.rig, ValidationSpecimen(backbone=specimen),
                            variant="two-chamber" if kind == "validation" else "load-pressure")


def verify(design: Design, options: VerificationOptions | None = None, *,
           progress: Callable[[int, int], None] | None = None) -> VerificationResult:
    """Monte-Carlo over the parameter uncertainty and noise seeds (see the module doc)."""
    if not isinstance(design, Design):
        raise TypeError(f"design: expected a Design, got {type(design).__name__}")
    options = options or VerificationOptions()
    t0 = time.perf_counter()
    rig, ctrl = design.rig, design.controller
    rng = np.random.default_rng(options.seed)  # parameter draws
    noise_seeds = np.random.default_rng([options.seed, 1]).integers(2**31, size=options.samples)
    spec = design.specimen
    pivot = 0.5 * sum(spec.valid_range_m)
    levels = [-1.0, 0.0, 1.0] if options.specimen_sigma > 0 else [0.0]
    plants = {lv: _plant(design, options.plant,
                         spec if lv == 0 else ScaledSpecimen(valid_range_m=spec.valid_range_m,
                                                             base=spec, pivot_m=pivot,
                                                             scale=1 + lv * options.specimen_sigma))
              for lv in levels}
    base = plants[0.0]
    rel, source = _sigmas(rig, base.parameter_names)
    duration = options.duration_s or design.simulation_duration_s
    n = options.samples
    peaks = np.full(n, np.inf)
    offsets = np.full(n, np.inf)
    saturated = np.zeros(n, bool)
    factors = {k: np.ones(n) for k in rel}
    level_of = np.asarray(levels)[np.arange(n) % len(levels)]
    for name, sig in rel.items():
        factors[name] = np.exp(sig * rng.standard_normal(n) - 0.5 * sig**2) \
            if not rig.standard_errors else np.maximum(1 + sig * rng.standard_normal(n), 0.05)
    check = True
    for i in range(n):
        plant = plants[float(level_of[i])]
        pp = plant.parameters.copy()
        for name, f in factors.items():
            pp[plant.parameter_names.index(name)] *= f[i]
        opts = SimulationOptions(duration_s=duration, noise=True, quantise=True,
                                 seed=int(noise_seeds[i]), initial_state=design.initial_state,
                                 check_feasibility=check)
        check = False  # the reference and the controller do not change between draws
        try:
            res = simulate(rig, ctrl, design.reference, plant=plant, options=opts,
                           plant_parameters=pp)
            m = res.metrics
            span_V = design.reference.span_m * volts_per_output_unit(rig, ctrl.mode)
            # A loop that no longer tracks (a bounded limit cycle) counts as unstable too.
            peaks[i] = m.steady_state_peak_error_V if m.steady_state_peak_error_V <= span_V \
                else np.inf
            offsets[i] = abs(m.static_offset_V)
            window = res.t >= res.t[-1] - m.window_s
            saturated[i] = bool(np.any(np.abs(res.u_cmd[window]) > rig.limits.u_max_V))
        except SimulationDiverged:
            pass  # counted as unstable (its peak stays infinite)
        if progress is not None:
            progress(i + 1, n)
    stable = np.isfinite(peaks)
    fin = peaks[stable]
    return VerificationResult(
        samples=n, plant=base.name,
        p50_peak_error_V=float(np.percentile(fin, 50)) if fin.size else math.inf,
        p95_peak_error_V=float(np.percentile(fin, 95)) if fin.size else math.inf,
        worst_peak_error_V=float(np.max(peaks)),
        p95_abs_offset_V=float(np.percentile(offsets[stable], 95)) if fin.size else math.inf,
        fraction_unstable=float(np.mean(~stable)),
        fraction_saturated=float(np.mean(saturated)),
        uncertainty=f"{source}; specimen stiffness +-{100 * options.specimen_sigma:g} % (1 sigma,"
                    f" 3 levels); a noise seed per draw",
        wall_time_s=time.perf_counter() - t0,
        peaks_V=peaks,
        draws={**factors, "specimen_level": level_of},
    )
