"""Plants to simulate: the 4th-order design model, and the validation ("truth") plants.

Designs are tuned on the model and judged on a validation plant, which differs from it
in every way the paper's model reduction and specimen fit leave out. Two variants:

``"two-chamber"`` (v2, the default judge; :func:`validation_plant`):

* **Cylinder**: two chamber pressures P_A, P_B with position-dependent volumes
  ``V_A = V_A0 + A x1``, ``V_B = V_B0 - A x1``; the split and the mid-stroke position are
  truth values (:class:`TwoChamberOptions`), the total chosen so that the hydraulic
  stiffness ``beta A^2 (1/V_A + 1/V_B)`` equals the design model's ``4 beta A^2 / V_t`` at
  mid-stroke. Cross-port leakage ``C_L (P_A - P_B)``.
* **Valve**: critical-centre 4-way spool, a square-root orifice on each of its four
  metering edges (supply to chamber, chamber to tank at a tank pressure), smoothed below
  a laminar pressure drop; a small null opening (the spool's radial-clearance leakage);
  flow-gain asymmetry between the extending and retracting edges; a null bias between
  the LVDT's zero and the hydraulic null; second-order spool dynamics with a smooth
  spool velocity limit.
* **Friction**: viscous, Coulomb and Stribeck (breakaway) seal friction, tanh-smoothed.
* **Specimen**: :class:`ValidationSpecimen` (viscoelastic: backbone, viscous, Maxwell).
* **Sensors**: position, one transducer per chamber (the controller gets
  ``P_A - P_B``, whose noise and quantisation come from both), spool LVDT, load cell;
  noise and ADC quantisation per transducer (applied by the simulator).
* **Optional, off by default** (:func:`rig_options` switches on what the rig gives):
  the load frame's compliance in series with the specimen
  (``TwoChamberOptions.frame_stiffness_N_per_m``), the load cell's own dynamics
  (``load_cell_natural_frequency_Hz``), the extensometer's strain at ``y[4]``
  (``extensometer``); on the specimen's side, a clearance at the grips and a fracture
  (:class:`ValidationSpecimen`; the documented set is :mod:`backstep.specimens`).

``"load-pressure"`` (the first validation plant, kept for comparison):

* **Servovalve**: second order (250 Hz, damping 0.8 on the paper rig) instead of the
  first-order lag; the first-order model's time constant is 2 zeta/omega_n, so the two
  agree to about 100 Hz, as the paper reports for its reduction.
* **Orifice flow** with supply pressure: ``Q = K' x_v sqrt((P_s - sgn(x_v) P_L)/P_s)``
  instead of ``Q = K' x_v``; the square root is made linear within 1 % of P_s and sgn is
  smoothed (tanh over 0.5 % of the stroke) so derivatives stay finite; flow reverses
  when the load pressure exceeds the supply.
* **Leakage** across the piston, ``C_L P_L``, and smoothed Coulomb seal friction.
* **Specimen**: a viscoelastic elastomer. Its static backbone is the paper's Case 1
  curve (the best estimate of the measured curve); on top of it a viscous term
  ``c x2`` and a Maxwell branch (stiffness k_m in series with a damper, relaxation
  time tau_m) make the force rate-dependent and hysteretic under cyclic loading, which
  no static fit (polynomial, piecewise linear, spline) can represent.
* **Sensors**: noise and ADC quantisation (applied by the simulator, see
  :class:`backstep.simulation.SimulationOptions`).

Examples
--------
>>> from backstep.rig import paper_rig
>>> plant = validation_plant(paper_rig())
>>> plant.n_states, plant.state_names[-1]
(7, 'maxwell_force')
>>> validation_plant(paper_rig(), variant="load-pressure").state_names[2]
'pressure'
"""


from __future__ import annotations

import dataclasses
import functools
import math
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import ClassVar, Literal

import casadi as ca
import numpy as np

from backstep.plant import plant_rhs
from backstep.rig import PARAMETER_NAMES, Rig
from backstep.specimen import SpecimenModel, paper_case

__all__ = ["PlantModel", "ValidationSpecimen", "TwoChamberOptions", "model_plant",
           "rig_options",
           "validation_plant", "two_chamber_flows", "VALIDATION_PARAMETER_NAMES",
           "TWO_CHAMBER_PARAMETER_NAMES", "sensor_noise_sigma", "measurement_quantisation"]

#: Parameters of the load-pressure validation plant, in the order of its ``p``.
VALIDATION_PARAMETER_NAMES = PARAMETER_NAMES + (
    "supply_pressure_Pa",
    "valve_natural_frequency_rad_s",
    "valve_damping_ratio",
    "leakage_m3_per_s_Pa",
    "coulomb_friction_N",
    "specimen_damping_N_s_per_m",
    "maxwell_stiffness_N_per_m",
    "maxwell_time_constant_s",
)


@dataclass(frozen=True, eq=False)
class PlantModel:
    """A plant to simulate: ``rhs`` (x, u, p) -> (xdot, y, velocity).

    ``y`` is what the controller is given, noise-free: (position m, differential pressure
    Pa, spool position, load-cell force N). ``velocity`` is the true x2 (for ideal
    full-state feedback). ``state_scale`` gives typical magnitudes for the integrators.

    The transducers themselves: ``sensors`` (x, p) -> s gives the raw readings named
    ``sensor_names`` (e.g. two chamber pressures where the rig measures them apart);
    the simulator adds noise of 1 sigma ``sensor_noise`` to each, rounds each to its ADC
    step ``sensor_quantum`` (0: none), and forms ``y = sensor_matrix @ s``. Without them
    the raw readings are ``y`` itself.

    ``rest`` (position m) -> x is the plant at rest holding its own specimen force there;
    ``from_design_state`` maps a design-model state (x1..x4) to the plant's state.
    """

    name: str
    rhs: ca.Function
    parameters: np.ndarray
    state_names: tuple[str, ...]
    state_scale: np.ndarray
    divergence_bounds: np.ndarray = field(repr=False, default_factory=lambda: np.array([]))
    parameter_names: tuple[str, ...] = ()
    sensors: ca.Function | None = field(default=None, repr=False)
    sensor_names: tuple[str, ...] = ("position", "pressure", "spool", "force")
    sensor_matrix: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    sensor_noise: np.ndarray = field(default_factory=lambda: np.zeros(4), repr=False)
    sensor_quantum: np.ndarray = field(default_factory=lambda: np.zeros(4), repr=False)
    rest: Callable[[float], np.ndarray] | None = field(default=None, repr=False)
    from_design_state: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    load_train: ca.Function | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        n_raw = len(self.sensor_names)
        if self.sensor_matrix.shape not in ((4, n_raw), (5, n_raw)):
            raise ValueError(f"PlantModel {self.name}: sensor_matrix must be 4 x {n_raw} or"
                             f" 5 x {n_raw} (with the extensometer)")
        for name in ("sensor_noise", "sensor_quantum"):
            if np.shape(getattr(self, name)) != (n_raw,):
                raise ValueError(f"PlantModel {self.name}: {name} must have {n_raw} entries")
        if self.parameter_names and len(self.parameter_names) != self.parameters.size:
            raise ValueError(f"PlantModel {self.name}: {len(self.parameter_names)} parameter"
                             f" names for {self.parameters.size} parameters")

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_names)

    @property
    def n_measured(self) -> int:
        """Entries of ``y``: 4 (position m, load pressure Pa, spool, force N), 5 with the
        extensometer's strain (m/m) at ``y[4]``."""
        return int(self.sensor_matrix.shape[0])

    @property
    def identifier(self) -> str:
        """The name as a CasADi/C identifier (for the Functions built from the plant)."""
        return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", self.name)).strip("_") or "plant"

    def sensor_function(self) -> ca.Function:
        """(x, p) -> raw transducer readings (``y`` itself when the plant gives none)."""
        if self.sensors is not None:
            return self.sensors
        return self._y_as_sensors

    @functools.cached_property
    def _y_as_sensors(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_states)
        p = ca.SX.sym("p", self.rhs.size1_in(2))
        return ca.Function(f"{self.identifier}_sensors", [x, p], [self.rhs(x, 0, p)[1]], ["x", "p"],
                           ["s"])

    def initial_state(self, x0: np.ndarray) -> np.ndarray:
        """Plant state from the design-model state (x1..x4); extra states start at 0."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (4,) or not np.isfinite(x0).all():
            raise ValueError(f"initial state: expected 4 finite numbers (x1..x4, SI), got {x0}")
        if self.from_design_state is not None:
            return np.asarray(self.from_design_state(x0), dtype=float)
        out = np.zeros(self.n_states)
        out[:4] = x0
        return out

    def rest_state(self, position_m: float) -> np.ndarray:
        """At rest at ``position_m``, holding the plant's own specimen force."""
        if self.rest is not None:
            return np.asarray(self.rest(position_m), dtype=float)
        x = self.initial_state(np.array([position_m, 0.0, 0.0, 0.0]))
        force = float(self.rhs(x, 0, self.parameters)[1][3])
        area = float(self.parameters[2])
        x[2] = force / area
        return x


