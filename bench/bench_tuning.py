"""Tuning the paper rig: our NLP (IPOPT, exact gradients) against Nelder-Mead on the same
objective, limit and scenarios. Also evaluates every design on the validation plant, on
the paper's 30 Hz test and on a second profile (a 5 Hz trapezoid, block loading). The
validation plant here is the load-pressure variant, the one the numbers in bench/README.md
and the README come from (``validation_plant(rig)``, the two-chamber v2, is the default
judge elsewhere).

    .venv/bin/python bench/bench_tuning.py
"""

from __future__ import annotations

import dataclasses
import platform
import time

import numpy as np

from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import trapezoid
from backstep.rig import paper_rig
from backstep.simulation import (
    BacksteppingController,
    Schedule,
    SimulationDiverged,
    SimulationOptions,
    simulate,
)
from backstep.specimen import paper_case
from backstep.validation import validation_plant
from tuning import TuningOptions, build_problem, robust_scenarios, tune
from tuning.derivative_free import nelder_mead


def validation_peak(rig, spec, gains, schedule, ref, x0) -> float:  # type: ignore[no-untyped-def]
    opts = SimulationOptions(duration_s=0.5, noise=True, quantise=True, initial_state=x0)
    try:
        res = simulate(rig, BacksteppingController(spec, tuple(gains), schedule), ref,
                       plant=validation_plant(rig, variant="load-pressure"), options=opts)
        return res.metrics.steady_state_peak_error_V
    except SimulationDiverged:
        return float("inf")


def main() -> None:
    rig = paper_rig()
    spec = paper_case(1, rig)
    ref = paper_reference(rig)
    x0 = paper_initial_state(rig)
    robust = TuningOptions(scenarios=robust_scenarios())

    t0 = time.perf_counter()
    nlp = tune(rig, BacksteppingController(spec), ref, robust, initial_state=x0)
    t_nlp = time.perf_counter() - t0
    compiled_times = []
    for _ in range(2):  # cold (gcc -O0 of the NLP), then warm (the library from the cache)
        t0 = time.perf_counter()
        comp = tune(rig, BacksteppingController(spec), ref, dataclasses.replace(robust, compile="O0"), initial_state=x0)
        compiled_times.append(time.perf_counter() - t0)
    nominal = tune(rig, BacksteppingController(spec), ref, TuningOptions(), initial_state=x0)
    prob = build_problem(rig, BacksteppingController(spec), ref, robust, initial_state=x0)
    nm = nelder_mead(prob, max_evaluations=1500)
    _, nm_schedule = prob.decode(nm.theta)

    print(f"machine: {platform.machine()}, Python {platform.python_version()}, 2 cores")
    print("tuning the paper rig, 30 Hz 0.8-1.8 V sine, 6 robust scenarios x 1,250 samples")
    print(f"  IPOPT (this NLP)   : {t_nlp:6.1f} s wall (build + solve + re-simulation),"
          f" {nlp.iterations} iterations, objective {nlp.objective:.4e} V^2, {nlp.status}")
    print(f"  IPOPT, NLP compiled: {compiled_times[0]:6.1f} s cold (gcc -O0 of the NLP),"
          f" {compiled_times[1]:.1f} s warm (cached library), objective {comp.objective:.4e} V^2")
    print(f"  Nelder-Mead (scipy): {nm.wall_time_s:6.1f} s wall, {nm.evaluations} evaluations,"
          f" objective {nm.objective:.4e} V^2, converged={nm.converged}")
    print(f"  ratio NM/IPOPT: time {nm.wall_time_s / t_nlp:.2f}x (VM),"
          f" {nm.wall_time_s / compiled_times[1]:.2f}x (compiled, warm); objective"
          f" {nm.objective / nlp.objective:.3f}x")
    designs = [
        ("paper (hand-picked)", PAPER_GAINS, PAPER_SCHEDULE),
        ("NLP nominal", nominal.gains, nominal.schedule),
        ("NLP robust", nlp.gains, nlp.schedule),
        ("Nelder-Mead robust", nm.gains, nm_schedule),
    ]
    profiles = [("30 Hz sine", ref),
                ("5 Hz trapezoid", trapezoid(0.8e-3, 1.8e-3, 5.0, 3, 0.1, 100.0))]
    print("\nvalidation plant (noise, quantisation), steady-state peak error [+-V]:")
    print(f"  {'design':22s} {'gains C1..C4':34s} " + " ".join(f"{n:>15s}" for n, _ in profiles))
    for name, gains, sched in designs:
        peaks = [validation_peak(rig, spec, gains, sched if pr is ref else Schedule(), pr, x0)
                 for _, pr in profiles]
        g = ", ".join(f"{c:.0f}" for c in gains)
        print(f"  {name:22s} {g:34s} " + " ".join(f"{p:15.4f}" for p in peaks))
    # An oracle no rig allows: Nelder-Mead on the noisy validation-plant metric itself. It
    # shows what a direct search over the four gains reaches on this plant (a local search:
    # an estimate of the ceiling, not a proof).
    import scipy.optimize

    z0 = np.log(np.asarray(PAPER_GAINS) / 1000.0)
    oracle = scipy.optimize.minimize(
        lambda z: validation_peak(rig, spec, 1000.0 * np.exp(z), PAPER_SCHEDULE, ref, x0),
        z0, method="Nelder-Mead",
        options={"maxfev": 200, "xatol": 1e-2, "fatol": 1e-4,
                 "initial_simplex": np.vstack([z0, z0 + 0.35 * np.eye(4)])})
    print(f"  {'oracle (NM on validation)':22s} "
          f"{', '.join(f'{c:.0f}' for c in 1000.0 * np.exp(oracle.x)):34s} {oracle.fun:15.4f}")
    paper = validation_peak(rig, spec, PAPER_GAINS, PAPER_SCHEDULE, ref, x0)
    ours = validation_peak(rig, spec, nlp.gains, nlp.schedule, ref, x0)
    print(f"\nrobust NLP gains vs paper on the 30 Hz test: {paper / ours:.2f}x lower peak error"
          f" (target 2x; the oracle reaches {paper / oracle.fun:.2f}x)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
