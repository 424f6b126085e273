"""Tuning: the exact-gradient NLP against a fair Nelder-Mead, cold and warm, and what the
designs do on the validation plants.

Paper rig, 30 Hz 0.8-1.8 V sine, the robust default (7 scenarios for the paper's law, 8
for the orifice models) with the stability-margin constraint. The baseline is SciPy's
Nelder-Mead on the *same* compiled problem (value-only rollouts through
Function.buffer: as fast as this problem can be evaluated), with the constraints as an
exact penalty. "Cold" runs in a fresh process with an empty compile cache; "warm" reuses
it. Then every tuned design is checked against the target (stable and within u_max in
every scenario with every gain x 1.25 and one more sample of delay) and judged on the
two-chamber and load-pressure validation plants (noise, quantisation, mean of 3 seeds).

    .venv/bin/python bench/bench_tuning.py [--quick] [--only TEXT] [--tuning-only] [--no-cold]

``--only TEXT`` keeps the structures whose name contains TEXT (``--only orifice``: the
default structure); ``--tuning-only`` leaves out the margin targets and validation plants;
``--no-cold`` the fresh-process run. The warm default tune runs twice side by side: on one
thread (``BACKSTEP_TUNING_THREADS=1``) and on every core (the terms in threads; same bits).
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import subprocess
import sys
import tempfile
import time

import numpy as np

from backstep.controller import BacksteppingController
from backstep.models import DesignModel
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import trapezoid
from backstep.rig import paper_rig
from backstep.simulation import SimulationDiverged, SimulationOptions, simulate
from backstep.specimen import paper_case
from backstep.stability import floquet_margin
from backstep.validation import ValidationSpecimen, validation_plant
from tuning import TuningFailed, TuningOptions, TuningResult, build_problem, tune
from tuning.derivative_free import nelder_mead
from tuning.options import MarginOptions
from tuning.problem import margin_delay, scenario_plant
from tuning.scenarios import robust_scenarios

STRUCTURES = {
    "paper law (Eq. 5, observer)": {},
    "orifice+leakage+friction, integral, spool": {
        "model": DesignModel.parse("orifice+leakage+friction"), "integral": True,
        "estimator": "spool"},
}

COLD = """
import sys, time
from backstep.controller import BacksteppingController
from backstep.models import DesignModel
from backstep.paper import paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.specimen import paper_case
from tuning import TuningOptions, tune
rig = paper_rig()
kw = {kw}
t0 = time.perf_counter()
tune(rig, BacksteppingController(paper_case(1, rig), **kw), paper_reference(rig), TuningOptions(),
     initial_state=paper_initial_state(rig))
