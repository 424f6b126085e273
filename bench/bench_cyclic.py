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
* force control (the load-cell design of the control modes, spool and Kalman estimate,
  the compensator's gains 0.5 and the force default), 100-800 N at 30 Hz;
* the C cost per sample (method of bench_c.py: gcc -O2, golden trajectory replayed, best
  of ``--repeat`` rounds) of step + reference with and without the compensator, and its
  instruction count (valgrind's callgrind, if installed: not disturbed by a shared machine),
  the mean per sample and by kind of sample (over the blend, after it, and a cycle's last
  sample, where the update runs: the worst sample).

Two studies run alone, by flag:

* ``--force-limits [--force-estimator spool|kalman]``: what limits force control's
  peak/valley with ``both`` (noise and ADC on/off, the compensator's gains and cut-off, a
  longer run, the law's gains);
* ``--force-noise``: which transducer's noise sets the force floor (the compensator learned
  without noise and frozen; each sensor's noise alone), spool and Kalman estimates;
* ``--force-only``: the force tables alone (spool / Kalman estimate, compensator gains);
* ``--force-steady --duration-s 4``: force control's steady state as a distribution over
  cycles 21 on (mean, percentiles, the share of 5-cycle means above 0.2 %);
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


# Instructions per sample by kind of sample (callgrind's collection toggled around the
# samples of one kind only; needs valgrind's callgrind.h): a dry run marks each sample as
# over the blend (1), after it (2) or a cycle's last sample with an update (3: the worst,
# where the update and the learning matrix run; the first cycle's end, before any update, is
# apart). Modes 1 / 0 as above, on the same samples; the difference is the compensator's.
KIND_HARNESS = r"""
#include <stdio.h>
#include <stdlib.h>
#include <valgrind/callgrind.h>
#include "bs_controller.h"
#include "bs_cyclic.h"
#include "golden_bs.h"
static int kind[GOLDEN_N];
int main(int argc, char **argv) {
  static bs_state s; static bs_cyclic c; bs_real u, yr[5], yc[5], acc = 0;
  unsigned long j; int mode = atoi(argv[1]), want = atoi(argv[2]), ends = 0, n = 0, r, blend;
  bs_init(&s); bs_cyclic_init(&c);
  for (j = 0; j < GOLDEN_N; ++j) {
    blend = c.k - c.start < BS_CYC_BLEND_SAMPLES;
    bs_reference(&s, yr); bs_cyclic_reference(&c, yr, yc);
    (void)bs_step_measured(&s, &golden_y[4 * j], yc, &u);
    r = bs_cyclic_update(&c, golden_y[4 * j], yr[0]);
    kind[j] = r == 1 ? (ends++ > 0 ? 3 : 4) : (blend ? 1 : 2);
  }
  bs_init(&s); bs_cyclic_init(&c);
  for (j = 0; j < GOLDEN_N; ++j) {
    if (kind[j] == want) { CALLGRIND_TOGGLE_COLLECT; ++n; }
    bs_reference(&s, yr);
    if (mode == 1) {
      bs_cyclic_reference(&c, yr, yc);
      (void)bs_step_measured(&s, &golden_y[4 * j], yc, &u);
      (void)bs_cyclic_update(&c, golden_y[4 * j], yr[0]);
    } else {
      (void)bs_step_measured(&s, &golden_y[4 * j], yr, &u);
    }
    acc += u;
    if (kind[j] == want) { CALLGRIND_TOGGLE_COLLECT; }
  }
  printf("%d %g\n", n, (double)acc);
  return 0;
}
"""


def _kind_instructions(folder: Path, srcs: list[str]) -> dict[str, float] | None:
    """The compensator's instructions per sample over the blend, after it and at a cycle's
    end (with its update): callgrind around those samples only, with minus without."""
    exe = shutil.which("valgrind")
    if exe is None or not Path("/usr/include/valgrind/callgrind.h").exists():
        return None
    (folder / "kind.c").write_text(KIND_HARNESS)
    subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(folder / "kind"), *srcs,
                    str(folder / "kind.c"), "-lm"], check=True)
    out = {}
    for want, name in ((1, "blend"), (2, "after"), (3, "cycle_end")):
        counts = []
        for mode in (1, 0):
            proc = subprocess.run([exe, "--tool=callgrind", "--callgrind-out-file=/dev/null",
                                   "--collect-atstart=no", str(folder / "kind"), str(mode),
                                   str(want)], capture_output=True, text=True, check=True)
            line = next(ln for ln in proc.stderr.splitlines() if "Collected" in ln)
            counts.append((int(line.split()[-1]), int(proc.stdout.split()[0])))
        out[name] = (counts[0][0] - counts[1][0]) / counts[0][1]
    return out


def _instructions(folder: Path, mode: int) -> int | None:
    exe = shutil.which("valgrind")
    if exe is None:
        return None
    out = subprocess.run([exe, "--tool=callgrind", "--callgrind-out-file=/dev/null",
                          str(folder / "count"), str(mode)], capture_output=True, text=True,
                         check=True).stderr
    line = next(ln for ln in out.splitlines() if "Collected" in ln)
    return int(line.split()[-1])


class _Frozen:
    """A compensator whose runner starts from a given state and never updates: the loop's
    own response to the noise, without the learning's (bench only)."""

    def __init__(self, comp: Any, state: dict[str, Any] | None = None) -> None:
        self.comp, self.state, self.run = comp, state, None

    def runner(self) -> Any:
        run = self.comp.runner()
        if self.state is not None:
            for k, v in self.state.items():
                setattr(run, k, np.copy(v))
            run.g0, run.m0, run.tau0, run.coef0 = run.g, run.m, run.tau, run.coef.copy()
            run._cycle = -10**9  # never reaches start_cycles: no update
        self.run = run
        return run

    def learned(self) -> dict[str, Any]:
        return {k: np.copy(getattr(self.run, k)) for k in ("g", "m", "tau", "coef")}

    def to_dict(self) -> dict[str, Any]:
        return dict(self.comp.to_dict())


def force_noise_sources(seeds: int, duration: float) -> None:
    """Which sensor's noise sets force control's floor: the compensator learned without
    noise (3 s), then frozen, with each transducer's noise alone (no ADC), per estimator."""
    from backstep.reference import SineReference

    rig = paper_rig()
    case1 = paper_case(1, rig)
    ref = SineReference(*FORCE_REFERENCE)
    s0 = rig.sensors
    zero = {"displacement_noise_m": 0.0, "pressure_noise_Pa": 0.0, "spool_noise": 0.0,
            "force_noise_N": 0.0}
    for estimator in ("spool", "kalman"):
        ctrl = force_controller(estimator)
        comp = cyclic_compensator(rig, ctrl, ref, CyclicOptions(method="both"))
        for variant in PLANTS:
            plant = _plant(rig, case1, variant)
            learn = _Frozen(comp)
            simulate(rig, ctrl, ref, plant=plant, cyclic=learn,
                     options=SimulationOptions(duration_s=3.0))
            frozen = _Frozen(comp, learn.learned())
            print(f"\nnoise sources, {estimator} estimate, {variant} plant, both learned without"
                  f" noise then frozen; seeds 0..{seeds - 1}, {duration:g} s; pv_true % (final 5)")
            cases: list[tuple[str, Any, Any, bool]] = [
                ("learning on (mode default gains), noise + ADC", comp, plant, True),
                ("frozen, noise + ADC", frozen, plant, True),
                ("frozen, noise, no ADC", frozen, plant, False)]
            for ch in zero:
                r2 = dataclasses.replace(rig, sensors=dataclasses.replace(
                    s0, **{**zero, ch: getattr(s0, ch)}))
                cases.append((f"frozen, only {ch}", frozen, _plant(r2, case1, variant), False))
            for label, c, p, adc in cases:
                pv = [accuracy_from_result(simulate(
                    rig, ctrl, ref, plant=p, cyclic=c, options=SimulationOptions(
                        duration_s=duration, noise=True, quantise=adc, seed=seed)), ref,
                    signal="true").steady()["peak_valley_error_pct"] for seed in range(seeds)]
                print(f"  {label:46s} {np.mean(pv):6.3f}  (worst seed {np.max(pv):.3f})")


def force_steady(seeds: int, duration: float) -> None:
    """Force control's steady state as a distribution: cycles 21 on of ``duration`` s runs
    (4 s: 100 cycles per seed), per design, both plants, ``both``; the share of 5-cycle
    means above 0.2 % is what a "never settles" count depends on (the run's length)."""
    from backstep.reference import SineReference

    rig = paper_rig()
    case1 = paper_case(1, rig)
    ref = SineReference(*FORCE_REFERENCE)
    print(f"\nforce control's steady state: cycles 21 on, {duration:g} s runs, seeds"
          f" 0..{seeds - 1}, both; pv on the true specimen force, % of range")
    for variant in PLANTS:
        plant = _plant(rig, case1, variant)
        for label, estimator, gains in FORCE_DESIGNS:
            ctrl = force_controller(estimator)
            comp = cyclic_compensator(rig, ctrl, ref, _force_options("both", gains))
            per, win = [], []
            for seed in range(seeds):
                res = simulate(rig, ctrl, ref, plant=plant, cyclic=comp, options=SimulationOptions(
                    duration_s=duration, noise=True, quantise=True, seed=seed))
                pv = accuracy_from_result(res, ref, signal="true").peak_valley_error_pct[20:]
                per.append(pv)
                win.append(np.convolve(pv, np.ones(5) / 5, "valid"))
            a, w = np.concatenate(per), np.concatenate(win)
            print(f"  {variant:14s} {label:40s} mean {a.mean():.3f}  median {np.median(a):.3f}"
                  f"  95th percentile {np.percentile(a, 95):.3f}  max {a.max():.3f};"
                  f" 5-cycle means > 0.2 %: {100 * np.mean(w > 0.2):.1f} %")


def force_limits(seeds: int, duration: float, estimator: str = "kalman") -> None:
    """What limits force control's peak/valley with ``both``: the noise and ADC (off), the
    compensator's gains and cut-off, a longer run, the law's gains."""
    from backstep.reference import SineReference

    rig = paper_rig()
    case1 = paper_case(1, rig)
    ref = SineReference(*FORCE_REFERENCE)

    def both(g: float | None = None, **kw: Any) -> CyclicOptions:
        return _force_options("both", None if g is None else (g, g), **kw)

    cases = [  # label, gain scale, options, (noise, ADC), duration factor
        ("mode default", 1.0, both(), (True, True), 1.0),
        ("no noise, no ADC", 1.0, both(), (False, False), 1.0),
        ("noise, no ADC", 1.0, both(), (True, False), 1.0),
        ("ADC, no noise", 1.0, both(), (False, True), 1.0),
        ("gains 0.5/0.5", 1.0, both(0.5), (True, True), 1.0),
        ("gains 0.3/0.3", 1.0, both(0.3), (True, True), 1.0),
        ("gains 0.15/0.15", 1.0, both(0.15), (True, True), 1.0),
        ("cut-off 200 Hz", 1.0, both(cutoff_Hz=200.0), (True, True), 1.0),
        ("2x as long", 1.0, both(), (True, True), 2.0),
        ("law gains x 0.7", 0.7, both(), (True, True), 1.0),
        ("law gains x 1.15", 1.15, both(), (True, True), 1.0),
    ]
    print(f"\nthe load cell: ADC step {rig.sensors.adc_step_V / rig.sensors.force_V_per_N:.3g} N,"
          f" noise {rig.sensors.force_noise_N:g} N (1 sigma); the estimator: {estimator}")
    for variant in PLANTS:
        plant = _plant(rig, case1, variant)
        print(f"\nforce limits on the {variant} plant, both, seeds 0..{seeds - 1}"
              f" (steady: the final 5 cycles; true specimen force)")
        print("  case                          pv_true%  pv_meas%  pv_true% (median of the last"
              " 10 cycles)  peak_N")
        for label, scale, opts, noisy, dur in cases:
            ctrl = force_controller(estimator, scale)
            try:
                comp = cyclic_compensator(rig, ctrl, ref, opts)
            except ValueError as exc:
                print(f"  {label:30s} refused: {exc}")
                continue
            rows = []
            for seed in range(seeds):
                res = simulate(rig, ctrl, ref, plant=plant, cyclic=comp, options=SimulationOptions(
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


def force_controller(estimator: str = "kalman", scale: float = 1.0) -> Any:
    """The force design (the modes' load-cell design: richest model, integral action,
    default gains) with ``estimator``; its gains times ``scale``."""
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode

    rig = paper_rig()
    mode = ControlMode("force")
    c = BacksteppingController(paper_case(1, rig), model=DesignModel.richest(rig, mode),
                               integral=True, estimator=estimator, mode=mode)  # type: ignore[arg-type]
    return c if scale == 1.0 else c.with_gains(tuple(scale * g for g in c.gains))


FORCE_REFERENCE = (30.0, 100.0, 800.0)  # Hz, N, N
#: label, estimator, (gain, learning_gain) or None for the mode's default
FORCE_DESIGNS = (("spool estimate, gains 0.5/0.5 (before)", "spool", (0.5, 0.5)),
                 ("Kalman estimate, gains 0.5/0.5", "kalman", (0.5, 0.5)),
                 ("Kalman estimate, force default", "kalman", None))


def _force_options(method: str, gains: tuple[float, float] | None, **kw: Any) -> CyclicOptions:
    if gains is None:
        return CyclicOptions(method=method, **kw)  # type: ignore[arg-type]
    return CyclicOptions(method=method, gain=gains[0], learning_gain=gains[1], **kw)  # type: ignore[arg-type]


def force_tables(seeds: int, duration: float) -> None:
    """Force control, Case 1, 100-800 N at 30 Hz: per design (estimator, compensator gains)
    and method on both plants (pv and cycles on the true specimen force)."""
    from backstep.reference import SineReference

    rig = paper_rig()
    case1 = paper_case(1, rig)
    ref = SineReference(*FORCE_REFERENCE)
    vplants = tuple(_plant(rig, case1, v) for v in PLANTS)
    for label, estimator, gains in FORCE_DESIGNS:
        ctrl = force_controller(estimator)
        comps: dict[str, Any] = {"none": None}
        for m in ("amplitude_phase", "both"):
            comps[m] = cyclic_compensator(rig, ctrl, ref, _force_options(m, gains),
                                          check_plants=vplants)
        st = comps["both"].stability
        o = comps["both"].options
        print(f"\nforce control, {label} (gain {o.gain:g}, learning_gain {o.learning_gain:g};"
              f" learning rho {st.spectral_radius_model:.2f} model, {st.spectral_radius_margin:.2f}"
              f" margin loop, plants " + ", ".join(f"{a:.2f}/{b:.2f}" for a, b in
                                                   st.checked_plants.values()) + ")")
        print(f"  100-800 N at 30 Hz, seeds 0..{seeds - 1}, {duration:g} s (pv and peak on the"
              f" specimen force; peak in N)")
        print("  plant          method             pv_meas%  pv_true% (worst seed)  phase_deg"
              "  cycles: each / 5-mean  peak_N")
        for variant, plant in zip(PLANTS, vplants, strict=True):
            for method, comp in comps.items():
                rows = []
                for seed in range(seeds):
                    res = simulate(rig, ctrl, ref, plant=plant, cyclic=comp,
                                   options=SimulationOptions(duration_s=duration, noise=True,
                                                             quantise=True, seed=seed))
                    meas = accuracy_from_result(res, ref, TARGET_MEAN5)
                    true = accuracy_from_result(res, ref, TARGET_MEAN5, signal="true")
                    each = accuracy_from_result(res, ref, TARGET, signal="true")
                    rows.append((meas.steady()["peak_valley_error_pct"],
                                 true.steady()["peak_valley_error_pct"],
                                 true.steady()["phase_error_deg"],
                                 np.nan if each.cycles_to_converge is None else each.cycles_to_converge,
                                 np.nan if true.cycles_to_converge is None else true.cycles_to_converge,
                                 res.metrics.steady_state_peak_error_output))
                a = np.array(rows)
                def conv(col: np.ndarray) -> str:
                    return (f"{int(np.nanmax(col))}" if np.all(np.isfinite(col)) else
                            f"{int(np.sum(~np.isfinite(col)))}/{col.size} never")

                print(f"  {variant:14s} {method:16s} {a[:, 0].mean():7.3f}   {a[:, 1].mean():7.3f}"
                      f" ({a[:, 1].max():.3f})   {a[:, 2].mean():7.3f}  {conv(a[:, 3]):>9} /"
                      f" {conv(a[:, 4]):>9}  {a[:, 5].mean():7.2f}")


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
                kinds = _kind_instructions(folder, srcs[:-1])
                label = method if method == "amplitude_phase" else f"{method} {cutoff:g} Hz"
                print(f"  {label:16s} {precision}: without {ns[0]:7.1f} ns, with {ns[1]:7.1f} ns,"
                      f" ratio {ns[1] / ns[0]:.2f}x" + ("" if per is None else
                      f"; instructions/sample {per[0]:.0f} -> {per[1]:.0f},"
                      f" ratio {per[1] / per[0]:.2f}x") + ("" if kinds is None else
                      f"; the compensator's instructions over the blend {kinds['blend']:.0f},"
                      f" after it {kinds['after']:.0f}, at a cycle's end (the worst sample)"
                      f" {kinds['cycle_end']:.0f}"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--duration-s", type=float, default=1.0)
    ap.add_argument("--repeat", type=int, default=30)
    ap.add_argument("--skip-c", action="store_true")
    ap.add_argument("--c-only", action="store_true")
    ap.add_argument("--force-limits", action="store_true",
                    help="only the force-control study: what limits peak/valley")
    ap.add_argument("--force-estimator", choices=("spool", "kalman"), default="kalman",
                    help="the force design's estimator for --force-limits")
    ap.add_argument("--force-noise", action="store_true",
                    help="only the force-control study of which sensor's noise sets the floor")
    ap.add_argument("--force-only", action="store_true", help="only the force-control tables")
    ap.add_argument("--force-steady", action="store_true",
                    help="only force control's steady-state distribution (use --duration-s 4)")
    ap.add_argument("--tuning", action="store_true",
                    help="only the study of tuning the law with the learning present")
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.tuning:
        tuning_study(args.seeds, args.duration_s)
    if args.force_limits:
        force_limits(args.seeds, args.duration_s, args.force_estimator)
    if args.force_noise:
        force_noise_sources(args.seeds, args.duration_s)
    if args.force_only:
        force_tables(args.seeds, args.duration_s)
    if args.force_steady:
        force_steady(args.seeds, args.duration_s)
    if args.force_limits or args.tuning or args.force_noise or args.force_only or args.force_steady:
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
