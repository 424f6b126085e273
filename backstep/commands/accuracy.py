"""``backstep accuracy``: per-cycle accuracy of a rig log against a design's cyclic reference."""

from __future__ import annotations

import argparse
import json
from typing import Any

from backstep.commands._common import check_output


def cmd_accuracy(args: argparse.Namespace) -> int:
    from backstep import plots
    from backstep.accuracy import AccuracyOptions, accuracy_figure, cycle_accuracy, read_accuracy_log
    from backstep.design import load_design
    from backstep.io import guard_outputs, write_atomic

    guard_outputs({"--json": args.json, "--plot": args.plot},
                  {"LOG.csv": args.log, "--design": args.design})
    js = check_output(args.json, "--json", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    options = AccuracyOptions(class_percent=args.class_percent, phase_limit_deg=args.phase_limit_deg,
                              steady_cycles=args.steady_cycles, harmonics=args.harmonics,
                              converge_window=args.converge_window,
                              peak_detection=args.peak_detection)
    design = load_design(args.design)
    period = design.reference.period_s
    if period is None:
        raise ValueError(f"{args.design}: reference: a {design.reference.kind} reference has no"
                         f" period; cyclic accuracy needs a periodic reference")
    from backstep.accuracy import _log_columns, _log_unit

    t, y, r, source = read_accuracy_log(args.log, design)
    try:
        acc = cycle_accuracy(t, y, r, period, options, signal=_log_columns(design)[1].name,
                             unit=_log_unit(design))
    except ValueError as exc:
        raise ValueError(f"{args.log}: {exc}") from None
    doc = {"log": str(args.log), "design": str(args.design), "reference": source,
           **acc.to_dict()}
    if plot is not None:
        plots.save_figure(accuracy_figure(acc, f"{args.log}: error envelope over cycles"), plot)
    if js is not None:
        write_atomic(js, json.dumps(doc, indent=2) + "\n")
    if not args.quiet:
        s = design.rig.sensors
        v_per_si = {"N": s.force_V_per_N, "m": s.displacement_V_per_m}.get(acc.unit)
        print(f"{args.log}: {acc.n_cycles} cycles against {source}")
        print(acc.summary(1.0, acc.unit) if v_per_si is None else acc.summary(v_per_si, "V"))
    return 0 if acc.passed or not args.fail_exit else 1


def register(sub: Any) -> None:
    p = sub.add_parser("accuracy", help="per-cycle peak/valley, amplitude and phase accuracy of"
                                        " a rig log")
    p.add_argument("log", metavar="LOG.csv",
                   help="time_s and the controlled output: position_mm (or _m, _um, _V;"
                        " force_N/_kN/_V in force control, strain_ue/_%% in strain control);"
                        " optionally reference_* (else the design's reference at the log's"
                        " times)")
    p.add_argument("--design", required=True, metavar="DESIGN.json")
    p.add_argument("--class-percent", type=float, default=1.0,
                   help="accuracy class: peak/valley error allowed in %% of range (ISO 4965-1 /"
                        " ASTM E467: 1 %%)")
    p.add_argument("--phase-limit-deg", type=float, default=None,
                   help="convergence also needs the fundamental's phase error within this")
    p.add_argument("--steady-cycles", type=int, default=5,
                   help="final cycles that must be within the class to pass")
    p.add_argument("--converge-window", type=int, default=1,
                   help="judge convergence on the mean over this many cycles (1: each cycle)")
    p.add_argument("--harmonics", type=int, default=10, help="harmonics of the per-cycle fit")
    p.add_argument("--peak-detection", choices=("harmonic_fit", "raw"), default="harmonic_fit")
    p.add_argument("--fail-exit", action="store_true",
                   help="exit status 1 when the log fails its class")
    p.add_argument("--json", metavar="ACC.json")
    p.add_argument("--plot", metavar="ACC.png")
    p.set_defaults(func=cmd_accuracy)