print(time.perf_counter() - t0)
"""


def cold_seconds(kw_source: str) -> float:
    with tempfile.TemporaryDirectory() as cache:
        env = dict(os.environ, XDG_CACHE_HOME=cache)
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, "-c", COLD.format(kw=kw_source)], env=env,
                              capture_output=True, text=True)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise SystemExit(proc.stderr[-2000:])
        return wall


def validation_peak(rig, ctrl, ref, x0, variant: str, seeds=(0, 1, 2)) -> float:  # type: ignore[no-untyped-def]
    vp = validation_plant(rig, ValidationSpecimen(backbone=ctrl.specimen), variant=variant)  # type: ignore[arg-type]
    peaks = []
    for s in seeds:
        try:
            peaks.append(simulate(rig, ctrl, ref, plant=vp, options=SimulationOptions(
                duration_s=0.5, noise=True, quantise=True, seed=s, initial_state=x0)
            ).metrics.steady_state_peak_error_V)
        except SimulationDiverged:
            return float("inf")
    return float(np.mean(peaks))


def margin_target(rig, ctrl, ref, x0, strict: bool = False) -> tuple[bool, float, float]:  # type: ignore[no-untyped-def]
    """Every scenario, gains x 1.25, one more sample of delay than the controller is
    designed for: (ok, slowest decay, max |u|). The one-sample-delay scenario is that
    loop already (the tuner's definition, tuning.problem.margin_delay); ``strict`` gives it a
    second sample."""
    ok, slowest, umax = True, float("inf"), 0.0
    for sc in robust_scenarios(rig, ctrl.model):
        plant = scenario_plant(rig, ctrl, sc)
        delay = sc.delay_samples + 1 if strict else margin_delay(ctrl, sc, MarginOptions())
        loop = dataclasses.replace(ctrl, delay_samples=delay - 1)
        m = floquet_margin(rig, loop, ref, plant, gain_scale=1.25, extra_delay=1)
        margin = dataclasses.replace(loop.with_gains(np.asarray(ctrl.gains) * 1.25),
                                     delay_samples=delay)
        try:
            run = simulate(rig, margin, ref, plant=plant, options=SimulationOptions(
                duration_s=1.0, noise=sc.noise, initial_state=x0))
            u = run.metrics.max_abs_u_V
        except SimulationDiverged:
            u = float("inf")
        ok &= m.stable and u <= rig.limits.u_max_V
        if not sc.noise:
            slowest = min(slowest, m.decay_rate_per_s)
        umax = max(umax, u)
    return ok, slowest, umax


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="no cold run, 300 Nelder-Mead evaluations")
    ap.add_argument("--only", default="", metavar="TEXT",
                    help="the structures whose name contains TEXT")
    ap.add_argument("--tuning-only", action="store_true",
                    help="leave out the margin targets and the validation plants")
    ap.add_argument("--no-cold", action="store_true", help="leave out the fresh-process run")
    args = ap.parse_args()
    quick, only = args.quick, args.only
    rig = paper_rig()
    spec = paper_case(1, rig)
    ref = paper_reference(rig)
    x0 = paper_initial_state(rig)
    print(f"machine: {platform.machine()}, Python {platform.python_version()},"
          f" {os.cpu_count()} cores; load average {os.getloadavg()[0]:.1f}")
    print("tuning the paper rig, 30 Hz 0.8-1.8 V sine, robust default + stability margin")
    designs: list[tuple[str, BacksteppingController]] = [
        ("paper law, paper gains", BacksteppingController(spec, PAPER_GAINS, PAPER_SCHEDULE))]
    for name, kw in STRUCTURES.items():
        if only not in name:
            continue
        ctrl = BacksteppingController(spec, **kw)  # type: ignore[arg-type]
        kw_src = "{}" if not kw else ('{"model": DesignModel.parse("orifice+leakage+friction"),'
                                      ' "integral": True, "estimator": "spool"}')
        cold = None if quick or args.no_cold else cold_seconds(kw_src)
        tune(rig, ctrl, ref, TuningOptions(), initial_state=x0)  # compile in this process
        os.environ["BACKSTEP_TUNING_THREADS"] = "1"
        t0, c0 = time.perf_counter(), time.process_time()
        one = tune(rig, ctrl, ref, TuningOptions(), initial_state=x0)
        warm_one, cpu_one = time.perf_counter() - t0, time.process_time() - c0
        del os.environ["BACKSTEP_TUNING_THREADS"]
        t0, c0 = time.perf_counter(), time.process_time()
        res = tune(rig, ctrl, ref, TuningOptions(), initial_state=x0)
        warm, cpu = time.perf_counter() - t0, time.process_time() - c0
        same = one.gains == res.gains and one.objective == res.objective
        t0 = time.perf_counter()
        try:
            sl: TuningResult | None = tune(rig, ctrl, ref, TuningOptions(solver="ipopt"),
                                           initial_state=x0)
            ipopt_failed = ""
        except TuningFailed as exc:  # reported, not hidden: the default falls back the other way
            sl, ipopt_failed = None, str(exc)
        t_sl = time.perf_counter() - t0
        prob = build_problem(rig, ctrl, ref, TuningOptions(), initial_state=x0)
        prob.value(prob.theta0)  # compile the value-only rollouts before timing
        nm = nelder_mead(prob, max_evaluations=300 if quick else 1500)
        print(f"\n{name}: {len(res.scenarios)} scenarios x {prob.n_samples} samples,"
              f" {prob.tmap.n_theta} variables, margin loops {', '.join(prob.margin_names())}")
        print(f"  default on one thread: {warm_one:6.2f} s warm (CPU {cpu_one:.2f} s); on"
              f" {os.cpu_count()} threads {warm:.2f} s (CPU {cpu:.2f} s; {warm_one / warm:.2f}x),"
              f" the same gains and objective: {same}")
        print(f"  default (solver auto: {res.solver.upper()}): {warm:6.2f} s warm"
              + (f", {cold:6.1f} s cold (fresh process, empty cache)" if cold else "")
              + f"; {res.iterations} iterations, {res.evaluations} evaluations, {res.rounds}"
                f" round(s), objective {res.objective:.4e} V^2, {res.status}")
        if sl is None:
            print(f"  IPOPT : {t_sl:6.2f} s warm; FAILED: {ipopt_failed}")
        else:
            print(f"  IPOPT : {t_sl:6.2f} s warm; {sl.iterations} iterations, objective"
                  f" {sl.objective:.4e} V^2, {sl.status}")
        print(f"  Nelder-Mead (same compiled problem, value-only): {nm.wall_time_s:6.2f} s,"
              f" {nm.evaluations} evaluations, objective {nm.objective:.4e} V^2, worst constraint"
              f" {nm.worst_constraint:+.3g}, converged={nm.converged}")
        print(f"  ratio NM/default: time {nm.wall_time_s / warm:.1f}x, objective"
              f" {nm.objective / res.objective:.3f}x" + (
                  "" if sl is None else f"; NM/IPOPT time {nm.wall_time_s / t_sl:.1f}x,"
                  f" objective {nm.objective / sl.objective:.3f}x"))
        designs.append((f"{name}, tuned", ctrl.with_gains(res.gains, res.schedule)))
        print(f"  tuned gains {', '.join(f'{c:.6g}' for c in res.gains)}; schedule {res.schedule}")
    if args.tuning_only:
        return
    print("\ntarget: stable and within u_max in every scenario with every gain x 1.25 and one"
          " more sample of delay than designed for (the delay scenario is that loop already);"
          " strict: the delay scenario with a second sample")
    for name, ctrl in designs:
        ok, slowest, umax = margin_target(rig, ctrl, ref, x0)
        ok2, slowest2, umax2 = margin_target(rig, ctrl, ref, x0, strict=True)
        print(f"  {name:55s} {'meets' if ok else 'FAILS'}: slowest decay {slowest:7.1f} 1/s,"
              f" max |u| {umax:.2f} V; strict: {'meets' if ok2 else 'FAILS'}, {slowest2:7.1f}"
              f" 1/s, {umax2:.3g} V")
    trap = trapezoid(0.8e-3, 1.8e-3, 5.0, 3, 0.1, 100.0)
    print("\nvalidation plants (noise, quantisation, mean of 3 seeds), steady-state peak error [+-V]:")
    print(f"  {'design':55s} {'gains':>32s} {'two-chamber':>12s} {'load-pressure':>14s}"
          f" {'5 Hz trapezoid':>15s}")
    base = None
    for name, ctrl in designs:
        v2 = validation_peak(rig, ctrl, ref, x0, "two-chamber")
        lp = validation_peak(rig, ctrl, ref, x0, "load-pressure")
        tr = validation_peak(rig, dataclasses.replace(ctrl, schedule=ctrl.schedule), trap, x0,
                             "two-chamber", seeds=(0,))
        base = base or v2
        g = ", ".join(f"{c:.0f}" for c in ctrl.gains or ())
        print(f"  {name:55s} {g:>32s} {v2:12.4f} {lp:14.4f} {tr:15.4f}   ({base / v2:.2f}x)")


if __name__ == "__main__":
    np.seterr(all="ignore")
    main()
