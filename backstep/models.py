"""Design models: the plant the law is derived for, in strict-feedback form.

A :class:`DesignModel` is *structure*: which effects the law's plant contains. Its
numbers are the rig's, read by name (:data:`backstep.rig.RIG_PARAMETERS`), so re-tuning
or re-identifying a rig never rebuilds the symbolic graph. States are always
``x = (x1 position m, x2 velocity m/s, x3 load pressure P_L Pa, x4 spool -)``:

* ``paper`` (Eq. 5): ``x3' = 4 beta_e/V_t (K' x4 - A x2)``, viscous damping only.
* ``orifice``: the flow through the valve depends on the pressure drop across it,
  ``Q = K' x4 sqrt((P_s - sgn(x4) P_L)/P_s)`` (K' is the no-load flow at full opening).
  Smoothed so that every derivative the law takes is finite: sgn(x4) is
  ``x4 / sqrt(x4^2 + w^2)`` with ``w = spool_sign_width`` (0.5 % of full opening) and the square
  root is made linear within ``orifice_linear_fraction`` (1 %) of P_s,
  ``sign(d) sqrt(|d|/P_s) ~ d / sqrt(P_s sqrt(d^2 + (eps P_s)^2))``. Valid while the
  drop across the metering edge stays well above eps P_s, i.e. for
  ``|P_L| < ~0.9 P_s``: as P_L -> P_s with the valve opening against it the flow gain
  ``dQ/dx4`` goes to 0, the chain loses its input and the law's ``1/gamma`` grows
  without bound (:func:`input_gain_report` finds where).
* ``+leakage``: cross-piston leakage ``- C_L P_L`` in x3'.
* ``+frame``: the load frame's compliance (frame, grips and load cell of stiffness k_f,
  ``frame_stiffness_N_per_m``) in series with the specimen. The piston position x1 is the
  frame's deflection plus the specimen's deformation delta, ``k_f (x1 - delta) =
  phi(delta)``; the piston feels ``phi_s(x1) = phi(delta(x1))``. delta(x1) is
  ``frame_newton_steps`` (3) unrolled Newton steps from the series split
  ``x1 k_f / (k_f + phi'(x1))`` (SX: AD and the C export see plain arithmetic); measured
  relative error of delta after 3 steps: below 2e-8 for Case 1, a stiffening 300 MN/m bar
  and a strongly progressive elastomer on the 50 MN/m frame. Needed for strain
  control; a stiff specimen on a compliant frame also changes the force loop's gain.
* ``+null`` (orifice only): the valve's null opening d (``null_opening``, 3 %): each
  metering edge opens as ``(z + sqrt(z^2 + d^2))/2``, so near null both edges pass flow
  (:meth:`DesignModel.null_flow_factor`) — where a force test holds its load.
* ``+quasistatic`` (force and strain control): the law's chain for a stiff specimen,
  P_L -> spool, with the piston's inertia neglected (``A P_L = phi_s(x1)``:
  :meth:`DesignModel.law_plant`); :func:`mechanical_mode` says when to pick it.
* ``+friction``: Coulomb seal friction ``F_c v / sqrt(v^2 + v_c^2)`` in x2'. The law's
  v_c (``friction_velocity_m_per_s``, 1 cm/s) is deliberately wider than a real seal's
  stick-slip transition: a narrower one would put its steep derivative at every
  velocity reversal into the law's phi-like terms.

Both smoothings are the algebraic sigmoid ``s / sqrt(s^2 + 1)`` rather than tanh: the same
shape near zero (slope 1/w), finite derivatives of every order, and no exponential in
the exported C (measured on the DSP export: tanhf was ~28 % of a 110 ns step; with the
algebraic form 78 ns, bench/bench_c.py).

The chain stays strict-feedback (x_i' depends on x_1..x_(i+1)); with the orifice it is
no longer affine in x4, which the AD recursion of :mod:`backstep.law` does not need.

Examples
--------
>>> from backstep.rig import paper_rig
>>> m = DesignModel.parse("orifice+leakage+friction")
>>> m.name, len(m.parameter_names)
('orifice+leakage+friction', 11)
>>> DesignModel.richest(paper_rig()).name
'orifice+leakage+friction'
>>> DesignModel.parse("paper").parameter_names[-1]
'valve_gain_per_V'
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from backstep.modes import ControlMode
from backstep.plant import PlantModel, measurement_quantisation, sensor_noise_sigma
from backstep.rig import PARAMETER_NAMES, RIG_PARAMETERS, Rig
from backstep.specimen import SpecimenModel

__all__ = ["DesignModel", "LawPlant", "FlowModel", "stiffness_check", "StiffnessCheck",
           "MechanicalMode", "mechanical_mode", "QUASI_STATIC_SAMPLE_RATIO",
           "STATE_NAMES", "STATE_UNITS", "STATE_SCALE",
           "design_plant", "second_order_valve_plant"]

FlowModel = Literal["linear", "orifice"]
STATE_NAMES = ("position", "velocity", "pressure", "spool")
STATE_UNITS = ("m", "m/s", "Pa", "1")
#: Typical magnitudes of the states (scaling for integrators, Newton tolerances).
STATE_SCALE = np.array([1e-3, 0.1, 1e6, 0.1])


@dataclass(frozen=True)
class DesignModel:
    """Which effects the law's plant model contains (structure only; numbers from the rig)."""

    flow: FlowModel = "linear"
    leakage: bool = False
    friction: bool = False
    friction_velocity_m_per_s: float = 1e-2
    orifice_linear_fraction: float = 0.01
    spool_sign_width: float = 5e-3
    frame: bool = False
    frame_newton_steps: int = 3
    quasi_static: bool = False
    null_flow: bool = False
    null_opening: float = 0.03

    def __post_init__(self) -> None:
        if self.flow not in ("linear", "orifice"):
            raise ValueError(f"DesignModel.flow must be 'linear' or 'orifice', got {self.flow!r}")
        steps = self.frame_newton_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 20:
            raise ValueError(f"DesignModel.frame_newton_steps must be an integer 1..20, got"
                             f" {steps!r}")
        for name in ("leakage", "friction", "frame", "quasi_static", "null_flow"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"DesignModel.{name} must be True or False")
        if self.null_flow and self.flow != "orifice":
            raise ValueError("DesignModel: +null (the valve's null opening) is a property of the"
                             " orifice flow; use orifice+null")
        for name in ("friction_velocity_m_per_s", "orifice_linear_fraction", "spool_sign_width",
                     "null_opening"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"DesignModel.{name} must be a positive number, got {v!r}")

    # ------------------------------------------------------------------ naming
    @property
    def name(self) -> str:
        """``paper``, ``orifice``, with ``+leakage``/``+friction``/``+frame``/``+quasistatic``."""
        parts = ["paper" if self.flow == "linear" else "orifice"]
        parts += ["null"] if self.null_flow else []
        parts += [n for n in ("leakage", "friction", "frame") if getattr(self, n)]
        parts += ["quasistatic"] if self.quasi_static else []
        return "+".join(parts)

    @classmethod
    def parse(cls, text: str) -> DesignModel:
        """From a name such as ``paper``, ``orifice`` or ``orifice+leakage+friction``."""
        tokens = [t.strip().lower() for t in str(text).split("+") if t.strip()]
        if not tokens or tokens[0] not in ("paper", "orifice"):
            raise ValueError(f"design model: expected 'paper' or 'orifice', optionally with"
                             f" '+leakage', '+friction' and/or '+frame', got {text!r}")
        extra = set(tokens[1:])
        unknown = extra - {"null", "leakage", "friction", "frame", "quasistatic"}
        if unknown or len(extra) != len(tokens) - 1:
            raise ValueError(f"design model {text!r}: unknown or repeated part(s)"
                             f" {sorted(unknown) or tokens[1:]}; allowed: null, leakage,"
                             f" friction, frame, quasistatic")
        return cls("linear" if tokens[0] == "paper" else "orifice",
                   leakage="leakage" in extra, friction="friction" in extra,
                   frame="frame" in extra, quasi_static="quasistatic" in extra,
                   null_flow="null" in extra)

    @classmethod
    def richest(cls, rig: Rig, mode: ControlMode | None = None,
                specimen: SpecimenModel | None = None) -> DesignModel:
        """The richest model whose parameters the rig provides (orifice always: P_s is).

        The frame's compliance is included for force and strain control when the rig gives
        k_f; displacement control keeps the rigid frame of the paper (the piston position
        it controls does not depend on where the compliance sits). Given the ``specimen``,
        force and strain control take the quasi-static chain (``+quasistatic``) where
        :func:`mechanical_mode` says the piston-specimen mode is too fast for the sample
        rate (a stiff specimen). Force and strain control also take the valve's null opening
        (``+null``): a force test holds the load with the spool near null (a stiff specimen
        within a fraction of the null opening), where the sharp-edged orifice's gain is wrong
        (bench/README.md, control modes: 1.1 -> 0.37 % on the coupon, 0.95 -> 0.28 % on the
        elastomer pad).
        """
        frame = mode is not None and mode.kind != "displacement" \
            and rig.value("frame_stiffness_N_per_m") is not None
        quasi = mode is not None and mode.kind != "displacement" and specimen is not None \
            and mechanical_mode(rig, specimen).quasi_static
        return cls("orifice", leakage=rig.value("leakage_m3_per_s_Pa") is not None,
                   friction=rig.value("coulomb_friction_N") is not None, frame=frame,
                   quasi_static=quasi, null_flow=mode is not None and mode.kind != "displacement")

    @property
    def identifier(self) -> str:
        """The name as a C/CasADi identifier (``orifice_leakage_friction``)."""
        return self.name.replace("+", "_")

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Names (keys of :data:`RIG_PARAMETERS`) of the parameter vector ``p``."""
        extra = (("supply_pressure_Pa",) if self.flow == "orifice" else ()) \
            + (("leakage_m3_per_s_Pa",) if self.leakage else ()) \
            + (("coulomb_friction_N",) if self.friction else ()) \
            + (("frame_stiffness_N_per_m",) if self.frame else ())
        return PARAMETER_NAMES + extra

    @property
    def parameter_units(self) -> tuple[str, ...]:
        return tuple(RIG_PARAMETERS[n][2] for n in self.parameter_names)

    def parameters(self, rig: Rig) -> np.ndarray:
        """``p`` for this model from the rig (ValueError naming a parameter it lacks)."""
        return rig.values(self.parameter_names)

    def available(self, rig: Rig) -> bool:
        return all(rig.value(n) is not None for n in self.parameter_names)

    # ------------------------------------------------------------------ equations
    def rhs(self, x: ca.SX | ca.MX, u: ca.SX | ca.MX, p: ca.SX | ca.MX,
            phi: Callable[[ca.SX | ca.MX], ca.SX | ca.MX]) -> ca.SX | ca.MX:
        """xdot with the force on the piston ``phi(x1)`` (N; see :meth:`piston_force`)."""
        names = self.parameter_names
        par = {n: p[i] for i, n in enumerate(names)}
        M, b, A = par["mass_kg"], par["damping_N_s_per_m"], par["area_m2"]
        Vt, beta, Kq = par["total_volume_m3"], par["bulk_modulus_Pa"], par["flow_gain_m3_per_s"]
        tau, K = par["valve_time_constant_s"], par["valve_gain_per_V"]
        x1, x2, x3, x4 = x[0], x[1], x[2], x[3]
        force = b * x2 + phi(x1)
        if self.friction:
            force = force + par["coulomb_friction_N"] * _sigmoid(x2, self.friction_velocity_m_per_s)
        if self.null_flow:
            Q = Kq * self.null_flow_factor(x4, x3, par["supply_pressure_Pa"])
        elif self.flow == "orifice":
            Q = Kq * x4 * self.orifice_factor(x4, x3, par["supply_pressure_Pa"])
        else:
            Q = Kq * x4
        if self.leakage:
            Q = Q - par["leakage_m3_per_s_Pa"] * x3
        return ca.vertcat(
            x2,
            (A * x3 - force) / M,
            4.0 * beta / Vt * (Q - A * x2),
            (K * u - x4) / tau,
        )

    def specimen_deformation(self, x1: ca.SX | ca.MX, p: ca.SX | ca.MX,
                             specimen: SpecimenModel) -> ca.SX | ca.MX:
        """delta(x1), the specimen's deformation (m): x1 without the frame, else the root of
        ``k_f (x1 - delta) = phi(delta)`` by unrolled Newton from delta = x1."""
        if not self.frame:
            return x1
        kf = p[self.parameter_names.index("frame_stiffness_N_per_m")]
        s = ca.SX.sym("s") if isinstance(x1, ca.SX) else ca.MX.sym("s")
        scaled = specimen if isinstance(specimen, _ParametricScale) else None
        phi_s = (scaled.base if scaled else specimen).force_expr(s)
        base_residual = ca.Function("frame_residual", [s], [phi_s, ca.jacobian(phi_s, s)])

        def residual(d: ca.SX | ca.MX) -> tuple[ca.SX | ca.MX, ca.SX | ca.MX]:
            f, df = base_residual(d)
            if scaled is None:
                return f, df
            # The scale's symbols stay outside the Function (they are the plant's inputs).
            return scaled.of(f), scaled.scale * df
        # Start from the series-spring split at the stiffness at x1: within 1-4 % of the
        # root from an elastomer to a steel bar, where delta = x1 or 0 are 40-140 % off.
        delta = x1 * kf / (kf + residual(x1)[1])
        for _ in range(self.frame_newton_steps):
            f, df = residual(delta)
            delta = delta + (kf * (x1 - delta) - f) / (kf + df)
        return delta

    def piston_force(self, specimen: SpecimenModel, p: ca.SX | ca.MX
                     ) -> Callable[[ca.SX | ca.MX], ca.SX | ca.MX]:
        """x1 -> the force the specimen (and the frame in series) puts on the piston, N."""
        if not self.frame:
            return specimen.force_expr
        return lambda x1: specimen.force_expr(self.specimen_deformation(x1, p, specimen))

    def orifice_factor(self, x4: ca.SX | ca.MX, PL: ca.SX | ca.MX, Ps: ca.SX | ca.MX
                       ) -> ca.SX | ca.MX:
        """sqrt((P_s - sgn(x4) P_L)/P_s), smoothed (see the module docstring)."""
        d = Ps - _sigmoid(x4, self.spool_sign_width) * PL
        d_abs = ca.sqrt(d**2 + (self.orifice_linear_fraction * Ps) ** 2)
        return d / ca.sqrt(d_abs * Ps)

    def null_flow_factor(self, x4: ca.SX | ca.MX, PL: ca.SX | ca.MX, Ps: ca.SX | ca.MX
                         ) -> ca.SX | ca.MX:
        """Q / K' of a critical-centre valve with null opening d (``+null``).

        Each metering edge opens as ``a(z) = (z + sqrt(z^2 + d^2)) / 2``, so that within a
        few d of null both edges pass flow (the radial clearance of a real spool):
        ``a(x4) r(P_s - P_L) - a(-x4) r(P_s + P_L)``, ``r`` the smoothed root of
        :meth:`orifice_factor`. For |x4| >> d it is the orifice formula; near null the flow
        gain is the mean of the two edges' and a pressure-dependent null flow appears. A
        stiff specimen's force test runs within a fraction of d of null (the piston hardly
        moves), where the sharp-edged orifice switches its gain by sqrt((P_s + P_L)/(P_s -
        P_L)), 3x at 80 % of P_s, over ``spool_sign_width``.
        """
        eps = self.orifice_linear_fraction * Ps

        def root(dp: ca.SX | ca.MX) -> ca.SX | ca.MX:
            return dp / ca.sqrt(ca.sqrt(dp**2 + eps**2) * Ps)

        d = self.null_opening
        a_ext = 0.5 * (x4 + ca.sqrt(x4**2 + d**2))
        a_ret = 0.5 * (-x4 + ca.sqrt(x4**2 + d**2))
        return a_ext * root(Ps - PL) - a_ret * root(Ps + PL)

    def plant_function(self, specimen: SpecimenModel, *, force_feedback: bool = False
                       ) -> ca.Function:
        """``Function`` (x, u, p[, w]) -> xdot for the law's derivation.

        With ``force_feedback`` the specimen force is ``w[0] + phi(x1) - phi(w[1])``:
        the measured load-cell force ``w[0]`` as its value, the model's phi', phi'' as
        its derivatives (``w[1]`` is frozen during the derivation and set to x1 after).
        """
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(self.parameter_names))
        phi = self.piston_force(specimen, p)
        if not force_feedback:
            return ca.Function(f"{self.identifier}_plant", [x, u, p],
                               [self.rhs(x, u, p, phi)],
                               ["x", "u", "p"], ["xdot"])
        w = ca.SX.sym("w", 2)

        def phi_eff(x1: ca.SX) -> ca.SX:
            return w[0] + phi(x1) - phi(w[1])

        return ca.Function(f"{self.identifier}_plant_ff", [x, u, p, w], [self.rhs(x, u, p, phi_eff)],
                           ["x", "u", "p", "w"], ["xdot"])

    def law_plant(self, specimen: SpecimenModel, mode: ControlMode | None = None, *,
                  force_feedback: bool = False) -> LawPlant:
        """The plant and the output ``y = h(x)`` the law of ``mode`` is derived for.

        ``p`` is the model's parameters followed by the mode's
        (:attr:`backstep.modes.ControlMode.parameter_names`). Measured signals ``w``:
        ``force`` (the load cell, with force feedback or in load-cell force control),
        ``strain`` (the extensometer, strain control), then the frozen copy ``s`` of the
        first state (derivatives of the model, value of the sensor; set to the state after
        the derivation).

        With the frame (``+frame``) the law's first state is the specimen's deformation
        delta instead of the piston position x1: ``x1 = delta + phi(delta)/k_f`` is
        explicit, ``delta' = x2 k_f/(k_f + phi'(delta))``, and force, strain and position
        are explicit functions of delta, so the law holds no Newton iteration inside its
        four AD derivatives (``to_law_state`` solves delta(x1) once per sample, value only).
        """
        mode = mode or ControlMode()
        if self.quasi_static:
            return self._quasi_static_law_plant(specimen, mode, force_feedback)
        names = self.parameter_names + mode.parameter_names
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(names))
        phi = specimen.force_expr if self.frame else self.piston_force(specimen, p)
        use_force = force_feedback or (mode.kind == "force" and mode.measured_output)
        w_names = (("force",) if use_force else ()) + (("strain",) if mode.kind == "strain"
                                                       else ())
        measured = dict(zip(w_names, ca.vertsplit(ca.SX.sym("w", len(w_names))), strict=True))
        s = ca.SX.sym("s")
        force = (lambda x1: measured["force"] + phi(x1) - phi(s)) if force_feedback else phi
        xdot = self.rhs(x, u, p, force)
        if self.frame:
            kf = p[names.index("frame_stiffness_N_per_m")]
            dphi = ca.jacobian(phi(x[0]), x[0])
            # x[0] is delta: the piston's x1 = delta + phi(delta)/k_f moves with x2.
            xdot = ca.vertcat(x[1] * kf / (kf + dphi), xdot[1:])
            position = x[0] + phi(x[0]) / kf
            deformation = x[0]
        else:
            position, deformation = x[0], x[0]
        if mode.kind == "displacement":
            y = position
        elif mode.kind == "force" and mode.force_sensor == "pressure":
            y = p[names.index("area_m2")] * x[2]
        elif mode.kind == "force":
            y = measured["force"] + phi(x[0]) - phi(s)
        else:
            gauge = p[names.index("extensometer_gauge_length_m")]
            h = deformation / gauge
            y = measured["strain"] + h - ca.substitute(h, x[0], s)
        uses_s = ca.depends_on(ca.vertcat(xdot, y), s)
        w = ca.vertcat(*measured.values(), *([s] if uses_s else []))
        ins, in_names = [x, u, p] + ([w] if w.numel() else []), ["x", "u", "p"] + (
            ["w"] if w.numel() else [])
        tag = f"{self.identifier}_{mode.identifier}"
        xp = ca.SX.sym("x_plant", 4)
        if self.frame:
            to_law = ca.vertcat(self.specimen_deformation(xp[0], p, specimen), xp[1:])
            to_plant = ca.vertcat(xp[0] + phi(xp[0]) / kf, xp[1:])
        else:
            to_law = to_plant = xp
        sensors = {"force": phi(x[0]), "strain": deformation / p[names.index(
            "extensometer_gauge_length_m")] if mode.kind == "strain" else ca.SX(0)}
        return LawPlant(
            rhs=ca.Function(f"{tag}_plant", ins, [xdot], in_names, ["xdot"]),
            output=ca.Function(f"{tag}_output", ins, [y], in_names, ["y"]),
            w_names=w_names,
            frozen_to_state={len(w_names): 0} if uses_s else {},
            parameter_names=names,
            to_law_state=ca.Function("to_law_state", [xp, p], [to_law], ["x", "p"], ["q"]),
            to_plant_state=ca.Function("to_plant_state", [xp, p], [to_plant], ["q", "p"],
                                       ["x"]),
            sensors=ca.Function("law_sensors", [x, p], [ca.vertcat(*[sensors[n] for n in
                                                                     w_names])],
                                ["x", "p"], ["w"]),
        )

    def specimen_deformation_at_force(self, force: ca.SX, specimen: SpecimenModel
                                      ) -> ca.SX:
        """phi^-1(F): the specimen's deformation carrying ``force`` (N), by unrolled Newton.

        From the tangent at the middle of the specimen's valid range, then
        ``frame_newton_steps`` + 1 Newton steps (exact after the first for a linear
        specimen; plain SX arithmetic, so AD and the C export see no iteration).
        """
        lo, hi = specimen.valid_range_m
        s = ca.SX.sym("d")
        phi_s = specimen.force_expr(s)
        res = ca.Function("specimen_residual", [s], [phi_s, ca.jacobian(phi_s, s)])
        d = ca.SX(0.5 * (lo + hi))
        linear = not ca.depends_on(ca.jacobian(phi_s, s), s)
        for _ in range(1 if linear else self.frame_newton_steps + 1):
            f, df = res(d)
            d = d + (force - f) / df
        return d

    def _quasi_static_law_plant(self, specimen: SpecimenModel, mode: ControlMode,
                                force_feedback: bool) -> LawPlant:
        """The reduced chain for a stiff specimen (``+quasistatic``).

        The piston's inertia is neglected against the oil column and the specimen (a
        singular perturbation: the piston-specimen mode is fast): the load train carries
        the actuator force quasi-statically, ``A P_L = phi_s(x1)`` (b x2 and friction are
        of the next order: their derivatives are dropped), so the piston's velocity is
        ``x2 = A P_L' / k_s`` with ``k_s`` the series stiffness of specimen and frame at
        the deformation carrying ``A P_L``, and the pressure equation becomes::

            P_L' = 4 beta_e/V_t (Q(x4, P_L) - C_L P_L) k_s / (k_s + k_h),  k_h = 4 beta_e A^2/V_t

        The chain is P_L -> spool (relative degree 2 for force and strain). The output's
        model is ``A P_L`` (force) or ``phi^-1(A P_L) / L_g`` (strain: the specimen's
        deformation, the frame's share removed), its value the load cell's or the
        extensometer's. x1 and x2 keep the full mechanics (``M x1'' = A P_L - b x2 -
        F_c(x2) - phi_s(x1)``) as zero dynamics, which the chain does not read: the law
        uses the load pressure, the spool and the measured output, not the position.
        """
        if mode.kind == "displacement":
            raise ValueError("design model +quasistatic: the quasi-static chain is for force"
                             " and strain control (the piston position is not on it); use"
                             " displacement control without +quasistatic")
        if force_feedback:
            raise ValueError("design model +quasistatic: force feedback is a displacement-law"
                             " option; the quasi-static chain reads the load cell as its"
                             " output already")
        names = self.parameter_names + mode.parameter_names
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(names))
        par = {n: p[i] for i, n in enumerate(names)}
        A, Vt, beta = par["area_m2"], par["total_volume_m3"], par["bulk_modulus_Pa"]
        phi_piston = self.piston_force(specimen, p)
        full = self.rhs(x, u, p, phi_piston)
        d = ca.SX.sym("d")
        dphi = ca.Function("specimen_stiffness", [d],
                           [ca.jacobian(specimen.force_expr(d), d)])

        def deformation(x3: ca.SX) -> ca.SX:
            return self.specimen_deformation_at_force(A * x3, specimen)

        k_spec = dphi(deformation(x[2]))
        if self.frame:
            kf = par["frame_stiffness_N_per_m"]
            k_s = k_spec * kf / (k_spec + kf)
        else:
            k_s = k_spec
        k_h = 4.0 * beta * A**2 / Vt
        flow = ca.substitute(full[2], x[1], ca.SX(0))  # 4 beta/V_t (Q - C_L P_L)
        xdot = ca.vertcat(full[0], full[1], flow * k_s / (k_s + k_h), full[3])
        w_names = ("force",) if mode.kind == "force" and mode.measured_output else (
            ("strain",) if mode.kind == "strain" else ())
        measured = dict(zip(w_names, ca.vertsplit(ca.SX.sym("w", len(w_names))), strict=True))
        s = ca.SX.sym("s")  # the frozen copy of P_L: derivatives of the model, value measured
        if mode.kind == "force" and mode.force_sensor == "pressure":
            y = A * x[2]
        elif mode.kind == "force":
            y = measured["force"] + A * x[2] - A * s
        else:
            gauge = par["extensometer_gauge_length_m"]
            y = measured["strain"] + (deformation(x[2]) - deformation(s)) / gauge
        uses_s = ca.depends_on(y, s)
        w = ca.vertcat(*measured.values(), *([s] if uses_s else []))
        ins, in_names = [x, u, p] + ([w] if w.numel() else []), ["x", "u", "p"] + (
            ["w"] if w.numel() else [])
        tag = f"{self.identifier}_{mode.identifier}"
        xp = ca.SX.sym("x_plant", 4)
        identity = ca.Function("to_law_state", [xp, p], [xp], ["x", "p"], ["q"])
        # The reduced model's own sensor values: quasi-statically the load cell reads A P_L
        # and the extensometer the deformation carrying it.
        sensors = {"force": A * x[2]}
        if mode.kind == "strain":
            sensors["strain"] = deformation(x[2]) / par["extensometer_gauge_length_m"]
        return LawPlant(
            rhs=ca.Function(f"{tag}_quasi_static_plant", ins, [xdot], in_names, ["xdot"]),
            output=ca.Function(f"{tag}_output", ins, [y], in_names, ["y"]),
            w_names=w_names,
            frozen_to_state={len(w_names): 2} if uses_s else {},
            parameter_names=names,
            to_law_state=identity,
            to_plant_state=ca.Function("to_plant_state", [xp, p], [xp], ["q", "p"], ["x"]),
            sensors=ca.Function("law_sensors", [x, p], [ca.vertcat(*[sensors[n] for n in
                                                                     w_names])],
                                ["x", "p"], ["w"]),
        )

    def simulation_function(self, specimen: SpecimenModel, extensometer: bool = False,
                            scaled_specimen: bool = False) -> ca.Function:
        """``Function`` (x, u, p) -> (xdot, y, velocity): this model as a plant to simulate.

        With ``+quasistatic`` the plant keeps the piston's inertia (the full mechanics):
        the reduction is the law's, the plant a law is judged on has the mode it neglects.

        y = (position, load pressure, spool, load-cell force phi_s(x1)); with
        ``extensometer`` also the strain delta(x1)/L_g, and ``p`` then ends with the
        gauge length. ``scaled_specimen``: ``p`` ends with two more entries, s and F_p
        (:data:`SPECIMEN_SCALE_PARAMETERS`), and the specimen's force is
        ``s phi(x) + (1 - s) F_p``: its stiffness times s about the point where it carries
        F_p, and exactly ``phi(x)`` at s = 1 (so that scenarios that scale the specimen
        share one compiled graph with those that do not).
        """
        names = self.parameter_names + (("extensometer_gauge_length_m",) if extensometer else ())
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(names))
        p_in = p
        if scaled_specimen:
            scale = ca.SX.sym("specimen_scale", len(SPECIMEN_SCALE_PARAMETERS))
            specimen = _ParametricScale(specimen, scale[0], scale[1])  # type: ignore[assignment]
            p_in = ca.vertcat(p, scale)
        phi = self.piston_force(specimen, p)
        y = [x[0], x[2], x[3], phi(x[0])]
        if extensometer:
            y.append(self.specimen_deformation(x[0], p, specimen) / p[len(names) - 1])
        return ca.Function(f"{self.identifier}_model", [x, u, p_in],
                           [self.rhs(x, u, p, phi), ca.vertcat(*y), x[1]],
                           ["x", "u", "p"], ["xdot", "y", "velocity"])


#: The plant parameters a scaled-specimen design plant ends with (:func:`design_plant`).
SPECIMEN_SCALE_PARAMETERS = ("specimen_stiffness_scale", "specimen_pivot_force_N")


class _ParametricScale:
    """A specimen whose stiffness is scaled by a symbol ``s`` about the point where it
    carries the force ``F_p`` (another symbol): ``s phi(x) + (1 - s) F_p``."""

    def __init__(self, base: SpecimenModel, scale: ca.SX, pivot_force: ca.SX):
        self.base, self.scale, self.pivot_force = base, scale, pivot_force

    def force_expr(self, x1: ca.SX | ca.MX) -> ca.SX | ca.MX:
        return self.of(self.base.force_expr(x1))

    def of(self, force: ca.SX | ca.MX) -> ca.SX | ca.MX:
        """The scaled specimen's force where the base specimen carries ``force``."""
        return self.scale * force + (1 - self.scale) * self.pivot_force


