"""Rig identification from a logged experiment (``backstep identify``).

:mod:`~backstep.identification.log` reads and checks the log, :mod:`~.equation_error` gives
the cheap start, :mod:`~.shooting` the multiple-shooting fit of the physical model of
:mod:`~.model`, and :mod:`~.identify` runs the chain and writes the result into a rig.
"""

from backstep.identification.equation_error import EquationErrorEstimate, equation_error
from backstep.identification.identify import (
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
           "write_log", "EquationErrorEstimate", "equation_error", "IdentificationOptions",
           "IdentificationResult", "ParameterEstimate", "SignalFit", "HeldOut", "identify",
           "IDENTIFIED_NAMES", "PARAMETERS"]
