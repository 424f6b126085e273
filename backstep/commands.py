"""Subcommands beyond ``law``: fit, tune, simulate, export-c, reproduce-paper, example-data.

Each writes its outputs through a temporary file and a rename, after every input has
been validated, so a failure leaves no partial file behind.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np


def _say(args: argparse.Namespace) -> Callable[[str], None] | None:
    if getattr(args, "quiet", False):
        return None

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    return say


def _check_output(path: str | None, flag: str, suffixes: tuple[str, ...]) -> Path | None:
    if path is None:
        return None
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise ValueError(f"{flag} {out}: expected a {' or '.join(suffixes)} file name")
    if out.exists() and out.is_dir():
        raise ValueError(f"{flag} {out}: is a directory, expected a file name")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.exists():
        raise ValueError(f"{flag} {out}: folder {parent} does not exist")
    return out


# ---------------------------------------------------------------- fit
def cmd_fit(args: argparse.Namespace) -> int:
    from backstep import plots
    from backstep.fitting import (
        compare_models,
        fit_specimen,
        load_specimen_csv,
        report_table,
        specimen_file,
    )
    from backstep.io import load_rig, write_atomic

    out = _check_output(args.output, "-o", (".json",))
    plot = _check_output(args.plot, "--plot", (".png",))
    rig = load_rig(args.rig)
    data = load_specimen_csv(args.data, rig)
    try:
        res = fit_specimen(data.displacement_m, data.force_N, args.model, degree=args.degree,
                           segments=args.segments)
    except ValueError as exc:
        raise ValueError(f"{args.data}: {exc}") from None
    others = compare_models(data.displacement_m, data.force_N, degree=args.degree,
                            segments=args.segments)
    table = report_table(others, chosen=args.model)
    doc = specimen_file(res.model, str(args.data))
    doc["model_selection"] = [r.report.to_dict() for r in others]
    assert out is not None
    if plot is not None:
        xm, _, d1, d2 = res.data_derivatives
        fig = plots.fit_report_figure(rig, res.model, data.displacement_m, data.force_N,
                                      (xm, d1, d2), title=f"{Path(args.data).name}: {args.model}")
        plots.save_figure(fig, plot)
    write_atomic(out, json.dumps(doc, indent=2, allow_nan=False) + "\n")
    if not args.quiet:
        lo, hi = data.range_m
        print(f"{args.data}: {data.displacement_m.size} points, displacement"
              f" {1e3 * lo:.4g}..{1e3 * hi:.4g} mm, force {data.force_N.min():.4g}.."
              f"{data.force_N.max():.4g} N")
        print(table)
        print(f"wrote {out}" + (f" and {plot}" if plot else ""))
    return 0


# ---------------------------------------------------------------- tune
def _reference_from_args(args: argparse.Namespace, rig: Any) -> Any:
    from backstep.reference import SineReference, profile_from_csv, trapezoid, triangle

    scale = {"V": 1.0 / rig.sensors.displacement_V_per_m, "mm": 1e-3, "m": 1.0}[args.units]
    if args.profile:
        return profile_from_csv(args.profile, displacement_V_per_m=rig.sensors.displacement_V_per_m)
    if not (np.isfinite(args.freq_hz) and args.freq_hz > 0):
        raise ValueError(f"--freq-hz: expected a positive frequency, got {args.freq_hz:g}")
    if not args.low < args.high:
        raise ValueError(f"--low {args.low:g} / --high {args.high:g}: expected low < high")
    lo, hi = args.low * scale, args.high * scale
    stroke = rig.actuator.stroke_m
    if max(abs(lo), abs(hi)) > stroke:
        raise ValueError(f"--low/--high: {1e3 * lo:.4g}..{1e3 * hi:.4g} mm is outside the"
                         f" actuator stroke (+-{1e3 * stroke:.4g} mm); check --units")
    if args.reference == "sine":
        return SineReference(args.freq_hz, lo, hi)
    cycles = max(1, int(np.ceil(args.duration_s * args.freq_hz)))
    if args.reference == "trapezoid":
        return trapezoid(lo, hi, args.freq_hz, cycles)
    return triangle(lo, hi, args.freq_hz, cycles)


def _specimen_from_arg(path: str, rig: Any, model: str) -> tuple[Any, list[Path]]:
    from backstep.fitting import fit_specimen, load_specimen_csv
    from backstep.io import load_specimen

    p = Path(path)
    if p.suffix.lower() == ".csv":
        data = load_specimen_csv(p, rig)
        try:
            return fit_specimen(data.displacement_m, data.force_N, model).model, [p]  # type: ignore[arg-type]
        except ValueError as exc:
            raise ValueError(f"{p}: {exc}") from None
    return load_specimen(p, rig), [p]


def cmd_tune(args: argparse.Namespace) -> int:
    import dataclasses

    from backstep import plots
    from backstep.design import Design, provenance, save_design
    from backstep.io import load_rig
    from backstep.simulation import SimulationOptions, simulate
    from tuning import TuningFailed, TuningOptions, robust_scenarios, tune

    out = _check_output(args.output, "-o", (".json",))
    plot = _check_output(args.plot, "--plot", (".png",))
    rig = load_rig(args.rig)
    if args.u_max_v is not None:
        if not (np.isfinite(args.u_max_v) and args.u_max_v > 0):
            raise ValueError(f"--u-max-v: expected a positive limit in V, got {args.u_max_v:g}")
        rig = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=args.u_max_v))
    if not (np.isfinite(args.duration_s) and args.duration_s >= 0.05):
        raise ValueError(f"--duration-s: expected at least 0.05 s, got {args.duration_s:g}")
    specimen, inputs = _specimen_from_arg(args.specimen, rig, args.model)
    reference = _reference_from_args(args, rig)
    if args.profile:
        inputs.append(Path(args.profile))
    say = _say(args)
    from backstep.simulation import rest_state

    x0 = rest_state(rig, specimen, float(reference.evaluate(np.array([0.0]))[0, 0]))
    horizon = min(args.duration_s, 0.25)
    if args.max_iter < 1:
        raise ValueError(f"--max-iter: expected a positive count, got {args.max_iter}")
    options = TuningOptions(duration_s=horizon, max_iter=args.max_iter,
                            scenarios=robust_scenarios() if args.robust else TuningOptions().scenarios,
                            ipopt_options={"print_level": 5} if args.verbose else {})
    try:
        result = tune(rig, specimen, reference, options, force_feedback=args.force_feedback,
                      initial_state=x0, progress=say)
    except TuningFailed as exc:
        from backstep.cli import SolverFailed

        raise SolverFailed(str(exc)) from None
    if say:
        say(f"simulating the design for {args.duration_s:g} s")
    ctrl_res = simulate(rig, _controller(specimen, result, args.force_feedback), reference,
                        options=SimulationOptions(duration_s=args.duration_s, initial_state=x0))
    design = Design(
        rig=rig, specimen=specimen, reference=reference, gains=result.gains,
        schedule=result.schedule, initial_state=x0, force_feedback=args.force_feedback,
        delay_samples=0, simulation_duration_s=args.duration_s,
        predicted=ctrl_res.metrics.to_dict(),
        tuning=result.to_dict(),
        provenance=provenance(["backstep", *sys.argv[1:]] if args.argv is None else args.argv,
                              inputs),
    )
    if plot is not None:
        plots.save_figure(plots.simulation_figure(ctrl_res, rig.limits.u_max_V,
                                                  "Tuned design on the design model"), plot)
    assert out is not None
    save_design(design, out)
    if not args.quiet:
        m = ctrl_res.metrics
        g = ", ".join(f"{c:.1f}" for c in result.gains)
        print(f"IPOPT: {result.status}, {result.iterations} iterations,"
              f" {result.wall_time_s:.1f} s ({len(options.scenarios)} scenario(s))")
        print(f"gains C1..C4 = {g} 1/s; schedule {result.schedule.to_dict()}")
        print(f"predicted on the design model: steady-state peak +-{m.steady_state_peak_error_V:.4g} V,"
              f" RMS {m.rms_error_V:.4g} V, max |u| {m.max_abs_u_V:.3g} V"
              f" (limit {rig.limits.u_max_V:g} V), saturated {100 * m.saturated_fraction:.2g} %")
        print(f"wrote {out}" + (f" and {plot}" if plot else ""))
    return 0


def _controller(specimen: Any, result: Any, force_feedback: bool) -> Any:
    from backstep.simulation import BacksteppingController

    return BacksteppingController(specimen, result.gains, result.schedule,
                                  force_feedback=force_feedback)


# ---------------------------------------------------------------- simulate
def cmd_simulate(args: argparse.Namespace) -> int:
    import dataclasses

    from backstep import plots
    from backstep.design import load_design
    from backstep.io import write_atomic
    from backstep.simulation import SimulationOptions, simulate
    from backstep.validation import validation_plant

    metrics_out = _check_output(args.metrics_json, "--metrics-json", (".json",))
    plot = _check_output(args.plot, "--plot", (".png",))
    design = load_design(args.design)
    duration = design.simulation_duration_s if args.duration_s is None else args.duration_s
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"--duration-s: expected a positive duration, got {duration:g}")
    ctrl = design.controller
    if args.delay:
        ctrl = dataclasses.replace(ctrl, delay_samples=1)
    validation = args.plant == "validation"
    plant = validation_plant(design.rig) if validation else None
    noisy = validation if args.noise is None else args.noise
    say = _say(args)
    res = simulate(design.rig, ctrl, design.reference, plant=plant,
                   options=SimulationOptions(duration_s=duration, noise=noisy, quantise=noisy,
                                             initial_state=design.initial_state),
                   progress=(lambda f: say(f"  simulated {100 * f:.0f} %")) if say else None)
    m = res.metrics
    doc = {"design": str(args.design), "plant": args.plant, "duration_s": duration,
           "delay_samples": ctrl.delay_samples, "noise": noisy, "metrics": m.to_dict()}
    if plot is not None:
        plots.save_figure(plots.simulation_figure(res, design.rig.limits.u_max_V,
                                                  f"{Path(args.design).name} on the {args.plant}"
                                                  " plant"), plot)
    if metrics_out is not None:
        write_atomic(metrics_out, json.dumps(doc, indent=2) + "\n")
    if not args.quiet:
        print(f"{args.design} on the {args.plant} plant, {duration:g} s"
              f"{', one-sample delay' if ctrl.delay_samples else ''}"
              f"{', noise and quantisation' if noisy else ''}:")
        print(f"  steady-state peak error +-{m.steady_state_peak_error_V:.4g} V (final"
              f" {m.window_s:.3g} s), RMS {m.rms_error_V:.4g} V")
        print(f"  max |u| {m.max_abs_u_V:.4g} V (limit {design.rig.limits.u_max_V:g} V),"
              f" saturated {100 * m.saturated_fraction:.2g} %, settling {1e3 * m.settling_time_s:.1f} ms")
        if design.predicted and args.plant == "model" and not args.delay:
            predicted = design.predicted.get("steady_state_peak_error_V", float("nan"))
            print(f"  design file predicted +-{predicted:.4g} V")
    return 0


# ---------------------------------------------------------------- reproduce-paper
def cmd_reproduce_paper(args: argparse.Namespace) -> int:
    from backstep.io import atomic_directory
    from backstep.paper import reproduce

    if not args.duration_s > 0.2:
        raise ValueError(f"--duration-s: expected more than 0.2 s (5 periods and a transient), "
                         f"got {args.duration_s}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a directory")
    with atomic_directory(out) as tmp:
        summary = reproduce(tmp, duration_s=args.duration_s, progress=_say(args))
    if not args.quiet:
        print((out / "results.md").read_text())
        print(f"wrote {out}/results.md, results.json and {len(list(out.glob('*.png')))} figures"
              f" in {summary['wall_time_s']:.1f} s")
    return 0


# ---------------------------------------------------------------- example-data
def cmd_example_data(args: argparse.Namespace) -> int:
    from backstep.datasets import write_examples
    from backstep.io import atomic_directory

    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a directory")
    with atomic_directory(out) as tmp:
        names = write_examples(tmp)
    if not args.quiet:
        for n, what in names.items():
            print(f"{out / n}: {what}")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the subcommands to the parser."""
    from backstep.fitting import MODEL_KINDS

    p = sub.add_parser("fit", help="fit a stiffness model to force-displacement data")
    p.add_argument("data", metavar="DATA.csv",
                   help="CSV with displacement_{m,mm,V} and force_{N,kN,V} columns")
    p.add_argument("--model", choices=MODEL_KINDS, default="poly")
    p.add_argument("--degree", type=int, default=4, help="polynomial degree (poly)")
    p.add_argument("--segments", type=int, default=3,
                   help="segments (pwl) or knot intervals (spline)")
    p.add_argument("--rig", default="paper", help="'paper' or a RIG.toml (for volts)")
    p.add_argument("-o", "--output", required=True, metavar="SPECIMEN.json")
    p.add_argument("--plot", metavar="FIT.png", help="data, fit, phi' and phi''")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("tune", help="tune gains and schedule by NLP (IPOPT) and write a design")
    p.add_argument("--specimen", required=True, metavar="SPECIMEN.json|DATA.csv")
    p.add_argument("--model", choices=MODEL_KINDS, default="spline",
                   help="model fitted when --specimen is a CSV (default spline)")
    p.add_argument("--rig", default="paper")
    p.add_argument("--reference", choices=("sine", "trapezoid", "triangle"), default="sine")
    p.add_argument("--profile", metavar="PROFILE.csv",
                   help="a sampled profile (time_s, displacement_{m,mm,V}) instead")
    p.add_argument("--freq-hz", type=float, default=30.0)
    p.add_argument("--low", type=float, default=0.8)
    p.add_argument("--high", type=float, default=1.8)
    p.add_argument("--units", choices=("V", "mm", "m"), default="V",
                   help="units of --low/--high (V: displacement-sensor volts)")
    p.add_argument("--u-max-v", type=float, default=None, help="input limit in V (rig's if unset)")
    p.add_argument("--duration-s", type=float, default=0.5,
                   help="simulated time for the prediction (the NLP uses min(this, 0.25 s))")
    p.add_argument("--robust", action="store_true",
                   help="tune over robust scenarios (valve, delay, noise, parameters, specimen)")
    p.add_argument("--force-feedback", action="store_true")
    p.add_argument("--max-iter", type=int, default=200, help="IPOPT iteration limit")
    p.add_argument("-o", "--output", required=True, metavar="DESIGN.json")
    p.add_argument("--plot", metavar="TUNE.png")
    p.set_defaults(func=cmd_tune, argv=None)

    p = sub.add_parser("simulate", help="simulate a design file")
    p.add_argument("design", metavar="DESIGN.json")
    p.add_argument("--plant", choices=("model", "validation"), default="model")
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--delay", action="store_true", help="one-sample computation delay")
    noise = p.add_mutually_exclusive_group()
    noise.add_argument("--noise", dest="noise", action="store_true", default=None,
                       help="sensor noise and quantisation (default: on for validation)")
    noise.add_argument("--no-noise", dest="noise", action="store_false")
    p.add_argument("--metrics-json", metavar="M.json")
    p.add_argument("--plot", metavar="SIM.png")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reproduce-paper",
                       help="reproduce the paper's comparison on the validation plant")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    p.add_argument("--duration-s", type=float, default=0.5,
                   help="simulated time per run in s (default 0.5)")
    p.set_defaults(func=cmd_reproduce_paper)

    p = sub.add_parser("example-data", help="write example specimen data sets (CSV)")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.set_defaults(func=cmd_example_data)

    try:
        from backstep.export import register_cli
    except ImportError:
        return
    register_cli(sub)