@dataclass(frozen=True)
class LawPlant:
    """What a law is derived from (:meth:`DesignModel.law_plant`).

    ``rhs`` and ``output`` are Functions of (x, u, p[, w]) in the law's coordinates;
    ``w_names`` name the measured signals among w; ``frozen_to_state`` maps the frozen copy
    of the first state in w to state 0. ``to_law_state`` (x_plant, p) -> the law's state
    and ``to_plant_state`` back (identities without the frame; with it the first state is
    the specimen's deformation); ``sensors`` (law state, p) -> the model's value of each
    measured signal.
    """

    rhs: ca.Function
    output: ca.Function
    w_names: tuple[str, ...]
    frozen_to_state: dict[int, int]
    parameter_names: tuple[str, ...]
    to_law_state: ca.Function
    to_plant_state: ca.Function
    sensors: ca.Function


@dataclass(frozen=True)
class StiffnessCheck:
    """The smallest specimen stiffness phi'(x1) over the specimen's valid range."""

    min_stiffness_N_per_m: float
    at_position_m: float
    points: int

    @property
    def ok(self) -> bool:
        return self.min_stiffness_N_per_m > 0


def stiffness_check(specimen: SpecimenModel, points: int = 201) -> StiffnessCheck:
    """phi'(x1) by AD on a grid over ``specimen.valid_range_m`` (force control divides by it)."""
    lo, hi = specimen.valid_range_m
    grid = np.linspace(lo, hi, points)
    _, dphi, _ = specimen.evaluate(grid)
    k = int(np.argmin(dphi))
    return StiffnessCheck(float(dphi[k]), float(grid[k]), points)


