"""``backstep tune``: gains and schedule by NLP, written as a design file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from backstep.commands._common import MODEL_CHOICES, check_output, say_for

#: A profile longer than this (in samples of the rig) is refused: no run uses it.
MAX_PROFILE_S = 60.0
#: ``--max-time``: the default bound (the slowest tunes measured took 71-171 s of CPU,
#: issue 21) and the largest accepted.
DEFAULT_MAX_TIME_S = 900.0
MAX_TIME_S = 86_400.0

UNIT_CHOICES = ("V", "mm", "m", "um", "N", "kN", "ue", "%", "m/m")
UNITS_CHOICES_HELP = (UNIT_CHOICES, "units of --low/--high in the --mode's quantity: V (the"
                      " mode's sensor volts), mm|m|um (displacement), N|kN (force), ue|%%|m/m"
                      " (strain)")


def unit_factor(args: argparse.Namespace, rig: Any) -> tuple[Any, str, float]:
    """(mode, unit, SI per unit) of ``--low``/``--high``: V is the mode's sensor volts
    (displacement transducer, load cell or extensometer), the rest the mode's units."""
    from backstep.commands._controller_args import mode_from_args
    from backstep.modes import unit_scale
    from backstep.simulation import volts_per_output_unit

    mode = mode_from_args(args)
    if args.units == "V":
        return mode, "V", 1.0 / volts_per_output_unit(rig, mode)
    try:
        return mode, args.units, unit_scale(mode.kind, args.units)
    except ValueError:
        raise ValueError(f"--units {args.units}: not a unit of {mode.name} control; allowed:"
                         f" V, {', '.join(mode.units)}") from None


def _reference_from_args(args: argparse.Namespace, rig: Any) -> Any:
    import numpy as np

    from backstep.reference import SineReference, profile_from_csv, trapezoid, triangle

    mode, unit, scale = unit_factor(args, rig)
    if args.profile:
        # A force profile in N/kN/V (load cell), strain in ue/pct/m/m/V (extensometer).
        from backstep.simulation import volts_per_output_unit

        profile = profile_from_csv(args.profile,
                                   displacement_V_per_m=rig.sensors.displacement_V_per_m,
                                   quantity=mode.kind,
                                   volts_to_si=None if mode.kind == "displacement"
                                   else 1.0 / volts_per_output_unit(rig, mode))
        fs = rig.limits.sample_rate_Hz
        n, span = len(profile.times_s), profile.times_s[-1]
        most = int(MAX_PROFILE_S * fs)
        if n > most:
            raise ValueError(f"--profile {args.profile}: {n:,} points, expected at most {most:,}"
                             f" (one per sample of {MAX_PROFILE_S:g} s at the rig's {fs:g} Hz)")
        if span > args.duration_s:
            import warnings

            warnings.warn(f"--profile {args.profile}: spans {span:.4g} s ({n:,} points); the"
                          f" tune simulates its first {min(args.duration_s, 0.25):g} s and"
                          f" predicts {args.duration_s:g} s (--duration-s, at most 60 s): the"
                          f" rest is not used", UserWarning, stacklevel=2)
        return profile
    if not (np.isfinite(args.freq_hz) and args.freq_hz > 0):
        raise ValueError(f"--freq-hz: expected a positive frequency, got {args.freq_hz:g}")
    f_max = rig.limits.sample_rate_Hz / 20  # 10 samples per half period at least
    if args.freq_hz > f_max:
        raise ValueError(f"--freq-hz: expected at most {f_max:g} Hz (fs/20 at the rig's"
                         f" {rig.limits.sample_rate_Hz:g} Hz sampling), got {args.freq_hz:g}")
    if not args.low < args.high:
        raise ValueError(f"--low {args.low:g} / --high {args.high:g}: expected low < high")
    lo, hi = args.low * scale, args.high * scale
    stroke = rig.actuator.stroke_m
    if mode.kind == "displacement" and max(abs(lo), abs(hi)) > stroke:
        raise ValueError(f"--low/--high: {1e3 * lo:.4g}..{1e3 * hi:.4g} mm is outside the"
                         f" actuator stroke (+-{1e3 * stroke:.4g} mm); check --units")
    if mode.kind == "force" and max(abs(lo), abs(hi)) >= rig.max_force_N:
        raise ValueError(f"--low/--high: {lo:.4g}..{hi:.4g} N reaches the rig's force capacity"
                         f" P_s A = {rig.max_force_N:.4g} N; check --units")
    if mode.kind == "strain":
        r = rig.sensors.extensometer_range_m_per_m or 0.0
        if max(abs(lo), abs(hi)) > r:
            raise ValueError(f"--low/--high: {lo:.4g}..{hi:.4g} m/m is outside the"
                             f" extensometer's range +-{r:.4g} m/m; check --units")
    if args.reference == "sine":
        return SineReference(args.freq_hz, lo, hi)
    cycles = max(1, int(np.ceil(args.duration_s * args.freq_hz)))
    if args.reference == "trapezoid":
        return trapezoid(lo, hi, args.freq_hz, cycles)
    return triangle(lo, hi, args.freq_hz, cycles)


