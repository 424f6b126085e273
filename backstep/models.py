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
from typing import TYPE_CHECKING, Literal

import casadi as ca
import numpy as np

from backstep.rig import PARAMETER_NAMES, RIG_PARAMETERS, Rig
from backstep.specimen import SpecimenModel
from backstep.validation import PlantModel, measurement_quantisation, sensor_noise_sigma

if TYPE_CHECKING:
    from backstep.modes import ControlMode

__all__ = ["DesignModel", "LawPlant", "FlowModel", "stiffness_check", "StiffnessCheck",
           "STATE_NAMES", "STATE_UNITS", "STATE_SCALE",
           "input_gain_report", "InputGainReport", "design_plant", "second_order_valve_plant"]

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

    def __post_init__(self) -> None:
        if self.flow not in ("linear", "orifice"):
            raise ValueError(f"DesignModel.flow must be 'linear' or 'orifice', got {self.flow!r}")
        steps = self.frame_newton_steps
        if isinstance(steps, bool) or not isinstance(steps, int) or not 1 <= steps <= 20:
            raise ValueError(f"DesignModel.frame_newton_steps must be an integer 1..20, got"
                             f" {steps!r}")
        for name in ("leakage", "friction", "frame"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"DesignModel.{name} must be True or False")
        for name in ("friction_velocity_m_per_s", "orifice_linear_fraction", "spool_sign_width"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) \
                    or v <= 0:
                raise ValueError(f"DesignModel.{name} must be a positive number, got {v!r}")

    # ------------------------------------------------------------------ naming
    @property
    def name(self) -> str:
        """``paper``, ``orifice``, with ``+leakage``/``+friction``/``+frame`` as switched on."""
        parts = ["paper" if self.flow == "linear" else "orifice"]
        parts += [n for n in ("leakage", "friction", "frame") if getattr(self, n)]
        return "+".join(parts)

    @classmethod
    def parse(cls, text: str) -> DesignModel:
        """From a name such as ``paper``, ``orifice`` or ``orifice+leakage+friction``."""
        tokens = [t.strip().lower() for t in str(text).split("+") if t.strip()]
        if not tokens or tokens[0] not in ("paper", "orifice"):
            raise ValueError(f"design model: expected 'paper' or 'orifice', optionally with"
                             f" '+leakage', '+friction' and/or '+frame', got {text!r}")
        extra = set(tokens[1:])
        unknown = extra - {"leakage", "friction", "frame"}
        if unknown or len(extra) != len(tokens) - 1:
            raise ValueError(f"design model {text!r}: unknown or repeated part(s)"
                             f" {sorted(unknown) or tokens[1:]}; allowed: leakage, friction,"
                             f" frame")
        return cls("linear" if tokens[0] == "paper" else "orifice",
                   leakage="leakage" in extra, friction="friction" in extra,
                   frame="frame" in extra)

    @classmethod
    def richest(cls, rig: Rig, mode: ControlMode | None = None) -> DesignModel:
        """The richest model whose parameters the rig provides (orifice always: P_s is).

        The frame's compliance is included for force and strain control when the rig gives
        k_f; displacement control keeps the rigid frame of the paper (the piston position
        it controls does not depend on where the compliance sits).
        """
        frame = mode is not None and mode.kind != "displacement" \
            and rig.value("frame_stiffness_N_per_m") is not None
        return cls("orifice", leakage=rig.value("leakage_m3_per_s_Pa") is not None,
                   friction=rig.value("coulomb_friction_N") is not None, frame=frame)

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
        Q = Kq * x4 * self.orifice_factor(x4, x3, par["supply_pressure_Pa"]) \
            if self.flow == "orifice" else Kq * x4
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
        phi_s = specimen.force_expr(s)
        residual = ca.Function("frame_residual", [s], [phi_s, ca.jacobian(phi_s, s)])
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
        from backstep.modes import ControlMode

        mode = mode or ControlMode()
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

    def simulation_function(self, specimen: SpecimenModel, extensometer: bool = False
                            ) -> ca.Function:
        """``Function`` (x, u, p) -> (xdot, y, velocity): this model as a plant to simulate.

        y = (position, load pressure, spool, load-cell force phi_s(x1)); with
        ``extensometer`` also the strain delta(x1)/L_g, and ``p`` then ends with the
        gauge length.
        """
        names = self.parameter_names + (("extensometer_gauge_length_m",) if extensometer else ())
        x = ca.SX.sym("x", 4)
        u = ca.SX.sym("u")
        p = ca.SX.sym("p", len(names))
        phi = self.piston_force(specimen, p)
        y = [x[0], x[2], x[3], phi(x[0])]
        if extensometer:
            y.append(self.specimen_deformation(x[0], p, specimen) / p[len(names) - 1])
        return ca.Function(f"{self.identifier}_model", [x, u, p],
                           [self.rhs(x, u, p, phi), ca.vertcat(*y), x[1]],
                           ["x", "u", "p"], ["xdot", "y", "velocity"])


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


def _sigmoid(x: ca.SX | ca.MX, width: float) -> ca.SX | ca.MX:
    """sgn(x), smoothed over ``width``: ``x / sqrt(x^2 + width^2)``."""
    return x / ca.sqrt(x**2 + width**2)