#: The quasi-static chain is chosen when the specimen's antiresonance on the piston,
#: sqrt(k_s/M) / 2 pi, is at or above the sample rate divided by this (200 Hz at 5 kHz).
QUASI_STATIC_SAMPLE_RATIO = 25.0


@dataclass(frozen=True)
class MechanicalMode:
    """The piston-specimen mode against the sample rate: which force chain to design for.

    ``series_stiffness_N_per_m`` is the specimen's smallest stiffness over its valid range
    in series with the frame (when the rig gives k_f); ``oil_stiffness_N_per_m`` the oil
    column's ``4 beta_e A^2 / V_t``. The pressure-to-force path has the antiresonance
    ``zero_Hz = sqrt(k_s / M) / 2 pi`` (the specimen's pole on the piston mass, a zero of
    P_L / Q) and the mode ``mode_Hz = sqrt((k_s + k_h) / M) / 2 pi``. ``quasi_static``:
    zero_Hz >= sample_rate / :data:`QUASI_STATIC_SAMPLE_RATIO`. Then the pole-zero pair sits
    within a factor ``sqrt(1 + k_h/k_s)`` of each other, far above the force loop's
    bandwidth and within a decade of Nyquist, where the full chain's derivatives through
    x1 -> x2 (and the position ADC: the piston moves tens of um) are not resolved; the
    pair nearly cancels, so the reduced chain neglects little.
    """

    series_stiffness_N_per_m: float
    oil_stiffness_N_per_m: float
    mass_kg: float
    sample_rate_Hz: float

    @property
    def zero_Hz(self) -> float:
        return math.sqrt(self.series_stiffness_N_per_m / self.mass_kg) / (2 * math.pi)

    @property
    def mode_Hz(self) -> float:
        return math.sqrt((self.series_stiffness_N_per_m + self.oil_stiffness_N_per_m)
                         / self.mass_kg) / (2 * math.pi)

    @property
    def quasi_static(self) -> bool:
        return self.zero_Hz >= self.sample_rate_Hz / QUASI_STATIC_SAMPLE_RATIO

    def describe(self) -> str:
        which = "quasi-static chain (+quasistatic)" if self.quasi_static else "full chain"
        return (f"piston-specimen antiresonance {self.zero_Hz:.0f} Hz, mode {self.mode_Hz:.0f} Hz"
                f" (k_s {self.series_stiffness_N_per_m / 1e6:.3g} MN/m, oil"
                f" {self.oil_stiffness_N_per_m / 1e6:.3g} MN/m) at {self.sample_rate_Hz:g} Hz"
                f" sampling: {which}")


