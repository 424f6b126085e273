"""Identification: accuracy and wall time from 2 s and 0.5 s logs, and what it buys the design.

Truths: the two off-preset rigs of :mod:`backstep.identification.truths` (every hydraulic
value 3-20 % off the paper preset), logs simulated on their load-pressure validation plant
(the identified model's structure) with sensor noise and 12-bit quantisation, five noise
seeds each; identification starts from the paper preset. Then logs of their two-chamber
validation plant (a structure the identified model does not share). Then robust tuning on
the identified rigs, on the true values and on the preset, each design judged on the true
rig's two validation plants (noise, quantisation; 30 Hz paper test, Case 1).

    .venv/bin/python bench/bench_identify.py [--quick] [--design-only] [--supply]
"""

from __future__ import annotations

import argparse
import math
import os
import platform
import time

import numpy as np

from backstep.excitation import ExcitationOptions, design_experiment, run_experiment
from backstep.identification import IdentificationOptions, identify
from backstep.identification.model import IDENTIFIED_NAMES
from backstep.identification.truths import off_preset_rig, truth_values
from backstep.models import DesignModel
from backstep.paper import paper_initial_state, paper_reference
from backstep.rig import Rig, paper_rig
from backstep.simulation import BacksteppingController, SimulationOptions, simulate
from backstep.specimen import paper_case
from backstep.validation import TwoChamberOptions, validation_plant

SHORT = {"mass_kg": "M", "damping_N_s_per_m": "b", "area_m2": "A", "bulk_modulus_Pa": "beta_e",
         "flow_gain_m3_per_s": "K'", "valve_gain_per_V": "K", "valve_natural_frequency_Hz": "f_n",
         "valve_damping_ratio": "zeta", "supply_pressure_Pa": "P_s",
         "leakage_m3_per_s_Pa": "C_L", "coulomb_friction_N": "F_c", "spool_null_bias": "x_0 *",
         "flow_gain_asymmetry": "a *"}
#: Zero in the load-pressure plant: reported as values (% of opening, % points), not errors.
OFFSETS = ("spool_null_bias", "flow_gain_asymmetry")


def accuracy(duration: float, seeds: int, slope: float) -> Rig:
    preset = paper_rig()
    t0 = time.perf_counter()
    exp = design_experiment(preset, ExcitationOptions(duration_s=duration, dither_slope=slope))
    print(f"\n### {duration:g} s logs (fit {0.8 * duration:g} s, held out {0.2 * duration:g} s);"
          f" experiment designed in {time.perf_counter() - t0:.1f} s: max |P_L|"
          f" {exp.predicted['max_abs_pressure_fraction']:.2f} P_s, max |u|"
          f" {exp.predicted['max_abs_command_V']:.2f} V, {exp.predicted['velocity_reversals']:.0f}"
          f" velocity reversals")
    errors: dict[str, list[float]] = {n: [] for n in IDENTIFIED_NAMES}
    zscores: dict[str, list[float]] = {n: [] for n in IDENTIFIED_NAMES}
    start_errors: dict[str, list[float]] = {n: [] for n in IDENTIFIED_NAMES}
    walls, solves, iters, costs, ee_times, spreads = [], [], [], [], [], []
    first_rig = None
    for which in ("A", "B"):
        truth = off_preset_rig(which)
        expected = truth_values(truth, preset)
        for seed in range(seeds):
            log = run_experiment(exp, rig=truth, plant="load-pressure", seed=seed)
            t1 = time.perf_counter()
            res = identify(log, preset)
            walls.append(time.perf_counter() - t1)
            spreads.append(res.timings_s.get("spread", 0.0))
            solves.append(res.timings_s["solve"])
            iters.append(res.fit.iterations)
            costs.append(res.cost_per_residual)
            ee_times.append(res.timings_s["equation_error"])
            for p in res.parameters:
                assert p.value is not None and p.standard_error is not None
                zscores[p.name].append((p.value - expected[p.name]) / p.standard_error)
                if p.name in OFFSETS:  # none in this plant: errors in % of opening / points
                    errors[p.name].append(100 * p.value)
                    start_errors[p.name].append(100 * res.start.parameters[p.name])
                    continue
                errors[p.name].append(100 * (p.value / expected[p.name] - 1))
                start_errors[p.name].append(100 * (res.start.parameters[p.name] / expected[p.name] - 1))
            if first_rig is None:
                first_rig = res.rig(preset)
            print(f"  rig {which} seed {seed}: {walls[-1]:5.2f} s ({res.fit.iterations} iterations,"
                  f" {res.fit.status}), cost {res.cost_per_residual:.3f} per residual, worst"
                  f" {max(IDENTIFIED_NAMES, key=lambda n: abs(errors[n][-1]))}"
                  f" {max(abs(errors[n][-1]) for n in IDENTIFIED_NAMES):.2f} %")
    print(f"  wall time per identification: median {np.median(walls):.2f} s, max {max(walls):.2f} s"
          f" (solve median {np.median(solves):.2f} s; {min(iters)}-{max(iters)} IPOPT iterations;"
          f" the first call includes building the NLP); cost per residual"
          f" {min(costs):.3f}..{max(costs):.3f}; the effective values' window spread"
          f" {100 * np.median(np.array(spreads) / np.array(walls)):.0f} % of the wall time (median)")
    print(f"  {'parameter':8s} {'max |err| %':>11s} {'RMS err %':>10s} {'RMS z':>6s}"
          f" {'eq.-error start: max |err| %':>29s}")
    for n in IDENTIFIED_NAMES:
        e = np.abs(errors[n])
        print(f"  {SHORT[n]:8s} {e.max():11.2f} {np.sqrt(np.mean(e**2)):10.2f}"
              f" {np.sqrt(np.mean(np.square(zscores[n]))):6.2f} {np.max(np.abs(start_errors[n])):29.1f}")
    target = 2.0 if duration >= 2 else 3.0
    over = [SHORT[n] for n in IDENTIFIED_NAMES
            if n not in OFFSETS and np.max(np.abs(errors[n])) > target]
    print("  (* zero in this plant: max |value| in % of opening / % points)")
    print(f"  target: every parameter within {target:g} % -> "
          + ("met" if not over else f"not met for {', '.join(over)}")
          + f"; equation-error start {np.median(ee_times) * 1e3:.0f} ms")
    assert first_rig is not None
    return first_rig


