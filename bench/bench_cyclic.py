"""Cyclic accuracy with and without compensation (issue 20), Case 1 at 30 Hz, displacement.

The robust-tuned best structure (orifice+leakage+friction, integral action, spool
estimate, C = 444, 1024 x 4: the README's +-0.0092 V row) on both validation plants with
noise and quantisation, seeds 0..4, 1 s (30 cycles) per run:

* per method (none, amplitude/phase, learning, both): steady-state peak/valley error in
  % of range and phase error of the fundamental (final 5 cycles, from the measured
  position as a lab reads it, and from the true position), the cycles until peak/valley
  stay within 0.2 % of range and the phase within 1 deg (each cycle, and the mean of 5
  cycles: the worst seed), and the pointwise steady-state peak error (V, true position:
  the metric of the README);
* the plant's K' off by +-5 % and the specimen's stiffness by +-7.5 % (4 corners);
* the margin loop: gains x 1.25 and one more sample of delay, the compensator designed
  for the nominal loop;
* force control (the load-cell design of the control modes), 100-800 N at 30 Hz;
* the C cost per sample (method of bench_c.py: gcc -O2, golden trajectory replayed, best
  of ``--repeat`` rounds) of step + reference with and without the compensator, and its
  instruction count (valgrind's callgrind, if installed: not disturbed by a shared machine).

Two studies run alone, by flag:

* ``--force-limits``: what limits force control's peak/valley with ``both`` (noise and ADC
  on/off, 16-bit ADCs, the learning's cut-off and gain, a longer run, the law's gains);
* ``--tuning``: the robust-tuned gains scaled (0.6..1.1) and the paper's, without and with
  ``both`` and on each one's margin loop (does tuning for the learning's presence help?).

    .venv/bin/python bench/bench_cyclic.py [--seeds 5] [--duration-s 1.0] [--repeat 30]
    .venv/bin/python bench/bench_cyclic.py --force-limits | --tuning [--seeds 5]
"""

from __future__ import annotations

import argparse
import dataclasses
import shutil
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from backstep.accuracy import AccuracyOptions, accuracy_from_result
from backstep.cyclic import CyclicOptions, cyclic_compensator
from backstep.design import Design
from backstep.export import export_c
from backstep.paper import BEST_STRUCTURE, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.simulation import SimulationDiverged, SimulationOptions, simulate
from backstep.specimen import ScaledSpecimen, paper_case
from backstep.stability import margin_controller
from backstep.validation import ValidationSpecimen, validation_plant

TUNED_GAINS = (444.0, 1024.0, 1024.0, 1024.0, 1024.0)
METHODS = ("none", "amplitude_phase", "learning", "both")
PLANTS = ("two-chamber", "load-pressure")
TARGET = AccuracyOptions(converge_percent=0.2, phase_limit_deg=1.0)
TARGET_MEAN5 = AccuracyOptions(converge_percent=0.2, phase_limit_deg=1.0, converge_window=5)

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "bs_controller.h"
#include "bs_cyclic.h"
#include "golden_bs.h"
/* mode 0: bs_reference + bs_step_measured; 1: the same with the cyclic compensator between
   them (bs_cyclic_reference, bs_cyclic_update). The modes alternate within each round (the
   machine is shared); the best round of each is printed. */
