"""The subcommands, registered in one place (:data:`MODULES`, in the order of ``--help``).

Each module defines ``register(sub)`` adding its parser and handler; handlers raise
``ValueError``/``OSError`` for user errors and :class:`backstep.errors.SolverFailed` when
a run does not succeed. They never import :mod:`backstep.cli`.
"""

from __future__ import annotations

from typing import Any

from backstep.commands import (
    accuracy,
    example_data,
    excite,
    export_c,
    fit,
    identify,
    law,
    program,
    reproduce_paper,
    simulate,
    tune,
    verify,
)

__all__ = ["MODULES", "register"]

MODULES = (law, fit, tune, simulate, verify, export_c, reproduce_paper, example_data, excite,
           identify, program, accuracy)


def register(sub: Any) -> None:
    """Add every subcommand to the ``argparse`` sub-parser collection ``sub``."""
    for module in MODULES:
        module.register(sub)
