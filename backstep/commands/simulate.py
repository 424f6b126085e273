"""``backstep simulate``: run a design file on the design model or the validation plant."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from backstep.commands._common import check_output, say_for


def cmd_simulate(args: argparse.Namespace) -> int:
    from backstep.commands.excite import simulate_if_experiment

    if (code := simulate_if_experiment(args)) is not None:  # an experiment file (excite)
        return code
    import dataclasses

    from backstep import plots
    from backstep.design import load_design
    from backstep.io import guard_outputs, write_atomic
    from backstep.simulation import SimulationOptions, simulate
    from backstep.validation import ValidationSpecimen, validation_plant

    guard_outputs({"--metrics-json": args.metrics_json, "--plot": args.plot}, {"DESIGN.json": args.design})
    metrics_out = check_output(args.metrics_json, "--metrics-json", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    design = load_design(args.design)
    duration = design.simulation_duration_s if args.duration_s is None else args.duration_s
    if not (np.isfinite(duration) and duration > 0):
        raise ValueError(f"--duration-s: expected a positive duration, got {duration:g}")
    ctrl = design.controller
    if args.delay:
        ctrl = dataclasses.replace(ctrl, delay_samples=1)
    validation = args.plant != "model"
    # The truth's static backbone is the design's own specimen model (the best estimate of
    # the measured curve); the validation plant adds what no static fit has.
    plant = validation_plant(design.rig, ValidationSpecimen(backbone=design.specimen),
                             variant="two-chamber" if args.plant == "validation"
                             else "load-pressure") if validation else None
    noisy = validation if args.noise is None else args.noise
    say = say_for(args)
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


def register(sub: Any) -> None:
    p = sub.add_parser("simulate", help="simulate a design file")
    p.add_argument("design", metavar="DESIGN.json")
    p.add_argument("--plant", choices=("model", "validation", "load-pressure"), default="model",
                   help="validation: the two-chamber plant (v2); load-pressure: the first one")
    p.add_argument("--duration-s", type=float, default=None)
    p.add_argument("--delay", action="store_true", help="one-sample computation delay")
    noise = p.add_mutually_exclusive_group()
    noise.add_argument("--noise", dest="noise", action="store_true", default=None,
                       help="sensor noise and quantisation (default: on for validation)")
    noise.add_argument("--no-noise", dest="noise", action="store_false")
    p.add_argument("--metrics-json", metavar="M.json")
    p.add_argument("--plot", metavar="SIM.png")
    p.add_argument("--log", metavar="LOG.csv", help="experiment files: write the log for identify")
    p.set_defaults(func=cmd_simulate)
