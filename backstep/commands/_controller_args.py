"""The controller options shared by ``tune``, ``law`` and ``simulate``.

``--design-model`` (default ``auto``: the richest model whose parameters the rig file
provides), ``--integral``/``--no-integral``, ``--estimator``, ``--force-feedback``.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # CasADi and numpy: loaded when a command runs, not for --help
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.rig import Rig
    from backstep.specimen import SpecimenModel

__all__ = ["add_controller_arguments", "controller_from_args", "design_model_from_arg",
           "DEFAULT_DESIGN_MODEL", "ESTIMATOR_CHOICES"]

#: ``backstep.controller.ESTIMATORS``, spelled out so that building the parser imports
#: nothing heavy (tests/test_cli.py checks the two agree).
ESTIMATOR_CHOICES: tuple[str, ...] = ("observer", "spool", "kalman", "true")

#: The default of ``--design-model``: the richest model the rig file provides. Measured
#: (bench/bench_design_models.py): with integral action and the spool estimate it is the
#: best structure on both validation plants; without integral action it buys nothing on
#: the two-chamber plant.
DEFAULT_DESIGN_MODEL = "auto"


def add_controller_arguments(p: argparse.ArgumentParser, *, integral_default: bool,
                             estimator_default: str) -> None:
    """Add the structure options of a backstepping controller to a subcommand."""
    p.add_argument("--design-model", default=DEFAULT_DESIGN_MODEL, metavar="MODEL",
                   help="the plant model the law is derived for: paper (Eq. 5), orifice,"
                        " orifice+leakage, orifice+friction, orifice+leakage+friction, or auto"
                        " (the richest the rig file provides)")
    p.add_argument("--integral", action=argparse.BooleanOptionalAction, default=integral_default,
                   help="integral action (a fifth gain C0, anti-windup; default:"
                        f" {'on' if integral_default else 'off'})")
    p.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default=estimator_default,
                   help="state estimator: observer (velocity), spool (velocity and spool),"
                        " kalman (steady-state Kalman filter on the design model: velocity,"
                        " pressure, spool), true (ideal velocity; studies only)")
    p.add_argument("--force-feedback", action="store_true",
                   help="replace phi(x1) in the law by the measured load-cell force")


def design_model_from_arg(text: str, rig: Rig) -> DesignModel:
    """``auto`` or a model name, checked against what the rig file provides."""
    from backstep.models import DesignModel

    if text == "auto":
        return DesignModel.richest(rig)
    try:
        model = DesignModel.parse(text)
    except ValueError as exc:
        raise ValueError(f"--design-model: {exc}") from None
    missing = [n for n in model.parameter_names if rig.value(n) is None]
    if missing:
        raise ValueError(f"--design-model {text}: the rig file does not give {', '.join(missing)};"
                         f" add it (or identify it with 'backstep identify'), or choose a"
                         f" simpler model")
    return model


def controller_from_args(args: argparse.Namespace, rig: Rig, specimen: SpecimenModel,
                         **values: Any) -> BacksteppingController:
    """The controller the options describe, with optional values (gains, schedule)."""
    from backstep.controller import BacksteppingController

    return BacksteppingController(
        specimen, model=design_model_from_arg(args.design_model, rig), integral=args.integral,
        estimator=args.estimator, force_feedback=args.force_feedback, **values)
