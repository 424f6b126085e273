"""Plants to simulate: the 4th-order design model, and the validation ("truth") plant.

Designs are tuned on the model and judged on the validation plant, which differs from
it in every way the paper's model reduction and specimen fit leave out:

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
(6, 'maxwell_force')
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from backstep.plant import plant_rhs
from backstep.rig import PARAMETER_NAMES, Rig
from backstep.specimen import SpecimenModel, paper_case

__all__ = ["PlantModel", "ValidationSpecimen", "model_plant", "validation_plant",
           "VALIDATION_PARAMETER_NAMES", "sensor_noise_sigma", "measurement_quantisation"]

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

    def __post_init__(self) -> None:
        n_raw = len(self.sensor_names)
        if self.sensor_matrix.shape != (4, n_raw):
            raise ValueError(f"PlantModel {self.name}: sensor_matrix must be 4 x {n_raw}")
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
    def identifier(self) -> str:
        """The name as a CasADi/C identifier (for the Functions built from the plant)."""
        return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", self.name)).strip("_") or "plant"

    def sensor_function(self) -> ca.Function:
        """(x, p) -> raw transducer readings (``y`` itself when the plant gives none)."""
        if self.sensors is not None:
            return self.sensors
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
    """The true elastomer: static backbone plus viscous and Maxwell (relaxing) branches."""

    backbone: SpecimenModel
    damping_N_s_per_m: float = 100.0
    maxwell_stiffness_N_per_m: float = 5.0e4
    maxwell_time_constant_s: float = 3.0e-3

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
def validation_plant(rig: Rig, specimen: ValidationSpecimen | None = None,
                     *, leakage_m3_per_s_Pa: float | None = None,
                     coulomb_friction_N: float | None = None) -> PlantModel:
    """The higher-fidelity plant: 6 states (x1, x2, P_L, x_v, x_v', F_maxwell).

    Leakage and Coulomb friction default to the rig's values (the paper preset's where
    the rig does not give them).
    """
    spec = specimen or ValidationSpecimen(backbone=paper_case(1, rig))
    if leakage_m3_per_s_Pa is None:
        leakage_m3_per_s_Pa = rig.actuator.leakage_m3_per_s_Pa
    if leakage_m3_per_s_Pa is None:
        leakage_m3_per_s_Pa = DEFAULT_LEAKAGE_m3_per_s_Pa
    if coulomb_friction_N is None:
        coulomb_friction_N = rig.actuator.coulomb_friction_N
    if coulomb_friction_N is None:
        coulomb_friction_N = DEFAULT_COULOMB_FRICTION_N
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
        name="validation",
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
