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

The probability of an unstable draw is stated with a confidence: the one-sided
Clopper-Pearson upper bound on P(unstable) from the unstable count (with none in n
draws at 95 %, about 3/n: the rule of three). With ``max_unstable_probability`` set,
verification is sequential: it looks at 100, 200, 400, ... draws (up to ``samples``)
and stops at the first look whose bound decides (the upper bound below the target:
accepted; the lower bound above it: rejected); each of the L possible looks is judged at
confidence 1 - (1 - confidence) / L, so the decision holds at ``confidence`` overall
(Bonferroni over the looks).

Draws run in batches on ``jobs`` worker processes (default: every core available). Every
draw's parameters and noise seed are fixed by its index before any runs, and the
statistics are computed from all draws in index order, so the report is the same for the
same seed whatever the number of workers (the wall time aside).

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
>>> v = verify(d, VerificationOptions(samples=6, plant="model", jobs=1))
>>> v.samples, v.fraction_unstable, v.p95_peak_error_V > v.p50_peak_error_V
(6, 0.0, True)
>>> round(v.unstable_upper_bound, 3)  # none unstable in 6 draws: P(unstable) <= 0.393 at 95 %
0.393
"""

from __future__ import annotations

import ctypes
import dataclasses
import math
import multiprocessing
import os
import signal
import sys
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from backstep.design import Design
from backstep.plant import PlantModel
from backstep.rig import RIG_PARAMETERS, Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    default_plant,
    mode_validation_plant,
    simulate,
    volts_per_output_unit,
)
from backstep.specimen import ScaledSpecimen, SpecimenModel, least_loaded_position
from backstep.validation import ValidationSpecimen, validation_plant

__all__ = ["VerificationOptions", "VerificationResult", "verify", "DEFAULT_RELATIVE_SIGMA",
           "PlantKind", "available_cores", "clopper_pearson", "combine", "look_schedule",
           "verify_task", "MAX_BATCH"]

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
#: Work bound: worker processes.
MAX_JOBS = 256
#: Most draws handed to a worker at once (fewer when that balances the workers better).
MAX_BATCH = 100
#: The sequential rule's first look, in draws (then doubling).
FIRST_LOOK = 100


def available_cores() -> int:
    """The cores this process may run on (its CPU affinity, else the CPU count)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # pragma: no cover - not on Linux
        return max(1, os.cpu_count() or 1)


@dataclass(frozen=True)
class VerificationOptions:
    """How to verify: draws, plant, seed, the specimen's stiffness uncertainty, workers,
    and the statement on P(unstable).

    ``jobs`` is the number of worker processes (None: :func:`available_cores`; 1 runs in
    this process). ``confidence`` is that of the stated bound on P(unstable);
    ``max_unstable_probability`` turns on the sequential stopping rule (module doc).
    """

    samples: int = 1000
    plant: PlantKind = "validation"
    seed: int = 0
    specimen_sigma: float = 0.075
    duration_s: float | None = None
    jobs: int | None = None
    confidence: float = 0.95
    max_unstable_probability: float | None = None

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
        if self.jobs is not None and (isinstance(self.jobs, bool) or not isinstance(self.jobs, int)
                                      or not 1 <= self.jobs <= MAX_JOBS):
            raise ValueError(f"jobs: expected an integer 1..{MAX_JOBS} (or None: every core),"
                             f" got {self.jobs!r}")
        if not (isinstance(self.confidence, float | int) and not isinstance(self.confidence, bool)
                and 0.5 <= self.confidence < 1):
            raise ValueError(f"confidence: expected 0.5 <= confidence < 1, got"
                             f" {self.confidence!r}")
        p = self.max_unstable_probability
        if p is not None and not (isinstance(p, float | int) and not isinstance(p, bool)
                                  and 0 < p < 1):
            raise ValueError(f"max_unstable_probability: expected 0 < p < 1 (or None), got {p!r}")


@dataclass(frozen=True)
class VerificationResult:
    """The Monte-Carlo statistics (errors in displacement-sensor volts).

    ``samples`` is the number of draws run (fewer than asked when the sequential rule
    stopped early); ``peaks_V``, ``offsets_V`` (absolute static offset) and
    ``saturated`` are per draw, in draw order; ``unstable_upper_bound`` bounds P(unstable) at ``confidence``
    (``stopping`` says how); ``decision`` is the sequential rule's ("accepted",
    "rejected", "undecided"; "" without a target).
    """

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
    offsets_V: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0))
    saturated: np.ndarray = field(repr=False, default_factory=lambda: np.zeros(0, bool))
    unstable_draws: int = 0
    confidence: float = 0.95
    unstable_upper_bound: float = 1.0
    decision: str = ""
    stopping: str = ""
    jobs: int = 1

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
            "unstable_draws": self.unstable_draws, "confidence": self.confidence,
            "unstable_upper_bound": self.unstable_upper_bound, "decision": self.decision,
            "stopping": self.stopping,
            "uncertainty": self.uncertainty, "wall_time_s": self.wall_time_s, "jobs": self.jobs,
            "histogram": {"counts": hist.tolist(), "edges_V": edges.tolist()},
        }
        return {k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in out.items()}