def mechanical_mode(rig: Rig, specimen: SpecimenModel) -> MechanicalMode:
    """The piston-specimen mode of ``specimen`` on ``rig`` (see :class:`MechanicalMode`).

    Examples
    --------
    >>> from backstep.rig import paper_rig
    >>> from backstep.specimen import LinearSpecimen, paper_case
    >>> rig = paper_rig()
    >>> mechanical_mode(rig, paper_case(1, rig)).quasi_static
    False
    >>> bar = LinearSpecimen(valid_range_m=(0.0, 2e-5), coefficients_N=(0.0, 3e8))
    >>> m = mechanical_mode(rig, bar)
    >>> m.quasi_static, round(m.zero_Hz)
    (True, 466)
    """
    k = stiffness_check(specimen).min_stiffness_N_per_m
    kf = rig.value("frame_stiffness_N_per_m")
    if kf is not None and k > 0:
        k = k * kf / (k + kf)
    A, beta, Vt, M = rig.values(("area_m2", "bulk_modulus_Pa", "total_volume_m3", "mass_kg"))
    return MechanicalMode(max(float(k), 0.0), float(4.0 * beta * A**2 / Vt), float(M),
                          float(rig.limits.sample_rate_Hz))


def _sigmoid(x: ca.SX | ca.MX, width: float) -> ca.SX | ca.MX:
    """sgn(x), smoothed over ``width``: ``x / sqrt(x^2 + width^2)``."""
    return x / ca.sqrt(x**2 + width**2)


