"""The subcommands, registered in one place, in the order of ``--help``.

Each module defines ``register(sub)`` adding its parser and handler; handlers raise
``ValueError``/``OSError`` for user errors and :class:`backstep.errors.SolverFailed` when
a run does not succeed. They never import :mod:`backstep.cli`.

The commands that need the tuning NLP (``tune``, ``reproduce-paper``) live in
:mod:`tuning.commands` and are found through the entry-point group
``backstep.commands`` (declared in ``pyproject.toml``): ``backstep`` never imports
``tuning``. :data:`HELP_ORDER` places them among the others by name.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points
from types import ModuleType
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
    simulate,
    verify,
)

__all__ = ["CORE", "HELP_ORDER", "ENTRY_POINT_GROUP", "modules", "register"]

#: The commands of this package, by name.
CORE: dict[str, ModuleType] = {
    "law": law, "fit": fit, "simulate": simulate, "verify": verify, "export-c": export_c,
    "example-data": example_data, "excite": excite, "identify": identify,
    "program": program, "accuracy": accuracy,
}
#: The order of ``--help``; commands not named here follow, sorted by name.
HELP_ORDER = ("law", "fit", "tune", "simulate", "verify", "export-c", "reproduce-paper",
              "example-data", "excite", "identify", "program", "accuracy")
#: Where other packages register their subcommands (name = command, value = module).
ENTRY_POINT_GROUP = "backstep.commands"


def modules() -> list[ModuleType]:
    """Every subcommand module: this package's and the entry points', in help order."""
    found: dict[str, ModuleType] = dict(CORE)
    for ep in entry_points(group=ENTRY_POINT_GROUP):
        if ep.name not in found:
            found[ep.name] = importlib.import_module(ep.value)
    rank = {name: k for k, name in enumerate(HELP_ORDER)}
    return [found[n] for n in sorted(found, key=lambda n: (rank.get(n, len(rank)), n))]


def register(sub: Any) -> None:
    """Add every subcommand to the ``argparse`` sub-parser collection ``sub``."""
    for module in modules():
        module.register(sub)