def clopper_pearson(unstable: int, n: int, confidence: float) -> tuple[float, float]:
    """One-sided Clopper-Pearson bounds (lower, upper) on a probability, each holding
    at ``confidence``, from ``unstable`` of ``n`` draws.

    >>> lo, hi = clopper_pearson(0, 1000, 0.95)  # the rule of three: about 3 / n
    >>> lo, round(hi, 5)
    (0.0, 0.00299)
    """
    from scipy.special import betaincinv  # exact beta quantiles (scipy.stats is slow to import)

    if not (0 <= unstable <= n and n >= 1):
        raise ValueError(f"unstable: expected 0..n draws of n >= 1, got {unstable} of {n}")
    lower = 0.0 if unstable == 0 else float(betaincinv(unstable, n - unstable + 1, 1 - confidence))
    upper = 1.0 if unstable == n else float(betaincinv(unstable + 1, n - unstable, confidence))
    return lower, upper


def look_schedule(samples: int, sequential: bool) -> list[int]:
    """Draw counts at which the stopping rule looks: 100, 200, 400, ... then ``samples``
    (one look at ``samples`` when not sequential).

    >>> look_schedule(1000, True), look_schedule(1000, False)
    ([100, 200, 400, 800, 1000], [1000])
    """
    looks = []
    if sequential:
        n = FIRST_LOOK
        while n < samples:
            looks.append(n)
            n *= 2
    return [*looks, samples]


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


@dataclass(frozen=True)
class _Draws:
    """Everything one draw needs, fixed by its index before any draw runs."""

    design: Design
    plants: dict[float, PlantModel]
    duration_s: float
    level: np.ndarray  # specimen level of each draw
    parameters: np.ndarray  # (draws, plant parameters)
    noise_seeds: np.ndarray
    cyclic: Any = None  # a cyclic compensator run in every draw (backstep.cyclic)

    def run(self, i: int, check_feasibility: bool = False) -> tuple[float, float, bool]:
        """Draw ``i``: (steady-state peak error V, |static offset| V, saturated); an
        unstable draw has infinite peak and offset."""
        d = self.design
        rig = d.rig
        opts = SimulationOptions(duration_s=self.duration_s, noise=True, quantise=True,
                                 seed=int(self.noise_seeds[i]), initial_state=d.initial_state,
                                 check_feasibility=check_feasibility)
        try:
            res = simulate(rig, d.controller, d.reference, plant=self.plants[float(self.level[i])],
                           options=opts, plant_parameters=self.parameters[i],
                           cyclic=self.cyclic)
        except SimulationDiverged:
            return math.inf, math.inf, False
        m = res.metrics
        span_V = d.reference.span_m * volts_per_output_unit(rig, d.controller.mode)
        # A loop that no longer tracks (a bounded limit cycle) counts as unstable too.
        if not m.steady_state_peak_error_V <= span_V:
            return math.inf, math.inf, False
        window = res.t >= res.t[-1] - m.window_s
        return (m.steady_state_peak_error_V, abs(m.static_offset_V),
                bool(np.any(np.abs(res.u_cmd[window]) > rig.limits.u_max_V)))

    def run_batch(self, indices: np.ndarray) -> np.ndarray:
        """Draws ``indices``: rows (peak, offset, saturated) in their order."""
        return np.array([self.run(int(i)) for i in indices], float).reshape(-1, 3)


