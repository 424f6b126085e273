"""``backstep verify``: Monte-Carlo verification of a design file before the rig."""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
from typing import Any

from backstep.commands._common import check_output, say_for


def cmd_verify(args: argparse.Namespace) -> int:
    from backstep import plots
    from backstep.design import load_design, save_design
    from backstep.io import guard_outputs, write_atomic
    from backstep.verification import VerificationOptions, verify

    guard_outputs({"-o": args.output, "--plot": args.plot, "--json": args.json},
                  {"DESIGN.json": args.design})
    out = check_output(args.output, "-o", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    js = check_output(args.json, "--json", (".json",))
    options = VerificationOptions(samples=args.samples, plant=args.plant, seed=args.seed,
                                  specimen_sigma=args.specimen_sigma)
    design = load_design(args.design)
    say = say_for(args)
    step = max(1, args.samples // 10)

    def progress(i: int, n: int) -> None:
        if say and (i % step == 0 or i == n):
            say(f"  {i}/{n} draws")

    if say:
        say(f"verifying {args.design}: {args.samples} draws on the {args.plant} plant")
    result = verify(design, options, progress=progress)
    summary = result.to_dict()
    if plot is not None:
        plots.save_figure(plots.verification_figure(result, f"{args.design}: Monte-Carlo on the"
                                                    f" {args.plant} plant"), plot)
    if js is not None:
        write_atomic(js, json.dumps(summary, indent=2, allow_nan=False) + "\n")
    if out is not None:
        save_design(dataclasses.replace(design, verification={
            **summary, "command_line": " ".join(["backstep", *sys.argv[1:]])}), out)
    if not args.quiet:
        print(f"{args.design}: {result.samples} draws on the {result.plant} plant"
              f" ({result.wall_time_s:.1f} s); {result.uncertainty}")
        print(f"  steady-state peak error: median +-{result.p50_peak_error_V:.4g} V, 95 %"
              f" +-{result.p95_peak_error_V:.4g} V, worst +-{result.worst_peak_error_V:.4g} V")
        print(f"  static offset, 95 %: {result.p95_abs_offset_V:.3g} V")
        print(f"  unstable {100 * result.fraction_unstable:.3g} % of draws, saturated in the"
              f" steady state {100 * result.fraction_saturated:.3g} %")
        if not math.isfinite(result.worst_peak_error_V):
            print(f"  warning: {_diverged_note(design.rig, result.fraction_unstable)}")
        written = [str(p) for p in (out, js, plot) if p is not None]
        if written:
            print(f"wrote {', '.join(written)}")
    return 0


def _diverged_note(rig: Any, fraction: float) -> str:
    """Why the worst draw is +-inf: draws that diverged, and the rig file's widest
    standard error when it is beyond half its value (issue 21)."""
    text = (f"{100 * fraction:.3g} % of the draws diverged (worst +-inf): the design is not"
            f" stable over this uncertainty")
    ratios = {n: se / abs(v) for n, se in rig.standard_errors.items()
              if (v := rig.value(n)) not in (None, 0.0)}
    if ratios:
        name, r = max(ratios.items(), key=lambda kv: kv[1])
        if r > 0.5:
            text += (f"; the rig file states {name} +-{r:.3g}x its value (1 sigma): check its"
                     f" standard errors")
    return text


def register(sub: Any) -> None:
    p = sub.add_parser("verify", help="Monte-Carlo verification of a design (parameters, noise)")
    p.add_argument("design", metavar="DESIGN.json")
    p.add_argument("--samples", type=int, default=1000, help="number of draws")
    p.add_argument("--plant", choices=("validation", "load-pressure", "model"),
                   default="validation", help="the plant the draws run on")
    p.add_argument("--seed", type=int, default=0, help="random seed of the draws")
    p.add_argument("--specimen-sigma", type=float, default=0.075,
                   help="1-sigma relative uncertainty of the specimen's stiffness")
    p.add_argument("-o", "--output", metavar="VERIFIED.json",
                   help="write a copy of the design with the verification summary in it")
    p.add_argument("--json", metavar="SUMMARY.json", help="write the summary alone")
    p.add_argument("--plot", metavar="HIST.png", help="histogram of the peak errors")
    p.set_defaults(func=cmd_verify)
