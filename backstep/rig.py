"""Rig parameters: actuator, servovalve, fluid, sensors and limits (paper Eq. 1 and 5).

Everything is SI inside; the units are in the field names. The paper rig preset
(:func:`paper_rig`) holds what the paper states and, for what it does not state,
values chosen so that the stated numbers are consistent. Each chosen value carries
its reasoning next to it (and in ``docs/models.md``).

Examples
--------
>>> rig = paper_rig()
>>> round(rig.actuator.area_m2 * 1e4, 4)          # 0.56 in^2 in cm^2
3.6129
>>> round(rig.supply_pressure_Pa / 1e6, 2)        # 1,680 lbf over 0.56 in^2
20.68
>>> round(rig.no_load_velocity_m_per_s, 2)
2.34
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np

__all__ = [
    "Actuator",
    "Servovalve",
    "Fluid",
    "Sensors",
    "Limits",
    "Rig",
    "paper_rig",
    "PARAMETER_NAMES",
    "coefficients",
]

INCH_m = 0.0254
LBF_N = 4.4482216152605
GPM_m3_per_s = 3.785411784e-3 / 60.0

#: Order of the plant parameter vector ``p`` used by every symbolic function.
PARAMETER_NAMES: tuple[str, ...] = (
    "mass_kg",
    "damping_N_s_per_m",
    "area_m2",
    "total_volume_m3",
    "bulk_modulus_Pa",
    "flow_gain_m3_per_s",
    "valve_time_constant_s",
    "valve_gain_per_V",
)


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int | float) or not math.isfinite(value) or value <= 0:
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a positive finite number, got {value!r}"
            )


def _non_negative(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if not isinstance(value, int | float) or not math.isfinite(value) or value < 0:
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a non-negative finite number, got {value!r}"
            )


@dataclass(frozen=True)
class Actuator:
    """Double-acting equal-area cylinder with its moving mass (Eq. 1: M, b, A, V_t)."""

    mass_kg: float
    damping_N_s_per_m: float
    area_m2: float
    total_volume_m3: float
    stroke_m: float

    def __post_init__(self) -> None:
        _positive(self, "mass_kg", "area_m2", "total_volume_m3", "stroke_m")
        _non_negative(self, "damping_N_s_per_m")


@dataclass(frozen=True)
class Servovalve:
    """Servovalve reduced to a first-order lag (Eq. 1: K', tau, K).

    The spool position ``x4`` is dimensionless, +-1 at full opening, so
    ``flow_gain_m3_per_s`` is the no-load flow at full opening and ``x4 -> K u``
    in steady state. The second-order fields describe the faster *true* valve used
    only by the validation plant.
    """

    flow_gain_m3_per_s: float
    time_constant_s: float
    amplifier_gain_per_V: float
    true_natural_frequency_Hz: float = 250.0
    true_damping_ratio: float = 0.8

    def __post_init__(self) -> None:
        _positive(
            self,
            "flow_gain_m3_per_s",
            "time_constant_s",
            "amplifier_gain_per_V",
            "true_natural_frequency_Hz",
            "true_damping_ratio",
        )


@dataclass(frozen=True)
class Fluid:
    """Hydraulic fluid and supply (Eq. 1: beta_e)."""

    bulk_modulus_Pa: float
    supply_pressure_Pa: float

    def __post_init__(self) -> None:
        _positive(self, "bulk_modulus_Pa", "supply_pressure_Pa")


@dataclass(frozen=True)
class Sensors:
    """Sensor calibrations, noise (1 sigma) and ADC quantisation steps."""

    displacement_V_per_m: float
    force_V_per_N: float
    displacement_noise_m: float = 0.0
    pressure_noise_Pa: float = 0.0
    spool_noise: float = 0.0
    force_noise_N: float = 0.0
    adc_step_V: float = 0.0

    def __post_init__(self) -> None:
        _positive(self, "displacement_V_per_m", "force_V_per_N")
        _non_negative(
            self,
            "displacement_noise_m",
            "pressure_noise_Pa",
            "spool_noise",
            "force_noise_N",
            "adc_step_V",
        )


@dataclass(frozen=True)
class Limits:
    """Controller input limit and sample rate."""

    u_max_V: float
    sample_rate_Hz: float

    def __post_init__(self) -> None:
        _positive(self, "u_max_V", "sample_rate_Hz")


@dataclass(frozen=True)
class Rig:
    """A complete servo-hydraulic test rig."""

    actuator: Actuator
    valve: Servovalve
    fluid: Fluid
    sensors: Sensors
    limits: Limits
    name: str = "custom"
    notes: dict[str, str] = field(default_factory=dict, compare=False)

    @property
    def supply_pressure_Pa(self) -> float:
        return self.fluid.supply_pressure_Pa

    @property
    def no_load_velocity_m_per_s(self) -> float:
        """Velocity at full valve opening and no load, K'/A."""
        return self.valve.flow_gain_m3_per_s / self.actuator.area_m2

    @property
    def max_force_N(self) -> float:
        return self.fluid.supply_pressure_Pa * self.actuator.area_m2

    @property
    def hydraulic_natural_frequency_Hz(self) -> float:
        """sqrt(4 beta_e A^2 / (V_t M)) / 2 pi, the oil-column resonance with no specimen."""
        a = self.actuator
        k_h = 4.0 * self.fluid.bulk_modulus_Pa * a.area_m2**2 / a.total_volume_m3
        return math.sqrt(k_h / a.mass_kg) / (2.0 * math.pi)

    def parameter_vector(self) -> np.ndarray:
        """Plant parameters in the order of :data:`PARAMETER_NAMES`."""
        return np.array(
            [
                self.actuator.mass_kg,
                self.actuator.damping_N_s_per_m,
                self.actuator.area_m2,
                self.actuator.total_volume_m3,
                self.fluid.bulk_modulus_Pa,
                self.valve.flow_gain_m3_per_s,
                self.valve.time_constant_s,
                self.valve.amplifier_gain_per_V,
            ]
        )

    def with_parameters(self, **changes: float) -> Rig:
        """A copy with some plant parameters (named as in PARAMETER_NAMES) changed."""
        act = {
            "mass_kg": "mass_kg",
            "damping_N_s_per_m": "damping_N_s_per_m",
            "area_m2": "area_m2",
            "total_volume_m3": "total_volume_m3",
        }
        valve = {
            "flow_gain_m3_per_s": "flow_gain_m3_per_s",
            "valve_time_constant_s": "time_constant_s",
            "valve_gain_per_V": "amplifier_gain_per_V",
        }
        a_kw = {act[k]: v for k, v in changes.items() if k in act}
        v_kw = {valve[k]: v for k, v in changes.items() if k in valve}
        f_kw = {"bulk_modulus_Pa": changes["bulk_modulus_Pa"]} if "bulk_modulus_Pa" in changes else {}
        unknown = set(changes) - set(act) - set(valve) - {"bulk_modulus_Pa"}
        if unknown:
            raise ValueError(f"unknown plant parameter(s) {sorted(unknown)}; allowed: {PARAMETER_NAMES}")
        return dataclasses.replace(
            self,
            actuator=dataclasses.replace(self.actuator, **a_kw),
            valve=dataclasses.replace(self.valve, **v_kw),
            fluid=dataclasses.replace(self.fluid, **f_kw),
        )

    def to_dict(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "actuator": dataclasses.asdict(self.actuator),
            "valve": dataclasses.asdict(self.valve),
            "fluid": dataclasses.asdict(self.fluid),
            "sensors": dataclasses.asdict(self.sensors),
            "limits": dataclasses.asdict(self.limits),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Rig:
        """Build a rig from :meth:`to_dict` output (e.g. a RIG.toml). Raises ValueError."""
        try:
            return cls(
                actuator=Actuator(**data["actuator"]),
                valve=Servovalve(**data["valve"]),
                fluid=Fluid(**data["fluid"]),
                sensors=Sensors(**data["sensors"]),
                limits=Limits(**data["limits"]),
                name=str(data.get("name", "custom")),
            )
        except KeyError as exc:
            raise ValueError(f"rig: missing section {exc.args[0]!r}") from None
        except TypeError as exc:
            raise ValueError(f"rig: {exc}") from None


def coefficients(p: Any) -> dict[str, Any]:
    """The derived coefficients a1..a7 of Eq. 5 from a parameter vector ``p``.

    Works on numpy arrays and CasADi symbols alike. (The paper prints
    ``a4 = 4 beta_e Lambda / V_t``; the Lambda is the ram area A.)

    >>> c = coefficients(paper_rig().parameter_vector())
    >>> round(float(c["a6"]), 1)
    981.7
    """
    M, b, A, Vt, beta, Kq, tau, K = (p[i] for i in range(8))
    return {
        "a1": b / M,
        "a2": 1.0 / M,
        "a3": A / M,
        "a4": 4.0 * beta * A / Vt,
        "a5": 4.0 * beta * Kq / Vt,
        "a6": 1.0 / tau,
        "a7": K / tau,
    }


def parameter_symbol() -> ca.SX:
    """A symbolic plant parameter vector named after PARAMETER_NAMES."""
    return ca.vertcat(*[ca.SX.sym(n) for n in PARAMETER_NAMES])


def paper_rig() -> Rig:
    """The rig of the paper (Moog 853-038 actuator, 7.5 gpm valve, 5 kHz DSP).

    Stated by the paper: ram area 0.56 in^2, 7.5 gpm valve, 1,680 lbf maximum force,
    about 2.34 m/s maximum velocity, first-order valve model good to about 100 Hz,
    5 kHz sampling, the 0.8-1.8 V displacement sine. The rest is chosen; see
    ``notes`` for the reasoning of each value.
    """
    area = 0.56 * INCH_m**2
    supply = 1680.0 * LBF_N / area  # 20.7 MPa = 3,000 psi: the max force over the area
    v_max = 2.34
    notes = {
        "area_m2": "stated: 0.56 in^2",
        "supply_pressure_Pa": "max force 1,680 lbf / 0.56 in^2 = 20.7 MPa (3,000 psi)",
        "flow_gain_m3_per_s": (
            "no-load flow at full opening = A * 2.34 m/s = 8.45e-4 m^3/s (13.4 gpm): the 7.5 gpm"
            " rating at 1,000 psi valve drop scaled by sqrt(3,000/1,000)=1.73 gives 13.0 gpm,"
            " consistent with the stated 2.34 m/s"
        ),
        "mass_kg": (
            "chosen: 5 kg moving mass - piston and rod, clevis, upper grip and fixture plate"
        ),
        "damping_N_s_per_m": "chosen: seal friction and leakage as viscous damping, a1 = b/M = 500 1/s",
        "total_volume_m3": (
            "chosen: A times a 2 in stroke (1.84e-5 m^3) plus manifold and hose volume 3.2e-5 m^3"
        ),
        "bulk_modulus_Pa": "chosen: 1.0 GPa, mineral oil (1.5 GPa) derated for hoses and air",
        "hydraulic_natural_frequency": (
            "follows: sqrt(4 beta A^2/(V_t M)) = 230 Hz, well above the 30 Hz test and near the valve"
        ),
        "valve_time_constant_s": (
            "chosen: 2 zeta/omega_n of the true 250 Hz, zeta 0.8 valve = 1.02 ms (first-order"
            " corner 156 Hz), so the first-order model fits to about 100 Hz as the paper says"
        ),
        "valve_gain_per_V": "chosen: +-10 V drives the spool to +-1 (full opening), K = 0.1 /V",
        "displacement_V_per_m": (
            "chosen: 1 V/mm (10 V over a 10 mm laser range): the 0.8-1.8 V sine is 1 mm"
            " peak-to-peak around 1.3 mm"
        ),
        "force_V_per_N": (
            "chosen: 10 V = 1,000 lbf load cell (2.25 mV/N): the specimen curve reaches 1.8 V"
            " = 800 N, an elastomer of ~0.7 MN/m"
        ),
        "u_max_V": "chosen: +-10 V servo amplifier input",
        "sample_rate_Hz": "stated: 5 kHz DSP",
        "noise": (
            "chosen: 1 um laser noise, 20 kPa pressure, 0.2 % spool, 1 N force (1 sigma),"
            " 12-bit ADC over +-10 V (4.9 mV steps)"
        ),
    }
    return Rig(
        actuator=Actuator(
            mass_kg=5.0,
            damping_N_s_per_m=2500.0,
            area_m2=area,
            total_volume_m3=5.0e-5,
            stroke_m=2.0 * INCH_m,
        ),
        valve=Servovalve(
            flow_gain_m3_per_s=area * v_max,
            time_constant_s=2 * 0.8 / (2 * math.pi * 250.0),
            amplifier_gain_per_V=0.1,
            true_natural_frequency_Hz=250.0,
            true_damping_ratio=0.8,
        ),
        fluid=Fluid(bulk_modulus_Pa=1.0e9, supply_pressure_Pa=supply),
        sensors=Sensors(
            displacement_V_per_m=1000.0,
            force_V_per_N=10.0 / (1000.0 * LBF_N),
            displacement_noise_m=1.0e-6,
            pressure_noise_Pa=2.0e4,
            spool_noise=2.0e-3,
            force_noise_N=1.0,
            adc_step_V=20.0 / 4096,
        ),
        limits=Limits(u_max_V=10.0, sample_rate_Hz=5000.0),
        name="paper",
        notes=notes,
    )
