"""``backstep identify``: rig parameters from a logged experiment, written as a RIG.toml."""

from __future__ import annotations

import argparse
import json
import sys
import tomllib
from pathlib import Path
from typing import Any

from backstep.commands._common import check_output, say_for

__all__ = ["register", "cmd_identify"]


def cmd_identify(args: argparse.Namespace) -> int:
    from backstep.io import atomic_paths, guard_outputs, load_rig, write_atomic
    from backstep.rig import Rig

    guard_outputs({"-o": args.output, "--plot": args.plot, "--report": args.report},
                  {"LOG.csv": args.log, "--rig": args.rig,
                   **({"--holdout": args.holdout} if args.holdout else {})})
    out = check_output(args.output, "-o", (".toml",))
    plot = check_output(args.plot, "--plot", (".png",))
    report = check_output(args.report, "--report", (".json",))
    assert out is not None
    if args.max_iter < 1:
        raise ValueError(f"--max-iter: expected a positive count, got {args.max_iter}")
    rig = load_rig(args.rig)
    # SciPy (the identification package): loaded once the arguments and the rig are read
    from backstep.identification import IdentificationOptions, identify, read_log
    from backstep.identification.report import figure, report_lines, rig_toml

    try:
        options = IdentificationOptions(partial=args.partial, max_iter=args.max_iter,
                                        spread_windows=args.spread_windows)
    except ValueError as exc:
        raise ValueError(str(exc).replace("IdentificationOptions.spread_windows",
                                          "--spread-windows").replace(
            "IdentificationOptions.max_iter", "--max-iter")) from None

    log = read_log(args.log, rig)
    holdout = read_log(args.holdout, rig) if args.holdout else None
    say = say_for(args)
    if getattr(args, "verbose", False):  # asked for: on stderr whether or not a terminal
        for one in (log, holdout):
            if one is not None:
                for assumption in one.assumptions:
                    print(f"{one.source}: assumed {assumption}", file=sys.stderr)
    result = identify(log, rig, options, progress=say, holdout=holdout)
    identified = result.rig(rig)
    text = rig_toml(identified)
    Rig.from_dict(tomllib.loads(text))  # what load_rig will read back
    with atomic_paths(out, plot, report) as (out_tmp, plot_tmp, report_tmp):  # all or none
        if plot_tmp is not None:
            from backstep import plots

            plots.save_figure(figure(result, f"{Path(args.log).name}: held-out part"), plot_tmp)
        if report_tmp is not None:
            write_atomic(report_tmp, json.dumps(result.to_dict(), indent=2, allow_nan=False)
                         + "\n")
        assert out_tmp is not None
        write_atomic(out_tmp, text)
    if not args.quiet:
        for line in report_lines(result):
            print(line)
        wrote = [str(p) for p in (out, plot, report) if p is not None]
        print(f"wrote {', '.join(wrote)}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("identify", help="identify the rig's parameters from a logged experiment")
    p.add_argument("log", metavar="LOG.csv",
                   help="time_s, command_V, position_{m,mm,V}, pressure_{Pa,kPa,MPa,bar}"
                        " [, spool_1, spool (dimensionless) or spool_V] [, force_{N,kN,V}]")
    p.add_argument("--rig", default="paper",
                   help="'paper' or a RIG.toml: start values, sensors, V_t")
    p.add_argument("-o", "--output", required=True, metavar="RIG_ID.toml")
    p.add_argument("--plot", metavar="ID.png", help="held-out fit of the physical and design models")
    p.add_argument("--report", metavar="ID.json", help="everything identified, as JSON")
    p.add_argument("--partial", action="store_true",
                   help="a log lacking some excitation keeps the rig's values for what it cannot"
                        " show (default: refuse it)")
    p.add_argument("--max-iter", type=int, default=100, help="IPOPT iteration limit")
    p.add_argument("--spread-windows", type=int, default=4, metavar="K",
                   help="fit the log also in K windows; their spread (and the residuals' colour)"
                        " inflates the effective values' sigma (0: colour only, faster)")
    p.add_argument("--holdout", metavar="LOG2.csv",
                   help="a separate log (another run on the same rig) scored with the identified"
                        " parameters, besides the held-out end of LOG.csv")
    p.set_defaults(func=cmd_identify)
