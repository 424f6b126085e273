"""The exported test station (issue 19's targets), measured in one run:

* bumpless switching during a 10 Hz test on the two-chamber validation plant: disp -> soft
  -> disp (two displacement designs; the command's change in the sample of the switch, % of
  u_max, and the output against the run without switches over the 25 samples after it, % of
  its range) and disp -> force -> disp (the command over the switch's sample and the next,
  the new mode's tracking error over the 25 samples after), with and without noise;
* disp -> strain -> disp on the two-chamber plant with the frame's compliance and the
  extensometer: the same measures, and the strain error once settled;
* a fracture at 800 N in force control: samples to detection, the piston's excursion from
  where it broke, samples at the valve limit after detection;
* a fracture (the validation plant's breaking specimen, 800 N) in a cyclic
  displacement test: samples from the break to detection, the piston's excursion from where
  it broke, samples at the valve limit after detection;
* the C step with every detector armed (16: ranges on every signal and the error, constant
  signals, stuck command, force drop) against none, replaying a recorded closed-loop run
  (ratio, best of `repeat` interleaved rounds; float32 and float64, gcc -O2);
* a 10^8-cycle program at 30 Hz in the C (the program's counters only, no plant, no law):
  cycles counted and the phase against exact integer arithmetic.

    .venv/bin/python bench/bench_station.py [--repeat 15] [--cycles 100000000] [--only cost]
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.models import DesignModel
from backstep.paper import paper_initial_state, paper_reference
from backstep.program import Program, Segment, phase_fraction
from backstep.rig import paper_rig
from backstep.specimen import paper_case
from backstep.station import (
    Detector,
    Station,
    StationMode,
    detector_rows,
    export_station,
    simulate_station,
)
from backstep.validation import ValidationSpecimen, validation_plant

FS = 5000.0
STRICT = ["-std=c99", "-O2", "-Wall", "-Wextra", "-pedantic"]


def _station() -> tuple[Station, object]:
    rig = paper_rig()
    spec = paper_case(1, rig)
    model = DesignModel.parse("orifice")
    a = BacksteppingController(spec, gains=(900.0,) * 5, integral=True, estimator="spool",
                               model=model)
    b = BacksteppingController(spec, gains=(600.0, 700.0, 700.0, 700.0, 700.0), integral=True,
                               estimator="observer", model=model)
    da = Design(rig, a, paper_reference(rig), paper_initial_state(rig))
    db = Design(rig, b, paper_reference(rig), paper_initial_state(rig))
    st = Station((StationMode("disp", da, safe_level=1e-3), StationMode("soft", db,
                                                                       safe_level=1e-3)),
                 hold_mode="disp", blend_time_s=0.01, ramp_time_s=0.05)
    return st, validation_plant(rig, ValidationSpecimen(backbone=spec))


def _program(modes: tuple[str, ...], mean: float, amp: float, cycles: int) -> Program:
    segs = [Segment("ramp", modes[0], level=mean, duration_s=0.05)]
    segs += [Segment("cyclic", m, mean=mean, amplitude=amp, frequency_Hz=10.0, cycles=cycles)
             for m in modes]
    return Program((*segs, Segment("end", modes[-1])))


def bumpless(st: Station, plant: object) -> None:
    u_max = st.rig.limits.u_max_V
    amp = 0.4e-3
    prog = _program(("disp", "soft", "disp"), 1.4e-3, amp, 3)
    same = _program(("disp", "disp", "disp"), 1.4e-3, amp, 3)
    print("bumpless switch, 10 Hz, 1.0..1.8 mm, two-chamber validation plant:")
    for noise in (False, True):
        run = simulate_station(st, plant, prog.duration_s(FS), program=prog, noise=noise,
                               quantise=noise)
        ref = simulate_station(st, plant, prog.duration_s(FS), program=same, noise=noise,
                               quantise=noise)
        du_typ = np.median(np.abs(np.diff(ref.u[500:])))
        for k in np.nonzero(np.diff(run.mode))[0] + 1:
            du = abs(run.u[k] - run.u[k - 1])
            dx = np.max(np.abs(run.x[0, k:k + 25] - ref.x[0, k:k + 25]))
            print(f"  {'noise  ' if noise else 'no noise'} sample {k}:"
                  f" {run.mode_names[run.mode[k - 1]]} -> {run.mode_names[run.mode[k]]}:"
                  f" |du| {du:.3g} V = {100 * du / u_max:.3g} % of u_max (median sample-to-sample"
                  f" {du_typ:.3g} V without the switch); output vs no switch over 25 samples"
                  f" {1e6 * dx:.3g} um = {100 * dx / (2 * amp):.3g} % of the range")


def _force_station(st: Station) -> Station:
    from backstep.modes import ControlMode
    from backstep.reference import SineReference

    d = st.modes[0].design
    f = BacksteppingController(d.specimen, integral=True, estimator="spool",
                               model=d.controller.model, mode=ControlMode.parse("force"))
    df = Design(d.rig, f, SineReference(10.0, 100.0, 700.0), d.initial_state)
    return Station((StationMode("disp", d, safe_level=1e-3), StationMode("force", df,
                                                                        safe_level=200.0)),
                   hold_mode="disp")


def force_modes(st: Station, plant: object) -> None:
    """disp -> force -> disp, and a fracture in force control (the issue's cases)."""
    fst = _force_station(st)
    u_max = st.rig.limits.u_max_V
    amp = 0.4e-3
    prog = Program((Segment("ramp", "disp", level=1.4e-3, duration_s=0.05),
                    Segment("cyclic", "disp", mean=1.4e-3, amplitude=amp, frequency_Hz=10.0,
                            cycles=3),
                    Segment("cyclic", "force", mean=400.0, amplitude=300.0, frequency_Hz=10.0,
                            cycles=3),
                    Segment("cyclic", "disp", mean=1.4e-3, amplitude=amp, frequency_Hz=10.0,
                            cycles=3),
                    Segment("end", "disp")))
    print("disp -> force (100..700 N) -> disp (1.0..1.8 mm), 10 Hz, two-chamber validation plant"
          " (force design: default gains, integral, spool estimate):")
    for noise in (False, True):
        run = simulate_station(fst, plant, prog.duration_s(FS), program=prog, noise=noise,
                               quantise=noise)
        for k in np.nonzero(np.diff(run.mode))[0] + 1:
            to = int(run.mode[k])
            ch, rng, unit, scale = (3, 600.0, "N", 1.0) if to == 1 else (0, 2 * amp, "um", 1e6)
            e = np.max(np.abs(run.y[ch, k:k + 25] - run.yr[0, k:k + 25]))
            du = max(abs(run.u[k] - run.u[k - 1]), abs(run.u[k + 1] - run.u[k]))
            print(f"  {'noise  ' if noise else 'no noise'} sample {k}:"
                  f" {run.mode_names[run.mode[k - 1]]} -> {run.mode_names[to]}: max |du| over"
                  f" the switch's sample and the next {du:.3g} V = {100 * du / u_max:.3g} % of"
                  f" u_max; the new mode's error over 25 samples {scale * e:.3g} {unit} ="
                  f" {100 * e / rng:.3g} % of the range")
    d = st.modes[0].design
    broken = validation_plant(d.rig, ValidationSpecimen(backbone=d.specimen,
                                                        fracture_force_N=800.0,
                                                        residual_friction_N=5.0))
    fprog = Program((Segment("ramp", "force", level=450.0, duration_s=0.05),
                     Segment("cyclic", "force", mean=450.0, amplitude=400.0, frequency_Hz=10.0,
                             cycles=3),
                     Segment("end", "force")))
    det = (Detector("drop", "force", "displacement-hold", fraction=0.5, time_s=2e-3,
                    min_peak=300.0),)
    print("fracture at 800 N in force control (50..850 N, 10 Hz), noise on, force drop ->"
          " displacement hold:")
    for seed in range(5):
        run = simulate_station(fst, broken, fprog.duration_s(FS), program=fprog, detectors=det,
                               noise=True, quantise=True, seed=seed,
                               initial_state=broken.rest_state(1.45e-3))
        kb = int(np.argmax(run.x[broken.state_names.index("damage")] > 0))
        kd = int(np.argmax(run.tripped & 1))
        exc = np.max(np.abs(run.x[0, kd:] - run.x[0, kb]))
        sat = int(np.sum(np.abs(run.u[kd:]) >= u_max))
        print(f"  seed {seed}: broke at sample {kb} (x {1e3 * run.x[0, kb]:.4g} mm), detected"
              f" {kd - kb} samples later, held within {1e3 * exc:.3g} mm of the break, {sat}"
              f" samples at the valve limit after detection (max |u| after"
              f" {np.max(np.abs(run.u[kd:])):.3g} V)")


def strain_modes(st: Station) -> None:
    """disp -> strain -> disp on the two-chamber plant with the frame's compliance and the
    extensometer (y[4]); the strain design's model has the frame."""
    from backstep.modes import ControlMode
    from backstep.reference import SineReference
    from backstep.simulation import mode_validation_plant

    d = st.modes[0].design
    lg = d.rig.value("extensometer_gauge_length_m")
    mode = ControlMode.parse("strain")
    sc = BacksteppingController(d.specimen, integral=True, estimator="spool",
                                model=DesignModel.richest(d.rig, mode), mode=mode)
    mean, amp = 1.4e-3, 0.4e-3
    ds = Design(d.rig, sc, SineReference(10.0, (mean - amp) / lg, (mean + amp) / lg),
                d.initial_state)
    sst = Station((StationMode("disp", d, safe_level=1e-3),
                   StationMode("strain", ds, safe_level=1e-3 / lg)), hold_mode="disp")
    plant = mode_validation_plant(d.rig, sc, d.specimen)
    u_max = st.rig.limits.u_max_V
    prog = Program((Segment("ramp", "disp", level=mean, duration_s=0.05),
                    Segment("cyclic", "disp", mean=mean, amplitude=amp, frequency_Hz=10.0,
                            cycles=3),
                    Segment("cyclic", "strain", mean=mean / lg, amplitude=amp / lg,
                            frequency_Hz=10.0, cycles=3),
                    Segment("cyclic", "disp", mean=mean, amplitude=amp, frequency_Hz=10.0,
                            cycles=3),
                    Segment("end", "disp")))
    print(f"disp (1.0..1.8 mm) -> strain ({(mean - amp) / lg:.3g}..{(mean + amp) / lg:.3g}"
          f" m/m, L_g {1e3 * lg:g} mm) -> disp, 10 Hz, two-chamber plant with the frame"
          f" compliance and the extensometer (strain design: model {sc.model.name}, default"
          f" gains, integral, spool estimate):")
    for noise in (False, True):
        run = simulate_station(sst, plant, prog.duration_s(FS), program=prog, noise=noise,
                               quantise=noise)
        sw = np.nonzero(np.diff(run.mode))[0] + 1
        for k in sw:
            to = int(run.mode[k])
            ch, rng = (4, 2 * amp / lg) if to == 1 else (0, 2 * amp)
            e = np.max(np.abs(run.y[ch, k:k + 25] - run.yr[0, k:k + 25]))
            du = max(abs(run.u[k] - run.u[k - 1]), abs(run.u[k + 1] - run.u[k]))
            print(f"  {'noise  ' if noise else 'no noise'} sample {k}:"
                  f" {run.mode_names[run.mode[k - 1]]} -> {run.mode_names[to]}: max |du| over"
                  f" the switch's sample and the next {du:.3g} V = {100 * du / u_max:.3g} % of"
                  f" u_max; the new mode's error over 25 samples {100 * e / rng:.3g} % of the"
                  f" range")
        seg = slice(sw[0] + 500, sw[1])
        e = np.max(np.abs(run.y[4, seg] - run.yr[0, seg]))
        print(f"  {'noise  ' if noise else 'no noise'} strain control settled (the last 2"
              f" cycles): error {100 * e / (2 * amp / lg):.3g} % of the range")


def fracture(st: Station, plant: object) -> None:
    d = st.modes[0].design
    broken = validation_plant(d.rig, ValidationSpecimen(backbone=d.specimen,
                                                        fracture_force_N=800.0,
                                                        residual_friction_N=5.0))
    prog = _program(("disp",), 1.45e-3, 0.45e-3, 4)
    u_max = st.rig.limits.u_max_V
    cases = {
        "force drop 50 % in 10 samples (peak >= 300 N)":
            Detector("drop", "force", "displacement-hold", fraction=0.5, time_s=2e-3,
                     min_peak=300.0),
        "stiffness below 5e4 N/m over 10 samples (motion >= 20 um)":
            Detector("stiffness", "force", "displacement-hold", time_s=2e-3,
                     min_stiffness_N_per_m=5e4, min_motion_m=2e-5)}
    print("fracture at 800 N, cyclic displacement 1.0..1.9 mm at 10 Hz from rest at 1.45 mm,"
          " noise on, -> displacement hold:")
    for label, det in cases.items():
        print(f"  {label}:")
        for seed in range(5):
            run = simulate_station(st, broken, prog.duration_s(FS), program=prog,
                                   detectors=(det,), noise=True, quantise=True, seed=seed,
                                   initial_state=broken.rest_state(1.45e-3))
            kb = int(np.argmax(run.x[broken.state_names.index("damage")] > 0))
            kd = int(np.argmax(run.tripped & 1))
            exc = np.max(np.abs(run.x[0, kd:] - run.x[0, kb]))
            sat = int(np.sum(np.abs(run.u[kd:]) >= u_max))
            print(f"    seed {seed}: broke at sample {kb} (x {1e3 * run.x[0, kb]:.4g} mm),"
                  f" detected {kd - kb} samples later at {1e3 * run.y[0, kd]:.4g} mm, held"
                  f" within {1e3 * exc:.3g} mm of the break, {sat} samples at the valve limit"
                  f" after detection, max |u| after {np.max(np.abs(run.u[kd:])):.3g} V")


_HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "bs_station.h"
#include "recorded.h"
static double run(const bs_detector *det, int nd, int reps) {
  static bs_station s;
  struct timespec a, b;
  bs_st_real u, acc = 0;
  int r, k;
  clock_gettime(CLOCK_MONOTONIC, &a);
  for (r = 0; r < reps; ++r) {
    (void)bs_station_init(&s, 0, det, nd, bs_station_program, bs_station_n_segments);
    bs_program_start(&s);
    for (k = 0; k < REC_N; ++k) { (void)bs_station_step(&s, &rec_y[4 * k], &u); acc += u; }
  }
  clock_gettime(CLOCK_MONOTONIC, &b);
  if (acc == 12345) printf("!");
  return ((b.tv_sec - a.tv_sec) * 1e9 + (b.tv_nsec - a.tv_nsec)) / ((double)reps * REC_N);
}
int main(int argc, char **argv) {
  int rounds = argc > 1 ? atoi(argv[1]) : 15, i;
  double best0 = 1e30, best1 = 1e30, t;
  if (argc > 2) { /* one configuration only (for instruction counts) */
    t = run(bs_station_detectors, argv[2][0] == '1' ? bs_station_n_detectors : 0, 5);
    printf("%.2f\n", t);
    return 0;
  }
  for (i = 0; i < rounds; ++i) {
    t = run(bs_station_detectors, 0, 5); if (t < best0) best0 = t;
    t = run(bs_station_detectors, bs_station_n_detectors, 5); if (t < best1) best1 = t;
  }
  printf("%.2f %.2f %d\n", best0, best1, bs_station_n_detectors);
  return 0;
}
"""


def _armed(st: Station) -> tuple[Detector, ...]:
    """16 detectors that do not trip on the recorded run (so every sample runs the law)."""
    big = 1e9
    return (
        Detector("range", "position", "fault", lower=-0.02, upper=0.02),
        Detector("range", "pressure", "fault", lower=-big, upper=big),
        Detector("range", "spool", "fault", lower=-1.0, upper=1.0),
        Detector("range", "force", "fault", lower=-1e5, upper=1e5),
        Detector("range", "error", "hold", lower=-1e-3, upper=1e-3),
        Detector("range", "command", "indicate", lower=-9.9, upper=9.9),
        Detector("constant", "position", "fault", time_s=0.5),
        Detector("constant", "pressure", "fault", time_s=0.5),
        Detector("constant", "spool", "fault", time_s=0.5),
        Detector("constant", "force", "fault", time_s=0.5),
        Detector("stuck", "command", "displacement-hold", time_s=0.01),
        Detector("drop", "force", "displacement-hold", fraction=0.5, time_s=2e-3,
                 min_peak=300.0),
        Detector("drop", "position", "indicate", fraction=0.9, time_s=2e-3, min_peak=1e-3),
        Detector("range", "position", "ramp", lower=-0.015, upper=0.015),
        Detector("range", "force", "ramp", lower=-5e4, upper=5e4),
        Detector("range", "error", "displacement-hold", lower=-2e-3, upper=2e-3),
    )


def detector_cost(st: Station, plant: object, repeat: int) -> None:
    prog = _program(("disp", "soft", "disp"), 1.4e-3, 0.4e-3, 3)
    armed = Station(st.modes, _armed(st), st.hold_mode, st.blend_time_s, st.ramp_time_s)
    rec = simulate_station(armed, plant, prog.duration_s(FS), program=prog, noise=True,
                           quantise=True)
    assert not rec.tripped.any(), "the armed detectors must not trip on the recorded run"
    print(f"C step with {len(armed.detectors)} detectors armed vs none (recorded run of"
          f" {rec.t.size} samples with 2 switches, gcc -O2, best of {repeat}):")
    assert len(detector_rows(armed)) == 16
    for precision in ("float64", "float32"):
        with tempfile.TemporaryDirectory() as tmp:
            folder = Path(tmp)
            export_station(armed, folder / "c", prog, precision=precision)  # type: ignore[arg-type]
            c = folder / "c"
            sfx = "f" if precision == "float32" else ""
            vals = ",\n".join(", ".join(f"{v:.9e}{sfx}" for v in rec.y[:, k])
                              for k in range(rec.t.size))
            (c / "recorded.h").write_text(f"#define REC_N {rec.t.size}\nstatic const bs_st_real"
                                          f" rec_y[{4 * rec.t.size}] = {{\n{vals}\n}};\n")
            (c / "bench.c").write_text(_HARNESS)
            exe = c / "bench"
            subprocess.run(["gcc", *STRICT, "-I", str(c), "-o", str(exe), str(c / "bench.c"),
                            str(c / "bs_station.c"), str(c / "bs_station_casadi.c"),
                            str(c / "bs_program.c"), "-lm"], check=True)
            t0, t1, nd = subprocess.run([str(exe), str(repeat)], capture_output=True, text=True,
                                        check=True).stdout.split()
            line = (f"  {precision}: {float(t0):.1f} ns/step without detectors, {float(t1):.1f}"
                    f" ns/step with {nd}: ratio {float(t1) / float(t0):.3f}")
            if shutil.which("valgrind"):  # instructions: what an in-order DSP pays
                ir = []
                for cfg in ("0", "1"):
                    out = subprocess.run(["valgrind", "--tool=callgrind",
                                          f"--callgrind-out-file={c / ('cg' + cfg)}", str(exe),
                                          "1", cfg], capture_output=True, text=True, check=True)
                    refs = [ln for ln in out.stderr.splitlines() if "refs:" in ln][0]
                    ir.append(int(refs.split()[-1].replace(",", "")))
                steps = 5 * rec.t.size
                line += (f"; instructions {ir[0] / steps:.0f} vs {ir[1] / steps:.0f} per step"
                         f" (callgrind): ratio {ir[1] / ir[0]:.3f}, {(ir[1] - ir[0]) / steps / 16:.0f}"
                         f" per detector")
            print(line)


_PHASE = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <math.h>
#include <time.h>
#include "bs_station.h"
int main(void) {
  static bs_station s;
  bs_segment seg[2] = {{BS_SEG_CYCLIC, 0, 0.0, 0UL, 0.0, 1.0, 188.49555921538757, %(step)dUL,
                        %(mod)dUL, %(cycles)dUL, BS_WAVE_SINE, 0.0, 0.0},
                       {BS_SEG_END, 0, 0.0, 0UL, 0.0, 0.0, 0.0, 0UL, 1UL, 0UL, BS_WAVE_SINE, 0.0, 0.0}};
  unsigned long long k, n = %(samples)dULL, closed = 0ULL, exact;
  double worst = 0.0, d, target[5];
  struct timespec a, b;
  if (bs_station_init(&s, 0, 0, 0, seg, 2) != 0) return 2;
  bs_program_start(&s);
  clock_gettime(CLOCK_MONOTONIC, &a);
  for (k = 1ULL; k <= n; ++k) {
    closed += (unsigned long long)bs_program_advance(&s);
    if ((k %% 1000003ULL) == 0ULL && s.segment == 0) {
      /* the phase against exact integer arithmetic, in samples */
      exact = (k * %(step)dULL) %% %(mod)dULL;
      d = fabs((double)s.phase - (double)exact) / %(step)d.0;
      if (d > worst) worst = d;
      bs_program_target(&s, target);
    }
  }
  clock_gettime(CLOCK_MONOTONIC, &b);
  printf("%%llu %%lu %%d %%lu %%.3g %%.2f\n", closed, s.cycles, s.segment, s.phase, worst,
         (double)(b.tv_sec - a.tv_sec) + 1e-9 * (double)(b.tv_nsec - a.tv_nsec));
  return 0;
}
"""


def long_program(st: Station, cycles: int) -> None:
    step, mod = phase_fraction(30.0, FS)
    samples = -(-cycles * mod // step)
    with tempfile.TemporaryDirectory() as tmp:
        c = Path(tmp) / "c"
        export_station(st, c, _program(("disp",), 1.4e-3, 0.4e-3, 1))
        (c / "phase.c").write_text(_PHASE % {"step": step, "mod": mod, "cycles": cycles,
                                             "samples": samples})
        exe = c / "phase"
        subprocess.run(["gcc", *STRICT, "-I", str(c), "-o", str(exe), str(c / "phase.c"),
                        str(c / "bs_station.c"), str(c / "bs_station_casadi.c"),
                        str(c / "bs_program.c"), "-lm"], check=True)
        t = time.perf_counter()
        out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
        wall = time.perf_counter() - t
    closed, counted, seg, phase, worst, secs = out
    print(f"{cycles:.3g}-cycle program at 30 Hz (f/fs = {step}/{mod}), {samples:,} samples"
          f" ({samples / FS / 86400:.1f} days) of the C's counters in {float(secs):.1f} s"
          f" (wall {wall:.1f} s): {int(closed):,} cycles closed, {int(counted):,} counted,"
          f" segment {seg} at the end, phase left {phase}/{mod} (exact: "
          f"{samples * step - cycles * mod}/{mod}); worst phase error against exact"
          f" integer arithmetic at the checkpoints {float(worst):.3g} samples")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--cycles", type=int, default=10**8)
    ap.add_argument("--skip-long", action="store_true", help="leave out the long program")
    ap.add_argument("--only", choices=("bumpless", "force", "strain", "fracture", "cost",
                                       "long"),
                    action="append", help="run only these parts (repeatable; default all)")
    args = ap.parse_args()
    only = set(args.only or ("bumpless", "force", "strain", "fracture", "cost", "long"))
    st, plant = _station()
    if "bumpless" in only:
        bumpless(st, plant)
    if "force" in only:
        force_modes(st, plant)
    if "strain" in only:
        strain_modes(st)
    if "fracture" in only:
        fracture(st, plant)
    if "cost" in only:
        detector_cost(st, plant, args.repeat)
    if "long" in only and not args.skip_long:
        long_program(st, args.cycles)


if __name__ == "__main__":
    main()
