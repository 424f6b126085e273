"""``tune``: gains, integral gain and reduction schedule by NLP, checked, as a design.

The rounds: build the problem (:mod:`tuning.problem`), solve it (``"auto"``: SciPy's
SLSQP and, if it fails, IPOPT, :mod:`tuning.solvers`), re-check the optimum
(:mod:`tuning.checks`): the exact per-sample limit in every scenario and the margin of
*every* scenario (a scenario whose margin fails is added to the NLP and the problem
solved again, at most ``max_rounds`` times), then re-simulate it with the simulator over
the horizon and four horizons (a slowly unstable optimum is a :class:`TuningFailed`,
never a design). The result (:mod:`tuning.result`) is the finished design: the tuned
controller, its margins, the re-simulation, the prediction on the design model (cut from
the re-simulations) and, when asked, on the validation plant.

Examples
--------
>>> from backstep.controller import BacksteppingController
>>> from backstep.paper import paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> from tuning import NOMINAL, TuningOptions
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig))
>>> res = tune(rig, ctrl, paper_reference(rig), TuningOptions(duration_s=0.15,
...            scenarios=NOMINAL), initial_state=paper_initial_state(rig))
>>> res.solver, res.objective < res.objective_start
('slsqp', True)
>>> res.margin["nominal"]["decay_rate_per_s"] >= 20
True
>>> res.controller.gains == res.gains
True
"""

from __future__ import annotations

import dataclasses
import time
from collections.abc import Callable
from typing import Any

import numpy as np

from backstep.controller import MAX_DELAY_SAMPLES, BacksteppingController
from backstep.reference import InfeasibleReference, Reference, check_feasibility
from backstep.rig import Rig
from backstep.simulation import output_full_scale
from tuning.checks import (
    ScenarioChecks,
    check_input_limit,
    check_point,
    check_scenarios,
    resimulate,
)
from tuning.options import PredictionOptions, TuningFailed, TuningOptions
from tuning.problem import TuningProblem
from tuning.result import TuningResult, prediction_range, validation_prediction
from tuning.solvers import SOLVERS, Clock

__all__ = ["tune"]


def _check_arguments(rig: Any, controller: Any, reference: Any, options: Any, progress: Any,
                     prediction: Any) -> None:
    for name, value, kind in (("rig", rig, Rig), ("controller", controller, BacksteppingController),
                              ("reference", reference, Reference),
                              ("options", options, (TuningOptions, type(None))),
                              ("prediction", prediction, (PredictionOptions, type(None)))):
        if not isinstance(value, kind):
            what = kind.__name__ if isinstance(kind, type) else f"{kind[0].__name__} or None"
            raise TypeError(f"{name}: expected a {what}, got {type(value).__name__}")
    if progress is not None and not callable(progress):
        raise TypeError(f"progress: expected a callable or None, got {type(progress).__name__}")


