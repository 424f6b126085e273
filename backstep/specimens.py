"""The specimen set that judges each control mode: soft to stiff, and one that breaks.

Each entry is a :class:`SpecimenSetEntry`: the *true* specimen the validation plant
simulates (:class:`backstep.validation.ValidationSpecimen`, with what no design model
holds: viscoelasticity, the grips' clearance, fracture, the extensometer's gauge) and
the *design* model a user would fit from a quasi-static force-deformation test
(:class:`backstep.specimen.SpecimenModel`), with where every number comes from.
Deformations are the specimen's own (its extension between the grips, m; on a rigid
frame the piston position x1), forces in N, positive in the direction the piston
extends.

========================  ==================  =========================================
entry                     stiffness           what it tests
========================  ==================  =========================================
``elastomer_pad``         0.50 MN/m at 0,     soft, progressive, viscoelastic (large
                          0.62 at 6 mm        strokes, the valve's flow)
``paper_case1``           0.7 MN/m            the paper's Case 1 (Eq. 2) and its truth
``aluminium_coupon``      49 MN/m             strain control: extensometer on 25 mm
``steel_bar``             302 MN/m            stiff: tens of um at full load, 2 um of
                                              clearance at the grips
``breaking_case1``        0.7 MN/m            Case 1 that fractures at 780 N (or after
                                              a number of cycles)
========================  ==================  =========================================

Examples
--------
>>> from backstep.rig import paper_rig
>>> s = specimen_set(paper_rig())
>>> sorted(s)
['aluminium_coupon', 'breaking_case1', 'elastomer_pad', 'paper_case1', 'steel_bar']
>>> round(s["steel_bar"].stiffness_N_per_m / 1e6)
302
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from backstep.rig import Rig
from backstep.specimen import LinearSpecimen, PolynomialSpecimen, SpecimenModel, paper_case
from backstep.validation import ValidationSpecimen

__all__ = ["SpecimenSetEntry", "specimen_set", "elastomer_pad", "paper_case1", "aluminium_coupon",
           "steel_bar", "breaking_case1", "bar_stiffness_N_per_m", "ALUMINIUM_6061_T6_E_Pa",
           "STEEL_E_Pa"]

#: Young's modulus of 6061-T6 aluminium (ASM handbook: 68.9 GPa).
ALUMINIUM_6061_T6_E_Pa = 68.9e9
#: Young's modulus of a structural or tool steel (200-210 GPa; the lower value).
STEEL_E_Pa = 200.0e9


@dataclass(frozen=True)
class SpecimenSetEntry:
    """A specimen of the validation set: its truth, its design model, its story.

    ``stiffness_N_per_m`` is the design model's tangent stiffness at ``nominal_m`` (the
    deformation of the entry's typical test); ``range_m`` the deformations the design
    model is fitted over; ``notes`` where each number comes from.
    """

    name: str
    truth: ValidationSpecimen
    design: SpecimenModel
    nominal_m: float
    notes: str

    @property
    def stiffness_N_per_m(self) -> float:
        return float(self.design.evaluate(np.array([self.nominal_m]))[1][0])

    @property
    def range_m(self) -> tuple[float, float]:
        return self.design.valid_range_m

    def gauge_model(self, frame_stiffness_N_per_m: float) -> tuple[SpecimenModel, float]:
        """The design for a strain loop whose strain is ``d_g / L_g`` (d_g inside the gauge).

        The extensometer sees the share s = ``truth.gauge_deformation_share`` of the
        specimen's deformation. A linear specimen ``c0 + c1 d`` is then, for the gauge's
        deformation, ``c0 + (c1 / s) d_g``, and the rest of it (stiffness ``c1 / (1 - s)``)
        joins the frame in series: returns (that model, the combined frame stiffness).
        s = 1 returns the design model and ``frame_stiffness_N_per_m`` unchanged.
        """
        s = self.truth.gauge_deformation_share
        if s == 1.0:
            return self.design, float(frame_stiffness_N_per_m)
        if not isinstance(self.design, LinearSpecimen):
            raise ValueError(f"{self.name}: a gauge model needs a linear design model"
                             f" (the share {s:g} of a nonlinear specimen's deformation is not"
                             f" a constant)")
        c0, c1 = self.design.coefficients_N
        lo, hi = self.design.valid_range_m
        gauge = LinearSpecimen(valid_range_m=(lo * s, hi * s), coefficients_N=(c0, c1 / s))
        rest = c1 / (1.0 - s)
        return gauge, 1.0 / (1.0 / frame_stiffness_N_per_m + 1.0 / rest)

    def deformation_at(self, force_N: float) -> float:
        """The design model's deformation (m) carrying ``force_N`` (Newton from nominal)."""
        d = self.nominal_m
        for _ in range(50):
            phi, dphi, _ = self.design.evaluate(np.array([d]))
            step = (phi[0] - force_N) / dphi[0]
            d -= step
            if abs(step) < 1e-15 + 1e-12 * abs(d):
                return float(d)
        raise ValueError(f"{self.name}: no deformation found for {force_N:g} N")