static double run(int mode, bs_real *acc, int *faults) {
  static bs_state s; static bs_cyclic c; bs_real u, yr[5], yc[5];
  struct timespec a, b; unsigned long k, j, n = 50UL;
  clock_gettime(CLOCK_MONOTONIC, &a);
  for (k = 0; k < n; ++k) {
    bs_init(&s); bs_cyclic_init(&c);
    for (j = 0; j < GOLDEN_N; ++j) {
      bs_reference(&s, yr);
      if (mode == 1) {
        bs_cyclic_reference(&c, yr, yc);
        *faults += bs_step_measured(&s, &golden_y[4 * j], yc, &u) != BS_OK;
        (void)bs_cyclic_update(&c, golden_y[4 * j], yr[0]);
      } else {
        *faults += bs_step_measured(&s, &golden_y[4 * j], yr, &u) != BS_OK;
      }
      *acc += u;
    }
  }
  clock_gettime(CLOCK_MONOTONIC, &b);
  return ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)(n * GOLDEN_N);
}
int main(int argc, char **argv) {
  unsigned long r, rounds = 30UL; int faults = 0, mode; bs_real acc = 0;
  double best[2] = {1e30, 1e30}, ns;
  if (argc > 1) { rounds = (unsigned long)atol(argv[1]); }
  for (r = 0; r < rounds; ++r) {
    for (mode = 0; mode < 2; ++mode) {
      ns = run(mode, &acc, &faults);
      if (ns < best[mode]) { best[mode] = ns; }
    }
  }
  printf("%.3f %.3f %d %g\n", best[0], best[1], faults, (double)acc);
  return 0;
}
"""


# Instructions per sample (valgrind's callgrind: independent of the machine's load):
# mode 2 is the empty replay loop, subtracted from modes 0 and 1.
COUNT_HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include "bs_controller.h"
#include "bs_cyclic.h"
#include "golden_bs.h"
int main(int argc, char **argv) {
  static bs_state s; static bs_cyclic c; bs_real u, yr[5], yc[5], acc = 0;
  unsigned long k, j, n = 20UL; int mode = argc > 1 ? atoi(argv[1]) : 0;
  for (k = 0; k < n; ++k) {
    bs_init(&s); bs_cyclic_init(&c);
    for (j = 0; j < GOLDEN_N; ++j) {
      if (mode == 2) { acc += golden_y[4 * j]; continue; }
      bs_reference(&s, yr);
      if (mode == 1) {
        bs_cyclic_reference(&c, yr, yc);
        (void)bs_step_measured(&s, &golden_y[4 * j], yc, &u);
        (void)bs_cyclic_update(&c, golden_y[4 * j], yr[0]);
      } else {
        (void)bs_step_measured(&s, &golden_y[4 * j], yr, &u);
      }
      acc += u;
    }
  }
  printf("%g\n", (double)acc);
  return 0;
}
"""


def _instructions(folder: Path, mode: int) -> int | None:
    exe = shutil.which("valgrind")
    if exe is None:
        return None
    out = subprocess.run([exe, "--tool=callgrind", "--callgrind-out-file=/dev/null",
                          str(folder / "count"), str(mode)], capture_output=True, text=True,
                         check=True).stderr
    line = next(ln for ln in out.splitlines() if "Collected" in ln)
    return int(line.split()[-1])