def sensor_noise_sigma(rig: Rig) -> np.ndarray:
    """1-sigma noise of (position m, pressure Pa, spool, force N) from the rig's sensors."""
    s = rig.sensors
    return np.array([s.displacement_noise_m, s.pressure_noise_Pa, s.spool_noise,
                     s.force_noise_N])


def measurement_quantisation(rig: Rig) -> np.ndarray:
    """ADC steps in SI for (position, pressure, spool, force).

    Position and force through their calibrations; the pressure transducer is taken as
    10 V at the supply pressure and the LVDT as 10 V at full spool opening.
    """
    q = rig.sensors.adc_step_V
    return np.array([
        q / rig.sensors.displacement_V_per_m,
        q * rig.supply_pressure_Pa / 10.0,
        q / 10.0,
        q / rig.sensors.force_V_per_N,
    ])


def model_plant(rig: Rig, specimen: SpecimenModel, parameters: np.ndarray | None = None
                ) -> PlantModel:
    """The design model itself (Eq. 5), optionally with perturbed parameters.

    The same arguments give the same object, so compiled rollouts are reused.
    """
    key = None if parameters is None else tuple(np.asarray(parameters, float).tolist())
    return _model_plant(rig, specimen, key)


@functools.lru_cache(maxsize=64)
def _model_plant(rig: Rig, specimen: SpecimenModel, parameters: tuple[float, ...] | None
                 ) -> PlantModel:
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(PARAMETER_NAMES))
    xdot = plant_rhs(x, u, p, specimen.force_expr)
    y = ca.vertcat(x[0], x[2], x[3], specimen.force_expr(x[0]))
    f = ca.Function("model_plant", [x, u, p], [xdot, y, x[1]], ["x", "u", "p"],
                    ["xdot", "y", "velocity"])
    params = rig.parameter_vector() if parameters is None else np.asarray(parameters, float)
    return PlantModel(
        name="model",
        rhs=f,
        parameters=params,
        state_names=("position", "velocity", "pressure", "spool"),
        state_scale=np.array([1e-3, 0.1, 1e6, 0.1]),
        divergence_bounds=np.array([rig.actuator.stroke_m, 100.0, 10 * rig.supply_pressure_Pa, 100.0]),
        parameter_names=PARAMETER_NAMES,
        sensor_noise=sensor_noise_sigma(rig),
        sensor_quantum=measurement_quantisation(rig),
    )