def _build_draws(design: Design, options: VerificationOptions, cyclic: Any = None
                 ) -> tuple[_Draws, dict[str, np.ndarray], str]:
    rig = design.rig
    rng = np.random.default_rng(options.seed)  # parameter draws
    n = options.samples
    noise_seeds = np.random.default_rng([options.seed, 1]).integers(2**31, size=n)
    spec = design.specimen
    # Where the drawn stiffness agrees with the model: the middle of the fit for
    # displacement control, the least-loaded point for force and strain control (as the
    # tuner's specimen scenarios: the test's force levels stay where the fit puts them).
    pivot = (0.5 * sum(spec.valid_range_m) if design.controller.mode.kind == "displacement"
             else least_loaded_position(spec))
    levels = [-1.0, 0.0, 1.0] if options.specimen_sigma > 0 else [0.0]
    plants = {lv: _plant(design, options.plant,
                         spec if lv == 0 else ScaledSpecimen(valid_range_m=spec.valid_range_m,
                                                             base=spec, pivot_m=pivot,
                                                             scale=1 + lv * options.specimen_sigma))
              for lv in levels}
    rel, source = _sigmas(rig, plants[0.0].parameter_names)
    factors = {k: np.ones(n) for k in rel}
    level_of = np.asarray(levels)[np.arange(n) % len(levels)]
    for name, sig in rel.items():
        factors[name] = np.exp(sig * rng.standard_normal(n) - 0.5 * sig**2) \
            if not rig.standard_errors else np.maximum(1 + sig * rng.standard_normal(n), 0.05)
    params = np.empty((n, plants[0.0].parameters.size))
    for lv, plant in plants.items():
        rows = level_of == lv
        pp = np.tile(plant.parameters, (int(rows.sum()), 1))
        for name, f in factors.items():
            pp[:, plant.parameter_names.index(name)] *= f[rows]
        params[rows] = pp
    draws = _Draws(design, plants, options.duration_s or design.simulation_duration_s, level_of,
                   params, noise_seeds, cyclic)
    return draws, {**factors, "specimen_level": level_of}, source


_WORKER: dict[str, _Draws] = {}  # the draws of the pool this process serves (a worker's own)