@dataclass(frozen=True)
class InputGainReport:
    """Where the chain keeps its input: dz_(i+1)/dx_(i+1) (and dz_n'/du) over a grid.

    ``ratio[i]`` is the smallest value of gamma_i over the grid divided by its value at
    the grid's centre (1 for the affine paper model); a ratio at or below ``threshold``
    means the law's division by gamma_i blows up there: ``worst`` names the state.
    """

    gains: tuple[str, ...]
    ratio: tuple[float, ...]
    worst: tuple[dict[str, float], ...]
    threshold: float
    points: int

    @property
    def ok(self) -> bool:
        return all(r > self.threshold for r in self.ratio)

    @property
    def message(self) -> str:
        bad = [f"{g} falls to {100 * r:.3g} % of its nominal value at "
               + ", ".join(f"{k} = {v:.3g}" for k, v in w.items())
               for g, r, w in zip(self.gains, self.ratio, self.worst, strict=True)
               if r <= self.threshold]
        if not bad:
            return (f"the chain keeps its input over the envelope ({self.points} points):"
                    f" min gamma ratio {min(self.ratio):.3g}")
        return "the law is singular in part of the envelope: " + "; ".join(bad)


def input_gain_report(law: object, rig: Rig, p: np.ndarray, *, pressure_fraction: float = 0.9,
                      points_per_axis: int = 9, threshold: float = 0.05,
                      position_range_m: tuple[float, float] | None = None) -> InputGainReport:
    """Check that the recursion's ``gamma_i = dz_(i+1)/dx_(i+1)`` stays away from zero.

    The grid: position over the stroke (or ``position_range_m``: for force and strain
    control the specimen model's valid range, where its stiffness is known), velocity up
    to the no-load velocity, load pressure within ``pressure_fraction`` of the supply,
    spool over its full opening. ``law`` is a :class:`backstep.law.BacksteppingLaw`.
    """
    from backstep.law import BacksteppingLaw

    if not isinstance(law, BacksteppingLaw):
        raise TypeError("law: expected a BacksteppingLaw")
    m = points_per_axis
    half = rig.actuator.stroke_m
    lo, hi = position_range_m or (0.05 * half, 0.95 * half)
    axes = [np.linspace(lo, hi, m),
            np.linspace(-rig.no_load_velocity_m_per_s, rig.no_load_velocity_m_per_s, m),
            np.linspace(-pressure_fraction, pressure_fraction, m) * rig.supply_pressure_Pa,
            np.linspace(-1.0, 1.0, m)]
    grid = np.stack([g.ravel() for g in np.meshgrid(*axes, indexing="ij")])
    if law.integral:
        grid = np.vstack([np.zeros((1, grid.shape[1])), grid])
    mid = 0.5 * (lo + hi)
    centre = np.array([mid, 0.0, 0.0, 0.0] if not law.integral else [0.0, mid, 0.0, 0.0, 0.0])
    gam = law.input_gains
    n = grid.shape[1]
    extra = [np.zeros((law.n_w, n))] if law.n_w else []
    yr = np.zeros((law.n_ref, n))
    yr[0] = grid[1 if law.integral else 0]
    C = np.ones(law.n)
    vals = np.asarray(gam.map(n)(grid, yr, np.tile(C[:, None], (1, n)),
                                 np.tile(p[:, None], (1, n)), *extra))
    yr_c = np.zeros(law.n_ref)
    yr_c[0] = centre[1 if law.integral else 0]
    nominal = np.asarray(gam(centre, yr_c, C, p, *[np.zeros(law.n_w)] * bool(law.n_w))).ravel()
    ratio = vals / nominal[:, None]
    names = (("xi",) if law.integral else ()) + STATE_NAMES
    worst = []
    for i in range(ratio.shape[0]):
        k = int(np.argmin(ratio[i]))
        worst.append({nm: float(grid[j, k]) for j, nm in enumerate(names)})
    # gamma_i = dz_(i+1)/dx_(chain i+1); the chain starts at the output's highest state.
    j = law.chain_start
    labels = tuple(f"dz{i + 2}/dx{i + 2 + j}" if i < law.n - 1 else f"dz{law.n}'/du"
                   for i in range(ratio.shape[0]))
    return InputGainReport(labels, tuple(float(np.min(r)) for r in ratio), tuple(worst),
                           threshold, n)


def design_plant(rig: Rig, specimen: SpecimenModel, model: DesignModel | None = None,
                 parameters: np.ndarray | None = None, extensometer: bool = False
                 ) -> PlantModel:
    """A design model as a plant to simulate (the law's own model: "the design model").

    ``parameters`` overrides the rig's values (e.g. a robustness scenario; with
    ``extensometer`` they end with the gauge length). ``extensometer`` adds the strain
    delta(x1)/L_g as y[4], with the rig's extensometer noise and ADC step. The same
    arguments give the same object, so compiled rollouts are reused.
    """
    model = model or DesignModel()
    key = None if parameters is None else tuple(np.asarray(parameters, float).tolist())
    return _design_plant(rig, specimen, model, key, extensometer)


@functools.lru_cache(maxsize=64)
def _design_plant(rig: Rig, specimen: SpecimenModel, model: DesignModel,
                  parameters: tuple[float, ...] | None, extensometer: bool = False
                  ) -> PlantModel:
    names = model.parameter_names + (("extensometer_gauge_length_m",) if extensometer else ())
    params = rig.values(names) if parameters is None else np.asarray(parameters, float)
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
        rhs=model.simulation_function(specimen, extensometer),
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