@dataclass(frozen=True)
class ValidationSpecimen:
    """The true specimen: static backbone plus viscous and Maxwell (relaxing) branches.

    The force through the specimen at its deformation ``d`` (its extension between the
    grips; ``d = x1`` on a rigid frame) is ``phi(g(d)) + c d' + F_m``, with
    ``F_m' = k_m d' - F_m / tau_m`` (the Maxwell branch) and ``g`` the grips' clearance:

    * **Clearance (backlash) at the grips**, ``clearance_m`` wide (total free play)
      about ``clearance_position_m``: ``g(d) = x_c + dz(d - x_c)``, ``dz`` a dead zone
      smoothed over ``clearance_smoothing_m`` (``dz(z) = (z - h + sqrt((z - h)^2 +
      e^2))/2 + (z + h - sqrt((z + h)^2 + e^2))/2``, h half the clearance): inside the
      clearance the specimen carries ``phi(x_c)``, outside it the backbone shifted by h,
      and every derivative stays finite so the integrator stays well-posed. 0: none.
    * **Fracture**: a damage state D (0 intact, 1 broken) starts to grow when the intact
      force ``phi(g(d))`` first reaches ``fracture_force_N`` or when the fatigue count
      reaches 1 (``fracture_cycles`` cycles of the force range
      ``fracture_force_range_N``, counted by Miner's rule on the intact force's path:
      ``N' = |F_i'| / (2 range cycles)``, a cycle of that range adds 1 / cycles), and
      then runs to 1 by itself (a crack does not heal when the force drops) with time
      constant ``fracture_time_constant_s``. The force becomes ``(1 - D) F_intact +
      D F_r tanh(d' / v_r)``: the broken halves' ``residual_friction_N`` (sliding in
      the grips' alignment) with v_r = 1 mm/s.
    * **Extensometer** (the rig's, gauge length L_g, when the plant has one): the share
      ``gauge_deformation_share`` of the specimen's deformation takes place inside the
      gauge length (from the section geometry: a coupon's reduced section stretches more
      than its shoulders), zeroed at ``extensometer_zero_m``: strain
      ``share (d - zero) / L_g``.

    Defaults are the elastomer of the paper's Case 1 (viscoelastic, no clearance, does
    not break, a uniform strain); :mod:`backstep.specimens` holds the documented set.
    """

    backbone: SpecimenModel
    damping_N_s_per_m: float = 100.0
    maxwell_stiffness_N_per_m: float = 5.0e4
    maxwell_time_constant_s: float = 3.0e-3
    clearance_m: float = field(default=0.0, kw_only=True)
    clearance_position_m: float = field(default=0.0, kw_only=True)
    clearance_smoothing_m: float = field(default=1.0e-7, kw_only=True)
    fracture_force_N: float | None = field(default=None, kw_only=True)
    fracture_cycles: float | None = field(default=None, kw_only=True)
    fracture_force_range_N: float | None = field(default=None, kw_only=True)
    fracture_time_constant_s: float = field(default=2.0e-4, kw_only=True)
    residual_friction_N: float = field(default=0.0, kw_only=True)
    gauge_deformation_share: float = field(default=1.0, kw_only=True)
    extensometer_zero_m: float = field(default=0.0, kw_only=True)

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"ValidationSpecimen.{name} = {getattr(self, name)!r}: expected"
                              f" {allowed}")

        if not isinstance(self.backbone, SpecimenModel):
            raise bad("backbone", "a backstep.specimen.SpecimenModel")
        optional = ("fracture_force_N", "fracture_cycles", "fracture_force_range_N")
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if f.name == "backbone" or (f.name in optional and v is None):
                continue
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise bad(f.name, "a finite number" + (" or None" if f.name in optional else ""))
        for name in ("damping_N_s_per_m", "maxwell_stiffness_N_per_m", "clearance_m",
                     "residual_friction_N"):
            if getattr(self, name) < 0:
                raise bad(name, "a number >= 0")
        for name in ("maxwell_time_constant_s", "clearance_smoothing_m",
                     "fracture_time_constant_s", *optional):
            v = getattr(self, name)
            if v is not None and not v > 0:
                raise bad(name, "a positive number" + (" or None" if name in optional else ""))
        if (self.fracture_cycles is None) != (self.fracture_force_range_N is None):
            raise bad("fracture_cycles", "given together with fracture_force_range_N (the"
                      " force range those cycles are counted at), or both None")
        if not 0 < self.gauge_deformation_share <= 1:
            raise bad("gauge_deformation_share", "a share in (0, 1]")

    @property
    def breaks(self) -> bool:
        """True if the specimen has a fracture force or a fatigue life."""
        return self.fracture_force_N is not None or self.fracture_cycles is not None

    def intact_force_expr(self, d: ca.SX) -> ca.SX:
        """phi(g(d)): the backbone seen through the grips' clearance (N)."""
        if self.clearance_m == 0.0:
            return self.backbone.force_expr(d)
        xc, h, e = self.clearance_position_m, 0.5 * self.clearance_m, self.clearance_smoothing_m
        z = d - xc
        dz = 0.5 * (z - h + ca.sqrt((z - h) ** 2 + e**2)) + 0.5 * (z + h - ca.sqrt((z + h) ** 2
                                                                              + e**2))
        return self.backbone.force_expr(xc + dz)

    def strain_expr(self, d: ca.SX, gauge_length_m: float | ca.SX) -> ca.SX:
        """The extensometer's strain (m/m) at specimen deformation ``d``."""
        return self.gauge_deformation_share * (d - self.extensometer_zero_m) / gauge_length_m

    def cyclic_test(self, low_m: float, high_m: float, frequency_Hz: float, cycles: int = 2,
                    samples_per_cycle: int = 400) -> tuple[np.ndarray, np.ndarray]:
        """Force (N) along a triangle displacement (m): a cyclic characterisation test.

        The Maxwell branch ``F_m' = k_m x' - F_m / tau_m`` is integrated exactly for the
        piecewise-constant velocity of the triangle, so loading and unloading branches
        differ (hysteresis) as in a real elastomer test.
        """
        n = cycles * samples_per_cycle
        t = np.arange(n + 1) / (samples_per_cycle * frequency_Hz)
        phase = (t * frequency_Hz) % 1.0
        tri = np.where(phase < 0.5, 2 * phase, 2 - 2 * phase)
        x = low_m + (high_m - low_m) * tri
        v = np.gradient(x, t)
        dt = t[1] - t[0]
        decay = np.exp(-dt / self.maxwell_time_constant_s)
        fm = np.zeros_like(t)
        for k in range(1, t.size):
            vk = (x[k] - x[k - 1]) / dt
            fm[k] = fm[k - 1] * decay + self.maxwell_stiffness_N_per_m * vk * \
                self.maxwell_time_constant_s * (1 - decay)
        force = self.backbone.evaluate(x)[0] + self.damping_N_s_per_m * v + fm
        return x, force


#: Truth values used where a rig file leaves friction or leakage unknown (the paper preset's).
DEFAULT_COULOMB_FRICTION_N = 5.0
DEFAULT_LEAKAGE_m3_per_s_Pa = 2.0e-13


@functools.lru_cache(maxsize=32)
def _load_pressure_plant(rig: Rig, spec: ValidationSpecimen, leakage_m3_per_s_Pa: float,
                         coulomb_friction_N: float) -> PlantModel:
    """The first validation plant: 6 states (x1, x2, P_L, x_v, x_v', F_maxwell)."""
    x = ca.SX.sym("x", 6)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(VALIDATION_PARAMETER_NAMES))
    M, b, A, Vt, beta, Kq, _tau, K, Ps, wn, zeta, CL, Fc, cs, km, tm = (p[i] for i in range(16))
    x1, x2, PL, xv, vv, Fm = (x[i] for i in range(6))
    force = spec.backbone.force_expr(x1) + cs * x2 + Fm
    dp = Ps - ca.tanh(xv / 5e-3) * PL
    # sign(dp) sqrt(|dp|/Ps), made linear within 1 % of Ps so that its derivative is finite
    dp_abs = ca.sqrt(dp**2 + (0.01 * Ps) ** 2)
    Q = Kq * xv * dp / ca.sqrt(dp_abs * Ps)
    friction = Fc * ca.tanh(x2 / 1e-3)
    xdot = ca.vertcat(
        x2,
        (A * PL - b * x2 - force - friction) / M,
        4 * beta / Vt * (Q - A * x2 - CL * PL),
        vv,
        wn**2 * (K * u - xv) - 2 * zeta * wn * vv,
        km * x2 - Fm / tm,
    )
    y = ca.vertcat(x1, PL, xv, force)
    f = ca.Function("validation_plant", [x, u, p], [xdot, y, x2], ["x", "u", "p"],
                    ["xdot", "y", "velocity"])
    params = np.r_[
        rig.parameter_vector(),
        rig.supply_pressure_Pa,
        2 * np.pi * rig.valve.true_natural_frequency_Hz,
        rig.valve.true_damping_ratio,
        leakage_m3_per_s_Pa,
        coulomb_friction_N,
        spec.damping_N_s_per_m,
        spec.maxwell_stiffness_N_per_m,
        spec.maxwell_time_constant_s,
    ]
    return PlantModel(
        name="validation_load_pressure",
        rhs=f,
        parameters=params,
        state_names=("position", "velocity", "pressure", "spool", "spool_velocity",
                     "maxwell_force"),
        state_scale=np.array([1e-3, 0.1, 1e6, 0.1, 100.0, 100.0]),
        divergence_bounds=np.array([rig.actuator.stroke_m, 100.0, 10 * rig.supply_pressure_Pa,
                                    100.0, 1e7, 1e7]),
        parameter_names=VALIDATION_PARAMETER_NAMES,
        sensor_noise=sensor_noise_sigma(rig),
        sensor_quantum=measurement_quantisation(rig),
    )


Variant = Literal["two-chamber", "load-pressure"]
ValveModel = Literal["second-order", "first-order"]

#: Parameters of the two-chamber plant, in the order of its ``p``. The first eight are
#: :data:`backstep.rig.PARAMETER_NAMES` (so ``p[:8]`` is the design model's vector); the
#: rest reuse :data:`backstep.rig.RIG_PARAMETERS` names where the meaning is the same.
TWO_CHAMBER_PARAMETER_NAMES: tuple[str, ...] = PARAMETER_NAMES + (
    "supply_pressure_Pa",
    "valve_natural_frequency_Hz",
    "valve_damping_ratio",
    "leakage_m3_per_s_Pa",
    "coulomb_friction_N",
    "tank_pressure_Pa",
    "chamber_A_volume_share",
    "mid_stroke_position_m",
    "flow_gain_asymmetry",
    "spool_null_bias",
    "null_opening",
    "laminar_pressure_drop_Pa",
    "spool_velocity_limit_per_s",
    "breakaway_friction_N",
    "stribeck_velocity_m_per_s",
    "friction_smoothing_velocity_m_per_s",
    "specimen_damping_N_s_per_m",
    "maxwell_stiffness_N_per_m",
    "maxwell_time_constant_s",
    "frame_stiffness_N_per_m",
    "load_cell_natural_frequency_Hz",
    "load_cell_damping_ratio",
    "extensometer_gauge_length_m",
)