def initial_rest_state(rig: Any, controller: Any, reference: Any
                       ) -> tuple[float, float, float, float]:
    """At rest where the design model's output equals the reference at t = 0."""
    import numpy as np

    from backstep.simulation import default_plant, rest_position

    yr0 = reference.evaluate(np.array([0.0]))[:, 0]
    x1 = rest_position(controller, yr0, controller.parameters(rig))
    x = default_plant(rig, controller).rest_state(x1)
    return (float(x[0]), float(x[1]), float(x[2]), float(x[3]))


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


def _error_units(args: argparse.Namespace, rig: Any) -> tuple[str, float]:
    """Errors as the user gave the reference: (unit, factor from the sensor's volts)."""
    from backstep.simulation import volts_per_output_unit

    mode, unit, scale = unit_factor(args, rig)
    return unit, 1.0 / (volts_per_output_unit(rig, mode) * scale)


def cmd_tune(args: argparse.Namespace) -> int:
    import dataclasses

    import numpy as np

    from backstep.commands._controller_args import controller_from_args
    from backstep.design import provenance, save_design
    from backstep.errors import RunFailed, SolverFailed
    from backstep.io import atomic_paths, guard_outputs, load_rig
    from tuning.options import RANGE_MAX_DRAWS, RANGE_MAX_DURATION_S

    guard_outputs({"-o": args.output, "--plot": args.plot},
                  {"--specimen": args.specimen, "--profile": args.profile,
                   "--rig": None if args.rig == "paper" else args.rig})
    out = check_output(args.output, "-o", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    rig = load_rig(args.rig)
    if args.u_max_v is not None:
        if not (np.isfinite(args.u_max_v) and args.u_max_v > 0):
            raise ValueError(f"--u-max-v: expected a positive limit in V, got {args.u_max_v:g}")
        rig = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=args.u_max_v))
    if not (np.isfinite(args.duration_s) and 0.05 <= args.duration_s <= 60):
        raise ValueError(f"--duration-s: expected 0.05 .. 60 s, got {args.duration_s:g}")
    if not 1 <= args.max_iter <= 10_000:
        raise ValueError(f"--max-iter: expected 1 .. 10000, got {args.max_iter}")
    if not (np.isfinite(args.max_time) and 1 <= args.max_time <= MAX_TIME_S):
        raise ValueError(f"--max-time: expected 1 .. {MAX_TIME_S:g} s of wall time, got"
                         f" {args.max_time:g}")
    if not (np.isfinite(args.margin_gain) and 1.0 <= args.margin_gain <= 4.0):
        raise ValueError(f"--margin-gain: expected a factor in [1, 4], got {args.margin_gain:g}")
    if not 0 <= args.range_draws <= RANGE_MAX_DRAWS:
        raise ValueError(f"--range-draws: expected 0 .. {RANGE_MAX_DRAWS}, got {args.range_draws}")
    if not (np.isfinite(args.sigma_min) and args.sigma_min > 0):
        raise ValueError(f"--sigma-min: expected a positive decay rate in 1/s, got"
                         f" {args.sigma_min:g}")
    specimen, inputs = _specimen_from_arg(args.specimen, rig, args.model)
    reference = _reference_from_args(args, rig)
    if args.profile:
        inputs.append(Path(args.profile))
    say = say_for(args)
    controller = controller_from_args(args, rig, specimen)
    # SciPy's optimisers and the simulator: loaded once the arguments and files are read
    from backstep import plots
    from backstep.simulation import SimulationDiverged
    from tuning import MarginOptions, PredictionOptions, TuningFailed, TuningOptions, tune
    from tuning.scenarios import NOMINAL

    x0 = initial_rest_state(rig, controller, reference)
    if say:
        say(f"tuning {controller.describe()}")
        say(f"reference: {_describe_reference(args, reference)}")
    margin = MarginOptions(enabled=not args.no_margin, gain_scale=args.margin_gain,
                           extra_delay=args.margin_delay, sigma_min_per_s=args.sigma_min)
    options = TuningOptions(duration_s=min(args.duration_s, 0.25), max_iter=args.max_iter,
                            scenarios=NOMINAL if args.nominal else None, solver=args.solver,
                            margin=margin,
                            ipopt_options={"print_level": 5} if args.verbose else {},
                            max_time_s=args.max_time)
    prediction = PredictionOptions(duration_s=args.duration_s, validation=True,
                                   range_draws=0 if args.no_range else args.range_draws)
    try:
        result = tune(rig, controller, reference, options, initial_state=x0,
                      progress=_with_estimate(say, args) if say else None,
                      prediction=prediction)
    except TuningFailed as exc:
        if exc.status == "max_time":
            raise RunFailed(str(exc)) from None
        raise SolverFailed(str(exc)) from None
    except SimulationDiverged as exc:
        raise SolverFailed(f"a run diverged while tuning: {exc}") from None
    tuned = result.controller
    design = result.design(
        display_unit=None if args.units == "V" or tuned.mode.kind == "displacement"
        else args.units,
        provenance=provenance(["backstep", *sys.argv[1:]] if args.argv is None else args.argv,
                              inputs))
    assert out is not None
    with atomic_paths(out, plot) as (out_tmp, plot_tmp):  # the design and its figure, or none
        if plot_tmp is not None:
            plots.save_figure(plots.simulation_figure(result.prediction, rig.limits.u_max_V,
                                                      "Tuned design on the design model"),
                              plot_tmp)
        assert out_tmp is not None
        save_design(design, out_tmp)
    if not args.quiet:
        _print_summary(args, rig, result, RANGE_MAX_DURATION_S)
        print(f"wrote {out}" + (f" and {plot}" if plot else ""))
    return 0