def force_limits(seeds: int, duration: float) -> None:
    """What limits force control's peak/valley with ``both``: the load cell's noise and
    ADC (off), the learning's cut-off and gain, a longer run, the law's gains (x 1.5)."""
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.reference import SineReference

    rig = paper_rig()
    case1 = paper_case(1, rig)
    mode = ControlMode("force")
    ref = SineReference(30.0, 100.0, 800.0)

    def ctrl_with(scale: float) -> Any:
        c = BacksteppingController(case1, model=DesignModel.richest(rig, mode), integral=True,
                                   estimator="spool", mode=mode)
        return c if scale == 1.0 else c.with_gains(tuple(scale * g for g in c.gains))

    both = CyclicOptions(method="both")
    cases = [  # label, gain scale, options, (noise, ADC), duration factor
        ("default (300 Hz, gamma 0.5)", 1.0, both, (True, True), 1.0),
        ("no noise, no ADC", 1.0, both, (False, False), 1.0),
        ("noise, no ADC", 1.0, both, (True, False), 1.0),
        ("ADC, no noise", 1.0, both, (False, True), 1.0),
        ("cut-off 150 Hz", 1.0, CyclicOptions(method="both", cutoff_Hz=150.0), (True, True), 1.0),
        ("learning gain 0.3", 1.0, CyclicOptions(method="both", learning_gain=0.3), (True, True),
         1.0),
        ("learning gain 0.8", 1.0, CyclicOptions(method="both", learning_gain=0.8), (True, True),
         1.0),
        ("2x as long", 1.0, both, (True, True), 2.0),
        ("2x as long, gain 0.3", 1.0, CyclicOptions(method="both", learning_gain=0.3),
         (True, True), 2.0),
        ("law gains x 0.7", 0.7, both, (True, True), 1.0),
        ("law gains x 1.15", 1.15, both, (True, True), 1.0),
        ("16-bit ADCs", 1.0, both, (True, True), 1.0),
        ("16-bit ADCs, gain 0.3, 2x long", 1.0, CyclicOptions(method="both", learning_gain=0.3),
         (True, True), 2.0),
    ]
    rig16 = dataclasses.replace(rig, sensors=dataclasses.replace(
        rig.sensors, adc_step_V=20.0 / 2**16))
    step_pct = 100 * rig.sensors.adc_step_V / rig.sensors.force_V_per_N / 700.0
    print(f"\nthe load cell's ADC step: {rig.sensors.adc_step_V / rig.sensors.force_V_per_N:.3g} N"
          f" = {step_pct:.3g} % of the 700 N range; noise {rig.sensors.force_noise_N:g} N (1 sigma)")
    for variant in PLANTS:
        plants = {id(rig): _plant(rig, case1, variant), id(rig16): _plant(rig16, case1, variant)}
        print(f"\nforce limits on the {variant} plant, both, seeds 0..{seeds - 1}"
              f" (steady: the final 5 cycles; true specimen force)")
        print("  case                          pv_true%  pv_meas%  pv_true% (median of the last"
              " 10 cycles)  peak_N")
        for label, scale, opts, noisy, dur in cases:
            ctrl = ctrl_with(scale)
            r = rig16 if label.startswith("16-bit") else rig
            try:
                comp = cyclic_compensator(r, ctrl, ref, opts)
            except ValueError as exc:
                print(f"  {label:30s} refused: {exc}")
                continue
            rows = []
            for seed in range(seeds):
                res = simulate(r, ctrl, ref, plant=plants[id(r)], cyclic=comp, options=SimulationOptions(
                    duration_s=duration * dur, noise=noisy[0], quantise=noisy[1], seed=seed))
                true = accuracy_from_result(res, ref, TARGET_MEAN5, signal="true")
                meas = accuracy_from_result(res, ref, TARGET_MEAN5)
                rows.append((true.steady()["peak_valley_error_pct"],
                             meas.steady()["peak_valley_error_pct"],
                             float(np.median(true.peak_valley_error_pct[-10:])),
                             res.metrics.steady_state_peak_error_output))
            a = np.array(rows).mean(axis=0)
            print(f"  {label:30s} {a[0]:7.3f}   {a[1]:7.3f}   {a[2]:7.3f}                  {a[3]:6.2f}")


def tuning_study(seeds: int, duration: float) -> None:
    """Does tuning the law for the learning's presence help? Case 1 displacement on the
    two-chamber plant: the robust-tuned gains scaled (a 1-D re-simulation search with the
    compensator active) and the paper's untuned gains, each without and with ``both``,
    and with ``both`` on its margin loop (gains x 1.25, one more sample of delay)."""
    rig = paper_rig()
    case1 = paper_case(1, rig)
    plant = _plant(rig, case1, "two-chamber")
    sets = [("paper (untuned)", BEST_STRUCTURE.controller(case1))]
    sets += [(f"tuned x {k:g}", BEST_STRUCTURE.controller(
        case1, gains=tuple(k * g for g in TUNED_GAINS))) for k in (0.6, 0.8, 0.9, 1.0, 1.1)]
    print(f"\ntuning with the learning present: two-chamber plant, Case 1, seeds 0..{seeds - 1},"
          f" {duration:g} s")
    print("  gains            rho(margin)  " + HEAD.strip())
    for label, ctrl in sets:
        try:
            comp = cyclic_compensator(rig, ctrl, paper_reference(rig), CyclicOptions(method="both"),
                                      check_plants=(plant,))
        except ValueError as exc:
            print(f"  {label:16s} refused: {exc}")
            continue
        st = comp.stability
        rho = max([st.spectral_radius_margin, *[max(v) for v in st.checked_plants.values()]])
        for method, c, loop in (("none", None, ctrl), ("both", comp, ctrl),
                                ("both, margin loop", comp, margin_controller(ctrl))):
            rows = [_run(rig, loop, plant, c, seed, duration) for seed in range(seeds)]
            print(f"  {label:16s} {rho:6.2f}  {method:18s} {_summary(rows)}")


