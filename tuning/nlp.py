"""Gains, integral gain and reduction schedule by NLP, with exact gradients and a margin.

The problem, single shooting through the sampled-data closed loop of
:mod:`backstep.simulation` (the same step the simulator compiles, saturation left out so
that the rollout is smooth), for any controller structure (:mod:`backstep.controller`):

* variables ``theta = (ln(C_i / 1000 1/s), rho0_i, T_r / 10 ms)`` for the structure's n
  gains (C0 first with integral action), all O(1); bounds C_i in [C_min, C_max]
  (C_max = 2 pi fs / 10 by default: the stability-margin constraint, not the bound,
  keeps the gains away from instability), rho0 in [0.05, 1], T_r in [1, 100] ms;
* objective: the scenario-weighted mean squared tracking error (displacement volts)
  over the steady-state window (the final 5 reference periods) plus a tenth of it over
  the transient, relative to its value at the start;
* constraints, each aggregated over the horizon and re-checked exactly afterwards:
  - every scenario's command stays within ``u_margin`` of the limit at every sample
    (a Kreisselmeier-Steinhauser bound of ``max_k (u_k/u_max)^2``,
    :mod:`tuning.sensitivity`);
  - the **stability margin** (:mod:`backstep.stability`): in the margin loop (every
    gain x 1.25, one more sample of computation delay) of the scenarios listed in
    :class:`MarginOptions`, deviations from the steady-state orbit decay at least at
    sigma_min (20 1/s), and the command stays within the limit. The gradient of the
    decay rate is exact (:mod:`tuning.margin`);
* scenarios (robust by default, :func:`tuning.scenarios.robust_scenarios`): plant
  parameters, a specimen-model mismatch, a second-order valve, a computation delay, a
  sensor-noise realisation, a valve null bias, the orifice flow path: each a rollout of
  the same compiled code with other numbers, or of a sibling structure.

Gradients are exact (forward sensitivities carried through the compiled step, one pass
per scenario). Solvers: ``"auto"`` (default) runs SciPy's SLSQP and, if it fails, IPOPT
(limited-memory Hessian; NaN from a trial point that diverges makes it shorten the
step); either can be chosen alone. After the solve the optimum
is re-checked: the exact per-sample limit in every scenario, the margin of *every*
scenario (a scenario whose margin fails is added to the NLP and the problem solved
again, at most ``max_rounds`` times), the re-simulation with the simulator, and four
horizons (a slowly unstable optimum is a :class:`TuningFailed`, never a design).

Examples
--------
>>> from backstep.controller import BacksteppingController
>>> from backstep.paper import paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig))
>>> res = tune(rig, ctrl, paper_reference(rig), TuningOptions(duration_s=0.15,
...            scenarios=NOMINAL), initial_state=paper_initial_state(rig))
>>> res.solver, res.objective < res.objective_start
('slsqp', True)
>>> res.margin["nominal"]["decay_rate_per_s"] >= 20
True
"""

from __future__ import annotations

import contextlib
import dataclasses
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
import scipy.optimize

from backstep.compile import cache_dir, compile_many, is_compiled
from backstep.controller import MAX_DELAY_SAMPLES, BacksteppingController, Schedule
from backstep.errors import RunFailed
from backstep.law import reference_state
from backstep.models import design_plant, second_order_valve_plant
from backstep.plant import PlantModel
from backstep.reference import InfeasibleReference, Reference, check_feasibility
from backstep.rig import Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    SimulationResult,
    controlled_mode,
    rest_position,
    simulate,
    steady_state_window_s,
    volts_per_output_unit,
)
from backstep.specimen import ScaledSpecimen, SpecimenModel
from backstep.stability import (
    EXTRA_DELAY,
    GAIN_SCALE,
    SIGMA_MIN_PER_S,
    floquet_margin,
    state_scale,
)
from tuning.margin import MARGIN_FLAGS, margin_value, margin_window_functions
from tuning.scenarios import NOMINAL, Scenario, robust_scenarios
from tuning.sensitivity import (
    FLAGS,
    RolloutValue,
    SensitivityRollout,
    ThetaMap,
    rollout_for,
    rollout_graph,
)

__all__ = ["Scenario", "TuningOptions", "MarginOptions", "TuningResult", "TuningFailed", "tune",
           "robust_scenarios", "TuningProblem", "build_problem", "NOMINAL", "scenario_plant",
           "margin_delay"]

Solver = Literal["auto", "ipopt", "slsqp"]
#: A rollout whose KS input bound exceeds this ((u/u_max)^2, i.e. |u| > 1e10 u_max) has
#: diverged: the NLP sees it as NaN (IPOPT then shortens its step).
DIVERGED_KS = 1e20


#: Label prefix of the margin's start-up terms (limit only, no objective).
STARTUP = "margin start-up:"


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
    (:func:`margin_delay`) must keep a decay rate of ``sigma_min_per_s``. ``scenarios``:
    names of the scenarios whose margin loop is in the NLP from the start; every other
    scenario's margin is checked at the optimum and added if it fails.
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


