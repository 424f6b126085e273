"""The ``backstep`` command line.

Every error a user can cause ends with one line on stderr naming the file, the field
and what was expected, exit status 2, and no output file created or half-written
(outputs are written to a temporary file and renamed). A solver that does not converge
exits with status 1 and says so.
"""

from __future__ import annotations

import argparse
import functools
import sys
from collections.abc import Sequence
from typing import NoReturn

from backstep import __version__, commands
from backstep.errors import CLIError, SolverFailed

__all__ = ["main", "build_parser"]


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line on stderr (exit 2), like every other error."""

    def error(self, message: str) -> NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="backstep",
        description="Nonlinear backstepping control of electrohydraulic material testing machines.",
    )
    parser.add_argument("--version", action="version", version=f"backstep {__version__}")
    verbosity = parser.add_mutually_exclusive_group()
    verbosity.add_argument("--quiet", action="store_true", help="no progress output")
    verbosity.add_argument("--verbose", action="store_true", help="more detail (solver logs)")
    # The same flags after the subcommand (SUPPRESS: they do not reset the global ones).
    common = _Parser(add_help=False)
    common_v = common.add_mutually_exclusive_group()
    common_v.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                          help="no progress output")
    common_v.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                          help="more detail (solver logs)")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    add_parser = sub.add_parser
    sub.add_parser = functools.partial(add_parser, parents=[common])  # type: ignore[method-assign]

    commands.register(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except (CLIError, ValueError, OSError) as exc:
        msg = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        print(f"backstep {args.command}: error: {msg}", file=sys.stderr)
        return 2
    except SolverFailed as exc:
        print(f"backstep {args.command}: solver failed: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"backstep {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
