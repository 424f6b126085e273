"""``backstep reproduce-paper``: the paper's comparison on the built-in rig."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any

from backstep.commands._common import say_for


def cmd_reproduce_paper(args: argparse.Namespace) -> int:
    from backstep.io import atomic_directory
    from backstep.paper import reproduce

    if not args.duration_s > 0.2:
        raise ValueError(f"--duration-s: expected more than 0.2 s (5 periods and a transient), "
                         f"got {args.duration_s}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a directory")
    with atomic_directory(out) as tmp:
        summary = reproduce(tmp, duration_s=args.duration_s, progress=say_for(args))
    if not args.quiet:
        print((out / "results.md").read_text())
        print(f"wrote {out}/results.md, results.json and {len(list(out.glob('*.png')))} figures"
              f" in {summary['wall_time_s']:.1f} s")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("reproduce-paper",
                       help="reproduce the paper's comparison on the validation plant")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    p.add_argument("--duration-s", type=float, default=0.5,
                   help="simulated time per run in s (default 0.5)")
    p.set_defaults(func=cmd_reproduce_paper)
