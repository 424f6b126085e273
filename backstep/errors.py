"""Errors the command line maps to exit statuses (one line on stderr each)."""

from __future__ import annotations

__all__ = ["CLIError", "RunFailed", "SolverFailed"]


class CLIError(ValueError):
    """A user error: printed as one line, exit status 2."""


class RunFailed(RuntimeError):
    """A run did not succeed (a loop diverged, an integrator or a solver failed): one line,
    exit status 1. Never returned as a result."""


class SolverFailed(RunFailed):
    """A solver did not converge, or its result failed a check."""
