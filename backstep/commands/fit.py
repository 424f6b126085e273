"""``backstep fit``: a stiffness model from force-displacement data, with a selection report."""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

from backstep.commands._common import check_output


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

    out = check_output(args.output, "-o", (".json",))
    plot = check_output(args.plot, "--plot", (".png",))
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


def register(sub: Any) -> None:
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