def _print_summary(args: argparse.Namespace, rig: Any, result: Any, range_max_s: float) -> None:
    """The tune's result in the user's units: solver, design, margin, predictions."""
    margin, spread, val = result.margin_options, result.monte_carlo, result.validation
    unit, k = _error_units(args, rig)
    print(f"{result.solver.upper()}: {result.status}, {result.iterations} iterations,"
          f" {result.evaluations} evaluations, {result.wall_time_s:.1f} s"
          f" ({len(result.scenarios)} scenario(s){', robust' if not args.nominal else ''})")
    print(f"{result.controller.describe()}")
    g = ", ".join(f"{c:.1f}" for c in result.gains)
    print(f"gains {', '.join(result.gain_names)} = {g} 1/s; reduction schedule"
          f" {result.schedule.describe()}")
    slowest = result.slowest_margin()
    if slowest is not None:
        print(f"stability margin: with gains x {margin.gain_scale:g} and"
              f" {margin.extra_delay} more sample(s) of delay, slowest decay"
              f" {slowest[1]:.0f} 1/s ({slowest[0]}; required"
              f" >= {margin.sigma_min_per_s:g} 1/s in every scenario)")
        start = result.startup_max_abs_u_V()
        if start is not None:
            print(f"  start-up in that loop: max |u| {start:.3g} V"
                  f" (limit {rig.limits.u_max_V:g} V)")
    else:
        print("stability margin: not constrained (--no-margin)")
    m = result.prediction.metrics
    print(f"prediction, steady-state peak error (final {m.window_s:.3g} s), in {unit}:")
    if spread is not None:
        what = (f"median +-{k * spread.p50_peak_error_V:.4g}, 95 %"
                f" +-{k * spread.p95_peak_error_V:.4g}"
                if spread.unstable_draws < spread.samples else "every draw unstable")
        span = f", first {range_max_s:g} s" if args.duration_s > range_max_s else ""
        print(f"  validation plant, {spread.samples} draws{span}  {what}; unstable"
              f" {spread.unstable_draws} (P(unstable) <= {spread.unstable_upper_bound:.2g}"
              f" at {100 * spread.confidence:g} %)")
        print(f"    over {spread.uncertainty} ({spread.wall_time_s:.1f} s)")
        print("  detail, at the nominal parameters:")
    print(f"  design model                 +-{k * m.steady_state_peak_error_V:.4g}"
          f" (offset {k * m.static_offset_V:+.2g}), max |u| {m.max_abs_u_V:.3g} V"
          f" (limit {rig.limits.u_max_V:g} V)")
    if val.run is None:
        print(f"  validation plant             diverged: {val.diverged}")
        return
    v = val.run.metrics
    print(f"  validation plant (noise)     +-{k * v.steady_state_peak_error_V:.4g}"
          f" (offset {k * v.static_offset_V:+.2g}), max |u| {v.max_abs_u_V:.3g} V,"
          f" saturated {100 * v.saturated_fraction:.2g} %")
    if val.mismatch:
        hints = []
        if val.hints.richer_model is not None:
            hints.append(f"--design-model {val.hints.richer_model}")
        if val.hints.integral:
            hints.append("--integral")
        if val.hints.identify_rig:
            hints.append("identify the rig (backstep excite / identify)")
        what = (f"try {', '.join(hints)}" if hints else
                "the richest design model with integral action on an identified rig"
                " still misses what the validation plant has: see docs/validation.md")
        print(f"  warning: the validation plant's error is {val.error_ratio:.1f}x the design"
              f" model's: trust the validation figure, not the model's ({what})")


