"""The controller options shared by ``tune``, ``law`` and ``simulate``.

``--mode`` (displacement, force, force-pressure, strain), ``--design-model`` (default
``auto``: the richest model whose parameters the rig file provides; with the frame's
compliance for force and strain), ``--integral``/``--no-integral``, ``--estimator``,
``--force-feedback``.
"""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:  # CasADi and numpy: loaded when a command runs, not for --help
    from backstep.controller import BacksteppingController
    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.rig import Rig
    from backstep.specimen import SpecimenModel

__all__ = ["add_controller_arguments", "controller_from_args", "design_model_from_arg",
           "mode_from_args", "DEFAULT_DESIGN_MODEL", "MODE_CHOICES", "ESTIMATOR_CHOICES"]

#: ``--mode``: the controlled output (backstep.modes.ControlMode names).
MODE_CHOICES = ("displacement", "force", "force-pressure", "strain")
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
    p.add_argument("--mode", choices=MODE_CHOICES, default="displacement",
                   help="the controlled output: displacement (the piston), force (the load"
                        " cell), force-pressure (A P_L from the chamber pressures) or strain"
                        " (the extensometer, y[4]); default displacement")
    p.add_argument("--design-model", default=DEFAULT_DESIGN_MODEL, metavar="MODEL",
                   help="the plant model the law is derived for: paper (Eq. 5), orifice,"
                        " with +leakage, +friction and/or +frame (the load frame's compliance),"
                        " or auto (the richest the rig file provides; +frame for force and"
                        " strain)")
    p.add_argument("--integral", action=argparse.BooleanOptionalAction, default=integral_default,
                   help="integral action (a fifth gain C0, anti-windup; default:"
                        f" {'on' if integral_default else 'off'})")
    p.add_argument("--estimator", choices=ESTIMATOR_CHOICES, default=estimator_default,
                   help="state estimator: observer (velocity), spool (velocity and spool),"
                        " kalman (steady-state Kalman filter on the design model: velocity,"
                        " pressure, spool), true (ideal velocity; studies only)")
    p.add_argument("--force-feedback", action="store_true",
                   help="replace phi(x1) in the law by the measured load-cell force")


def mode_from_args(args: argparse.Namespace) -> ControlMode:
    """The ``--mode`` option (displacement when the command has none)."""
    from backstep.modes import ControlMode

    return ControlMode.parse(getattr(args, "mode", "displacement") or "displacement")


def design_model_from_arg(text: str, rig: Rig, mode: ControlMode | None = None,
                          specimen: SpecimenModel | None = None) -> DesignModel:
    """``auto`` or a model name, checked against what the rig file provides.

    ``auto`` is the richest model the rig provides; for force and strain control on a stiff
    ``specimen`` it takes the quasi-static chain (:func:`backstep.models.mechanical_mode`).
    """
    from backstep.models import DesignModel

    if text == "auto":
        return DesignModel.richest(rig, mode, specimen)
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
    """The controller the options describe, with optional values (gains, schedule).

    A strain design needs the rig's extensometer (its gauge length); a ValueError says
    so, naming the rig field.
    """
    from backstep.controller import BacksteppingController

    mode = mode_from_args(args)
    if mode.kind == "strain" and not rig.sensors.has_extensometer:
        raise ValueError(f"--mode strain: the rig '{rig.name}' has no extensometer; give"
                         f" sensors.extensometer_gauge_length_m and"
                         f" sensors.extensometer_range_m_per_m in the rig file")
    # Strain without +frame is allowed: strain as position / L_g, to measure what the
    # frame's model buys.
    model = design_model_from_arg(args.design_model, rig, mode, specimen)
    return BacksteppingController(
        specimen, model=model, integral=args.integral, estimator=args.estimator,
        force_feedback=args.force_feedback, mode=mode, **values)