@dataclass(frozen=True)
class TwoChamberOptions:
    """Truth values of the two-chamber plant that no rig file holds.

    The defaults are chosen for a servo-hydraulic test frame like the paper's; each
    carries its reasoning in :attr:`NOTES` (and ``docs/validation.md``). Switching an
    effect off (for consistency checks and the ablation) is setting its value to the
    neutral one: ``flow_gain_asymmetry=0``, ``spool_null_bias=0``, ``tank_pressure_Pa=0``,
    ``breakaway_to_coulomb_ratio=1``, ``chamber_A_volume_share=0.5``, a very large
    ``supply_pressure_Pa`` (each metering edge's flow then becomes linear in the opening),
    ``valve="first-order"`` (the design model's lag, no spool velocity limit).

    Examples
    --------
    >>> o = TwoChamberOptions()
    >>> o.flow_gain_asymmetry, o.spool_null_bias
    (0.04, 0.001)
    >>> sorted(TwoChamberOptions.NOTES) == sorted(f.name for f in dataclasses.fields(o))
    True
    """

    chamber_A_volume_share: float = 0.45
    mid_stroke_position_m: float = -10.0e-3
    tank_pressure_Pa: float = 0.3e6
    flow_gain_asymmetry: float = 0.04
    spool_null_bias: float = 0.001
    null_opening: float = 0.03
    laminar_pressure_drop_Pa: float = 0.2e6
    spool_velocity_limit_per_s: float = 600.0
    breakaway_to_coulomb_ratio: float = 2.0
    stribeck_velocity_m_per_s: float = 0.01
    friction_smoothing_velocity_m_per_s: float = 1.0e-3
    supply_pressure_Pa: float | None = None
    valve: ValveModel = "second-order"
    frame_stiffness_N_per_m: float | None = None
    load_cell_natural_frequency_Hz: float | None = None
    load_cell_damping_ratio: float = 0.7
    extensometer: bool = False

    NOTES: ClassVar[dict[str, str]] = {
        "chamber_A_volume_share": (
            "chosen: chamber A holds 45 % of the oil at mid-stroke (its manifold passage and hose"
            " are shorter than B's); the total at mid-stroke is V_t / (4 s (1 - s)) so that"
            " beta A^2 (1/V_A + 1/V_B) = 4 beta A^2 / V_t, the design model's stiffness, there"
        ),
        "mid_stroke_position_m": (
            "chosen: mid-stroke sits 10 mm below the specimen's zero (x1 = 0), so the 0.8-1.8 mm"
            " test runs 11 mm (a fifth of the 50.8 mm stroke) into the extending half, as on a"
            " frame whose crosshead was not re-set for this specimen; V_A = V_A0 + A x1,"
            " V_B = V_B0 - A x1 with V_A0, V_B0 from the share and this position"
        ),
        "tank_pressure_Pa": (
            "chosen: 0.3 MPa return-line back-pressure (return filter, cooler and line), 1.5 %"
            " of the supply; every tank-side edge sees it"
        ),
        "flow_gain_asymmetry": (
            "chosen: 4 %: the extending edges (P->A, B->T) pass (1 + a/2) and the retracting"
            " edges (P->B, A->T) (1 - a/2) of the nominal flow; servovalve catalogues allow a"
            " flow-gain symmetry error up to 10 %"
        ),
        "spool_null_bias": (
            "chosen: 0.1 % of full opening between the spool LVDT's zero and the hydraulic null"
            " (the metering edges see x_v + bias): what a valve-balance trim at installation"
            " leaves (catalogues allow null shifts up to 2 % with temperature and supply"
            " pressure). The paper's law has no integral action and turns 0.1 % into ~18 um"
            " (0.018 V) of static offset, so the paper's measured +-0.05 V on Case 1 bounds its"
            " rig's bias to about 0.2 %"
        ),
        "null_opening": (
            "chosen: 3 %: each edge opens as (z + sqrt(z^2 + d^2))/2, a critical-centre spool"
            " whose radial clearance leaks at null: null leakage d K' = 3 % of the rated flow"
            " (1.5 L/min here) and a blocked-port pressure gain 2 (P_s - P_T)/d, 66 % of P_s per"
            " 1 % of opening (catalogues: at least 30 %)"
        ),
        "laminar_pressure_drop_Pa": (
            "chosen: 0.2 MPa (1 % of P_s): below it an edge's flow is linear in its pressure drop"
            " (Q ~ dp / (dp^2 + dp_l^2)^(1/4)): laminar flow at small drops, and finite"
            " derivatives where the drop crosses zero (d sqrt(x)/dx is infinite at 0)"
        ),
        "spool_velocity_limit_per_s": (
            "chosen: 600 full openings per second (a full stroke in 1.7 ms), the first stage's"
            " flow limit: the +-100 % response of a 250 Hz valve falls off near 100 Hz, as"
            " catalogues show; smooth (v_max tanh(w / v_max))"
        ),
        "breakaway_to_coulomb_ratio": (
            "chosen: breakaway (static) seal friction twice the Coulomb level, decaying with"
            " the Stribeck velocity: elastomer seals typically break away at 1.5-3 x"
        ),
        "stribeck_velocity_m_per_s": (
            "chosen: 10 mm/s, the Stribeck velocity of lubricated rod and piston seals"
            " (reported 5-50 mm/s); the 30 Hz test peaks at 94 mm/s"
        ),
        "friction_smoothing_velocity_m_per_s": (
            "chosen: 1 mm/s, the tanh that replaces sgn(x2) (pre-sliding; 1 % of the test's peak"
            " velocity); as in the load-pressure plant"
        ),
        "supply_pressure_Pa": (
            "None: the rig's. A large value (1e3 x) makes every edge linear in its opening and"
            " the plant the design model's flow; the pressure transducers keep the rig's range"
        ),
        "valve": (
            "second-order (250 Hz, zeta 0.8 on the paper rig) with the spool velocity limit;"
            " 'first-order' is the design model's lag, for consistency checks and the ablation"
        ),
        "frame_stiffness_N_per_m": (
            "None: a rigid frame (the plant without compliance; x1 is the specimen's"
            " deformation). A value: the load frame, crosshead and grips as one spring k_f in"
            " series with the specimen (massless junction, solved by Newton steps), so the"
            " piston travel is the specimen's deformation plus F / k_f"
        ),
        "load_cell_natural_frequency_Hz": (
            "None: an ideal load cell. A value: the load cell and its conditioning as a"
            " second-order low-pass of the load-train force (a strain-gauge cell under its grip"
            " mass rings at a few kHz; conditioning amplifiers filter at 1-5 kHz)"
        ),
        "load_cell_damping_ratio": (
            "chosen: 0.7, a conditioning filter's (Butterworth); used with"
            " load_cell_natural_frequency_Hz only"
        ),
        "extensometer": (
            "False: y has 4 entries. True: the rig's extensometer (its gauge length, noise and"
            " ADC step) reads the specimen's strain at y[4]"
        ),
    }

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"TwoChamberOptions.{name} = {getattr(self, name)!r}: expected"
                              f" {allowed}")

        finite = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)
                  if f.name not in ("valve", "supply_pressure_Pa", "frame_stiffness_N_per_m",
                                    "load_cell_natural_frequency_Hz", "extensometer")}
        for name, value in finite.items():
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value):
                raise bad(name, "a finite number")
        if not 0 < self.chamber_A_volume_share < 1:
            raise bad("chamber_A_volume_share", "a share in (0, 1)")
        if self.tank_pressure_Pa < 0:
            raise bad("tank_pressure_Pa", "a pressure >= 0")
        if not abs(self.flow_gain_asymmetry) < 1:
            raise bad("flow_gain_asymmetry", "a fraction with |a| < 1")
        if not abs(self.spool_null_bias) < 0.5:
            raise bad("spool_null_bias", "a fraction of full opening with |bias| < 0.5")
        for name in ("null_opening", "laminar_pressure_drop_Pa", "spool_velocity_limit_per_s",
                     "stribeck_velocity_m_per_s", "friction_smoothing_velocity_m_per_s"):
            if getattr(self, name) <= 0:
                raise bad(name, "a positive number")
        if self.breakaway_to_coulomb_ratio < 0:
            raise bad("breakaway_to_coulomb_ratio", "a ratio >= 0")
        if self.supply_pressure_Pa is not None and not (
                isinstance(self.supply_pressure_Pa, int | float)
                and math.isfinite(self.supply_pressure_Pa) and self.supply_pressure_Pa > 0):
            raise bad("supply_pressure_Pa", "None (the rig's) or a positive pressure")
        if self.valve not in ("second-order", "first-order"):
            raise bad("valve", "'second-order' or 'first-order'")
        for name in ("frame_stiffness_N_per_m", "load_cell_natural_frequency_Hz"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and not isinstance(v, bool)
                                      and math.isfinite(v) and v > 0):
                raise bad(name, "None (off) or a positive number")
        if not self.load_cell_damping_ratio > 0:
            raise bad("load_cell_damping_ratio", "a positive number")
        if not isinstance(self.extensometer, bool):
            raise bad("extensometer", "True or False")