def _scaled_specimen(spec: SpecimenModel, scale: float) -> SpecimenModel:
    if scale == 1.0:
        return spec
    return ScaledSpecimen(valid_range_m=spec.valid_range_m, base=spec, scale=scale,
                          pivot_m=0.5 * sum(spec.valid_range_m))


def scenario_plant(rig: Rig, controller: BacksteppingController, sc: Scenario) -> PlantModel:
    """The plant a scenario runs: the controller's design model, perturbed by name."""
    model = controller.model
    names = controller.structure.parameter_names  # the model's, then the mode's
    pp = controller.parameters(rig).copy()
    for name, factor in sc.parameter_scale.items():
        if name in names:
            pp[names.index(name)] *= factor
    spec_sc = _scaled_specimen(controller.specimen, sc.specimen_scale)
    strain = controller.mode.n_measured > 4  # pp then ends with the gauge length
    if sc.valve_damping_ratio is None:
        return design_plant(rig, spec_sc, model, pp, extensometer=strain)
    return second_order_valve_plant(rig, spec_sc, model, pp, sc.valve_damping_ratio,
                                    extensometer=strain)


@dataclass
class _Rollout:
    """One term of the problem: a scenario's rollout, or its margin loop."""

    label: str
    scenario: Scenario
    plant: PlantModel
    controller: BacksteppingController
    z0: np.ndarray
    noise: np.ndarray
    rollout: SensitivityRollout
    gamma: float
    margin: bool
    weight: float
    tmap: ThetaMap
    n: int  # samples this term runs (a start-up term: the transient only)
    key: tuple[Any, ...] | None = None  # a start-up term's loop (terms are not duplicated)


@dataclass(frozen=True)
class Evaluation:
    """The NLP's functions at one theta: objective and constraints (scaled) and gradients."""

    f: float
    grad_f: np.ndarray
    g: np.ndarray
    jac_g: np.ndarray
    labels: tuple[str, ...]
    raw: dict[str, Any]