def tune(rig: Rig, controller: BacksteppingController, reference: Reference,
         options: TuningOptions | None = None, *,
         initial_state: tuple[float, ...] | None = None,
         progress: Callable[[str], None] | None = None,
         prediction: PredictionOptions | None = None) -> TuningResult:
    """Tune gains and schedule; check and re-simulate the optimum; predict the design.

    ``controller`` fixes the structure (design model, integral action, estimator, force
    feedback) and the starting gains. ``prediction``: how long to predict on the design
    model, and whether on the validation plant too (None: the re-simulation over the
    horizon is the prediction, no validation run).

    Raises
    ------
    InfeasibleReference
        If the pure feedforward along the reference already violates the limit.
    TuningFailed
        If the solver does not converge, or the optimum fails a check (limit, margin,
        re-simulation, four horizons).
    """
    _check_arguments(rig, controller, reference, options, progress, prediction)
    options = options or TuningOptions()
    say = progress or (lambda _m: None)
    if prediction is not None and prediction.range_draws and initial_state is None:
        raise ValueError("prediction.range_draws: the range verifies the design file, which"
                         " needs the initial state; expected initial_state=(x1, x2, x3, x4)")
    if options.margin.enabled and (controller.delay_samples + options.margin.extra_delay
                                   > MAX_DELAY_SAMPLES):
        raise ValueError(
            f"controller.delay_samples = {controller.delay_samples}: the stability margin's loop"
            f" needs {controller.delay_samples + options.margin.extra_delay} samples of delay,"
            f" at most {MAX_DELAY_SAMPLES} are modelled; expected delay_samples <="
            f" {MAX_DELAY_SAMPLES - options.margin.extra_delay} (or MarginOptions(extra_delay=0))")
    t_start = time.perf_counter()
    clock = Clock(options.max_time_s)
    fs = rig.limits.sample_rate_Hz
    t_chk = np.arange(int(round(options.duration_s * fs))) / fs
    report = check_feasibility(controller.law, reference, controller.parameters(rig), t_chk,
                               options.u_margin * rig.limits.u_max_V, rig.supply_pressure_Pa,
                               sensor_full_scale=output_full_scale(rig, controller.mode))
    if not report.feasible:
        raise InfeasibleReference(report.message)
    prob = TuningProblem(rig, controller, reference, options, initial_state=initial_state,
                         progress=say, prebuild_checks=True)
    theta = prob.theta0
    rounds = 0
    iterations = 0
    status, stats = "", dict[str, Any]()
    checks = ScenarioChecks()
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
            clock.check()
            out = SOLVERS[name](prob, theta, options, say, clock)
            status, ok, it, stats = out.status, out.success, out.iterations, out.stats
            iterations += it
            used = name
            if ok:
                theta = out.theta
                break
            say(f"  {name.upper()} did not converge: {status}")
        if not ok:
            raise TuningFailed(f"{used.upper()} did not converge: {status} after {it}"
                               f" iterations", status, stats)
        check_point(prob.evaluate(theta), options, status, stats)
        gains, schedule = prob.decode(theta)
        tuned = controller.with_gains(gains, schedule)
        say("checking the optimum: exact limit and stability margin in every scenario")
        checks = check_scenarios(prob, tuned, options)
        failing = checks.failing(options)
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
        theta = prob.finite_start(theta, say)
    check_input_limit(checks, rig, options, status, stats)
    say("re-simulating the optimum with the simulator")
    predict_s = None if prediction is None else prediction.duration_s
    runs = resimulate(rig, tuned, reference, options, initial_state=initial_state,
                      prediction_s=predict_s, status=status, stats=stats)
    J = prob.evaluate(theta).raw["J"]
    wall = time.perf_counter() - t_start
    validation = None
    if prediction is not None and prediction.validation:
        say("simulating the design on the validation plant (two chambers, noise)")
        validation = validation_prediction(rig, tuned, reference, runs.prediction,
                                           predict_s or options.duration_s, initial_state)
    result = TuningResult(
        gains=tuple(float(g) for g in tuned.gains or ()),
        gain_names=controller.structure.gain_names,
        schedule=tuned.schedule,
        objective=float(J),
        objective_start=float(prob.J0),
        u_margin_V=checks.u_margin_V,
        margin=checks.margin,
        status=status,
        iterations=iterations,
        evaluations=prob.evaluations,
        rounds=rounds,
        wall_time_s=wall,
        resimulation=runs.horizon,
        scenarios=tuple(sc.name for sc in prob.scenarios),
        solver=used,
        controller=tuned,
        prediction=runs.prediction,
        prediction_duration_s=predict_s or options.duration_s,
        margin_options=options.margin,
        rig=rig,
        reference=reference,
        initial_state=initial_state,
        validation=validation,
        stats=stats,
    )
    if prediction is not None and prediction.range_draws and validation is not None \
            and validation.run is not None:
        spread = prediction_range(result.design(), prediction.range_draws, say)
        result = dataclasses.replace(result, monte_carlo=spread)
    return result