def _edge_flows(P: dict[str, ca.SX], PA: ca.SX, PB: ca.SX, xv: ca.SX) -> dict[str, ca.SX]:
    """Flows (m^3/s) through the four metering edges and across the piston."""
    Ps, PT = P["supply_pressure_Pa"], P["tank_pressure_Pa"]
    z = xv + P["spool_null_bias"]  # the opening the metering edges see
    d = P["null_opening"]
    open_ext = 0.5 * (z + ca.sqrt(z**2 + d**2))  # P->A and B->T
    open_ret = 0.5 * (-z + ca.sqrt(z**2 + d**2))  # P->B and A->T
    g_ext = 1 + 0.5 * P["flow_gain_asymmetry"]
    g_ret = 1 - 0.5 * P["flow_gain_asymmetry"]
    # K' is the no-load flow at full opening with the tank at 0: each edge then drops P_s/2.
    k = P["flow_gain_m3_per_s"] * ca.sqrt(2 / Ps)
    dp_l = P["laminar_pressure_drop_Pa"]

    def root(dp: ca.SX) -> ca.SX:  # sgn(dp) sqrt(|dp|), linear within dp_l of zero
        return dp / (dp**2 + dp_l**2) ** 0.25

    return {
        "supply_to_A": k * g_ext * open_ext * root(Ps - PA),
        "A_to_tank": k * g_ret * open_ret * root(PA - PT),
        "supply_to_B": k * g_ret * open_ret * root(Ps - PB),
        "B_to_tank": k * g_ext * open_ext * root(PB - PT),
        "A_to_B": P["leakage_m3_per_s_Pa"] * (PA - PB),
    }


def _chamber_volumes(P: dict[str, ca.SX], x1: ca.SX) -> tuple[ca.SX, ca.SX]:
    """V_A = V_A0 + A x1, V_B = V_B0 - A x1, matching 4 beta A^2/V_t at mid-stroke."""
    s = P["chamber_A_volume_share"]
    v_mid = P["total_volume_m3"] / (4 * s * (1 - s))
    dx = x1 - P["mid_stroke_position_m"]
    return s * v_mid + P["area_m2"] * dx, (1 - s) * v_mid - P["area_m2"] * dx


@dataclass(frozen=True)
class _Extras:
    """Which of the optional effects a two-chamber plant's structure has."""

    compliant: bool = False  # the frame + grips in series with the specimen
    load_cell: bool = False  # the load cell's own (second-order) dynamics
    breaks: bool = False  # damage and fatigue states
    extensometer: bool = False  # strain sensor, y[4]


def _two_chamber_state_names(valve: ValveModel, extras: _Extras = _Extras()) -> tuple[str, ...]:
    spool = ("spool", "spool_velocity") if valve == "second-order" else ("spool",)
    names = ("position", "velocity", "pressure_A", "pressure_B", *spool, "maxwell_force")
    if extras.load_cell:
        names += ("load_cell_force", "load_cell_rate")
    if extras.breaks:
        names += ("damage", "fatigue")
    return names


#: Newton steps that solve the frame/specimen junction (quadratic convergence from the
#: rigid-frame guess; the tests check the residual at 1e-9 of the force).
_JUNCTION_NEWTON_STEPS = 6
#: Velocity scale of the broken halves' residual friction (tanh smoothing), m/s.
_RESIDUAL_FRICTION_VELOCITY_m_per_s = 1.0e-3


def _load_train(spec: ValidationSpecimen, P: dict[str, ca.SX], x1: ca.SX, x2: ca.SX, Fm: ca.SX,
                D: ca.SX | None, compliant: bool) -> dict[str, ca.SX]:
    """The force through the load train and the specimen's deformation and its rate.

    Rigid frame: ``d = x1``. With the frame + grips stiffness ``k_f`` in series (massless
    junction): ``k_f (x1 - d) = F_s(d, d', F_m)``, solved by Newton steps in d from
    ``d = x1`` with the rate taken quasi-statically, ``d' = x2 k_f / (k_f + dF_s/dd)``
    (the frame's share of a slow stretch; exact for a static specimen).
    """
    cs = P["specimen_damping_N_s_per_m"]
    intact_static = spec.intact_force_expr
    plain = spec.clearance_m == 0.0 and D is None

    def force(d: ca.SX, rate: ca.SX) -> tuple[ca.SX, ca.SX]:
        intact = intact_static(d)
        if plain:  # the expression of the plant before the extras (same numbers)
            return spec.backbone.force_expr(d) + cs * rate + Fm, intact
        f = intact + cs * rate + Fm
        if D is not None:
            f = (1 - D) * f + D * spec.residual_friction_N * ca.tanh(
                rate / _RESIDUAL_FRICTION_VELOCITY_m_per_s)
        return f, intact

    if not compliant:
        f, intact = force(x1, x2)
        return {"force": f, "deformation": x1, "rate": x2, "intact_force": intact}
    kf = P["frame_stiffness_N_per_m"]
    ds = ca.SX.sym("d")
    stiff_expr = ca.jacobian(intact_static(ds), ds)
    if D is not None:
        stiff_expr = (1 - D) * stiff_expr
    d = x1
    for _ in range(_JUNCTION_NEWTON_STEPS):
        stiff = ca.substitute(stiff_expr, ds, d)
        rate = x2 * kf / (kf + stiff)
        f, _ = force(d, rate)
        d = d + (kf * (x1 - d) - f) / (kf + stiff)
    stiff = ca.substitute(stiff_expr, ds, d)
    rate = x2 * kf / (kf + stiff)
    f, intact = force(d, rate)
    # The load-cell force is the frame's spring force; at the solution it equals f.
    return {"force": kf * (x1 - d), "deformation": d, "rate": rate, "intact_force": intact,
            "junction_residual": kf * (x1 - d) - f}