def default_structure(rig: Rig, gains=None, schedule=None) -> BacksteppingController:  # type: ignore[no-untyped-def]
    """The CLI's default controller on this rig: the richest design model the rig file
    provides, integral action, the spool estimate."""
    kw: dict = {} if schedule is None else {"schedule": schedule}
    if gains is not None:
        kw["gains"] = gains
    return BacksteppingController(paper_case(1, rig), model=DesignModel.richest(rig),
                                  integral=True, estimator="spool", **kw)


SEEDS = range(5)


def validation_peak(rig: Rig, gains: tuple[float, ...], schedule, plant) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Mean and standard deviation over 5 noise seeds of the steady-state peak error."""
    peaks = [simulate(rig, default_structure(rig, gains, schedule), paper_reference(rig),
                      plant=plant,
                      options=SimulationOptions(duration_s=0.5, noise=True, quantise=True,
                                                seed=seed, initial_state=paper_initial_state(rig))
                      ).metrics.steady_state_peak_error_V for seed in SEEDS]
    return float(np.mean(peaks)), float(np.std(peaks))


def two_chamber(seeds: int, slope: float) -> Rig:
    """Logs of the two-chamber validation plant (the default judge): a structure the
    identified model does not share (two chambers off mid-stroke, four metering edges with a
    null opening and tank pressure, Stribeck friction, a velocity-limited valve)."""
    preset = paper_rig()
    exp = design_experiment(preset, ExcitationOptions(duration_s=2.0, dither_slope=slope))
    o = TwoChamberOptions()
    print(f"\n### two-chamber truth (2 s logs), structure not shared; its null bias"
          f" {100 * o.spool_null_bias:g} %, flow-gain asymmetry {100 * o.flow_gain_asymmetry:g} %")
    first = None
    for which in ("A", "B"):
        truth = off_preset_rig(which)
        expected = truth_values(truth, preset)
        for seed in range(seeds):
            log = run_experiment(exp, rig=truth, plant="validation", seed=seed)
            t1 = time.perf_counter()
            res = identify(log, preset)
            wall = time.perf_counter() - t1
            err = {p.name: 100 * (p.value / expected[p.name] - 1) for p in res.parameters
                   if p.name not in ("spool_null_bias", "flow_gain_asymmetry")}
            fits = {m: {f.signal: f.fit_percent for f in fs} for m, fs in res.held_out.fits.items()}
            core = max(abs(err[n]) for n in ("mass_kg", "damping_N_s_per_m", "area_m2",
                                             "bulk_modulus_Pa", "flow_gain_m3_per_s",
                                             "valve_gain_per_V", "valve_natural_frequency_Hz",
                                             "valve_damping_ratio"))
            expected.update(spool_null_bias=o.spool_null_bias,
                            flow_gain_asymmetry=o.flow_gain_asymmetry)
            cover = "; ".join(
                f"{SHORT[n]} |err|/sigma {abs(p.value - expected[n]) / p.fit_standard_error:.3g}"
                f" -> {abs(p.value - expected[n]) / p.standard_error:.3g} (x{p.inflation:.3g})"
                for n in ("supply_pressure_Pa", "leakage_m3_per_s_Pa", "coulomb_friction_N",
                          "spool_null_bias", "flow_gain_asymmetry")
                if (p := res.estimate(n)).standard_error and p.fit_standard_error
                and p.value is not None)
            print(f"  rig {which} seed {seed}: effective values, fit sigma -> stated: {cover}")
            print(f"  rig {which} seed {seed}: {wall:.2f} s, {res.fit.status}, cost"
                  f" {res.cost_per_residual:.2f} (held out {res.held_out.cost_per_residual:.2f});"
                  f" M..zeta within {core:.2f} %; P_s {err['supply_pressure_Pa']:+.1f} %, C_L"
                  f" {err['leakage_m3_per_s_Pa']:+.0f} %, F_c {err['coulomb_friction_N']:+.0f} %;"
                  f" bias {100 * res.value('spool_null_bias'):.3f} %, asymmetry"
                  f" {100 * res.value('flow_gain_asymmetry'):.2f} %; held-out pressure fit"
                  f" {fits['physical']['pressure']:.1f} % (design model {fits['design']['pressure']:.1f} %)")
            if first is None:
                first = res.rig(preset)
    assert first is not None
    return first


def design(identified: dict[str, Rig]) -> None:
    from tuning import TuningOptions, tune

    truth = off_preset_rig("A")
    print("\n### robust designs (the default: richest design model, integral action, spool"
          " estimate; scenarios from the rig's standard errors where it has them) judged on"
          " the true rig's validation plants (rig A; 30 Hz 0.8-1.8 V, Case 1, noise and"
          " quantisation, 0.5 s)")
    designs = {}
    for label, rig in (("true values", truth), ("identified, load-pressure log", identified["lp"]),
                       ("identified, two-chamber log", identified["2c"]),
                       ("paper preset (no identification)", paper_rig())):
        t0 = time.perf_counter()
        res = tune(rig, default_structure(rig), paper_reference(rig), TuningOptions(),
                   initial_state=paper_initial_state(rig))
        designs[label] = (rig, res)
        print(f"  tuned on {label:33s}: C = {', '.join(f'{c:.0f}' for c in res.gains)};"
              f" {res.status}, {time.perf_counter() - t0:.1f} s")
    for plant_name, plant in (("load-pressure", validation_plant(truth, variant="load-pressure")),
                              ("two-chamber", validation_plant(truth))):
        stats = {label: validation_peak(rig, res.gains, res.schedule, plant)
                 for label, (rig, res) in designs.items()}
        peaks = {k: v[0] for k, v in stats.items()}
        print(f"  on the {plant_name} plant (mean (std) of {len(SEEDS)} noise seeds): "
              + "; ".join(f"{k} +-{m:.4f} ({sd:.4f}) V" for k, (m, sd) in stats.items()))
        key = "identified, load-pressure log" if plant_name == "load-pressure" else \
            "identified, two-chamber log"
        ratio = peaks[key] / peaks["true values"]
        print(f"    {key} / true values: {ratio:.3f} (target: at most 10 % worse ->"
              f" {'met' if ratio <= 1.1 else 'not met'}); preset / true values:"
              f" {peaks['paper preset (no identification)'] / peaks['true values']:.2f}")


def supply_pressure(seeds: int, slope: float, design_too: bool) -> None:
    """Issue 21 item 1: rigs whose P_s is off the preset, identified with no value typed in.

    The |P_L| rule is judged against the P_s the log implies. First a scan (rig A with P_s
    1-3x the preset: how low a pressure fraction still shows P_s), then the plain workflow
    (excite on the preset -> log -> identify -> tune) on rig A with P_s 0.7x and 1.3x the
    preset's, each design judged against one tuned on the true values.
    """
    from backstep.identification import check_log

    preset = paper_rig()
    exp = design_experiment(preset, ExcitationOptions(duration_s=2.0, dither_slope=slope))
    print("\n### supply pressure off the preset (rig A otherwise; 2 s logs, load-pressure plant,"
          " the experiment designed on the preset)")
    print(f"  {'P_s / preset':>12s} {'seed':>4s} {'|P_L|/P_s true':>14s} {'/ implied':>9s}"
          f" {'check':>7s} {'P_s err %':>9s} {'sigma %':>7s} {'worst other %':>13s}")
    for factor in (1.0, 1.3, 1.6, 2.0, 2.5, 3.0):
        truth = off_preset_rig("A").with_parameters(
            supply_pressure_Pa=factor * preset.supply_pressure_Pa)
        expected = truth_values(truth, preset)
        for seed in range(seeds):
            log = run_experiment(exp, rig=truth, plant="load-pressure", seed=seed)
            check = check_log(log, preset)
            true_frac = float(np.max(np.abs(log.pressure_Pa))) / truth.supply_pressure_Pa
            lacks = "lacks" if check.lacks else "passes"
            res = identify(log, preset, IdentificationOptions(partial=True))
            p = res.estimate("supply_pressure_Pa")
            assert p.value is not None
            others = max(abs(res.value(n) / expected[n] - 1) for n in IDENTIFIED_NAMES
                         if n not in OFFSETS and n != "supply_pressure_Pa")
            print(f"  {factor:12.2f} {seed:4d} {true_frac:14.3f} {check.pressure_fraction:9.3f}"
                  f" {lacks:>7s} {100 * (p.value / expected['supply_pressure_Pa'] - 1):+9.2f}"
                  f" {100 * (p.standard_error or math.nan) / p.value:7.2f} {100 * others:13.2f}")
    if not design_too:
        return
    from tuning import TuningOptions, tune

    print("\n  the plain workflow (excite on the preset -> identify, no --partial, no value typed"
          " in -> robust tune) against a design tuned on the true values, judged on the true"
          " rig's plant the log came from (30 Hz paper test, Case 1, 5 noise seeds):")
    for factor in (0.7, 1.3):
        truth = off_preset_rig("A").with_parameters(
            supply_pressure_Pa=factor * preset.supply_pressure_Pa)
        t0 = time.perf_counter()
        true_res = tune(truth, default_structure(truth), paper_reference(truth), TuningOptions(),
                        initial_state=paper_initial_state(truth))
        t_true = time.perf_counter() - t0
        for plant_name, kind in (("load-pressure", "load-pressure"), ("two-chamber", "validation")):
            log = run_experiment(exp, rig=truth, plant=kind, seed=0)
            check = check_log(log, preset)
            try:
                res = identify(log, preset)
            except Exception as exc:  # the workflow's outcome is what is measured
                print(f"  P_s {factor:g}x, {plant_name} log: identify refused it: {exc}")
                continue
            rig = res.rig(preset)
            t1 = time.perf_counter()
            id_res = tune(rig, default_structure(rig), paper_reference(rig), TuningOptions(),
                          initial_state=paper_initial_state(rig))
            t_id = time.perf_counter() - t1
            plant = validation_plant(truth, variant="load-pressure") \
                if kind == "load-pressure" else validation_plant(truth)
            m_true, s_true = validation_peak(truth, true_res.gains, true_res.schedule, plant)
            m_id, s_id = validation_peak(rig, id_res.gains, id_res.schedule, plant)
            ratio = m_id / m_true
            ps_err = 100 * (res.value("supply_pressure_Pa") / truth.supply_pressure_Pa - 1)
            print(f"  P_s {factor:g}x ({truth.supply_pressure_Pa / 1e6:.3g} MPa), {plant_name} log:"
                  f" |P_L| {100 * check.pressure_fraction:.1f} % of the implied"
                  f" {check.supply_pressure_Pa / 1e6:.3g} MPa ({check.supply_pressure_source}),"
                  f" {100 * float(np.max(np.abs(log.pressure_Pa))) / preset.supply_pressure_Pa:.1f} %"
                  f" of the preset's; identified P_s {ps_err:+.1f} %, cost"
                  f" {res.cost_per_residual:.2f}; design +-{m_id:.4f} ({s_id:.4f}) V against"
                  f" +-{m_true:.4f} ({s_true:.4f}) V tuned on the true values: {ratio:.3f}"
                  f" (target <= 1.10 -> {'met' if ratio <= 1.1 else 'not met'}); tunes"
                  f" {t_true:.0f} s / {t_id:.0f} s")


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("--quick", action="store_true", help="two seeds, no design")
    parser.add_argument("--design-only", action="store_true",
                        help="one identification per log kind, then the designs")
    parser.add_argument("--dither-slope", type=float, default=ExcitationOptions().dither_slope,
                        help="dither amplitudes as (f / 50 Hz)^slope")
    parser.add_argument("--supply", action="store_true",
                        help="only the supply-pressure cases (P_s off the preset; issue 21)")
    args = parser.parse_args()
    print(f"machine: {platform.machine()}, Python {platform.python_version()}, {os.cpu_count()}"
          f" cores; load average {os.getloadavg()[0]:.2f}; dither slope {args.dither_slope:g}")
    if args.supply:
        supply_pressure(1 if args.quick else 2, args.dither_slope, not args.quick)
        return
    if args.design_only:
        design({"lp": accuracy(2.0, 1, args.dither_slope), "2c": two_chamber(1, args.dither_slope)})
        return
    seeds = 2 if args.quick else 5
    identified = {"lp": accuracy(2.0, seeds, args.dither_slope)}
    accuracy(0.5, seeds, args.dither_slope)
    identified["2c"] = two_chamber(2, args.dither_slope)
    if not args.quick:
        design(identified)


if __name__ == "__main__":
    main()