class TuningProblem:
    """The NLP for a controller structure: build once, evaluate at any theta."""

    def __init__(self, rig: Rig, controller: BacksteppingController, reference: Reference,
                 options: TuningOptions, *, initial_state: tuple[float, ...] | None = None,
                 progress: Callable[[str], None] | None = None):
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
        self.scenarios = options.scenarios or robust_scenarios(rig, controller.model)
        self.pc = controller.parameters(rig)
        C0 = np.clip(np.asarray(controller.gains, float), options.C_min, self.C_max)
        rho = schedule_start.rho0 if schedule_start.active else (1.0,) * ng
        self.theta0 = np.r_[np.log(C0 / 1000.0), rho, max(schedule_start.duration_s, 0.001) / 0.01]
        self.lbx = np.r_[[math.log(options.C_min / 1000.0)] * ng, [0.05] * ng, 0.1]
        self.ubx = np.r_[[math.log(self.C_max / 1000.0)] * ng, [1.0] * ng, 10.0]
        if not options.tune_schedule:
            self.lbx[ng:] = self.ubx[ng:] = self.theta0[ng:]
        self.theta0 = np.clip(self.theta0, self.lbx, self.ubx)
        # The schedule's anchor (see TuningOptions.schedule_anchor): its start, fixed here.
        self.anchor = self.theta0[ng:].copy()
        self.terms: list[_Rollout] = []
        rng = np.random.default_rng(options.seed)
        total_w = sum(sc.weight for sc in self.scenarios)
        say(f"building the NLP: {len(self.scenarios)} scenario(s) x {n} samples,"
            f" {self.tmap.n_theta} variables ({', '.join(st.gain_names)}, schedule)")
        specs = []
        for sc in self.scenarios:
            plant = scenario_plant(rig, controller, sc)
            ctrl = dataclasses.replace(controller, delay_samples=sc.delay_samples)
            noise = (plant.sensor_noise[:, None] * rng.standard_normal((plant.n_sensors, n))
                     if sc.noise else np.zeros((plant.n_sensors, n)))
            specs.append((sc.name, sc, plant, ctrl, noise, 1.0, False, sc.weight / total_w))
        if options.margin.enabled:
            for name in options.margin.scenarios:
                specs += self._margin_specs(name)
            specs += self._startup_specs()
        self._precompile(specs, say)
        for spec in specs:
            self.terms.append(self._term(*spec))
        self._cache: tuple[bytes, Evaluation] | None = None
        self.evaluations = 0
        self.J0 = 1.0
        self.theta0 = self._finite_start(self.theta0, say)
        e0 = self.evaluate(self.theta0)
        self.J0 = e0.raw["J"] if math.isfinite(e0.raw["J"]) and e0.raw["J"] > 0 else 1.0
        self._cache = None

    def _finite_start(self, theta: np.ndarray, say: Callable[[str], None]) -> np.ndarray:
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
            if np.isfinite(ev.f) and not bad:
                if attempt:
                    C = 1000.0 * np.exp(theta[:ng])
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
    def _term(self, label: str, sc: Scenario, plant: PlantModel, ctrl: BacksteppingController,
              noise: np.ndarray, gamma: float, margin: bool, weight: float,
              key: tuple[Any, ...] | None = None) -> _Rollout:
        if margin:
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
        tmap = self.margin_tmap if margin else self.tmap
        roll = rollout_for(plant, ctrl.structure, self.rig, tmap, store=margin)
        n = self.n_samples
        if label.startswith(STARTUP):
            # The start-up: up to the steady-state window (where the margin loop's own term
            # holds the limit), and at least the longest reduction schedule the NLP allows
            # plus 20 ms; the exact re-check (_check_scenarios) runs the whole horizon.
            fs = self.rig.limits.sample_rate_Hz
            n = min(n, max(int(self.window_samples[0]),
                           int(round((self.ubx[-1] * 0.01 + 0.02) * fs))))
        return _Rollout(label, sc, plant, ctrl, z0, noise[:, :n], roll, gamma, margin, weight,
                        tmap, n, key)

    def margin_names(self) -> tuple[str, ...]:
        return tuple(t.scenario.name for t in self.terms if t.margin)

    def _margin_specs(self, scenario_name: str) -> list[tuple[Any, ...]]:
        """A scenario's margin loop: its decay on the orbit and its limit there."""
        sc = next((s for s in self.scenarios if s.name == scenario_name), None)
        if sc is None:
            return []
        mo = self.options.margin
        plant = scenario_plant(self.rig, self.controller, sc)
        ctrl = dataclasses.replace(self.controller, delay_samples=margin_delay(
            self.controller, sc, mo))
        for t in self.terms:
            if t.margin and t.plant is plant and t.controller == ctrl:
                return []  # the same loop as a margin loop already in the problem
        noise = np.zeros((plant.n_sensors, self.n_samples))
        return [(f"margin: {sc.name}", sc, plant, ctrl, noise, mo.gain_scale, True, 0.0)]

    def _startup_specs(self, only: str | None = None) -> list[tuple[Any, ...]]:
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
            return (sc.specimen_scale, sc.valve_damping_ratio, delay)

        have = {compiled_key(sc, sc.delay_samples) for sc in self.scenarios}
        specs, seen = [], {t.key for t in self.terms if t.key is not None}
        for sc in self.scenarios:
            if sc.noise or (only is not None and sc.name != only):
                continue
            delay = margin_delay(self.controller, sc, mo)
            if only is None and sc.name not in mo.scenarios and compiled_key(sc, delay) not in have:
                continue
            key = (tuple(sorted(sc.parameter_scale.items())), sc.specimen_scale,
                   sc.valve_damping_ratio, sc.input_bias_V, delay)
            if key in seen:
                continue
            seen.add(key)
            plant = scenario_plant(self.rig, self.controller, sc)
            ctrl = dataclasses.replace(self.controller, delay_samples=delay)
            noise = np.zeros((plant.n_sensors, self.n_samples))
            specs.append((f"{STARTUP} {sc.name}", sc, plant, ctrl, noise, mo.gain_scale, False,
                          0.0, key))
        return specs

    def _precompile(self, specs: list[tuple[Any, ...]], say: Callable[[str], None]) -> None:
        """Build every rollout's graph, then compile them all at once (gcc in parallel)."""
        functions: list[ca.Function] = []
        margin_fns: list[ca.Function] = []
        n_w = self.window_samples.size
        for spec in specs:
            plant, ctrl, margin = spec[2], spec[3], spec[6]
            tmap = self.margin_tmap if margin else self.tmap
            functions.append(rollout_graph(plant, ctrl.structure, self.rig, tmap, margin, 250)[1])
            if margin:
                margin_fns += margin_window_functions(plant, ctrl.structure, self.rig, tmap, n_w)
        todo = [f for f in functions if not is_compiled(f, flags=FLAGS)] + \
            [f for f in margin_fns if not is_compiled(f, flags=MARGIN_FLAGS)]
        if todo:
            say(f"  loading {len(todo)} compiled function(s); gcc builds those not yet in the"
                f" cache ({cache_dir()})")
        if MARGIN_FLAGS == FLAGS:  # one batch: gcc runs on every core for all of them
            compile_many(functions + margin_fns, flags=FLAGS)
        else:
            compile_many(functions, flags=FLAGS)
            compile_many(margin_fns, flags=MARGIN_FLAGS)

    def add_margin(self, scenario_name: str) -> bool:
        """Put a scenario's margin loop and its start-up into the NLP (False if both are
        there already, or the scenario is unknown)."""
        specs = [] if scenario_name in self.margin_names() else self._margin_specs(scenario_name)
        specs += self._startup_specs(only=scenario_name)
        if not specs:
            return False
        self._precompile(specs, lambda _m: None)
        self.terms += [self._term(*spec) for spec in specs]
        self._cache = None
        return True

    # ----------------------------------------------------------------- evaluation
    def _run(self, term: _Rollout, theta: np.ndarray,
             rollout: SensitivityRollout | None = None) -> RolloutValue:
        """A term's rollout at ``theta`` (``rollout``: another compilation of it)."""
        n = term.n
        return (rollout or term.rollout)(
            theta, term.z0, self.yr[:, :n], term.noise, self.weights[:n], self.pc,
            ks_mask=self.window.astype(float) if term.margin else None,
            gamma=term.gamma, u_lim=self.rig.limits.u_max_V, rho_ks=self.options.ks_sharpness,
            volts_per_m=volts_per_output_unit(self.rig, controlled_mode(self.controller)),
            input_bias_V=0.0 if term.margin else term.scenario.input_bias_V)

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
        for term in self.terms:
            v = self._run(term, theta)
            if v.ks > DIVERGED_KS:
                # |u| beyond 1e10 u_max somewhere: the loop has left any physical state.
                v = dataclasses.replace(v, J=math.nan, ks=math.nan)
            info: dict[str, Any] = {"J": v.J, "ks": v.ks}
            if not term.margin:
                if term.weight:  # a start-up term is a limit only (and its J may be NaN)
                    f += term.weight * v.J / self.J0
                    gf += term.weight * v.grad_J / self.J0
                    raw["J"] += term.weight * v.J
                g.append(v.ks / lim2 - 1.0)
                jg.append(v.grad_ks / lim2)
                labels.append(f"{term.label}: |u| <= {self.options.u_margin:g} u_max")
            else:
                g.append(v.ks - 1.0)
                jg.append(v.grad_ks.copy())
                labels.append(f"{term.label}: |u| <= u_max")
                if v.finite and v.z is not None and v.S is not None:
                    scale = state_scale(term.plant, term.controller)
                    m = margin_value(term.plant, term.controller.structure, self.rig, term.tmap,
                                     theta, term.gamma, self.pc, v.z, v.S, self.yr,
                                     self.window_samples, scale)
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
        if not hasattr(self, "_value_rollouts"):
            self._value_rollouts = [rollout_for(t.plant, t.controller.structure, self.rig,
                                                t.tmap, store=t.margin, gradient=False)
                                    for t in self.terms]
        mo = self.options.margin
        lim2 = self.options.u_margin**2
        f = 0.0
        g: list[float] = []
        for term, roll in zip(self.terms, self._value_rollouts, strict=True):
            v = self._run(term, theta, roll)
            if not term.margin:
                if term.weight:
                    f += term.weight * v.J / self.J0
                g.append(v.ks / lim2 - 1.0)
                continue
            g.append(v.ks - 1.0)
            if np.isfinite(v.J) and v.z is not None and np.all(np.isfinite(v.z)):
                m = margin_value(term.plant, term.controller.structure, self.rig, term.tmap,
                                 theta, term.gamma, self.pc, v.z, None, self.yr,
                                 self.window_samples, state_scale(term.plant, term.controller))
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

    def decode(self, theta: np.ndarray) -> tuple[np.ndarray, Schedule]:
        C, sched = self.tmap.numeric(theta)
        ng = self.tmap.n_gains
        if not self.options.tune_schedule:  # the rollouts ran the controller's own schedule
            return C, self.controller.schedule.resized(ng)
        rho0 = tuple(float(min(1.0, max(r, 0.05))) for r in sched[:ng])
        if min(rho0) > 0.995:  # the solver left the gains unreduced: no schedule
            return C, Schedule((1.0,) * ng)
        # The tuned schedule is smoothstep (ThetaMap); how it applies is the structure's.
        return C, Schedule(rho0, float(sched[ng]), "smoothstep",
                           self.controller.schedule.applies_to)


