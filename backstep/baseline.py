"""The industry baseline: a PI position loop tuned with python-control on the linearised plant.

The plant of Eq. 5 is linearised at an operating point (position, at rest, the pressure
holding the specimen), discretised with a zero-order hold at the sample rate (plus the
computation delay, if any), and the PI gains are the largest proportional gain whose
loop keeps a 6 dB gain margin and a 45 degree phase margin, the integral corner a fifth
of the resulting crossover: what a test engineer would set by hand on the rig, done by
the book.

Examples
--------
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> tuning = tune_pi(rig, paper_case(1, rig), 1.3e-3)
>>> tuning.gain_margin_dB >= 6 and tuning.phase_margin_deg >= 45
True
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass

import casadi as ca
import control
import numpy as np

from backstep.plant import plant_function
from backstep.rig import Rig
from backstep.simulation import PIDController, rest_state
from backstep.specimen import SpecimenModel

__all__ = ["linearised_plant", "PITuning", "tune_pi"]


def linearised_plant(rig: Rig, specimen: SpecimenModel, position_m: float) -> control.StateSpace:
    """Continuous ``StateSpace`` from u (V) to x1 (m) at rest at ``position_m``."""
    f = plant_function(specimen)
    p = rig.parameter_vector()
    x0 = np.array(rest_state(rig, specimen, position_m))
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    xdot = f(x, u, p)[0]
    A = np.asarray(ca.Function("A", [x, u], [ca.jacobian(xdot, x)])(x0, 0.0))
    B = np.asarray(ca.Function("B", [x, u], [ca.jacobian(xdot, u)])(x0, 0.0))
    return control.ss(A, B, np.array([[1.0, 0.0, 0.0, 0.0]]), 0.0)


@dataclass(frozen=True)
class PITuning:
    """The tuned PI controller and the margins of its loop on the linearised plant."""

    controller: PIDController
    gain_margin_dB: float
    phase_margin_deg: float
    crossover_Hz: float


def _margins(loop: control.TransferFunction) -> tuple[float, float, float]:
    with warnings.catch_warnings():
        # python-control falls back to a frequency-response evaluation for this
        # high-order discrete loop and says so; the fallback is what we want.
        warnings.simplefilter("ignore")
        gm, pm, _, _, wgc, _ = control.stability_margins(loop)
    gm_dB = 20 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    return gm_dB, float(pm), float(wgc)


def tune_pi(rig: Rig, specimen: SpecimenModel, position_m: float, *, delay_samples: int = 0,
            gain_margin_dB: float = 6.0, phase_margin_deg: float = 45.0,
            integral_ratio: float = 0.2) -> PITuning:
    """Largest-gain PI meeting the margins on the discretised linearised plant.

    Raises
    ------
    ValueError
        If no proportional gain between 1 V/m and 1e6 V/m meets the margins.
    """
    T = 1.0 / rig.limits.sample_rate_Hz
    plant = control.c2d(control.ss2tf(linearised_plant(rig, specimen, position_m)), T, "zoh")
    z = control.tf([1, 0], [1], T)
    if delay_samples:
        plant = plant / z
    best: tuple[float, float, float, float, float] | None = None
    for kp in np.logspace(0, 6, 49):
        loop_p = kp * plant
        _, _, wgc = _margins(loop_p)
        if not np.isfinite(wgc) or wgc <= 0:
            continue
        ki = kp * integral_ratio * wgc
        pi = kp + ki * T * z / (z - 1)
        gm, pm, wc = _margins(pi * plant)
        closed = control.feedback(pi * plant, 1)
        stable = bool(np.all(np.abs(control.poles(closed)) < 1.0))
        if stable and gm >= gain_margin_dB and pm >= phase_margin_deg:
            best = (kp, ki, gm, pm, wc)
        elif best is not None:
            break  # margins only shrink with more gain from here
    if best is None:
        raise ValueError("no PI gains meet the margins on the linearised plant")
    kp, ki, gm, pm, wc = best
    return PITuning(PIDController(kp, ki, delay_samples=delay_samples), gm, pm,
                    wc / (2 * math.pi))
