"""The tuning NLP for a controller structure: variables, terms, objective and constraints.

Single shooting through the sampled-data closed loop of :mod:`backstep.simulation` (the
same step the simulator compiles, saturation left out so that the rollout is smooth),
for any controller structure (:mod:`backstep.controller`):

* variables ``theta = (ln(C_i / 1000 1/s), rho0_i, T_r / 10 ms)`` for the structure's n
  gains (C0 first with integral action), all O(1) (:class:`tuning.sensitivity.ThetaMap`
  decodes them; :meth:`TuningProblem.encode` and :meth:`TuningProblem.decode` are the
  only translation between theta and gains and schedule); bounds C_i in [C_min, C_max]
  (C_max = 2 pi fs / 10 by default: the stability-margin constraint, not the bound,
  keeps the gains away from instability), rho0 in [0.05, 1], T_r in [1, 100] ms;
* objective: the scenario-weighted mean squared tracking error (displacement volts)
  over the steady-state window (the final 5 reference periods) plus a tenth of it over
  the transient, relative to its value at the start;
* constraints, each aggregated over the horizon and re-checked exactly afterwards
  (:mod:`tuning.checks`):

  - every scenario's command stays within ``u_margin`` of the limit at every sample
    (a Kreisselmeier-Steinhauser bound of ``max_k (u_k/u_max)^2``,
    :mod:`tuning.sensitivity`, logarithmic beyond the limit, :func:`_limit`);
  - the **stability margin** (:mod:`backstep.stability`): in the margin loop (every
    gain x 1.25, one more sample of computation delay) of the scenarios listed in
    :class:`tuning.options.MarginOptions`, deviations from the steady-state orbit decay
    at least at sigma_min (20 1/s), and the command stays within the limit. The
    gradient of the decay rate is exact (:mod:`tuning.margin`);
* scenarios (robust by default, :func:`tuning.scenarios.robust_scenarios`): plant
  parameters, a specimen-model mismatch, a second-order valve, a computation delay, a
  sensor-noise realisation, a valve null bias, the orifice flow path: each a rollout of
  the same compiled code with other numbers, or of a sibling structure.

Each term of the problem is a :class:`TermSpec` (what runs, and how it counts: a
scenario's tracking and limit, a margin loop, a margin loop's start-up) built into a
:class:`Term` (its initial state and compiled rollout). Gradients are exact (forward
sensitivities carried through the compiled step, one pass per term).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import os
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep.compile import (
    DEFAULT_FLAGS,
    LoopSpec,
    MapSpec,
    cache_dir,
    compile_many,
    is_loop_compiled,
)
from backstep.controller import BacksteppingController, Schedule
from backstep.law import reference_state
from backstep.models import DesignModel, design_plant, second_order_valve_plant
from backstep.plant import PlantModel
from backstep.reference import Reference
from backstep.rig import Rig
from backstep.simulation import (
    controlled_mode,
    default_plant,
    rest_position,
    simulation_loop_spec,
    steady_state_window_s,
    volts_per_output_unit,
)
from backstep.specimen import ScaledSpecimen, SpecimenModel, least_loaded_position
from backstep.stability import floquet_builds, state_scale
from tuning.margin import MARGIN_FLAGS, MarginValue, margin_loop_steps, margin_value
from tuning.options import MarginOptions, TuningFailed, TuningOptions
from tuning.scenarios import Scenario, robust_scenarios
from tuning.sensitivity import (
    FLAGS,
    LOOP_CARRY,
    LOOP_SEQUENCES,
    PaddedInputs,
    RolloutValue,
    SensitivityRollout,
    ThetaMap,
    loop_step,
    rollout_for,
)

__all__ = ["TermKind", "TermSpec", "Term", "Evaluation", "CheckRun", "TuningProblem",
           "build_problem", "scenario_plant", "margin_delay", "STARTUP", "DIVERGED_KS"]

#: A rollout whose KS input bound exceeds this ((u/u_max)^2, i.e. |u| > 1e10 u_max) has
#: diverged: the NLP sees it as NaN (IPOPT then shortens its step).
DIVERGED_KS = 1e20

#: Label prefix of the margin's start-up terms (limit only, no objective).
STARTUP = "margin start-up:"

#: rho0 at or above this everywhere is no reduction schedule (:meth:`TuningProblem.decode`).
NO_REDUCTION = 1.0 - 1e-9

#: What a term is: a scenario (its tracking error and its limit), a margin loop (its
#: limit on the orbit and its decay rate), or a margin loop's start-up (a limit only).
TermKind = Literal["scenario", "margin", "startup"]


def _pivot_m(spec: SpecimenModel, pivot: str) -> float:
    """Where :attr:`Scenario.specimen_pivot` puts the point a scaled specimen keeps (m)."""
    lo, hi = spec.valid_range_m
    return least_loaded_position(spec) if pivot == "least-loaded" else 0.5 * (lo + hi)


def _scaled_specimen(spec: SpecimenModel, scale: float, pivot: str = "middle") -> SpecimenModel:
    """``spec`` with its stiffness x ``scale`` about :attr:`Scenario.specimen_pivot`."""
    if scale == 1.0:
        return spec
    return ScaledSpecimen(valid_range_m=spec.valid_range_m, base=spec, scale=scale,
                          pivot_m=_pivot_m(spec, pivot))


def scenario_plant(rig: Rig, controller: BacksteppingController, sc: Scenario) -> PlantModel:
    """The plant a scenario runs: the controller's design model, perturbed by name."""
    model = controller.model
    names = controller.structure.parameter_names  # the model's, then the mode's
    pp = controller.parameters(rig).copy()
    for name, factor in sc.parameter_scale.items():
        if name in names:
            pp[names.index(name)] *= factor
    strain = controller.mode.n_measured > 4  # pp then ends with the gauge length
    if sc.valve_damping_ratio is None:
        # The specimen's scale and pivot force as two more plant parameters: the scenarios
        # that scale the specimen share their compiled rollouts, margins and checks with
        # the nominal one (measured: a cold tune of the default structure compiled a
        # second margin loop, 6.5 s, for "specimen +15 % stiffer" alone); at scale 1 the
        # force is phi(x) to the bit.
        spec = controller.specimen
        pivot_force = float(spec.force_expr(ca.DM(_pivot_m(spec, sc.specimen_pivot))))
        return design_plant(rig, spec, model, np.r_[pp, sc.specimen_scale, pivot_force],
                            extensometer=strain, scaled_specimen=True)
    spec_sc = _scaled_specimen(controller.specimen, sc.specimen_scale, sc.specimen_pivot)
    return _second_order_plant(rig, spec_sc, model, tuple(pp.tolist()), sc.valve_damping_ratio,
                               strain)