@functools.lru_cache(maxsize=32)
def _two_chamber_structure(spec: ValidationSpecimen, valve: ValveModel, extras: _Extras = _Extras()
                           ) -> tuple[ca.Function, ca.Function, ca.Function, ca.Function]:
    """The symbolic plant (rhs, sensors, rest residual, load train); values enter through ``p``."""
    names = _two_chamber_state_names(valve, extras)
    x = ca.SX.sym("x", len(names))
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", len(TWO_CHAMBER_PARAMETER_NAMES))
    P = {n: p[i] for i, n in enumerate(TWO_CHAMBER_PARAMETER_NAMES)}
    s = {n: x[i] for i, n in enumerate(names)}
    x1, x2, PA, PB, xv, Fm = (s[n] for n in ("position", "velocity", "pressure_A", "pressure_B",
                                             "spool", "maxwell_force"))
    A, beta = P["area_m2"], P["bulk_modulus_Pa"]
    q = _edge_flows(P, PA, PB, xv)
    VA, VB = _chamber_volumes(P, x1)
    train = _load_train(spec, P, x1, x2, Fm, s.get("damage"), extras.compliant)
    force = train["force"]
    Fc, Fs = P["coulomb_friction_N"], P["breakaway_friction_N"]
    friction = (Fc + (Fs - Fc) * ca.exp(-(x2 / P["stribeck_velocity_m_per_s"]) ** 2)) \
        * ca.tanh(x2 / P["friction_smoothing_velocity_m_per_s"])
    rates = {
        "position": x2,
        "velocity": (A * (PA - PB) - P["damping_N_s_per_m"] * x2 - force - friction)
        / P["mass_kg"],
        "pressure_A": beta / VA * (q["supply_to_A"] - q["A_to_tank"] - A * x2 - q["A_to_B"]),
        "pressure_B": beta / VB * (q["supply_to_B"] - q["B_to_tank"] + A * x2 + q["A_to_B"]),
        "maxwell_force": P["maxwell_stiffness_N_per_m"] * train["rate"]
        - Fm / P["maxwell_time_constant_s"],
    }
    command = P["valve_gain_per_V"] * u
    if valve == "second-order":
        wn = 2 * math.pi * P["valve_natural_frequency_Hz"]
        w, v_max = s["spool_velocity"], P["spool_velocity_limit_per_s"]
        rates["spool"] = v_max * ca.tanh(w / v_max)  # the first stage's flow limit
        rates["spool_velocity"] = wn**2 * (command - xv) - 2 * P["valve_damping_ratio"] * wn * w
    else:
        rates["spool"] = (command - xv) / P["valve_time_constant_s"]
    read = force
    if extras.load_cell:
        wl = 2 * math.pi * P["load_cell_natural_frequency_Hz"]
        Fl, Fl_rate = s["load_cell_force"], s["load_cell_rate"]
        rates["load_cell_force"] = Fl_rate
        rates["load_cell_rate"] = wl**2 * (force - Fl) - 2 * P["load_cell_damping_ratio"] * wl \
            * Fl_rate
        read = Fl
    if extras.breaks:
        D, N = s["damage"], s["fatigue"]
        start = ca.DM(0.0)
        if spec.fracture_force_N is not None:  # over the first 1 % above the fracture force
            start = ca.fmax(start, ca.fmin(1.0, ca.fmax(0.0, (train["intact_force"]
                                                               - spec.fracture_force_N)
                                                              / (0.01 * spec.fracture_force_N))))
        if spec.fracture_cycles is not None:
            assert spec.fracture_force_range_N is not None
            start = ca.fmax(start, ca.fmin(1.0, ca.fmax(0.0, (N - 1.0) / 0.01)))
            di = ca.SX.sym("di")
            k_i = ca.substitute(ca.jacobian(spec.intact_force_expr(di), di), di,
                                train["deformation"])
            f_rate = k_i * train["rate"]
            eps = 1e-3 * spec.fracture_force_range_N  # |.| smoothed below 0.1 % of the range per s
            rates["fatigue"] = (ca.sqrt(f_rate**2 + eps**2) - eps) / (
                2 * spec.fracture_force_range_N * spec.fracture_cycles)
        else:
            rates["fatigue"] = ca.DM(0.0)
        # Once started the crack runs by itself (the D / 1 % term): it does not heal.
        rates["damage"] = (1 - D) * ca.fmax(start, ca.fmin(1.0, D / 0.01)) \
            / spec.fracture_time_constant_s
    xdot = ca.vertcat(*(rates[n] for n in names))
    y_list = [x1, PA - PB, xv, read]
    sensor_list = [x1, PA, PB, xv, read]
    if extras.extensometer:
        strain = spec.strain_expr(train["deformation"], P["extensometer_gauge_length_m"])
        y_list.append(strain)
        sensor_list.append(strain)
    y = ca.vertcat(*y_list)
    rhs = ca.Function("validation_two_chamber", [x, u, p], [xdot, y, x2], ["x", "u", "p"],
                      ["xdot", "y", "velocity"])
    sensors = ca.Function("validation_two_chamber_sensors", [x, p],
                          [ca.vertcat(*sensor_list)], ["x", "p"], ["s"])
    train_f = ca.Function("validation_two_chamber_load_train", [x, p],
                          [force, train["deformation"], train["rate"], train["intact_force"],
                           train.get("junction_residual", ca.DM(0.0))],
                          ["x", "p"], ["force", "deformation", "rate", "intact_force",
                                       "junction_residual"])
    # At rest (x2 = 0, F_m = 0, the valve settled): the valve's net flow into each chamber
    # is the cross-port leakage, and the pressure difference holds the specimen.
    v = ca.SX.sym("v", 3)  # P_A / P_s, P_B / P_s, x_v
    Ps = P["supply_pressure_Pa"]
    qr = _edge_flows(P, v[0] * Ps, v[1] * Ps, v[2])
    Kq = P["flow_gain_m3_per_s"]
    if extras == _Extras() or not (extras.compliant or spec.clearance_m):
        static = spec.backbone.force_expr(x1)
    else:
        at_rest = _load_train(spec, P, x1, ca.DM(0.0), ca.DM(0.0), None, extras.compliant)
        static = at_rest["force"]
    residual = ca.vertcat(
        (qr["supply_to_A"] - qr["A_to_tank"] - qr["A_to_B"]) / Kq,
        (qr["supply_to_B"] - qr["B_to_tank"] + qr["A_to_B"]) / Kq,
        (A * (v[0] - v[1]) * Ps - static) / (A * Ps),
    )
    rest = ca.Function("validation_two_chamber_rest_residual", [v, x1, p], [residual],
                       ["v", "position", "p"], ["residual"])
    return rhs, sensors, rest, train_f


