"""``backstep example-data``: example specimen data sets made by the toolkit."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def cmd_example_data(args: argparse.Namespace) -> int:
    from backstep.datasets import write_examples
    from backstep.io import atomic_directory, guard_outputs

    guard_outputs({}, {}, folders={"-o": args.output}, force=args.force)
    out = Path(args.output)
    if out.exists() and not out.is_dir():
        raise ValueError(f"-o {out}: exists and is not a directory")
    with atomic_directory(out) as tmp:
        names = write_examples(tmp)
    if not args.quiet:
        for n, what in names.items():
            print(f"{out / n}: {what}")
    return 0


def register(sub: Any) -> None:
    p = sub.add_parser("example-data", help="write example specimen data sets (CSV)")
    p.add_argument("-o", "--output", required=True, metavar="DIR",
                   help="folder (new, empty, or one backstep wrote)")
    p.set_defaults(func=cmd_example_data)
