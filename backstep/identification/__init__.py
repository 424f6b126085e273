"""Rig identification from a logged experiment (``backstep identify``).

:mod:`~backstep.identification.log` reads and checks the log, :mod:`~.equation_error` gives
the cheap start, :mod:`~.shooting` the multiple-shooting fit of the physical model of
:mod:`~.model`, and :mod:`~.identify` runs the chain and writes the result into a rig.
"""

from backstep.identification.equation_error import (
    EquationErrorEstimate,
    equation_error,
    implied_supply_pressure,
)
from backstep.identification.identify import (
    EFFECTIVE_PARAMETERS,
    HeldOut,
    IdentificationOptions,
    IdentificationResult,
    ParameterEstimate,
    SignalFit,
    identify,
)
from backstep.identification.log import (
    ExperimentLog,
    LogCheck,
    LogDefect,
    LogIssue,
    check_log,
    read_log,
    write_log,
)
from backstep.identification.model import IDENTIFIED_NAMES, PARAMETERS

__all__ = ["ExperimentLog", "LogCheck", "LogDefect", "LogIssue", "check_log", "read_log",
           "write_log", "EquationErrorEstimate", "equation_error", "implied_supply_pressure",
           "EFFECTIVE_PARAMETERS", "IdentificationOptions",
           "IdentificationResult", "ParameterEstimate", "SignalFit", "HeldOut", "identify",
           "IDENTIFIED_NAMES", "PARAMETERS"]
