"""The ``backstep`` command line.

Every error a user can cause ends with one line on stderr naming the file, the field
and what was expected, exit status 2, and no output file created or half-written
(outputs are written to a temporary file and renamed). A solver that does not converge
exits with status 1 and says so. Ctrl-C ends any command with "interrupted", exit
status 130, and nothing written. Warnings raised while a command runs (numpy's
RuntimeWarning about an overflow, say) are held back: shown after a command that
succeeds (one line each), dropped after one that fails with its clean message (shown
with --verbose).
"""

from __future__ import annotations

import argparse
import copy
import functools
import sys
import warnings
from collections.abc import Sequence
from typing import Any, NoReturn

from backstep import __version__
from backstep.errors import CLIError, RunFailed, SolverFailed

__all__ = ["main", "build_parser", "FOLDER_COMMANDS"]

#: Subcommands that write a folder; they share one ``--force`` flag.
FOLDER_COMMANDS = ("export-c", "reproduce-paper", "example-data")


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Defaults in every option's help, also for options without help text.

    Left out where they say nothing (None, an on/off flag, a required option) or where
    the help text already states the default.
    """

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        d = action.default
        if (not action.option_strings or action.nargs == 0 or d is None or d is argparse.SUPPRESS
                or "default" in text.lower()):
            return text
        return f"{text} (default: %(default)s)".strip()

    def _format_action(self, action: argparse.Action) -> str:
        if not action.help:
            text = self._get_help_string(action)
            if text:
                action = copy.copy(action)
                action.help = text
        return super()._format_action(action)


class _Parser(argparse.ArgumentParser):
    """argparse with usage errors as one line on stderr (exit 2), like every other error."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", _HelpFormatter)
        super().__init__(*args, **kwargs)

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

    from backstep import commands  # numpy, CasADi: imported where Ctrl-C is handled

    commands.register(sub)
    for name in FOLDER_COMMANDS:
        sub.choices[name].add_argument(
            "--force", action="store_true",
            help="write into an output folder that holds files backstep did not write (files"
                 " named like its outputs are replaced, others left alone; inputs are never"
                 " overwritten)")
    return parser


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        return f"{exc.filename}: {exc.strerror}"
    text = str(exc).strip()
    return text.splitlines()[0] if text else type(exc).__name__


def _reference_source(args: argparse.Namespace) -> str:
    """Where a command's reference came from, for an error about the reference."""
    if getattr(args, "design", None):
        return f"{args.design}: reference (with the file's rig and controller)"
    if getattr(args, "profile", None):
        return f"--profile {args.profile}"
    return "the reference (--reference, --low, --high, --freq-hz) with --rig and --specimen"


def main(argv: Sequence[str] | None = None) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:  # while the command's modules load
        print("backstep: interrupted", file=sys.stderr)
        return 130
    failed = True
    with warnings.catch_warnings(record=True) as caught:
        try:
            code = int(args.func(args))
            failed = False
        except (CLIError, ValueError, OSError) as exc:
            from backstep.law import ReferenceStateNotConverged  # loaded by the command
            from backstep.reference import InfeasibleReference

            msg = _one_line(exc)
            if isinstance(exc, InfeasibleReference | ReferenceStateNotConverged):
                msg = f"{_reference_source(args)}: {msg}"
            print(f"backstep {args.command}: error: {msg}", file=sys.stderr)
            code = 2
        except SolverFailed as exc:
            print(f"backstep {args.command}: solver failed: {_one_line(exc)}", file=sys.stderr)
            code = 1
        except RunFailed as exc:  # a run that diverged or an integrator that failed
            print(f"backstep {args.command}: run failed: {_one_line(exc)}", file=sys.stderr)
            code = 1
        except KeyboardInterrupt:
            print(f"backstep {args.command}: interrupted", file=sys.stderr)
            code = 130
    if not failed or getattr(args, "verbose", False):
        for text in dict.fromkeys(f"{w.message} ({w.category.__name__})" for w in caught):
            print(f"backstep {args.command}: warning: {text}", file=sys.stderr)
    return code


if __name__ == "__main__":
    sys.exit(main())