def design_plant(rig: Rig, specimen: SpecimenModel, model: DesignModel | None = None,
                 parameters: np.ndarray | None = None, extensometer: bool = False,
                 scaled_specimen: bool = False) -> PlantModel:
    """A design model as a plant to simulate (the law's own model: "the design model").

    ``parameters`` overrides the rig's values (e.g. a robustness scenario; with
    ``extensometer`` they end with the gauge length). ``extensometer`` adds the strain
    delta(x1)/L_g as y[4], with the rig's extensometer noise and ADC step.
    ``scaled_specimen``: the parameters end with the specimen's stiffness scale and pivot
    force (:data:`SPECIMEN_SCALE_PARAMETERS`; default 1 and 0: the specimen as it is), see
    :meth:`DesignModel.simulation_function`. The same arguments give the same object, so
    compiled rollouts are reused.
    """
    model = model or DesignModel()
    key = None if parameters is None else tuple(np.asarray(parameters, float).tolist())
    return _design_plant(rig, specimen, model, key, extensometer, scaled_specimen)


@functools.lru_cache(maxsize=64)
def _design_plant(rig: Rig, specimen: SpecimenModel, model: DesignModel,
                  parameters: tuple[float, ...] | None, extensometer: bool = False,
                  scaled_specimen: bool = False) -> PlantModel:
    names = model.parameter_names + (("extensometer_gauge_length_m",) if extensometer else ())
    if scaled_specimen:
        names += SPECIMEN_SCALE_PARAMETERS
    if parameters is not None:
        params = np.asarray(parameters, float)
    elif scaled_specimen:
        params = np.r_[rig.values(names[:-len(SPECIMEN_SCALE_PARAMETERS)]), 1.0, 0.0]
    else:
        params = rig.values(names)
    if params.size != len(names):
        raise ValueError(f"parameters: the {model.name} model has {len(names)}"
                         f" parameters ({', '.join(names)}), got {params.size}")
    noise, quantum = sensor_noise_sigma(rig), measurement_quantisation(rig)
    sensor_names: tuple[str, ...] = ("position", "pressure", "spool", "force")
    if extensometer:
        noise = np.r_[noise, rig.sensors.strain_noise_m_per_m]
        quantum = np.r_[quantum, rig.sensors.strain_quantum_m_per_m]
        sensor_names += ("strain",)
    return PlantModel(
        name="model" if model.name == "paper" else f"model ({model.name})",
        rhs=model.simulation_function(specimen, extensometer, scaled_specimen),
        parameters=params,
        state_names=STATE_NAMES,
        state_scale=STATE_SCALE.copy(),
        divergence_bounds=np.array([rig.actuator.stroke_m, 100.0, 10 * rig.supply_pressure_Pa,
                                    100.0]),
        parameter_names=names,
        sensor_names=sensor_names,
        sensor_matrix=np.eye(len(sensor_names)),
        sensor_noise=noise,
        sensor_quantum=quantum,
    )


