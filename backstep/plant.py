"""The 4th-order electrohydraulic plant of Eq. 1 / Eq. 5 as a named CasADi Function.

States ``x = (x1 position m, x2 velocity m/s, x3 differential pressure Pa,
x4 spool position -)``, input ``u`` in V, parameters ``p`` in the order of
:data:`backstep.rig.PARAMETER_NAMES`.

Examples
--------
>>> import numpy as np
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> f = plant_function(paper_case(1, rig))
>>> out = f(x=[1.3e-3, 0, 0, 0], u=0, p=rig.parameter_vector())
>>> float(out["xdot"][1]) < 0     # the specimen pushes back
True
"""

from __future__ import annotations

from collections.abc import Callable

import casadi as ca

from backstep.rig import coefficients, parameter_symbol
from backstep.specimen import SpecimenModel

__all__ = ["plant_rhs", "plant_function", "STATE_NAMES", "STATE_UNITS"]

STATE_NAMES = ("position", "velocity", "pressure", "spool")
STATE_UNITS = ("m", "m/s", "Pa", "1")


def plant_rhs(
    x: ca.SX | ca.MX,
    u: ca.SX | ca.MX,
    p: ca.SX | ca.MX,
    phi: Callable[[ca.SX | ca.MX], ca.SX | ca.MX],
) -> ca.SX | ca.MX:
    """Right-hand side of Eq. 5 with the specimen force ``phi(x1)`` (N)."""
    a = coefficients(p)
    return ca.vertcat(
        x[1],
        -a["a1"] * x[1] - a["a2"] * phi(x[0]) + a["a3"] * x[2],
        -a["a4"] * x[1] + a["a5"] * x[3],
        -a["a6"] * x[3] + a["a7"] * u,
    )


def plant_function(specimen: SpecimenModel, name: str = "hydraulic_plant") -> ca.Function:
    """``Function`` (x, u, p) -> (xdot, force) for the given specimen model."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    p = parameter_symbol()
    xdot = plant_rhs(x, u, p, specimen.force_expr)
    return ca.Function(
        name, [x, u, p], [xdot, specimen.force_expr(x[0])], ["x", "u", "p"], ["xdot", "force"]
    )