@functools.lru_cache(maxsize=32)
def _second_order_plant(rig: Rig, specimen: SpecimenModel, model: DesignModel,
                        parameters: tuple[float, ...], damping_ratio: float, strain: bool
                        ) -> PlantModel:
    """The same arguments give the same plant object (as :func:`design_plant` does), so the
    compiled rollouts and loops keyed by it are reused by the next tune (measured: the
    default structure rebuilt three rollout graphs, and serialised them for the cache key,
    in every warm tune)."""
    return second_order_valve_plant(rig, specimen, model, np.asarray(parameters, float),
                                    damping_ratio, extensometer=strain)


def margin_delay(controller: BacksteppingController, sc: Scenario, mo: MarginOptions) -> int:
    """The margin loop's delay: ``extra_delay`` more samples than the controller is designed
    for. A scenario that models an unexpected delay already is that loop (its margin loop
    keeps the scenario's delay)."""
    return max(sc.delay_samples, controller.delay_samples + mo.extra_delay)


@dataclass(frozen=True, eq=False)
class TermSpec:
    """One term of the problem, before it is built: what runs and how it counts.

    ``noise``: the sensor noise realisation over the horizon (sensors, samples);
    ``gamma``: the loop's gain scale (1, or the margin's); ``weight``: the term's share of
    the objective (0 for a margin loop and a start-up: constraints only); ``key``: a
    start-up's loop, shared by the scenarios that run the same one.
    """

    label: str
    kind: TermKind
    scenario: Scenario
    plant: PlantModel
    controller: BacksteppingController
    noise: np.ndarray
    gamma: float = 1.0
    weight: float = 0.0
    key: tuple[Any, ...] | None = None

    @property
    def margin(self) -> bool:
        """A margin loop: judged on the orbit, at full gains, with its decay rate."""
        return self.kind == "margin"


@dataclass(frozen=True, eq=False)
class Term:
    """A built term: its spec, initial state, compiled rollout and samples."""

    spec: TermSpec
    z0: np.ndarray
    noise: np.ndarray  # the spec's, over the samples this term runs
    rollout: SensitivityRollout
    tmap: ThetaMap
    n: int  # samples this term runs (a start-up term: the transient only)

    @property
    def label(self) -> str:
        return self.spec.label

    @property
    def margin(self) -> bool:
        return self.spec.margin


@dataclass(frozen=True)
class Evaluation:
    """The NLP's functions at one theta: objective and constraints (scaled) and gradients."""

    f: float
    grad_f: np.ndarray
    g: np.ndarray
    jac_g: np.ndarray
    labels: tuple[str, ...]
    raw: dict[str, Any]

    @property
    def finite(self) -> bool:
        """Objective, constraints and their gradients all finite (a point a solver can use)."""
        return bool(np.isfinite(self.f) and np.all(np.isfinite(self.g))
                    and np.all(np.isfinite(self.jac_g)))