def _worker_init(draws: _Draws | dict[str, Any], parent: int) -> None:
    """A worker's set-up: the draws inherited (fork), or rebuilt from the design file's
    dict and the options (spawn); the compiled steps are then built at most once here."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent handles Ctrl-C ...
    for sig in (signal.SIGTERM, getattr(signal, "SIGHUP", None)):
        if sig is not None:  # ... and stops the workers; they keep no handler of its
            signal.signal(sig, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        # A parent killed outright (SIGKILL, an unhandled SIGTERM) takes its workers with
        # it, instead of leaving them to finish a batch and fail on the closed pipe.
        try:
            ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)  # PR_SET_PDEATHSIG
        except (OSError, AttributeError):  # pragma: no cover - no prctl
            pass
        if os.getppid() != parent:  # the parent died before the line above
            os._exit(1)
    if isinstance(draws, dict):
        from backstep.design import design_from_dict

        draws = _build_draws(design_from_dict(draws["design"]),
                             VerificationOptions(**draws["options"]), draws.get("cyclic"))[0]
    _WORKER["draws"] = draws


def _worker_batch(job: tuple[int, np.ndarray]) -> tuple[int, np.ndarray]:
    return job[0], _WORKER["draws"].run_batch(job[1])


def _batches(indices: np.ndarray, jobs: int) -> list[np.ndarray]:
    """Consecutive batches, about four per worker, at most MAX_BATCH draws each."""
    size = max(1, min(MAX_BATCH, math.ceil(indices.size / (4 * jobs))))
    return [indices[k:k + size] for k in range(0, indices.size, size)]


class _Runner:
    """Runs batches of draws in this process (one job) or on a pool of workers."""

    def __init__(self, draws: _Draws, options: VerificationOptions, jobs: int):
        self.draws, self.jobs = draws, jobs
        self.pool: Any = None
        if jobs > 1:
            ctx: Any
            payload: _Draws | dict[str, Any]
            if "fork" in multiprocessing.get_all_start_methods():  # inherit the compiled steps
                ctx, payload = multiprocessing.get_context("fork"), draws
            else:  # pragma: no cover - not on Linux
                ctx = multiprocessing.get_context("spawn")
                payload = {"design": draws.design.to_dict(),
                           "options": dataclasses.asdict(options), "cyclic": draws.cyclic}
            self.pool = ctx.Pool(jobs, initializer=_worker_init,
                                 initargs=(payload, os.getpid()))

    def run(self, indices: np.ndarray, done: Callable[[int], None]) -> np.ndarray:
        """Rows (peak, offset, saturated) of ``indices``, in their order; ``done(k)``
        after each batch of k draws."""
        out = np.empty((indices.size, 3))
        batches = _batches(indices, self.jobs)
        results = (map(_batch_here, [(k, b, self.draws) for k, b in enumerate(batches)])
                   if self.pool is None else
                   self.pool.imap_unordered(_worker_batch, list(enumerate(batches))))
        for k, rows in results:
            out[np.searchsorted(indices, batches[k])] = rows
            done(batches[k].size)
        return out

    def close(self, failed: bool) -> None:
        """Stop the workers: at once after an error or an interrupt, else when idle."""
        if self.pool is not None:
            if failed:
                self.pool.terminate()
            else:
                self.pool.close()
            self.pool.join()


def _batch_here(job: tuple[int, np.ndarray, _Draws]) -> tuple[int, np.ndarray]:
    return job[0], job[2].run_batch(job[1])


def verify(design: Design, options: VerificationOptions | None = None, *,
           progress: Callable[[int, int], None] | None = None,
           cyclic: Any = None) -> VerificationResult:
    """Monte-Carlo over the parameter uncertainty and noise seeds (see the module doc).

    ``progress(done, samples)`` is called as batches of draws finish. ``cyclic``: a
    :func:`backstep.cyclic.cyclic_compensator` for the design, run in every draw (the
    parameter errors drawn while it corrects the reference).
    """
    if not isinstance(design, Design):
        raise TypeError(f"design: expected a Design, got {type(design).__name__}")
    options = options or VerificationOptions()
    if not isinstance(options, VerificationOptions):
        raise TypeError(f"options: expected VerificationOptions, got {type(options).__name__}")
    t0 = time.perf_counter()
    draws, recorded, source = _build_draws(design, options, cyclic)
    n = options.samples
    sequential = options.max_unstable_probability is not None
    looks = look_schedule(n, sequential)
    # Each look is judged at 1 - alpha / L: the decision holds at `confidence` overall.
    alpha = (1 - options.confidence) / len(looks)
    rows = np.full((n, 3), np.nan)
    count = 0

    def done(k: int) -> None:
        nonlocal count
        count += k
        if progress is not None:
            progress(count, n)

    # The first draw of each specimen level runs here: the reference's feasibility is
    # checked once and every plant's compiled step is built before the workers start.
    first = sorted({int(np.argmax(draws.level == lv)) for lv in draws.plants})
    jobs = min(options.jobs or available_cores(), max(1, n - len(first)))
    for j, i in enumerate(first):
        rows[i] = draws.run(i, check_feasibility=j == 0)
        done(1)
    decision, stopped = "", n
    runner = _Runner(draws, options, jobs) if n > len(first) else None
    failed = True
    try:
        start = 0
        for look in looks:
            todo = np.setdiff1d(np.arange(start, look), first)
            if todo.size:
                assert runner is not None
                rows[todo] = runner.run(todo, done)
            start = look
            if sequential:
                assert options.max_unstable_probability is not None
                k = int(np.sum(~np.isfinite(rows[:look, 0])))
                lower, upper = clopper_pearson(k, look, 1 - alpha)
                if upper < options.max_unstable_probability:
                    decision, stopped = "accepted", look
                    break
                if lower > options.max_unstable_probability:
                    decision, stopped = "rejected", look
                    break
        else:
            decision = "undecided" if sequential else ""
        failed = False
    finally:
        if runner is not None:
            runner.close(failed)
    rows = rows[:stopped]
    unstable = int(np.sum(~np.isfinite(rows[:, 0])))
    if sequential:
        stopping = (f"sequential: target P(unstable) < {options.max_unstable_probability:g} at"
                    f" {100 * options.confidence:g} %: {decision} after {stopped} draws (looks"
                    f" at {', '.join(str(v) for v in looks)} draws, each at"
                    f" {100 * (1 - alpha):.4g} %: Bonferroni over {len(looks)} looks)")
    else:
        stopping = (f"fixed: {stopped} draws; one-sided Clopper-Pearson bound at"
                    f" {100 * options.confidence:g} %")
    return _summary(
        rows[:, 0], rows[:, 1], rows[:, 2] > 0.5, {k: v[:stopped] for k, v in recorded.items()},
        plant=draws.plants[0.0].name,
        uncertainty=f"{source}; specimen stiffness +-{100 * options.specimen_sigma:g} % (1 sigma,"
                    f" 3 levels); a noise seed per draw",
        wall_time_s=time.perf_counter() - t0, confidence=options.confidence,
        unstable_upper_bound=clopper_pearson(unstable, stopped, 1 - alpha)[1],
        decision=decision, stopping=stopping, jobs=jobs)


def _summary(peaks: np.ndarray, offsets: np.ndarray, saturated: np.ndarray,
             draws: dict[str, np.ndarray], *, plant: str, uncertainty: str, wall_time_s: float,
             confidence: float, unstable_upper_bound: float, decision: str, stopping: str,
             jobs: int) -> VerificationResult:
    """The statistics of the draws (unstable ones have infinite peak and offset)."""
    stable = np.isfinite(peaks)
    fin = peaks[stable]
    n = peaks.size
    return VerificationResult(
        samples=n, plant=plant,
        p50_peak_error_V=float(np.percentile(fin, 50)) if fin.size else math.inf,
        p95_peak_error_V=float(np.percentile(fin, 95)) if fin.size else math.inf,
        worst_peak_error_V=float(np.max(peaks)),
        p95_abs_offset_V=float(np.percentile(offsets[stable], 95)) if fin.size else math.inf,
        fraction_unstable=float(np.sum(~stable)) / n,
        fraction_saturated=float(np.mean(saturated)),
        uncertainty=uncertainty, wall_time_s=wall_time_s,
        peaks_V=peaks.copy(), draws=draws, offsets_V=offsets.copy(),
        saturated=np.asarray(saturated, bool).copy(),
        unstable_draws=int(np.sum(~stable)), confidence=confidence,
        unstable_upper_bound=unstable_upper_bound, decision=decision, stopping=stopping,
        jobs=jobs)


def verify_task(design: dict[str, Any], options: dict[str, Any]) -> VerificationResult:
    """One task of a distributed campaign: ``verify`` of a design given as its design-file
    dict (``Design.to_dict()``) with options given as a dict (``jobs`` forced to 1: the
    engine supplies the parallelism). Picklable, for Ray, Dask or a process pool; a
    long-lived worker process builds each plant's compiled step once and reuses it for
    every later task of the same design. Give every task its own ``seed`` and merge the
    results with :func:`combine` (``docs/verification.md``)."""
    from backstep.design import design_from_dict

    return verify(design_from_dict(design), VerificationOptions(**{**options, "jobs": 1}))


def combine(results: Sequence[VerificationResult], confidence: float = 0.95
            ) -> VerificationResult:
    """One result from the batches of a campaign (say, one ``verify`` per task of a
    distributed run, each with its own seed): statistics over every draw, in the order
    given, and the Clopper-Pearson bound on P(unstable) at ``confidence`` over all of them.

    The batches must be of the same design, plant and uncertainty (checked on the plant
    and the uncertainty's description). ``wall_time_s`` is the sum of the batches'
    (CPU-side work, not the campaign's elapsed time); ``jobs`` the number of batches.

    >>> import numpy as np
    >>> part = VerificationResult(3, "p", 1.0, 2.0, 2.0, 0.1, 0.0, 0.0, "u", 0.5,
    ...                           peaks_V=np.array([1.0, 2.0, 1.5]),
    ...                           offsets_V=np.array([0.1, 0.1, 0.1]),
    ...                           saturated=np.zeros(3, bool))
    >>> both = combine([part, part])
    >>> both.samples, both.p50_peak_error_V, round(both.unstable_upper_bound, 3)
    (6, 1.5, 0.393)
    """
    results = list(results)
    if not results or not all(isinstance(r, VerificationResult) for r in results):
        raise TypeError("results: expected a non-empty sequence of VerificationResult")
    first = results[0]
    for r in results[1:]:
        if (r.plant, r.uncertainty) != (first.plant, first.uncertainty):
            raise ValueError(f"results: batches of different plants or uncertainty ({first.plant!r}"
                             f" / {r.plant!r}): expected one campaign")
    for r in results:
        if r.offsets_V.shape != r.peaks_V.shape or r.saturated.shape != r.peaks_V.shape:
            raise ValueError("results: each batch needs its per-draw offsets_V and saturated")
    peaks = np.concatenate([r.peaks_V for r in results])
    keys = set.intersection(*(set(r.draws) for r in results))
    unstable = int(np.sum(~np.isfinite(peaks)))
    return _summary(
        peaks, np.concatenate([r.offsets_V for r in results]),
        np.concatenate([r.saturated for r in results]),
        {k: np.concatenate([r.draws[k] for r in results]) for k in sorted(keys)},
        plant=first.plant, uncertainty=first.uncertainty,
        wall_time_s=sum(r.wall_time_s for r in results), confidence=confidence,
        unstable_upper_bound=clopper_pearson(unstable, peaks.size, confidence)[1], decision="",
        stopping=(f"combined: {len(results)} batches, {peaks.size} draws; one-sided"
                  f" Clopper-Pearson bound at {100 * confidence:g} %"),
        jobs=len(results))
