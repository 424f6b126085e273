"""Subcommands beyond ``law``: registered on the CLI's parser."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def _progress(args: argparse.Namespace):  # type: ignore[no-untyped-def]
    if getattr(args, "quiet", False):
        return None

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    return say


def cmd_reproduce_paper(args: argparse.Namespace) -> int:
    from backstep.io import atomic_directory
    from backstep.paper import reproduce

    if args.duration_s <= 0.2:
        raise ValueError(f"--duration-s: expected more than 0.2 s (5 periods and a transient), "
                         f"got {args.duration_s}")
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a directory")
    with atomic_directory(out) as tmp:
        summary = reproduce(tmp, duration_s=args.duration_s, progress=_progress(args))
    if not args.quiet:
        print((out / "results.md").read_text())
        print(f"wrote {out}/results.md, results.json and {len(list(out.glob('*.png')))} figures"
              f" in {summary['wall_time_s']:.1f} s")
    return 0


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the subcommands to the parser."""
    p = sub.add_parser("reproduce-paper",
                       help="reproduce the paper's comparison on the validation plant")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="output folder")
    p.add_argument("--duration-s", type=float, default=0.5,
                   help="simulated time per run in s (default 0.5)")
    p.set_defaults(func=cmd_reproduce_paper)
