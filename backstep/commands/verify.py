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
    from backstep.verification import MAX_JOBS, VerificationOptions, available_cores, verify

    guard_outputs({"-o": args.output, "--plot": args.plot, "--json": args.json},
                  {"DESIGN.json": args.design})
    out = check_output(args.output, "-o", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    js = check_output(args.json, "--json", (".json",))
    if args.jobs is not None and not 1 <= args.jobs <= MAX_JOBS:
        raise ValueError(f"--jobs: expected 1 .. {MAX_JOBS} worker processes, got {args.jobs}")
    if not 0.5 <= args.confidence < 1:
        raise ValueError(f"--confidence: expected 0.5 <= c < 1, got {args.confidence:g}")
    if args.max_unstable is not None and not 0 < args.max_unstable < 1:
        raise ValueError(f"--max-unstable: expected a probability 0 < P < 1, got"
                         f" {args.max_unstable:g}")
    options = VerificationOptions(samples=args.samples, plant=args.plant, seed=args.seed,
                                  specimen_sigma=args.specimen_sigma, jobs=args.jobs,
                                  confidence=args.confidence,
                                  max_unstable_probability=args.max_unstable)
    design = load_design(args.design)
    say = say_for(args)
    shown = [0]

    def progress(i: int, n: int) -> None:  # batches finish in steps: a line per tenth
        if say and (10 * i // n > shown[0] or i == n) and shown[0] < 10:
            shown[0] = 10 * i // n
            say(f"  {i}/{n} draws")

    if say:
        say(f"verifying {args.design}: {args.samples} draws on the {args.plant} plant"
            f" ({options.jobs or available_cores()} worker(s))")
    cyclic = None
    if args.cyclic is not None:
        from backstep.cyclic import CyclicOptions, cyclic_compensator

        cyclic = cyclic_compensator(design.rig, design.controller, design.reference,
                                    CyclicOptions(method=args.cyclic.replace("-", "_")))
    result = verify(design, options, progress=progress, cyclic=cyclic)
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
              f" ({result.wall_time_s:.1f} s); {result.uncertainty}"
              + ("" if cyclic is None else f"; cyclic compensation ({args.cyclic}) in every draw"))
        print(f"  steady-state peak error: median +-{result.p50_peak_error_V:.4g} V, 95 %"
              f" +-{result.p95_peak_error_V:.4g} V, worst +-{result.worst_peak_error_V:.4g} V")
        print(f"  static offset, 95 %: {result.p95_abs_offset_V:.3g} V")
        print(f"  unstable {100 * result.fraction_unstable:.3g} % of draws, saturated in the"
              f" steady state {100 * result.fraction_saturated:.3g} %")
        print(f"  P(unstable) <= {result.unstable_upper_bound:.3g} with"
              f" {100 * result.confidence:g} % confidence ({result.unstable_draws} of"
              f" {result.samples} draws, one-sided Clopper-Pearson)")
        if result.decision:
            print(f"  stopping rule: {result.stopping.removeprefix('sequential: ')}")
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
    p.add_argument("--jobs", type=int, default=None, metavar="N",
                   help="worker processes (default: every core); the report does not depend"
                        " on it")
    p.add_argument("--confidence", type=float, default=0.95,
                   help="confidence of the stated bound on P(unstable) (default 0.95)")
    p.add_argument("--max-unstable", type=float, default=None, metavar="P",
                   help="sequential stopping rule: stop once P(unstable) < P (or > P) is shown"
                        " at --confidence (looks at 100, 200, 400, ... draws up to --samples)")
    p.add_argument("--cyclic", choices=("amplitude-phase", "learning", "both"), default=None,
                   help="run the cyclic compensator in every draw (docs/cyclic.md)")
    p.add_argument("-o", "--output", metavar="VERIFIED.json",
                   help="write a copy of the design with the verification summary in it")
    p.add_argument("--json", metavar="SUMMARY.json", help="write the summary alone")
    p.add_argument("--plot", metavar="HIST.png", help="histogram of the peak errors")
    p.set_defaults(func=cmd_verify)
