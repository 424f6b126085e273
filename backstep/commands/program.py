"""``backstep program``: validate a test program (and export its station as C);
``backstep simulate --program``: run it through the exported station C in closed loop."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from backstep.commands._common import check_output, say_for


def _describe(pf: Any) -> list[str]:
    from backstep.program import phase_fraction

    st, prog = pf.station, pf.program
    fs = st.sample_rate_Hz
    n = int(round(prog.duration_s(fs) * fs))
    cycles = sum(s.cycles for s in prog.segments if s.kind == "cyclic")
    lines = [f"{pf.path}: {len(st.modes)} mode(s), {len(st.detectors)} limit(s),"
             f" {len(prog.segments)} segment(s); {n / fs:.6g} s at {fs:g} Hz ({n} samples),"
             f" {cycles} cycle(s)"]
    for i, m in enumerate(st.modes):
        out = m.output
        lines.append(f"  mode {i} {m.name}: y[{out.channel}] {out.name} in {out.unit}"
                     f" (design model {m.design.controller.model.name}, estimator"
                     f" {m.design.controller.estimator}); safe level {m.safe_level:g} {out.unit}"
                     f"{'; the displacement-hold mode' if m.name == st.hold_mode else ''}")
    for i, d in enumerate(st.detectors):
        if d.kind == "range":
            what = f"outside [{d.lower if d.lower is not None else '-inf'}," \
                   f" {d.upper if d.upper is not None else 'inf'}]"
        elif d.kind == "stiffness":
            what = f"|dF/dx| below {d.min_stiffness_N_per_m:g} N/m over {d.samples(fs)} samples" \
                   f" (motion >= {d.min_motion_m:g} m)"
        elif d.kind == "drop":
            what = f"drops by {100 * d.fraction:g} % within {d.samples(fs)} samples (peak" \
                   f" >= {d.min_peak:g})"
        else:
            what = f"for {d.samples(fs)} samples"
        src = pf.limit_sources[i] if i < len(pf.limit_sources) else ""
        lines.append(f"  limit {i}: {d.kind} {d.signal} {what} -> {d.action}"
                     f"{f' ({src})' if src else ''}")
    for i, s in enumerate(prog.segments):
        unit = st.modes[st.mode_index(s.mode)].output.unit
        if s.kind == "ramp":
            text = f"ramp in {s.mode} to {s.level:g} {unit} in {s.samples(fs)} samples"
        elif s.kind == "hold":
            text = f"hold in {s.mode} for {s.samples(fs)} samples"
        elif s.kind == "cyclic":
            step, mod = phase_fraction(s.frequency_Hz, fs)
            exact = step * fs / mod
            text = (f"cyclic in {s.mode}: {s.cycles} cycle(s) of {s.waveform}, mean {s.mean:g}"
                    f" amplitude {s.amplitude:g} {unit}, {s.frequency_Hz:g} Hz (f/fs ="
                    f" {step}/{mod}{' exactly' if exact == s.frequency_Hz else f', {exact:.12g} Hz'})")
        else:
            text = f"end (hold in {s.mode})"
        lines.append(f"  segment {i}: {text}")
    return lines


def cmd_program(args: argparse.Namespace) -> int:
    from backstep.io import guard_outputs
    from backstep.program import load_program_file
    from backstep.station import export_station

    guard_outputs({}, {"PROGRAM.toml": args.program},
                  folders={"--export-c": args.export_c} if args.export_c else None,
                  force=args.force)
    pf = load_program_file(args.program)
    if args.export_c:
        guard_outputs({}, {f"the program's mode {m.name} design": p
                           for m, p in zip(pf.station.modes, pf.design_paths, strict=True)},
                      folders={"--export-c": args.export_c}, force=args.force)
    if not args.quiet:
        print("\n".join(_describe(pf)))
    if args.export_c:
        out = Path(args.export_c)
        if out.exists() and not out.is_dir():
            raise ValueError(f"--export-c {out}: exists and is not a directory")
        exp = export_station(pf.station, out, pf.program, precision=args.precision,
                             prefix=args.prefix)
        if not args.quiet:
            print(f"wrote {len(exp.files)} files to {out} ({args.precision}, prefix"
                  f" {args.prefix}): {', '.join(exp.files)}")
    elif not args.quiet:
        print("valid")
    return 0


def simulate_program(args: argparse.Namespace) -> int:
    """``simulate --program``: the hook :mod:`backstep.commands.simulate` calls."""
    import numpy as np

    from backstep.io import guard_outputs, write_atomic
    from backstep.models import design_plant
    from backstep.program import load_program_file
    from backstep.station import simulate_station, station_events
    from backstep.validation import ValidationSpecimen, validation_plant

    if args.design is not None:
        raise ValueError(f"DESIGN.json {args.design}: with --program the designs come from the"
                         f" program file's [station] modes; give one or the other")
    guard_outputs({"--events-json": args.events_json, "--plot": args.plot},
                  {"--program": args.program})
    events_out = check_output(args.events_json, "--events-json", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    pf = load_program_file(args.program)
    guard_outputs({"--events-json": args.events_json, "--plot": args.plot},
                  {f"the program's mode {m.name} design": p
                   for m, p in zip(pf.station.modes, pf.design_paths, strict=True)})
    st, prog = pf.station, pf.program
    fs = st.sample_rate_Hz
    duration = prog.duration_s(fs) + 5 * st.blend_time_s if args.duration_s is None \
        else args.duration_s
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"--duration-s: expected a positive duration, got {duration:g}")
    hold = st.modes[st.mode_index(str(st.hold_mode))].design
    if args.break_force_N is not None:
        if not (np.isfinite(args.break_force_N) and args.break_force_N > 0):
            raise ValueError(f"--break-force-N: expected a positive force, got"
                             f" {args.break_force_N:g}")
        if args.plant == "model":
            raise ValueError("--break-force-N: a breaking specimen is a validation plant's;"
                             " give --plant validation or load-pressure")
    strain = st.n_measured > 4  # a strain mode: the plant needs the extensometer (y[4])
    if strain and args.plant == "load-pressure":
        raise ValueError("--plant load-pressure: a station with a strain mode reads the"
                         " extensometer; give --plant validation (the two-chamber plant with"
                         " the frame's compliance and the extensometer) or model")
    if args.plant == "model":
        plant = design_plant(hold.rig, hold.specimen, hold.controller.model,
                             extensometer=strain)
    else:
        spec = ValidationSpecimen(backbone=hold.specimen, fracture_force_N=args.break_force_N,
                                  residual_friction_N=5.0 if args.break_force_N else 0.0)
        if strain:
            from backstep.validation import TwoChamberOptions

            opts = TwoChamberOptions(frame_stiffness_N_per_m=hold.rig.value(
                "frame_stiffness_N_per_m"), extensometer=True)
            plant = validation_plant(hold.rig, spec, options=opts)
        else:
            plant = validation_plant(hold.rig, spec, variant="two-chamber"
                                     if args.plant == "validation" else "load-pressure")
    noisy = args.plant != "model" if args.noise is None else args.noise
    say = say_for(args)
    if say:
        say(f"running the exported station C ({args.precision}) on {plant.name},"
            f" {duration:g} s ({int(round(duration * fs))} samples)")
    run = simulate_station(st, plant, duration, program=prog, precision=args.precision,
                           noise=noisy, quantise=noisy, seed=args.seed)
    events = station_events(run, st, prog)
    if plot is not None:
        from backstep.plots import save_figure
        from backstep.station import program_figure

        save_figure(program_figure(run, events, st, f"{Path(args.program).name} on"
                                                    f" {plant.name}"), plot)
    if events_out is not None:
        doc = {"program": str(args.program), "plant": plant.name, "noise": noisy,
               "seed": args.seed, "precision": args.precision, "samples": int(run.t.size),
               "sample_rate_Hz": fs, "cycles": int(run.cycles[-1]) if run.t.size else 0,
               "events": [{"sample": e.sample, "time_s": e.time_s, "kind": e.kind,
                           "text": e.text} for e in events],
               "peak_valley": [{"cycle": int(c), "segment": int(g), "peak": p, "valley": v}
                               for c, g, p, v in run.peak_valley.T.tolist()]}
        write_atomic(events_out, json.dumps(doc, indent=2) + "\n")
    if not args.quiet:
        print(f"{args.program} on {plant.name}, {run.t.size} samples at {fs:g} Hz"
              f"{f', noise and quantisation (seed {args.seed})' if noisy else ', no noise'}:")
        for e in events:
            print(f"  sample {e.sample:>8d}  t = {e.time_s:10.4f} s  {e.kind:<8s} {e.text}")
        print(f"  cycles counted {int(run.cycles[-1]) if run.t.size else 0}, peak/valley"
              f" records {run.peak_valley.shape[1]}; max |u| {np.max(np.abs(run.u)):.4g} V"
              f" (limit {st.rig.limits.u_max_V:g} V)")
    return 1 if run.diverged_at is not None else 0


def register(sub: Any) -> None:
    p = sub.add_parser("program", help="validate a test program (PROGRAM.toml); export its"
                                       " station as C")
    p.add_argument("program", metavar="PROGRAM.toml")
    p.add_argument("--export-c", metavar="DIR", help="write the station's C into DIR")
    p.add_argument("--precision", choices=("float32", "float64"), default="float64")
    p.add_argument("--prefix", default="bs", help="C identifier prefix (default bs)")
    p.add_argument("--force", action="store_true",
                   help="write into an export folder that holds files backstep did not write")
    p.set_defaults(func=cmd_program)


def add_simulate_arguments(p: Any) -> None:
    """The ``simulate`` options for a program run."""
    p.add_argument("--program", metavar="PROGRAM.toml",
                   help="run a test program through the exported station C (designs from the"
                        " program file) and print its events")
    p.add_argument("--break-force-N", type=float, default=None,
                   help="with --program, on a validation plant: the specimen breaks at this"
                        " force (5 N of residual friction in the grips after)")
    p.add_argument("--events-json", metavar="EVENTS.json", help="with --program: events and"
                                                               " peak/valley records")
    p.add_argument("--precision", choices=("float32", "float64"), default="float64",
                   help="with --program: the station C's precision")