def two_chamber_flows(plant: PlantModel) -> ca.Function:
    """``Function`` (x, p) -> the flows and chamber volumes of a two-chamber plant.

    Outputs (m^3/s, m^3): ``supply_to_A``, ``A_to_tank``, ``supply_to_B``, ``B_to_tank``
    (the four metering edges), ``A_to_B`` (cross-port leakage), ``volume_A``,
    ``volume_B``; the same expressions the plant's ``rhs`` integrates (for mass and
    energy audits).

    Examples
    --------
    >>> from backstep.rig import paper_rig
    >>> plant = validation_plant(paper_rig())
    >>> f = two_chamber_flows(plant)
    >>> out = f(x=plant.rest_state(1e-3), p=plant.parameters)
    >>> bool(abs(float(out["supply_to_A"] - out["A_to_tank"] - out["A_to_B"])) < 1e-12)
    True
    """
    if "pressure_A" not in plant.state_names:
        raise ValueError(f"two_chamber_flows: plant {plant.name!r} has no chamber pressures")
    x = ca.SX.sym("x", plant.n_states)
    p = ca.SX.sym("p", len(TWO_CHAMBER_PARAMETER_NAMES))
    P = {n: p[i] for i, n in enumerate(TWO_CHAMBER_PARAMETER_NAMES)}
    idx = {n: i for i, n in enumerate(plant.state_names)}
    q = _edge_flows(P, x[idx["pressure_A"]], x[idx["pressure_B"]], x[idx["spool"]])
    VA, VB = _chamber_volumes(P, x[idx["position"]])
    outs = {**q, "volume_A": VA, "volume_B": VB}
    return ca.Function("validation_two_chamber_flows", [x, p], list(outs.values()), ["x", "p"],
                       list(outs))


@functools.lru_cache(maxsize=64)
def _two_chamber_plant(rig: Rig, spec: ValidationSpecimen, leakage_m3_per_s_Pa: float,
                       coulomb_friction_N: float, options: TwoChamberOptions) -> PlantModel:
    extras = _Extras(compliant=options.frame_stiffness_N_per_m is not None,
                     load_cell=options.load_cell_natural_frequency_Hz is not None,
                     breaks=spec.breaks, extensometer=options.extensometer)
    if options.extensometer and not rig.sensors.has_extensometer:
        raise ValueError(f"TwoChamberOptions.extensometer = True: rig '{rig.name}' has no"
                         f" extensometer (sensors.extensometer_gauge_length_m and"
                         f" extensometer_range_m_per_m)")
    rhs, sensors, rest_residual, load_train = _two_chamber_structure(spec, options.valve, extras)
    supply = rig.supply_pressure_Pa if options.supply_pressure_Pa is None \
        else float(options.supply_pressure_Pa)
    if not options.tank_pressure_Pa < supply:
        raise ValueError(f"TwoChamberOptions.tank_pressure_Pa = {options.tank_pressure_Pa:g}:"
                         f" must be below the supply pressure {supply:g} Pa")
    values = dict(zip(PARAMETER_NAMES, rig.parameter_vector().tolist(), strict=True))
    values.update(
        supply_pressure_Pa=supply,
        valve_natural_frequency_Hz=rig.valve.true_natural_frequency_Hz,
        valve_damping_ratio=rig.valve.true_damping_ratio,
        leakage_m3_per_s_Pa=leakage_m3_per_s_Pa,
        coulomb_friction_N=coulomb_friction_N,
        tank_pressure_Pa=options.tank_pressure_Pa,
        chamber_A_volume_share=options.chamber_A_volume_share,
        mid_stroke_position_m=options.mid_stroke_position_m,
        flow_gain_asymmetry=options.flow_gain_asymmetry,
        spool_null_bias=options.spool_null_bias,
        null_opening=options.null_opening,
        laminar_pressure_drop_Pa=options.laminar_pressure_drop_Pa,
        spool_velocity_limit_per_s=options.spool_velocity_limit_per_s,
        breakaway_friction_N=options.breakaway_to_coulomb_ratio * coulomb_friction_N,
        stribeck_velocity_m_per_s=options.stribeck_velocity_m_per_s,
        friction_smoothing_velocity_m_per_s=options.friction_smoothing_velocity_m_per_s,
        specimen_damping_N_s_per_m=spec.damping_N_s_per_m,
        maxwell_stiffness_N_per_m=spec.maxwell_stiffness_N_per_m,
        maxwell_time_constant_s=spec.maxwell_time_constant_s,
        # 0: the effect is off (the structure then does not read the value)
        frame_stiffness_N_per_m=options.frame_stiffness_N_per_m or 0.0,
        load_cell_natural_frequency_Hz=options.load_cell_natural_frequency_Hz or 0.0,
        load_cell_damping_ratio=options.load_cell_damping_ratio,
        extensometer_gauge_length_m=rig.sensors.extensometer_gauge_length_m or 0.0,
    )
    params = np.array([values[n] for n in TWO_CHAMBER_PARAMETER_NAMES], dtype=float)
    names = _two_chamber_state_names(options.valve, extras)
    # The piston's travel is mid-stroke +- half the stroke; both chambers keep oil there.
    # The envelope (``divergence_bounds``) is |x1| up to the nearer end stop: the model
    # has no end stops, so a run that reaches one has left what it describes.
    stroke, mid = rig.actuator.stroke_m, options.mid_stroke_position_m
    end_stop = 0.5 * stroke - abs(mid)
    s, area = options.chamber_A_volume_share, rig.actuator.area_m2
    v_mid = rig.actuator.total_volume_m3 / (4 * s * (1 - s))
    if end_stop <= 0 or min(s, 1 - s) * v_mid <= area * 0.5 * stroke:
        raise ValueError(f"TwoChamberOptions: mid_stroke_position_m = {mid:g} and"
                         f" chamber_A_volume_share = {s:g} put x1 = 0 outside the stroke"
                         f" (+-{0.5 * stroke:g} m about mid-stroke) or empty a chamber within it")
    common = 0.5 * (supply + options.tank_pressure_Pa)
    rootfinder = ca.rootfinder("validation_two_chamber_rest", "newton", rest_residual,
                               {"abstol": 1e-13, "max_iter": 60, "error_on_fail": False})

    def static_force(position_m: float) -> float:
        if not (extras.compliant or spec.clearance_m):
            return float(spec.backbone.evaluate(np.array([position_m]))[0][0])
        state = dict.fromkeys(names, 0.0)
        state["position"] = position_m
        return float(load_train(np.array([state[n] for n in names]), params)[0])

    def rest(position_m: float) -> np.ndarray:
        force = static_force(position_m)
        dp = force / area
        if not abs(dp) < supply - options.tank_pressure_Pa:
            raise ValueError(f"validation plant: no rest state at x1 = {position_m:g} m: the"
                             f" specimen's {force:.4g} N needs {abs(dp):.4g} Pa, more than the"
                             f" supply can hold ({supply - options.tank_pressure_Pa:.4g} Pa)")
        guess = np.array([(common + 0.5 * dp) / supply, (common - 0.5 * dp) / supply,
                          -options.spool_null_bias])
        v = np.asarray(rootfinder(guess, position_m, params)).ravel()
        res = np.asarray(rest_residual(v, position_m, params)).ravel()
        if not (np.isfinite(v).all() and np.max(np.abs(res)) < 1e-10):
            raise RuntimeError(f"validation plant: no rest state found at x1 = {position_m:g} m"
                               f" (residual {np.max(np.abs(res)):.3g})")
        state = dict.fromkeys(names, 0.0)
        state.update(position=position_m, pressure_A=v[0] * supply, pressure_B=v[1] * supply,
                     spool=v[2])
        if extras.load_cell:
            state["load_cell_force"] = force
        return np.array([state[n] for n in names])

    def from_design_state(x0: np.ndarray) -> np.ndarray:
        # The pressure difference split about the blocked-port common mode (P_s + P_T)/2.
        state = dict.fromkeys(names, 0.0)
        state.update(position=x0[0], velocity=x0[1], pressure_A=common + 0.5 * x0[2],
                     pressure_B=common - 0.5 * x0[2], spool=x0[3])
        if extras.load_cell:
            state["load_cell_force"] = static_force(float(x0[0]))
        return np.array([state[n] for n in names])

    scale = {"position": 1e-3, "velocity": 0.1, "pressure_A": 1e7, "pressure_B": 1e7,
             "spool": 0.1, "spool_velocity": 100.0, "maxwell_force": 100.0,
             "load_cell_force": 100.0, "load_cell_rate": 1e5, "damage": 1.0, "fatigue": 1.0}
    bounds = {"position": end_stop, "velocity": 100.0, "pressure_A": 10 * supply,
              "pressure_B": 10 * supply, "spool": 100.0, "spool_velocity": 1e7,
              "maxwell_force": 1e7, "load_cell_force": 1e9, "load_cell_rate": 1e15,
              "damage": 2.0, "fatigue": 1e9}
    noise, quantum = sensor_noise_sigma(rig), measurement_quantisation(rig)
    raw = [0, 1, 1, 2, 3]
    # Raw transducers (position, P_A, P_B, spool, force[, strain]) -> y: the controller
    # gets P_A - P_B; y[4] is the extensometer's strain when the specimen has one.
    matrix = np.array([[1.0, 0, 0, 0, 0], [0, 1, -1, 0, 0], [0, 0, 0, 1, 0], [0, 0, 0, 0, 1]])
    sensor_names: tuple[str, ...] = ("position", "pressure_A", "pressure_B", "spool", "force")
    noise_v, quantum_v = noise[raw], quantum[raw]
    if extras.extensometer:
        e_noise, e_quantum = rig.sensors.strain_noise_m_per_m, rig.sensors.strain_quantum_m_per_m
        matrix = np.block([[matrix, np.zeros((4, 1))], [np.zeros((1, 5)), np.ones((1, 1))]])
        sensor_names += ("strain",)
        noise_v, quantum_v = np.r_[noise_v, e_noise], np.r_[quantum_v, e_quantum]
    return PlantModel(
        name="validation_two_chamber",
        rhs=rhs,
        parameters=params,
        state_names=names,
        state_scale=np.array([scale[n] for n in names]),
        divergence_bounds=np.array([bounds[n] for n in names]),
        parameter_names=TWO_CHAMBER_PARAMETER_NAMES,
        sensors=sensors,
        sensor_names=sensor_names,
        sensor_matrix=matrix,
        # Each chamber has its own transducer of the rig's pressure noise and ADC step
        # (10 V at the rig's supply): the difference has twice the variance of either.
        sensor_noise=noise_v,
        sensor_quantum=quantum_v,
        rest=rest,
        from_design_state=from_design_state,
        load_train=load_train,
    )