def second_order_valve_plant(rig: Rig, specimen: SpecimenModel, model: DesignModel,
                             parameters: np.ndarray, damping_ratio: float,
                             extensometer: bool = False) -> PlantModel:
    """The design model with a second-order valve (unmodelled dynamics scenario).

    ``x4'' = omega_n^2 (K u - x4) - 2 zeta omega_n x4'`` with ``omega_n = 2 zeta / tau``:
    the same low-frequency lag as the model's first-order valve (its time constant tau),
    less damped above it for zeta < 1. States: the model's four and the spool velocity.
    ``extensometer``: y[4] is the strain, and ``parameters`` end with the gauge length.
    """
    if not 0 < damping_ratio < 2:
        raise ValueError(f"damping_ratio: expected a value in (0, 2), got {damping_ratio!r}")
    params = np.asarray(parameters, dtype=float)
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u")
    names = model.parameter_names + (("extensometer_gauge_length_m",) if extensometer else ())
    p = ca.SX.sym("p", len(names))
    tau = p[model.parameter_names.index("valve_time_constant_s")]
    K = p[model.parameter_names.index("valve_gain_per_V")]
    phi = model.piston_force(specimen, p)
    xdot4 = model.rhs(x[:4], u, p, phi)
    wn = 2 * damping_ratio / tau
    xdot = ca.vertcat(xdot4[:3], x[4], wn**2 * (K * u - x[3]) - 2 * damping_ratio * wn * x[4])
    y = [x[0], x[2], x[3], phi(x[0])]
    noise, quantum = sensor_noise_sigma(rig), measurement_quantisation(rig)
    sensor_names: tuple[str, ...] = ("position", "pressure", "spool", "force")
    if extensometer:
        y.append(model.specimen_deformation(x[0], p, specimen) / p[len(names) - 1])
        noise = np.r_[noise, rig.sensors.strain_noise_m_per_m]
        quantum = np.r_[quantum, rig.sensors.strain_quantum_m_per_m]
        sensor_names += ("strain",)
    f = ca.Function("second_order_valve_model", [x, u, p], [xdot, ca.vertcat(*y), x[1]],
                    ["x", "u", "p"], ["xdot", "y", "velocity"])
    return PlantModel(
        name=f"model ({model.name}, 2nd-order valve zeta {damping_ratio:g})",
        rhs=f, parameters=params,
        state_names=(*STATE_NAMES, "spool_velocity"),
        state_scale=np.r_[STATE_SCALE, 100.0],
        divergence_bounds=np.array([rig.actuator.stroke_m, 100.0, 10 * rig.supply_pressure_Pa,
                                    100.0, 1e7]),
        parameter_names=names,
        sensor_names=sensor_names,
        sensor_matrix=np.eye(len(sensor_names)),
        sensor_noise=noise,
        sensor_quantum=quantum,
    )
