"""An independent implementation of the paper's hand derivation (Eqs. 7-28), misprints fixed.

Test oracle only: written from the paper's equations, not from backstep.law. The
corrections (see docs/misprints.md) are marked ``# misprint``.
"""

from __future__ import annotations

import numpy as np


def hand_law(x, yr, C, a, phi, dphi, ddphi):  # noqa: PLR0913
    """u of Eq. 28 for the 4th-order plant, given phi(x1), phi'(x1), phi''(x1)."""
    x1, x2, x3, x4 = x
    y, yd, ydd, yddd, ydddd = yr
    C1, C2, C3, C4 = C
    a1, a2, a3, a4, a5, a6, a7 = (a[f"a{i}"] for i in range(1, 8))
    # Step 1, Eqs. 6-10
    z1 = x1 - y
    alpha1 = -C1 * z1 + yd
    a11, a12, a13 = -C1, C1, 1.0
    # Step 2, Eqs. 11-17 (Eq. 11 prints d alpha1/d yddot where d alpha1/d ydot is meant)
    z2 = x2 - alpha1
    alpha2 = a1 * x2 + a2 * phi + a11 * x2 + a12 * yd + a13 * ydd - z1 - C2 * z2
    a21 = a2 * dphi - 1 - C1 * C2
    a22 = a1 - C1 - C2
    a23 = 1 + C1 * C2
    a24 = C1 + C2
    a25 = 1.0
    # Step 3, Eqs. 18-26
    z3 = a3 * x3 - alpha2
    x2dot = -a1 * x2 - a2 * phi + a3 * x3
    alpha3 = (
        a3 * a4 * x2 + a21 * x2 + a22 * x2dot + a23 * yd + a24 * ydd + a25 * yddd - C3 * z3 - z2
    )
    a31 = a2 * ddphi * x2 - a2 * a22 * dphi - C1 + C3 * a21
    a32 = a3 * a4 + a21 - a1 * a22 - 1 + C3 * a22
    a33 = a3 * a22 - a3 * C3
    a34 = C1 + C3 * a23
    a35 = a23 + C3 * a24 + 1
    a36 = a24 + C3
    a37 = a25
    # Step 4, Eqs. 27-28. Eq. 27 prints a trailing "- C4 z4 - z3" that belongs to the
    # closed loop, and Eq. 28 prints "- alpha32(...)" where "+ alpha32(...)" is right.
    z4 = a3 * a5 * x4 - alpha3
    x3dot = -a4 * x2 + a5 * x4
    u = (
        a3 * a5 * a6 * x4
        + a31 * x2
        + a32 * x2dot  # misprint: printed with a minus sign
        + a33 * x3dot
        + a34 * yd
        + a35 * ydd
        + a36 * yddd
        + a37 * ydddd
        - C4 * z4
        - z3
    ) / (a3 * a5 * a7)
    return u, np.array([z1, z2, z3, z4]), np.array([alpha1, alpha2, alpha3])