@dataclass(frozen=True)
class CheckRun:
    """One scenario's exact re-check (:meth:`TuningProblem.check_runs`): its plant, the
    controller with the scenario's delay, and the margin loop's extra delay (None: no margin
    check)."""

    scenario: Scenario
    plant: PlantModel
    controller: BacksteppingController
    margin_extra_delay: int | None


def _limit(ks: float, bound: float) -> tuple[float, float]:
    """The input-limit constraint from the rollout's aggregate KS of ``(u/u_max)^2`` (> 0):
    ``KS / bound - 1`` up to the limit and ``ln(KS / bound)`` beyond it, and the factor
    that takes KS's gradient to the constraint's (NaN stays NaN).

    The feasible set and, where the limit holds, the values are those of
    ``KS / bound - 1 <= 0``; the two forms meet at the limit with the same slope. Beyond it
    the constraint grows with the logarithm of the overshoot: a trial point whose margin loop
    runs away (|u| up to 1e10 u_max before the rollout counts as diverged) gives a finite
    constraint with a gradient that points back. With the linear form such a step left SLSQP
    a constraint of up to 1e20 it could not linearise: on the elastomer pad's force tune
    (bench_modes) it stopped ("positive directional derivative"), and IPOPT crept for 100
    iterations.
    """
    r = ks / bound
    if not r > 1.0:  # within the limit (or NaN)
        return r - 1.0, 1.0 / bound
    return math.log(r), 1.0 / ks


def tuning_threads() -> int:
    """How many threads evaluate the problem's terms (the compiled rollouts run without
    the GIL): ``BACKSTEP_TUNING_THREADS``, or every core of the machine."""
    text = os.environ.get("BACKSTEP_TUNING_THREADS", "")
    try:
        n = int(text) if text else (os.cpu_count() or 1)
    except ValueError:
        raise ValueError(f"BACKSTEP_TUNING_THREADS: expected a whole number of threads, got"
                         f" {text!r}") from None
    return max(1, n)


@functools.lru_cache(maxsize=4)
def _pool(n: int) -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(max_workers=n, thread_name_prefix="tuning")


def in_threads(fn: Callable[[Any], Any], items: list[Any],
               cost: Callable[[Any], float] | None = None) -> list[Any]:
    """``[fn(x) for x in items]``, on :func:`tuning_threads` threads (in order).

    ``cost``: an estimate of each item's time; the costliest start first (so that a
    long item does not start last and leave the other threads idle), the results stay
    in the items' order."""
    n = min(tuning_threads(), len(items))
    if n <= 1:
        return [fn(x) for x in items]
    pool = _pool(n)
    order = sorted(range(len(items)), key=lambda i: -cost(items[i])) if cost else \
        range(len(items))
    futures = {i: pool.submit(fn, items[i]) for i in order}
    return [futures[i].result() for i in range(len(items))]


def _term_cost(term: Term) -> float:
    """A term's relative time in an evaluation (measured on the default structure: a margin
    loop with its margin ~2.5x a scenario's rollout of as many samples)."""
    return term.n * (2.5 if term.margin else 1.0)


