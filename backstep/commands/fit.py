"""``backstep fit``: a stiffness model from force-displacement data, with a selection report.

The work is linear in the row count (the model-selection report bins the data for its
derivative estimates, the pwl breakpoint search runs on at most 2,000 bins, the figure
draws at most 20,000 of the points). Inputs of 100,000 rows or more get progress lines
on stderr when it is a terminal (or with ``--progress``; never with ``--quiet``);
``--verbose`` prints what the CSV reader assumed.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

from backstep.commands._common import MODEL_CHOICES, check_output, say_for

#: From this many rows on, progress is shown.
LONG_INPUT_ROWS = 100_000
#: Points drawn in the figure at most (every k-th point of longer data).
MAX_PLOT_POINTS = 20_000


def cmd_fit(args: argparse.Namespace) -> int:
    import numpy as np

    from backstep import plots
    from backstep.fitting import (
        compare_models,
        fit_specimen,
        load_specimen_csv,
        report_table,
        specimen_file,
    )
    from backstep.io import atomic_path, guard_outputs, load_rig

    guard_outputs({"-o": args.output, "--plot": args.plot},
                  {"DATA.csv": args.data, "--rig": None if args.rig == "paper" else args.rig})
    out = check_output(args.output, "-o", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
    assert out is not None
    if not 0 <= args.degree <= 12:
        raise ValueError(f"--degree: expected 0..12, got {args.degree}")
    if not 1 <= args.segments <= 50:
        raise ValueError(f"--segments: expected 1..50, got {args.segments}")
    rig = load_rig(args.rig)
    say = say_for(args)
    start = time.perf_counter()
    data = load_specimen_csv(args.data, rig)
    x, f = data.displacement_m, data.force_N
    progress = say if say is not None and x.size >= LONG_INPUT_ROWS else None
    if progress:
        progress(f"read {x.size:,} rows in {time.perf_counter() - start:.1f} s; fitting"
                 f" {args.model} and the models to compare")
    if args.verbose:  # asked for: on stderr whether or not it is a terminal
        for assumption in data.assumptions:
            print(f"{args.data}: assumed {assumption}", file=sys.stderr)
    try:
        others = compare_models(x, f, degree=args.degree, segments=args.segments,
                                progress=progress)
        res = next((r for r in others if r.report.model == args.model), None)
        if res is None:  # the data cannot support it: fit it alone for the reason
            res = fit_specimen(x, f, args.model, degree=args.degree, segments=args.segments)
    except ValueError as exc:
        raise ValueError(f"{args.data}: {exc}") from None
    table = report_table(others, chosen=args.model)
    doc = specimen_file(res.model, str(args.data))
    doc["model_selection"] = [r.report.to_dict() for r in others]
    text = json.dumps(doc, indent=2, allow_nan=False) + "\n"
    with atomic_path(out) as tmp:  # the figure and the JSON appear together or not at all
        tmp.write_text(text, encoding="utf-8")
        if plot is not None:
            if progress:
                progress(f"drawing {plot}")
            step = max(1, -(-x.size // MAX_PLOT_POINTS))
            xm, _, d1, d2 = res.data_derivatives
            fig = plots.fit_report_figure(
                rig, res.model, x[::step], f[::step], (xm, d1, d2),
                title=f"{Path(args.data).name}: {args.model}"
                      + (f" (every {step}th point shown)" if step > 1 else ""))
            plots.save_figure(fig, plot)
    if not args.quiet:
        lo, hi = data.range_m
        print(f"{args.data}: {x.size} points, displacement {1e3 * lo:.4g}..{1e3 * hi:.4g} mm,"
              f" force {np.min(f):.4g}..{np.max(f):.4g} N")
        print(table)
        print(f"wrote {out}" + (f" and {plot}" if plot else ""))
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("fit", help="fit a stiffness model to force-displacement data")
    p.add_argument("data", metavar="DATA.csv",
                   help="CSV with displacement (m, mm or V) and force (N, kN or V) columns:"
                        " headers like displacement_mm or 'Force (kN)', delimiter , ; or tab,"
                        " decimal commas, # comments")
    p.add_argument("--model", choices=MODEL_CHOICES, default="poly", help="model to write")
    p.add_argument("--degree", type=int, default=4, help="polynomial degree (poly)")
    p.add_argument("--segments", type=int, default=3,
                   help="segments (pwl) or knot intervals (spline)")
    p.add_argument("--rig", default="paper", help="'paper' or a RIG.toml (for volts)")
    p.add_argument("-o", "--output", required=True, metavar="SPECIMEN.json")
    p.add_argument("--plot", metavar="FIT.png", help="data, fit, phi' and phi''")
    p.set_defaults(func=cmd_fit)
