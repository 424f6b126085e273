"""Helpers shared by the subcommands: progress output, output-path checks."""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

__all__ = ["say_for", "check_output", "check_samples", "MODEL_CHOICES", "MAX_SAMPLES"]

#: The most samples one simulated run may have (200 s at 5 kHz): a bound on the wait and
#: the memory, checked before any work (issue 21: refuse up front what cannot succeed).
MAX_SAMPLES = 1_000_000

#: ``backstep.fitting.MODEL_KINDS``, spelled out so that building the parser imports
#: nothing heavy (tests/test_cli.py checks the two agree).
MODEL_CHOICES: tuple[str, ...] = ("poly", "linear", "pwl", "spline")


def say_for(args: argparse.Namespace) -> Callable[[str], None] | None:
    """A progress printer on stderr, or None.

    None with ``--quiet``, and when stderr is no terminal (a script, a CI log: a failing
    command's stderr is then its one error line) unless ``--progress`` asks for it.
    """
    if getattr(args, "quiet", False):
        return None
    if not getattr(args, "progress", False) and not _is_terminal(sys.stderr):
        return None

    def say(msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    return say


def _is_terminal(stream: object) -> bool:
    isatty = getattr(stream, "isatty", None)
    try:
        return bool(isatty()) if callable(isatty) else False
    except (OSError, ValueError):  # a closed stream
        return False


def check_output(path: str | None, flag: str, suffixes: tuple[str, ...]) -> Path | None:
    """Validate an output file name before any work is done (ValueError naming the flag)."""
    if path is None:
        return None
    out = Path(path)
    if out.suffix.lower() not in suffixes:
        raise ValueError(f"{flag} {out}: expected a {' or '.join(suffixes)} file name")
    if out.exists() and out.is_dir():
        raise ValueError(f"{flag} {out}: is a directory, expected a file name")
    parent = out.parent if str(out.parent) else Path(".")
    if not parent.exists():
        raise ValueError(f"{flag} {out}: folder {parent} does not exist")
    return out


def check_samples(what: str, duration_s: float, sample_rate_Hz: float) -> int:
    """The sample count of a run of ``duration_s`` at the rig's rate; ValueError naming
    ``what`` beyond :data:`MAX_SAMPLES`."""
    n = duration_s * sample_rate_Hz
    if not n <= MAX_SAMPLES:  # NaN too
        raise ValueError(f"{what}: {duration_s:g} s at the rig's {sample_rate_Hz:g} Hz is"
                         f" {n:.3g} samples, expected at most {MAX_SAMPLES:,} (a shorter run, or"
                         f" check the rig's sample_rate_Hz)")
    return int(round(n))


def judge_plant(rig: Any, controller: Any, variant: str = "two-chamber") -> Any:
    """The validation plant a design of this mode is judged on
    (:func:`backstep.simulation.mode_validation_plant`)."""
    from backstep.simulation import mode_validation_plant

    return mode_validation_plant(rig, controller, controller.specimen, variant)