def _plant(rig: Any, specimen: Any, variant: str) -> Any:
    return validation_plant(rig, ValidationSpecimen(backbone=specimen), variant=variant)


def _run(rig: Any, ctrl: Any, plant: Any, comp: Any, seed: int, duration: float,
         pp: np.ndarray | None = None) -> dict[str, float] | None:
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=duration, noise=True, quantise=True, seed=seed,
                             initial_state=paper_initial_state(rig))
    try:
        res = simulate(rig, ctrl, ref, plant=plant, options=opts, cyclic=comp,
                       plant_parameters=pp)
    except SimulationDiverged:
        return None
    meas = accuracy_from_result(res, ref, TARGET)
    true = accuracy_from_result(res, ref, TARGET, signal="true")
    mean5 = accuracy_from_result(res, ref, TARGET_MEAN5, signal="true")
    s, st = meas.steady(), true.steady()
    return {"pv_meas_pct": s["peak_valley_error_pct"], "pv_true_pct": st["peak_valley_error_pct"],
            "phase_deg": st["phase_error_deg"],
            "cycles": np.nan if true.cycles_to_converge is None else true.cycles_to_converge,
            "cycles5": np.nan if mean5.cycles_to_converge is None else mean5.cycles_to_converge,
            "peak_V": res.metrics.steady_state_peak_error_V}


def _summary(rows: list[dict[str, float] | None]) -> str:
    ok = [r for r in rows if r is not None]
    if not ok:
        return "diverged"
    m = {k: np.array([r[k] for r in ok]) for k in ok[0]}
    def conv(cyc: np.ndarray) -> str:
        return (f"{int(np.nanmax(cyc))}" if np.all(np.isfinite(cyc)) else
                f"{int(np.sum(~np.isfinite(cyc)))}/{cyc.size} never")

    return (f"{m['pv_meas_pct'].mean():6.3f} {m['pv_true_pct'].mean():6.3f} +-{m['pv_true_pct'].std():.3f}"
            f" {m['phase_deg'].mean():6.3f} {conv(m['cycles']):>9} {conv(m['cycles5']):>9}"
            f" {m['peak_V'].mean():8.4f} +-{m['peak_V'].std():.4f}"
            + (f"  ({len(rows) - len(ok)} diverged)" if len(ok) < len(rows) else ""))


HEAD = ("  method              pv_meas%  pv_true%  (std)  phase_deg  cycles<=0.2%/1deg"
        " (each, 5-cycle mean)  peak_V (std)")


