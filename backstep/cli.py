"""The ``backstep`` command line.

Every error a user can cause ends with one line on stderr naming the file, the field
and what was expected, exit status 2, and no output file created or half-written
(outputs are written to a temporary file and renamed). A solver that does not converge
exits with status 1 and says so. Ctrl-C (SIGINT), SIGTERM and SIGHUP end any command
the same way: one line ("interrupted", or "interrupted (SIGTERM)"), exit status 128 +
the signal's number (130, 143, 129), nothing half-written (the signal is raised as
``KeyboardInterrupt`` where the command is, so every temporary file and folder is
removed on the way out; a second signal while that happens is noted, not raised).
Progress lines go to stderr only when it is a terminal (or with ``--progress``), so a
failing command's stderr in a script or a CI log is its one error line. Warnings
raised while a command runs (numpy's
RuntimeWarning about an overflow, say) are held back: shown after a command that
succeeds (one line each), dropped after one that fails with its clean message (shown
with --verbose).
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import signal
import sys
import threading
import warnings
from collections.abc import Iterator, Sequence
from typing import Any, NoReturn

from backstep import __version__
from backstep.errors import CLIError, RunFailed, SolverFailed

__all__ = ["main", "build_parser", "FOLDER_COMMANDS"]

#: Subcommands that write a folder; they share one ``--force`` flag.
FOLDER_COMMANDS = ("export-c", "reproduce-paper", "example-data")

#: The signals that stop a command like Ctrl-C does (exit status 128 + the number).
STOP_SIGNALS: tuple[signal.Signals, ...] = (signal.SIGINT, signal.SIGTERM, signal.SIGHUP)


@contextlib.contextmanager
def _stop_signals() -> Iterator[list[int]]:
    """SIGINT, SIGTERM, SIGHUP raise ``KeyboardInterrupt`` (the first one only) and are
    recorded in the list yielded, in the order received; the previous handlers come
    back afterwards. Outside the main thread (no handlers can be set) the list stays
    empty and the default behaviour is kept."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum: int, _frame: Any) -> None:
        received.append(signum)
        if len(received) == 1:  # later ones must not break the clean-up the first started
            raise KeyboardInterrupt

    previous = {s: signal.signal(s, handler) for s in STOP_SIGNALS}
    try:
        yield received
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


class _InterruptNoiseFilter:
    """``sys.stderr`` while a command runs: CasADi's warning about the interrupt it caught
    inside a solver (``WARNING("KeyboardInterruptException")``, written in pieces) is
    dropped, so a stopped command's one "interrupted" line is all a user sees. Every
    other line passes through unchanged, as soon as it is complete."""

    NOISE = 'WARNING("KeyboardInterruptException")'

    def __init__(self, stream: Any) -> None:
        self._stream, self._line = stream, ""

    def write(self, text: str) -> int:
        self._line += text
        while "\n" in self._line:
            line, self._line = self._line.split("\n", 1)
            if self.NOISE not in line:
                self._stream.write(line + "\n")
        return len(text)

    def flush(self) -> None:
        self._stream.flush()

    def flush_line(self) -> None:
        if self._line and self.NOISE not in self._line:
            self._stream.write(self._line)
        self._line = ""

    def __getattr__(self, name: str) -> Any:  # isatty, flush, fileno, encoding ...
        return getattr(self._stream, name)


@contextlib.contextmanager
def _stderr_filtered() -> Iterator[None]:
    stream = sys.stderr
    filtered = _InterruptNoiseFilter(stream)
    sys.stderr = filtered  # type: ignore[assignment]
    try:
        yield
    finally:
        filtered.flush_line()
        if sys.stderr is filtered:
            sys.stderr = stream


