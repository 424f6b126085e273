"""Errors the command line maps to exit statuses (one line on stderr each)."""

from __future__ import annotations

__all__ = ["CLIError", "SolverFailed"]


class CLIError(ValueError):
    """A user error: printed as one line, exit status 2."""


class SolverFailed(RuntimeError):
    """A solver or a run did not succeed: printed as one line, exit status 1."""
