"""The re-checks of an optimum: exact limits, every scenario's margin, re-simulation.

The NLP holds aggregated constraints (a KS bound of the command, the margin loops it was
given); an optimum becomes a design only after

* :func:`check_point`: the solver's point holds its constraints to the tolerance;
* :func:`check_scenarios`: in *every* scenario, the exact per-sample limit (a plain
  simulation) and the stability margin (:func:`backstep.stability.floquet_margin`, and
  the margin loop's start-up under the schedule); :func:`tuning.tune` adds a scenario
  whose margin fails to the NLP and solves again;
* :func:`check_input_limit`: the per-sample limit within the tolerance;
* :func:`resimulate`: the simulator's run over the horizon (within the limit) and over
  four horizons (a slowly unstable optimum is a :class:`tuning.options.TuningFailed`,
  never a design). The design model's prediction is cut from these runs
  (:func:`head`): no third simulation.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from backstep.controller import BacksteppingController
from backstep.reference import Reference
from backstep.rig import Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    SimulationResult,
    compute_metrics,
    controlled_mode,
    simulate,
)
from backstep.stability import floquet_margin
from tuning.options import TuningFailed, TuningOptions
from tuning.problem import Evaluation, TuningProblem

__all__ = ["ScenarioChecks", "Resimulation", "u_allowed", "check_point", "check_scenarios",
           "check_input_limit", "resimulate", "head"]


def u_allowed(rig: Rig, options: TuningOptions) -> float:
    """The command bound the exact re-checks allow: u_margin u_max, and the tolerance the
    NLP holds its constraints to."""
    return options.u_margin * rig.limits.u_max_V * (1 + 10 * options.tol)


def check_point(ev: Evaluation, options: TuningOptions, status: str,
                stats: dict[str, Any]) -> None:
    """Raise :class:`TuningFailed` if the solver's point violates a constraint (the
    solvers hold them to about their tolerance; g is scaled to O(1))."""
    if not np.all(np.isfinite(ev.g)) or np.max(ev.g) > 10 * options.tol:
        worst = ev.labels[int(np.nanargmax(np.where(np.isfinite(ev.g), ev.g, np.inf)))]
        raise TuningFailed(f"the solver's point violates a constraint: {worst}", status, stats)


@dataclass(frozen=True)
class ScenarioChecks:
    """Every scenario at the optimum: ``u_margin_V`` (u_max - max |u|, V; -inf if the run
    diverged) and ``margin`` (the stability margin's record of each noise-free scenario,
    with the margin loop's start-up and whether it ``meets`` the requirement)."""

    u_margin_V: dict[str, float] = field(default_factory=dict)
    margin: dict[str, dict[str, Any]] = field(default_factory=dict)

    def failing(self, options: TuningOptions) -> list[str]:
        """The scenarios whose margin misses the requirement (none without the margin)."""
        return [n for n, m in self.margin.items() if options.margin.enabled and not m["meets"]]


def check_scenarios(problem: TuningProblem, controller: BacksteppingController,
                    options: TuningOptions) -> ScenarioChecks:
    """Exact per-sample limit and the margin of every scenario, at the optimum."""
    rig = problem.rig
    u_margins: dict[str, float] = {}
    margins: dict[str, dict[str, Any]] = {}
    mo = options.margin
    for chk in problem.check_runs(controller):
        sc, plant, ctrl = chk.scenario, chk.plant, chk.controller
        # Compiled loops (gcc once, then the cache): the default structure's check took
        # 0.58 s in CasADi's VM and takes 0.14 s so, with the same bits. (Not in threads:
        # the simulator's compiled loops share their argument arrays.)
        opts = SimulationOptions(duration_s=options.duration_s, noise=sc.noise,
                                 seed=options.seed, initial_state=problem.initial_state,
                                 check_feasibility=False)
        try:
            res = simulate(rig, ctrl, problem.reference, plant=plant, options=opts,
                           input_offset=np.full(problem.n_samples, sc.input_bias_V)
                           if sc.input_bias_V else None)
            u_margins[sc.name] = float(rig.limits.u_max_V - np.max(np.abs(res.u_cmd)))
        except SimulationDiverged:
            u_margins[sc.name] = -math.inf
        if chk.margin_extra_delay is None:
            continue  # noise does not change the loop's stability
        m = floquet_margin(rig, ctrl, problem.reference, plant, gain_scale=mo.gain_scale,
                           extra_delay=chk.margin_extra_delay,
                           duration_s=options.duration_s)
        # The start-up of the margin's loop: from the initial state, under the schedule.
        loop = dataclasses.replace(controller.with_gains(np.asarray(controller.gains) *
                                                         mo.gain_scale),
                                   delay_samples=ctrl.delay_samples + chk.margin_extra_delay)
        try:
            run = simulate(rig, loop, problem.reference, plant=plant, options=dataclasses.replace(
                opts, noise=False))
            u_start = float(np.max(np.abs(run.u_cmd)))
        except SimulationDiverged:
            u_start = math.inf
        allowed = u_allowed(rig, options)
        margins[sc.name] = m.to_dict() | {
            "startup_max_abs_u_V": u_start if math.isfinite(u_start) else None,
            "meets": bool(m.meets(mo.sigma_min_per_s * (1 - 10 * options.tol) - 1e-3)
                          and u_start <= allowed)}
    return ScenarioChecks(u_margins, margins)


def check_input_limit(checks: ScenarioChecks, rig: Rig, options: TuningOptions, status: str,
                      stats: dict[str, Any]) -> None:
    """The exact per-sample re-check; the solver holds the bound to its tolerance."""
    allowed = u_allowed(rig, options)
    bad = {n: v for n, v in checks.u_margin_V.items() if rig.limits.u_max_V - v > allowed}
    if bad:
        raise TuningFailed(f"the optimum exceeds the input limit in: {', '.join(bad)}", status, stats)


def head(run: SimulationResult, n: int, reference: Reference, rig: Rig,
         controller: BacksteppingController) -> SimulationResult:
    """The first ``n`` samples of a run, with their own metrics: what a run of that length
    gives (the loop is causal and deterministic: the same arrays, bit for bit)."""
    if not 2 <= n <= run.t.size:
        raise ValueError(f"n: expected 2..{run.t.size} samples, got {n}")

    def cut(a: np.ndarray) -> np.ndarray:
        return a[..., :n].copy()  # arrays are (signal, time) or (time,)

    def cut_optional(a: np.ndarray | None) -> np.ndarray | None:
        return None if a is None else cut(a)

    t, error, u_cmd = cut(run.t), cut(run.error_m), cut(run.u_cmd)
    return dataclasses.replace(
        run, t=t, x=cut(run.x), u_cmd=u_cmd, u_applied=cut(run.u_applied),
        reference=cut(run.reference), error_m=error, schedule=cut(run.schedule),
        velocity_estimate=cut(run.velocity_estimate), measured=cut_optional(run.measured),
        controller_state=cut_optional(run.controller_state),
        commanded_reference=cut_optional(run.commanded_reference),
        metrics=compute_metrics(t, error, u_cmd, reference, rig, controlled_mode(controller)))


@dataclass(frozen=True)
class Resimulation:
    """The simulator's runs of the optimum on its design model: ``horizon`` (the NLP's),
    ``beyond`` (four horizons), ``prediction`` (the duration asked, cut from one of them
    or from ``beyond`` lengthened to it)."""

    horizon: SimulationResult
    beyond: SimulationResult
    prediction: SimulationResult


def resimulate(rig: Rig, controller: BacksteppingController, reference: Reference,
               options: TuningOptions, *, initial_state: tuple[float, ...] | None = None,
               prediction_s: float | None = None, status: str = "",
               stats: dict[str, Any] | None = None) -> Resimulation:
    """Re-simulate the tuned ``controller`` over the horizon and beyond it, and predict
    ``prediction_s`` (None: the horizon) from the same runs.

    Raises
    ------
    TuningFailed
        If a run diverges, the horizon's run exceeds the limit, or the run over four
        horizons exceeds it or ends with more than twice the horizon's steady-state peak
        error (a slowly growing mode does not show within the horizon).
    """
    stats = stats or {}
    fs = rig.limits.sample_rate_Hz
    sim = SimulationOptions(duration_s=options.duration_s, initial_state=initial_state)
    try:
        res = simulate(rig, controller, reference, options=sim)
    except SimulationDiverged as exc:
        raise TuningFailed(f"the optimum diverges in the simulator: {exc}", status,
                           stats) from None
    if np.max(np.abs(res.u_cmd)) > rig.limits.u_max_V:
        raise TuningFailed(f"re-simulation violates the limit: max |u| = "
                           f"{np.max(np.abs(res.u_cmd)):.4g} V > {rig.limits.u_max_V:g} V",
                           status, stats)
    # Beyond the horizon: a slowly growing mode does not show within it. A prediction
    # longer than four horizons lengthens this run (and is cut from it).
    beyond_s = 4 * options.duration_s
    n_beyond = int(round(beyond_s * fs))
    n_pred = res.t.size if prediction_s is None else int(round(prediction_s * fs))
    long_s = beyond_s if n_pred <= n_beyond else float(prediction_s)  # type: ignore[arg-type]
    try:
        long = simulate(rig, controller, reference, options=dataclasses.replace(
            sim, duration_s=long_s))
    except SimulationDiverged as exc:
        raise TuningFailed(f"the optimum diverges beyond the NLP horizon: {exc}", status,
                           stats) from None
    beyond = long if long.t.size == n_beyond else head(long, n_beyond, reference, rig, controller)
    if (np.max(np.abs(beyond.u_cmd)) > rig.limits.u_max_V
            or beyond.metrics.steady_state_peak_error_V
            > 2 * res.metrics.steady_state_peak_error_V + 1e-6):
        raise TuningFailed(
            f"the optimum is not stable beyond the NLP horizon: over {beyond_s:g} s"
            f" max |u| = {np.max(np.abs(beyond.u_cmd)):.4g} V, steady-state peak"
            f" {beyond.metrics.steady_state_peak_error_V:.3g} V (within the horizon"
            f" {res.metrics.steady_state_peak_error_V:.3g} V)", status, stats)
    if n_pred == res.t.size:
        prediction = res
    elif n_pred == long.t.size:
        prediction = long
    else:
        prediction = head(long, n_pred, reference, rig, controller)
    return Resimulation(res, beyond, prediction)