def _with_estimate(say: Any, args: argparse.Namespace) -> Any:
    """``say``, plus one line at the first solver iteration: the measured time of that
    iteration, what ``--max-iter`` iterations would take at that pace, the fallback and
    the bound (issue 21: a tune says how long it may take)."""
    import time

    start = time.perf_counter()
    marks: dict[str, float] = {}

    def progress(msg: str) -> None:
        say(msg)
        now = time.perf_counter()
        if msg.startswith("solving with") and "solve" not in marks:
            marks["solve"] = now
        elif msg.lstrip().startswith("iteration") and "solve" in marks and "told" not in marks:
            marks["told"] = now
            per = now - marks["solve"]
            fallback = ("; if SLSQP fails, IPOPT follows (as many iterations again)"
                        if args.solver == "auto" else "")
            say(f"  first iteration {per:.2g} s (NLP built in {marks['solve'] - start:.2g} s):"
                f" at this pace at most ~{per * args.max_iter:.0f} s for --max-iter"
                f" {args.max_iter}{fallback}; stopped at --max-time {args.max_time:g} s")

    return progress


def _describe_reference(args: argparse.Namespace, reference: Any) -> str:
    if args.profile:
        return f"profile {args.profile}"
    defaults = {"freq_hz": 30.0, "low": 0.8, "high": 1.8, "units": "V", "reference": "sine",
                "mode": "displacement"}
    given = [k for k, v in defaults.items() if getattr(args, k, v) != v]
    note = "" if given else " (the defaults: the paper's test)"
    return (f"{args.reference} {args.freq_hz:g} Hz between {args.low:g} and {args.high:g}"
            f" {args.units}{note}")