def build_problem(rig: Rig, controller: BacksteppingController, reference: Reference,
                  options: TuningOptions, *, initial_state: tuple[float, ...] | None = None
                  ) -> TuningProblem:
    """Assemble the NLP (no solve): its rollouts are compiled and evaluated once."""
    return TuningProblem(rig, controller, reference, options, initial_state=initial_state)


@dataclass(frozen=True)
class TuningResult:
    """An optimised design, re-checked and re-simulated. Never built from a failed solve."""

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
    stats: dict[str, Any] = field(repr=False, default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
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


class _Clock:
    """The wall-clock bound of a tune (``TuningOptions.max_time_s``), checked at the
    solvers' iteration boundaries, and the stop request a signal leaves in a callback."""

    def __init__(self, max_time_s: float | None):
        self.max_time_s = max_time_s
        self.deadline = None if max_time_s is None else time.perf_counter() + max_time_s
        self.interrupted = False

    def expired(self) -> bool:
        return self.deadline is not None and time.perf_counter() > self.deadline

    def check(self, status: str = "", stats: dict[str, Any] | None = None) -> None:
        """Raise KeyboardInterrupt after a signal, TuningFailed past the bound."""
        if self.interrupted:
            raise KeyboardInterrupt
        if self.expired():
            raise TuningFailed(f"stopped at --max-time ({self.max_time_s:g} s of wall time) before"
                               f" the tune converged; allow more time, or fewer scenarios"
                               f" (--nominal) or a shorter --max-iter", "max_time",
                               {"solver_status": status, **(stats or {})})


@contextlib.contextmanager
def _signals_noted(clock: _Clock) -> Iterator[None]:
    """While IPOPT runs: a stop signal whose handler raises (Ctrl-C's default, the CLI's
    SIGTERM/SIGHUP) is noted on ``clock`` first, because CasADi turns the exception into
    an IPOPT status (NonIpopt_Exception_Thrown) that would read as a solver failure."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        clock.interrupted = True
        previous[signum](signum, frame)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        h = signal.getsignal(sig)
        if callable(h):
            previous[sig] = h
            signal.signal(sig, handler)
    try:
        yield
    finally:
        for signum, h in previous.items():
            signal.signal(signum, h)


class _NLPFunction(ca.Callback):
    """theta -> (f, g) for IPOPT, with the exact Jacobian from the same evaluation."""

    def __init__(self, problem: TuningProblem, ng: int, clock: _Clock,
                 name: str = "tuning_nlp"):
        ca.Callback.__init__(self)
        self.problem, self.nth, self.ng, self.clock = problem, problem.tmap.n_theta, ng, clock
        self._jac: _NLPJacobian | None = None
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 2

    def get_name_in(self, i: int) -> str:
        return "theta"

    def get_name_out(self, i: int) -> str:
        return ("f", "g")[i]

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.nth)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1) if i == 0 else ca.Sparsity.dense(self.ng)

    def eval(self, arg: list[Any]) -> list[Any]:
        # A signal here must not become a CasADi exception (and its warning lines): note it
        # and answer NaN, which ends IPOPT at once (_solve_ipopt raises it again).
        if not self.clock.interrupted:
            try:
                ev = self.problem.evaluate(np.asarray(arg[0]).ravel())
                return [ev.f, ev.g]
            except KeyboardInterrupt:
                self.clock.interrupted = True
        return [np.nan, np.full(self.ng, np.nan)]

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name: str, inames: list[str], onames: list[str], opts: dict[str, Any]
                     ) -> ca.Function:
        self._jac = _NLPJacobian(self.problem, self.ng, name, inames, onames, self.clock)
        return self._jac


class _NLPJacobian(ca.Callback):
    def __init__(self, problem: TuningProblem, ng: int, name: str, inames: list[str],
                 onames: list[str], clock: _Clock):
        ca.Callback.__init__(self)
        self.problem, self.nth, self.ng, self.clock = problem, problem.tmap.n_theta, ng, clock
        self.inames, self.onames = inames, onames
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 3

    def get_n_out(self) -> int:
        return 2

    def get_name_in(self, i: int) -> str:
        return self.inames[i]

    def get_name_out(self, i: int) -> str:
        return self.onames[i]

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return [ca.Sparsity.dense(self.nth), ca.Sparsity.dense(1), ca.Sparsity.dense(self.ng)][i]

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, self.nth) if i == 0 else ca.Sparsity.dense(self.ng, self.nth)

    def eval(self, arg: list[Any]) -> list[Any]:
        if not self.clock.interrupted:
            try:
                ev = self.problem.evaluate(np.asarray(arg[0]).ravel())
                return [ev.grad_f.reshape(1, -1), ev.jac_g]
            except KeyboardInterrupt:
                self.clock.interrupted = True
        return [np.full((1, self.nth), np.nan), np.full((self.ng, self.nth), np.nan)]


def _solve_ipopt(problem: TuningProblem, theta0: np.ndarray, options: TuningOptions,
                 say: Callable[[str], None], clock: _Clock
                 ) -> tuple[np.ndarray, str, bool, int, dict[str, Any]]:
    ng = problem.evaluate(theta0).g.size
    fun = _NLPFunction(problem, ng, clock)
    th = ca.MX.sym("theta", problem.tmap.n_theta)
    f, g = fun(th)
    ipopt = {"max_iter": options.max_iter, "tol": options.tol,
             "acceptable_tol": options.acceptable_tol, "acceptable_iter": 3,
             "hessian_approximation": "limited-memory", "print_level": 0, "sb": "yes",
             "theta_max_fact": 0.05,
             **options.ipopt_options}
    iters: list[int] = []

    def report(k: int, fk: float, gk: np.ndarray) -> None:
        iters.append(k)
        say(f"  iteration {k:3d}: {_objective_text(fk)}, " + _worst(problem, gk))

    printer = _IterationPrinter(problem.tmap.n_theta, ng, report, clock)
    solver = ca.nlpsol("tuning", "ipopt", {"x": th, "f": f, "g": g},
                       {"ipopt": ipopt, "print_time": False, "iteration_callback": printer,
                        "show_eval_warnings": False})
    with _signals_noted(clock):
        sol = solver(x0=theta0, lbx=problem.lbx, ubx=problem.ubx, lbg=-np.inf, ubg=0.0)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if printer.interrupted or clock.interrupted:
        raise KeyboardInterrupt
    clock.check(status, _plain(stats))  # the printer stopped IPOPT at the time bound
    if status == "User_Requested_Stop":
        raise KeyboardInterrupt
    ok = bool(stats.get("success", False))
    return (np.asarray(sol["x"]).ravel(), status, ok, int(stats.get("iter_count", -1)),
            _plain(stats))


def _solve_slsqp(problem: TuningProblem, theta0: np.ndarray, options: TuningOptions,
                 say: Callable[[str], None], clock: _Clock
                 ) -> tuple[np.ndarray, str, bool, int, dict[str, Any]]:
    def fun(th: np.ndarray) -> tuple[float, np.ndarray]:
        ev = problem.evaluate(th)
        if not np.isfinite(ev.f):
            return 1e6, np.zeros_like(th)  # a diverged trial: far worse than any design
        return ev.f, ev.grad_f

    def cons(th: np.ndarray) -> np.ndarray:
        g = problem.evaluate(th).g
        return -np.where(np.isfinite(g), g, 1e3)

    def cons_jac(th: np.ndarray) -> np.ndarray:
        jg = problem.evaluate(th).jac_g
        return -np.where(np.isfinite(jg), jg, 0.0)

    k = [0]

    def callback(th: np.ndarray) -> None:
        k[0] += 1
        ev = problem.evaluate(th)
        say(f"  iteration {k[0]:3d}: {_objective_text(ev.f)}, " + _worst(problem, ev.g))
        clock.check()

    res = scipy.optimize.minimize(fun, theta0, jac=True, method="SLSQP",
                                  bounds=list(zip(problem.lbx, problem.ubx, strict=True)),
                                  constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                                  callback=callback,
                                  options={"maxiter": options.max_iter, "ftol": options.tol})
    status = str(res.message)
    return np.asarray(res.x), status, bool(res.success), int(res.nit), {"message": res.message}


class _IterationPrinter(ca.Callback):
    """IPOPT iteration callback: one progress line per iteration; Ctrl-C stops the solve."""

    def __init__(self, nx: int, ng: int, report: Callable[[int, float, np.ndarray], None],
                 clock: _Clock):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.report, self.k, self.clock = nx, ng, report, 0, clock
        self.interrupted = False
        self.construct("tuning_progress", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: list[Any]) -> list[Any]:
        names = [ca.nlpsol_out(i) for i in range(ca.nlpsol_n_out())]
        try:
            self.report(self.k, float(arg[names.index("f")]),
                        np.asarray(arg[names.index("g")]).ravel())
        except KeyboardInterrupt:
            self.interrupted = True
            return [1]  # non-zero: IPOPT stops with User_Requested_Stop
        self.k += 1
        return [1 if self.clock.expired() else 0]  # past --max-time: stop (_solve_ipopt says so)


def _objective_text(f: float) -> str:
    if not np.isfinite(f):
        return "objective not finite (a scenario diverged at this point; the solver backs off)"
    return f"objective {f:.4g} (relative to the start)"


def _worst(problem: TuningProblem, g: np.ndarray) -> str:
    if not g.size:
        return "no constraints"
    labels = problem.evaluate(problem.theta0).labels if problem._cache is None else \
        problem._cache[1].labels
    gg = np.where(np.isfinite(g), g, np.inf)
    i = int(np.argmax(gg))
    state = "holds" if gg[i] <= 1e-6 else "violated"
    return f"tightest constraint {gg[i]:+.3g} ({labels[i] if i < len(labels) else i}, {state})"


def margin_delay(controller: BacksteppingController, sc: Scenario, mo: MarginOptions) -> int:
    """The margin loop's delay: ``extra_delay`` more samples than the controller is designed
    for. A scenario that models an unexpected delay already is that loop (its margin loop
    keeps the scenario's delay)."""
    return max(sc.delay_samples, controller.delay_samples + mo.extra_delay)


def _plain(stats: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in stats.items() if isinstance(v, bool | int | float | str)}


def _u_allowed(rig: Rig, options: TuningOptions) -> float:
    """The command bound the exact re-checks allow: u_margin u_max, and the tolerance the
    NLP holds its constraints to."""
    return options.u_margin * rig.limits.u_max_V * (1 + 10 * options.tol)


def _check_scenarios(problem: TuningProblem, controller: BacksteppingController,
                     options: TuningOptions) -> tuple[dict[str, float], dict[str, dict[str, Any]]]:
    """Exact per-sample limit and the margin of every scenario, at the optimum."""
    rig = problem.rig
    u_margins: dict[str, float] = {}
    margins: dict[str, dict[str, Any]] = {}
    mo = options.margin
    for sc in problem.scenarios:
        plant = scenario_plant(rig, controller, sc)
        ctrl = dataclasses.replace(controller, delay_samples=sc.delay_samples)
        # One-off runs: CasADi's VM costs less here than compiling each structure.
        opts = SimulationOptions(duration_s=options.duration_s, noise=sc.noise,
                                 seed=options.seed, initial_state=problem.initial_state,
                                 check_feasibility=False, compiled=False)
        try:
            res = simulate(rig, ctrl, problem.reference, plant=plant, options=opts,
                           input_offset=np.full(problem.n_samples, sc.input_bias_V)
                           if sc.input_bias_V else None)
            u_margins[sc.name] = float(rig.limits.u_max_V - np.max(np.abs(res.u_cmd)))
        except SimulationDiverged:
            u_margins[sc.name] = -math.inf
        if sc.noise:
            continue  # noise does not change the loop's stability
        m = floquet_margin(rig, ctrl, problem.reference, plant, gain_scale=mo.gain_scale,
                           extra_delay=margin_delay(controller, sc, mo) - sc.delay_samples,
                           duration_s=options.duration_s, compiled=False)
        # The start-up of the margin's loop: from the initial state, under the schedule.
        loop = dataclasses.replace(controller.with_gains(np.asarray(controller.gains) *
                                                         mo.gain_scale),
                                   delay_samples=margin_delay(controller, sc, mo))
        try:
            run = simulate(rig, loop, problem.reference, plant=plant, options=dataclasses.replace(
                opts, noise=False))
            u_start = float(np.max(np.abs(run.u_cmd)))
        except SimulationDiverged:
            u_start = math.inf
        allowed = _u_allowed(rig, options)
        margins[sc.name] = m.to_dict() | {
            "startup_max_abs_u_V": u_start if math.isfinite(u_start) else None,
            "meets": bool(m.meets(mo.sigma_min_per_s * (1 - 10 * options.tol) - 1e-3)
                          and u_start <= allowed)}
    return u_margins, margins


def tune(rig: Rig, controller: BacksteppingController, reference: Reference,
         options: TuningOptions | None = None, *,
         initial_state: tuple[float, ...] | None = None,
         progress: Callable[[str], None] | None = None) -> TuningResult:
    """Tune gains and schedule; check and re-simulate the optimum.

    ``controller`` fixes the structure (design model, integral action, estimator, force
    feedback) and the starting gains.

    Raises
    ------
    InfeasibleReference
        If the pure feedforward along the reference already violates the limit.
    TuningFailed
        If the solver does not converge, or the optimum fails a check (limit, margin,
        re-simulation, four horizons).
    """
    for name, value, kind in (("rig", rig, Rig), ("controller", controller, BacksteppingController),
                              ("reference", reference, Reference),
                              ("options", options, (TuningOptions, type(None)))):
        if not isinstance(value, kind):
            what = kind.__name__ if isinstance(kind, type) else f"{kind[0].__name__} or None"
            raise TypeError(f"{name}: expected a {what}, got {type(value).__name__}")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")
    options = options or TuningOptions()
    say = progress or (lambda _m: None)
    if options.margin.enabled and (controller.delay_samples + options.margin.extra_delay
                                   > MAX_DELAY_SAMPLES):
        raise ValueError(
            f"controller.delay_samples = {controller.delay_samples}: the stability margin's loop"
            f" needs {controller.delay_samples + options.margin.extra_delay} samples of delay,"
            f" at most {MAX_DELAY_SAMPLES} are modelled; expected delay_samples <="
            f" {MAX_DELAY_SAMPLES - options.margin.extra_delay} (or MarginOptions(extra_delay=0))")
    t_start = time.perf_counter()
    clock = _Clock(options.max_time_s)
    fs = rig.limits.sample_rate_Hz
    t_chk = np.arange(int(round(options.duration_s * fs))) / fs
    report = check_feasibility(controller.law, reference, controller.parameters(rig), t_chk,
                               options.u_margin * rig.limits.u_max_V, rig.supply_pressure_Pa)
    if not report.feasible:
        raise InfeasibleReference(report.message)
    prob = TuningProblem(rig, controller, reference, options, initial_state=initial_state,
                         progress=say)
    theta = prob.theta0
    rounds = 0
    iterations = 0
    status, stats = "", dict[str, Any]()
    u_margins: dict[str, float] = {}
    margins: dict[str, dict[str, Any]] = {}
    tuned = controller
    used: str = options.solver
    while True:
        rounds += 1
        # "auto": SLSQP first (measured 2x fewer evaluations than IPOPT to the same optimum
        # on these problems, bench/bench_tuning.py), IPOPT (NaN-tolerant line search,
        # restoration phase) if it fails.
        order = ["slsqp", "ipopt"] if options.solver == "auto" else [options.solver]
        ok, it = False, 0
        for name in order:
            say(f"solving with {name.upper()} (round {rounds}; margin loops in the NLP:"
                f" {', '.join(prob.margin_names()) or 'none'})")
            solve = _solve_ipopt if name == "ipopt" else _solve_slsqp
            clock.check()
            th, status, ok, it, stats = solve(prob, theta, options, say, clock)
            iterations += it
            used = name
            if ok:
                theta = th
                break
            say(f"  {name.upper()} did not converge: {status}")
        if not ok:
            raise TuningFailed(f"{used.upper()} did not converge: {status} after {it}"
                               f" iterations", status, stats)
        ev = prob.evaluate(theta)
        # The solvers hold constraints to about their tolerance (g is scaled to O(1)).
        if not np.all(np.isfinite(ev.g)) or np.max(ev.g) > 10 * options.tol:
            worst = ev.labels[int(np.nanargmax(np.where(np.isfinite(ev.g), ev.g, np.inf)))]
            raise TuningFailed(f"the solver's point violates a constraint: {worst}", status,
                               stats)
        gains, schedule = prob.decode(theta)
        tuned = controller.with_gains(gains, schedule)
        say("checking the optimum: exact limit and stability margin in every scenario")
        u_margins, margins = _check_scenarios(prob, tuned, options)
        failing = [n for n, m in margins.items() if options.margin.enabled and not m["meets"]]
        added = [n for n in failing if prob.add_margin(n)]
        if not failing:
            break
        if not added or rounds >= options.max_rounds:
            raise TuningFailed(f"the optimum misses the stability margin in: {', '.join(failing)}"
                               f" (with gains x {options.margin.gain_scale:g} and"
                               f" {options.margin.extra_delay} more sample(s) of delay the decay"
                               f" must be >= {options.margin.sigma_min_per_s:g} 1/s and the"
                               f" start-up within {options.u_margin:g} u_max)", status, stats)
        say(f"  margin missed in {', '.join(added)}: adding it to the NLP")
        theta = prob._finite_start(theta, say)
    # Exact per-sample re-check; the solver holds the bound to its tolerance.
    allowed = _u_allowed(rig, options)
    bad = {n: v for n, v in u_margins.items() if rig.limits.u_max_V - v > allowed}
    if bad:
        raise TuningFailed(f"the optimum exceeds the input limit in: {', '.join(bad)}", status, stats)
    say("re-simulating the optimum with the simulator")
    sim = SimulationOptions(duration_s=options.duration_s, initial_state=initial_state)
    try:
        res = simulate(rig, tuned, reference, options=sim)
    except SimulationDiverged as exc:
        raise TuningFailed(f"the optimum diverges in the simulator: {exc}", status,
                           stats) from None
    if np.max(np.abs(res.u_cmd)) > rig.limits.u_max_V:
        raise TuningFailed(f"re-simulation violates the limit: max |u| = "
                           f"{np.max(np.abs(res.u_cmd)):.4g} V > {rig.limits.u_max_V:g} V",
                           status, stats)
    # Beyond the horizon: a slowly growing mode does not show within it.
    try:
        long = simulate(rig, tuned, reference, options=dataclasses.replace(
            sim, duration_s=4 * options.duration_s))
    except SimulationDiverged as exc:
        raise TuningFailed(f"the optimum diverges beyond the NLP horizon: {exc}", status,
                           stats) from None
    if (np.max(np.abs(long.u_cmd)) > rig.limits.u_max_V
            or long.metrics.steady_state_peak_error_V > 2 * res.metrics.steady_state_peak_error_V
            + 1e-6):
        raise TuningFailed(
            f"the optimum is not stable beyond the NLP horizon: over {4 * options.duration_s:g} s"
            f" max |u| = {np.max(np.abs(long.u_cmd)):.4g} V, steady-state peak"
            f" {long.metrics.steady_state_peak_error_V:.3g} V (within the horizon"
            f" {res.metrics.steady_state_peak_error_V:.3g} V)", status, stats)
    J = prob.evaluate(theta).raw["J"]
    return TuningResult(
        gains=tuple(float(g) for g in tuned.gains or ()),
        gain_names=controller.structure.gain_names,
        schedule=tuned.schedule,
        objective=float(J),
        objective_start=float(prob.J0),
        u_margin_V=u_margins,
        margin=margins,
        status=status,
        iterations=iterations,
        evaluations=prob.evaluations,
        rounds=rounds,
        wall_time_s=time.perf_counter() - t_start,
        resimulation=res,
        scenarios=tuple(sc.name for sc in prob.scenarios),
        solver=used,
        stats=stats,
    )