def accuracy_tables(seeds: int, duration: float) -> dict[str, Any]:
    rig = paper_rig()
    case1 = paper_case(1, rig)
    ctrl = BEST_STRUCTURE.controller(case1, gains=TUNED_GAINS)
    ref = paper_reference(rig)
    comps: dict[str, Any] = {"none": None}
    vplants = tuple(_plant(rig, case1, v) for v in PLANTS)
    for method in METHODS[1:]:
        t0 = time.perf_counter()
        comps[method] = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method=method),
                                           check_plants=vplants)
        stab = comps[method].stability
        checked = "" if stab is None else ", ".join(
            f"{k} {a:.3g}/{b:.3g}" for k, (a, b) in stab.checked_plants.items())
        print(f"  built {method} in {time.perf_counter() - t0:.2f} s" + (
            "" if stab is None else f": learning rho {stab.spectral_radius_model:.3g} (model),"
                                    f" {stab.spectral_radius_margin:.3g} (margin loop);"
                                    f" nominal/margin loop on {checked};"
                                    f" harmonics {stab.harmonics[0]}..{stab.harmonics[-1]}"))
    out: dict[str, Any] = {}
    for variant in PLANTS:
        plant = _plant(rig, case1, variant)
        print(f"\n{variant} plant, Case 1 at 30 Hz, seeds 0..{seeds - 1}, {duration:g} s"
              f" (final 5 cycles; pv = max |peak|, |valley| error, % of range)")
        print(HEAD)
        for method in METHODS:
            rows = [_run(rig, ctrl, plant, comps[method], s, duration) for s in range(seeds)]
            out[f"{variant}/{method}"] = rows
            print(f"  {method:18s} {_summary(rows)}")
        # K' +-5 % and stiffness +-7.5 % in the plant (the controller keeps its values)
        print(f"  K' +-5 %, stiffness +-7.5 % (4 corners x seeds 0..{min(seeds, 2) - 1}):")
        pivot = 0.5 * sum(case1.valid_range_m)
        for method in ("none", "amplitude_phase", "both"):
            rows = []
            for ks in (0.925, 1.075):
                spec = ScaledSpecimen(valid_range_m=case1.valid_range_m, base=case1,
                                      pivot_m=pivot, scale=ks)
                p = _plant(rig, spec, variant)
                for kf in (0.95, 1.05):
                    pp = p.parameters.copy()
                    pp[p.parameter_names.index("flow_gain_m3_per_s")] *= kf
                    rows += [_run(rig, ctrl, p, comps[method], s, duration, pp)
                             for s in range(min(seeds, 2))]
            out[f"{variant}/perturbed/{method}"] = rows
            print(f"  {method:18s} {_summary(rows)}")
        print("  margin loop (gains x 1.25, one more sample of delay; compensator of the"
              " nominal loop):")
        mctrl = margin_controller(ctrl)
        for method in ("none", "amplitude_phase", "both"):
            rows = [_run(rig, mctrl, plant, comps[method], s, duration)
                    for s in range(min(seeds, 2))]
            out[f"{variant}/margin/{method}"] = rows
            print(f"  {method:18s} {_summary(rows)}")
    return out


def force_tables(seeds: int, duration: float) -> None:
    """Force control (the modes' load-cell design: richest model, integral, spool, default
    gains), Case 1, 100-800 N at 30 Hz: per method on both plants."""
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.reference import SineReference

    rig = paper_rig()
    case1 = paper_case(1, rig)
    mode = ControlMode("force")
    ctrl = BacksteppingController(case1, model=DesignModel.richest(rig, mode), integral=True,
                                  estimator="spool", mode=mode)
    ref = SineReference(30.0, 100.0, 800.0)
    comps = {"none": None, **{m: cyclic_compensator(rig, ctrl, ref, CyclicOptions(method=m))
                              for m in ("amplitude_phase", "both")}}
    for variant in PLANTS:
        plant = _plant(rig, case1, variant)
        print(f"\nforce control on the {variant} plant, 100-800 N at 30 Hz, seeds 0..{seeds - 1},"
              f" {duration:g} s (pv and peak on the specimen force; peak in N)")
        print("  method              pv_meas%  pv_true%  phase_deg  cycles (5-mean)  peak_N")
        for method, comp in comps.items():
            rows = []
            for seed in range(seeds):
                res = simulate(rig, ctrl, ref, plant=plant, cyclic=comp, options=SimulationOptions(
                    duration_s=duration, noise=True, quantise=True, seed=seed))
                meas = accuracy_from_result(res, ref, TARGET_MEAN5)
                true = accuracy_from_result(res, ref, TARGET_MEAN5, signal="true")
                rows.append((meas.steady()["peak_valley_error_pct"],
                             true.steady()["peak_valley_error_pct"],
                             true.steady()["phase_error_deg"],
                             np.nan if true.cycles_to_converge is None else true.cycles_to_converge,
                             res.metrics.steady_state_peak_error_output))
            a = np.array(rows)
            cyc = (f"{int(np.nanmax(a[:, 3]))}" if np.all(np.isfinite(a[:, 3])) else
                   f"{int(np.sum(~np.isfinite(a[:, 3])))}/{len(rows)} never")
            print(f"  {method:18s} {a[:, 0].mean():6.3f}  {a[:, 1].mean():6.3f}    {a[:, 2].mean():6.3f}"
                  f"  {cyc:>12}  {a[:, 4].mean():7.2f}")