def bar_stiffness_N_per_m(modulus_Pa: float, sections: list[tuple[float, float]]) -> float:
    """Axial stiffness of a stepped round bar: sections (diameter m, length m) in series."""
    compliance = sum(length / (modulus_Pa * math.pi * dia**2 / 4) for dia, length in sections)
    return 1.0 / compliance


def elastomer_pad() -> SpecimenSetEntry:
    """A 60 Shore A rubber pad, 60 mm across and 40 mm thick, in compression: ~0.5 MN/m."""
    # Apparent compression modulus E_c = E (1 + 2 k S^2) with E = 6 MPa (60 Shore A natural
    # rubber, Gent's hardness relation), k = 0.6 and the shape factor S = D / (4 h) = 0.375:
    # E_c = 7.0 MPa, so k = E_c A / h = 7.0e6 * 2.83e-3 / 0.040 = 0.50 MN/m at small strain.
    area, thickness = math.pi * 0.060**2 / 4, 0.040
    e_c = 6.0e6 * (1 + 2 * 0.6 * (0.060 / (4 * thickness)) ** 2)
    k0 = e_c * area / thickness
    # Progressive: the pad stiffens as it bulges, +48 % of tangent stiffness at 11 mm
    # (28 % strain, 90 % of the paper rig's 7.5 kN): phi = k0 d + k2 d^2.
    k2 = 1.0e7
    design = PolynomialSpecimen(valid_range_m=(0.0, 0.0115), coefficients_N=(0.0, k0, k2))
    # Loss factor ~0.08 at 10 Hz (natural rubber 0.05-0.15): viscous 400 N s/m (0.05) and a
    # Maxwell branch of 10 % of the stiffness relaxing in 5 ms (0.03).
    truth = ValidationSpecimen(design, damping_N_s_per_m=400.0,
                               maxwell_stiffness_N_per_m=0.1 * k0, maxwell_time_constant_s=5.0e-3)
    notes = (f"60 Shore A rubber pad D 60 mm x h 40 mm: E 6 MPa, shape factor 0.375, E_c"
             f" {e_c / 1e6:.2f} MPa, k0 = E_c A / h = {k0 / 1e6:.3f} MN/m; progressive k2 = 1e7 N/m^2;"
             f" viscous 400 N s/m + Maxwell 0.1 k0 / 5 ms (loss factor ~0.08 at 10 Hz)")
    return SpecimenSetEntry("elastomer_pad", truth, design, 6.0e-3, notes)


def paper_case1(rig: Rig) -> SpecimenSetEntry:
    """The paper's Case 1 (Eq. 2) and the validation plant's truth of it (as today)."""
    design = paper_case(1, rig)
    truth = ValidationSpecimen(design)
    notes = ("the paper's Eq. 2 fit (0.8-1.8 V), ~0.7 MN/m; truth: the same backbone with the"
             " validation plant's viscous 100 N s/m and Maxwell 5e4 N/m / 3 ms branches")
    return SpecimenSetEntry("paper_case1", truth, design, 1.3e-3, notes)