class TuningProblem:
    """The NLP for a controller structure: build once, evaluate at any theta.

    ``prebuild_checks``: compile what the exact re-checks of an optimum will run in the same
    gcc batch as the NLP (:meth:`_check_builds`; :func:`tuning.tune` asks for it).
    """

    def __init__(self, rig: Rig, controller: BacksteppingController, reference: Reference,
                 options: TuningOptions, *, initial_state: tuple[float, ...] | None = None,
                 progress: Callable[[str], None] | None = None, prebuild_checks: bool = False):
        if not isinstance(controller, BacksteppingController):
            raise TypeError(f"controller: expected a BacksteppingController, got"
                            f" {type(controller).__name__}")
        self.rig, self.controller, self.reference, self.options = rig, controller, reference, options
        self.initial_state = initial_state
        say = progress or (lambda _m: None)
        st = controller.structure
        ng = st.n_gains
        fs = rig.limits.sample_rate_Hz
        n = int(round(options.duration_s * fs))
        self.n_samples = n
        t = np.arange(n) / fs
        self.yr = reference.evaluate(t)[:st.n_ref]  # the output's derivatives the law reads
        # The metrics' window (final 5 periods) when it fits; for short horizons the final
        # 30 %, not the metrics' 20 %: at least a period of the paper's test at 0.15 s,
        # which the margin's decay estimate needs (20 % measured to stall the solvers).
        period = reference.period_s
        span = steady_state_window_s(reference, n / fs) if period and 5 * period <= 0.8 * n / fs \
            else 0.3 * n / fs
        self.window = t >= t[-1] + 1 / fs - span - 1e-12
        self.weights = np.where(self.window, 1.0, options.transient_weight) / max(
            int(self.window.sum()), 1)
        self.window_samples = np.nonzero(self.window)[0]
        self.C_max = options.C_max or 2 * math.pi * fs / 10
        schedule_start = options.schedule_start.resized(ng)
        self.tmap = ThetaMap(ng, options.tune_schedule,
                             tuple(float(v) for v in controller.schedule_vector()))
        # The margin loop is judged at full gains over the steady-state window: its
        # rollout runs without the reduction schedule, its limit counts in the window.
        self.margin_tmap = ThetaMap(ng, False, tuple([1.0] * ng + [0.0, 0.0]))
        self.scenarios = options.scenarios or robust_scenarios(rig, controller.model,
                                                               controller.mode)
        self.pc = controller.parameters(rig)
        C0 = np.clip(np.asarray(controller.gains, float), options.C_min, self.C_max)
        self.theta0 = self.tmap.encode(C0, schedule_start)
        self.lbx, self.ubx = self.tmap.bounds(options.C_min, self.C_max)
        if not options.tune_schedule:
            self.lbx[ng:] = self.ubx[ng:] = self.theta0[ng:]
        self.theta0 = np.clip(self.theta0, self.lbx, self.ubx)
        # The schedule's anchor (see TuningOptions.schedule_anchor): its start, fixed here.
        self.anchor = self.theta0[ng:].copy()
        self.terms: list[Term] = []
        self._padded: dict[tuple[int, int], PaddedInputs] = {}
        rng = np.random.default_rng(options.seed)
        total_w = sum(sc.weight for sc in self.scenarios)
        say(f"building the NLP: {len(self.scenarios)} scenario(s) x {n} samples,"
            f" {self.tmap.n_theta} variables ({', '.join(st.gain_names)}, schedule)")
        specs: list[TermSpec] = []
        for sc in self.scenarios:
            plant = scenario_plant(rig, controller, sc)
            ctrl = dataclasses.replace(controller, delay_samples=sc.delay_samples)
            noise = (plant.sensor_noise[:, None] * rng.standard_normal((plant.n_sensors, n))
                     if sc.noise else np.zeros((plant.n_sensors, n)))
            specs.append(TermSpec(sc.name, "scenario", sc, plant, ctrl, noise, gamma=1.0,
                                  weight=sc.weight / total_w))
        if options.margin.enabled:
            for name in options.margin.scenarios:
                specs += self._margin_specs(name)
            specs += self._startup_specs()
        self._precompile(specs, say, checks=prebuild_checks)
        for spec in specs:
            self.terms.append(self._term(spec))
        self._cache: tuple[bytes, Evaluation] | None = None
        self.evaluations = 0
        self.J0 = 1.0
        self.theta0 = self.mode_start(self.theta0, say)
        e0 = self.evaluate(self.theta0)
        self.J0 = e0.raw["J"] if math.isfinite(e0.raw["J"]) and e0.raw["J"] > 0 else 1.0
        self._cache = None

    def mode_start(self, theta: np.ndarray, say: Callable[[str], None]) -> np.ndarray:
        """The start: ``theta``, or in force and strain control with the default schedule
        start, the same gains without the reduction (rho0 = 1) if only that is finite;
        then :meth:`finite_start`.

        A force or strain loop starts at rest on its reference: reduced gains there can
        lose the specimen when its stiffness is off (measured on the forcetune branch,
        3a41602/789a291: the specimen scenarios diverge from rho0 0.3 on the 49 MN/m
        coupon and not from 1), and lowering rho0 further (:meth:`finite_start`) only
        makes that worse. Displacement control keeps its start (its numbers unchanged)."""
        ng = self.tmap.n_gains
        if (self.controller.mode.kind == "displacement" or not self.options.tune_schedule
                or self.options.schedule_start != TuningOptions().schedule_start):
            return self.finite_start(theta, say)
        if self.evaluate(theta).finite:
            return theta
        full = theta.copy()
        full[ng:2 * ng] = 1.0
        if self.evaluate(full).finite:
            say("  starting point without the reduction schedule (rho0 = 1): with it a"
                " scenario diverges")
            return full
        return self.finite_start(full, say)

    def finite_start(self, theta: np.ndarray, say: Callable[[str], None]) -> np.ndarray:
        """A starting point where every rollout stays finite (the solver needs one).

        A margin loop that diverges needs lower gains; a scenario that diverges during the
        start-up needs a deeper reduction schedule (rho0 lowered, where it is tuned), then
        lower gains too."""
        ng = self.tmap.n_gains
        theta = theta.copy()
        for attempt in range(24):
            ev = self.evaluate(theta)
            bad = [lab for lab, g, row in zip(ev.labels, ev.g, ev.jac_g, strict=True)
                   if not (np.isfinite(g) and np.all(np.isfinite(row)))]
            if ev.finite:
                if attempt:
                    C = self.tmap.numeric(theta)[0]
                    rho = (f", reduction schedule rho0 {theta[ng]:.2g}"
                           if self.options.tune_schedule else "")
                    say(f"  starting point moved to gains {', '.join(f'{c:.0f}' for c in C)}"
                        f" 1/s{rho}: the given one diverges in a margin loop or scenario")
                return theta
            margin_bad = any(lab.startswith("margin:") for lab in bad)
            # A margin loop's start-up diverging with its loop is the loop's (lower gains);
            # alone, it is the start-up's (a deeper schedule).
            startup_bad = any(lab.startswith(STARTUP) for lab in bad)
            start_bad = (not np.isfinite(ev.f) or (startup_bad and not margin_bad)
                         or any(not lab.startswith(("margin:", STARTUP)) for lab in bad))
            can_lower_rho = self.options.tune_schedule and theta[ng] > self.lbx[ng] + 1e-12
            if start_bad and can_lower_rho:
                theta[ng:2 * ng] = np.maximum(theta[ng:2 * ng] * 0.5, self.lbx[ng:2 * ng])
            if margin_bad or (start_bad and not can_lower_rho):
                theta[:ng] = np.maximum(theta[:ng] + math.log(0.8), self.lbx[:ng])
        raise TuningFailed(f"no starting point: with lower gains and a deeper reduction"
                           f" schedule these rollouts still diverge: {', '.join(bad)}")

    # ----------------------------------------------------------------- building
    def _term(self, spec: TermSpec) -> Term:
        plant, ctrl = spec.plant, spec.controller
        if spec.margin:
            # The margin concerns deviations from the orbit: start on it (the design
            # model's reference state at t = 0), not from rest far from it.
            xr, _ = reference_state(self.controller.law, self.yr[:, :1], self.pc)
            xp0 = plant.initial_state(xr[int(self.controller.integral):, 0])
        elif self.initial_state is None:
            xp0 = plant.rest_state(rest_position(self.controller, self.yr[:, 0], self.pc))
        else:
            xp0 = plant.initial_state(np.asarray(self.initial_state, dtype=float))
        y0 = plant.sensor_matrix @ np.asarray(plant.sensor_function()(xp0, plant.parameters)
                                              ).ravel()
        z0 = np.r_[xp0, ctrl.structure.initial_state(y0, self.yr[:, 0])]
        tmap = self.margin_tmap if spec.margin else self.tmap
        roll = rollout_for(plant, ctrl.structure, self.rig, tmap, store=spec.margin)
        n = self.n_samples
        if spec.kind == "startup":
            # The start-up: up to the steady-state window (where the margin loop's own term
            # holds the limit), and at least the longest reduction schedule the NLP allows
            # plus 20 ms; the exact re-check (tuning.checks) runs the whole horizon.
            fs = self.rig.limits.sample_rate_Hz
            n = min(n, max(int(self.window_samples[0]),
                           int(round((self.ubx[-1] * 0.01 + 0.02) * fs))))
        return Term(spec, z0, spec.noise[:, :n], roll, tmap, n)

    def labels(self) -> tuple[str, ...]:
        """The constraints' labels, in the order of ``Evaluation.g`` (from the latest
        evaluation; evaluated at the start if there is none)."""
        return (self._cache[1] if self._cache is not None else self.evaluate(self.theta0)).labels

    def margin_names(self) -> tuple[str, ...]:
        return tuple(t.spec.scenario.name for t in self.terms if t.margin)

    def _margin_specs(self, scenario_name: str) -> list[TermSpec]:
        """A scenario's margin loop: its decay on the orbit and its limit there."""
        sc = next((s for s in self.scenarios if s.name == scenario_name), None)
        if sc is None:
            return []
        mo = self.options.margin
        plant = scenario_plant(self.rig, self.controller, sc)
        ctrl = dataclasses.replace(self.controller, delay_samples=margin_delay(
            self.controller, sc, mo))
        for t in self.terms:
            if t.margin and t.spec.plant is plant and t.spec.controller == ctrl:
                return []  # the same loop as a margin loop already in the problem
        noise = np.zeros((plant.n_sensors, self.n_samples))
        return [TermSpec(f"margin: {sc.name}", "margin", sc, plant, ctrl, noise,
                         gamma=mo.gain_scale)]

    def _startup_specs(self, only: str | None = None) -> list[TermSpec]:
        """The margin loop's start-up: the limit from the initial state under the reduction
        schedule, gains x ``gain_scale``, the margin's delay (the margin is a property of the
        whole run, start-up included). A limit only, over the transient (see :meth:`_term`);
        scenarios that run the same loop share one term.

        At the start: the margin scenarios' and every noise-free scenario whose loop needs no
        rollout the NLP does not compile anyway (same plant structure, specimen and delay as
        a scenario's); the others join with their margin loop (:meth:`add_margin`, ``only``).
        """
        mo = self.options.margin

        def compiled_key(sc: Scenario, delay: int) -> tuple[Any, ...]:
            return (sc.specimen_scale, sc.specimen_pivot, sc.valve_damping_ratio, delay)

        have = {compiled_key(sc, sc.delay_samples) for sc in self.scenarios}
        specs: list[TermSpec] = []
        seen = {t.spec.key for t in self.terms if t.spec.key is not None}
        for sc in self.scenarios:
            if sc.noise or (only is not None and sc.name != only):
                continue
            delay = margin_delay(self.controller, sc, mo)
            if only is None and sc.name not in mo.scenarios and compiled_key(sc, delay) not in have:
                continue
            key = (tuple(sorted(sc.parameter_scale.items())), sc.specimen_scale, sc.specimen_pivot,
                   sc.valve_damping_ratio, sc.input_bias_V, delay)
            if key in seen:
                continue
            seen.add(key)
            plant = scenario_plant(self.rig, self.controller, sc)
            ctrl = dataclasses.replace(self.controller, delay_samples=delay)
            noise = np.zeros((plant.n_sensors, self.n_samples))
            specs.append(TermSpec(f"{STARTUP} {sc.name}", "startup", sc, plant, ctrl, noise,
                                  gamma=mo.gain_scale, key=key))
        return specs

    def _check_builds(self) -> tuple[list[LoopSpec], list[MapSpec]]:
        """What the exact re-checks of an optimum compile (:func:`tuning.checks.check_scenarios`
        and ``resimulate``: every scenario's run, its margin loop's run and Jacobians, the
        design model's run), at the simulator's flags: built in the NLP's batch, they fill
        the cores that its longest builds leave idle (measured: 3.2 s of serial gcc in the
        first check of the default structure's cold tune)."""
        loops: list[LoopSpec] = [simulation_loop_spec(
            self.rig, self.controller, default_plant(self.rig, self.controller))]
        maps: list[MapSpec] = []
        for run in self.check_runs(self.controller):
            loops.append(simulation_loop_spec(self.rig, run.controller, run.plant))
            if run.margin_extra_delay is None:
                continue
            more_loops, more_maps = floquet_builds(
                self.rig, run.controller, self.reference, run.plant,
                gain_scale=self.options.margin.gain_scale, extra_delay=run.margin_extra_delay,
                duration_s=self.options.duration_s)
            loops += more_loops
            maps += more_maps
        return loops, maps

    def check_runs(self, controller: BacksteppingController) -> list[CheckRun]:
        """What the exact re-checks run per scenario (:func:`tuning.checks.check_scenarios`,
        and :meth:`_check_builds`, which compiles it beforehand): ``controller`` with the
        scenario's delay on its plant and, but for a noise scenario (noise does not change the
        loop's stability), the margin loop's extra delay."""
        mo = self.options.margin
        return [CheckRun(sc, scenario_plant(self.rig, controller, sc),
                         dataclasses.replace(controller, delay_samples=sc.delay_samples),
                         None if sc.noise else margin_delay(controller, sc, mo) - sc.delay_samples)
                for sc in self.scenarios]

    def _precompile(self, specs: list[TermSpec], say: Callable[[str], None],
                    checks: bool = False) -> None:
        """Build every rollout's graph, then compile them all at once (gcc in parallel);
        ``checks``: with what the re-checks will compile (:meth:`_check_builds`)."""
        loops: list[tuple[ca.Function, int, int]] = []
        margin_loops: list[tuple[ca.Function, int, int]] = []
        for spec in specs:
            plant, structure = spec.plant, spec.controller.structure
            tmap = self.margin_tmap if spec.margin else self.tmap
            loops.append((loop_step(plant, structure, self.rig, tmap, spec.margin),
                          LOOP_CARRY, LOOP_SEQUENCES))
            if spec.margin:
                margin_loops += margin_loop_steps(plant, structure, self.rig, tmap)
        todo = [lp for lp in loops if not is_loop_compiled(*lp, flags=FLAGS)] + \
            [lp for lp in margin_loops if not is_loop_compiled(*lp, flags=MARGIN_FLAGS)]
        if todo:
            say(f"  loading {len(todo)} compiled function(s); gcc builds those not yet in the"
                f" cache ({cache_dir()})")
        check_loops, check_maps = self._check_builds() if checks else ([], [])
        # One batch, each with its flags: gcc runs on every core for all of them.
        compile_many((), flags=FLAGS, maps=[(f, n, DEFAULT_FLAGS) for f, n, *_ in check_maps],
                     loops=[(*lp, FLAGS) for lp in loops] + [(*lp, MARGIN_FLAGS)
                                                              for lp in margin_loops]
                     + [(*lp[:3], DEFAULT_FLAGS) for lp in check_loops])

    def add_margin(self, scenario_name: str) -> bool:
        """Put a scenario's margin loop and its start-up into the NLP (False if both are
        there already, or the scenario is unknown)."""
        specs = [] if scenario_name in self.margin_names() else self._margin_specs(scenario_name)
        specs += self._startup_specs(only=scenario_name)
        if not specs:
            return False
        self._precompile(specs, lambda _m: None)
        self.terms += [self._term(spec) for spec in specs]
        self._cache = None
        return True

    # ----------------------------------------------------------------- evaluation
    def _run(self, term: Term, theta: np.ndarray,
             rollout: SensitivityRollout | None = None) -> RolloutValue:
        """A term's rollout at ``theta`` (``rollout``: another compilation of it)."""
        n = term.n
        roll = rollout or term.rollout
        key = (id(term), roll.chunk)
        padded = self._padded.get(key)
        if padded is None:  # the same inputs at every theta: padded once per term
            mask = self.window.astype(float) if term.margin else None
            padded = self._padded[key] = roll.padded(self.yr[:, :n], term.noise,
                                                     self.weights[:n], mask)
        return roll(
            theta, term.z0, self.yr[:, :n], term.noise, self.weights[:n], self.pc,
            padded=padded, gamma=term.spec.gamma, u_lim=self.rig.limits.u_max_V,
            rho_ks=self.options.ks_sharpness,
            volts_per_m=volts_per_output_unit(self.rig, controlled_mode(self.controller)),
            input_bias_V=0.0 if term.margin else term.spec.scenario.input_bias_V)

    def evaluate(self, theta: np.ndarray) -> Evaluation:
        """Objective (relative to the start), constraints g <= 0, and their gradients."""
        theta = np.asarray(theta, dtype=float).ravel()
        key = theta.tobytes()
        if self._cache is not None and self._cache[0] == key:
            return self._cache[1]
        self.evaluations += 1
        nth = self.tmap.n_theta
        f, gf = 0.0, np.zeros(nth)
        g: list[float] = []
        jg: list[np.ndarray] = []
        labels: list[str] = []
        raw: dict[str, Any] = {"J": 0.0, "terms": {}}
        mo = self.options.margin
        lim2 = self.options.u_margin**2
        def run(term: Term) -> tuple[RolloutValue, MarginValue | None]:
            v = self._run(term, theta)
            if v.ks > DIVERGED_KS:
                # |u| beyond 1e10 u_max somewhere: the loop has left any physical state.
                v = dataclasses.replace(v, J=math.nan, ks=math.nan)
            if not (term.margin and v.finite and v.z is not None and v.S is not None):
                return v, None
            spec = term.spec
            return v, margin_value(spec.plant, spec.controller.structure, self.rig, term.tmap,
                                   theta, spec.gamma, self.pc, v.z, v.S, self.yr,
                                   self.window_samples, state_scale(spec.plant, spec.controller))

        # The terms' rollouts run in threads; the sums below keep the terms' order, so the
        # result is the same to the bit for any number of threads.
        for term, (v, m) in zip(self.terms, in_threads(run, self.terms, _term_cost),
                                strict=True):
            info: dict[str, Any] = {"J": v.J, "ks": v.ks}
            if not term.margin:
                w = term.spec.weight
                if w:  # a start-up term is a limit only (and its J may be NaN)
                    f += w * v.J / self.J0
                    gf += w * v.grad_J / self.J0
                    raw["J"] += w * v.J
                gi, d = _limit(v.ks, lim2)
                g.append(gi)
                jg.append(v.grad_ks * d)
                labels.append(f"{term.label}: |u| <= {self.options.u_margin:g} u_max")
            else:
                gi, d = _limit(v.ks, 1.0)
                g.append(gi)
                jg.append(v.grad_ks * d)
                labels.append(f"{term.label}: |u| <= u_max")
                if m is not None:
                    bound = mo.sigma_min_per_s * m.window_s
                    g.append((m.log_bound + bound) / bound)
                    jg.append(m.grad_log_bound / bound)
                    info["decay_rate_per_s"] = m.decay_rate_per_s
                    info["guaranteed_decay_rate_per_s"] = m.guaranteed_decay_rate_per_s
                else:
                    g.append(math.nan)
                    jg.append(np.full(nth, math.nan))
                labels.append(f"{term.label}: decay >= {mo.sigma_min_per_s:g} 1/s")
            raw["terms"][term.label] = info
        fa, ga = self._anchor_term(theta)
        f += fa
        gf += ga
        ev = Evaluation(float(f), gf, np.asarray(g, float), np.vstack(jg), tuple(labels), raw)
        self._cache = (key, ev)
        return ev

    def value(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """Objective and constraints only, from rollouts without sensitivities (a separate,
        cheaper compiled pass: what a derivative-free method can use)."""
        theta = np.asarray(theta, dtype=float).ravel()
        if len(getattr(self, "_value_rollouts", ())) != len(self.terms):  # add_margin adds terms
            self._value_rollouts = [rollout_for(t.spec.plant, t.spec.controller.structure,
                                                self.rig, t.tmap, store=t.margin, gradient=False)
                                    for t in self.terms]
        mo = self.options.margin
        lim2 = self.options.u_margin**2
        f = 0.0
        g: list[float] = []
        def run(pair: tuple[Term, SensitivityRollout]) -> tuple[RolloutValue, MarginValue | None]:
            term, roll = pair
            v = self._run(term, theta, roll)
            if not (term.margin and np.isfinite(v.J) and v.z is not None
                    and np.all(np.isfinite(v.z))):
                return v, None
            spec = term.spec
            return v, margin_value(spec.plant, spec.controller.structure, self.rig, term.tmap,
                                   theta, spec.gamma, self.pc, v.z, None, self.yr,
                                   self.window_samples, state_scale(spec.plant, spec.controller))

        pairs = list(zip(self.terms, self._value_rollouts, strict=True))
        for term, (v, m) in zip(self.terms, in_threads(run, pairs, lambda p: _term_cost(p[0])),
                                strict=True):
            if not term.margin:
                if term.spec.weight:
                    f += term.spec.weight * v.J / self.J0
                g.append(_limit(v.ks, lim2)[0])
                continue
            g.append(_limit(v.ks, 1.0)[0])
            if m is not None:
                bound = mo.sigma_min_per_s * m.window_s
                g.append((m.log_bound + bound) / bound)
            else:
                g.append(math.nan)
        f += self._anchor_term(theta)[0]
        self.value_evaluations = getattr(self, "value_evaluations", 0) + 1
        return float(f), np.asarray(g, float)

    def _anchor_term(self, theta: np.ndarray) -> tuple[float, np.ndarray]:
        """``schedule_anchor`` times the squared distance of the schedule's variables from
        their start, and its gradient (zero without a tuned schedule)."""
        ng = self.tmap.n_gains
        grad = np.zeros(self.tmap.n_theta)
        mu = self.options.schedule_anchor
        if not (self.options.tune_schedule and mu):
            return 0.0, grad
        d = np.asarray(theta, float)[ng:] - self.anchor
        grad[ng:] = 2.0 * mu * d
        return float(mu * d @ d), grad

    def encode(self, gains: Any, schedule: Schedule) -> np.ndarray:
        """The variables of ``gains`` (1/s) and ``schedule``, within the bounds (the inverse
        of :meth:`decode`; an inactive schedule: rho0 = 1 and the start's duration)."""
        theta = self.tmap.encode(gains, schedule)
        if not schedule.active:
            theta[-1] = self.theta0[-1]
        return np.clip(theta, self.lbx, self.ubx)

    def decode(self, theta: np.ndarray) -> tuple[np.ndarray, Schedule]:
        """Gains (1/s) and the reduction schedule at ``theta``."""
        C, sched = self.tmap.numeric(theta)
        ng = self.tmap.n_gains
        if not self.options.tune_schedule:  # the rollouts ran the controller's own schedule
            return C, self.controller.schedule.resized(ng)
        rho0 = tuple(float(min(1.0, max(r, 0.05))) for r in sched[:ng])
        # The solver left the gains unreduced: no schedule. Only then: a reduction of 0.5 %
        # dropped here (a threshold of 0.995 until 2026-12-18) raised a design's start-up
        # command by 3 % over the limit the NLP had held it to (tests/test_problem.py).
        if min(rho0) >= NO_REDUCTION:
            return C, Schedule((1.0,) * ng)
        # The tuned schedule is smoothstep (ThetaMap); how it applies is the structure's.
        return C, Schedule(rho0, float(sched[ng]), "smoothstep",
                           self.controller.schedule.applies_to)


def build_problem(rig: Rig, controller: BacksteppingController, reference: Reference,
                  options: TuningOptions, *, initial_state: tuple[float, ...] | None = None
                  ) -> TuningProblem:
    """Assemble the NLP (no solve): its rollouts are compiled and evaluated once."""
    return TuningProblem(rig, controller, reference, options, initial_state=initial_state)