def _interrupted(command: str | None, received: list[int]) -> tuple[str, int]:
    """The one line and the exit status for a command stopped by a signal."""
    signum = received[0] if received else int(signal.SIGINT)
    where = f"backstep {command}" if command else "backstep"
    name = signal.Signals(signum).name
    text = "interrupted" if signum == signal.SIGINT else f"interrupted ({name})"
    return f"{where}: {text}", 128 + signum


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
    parser.add_argument("--progress", action="store_true",
                        help="progress lines on stderr also when it is no terminal (by default"
                             " only on a terminal, so that a script sees one error line)")
    # The same flags after the subcommand (SUPPRESS: they do not reset the global ones).
    common = _Parser(add_help=False)
    common_v = common.add_mutually_exclusive_group()
    common_v.add_argument("--quiet", action="store_true", default=argparse.SUPPRESS,
                          help="no progress output")
    common_v.add_argument("--verbose", action="store_true", default=argparse.SUPPRESS,
                          help="more detail (solver logs)")
    common.add_argument("--progress", action="store_true", default=argparse.SUPPRESS,
                        help="progress lines on stderr also when it is no terminal")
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


#: Control characters (a newline in a file name, a terminal escape) shown escaped, so the
#: error stays one whole line.
_ESCAPES = {c: repr(chr(c))[1:-1] for c in (*range(32), 127) if c != 9}
#: An error line is cut beyond this many characters.
MAX_ERROR_CHARS = 2000


def _one_line(exc: BaseException) -> str:
    if isinstance(exc, OSError) and exc.filename and exc.strerror:
        text = f"{exc.filename}: {exc.strerror}"
    else:
        text = str(exc).strip() or type(exc).__name__
    text = text.translate(_ESCAPES)
    if len(text) > MAX_ERROR_CHARS:
        text = text[:MAX_ERROR_CHARS] + f"... ({len(text):,} characters)"
    return text


def _reference_source(args: argparse.Namespace) -> str:
    """Where a command's reference came from, for an error about the reference."""
    if getattr(args, "design", None):
        return f"{args.design}: reference (with the file's rig and controller)"
    if getattr(args, "profile", None):
        return f"--profile {args.profile}"
    return "the reference (--reference, --low, --high, --freq-hz) with --rig and --specimen"


def main(argv: Sequence[str] | None = None) -> int:
    with _stop_signals() as received:
        return _main(argv, received)


def _main(argv: Sequence[str] | None, received: list[int]) -> int:
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
    except KeyboardInterrupt:  # while the command's modules load
        line, code = _interrupted(None, received)
        print(line, file=sys.stderr)
        return code
    failed = True
    with warnings.catch_warnings(record=True) as caught, _stderr_filtered():
        try:
            code = int(args.func(args))
            failed = False
        except KeyboardInterrupt:
            line, code = _interrupted(args.command, received)
            print(line, file=sys.stderr)
        except Exception as exc:
            if not received:
                code = _report(args, exc)  # re-raises what is no user or run error
            else:  # a solver that turned the signal into a status or an error, say
                line, code = _interrupted(args.command, received)
                print(line, file=sys.stderr)
    if not failed or getattr(args, "verbose", False):
        for text in dict.fromkeys(f"{w.message} ({w.category.__name__})" for w in caught):
            print(f"backstep {args.command}: warning: {text}", file=sys.stderr)
    return code


def _report(args: argparse.Namespace, exc: Exception) -> int:
    """Print the one line for a command's error and return its exit status; re-raise an
    exception that is neither a user error nor a failed run (a bug: its traceback)."""
    if isinstance(exc, CLIError | ValueError | OSError):
        msg = _one_line(exc)
        # Not imported here: an error found before the command loaded them stays fast.
        law, ref = sys.modules.get("backstep.law"), sys.modules.get("backstep.reference")
        kinds = tuple(getattr(m, n) for m, n in ((law, "ReferenceStateNotConverged"),
                                                 (ref, "InfeasibleReference")) if m is not None)
        if kinds and isinstance(exc, kinds):
            msg = f"{_reference_source(args)}: {msg}"
        print(f"backstep {args.command}: error: {msg}", file=sys.stderr)
        return 2
    if isinstance(exc, SolverFailed):
        print(f"backstep {args.command}: solver failed: {_one_line(exc)}", file=sys.stderr)
        return 1
    if isinstance(exc, RunFailed):  # a run that diverged or an integrator that failed
        print(f"backstep {args.command}: run failed: {_one_line(exc)}", file=sys.stderr)
        return 1
    raise exc


if __name__ == "__main__":
    sys.exit(main())