def aluminium_coupon() -> SpecimenSetEntry:
    """A 6061-T6 round coupon (ASTM E8 small size): 49 MN/m, extensometer on 25 mm."""
    # Reduced section D 6.25 mm over 32 mm (the 25 mm gauge length inside it), shoulders
    # and threads to the grips D 12 mm over 2 x 20 mm (ASTM E8/E8M, small-size specimen 4).
    reduced, shoulders = (6.25e-3, 32e-3), (12e-3, 40e-3)
    E = ALUMINIUM_6061_T6_E_Pa
    k = bar_stiffness_N_per_m(E, [reduced, shoulders])
    gauge = 25e-3
    share = k * gauge / (E * math.pi * reduced[0] ** 2 / 4)  # the gauge's part of d
    design = LinearSpecimen(valid_range_m=(-80e-6, 80e-6), coefficients_N=(0.0, k))
    # Elastic and nearly loss-free (aluminium's loss factor ~1e-4: 1e-4 k / omega at 10 Hz).
    truth = ValidationSpecimen(design, damping_N_s_per_m=1e-4 * k / (2 * math.pi * 10.0),
                               maxwell_stiffness_N_per_m=0.0, maxwell_time_constant_s=1e-3,
                               gauge_deformation_share=share)
    notes = (f"6061-T6 (E 68.9 GPa), D 6.25 mm x 32 mm reduced section + D 12 mm x 40 mm"
             f" shoulders: k = {k / 1e6:.1f} MN/m; 25 mm extensometer sees {share:.3f} of the"
             f" deformation (0.1 % strain = {1e-3 * gauge / share * 1e6:.1f} um,"
             f" {1e-3 * gauge / share * k:.0f} N, 69 MPa: elastic, yield 276 MPa)")
    return SpecimenSetEntry("aluminium_coupon", truth, design, 0.0, notes)


def steel_bar() -> SpecimenSetEntry:
    """A D 12 mm x 75 mm steel bar: 302 MN/m, 2 um of clearance in its threaded grips."""
    k = bar_stiffness_N_per_m(STEEL_E_Pa, [(12e-3, 75e-3)])
    # Clearance: threaded ends in the grip adaptors, the thread's axial play not fully
    # taken up by the lock nuts: 2 um in all (+-1 um), smoothed over 0.1 um. The bar's
    # zero-force position sits mid-clearance at d = 0; a user fits the loaded branch
    # phi = k (d - 1 um) (what a tension test beyond the clearance shows).
    clearance = 2.0e-6
    design = LinearSpecimen(valid_range_m=(2e-6, 25e-6), coefficients_N=(-k * 0.5 * clearance, k))
    backbone = LinearSpecimen(valid_range_m=(-25e-6, 25e-6), coefficients_N=(0.0, k))
    # Steel's loss factor ~2e-4 at 10 Hz; no relaxation.
    truth = ValidationSpecimen(backbone, damping_N_s_per_m=2e-4 * k / (2 * math.pi * 10.0),
                               maxwell_stiffness_N_per_m=0.0, maxwell_time_constant_s=1e-3,
                               clearance_m=clearance, clearance_position_m=0.0,
                               clearance_smoothing_m=1.0e-7, gauge_deformation_share=25.0 / 75.0)
    notes = (f"steel (E 200 GPa) D 12 mm x 75 mm between the grips: k = EA/L = {k / 1e6:.0f} MN/m;"
             f" 90 % of a 7.5 kN rig is 22 um; 2 um axial play in the threaded grips"
             f" (smoothed dead zone, 0.1 um); loss factor 2e-4; 25 mm extensometer (1/3 of L)")
    return SpecimenSetEntry("steel_bar", truth, design, 10e-6, notes)


def breaking_case1(rig: Rig, *, fracture_force_N: float | None = 780.0,
                   fracture_cycles: float | None = None,
                   fracture_force_range_N: float | None = None,
                   residual_friction_N: float = 5.0) -> SpecimenSetEntry:
    """The paper's Case 1 specimen that fractures (at a force, or after a fatigue life).

    After the fracture the load train carries only ``residual_friction_N`` (the broken
    halves sliding in the alignment fixture; 5 N = 0.6 % of the 800 N test), so a force
    loop sees its stiffness collapse and drives the piston away: what a failure detector
    must catch. Defaults: fractures when the force first reaches 780 N (the 100-800 N
    test's first peak).
    """
    base = paper_case1(rig)
    truth = ValidationSpecimen(base.design, fracture_force_N=fracture_force_N,
                               fracture_cycles=fracture_cycles,
                               fracture_force_range_N=fracture_force_range_N,
                               residual_friction_N=residual_friction_N)
    when = (f"at {fracture_force_N:g} N" if fracture_force_N is not None else
            f"after {fracture_cycles:g} cycles of {fracture_force_range_N:g} N range")
    notes = f"Case 1 that fractures {when}; then {residual_friction_N:g} N residual friction"
    return SpecimenSetEntry("breaking_case1", truth, base.design, base.nominal_m, notes)


def specimen_set(rig: Rig) -> dict[str, SpecimenSetEntry]:
    """The whole set, by name (see the module's table)."""
    entries = [elastomer_pad(), paper_case1(rig), aluminium_coupon(), steel_bar(),
               breaking_case1(rig)]
    return {e.name: e for e in entries}
