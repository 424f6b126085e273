"""Robustness scenarios: what the plant may be, and what disturbs it.

Each :class:`Scenario` is a rollout of the same closed loop with other numbers (plant
parameters by name, a specimen stiffer than its model, a computation delay, a sensor
noise realisation) or a slightly different structure (a second-order valve instead of
the model's first-order lag). :func:`robust_scenarios` is the default set; where the rig
file carries identified standard errors, its parameter scenarios are drawn from them
instead of fixed percentages.

Examples
--------
>>> from backstep.rig import paper_rig
>>> [s.name for s in robust_scenarios(paper_rig())][:3]
['nominal', 'second-order valve, zeta 0.7', 'one-sample delay']
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from backstep.controller import MAX_DELAY_SAMPLES
from backstep.models import DesignModel
from backstep.modes import ControlMode
from backstep.rig import RIG_PARAMETERS, Rig

__all__ = ["Scenario", "robust_scenarios", "NOMINAL", "identified_scenarios",
           "SPECIMEN_STIFFNESS_UNCERTAINTY", "SpecimenPivot", "SPECIMEN_PIVOTS"]

#: Where a scaled specimen agrees with its model (:attr:`Scenario.specimen_pivot`).
SpecimenPivot = Literal["middle", "least-loaded"]
SPECIMEN_PIVOTS: tuple[str, ...] = ("middle", "least-loaded")

#: The specimen's stiffness uncertainty the robust set covers: +15 % (a quasi-static fit
#: against the specimen at test rate, temperature and grip seating) and, in force and
#: strain control, -10 %: Case 1's fit (Eq. 2) has zero stiffness at its low end (0.8 mm,
#: 62 N), and 15 % softer the load-cell force law at the paper's gains diverges on the
#: 100-800 N test (max |u_cmd| 4.8 kV on its design model; 10 % softer: 3.2 V).
SPECIMEN_STIFFNESS_UNCERTAINTY = (0.15, 0.10)


@dataclass(frozen=True)
class Scenario:
    """One rollout of the robust problem.

    ``parameter_scale`` multiplies plant parameters named as in
    :data:`backstep.rig.RIG_PARAMETERS` (those the plant has). ``valve_damping_ratio``
    set: the valve is second order (unmodelled dynamics) with that damping and the
    natural frequency that keeps the model's low-frequency lag, ``omega_n = 2 zeta/tau``.
    ``input_bias_V`` is a constant error added to the command at the valve (a spool null
    bias, in volts of command): the static offset integral action is there to remove.

    ``specimen_scale`` s scales the specimen's force about a pivot position p,
    ``phi_s(x) = phi(p) + s (phi(x) - phi(p))`` (:class:`backstep.specimen.ScaledSpecimen`):
    its stiffness is s times the model's everywhere, and ``specimen_pivot`` says where the two
    agree: ``"middle"`` of the fit's valid range, or its ``"least-loaded"`` point
    (:func:`backstep.specimen.least_loaded_position`, where |phi| is smallest: the slack end
    of a compression-only fit such as Case 1's, the unloaded middle of a tension-compression
    coupon). In force
    and strain control the reference sets the force, so a middle pivot is also an offset of
    the position at which the test's lowest force is reached: on the paper's Case 1
    (stiffness 0.02 MN/m at its fit's low end, 0.31 MN/m at 100 N) 10 % softer about the
    middle puts 100 N 65 um lower, where the fit's stiffness is 25 % lower, and the loop's
    undershoot reaches 0.86-0.9 mm (0.08-0.15 MN/m): the margin loop there limit-cycles at
    +-25 V at the default gains and +-15 V at the robust tune's first-round optimum
    (docs/models.md, "Force control of the paper's Case 1").
    """

    name: str
    parameter_scale: dict[str, float] = field(default_factory=dict)
    specimen_scale: float = 1.0
    delay_samples: int = 0
    noise: bool = False
    valve_damping_ratio: float | None = None
    input_bias_V: float = 0.0
    weight: float = 1.0
    specimen_pivot: SpecimenPivot = "middle"

    def __post_init__(self) -> None:
        unknown = set(self.parameter_scale) - set(RIG_PARAMETERS)
        if unknown:
            raise ValueError(f"Scenario.parameter_scale: unknown {sorted(unknown)}; allowed:"
                             f" {', '.join(RIG_PARAMETERS)}")
        for k, v in self.parameter_scale.items():
            if not (isinstance(v, int | float) and math.isfinite(v) and v > 0):
                raise ValueError(f"Scenario.parameter_scale.{k} must be a positive factor,"
                                 f" got {v!r}")
        if self.delay_samples not in range(MAX_DELAY_SAMPLES):
            raise ValueError(f"Scenario.delay_samples must be 0..{MAX_DELAY_SAMPLES - 1} (the"
                             f" stability margin adds one more), got {self.delay_samples!r}")
        if self.valve_damping_ratio is not None and not 0 < self.valve_damping_ratio < 2:
            raise ValueError("Scenario.valve_damping_ratio must be in (0, 2)")
        if not (isinstance(self.input_bias_V, int | float) and math.isfinite(self.input_bias_V)):
            raise ValueError("Scenario.input_bias_V must be a finite number of volts")
        if not (self.weight > 0 and self.specimen_scale > 0):
            raise ValueError("Scenario.weight and specimen_scale must be positive")
        if self.specimen_pivot not in SPECIMEN_PIVOTS:
            raise ValueError(f"Scenario.specimen_pivot: expected one of"
                             f" {', '.join(SPECIMEN_PIVOTS)}, got {self.specimen_pivot!r}")

    @property
    def structural(self) -> bool:
        """Changes the loop's structure (not only its numbers)."""
        return self.valve_damping_ratio is not None or self.delay_samples > 0


NOMINAL = (Scenario("nominal"),)


def identified_scenarios(rig: Rig, names: tuple[str, ...], *, sigmas: float = 2.0,
                         seed: int = 0) -> tuple[Scenario, ...]:
    """Two scenarios from the rig's identified standard errors: every parameter moved by
    ``sigmas`` standard errors with a fixed pseudo-random sign pattern, and its mirror
    (the corners of the uncertainty box that a test of two cannot leave out)."""
    rel = {n: rig.standard_errors[n] / abs(v) for n in names
           if n in rig.standard_errors and (v := rig.value(n))}
    if not rel:
        return ()
    signs = np.where(np.random.default_rng(seed).random(len(rel)) < 0.5, -1.0, 1.0)
    out = []
    for mirror in (1.0, -1.0):
        scale = {n: float(max(0.05, 1.0 + mirror * s * sigmas * r))
                 for (n, r), s in zip(rel.items(), signs, strict=True)}
        out.append(Scenario(f"identified uncertainty, {sigmas:g} sigma {'+' if mirror > 0 else '-'}"
                            "pattern", scale))
    return tuple(out)


def robust_scenarios(rig: Rig | None = None, model: DesignModel | None = None,
                     mode: ControlMode | None = None) -> tuple[Scenario, ...]:
    """The default robust set.

    Nominal; a second-order valve (unmodelled dynamics, damping 0.7); a one-sample
    computation delay; sensor noise; a valve null bias of 0.2 % of full opening (the
    static offset a real valve has, that the design model does not); and the parameters:
    with identified standard errors
    in the rig, two 2-sigma corners of them; otherwise softer oil with a heavier mass
    (beta_e -20 %, M +15 %) and, for the orifice models, the flow path as identification
    leaves it (K' -5 %, P_s -30 %, F_c +30 %, C_L +30 %); and a 15 % stiffer specimen
    than its model. In force and strain control (``mode``), where the specimen's stiffness
    is the loop's gain, also a 10 % softer one
    (:data:`SPECIMEN_STIFFNESS_UNCERTAINTY`), both scaled about the fit's least-loaded end
    (:attr:`Scenario.specimen_pivot`); and P_s -5 % instead of -30 % (a force test runs
    near the capacity P_s A). Displacement control keeps its set.

    >>> from backstep.modes import ControlMode
    >>> from backstep.rig import paper_rig
    >>> [s.name for s in robust_scenarios(paper_rig(), mode=ControlMode("force"))][-2:]
    ['specimen +15 % stiffer', 'specimen -10 % softer']
    """
    base = [
        Scenario("nominal"),
        Scenario("second-order valve, zeta 0.7", valve_damping_ratio=0.7),
        Scenario("one-sample delay", delay_samples=1),
        Scenario("sensor noise", noise=True),
    ]
    K = rig.valve.amplifier_gain_per_V if rig is not None else 0.1
    base.append(Scenario("valve null bias 0.2 %", input_bias_V=0.002 / K))
    names = (model or DesignModel()).parameter_names
    identified = identified_scenarios(rig, names) if rig is not None else ()
    if identified:
        base += list(identified)
    else:
        base.append(Scenario("beta_e -20 %, M +15 %", {"bulk_modulus_Pa": 0.8, "mass_kg": 1.15}))
        if model is not None and model.flow == "orifice":
            # In force and strain control a test runs up to 90 % of the capacity P_s A: a
            # supply 30 % low cannot carry it at all (a feasibility matter, checked against
            # the rig's capacity), so there P_s is off by the gauge's 5 % only.
            ps = 0.7 if mode is None or mode.kind == "displacement" else 0.95
            base.append(Scenario(f"K' -5 %, P_s -{round(100 * (1 - ps))} %, F_c and C_L +30 %",
                                 {"flow_gain_m3_per_s": 0.95, "supply_pressure_Pa": ps,
                                  "coulomb_friction_N": 1.3, "leakage_m3_per_s_Pa": 1.3}))
    up, down = SPECIMEN_STIFFNESS_UNCERTAINTY
    if mode is None or mode.kind == "displacement":
        base.append(Scenario(f"specimen +{100 * up:g} % stiffer", specimen_scale=1.0 + up))
        return tuple(base)
    # Force and strain: the stiffness scaled, the least-loaded end of the fit kept
    # (Scenario.specimen_pivot): the test's force points stay where the fit puts them.
    for scale, label in ((1.0 + up, f"+{100 * up:g} % stiffer"), (1.0 - down, f"-{100 * down:g} % softer")):
        base.append(Scenario(f"specimen {label}", specimen_scale=scale,
                             specimen_pivot="least-loaded"))
    return tuple(base)
