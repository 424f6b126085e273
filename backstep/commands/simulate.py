"""``backstep simulate``: run a design file on the design model or the validation plant."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from backstep.commands._common import check_output, check_samples, judge_plant, say_for


def cmd_simulate(args: argparse.Namespace) -> int:
    from backstep.commands.excite import simulate_if_experiment

    if args.program is not None:  # a test program through the exported station C
        from backstep.commands.program import simulate_program

        return simulate_program(args)
    if args.design is None:
        raise ValueError("DESIGN.json: missing (or give --program PROGRAM.toml)")
    if (code := simulate_if_experiment(args)) is not None:  # an experiment file (excite)
        return code
    import dataclasses

    import numpy as np

    from backstep import plots
    from backstep.design import load_design
    from backstep.io import atomic_paths, guard_outputs, write_atomic
    from backstep.simulation import SimulationOptions, simulate, volts_per_output_unit

    guard_outputs({"--metrics-json": args.metrics_json, "--plot": args.plot}, {"DESIGN.json": args.design})
    metrics_out = check_output(args.metrics_json, "--metrics-json", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    design = load_design(args.design)
    duration = design.simulation_duration_s if args.duration_s is None else args.duration_s
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"--duration-s: expected a positive duration, got {duration:g}")
    check_samples("--duration-s" if args.duration_s is not None else f"{args.design}:"
                  " simulation_duration_s", duration, design.rig.limits.sample_rate_Hz)
    ctrl = design.controller
    if args.delay:
        ctrl = dataclasses.replace(ctrl, delay_samples=min(ctrl.delay_samples + 1, 2))
    validation = args.plant != "model"
    # The truth's static backbone is the design's own specimen model (the best estimate of
    # the measured curve); the validation plant adds what no static fit has.
    # For force and strain designs the validation plant has the rig's frame compliance
    # (and its extensometer for strain).
    plant = judge_plant(design.rig, ctrl, "two-chamber" if args.plant == "validation"
                        else "load-pressure") if validation else None
    noisy = validation if args.noise is None else args.noise
    say = say_for(args)
    cyclic = None
    if args.cyclic is not None:
        from backstep.cyclic import CyclicOptions, cyclic_compensator

        cyclic = cyclic_compensator(design.rig, design.controller, design.reference,
                                    CyclicOptions(method=args.cyclic.replace("-", "_")))
    res = simulate(design.rig, ctrl, design.reference, plant=plant, cyclic=cyclic,
                   options=SimulationOptions(duration_s=duration, noise=noisy, quantise=noisy,
                                             seed=args.seed, initial_state=design.initial_state),
                   progress=(lambda f: say(f"  simulated {100 * f:.0f} %")) if say else None)
    m = res.metrics
    where = {"model": f"its design model ({ctrl.model.name}: the design's own prediction)",
             "validation": "the two-chamber validation plant (the default judge)",
             "load-pressure": "the load-pressure validation plant"}[args.plant]
    doc = {"design": str(args.design), "plant": args.plant, "plant_description": where,
           "duration_s": duration, "delay_samples": ctrl.delay_samples, "noise": noisy,
           "seed": args.seed, "metrics": m.to_dict(),
           **({} if res.cyclic is None else {"cyclic": res.cyclic})}
    acc = _cyclic_accuracy(res, design.reference)
    if acc is not None:
        doc["cyclic_accuracy"] = acc.to_dict()
    with atomic_paths(plot, metrics_out) as (plot_tmp, metrics_tmp):  # both or none
        if plot_tmp is not None:
            plots.save_figure(plots.simulation_figure(res, design.rig.limits.u_max_V,
                                                      f"{Path(args.design).name} on {where}"),
                              plot_tmp)
        if metrics_tmp is not None:
            write_atomic(metrics_tmp, json.dumps(doc, indent=2) + "\n")
    if not args.quiet:
        unit, k = _print_units(args.units, design)
        print(f"{args.design} on {where}, {duration:g} s"
              f"{f', {ctrl.delay_samples}-sample delay' if ctrl.delay_samples else ''}"
              f"{f', noise and quantisation (seed {args.seed})' if noisy else ', no noise'}:")
        print(f"  steady-state peak error +-{k * m.steady_state_peak_error_V:.4g} {unit} (final"
              f" {m.window_s:.3g} s), RMS {k * m.rms_error_V:.4g} {unit}, static offset"
              f" {k * m.static_offset_V:+.3g} {unit}")
        settling = (f"settling {1e3 * m.settling_time_s:.1f} ms" if m.settling_time_s > 0 else
                    "no start-up error beyond twice the steady-state peak")
        print(f"  max |u| {m.max_abs_u_V:.4g} V (limit {design.rig.limits.u_max_V:g} V),"
              f" saturated {100 * m.saturated_fraction:.2g} %, {settling}")
        if m.saturated_fraction > 0.05:
            print(f"  warning: the command sits on the valve limit in"
                  f" {100 * m.saturated_fraction:.0f} % of the samples: not a usable design")
        if res.cyclic is not None:
            info = res.cyclic
            stab = info.get("stability")
            print(f"  cyclic compensation ({args.cyclic}): "
                  + (info["reason"] if not info["active"] else
                     f"final amplitude gain {info['amplitude_gain'][-1]:.4g}, time advance"
                     f" {1e6 * info['time_advance_s'][-1]:.3g} us"
                     + ("" if stab is None else
                        f", learning rho {stab['spectral_radius_model']:.3g} (design model),"
                        f" {stab['spectral_radius_margin']:.3g} (margin loop)")))
        if acc is not None:
            # SI -> the units printed (volts of the mode's sensor; mm/m: displacement)
            v_per_si = (m.steady_state_peak_error_V / m.steady_state_peak_error_output
                        if m.steady_state_peak_error_output > 0 else
                        volts_per_output_unit(design.rig, ctrl.mode))
            print(acc.summary(k * v_per_si, unit))
        if args.plant == "model" and not args.delay and design.predicted:
            predicted = design.predicted.get("steady_state_peak_error_V", float("nan"))
            print(f"  design file predicted +-{k * predicted:.4g} {unit}")
        if args.plant == "model" and design.validation.get("metrics"):
            v = design.validation["metrics"]["steady_state_peak_error_V"]
            print(f"  (on the validation plant the design file records +-{k * v:.4g} {unit}:"
                  f" simulate --plant validation)")
    return 0


def _cyclic_accuracy(res: Any, reference: Any) -> Any:
    """Per-cycle accuracy of a run of a periodic reference (None: aperiodic, or too short
    for one cycle after the first)."""
    from backstep.accuracy import accuracy_from_result

    period = reference.period_s
    if period is None or res.t[-1] < 2 * period:
        return None
    return accuracy_from_result(res, reference)


def _print_units(units: str | None, design: Any) -> tuple[str, float]:
    """(unit, factor from the mode's sensor volts): V, or a unit of the design's mode
    (default: the unit the design file names, V for displacement designs)."""
    from backstep.modes import unit_scale
    from backstep.simulation import volts_per_output_unit

    mode = design.controller.mode
    if units is None:
        units = "V" if mode.kind == "displacement" else design.unit
    if units == "V":
        return "V", 1.0
    try:
        scale = unit_scale(mode.kind, units)
    except ValueError:
        raise ValueError(f"--units {units}: not a unit of {mode.name} control; allowed: V,"
                         f" {', '.join(mode.units)}") from None
    return units, 1.0 / (volts_per_output_unit(design.rig, mode) * scale)


def register(sub: Any) -> None:
    p = sub.add_parser("simulate", help="simulate a design file")
    p.add_argument("design", metavar="DESIGN.json", nargs="?")
    p.add_argument("--plant", choices=("model", "validation", "load-pressure"), default="model",
                   help="validation: the two-chamber plant (v2); load-pressure: the first one")
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--delay", action="store_true",
                   help="one more sample of computation delay than the design assumes")
    p.add_argument("--seed", type=int, default=0, help="noise seed")
    p.add_argument("--units", choices=("V", "mm", "m", "um", "N", "kN", "ue", "%", "m/m"),
                   default=None,
                   help="units of the errors printed: V (the mode's sensor volts) or a unit of"
                        " the design's mode (default: V for displacement, the design's unit"
                        " otherwise)")
    noise = p.add_mutually_exclusive_group()
    noise.add_argument("--noise", dest="noise", action="store_true", default=None,
                       help="sensor noise and quantisation (default: on for validation)")
    noise.add_argument("--no-noise", dest="noise", action="store_false")
    p.add_argument("--cyclic", choices=("amplitude-phase", "learning", "both"), default=None,
                   help="per-cycle compensation of a periodic reference (docs/cyclic.md)")
    p.add_argument("--metrics-json", metavar="M.json")
    p.add_argument("--plot", metavar="SIM.png")
    p.add_argument("--log", metavar="LOG.csv", help="experiment files: write the log for identify")
    from backstep.commands.program import add_simulate_arguments

    add_simulate_arguments(p)
    p.set_defaults(func=cmd_simulate)