def register(sub: Any) -> None:
    from backstep.commands._controller_args import add_controller_arguments
    p = sub.add_parser("tune", help="tune gains and schedule by NLP (exact gradients, robust,"
                       " with a stability margin) and write a design")
    p.add_argument("--specimen", required=True, metavar="SPECIMEN.json|DATA.csv")
    p.add_argument("--model", choices=MODEL_CHOICES, default="spline",
                   help="model fitted when --specimen is a CSV (default spline)")
    p.add_argument("--rig", default="paper")
    p.add_argument("--reference", choices=("sine", "trapezoid", "triangle"), default="sine")
    p.add_argument("--profile", metavar="PROFILE.csv",
                   help="a sampled profile instead: time_s and displacement_{m,mm,V},"
                        " force_{N,kN,V} or strain_{ue,pct,V} (the --mode's quantity)")
    p.add_argument("--freq-hz", type=float, default=30.0)
    p.add_argument("--low", type=float, default=0.8)
    p.add_argument("--high", type=float, default=1.8)
    p.add_argument("--units", choices=UNITS_CHOICES_HELP[0], default="V",
                   help=UNITS_CHOICES_HELP[1])
    p.add_argument("--u-max-v", type=float, default=None, help="input limit in V (rig's if unset)")
    p.add_argument("--duration-s", type=float, default=0.5,
                   help="simulated time for the prediction (the NLP uses min(this, 0.25 s))")
    robust = p.add_mutually_exclusive_group()
    robust.add_argument("--robust", action="store_true", default=True,
                        help="tune over robust scenarios: valve, delay, noise, parameters (from"
                             " the rig's standard errors when it has them), specimen (default)")
    robust.add_argument("--nominal", action="store_true",
                        help="tune on the nominal design model only (not for a real rig)")
    add_controller_arguments(p, integral_default=True, estimator_default="spool")
    p.add_argument("--solver", choices=("auto", "ipopt", "slsqp"), default="auto",
                   help="NLP solver, exact gradients either way (auto: SLSQP, then IPOPT if it"
                        " fails)")
    p.add_argument("--margin-gain", type=float, default=1.25,
                   help="stability margin: every gain times this ...")
    p.add_argument("--margin-delay", type=int, choices=(0, 1), default=1,
                   help="... and this many more samples of delay ...")
    p.add_argument("--sigma-min", type=float, default=20.0,
                   help="... must still decay at this rate, 1/s")
    p.add_argument("--no-margin", action="store_true",
                   help="do not constrain the stability margin (not for a real rig)")
    p.add_argument("--max-iter", type=int, default=100, help="solver iteration limit")
    p.add_argument("--max-time", type=float, default=DEFAULT_MAX_TIME_S, metavar="SECONDS",
                   help="wall-time bound of the tune: past it, at the next solver iteration, the"
                        " run fails (exit 1) and writes nothing")
    p.add_argument("--range-draws", type=int, default=100, metavar="N",
                   help="Monte-Carlo draws on the validation plant for the prediction's range"
                        " (median and 95 %%, on every core, at most 2 s simulated each; default"
                        " 100, at most 1000)")
    p.add_argument("--no-range", action="store_true",
                   help="skip the Monte-Carlo range: print the nominal prediction only")
    p.add_argument("-o", "--output", required=True, metavar="DESIGN.json")
    p.add_argument("--plot", metavar="TUNE.png")
    p.set_defaults(func=cmd_tune, argv=None)
