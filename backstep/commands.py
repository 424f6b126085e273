"""Subcommands beyond ``law``: registered on the CLI's parser."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    """Add the subcommands to the parser."""
