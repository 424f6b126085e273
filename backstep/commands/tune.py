"""``backstep tune``: gains and schedule by NLP, written as a design file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

from backstep.commands._common import check_output, say_for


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
    from backstep.io import guard_outputs, load_rig
    from backstep.simulation import SimulationOptions, simulate
    from tuning import TuningFailed, TuningOptions, robust_scenarios, tune

    guard_outputs({"-o": args.output, "--plot": args.plot}, {"--specimen": args.specimen, "--profile": args.profile,
                                                             "--rig": None if args.rig == "paper" else args.rig})
    out = check_output(args.output, "-o", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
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
    say = say_for(args)
    from backstep.commands._controller_args import controller_from_args
    from backstep.simulation import rest_state

    controller = controller_from_args(args, rig, specimen)
    x0 = rest_state(rig, specimen, float(reference.evaluate(np.array([0.0]))[0, 0]))
    horizon = min(args.duration_s, 0.25)
    if args.max_iter < 1:
        raise ValueError(f"--max-iter: expected a positive count, got {args.max_iter}")
    options = TuningOptions(duration_s=horizon, max_iter=args.max_iter,
                            scenarios=robust_scenarios() if args.robust else TuningOptions().scenarios,
                            ipopt_options={"print_level": 5} if args.verbose else {})
    try:
        result = tune(rig, controller, reference, options, initial_state=x0, progress=say)
    except TuningFailed as exc:
        from backstep.errors import SolverFailed

        raise SolverFailed(str(exc)) from None
    if say:
        say(f"simulating the design for {args.duration_s:g} s")
    tuned = controller.with_gains(result.gains, result.schedule)
    ctrl_res = simulate(rig, tuned, reference,
                        options=SimulationOptions(duration_s=args.duration_s, initial_state=x0))
    design = Design(
        rig=rig, controller=tuned, reference=reference, initial_state=x0,
        simulation_duration_s=args.duration_s,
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
        print(f"{tuned.describe()}")
        print(f"gains {', '.join(result.gain_names)} = {g} 1/s; schedule"
              f" {result.schedule.describe()}")
        print(f"predicted on the design model: steady-state peak +-{m.steady_state_peak_error_V:.4g} V,"
              f" RMS {m.rms_error_V:.4g} V, max |u| {m.max_abs_u_V:.3g} V"
              f" (limit {rig.limits.u_max_V:g} V), saturated {100 * m.saturated_fraction:.2g} %")
        print(f"wrote {out}" + (f" and {plot}" if plot else ""))
    return 0


def register(sub: Any) -> None:
    from backstep.commands._controller_args import add_controller_arguments
    from backstep.fitting import MODEL_KINDS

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
    add_controller_arguments(p, integral_default=False, estimator_default="observer")
    p.add_argument("--max-iter", type=int, default=200, help="IPOPT iteration limit")
    p.add_argument("-o", "--output", required=True, metavar="DESIGN.json")
    p.add_argument("--plot", metavar="TUNE.png")
    p.set_defaults(func=cmd_tune, argv=None)