def rig_options(rig: Rig, **changes: object) -> TwoChamberOptions:
    """The two-chamber options with every effect the rig describes switched on.

    The rig's frame stiffness (``rig.actuator.frame_stiffness_N_per_m``) in series with
    the specimen, the load cell's dynamics (2 kHz, damping 0.7: a strain-gauge cell and
    its conditioning), and the rig's extensometer at ``y[4]`` if it has one; ``changes``
    override any field (``rig_options(rig, frame_stiffness_N_per_m=None)``: a rigid frame).

    Examples
    --------
    >>> from backstep.rig import paper_rig
    >>> o = rig_options(paper_rig())
    >>> o.frame_stiffness_N_per_m, o.load_cell_natural_frequency_Hz, o.extensometer
    (50000000.0, 2000.0, True)
    """
    values: dict[str, object] = {
        "frame_stiffness_N_per_m": rig.actuator.frame_stiffness_N_per_m,
        "load_cell_natural_frequency_Hz": LOAD_CELL_NATURAL_FREQUENCY_Hz,
        "extensometer": rig.sensors.has_extensometer,
    }
    values.update(changes)
    return TwoChamberOptions(**values)  # type: ignore[arg-type]


#: The load cell with its conditioning when :func:`rig_options` switches it on: a
#: second-order low-pass at 2 kHz (a strain-gauge cell under a grip rings at 3-10 kHz;
#: conditioning amplifiers filter at 1-5 kHz), 0.7 damping.
LOAD_CELL_NATURAL_FREQUENCY_Hz = 2000.0


def validation_plant(rig: Rig, specimen: ValidationSpecimen | None = None,
                     *, variant: Variant = "two-chamber",
                     leakage_m3_per_s_Pa: float | None = None,
                     coulomb_friction_N: float | None = None,
                     options: TwoChamberOptions | None = None) -> PlantModel:
    """The plant designs are judged on (the "truth").

    ``variant="two-chamber"`` (v2, the default): 7 states (x1, x2, P_A, P_B, x_v, the
    valve's first-stage velocity w, F_maxwell) — a double-acting cylinder with
    position-dependent chamber volumes, a critical-centre 4-way valve with a square-root
    orifice per metering edge (supply to chamber, chamber to tank at a tank pressure),
    flow-gain asymmetry, a spool null bias, a second-order valve with a spool velocity
    limit, cross-port leakage, Coulomb and Stribeck friction, the viscoelastic specimen,
    and a transducer per chamber. ``options`` holds its truth values
    (:class:`TwoChamberOptions`). ``variant="load-pressure"``: the first validation
    plant, 6 states (x1, x2, P_L, x_v, x_v', F_maxwell), load-pressure orifice flow.

    Leakage and Coulomb friction default to the rig's values (the paper preset's where
    the rig does not give them). The same arguments give the same object (after the
    defaults are filled in: ``options=None`` is ``TwoChamberOptions()``), so compiled
    rollouts are reused.

    Examples
    --------
    >>> from backstep.rig import paper_rig
    >>> v2 = validation_plant(paper_rig())
    >>> v2.state_names[2:4], v2.sensor_names[1:3]
    (('pressure_A', 'pressure_B'), ('pressure_A', 'pressure_B'))
    >>> validation_plant(paper_rig(), variant="load-pressure").n_states
    6
    """
    if variant not in ("two-chamber", "load-pressure"):
        raise ValueError(f"validation_plant: variant = {variant!r}; expected 'two-chamber' or"
                         f" 'load-pressure'")
    spec = specimen or ValidationSpecimen(backbone=paper_case(1, rig))
    if leakage_m3_per_s_Pa is None:
        leakage_m3_per_s_Pa = rig.actuator.leakage_m3_per_s_Pa
    if leakage_m3_per_s_Pa is None:
        leakage_m3_per_s_Pa = DEFAULT_LEAKAGE_m3_per_s_Pa
    if coulomb_friction_N is None:
        coulomb_friction_N = rig.actuator.coulomb_friction_N
    if coulomb_friction_N is None:
        coulomb_friction_N = DEFAULT_COULOMB_FRICTION_N
    if variant == "load-pressure":
        if options is not None:
            raise ValueError("validation_plant: options (TwoChamberOptions) apply to the"
                             " 'two-chamber' variant only")
        return _load_pressure_plant(rig, spec, float(leakage_m3_per_s_Pa),
                                    float(coulomb_friction_N))
    return _two_chamber_plant(rig, spec, float(leakage_m3_per_s_Pa), float(coulomb_friction_N),
                              options or TwoChamberOptions())