def c_cost(repeat: int) -> None:
    rig = paper_rig()
    ctrl = BEST_STRUCTURE.controller(paper_case(1, rig), gains=TUNED_GAINS)
    design = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
    print("\nC per sample (gcc -O2, bs_reference + bs_step_measured, with: + bs_cyclic_reference"
          " + bs_cyclic_update; best of rounds)")
    for method, cutoff in (("amplitude_phase", 300.0), ("learning", 300.0), ("both", 300.0),
                           ("both", 200.0), ("learning", 150.0), ("learning", 100.0)):
        for precision in ("float64", "float32"):
            with tempfile.TemporaryDirectory() as tmp:
                folder = Path(tmp) / "c"
                export_c(design, folder, precision=precision, analyse=False,
                         cyclic=CyclicOptions(method=method, cutoff_Hz=cutoff))
                (folder / "bench.c").write_text(HARNESS)
                srcs = [str(folder / f) for f in ("bs_controller.c", "bs_casadi.c", "bs_cyclic.c",
                                                  "bench.c")]
                subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(folder / "bench"), *srcs,
                                "-lm"], check=True)
                out = subprocess.run([str(folder / "bench"), str(repeat)],
                                     capture_output=True, text=True, check=True).stdout
                ns = [float(v) for v in out.split()[:2]]
                (folder / "count.c").write_text(COUNT_HARNESS)
                subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(folder / "count"),
                                *srcs[:-1], str(folder / "count.c"), "-lm"], check=True)
                counts = [_instructions(folder, m) for m in (2, 0, 1)]
                per = None if None in counts else [
                    (c - counts[0]) / (20 * 1000) for c in counts[1:]]  # type: ignore[operator]
                label = method if method == "amplitude_phase" else f"{method} {cutoff:g} Hz"
                print(f"  {label:16s} {precision}: without {ns[0]:7.1f} ns, with {ns[1]:7.1f} ns,"
                      f" ratio {ns[1] / ns[0]:.2f}x" + ("" if per is None else
                      f"; instructions/sample {per[0]:.0f} -> {per[1]:.0f},"
                      f" ratio {per[1] / per[0]:.2f}x"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration-s", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--skip-c", action="store_true")
    ap.add_argument("--c-only", action="store_true")
    ap.add_argument("--force-limits", action="store_true",
                    help="only the force-control study: what limits peak/valley")
    ap.add_argument("--tuning", action="store_true",
                    help="only the study of tuning the law with the learning present")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.tuning:
        tuning_study(args.seeds, args.duration_s)
    if args.force_limits:
        force_limits(args.seeds, args.duration_s)
    if args.force_limits or args.tuning:
        print(f"\nwall time {time.perf_counter() - t0:.0f} s")
        return
    if not args.c_only:
        accuracy_tables(args.seeds, args.duration_s)
        force_tables(args.seeds, args.duration_s)
    if not args.skip_c:
        c_cost(args.repeat)
    print(f"\nwall time {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
