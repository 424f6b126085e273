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
    "RIG_PARAMETERS",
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


#: Every named rig parameter a model can read: name -> (section, attribute, unit, meaning).
#: Design models, scenarios, identification and the design file address parameters by
#: these names (one place; no positional patching of vectors elsewhere).
RIG_PARAMETERS: dict[str, tuple[str, str, str, str]] = {
    "mass_kg": ("actuator", "mass_kg", "kg", "moving mass M"),
    "damping_N_s_per_m": ("actuator", "damping_N_s_per_m", "N s/m", "viscous damping b"),
    "area_m2": ("actuator", "area_m2", "m^2", "ram area A"),
    "total_volume_m3": ("actuator", "total_volume_m3", "m^3", "total actuator volume V_t"),
    "bulk_modulus_Pa": ("fluid", "bulk_modulus_Pa", "Pa", "effective bulk modulus beta_e"),
    "flow_gain_m3_per_s": ("valve", "flow_gain_m3_per_s", "m^3/s", "no-load flow at full opening K'"),
    "valve_time_constant_s": ("valve", "time_constant_s", "s", "first-order valve time constant tau"),
    "valve_gain_per_V": ("valve", "amplifier_gain_per_V", "1/V", "spool per volt K"),
    "supply_pressure_Pa": ("fluid", "supply_pressure_Pa", "Pa", "supply pressure P_s"),
    "leakage_m3_per_s_Pa": ("actuator", "leakage_m3_per_s_Pa", "m^3/(s Pa)",
                            "cross-piston leakage coefficient C_L"),
    "coulomb_friction_N": ("actuator", "coulomb_friction_N", "N", "Coulomb seal friction F_c"),
    "valve_natural_frequency_Hz": ("valve", "true_natural_frequency_Hz", "Hz",
                                   "second-order valve natural frequency"),
    "valve_damping_ratio": ("valve", "true_damping_ratio", "1", "second-order valve damping"),
    "frame_stiffness_N_per_m": ("actuator", "frame_stiffness_N_per_m", "N/m",
                                "load frame + grips + load cell stiffness k_f, in series with"
                                " the specimen"),
    "extensometer_gauge_length_m": ("sensors", "extensometer_gauge_length_m", "m",
                                    "extensometer gauge length L_g (strain = deformation / L_g)"),
}


#: Plausible ranges (SI) of the named parameters, for any servo-hydraulic test rig from a
#: bench-top actuator to a large frame, with room either side: a value outside is a typo or
#: a unit slip (mm for m, bar for Pa), refused with the range, never simulated.
PLAUSIBLE_RANGES: dict[str, tuple[float, float]] = {
    "mass_kg": (1e-3, 1e5),
    "damping_N_s_per_m": (0.0, 1e9),
    "area_m2": (1e-7, 1.0),
    "total_volume_m3": (1e-9, 1.0),
    "bulk_modulus_Pa": (1e6, 1e11),
    "flow_gain_m3_per_s": (1e-9, 1.0),
    "valve_time_constant_s": (1e-6, 1.0),
    "valve_gain_per_V": (1e-4, 1e3),
    "supply_pressure_Pa": (1e5, 1e9),
    "leakage_m3_per_s_Pa": (0.0, 1e-8),
    "coulomb_friction_N": (0.0, 1e7),
    "valve_natural_frequency_Hz": (1.0, 1e5),
    "valve_damping_ratio": (1e-3, 10.0),
    # A 1 kN bench-top frame with soft grips to a 10 MN frame: 0.1..1e4 MN/m, with room.
    "frame_stiffness_N_per_m": (1e5, 1e11),
    # Clip-on extensometers: 5..100 mm gauge lengths; video extensometers up to a metre.
    "extensometer_gauge_length_m": (1e-3, 1.0),
}


def _positive(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or value <= 0:
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a positive finite number, got {value!r}"
            )


def _non_negative(obj: Any, *names: str) -> None:
    for name in names:
        value = getattr(obj, name)
        if isinstance(value, bool) or not isinstance(value, int | float) \
                or not math.isfinite(value) or value < 0:
            raise ValueError(
                f"{type(obj).__name__}.{name} must be a non-negative finite number, got {value!r}"
            )


def _optional_non_negative(obj: Any, *names: str) -> None:
    for name in names:
        if getattr(obj, name) is not None:
            _non_negative(obj, name)


@dataclass(frozen=True)
class Actuator:
    """Double-acting equal-area cylinder with its moving mass (Eq. 1: M, b, A, V_t).

    ``coulomb_friction_N`` and ``leakage_m3_per_s_Pa`` are None when unknown (a rig file
    that does not give them): the design models that need them are then not available.
    ``frame_stiffness_N_per_m`` (k_f) is the load frame, grips and load cell in series with
    the specimen: the piston position x1 is the frame's deflection plus the specimen's
    deformation, so strain control needs it (None when unknown: no strain design then).
    """

    mass_kg: float
    damping_N_s_per_m: float
    area_m2: float
    total_volume_m3: float
    stroke_m: float
    coulomb_friction_N: float | None = None
    leakage_m3_per_s_Pa: float | None = None
    frame_stiffness_N_per_m: float | None = None

    def __post_init__(self) -> None:
        _positive(self, "mass_kg", "area_m2", "total_volume_m3", "stroke_m")
        _non_negative(self, "damping_N_s_per_m")
        _optional_non_negative(self, "coulomb_friction_N", "leakage_m3_per_s_Pa")
        if self.frame_stiffness_N_per_m is not None:
            _positive(self, "frame_stiffness_N_per_m")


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
    """Sensor calibrations, noise (1 sigma) and ADC quantisation steps.

    The extensometer (measured channel y[4], strain in m/m) is optional: it is given by
    its gauge length ``extensometer_gauge_length_m`` and its range
    ``extensometer_range_m_per_m`` (the strain at 10 V, so +-range is full scale), with
    noise ``strain_noise_m_per_m`` and its own ADC of ``extensometer_adc_bits`` over
    +-range (None: the rig's common ``adc_step_V`` over +-10 V, like the other transducers).
    """

    displacement_V_per_m: float
    force_V_per_N: float
    displacement_noise_m: float = 0.0
    pressure_noise_Pa: float = 0.0
    spool_noise: float = 0.0
    force_noise_N: float = 0.0
    adc_step_V: float = 0.0
    extensometer_gauge_length_m: float | None = None
    extensometer_range_m_per_m: float | None = None
    strain_noise_m_per_m: float = 0.0
    extensometer_adc_bits: int | None = None

    def __post_init__(self) -> None:
        _positive(self, "displacement_V_per_m", "force_V_per_N")
        _non_negative(
            self,
            "displacement_noise_m",
            "pressure_noise_Pa",
            "spool_noise",
            "force_noise_N",
            "adc_step_V",
            "strain_noise_m_per_m",
        )
        for name in ("extensometer_gauge_length_m", "extensometer_range_m_per_m"):
            if getattr(self, name) is not None:
                _positive(self, name)
        if (self.extensometer_gauge_length_m is None) != (self.extensometer_range_m_per_m is None):
            raise ValueError("Sensors.extensometer_range_m_per_m and extensometer_gauge_length_m"
                             " must be given together (an extensometer has both)")
        r = self.extensometer_range_m_per_m
        if r is not None and not 1e-4 <= r <= 1.0:
            raise ValueError(f"Sensors.extensometer_range_m_per_m = {r:g} m/m is outside the"
                             f" plausible range 0.0001..1 m/m (0.01 % to 100 % strain; % for m/m?)")
        bits = self.extensometer_adc_bits
        if bits is not None:
            if isinstance(bits, bool) or not isinstance(bits, int | float) \
                    or not math.isfinite(bits) or bits != int(bits) or not 8 <= bits <= 32:
                raise ValueError(f"Sensors.extensometer_adc_bits must be a whole number of bits"
                                 f" 8..32, got {bits!r}")
            object.__setattr__(self, "extensometer_adc_bits", int(bits))

    @property
    def has_extensometer(self) -> bool:
        """Whether the rig gives an extensometer (gauge length and range)."""
        return self.extensometer_gauge_length_m is not None

    @property
    def strain_quantum_m_per_m(self) -> float:
        """The extensometer's ADC step in m/m (0: no quantisation); ValueError without one."""
        r = self.extensometer_range_m_per_m
        if r is None:
            raise ValueError("sensors: no extensometer (give extensometer_gauge_length_m and"
                             " extensometer_range_m_per_m)")
        if self.extensometer_adc_bits is None:
            return self.adc_step_V * r / 10.0
        return 2.0 * r / 2.0**self.extensometer_adc_bits


@dataclass(frozen=True)
class Limits:
    """Controller input limit and sample rate."""

    u_max_V: float
    sample_rate_Hz: float

    def __post_init__(self) -> None:
        _positive(self, "u_max_V", "sample_rate_Hz")


@dataclass(frozen=True)
class Rig:
    """A complete servo-hydraulic test rig.

    ``standard_errors`` holds, for identified rigs, the 1-sigma standard error of each
    parameter in SI (keys from :data:`RIG_PARAMETERS`); robust tuning and Monte-Carlo
    verification draw their scenarios from it when present. ``notes`` records where
    each value came from. Neither takes part in equality or hashing.
    """

    actuator: Actuator
    valve: Servovalve
    fluid: Fluid
    sensors: Sensors
    limits: Limits
    name: str = "custom"
    notes: dict[str, str] = field(default_factory=dict, compare=False)
    standard_errors: dict[str, float] = field(default_factory=dict, compare=False)

    def __post_init__(self) -> None:
        for key, (lo, hi) in PLAUSIBLE_RANGES.items():
            section, attr, unit, _ = RIG_PARAMETERS[key]
            v = getattr(getattr(self, section), attr)
            if v is not None and not lo <= v <= hi:
                raise ValueError(f"rig.{section}.{attr} = {v:g} {unit} is outside the plausible"
                                 f" range {lo:g}..{hi:g} {unit} (a unit slip?)")
        for key, value in self.standard_errors.items():
            if key not in RIG_PARAMETERS:
                raise ValueError(f"rig.standard_errors: unknown parameter {key!r}; allowed:"
                                 f" {', '.join(RIG_PARAMETERS)}")
            if isinstance(value, bool) or not isinstance(value, int | float) \
                    or not math.isfinite(value) or value < 0:
                raise ValueError(f"rig.standard_errors.{key} must be a non-negative finite"
                                 f" number, got {value!r}")

    def value(self, name: str) -> float | None:
        """The parameter ``name`` (a key of :data:`RIG_PARAMETERS`) in SI, None if unknown."""
        if name not in RIG_PARAMETERS:
            raise ValueError(f"unknown rig parameter {name!r}; allowed: {', '.join(RIG_PARAMETERS)}")
        section, attr = RIG_PARAMETERS[name][:2]
        value = getattr(getattr(self, section), attr)
        return None if value is None else float(value)

    def values(self, names: tuple[str, ...]) -> np.ndarray:
        """Parameters by name, as a vector; ValueError naming the first unknown one."""
        out = []
        for n in names:
            v = self.value(n)
            if v is None:
                raise ValueError(f"rig '{self.name}': {n} ({RIG_PARAMETERS[n][3]}) is not given;"
                                 f" add it to the rig file (or identify it)")
            out.append(v)
        return np.array(out, dtype=float)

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
        """A copy with some parameters (named as in :data:`RIG_PARAMETERS`) changed."""
        unknown = set(changes) - set(RIG_PARAMETERS)
        if unknown:
            raise ValueError(f"unknown plant parameter(s) {sorted(unknown)}; allowed:"
                             f" {', '.join(RIG_PARAMETERS)}")
        by_section: dict[str, dict[str, float]] = {}
        for name, v in changes.items():
            section, attr = RIG_PARAMETERS[name][:2]
            by_section.setdefault(section, {})[attr] = v
        return dataclasses.replace(
            self, **{sec: dataclasses.replace(getattr(self, sec), **kw)
                     for sec, kw in by_section.items()})

    def to_dict(self) -> dict[str, Any]:
        """Sections as a RIG.toml holds them (unknown optional values left out)."""
        def plain(obj: Any) -> dict[str, Any]:
            return {k: v for k, v in dataclasses.asdict(obj).items() if v is not None}

        out: dict[str, Any] = {
            "name": self.name,
            "actuator": plain(self.actuator),
            "valve": plain(self.valve),
            "fluid": plain(self.fluid),
            "sensors": plain(self.sensors),
            "limits": plain(self.limits),
        }
        if self.standard_errors:
            out["standard_errors"] = dict(self.standard_errors)
        return out

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Rig:
        """Build a rig from :meth:`to_dict` output (e.g. a RIG.toml). Raises ValueError."""
        sections = {"actuator": Actuator, "valve": Servovalve, "fluid": Fluid,
                    "sensors": Sensors, "limits": Limits}
        built: dict[str, Any] = {}
        known = set(sections) | {"name", "notes", "standard_errors"}
        unknown = sorted(set(data) - known)
        if unknown:
            raise ValueError(f"rig: {unknown[0]}: unknown section; allowed: {', '.join(sorted(known))}")
        for key, klass in sections.items():
            if key not in data:
                raise ValueError(f"rig: missing section {key!r}")
            if not isinstance(data[key], dict):
                raise ValueError(f"rig: section {key!r} must be a table of values")
            allowed = {f.name for f in dataclasses.fields(klass)}
            extra = set(data[key]) - allowed
            if extra:
                raise ValueError(f"rig: {key}.{sorted(extra)[0]}: unknown field; allowed:"
                                 f" {', '.join(sorted(allowed))}")
            try:
                built[key] = klass(**data[key])
            except TypeError as exc:
                raise ValueError(f"rig: {key}: {exc}") from None
            except ValueError as exc:
                # "Fluid.bulk_modulus_Pa must be ..." -> "fluid.bulk_modulus_Pa must be ..."
                raise ValueError(f"rig: {str(exc).replace(klass.__name__ + '.', key + '.', 1)}"
                                 ) from None
        errors = data.get("standard_errors", {})
        if not isinstance(errors, dict):
            raise ValueError("rig: section 'standard_errors' must be a table of values")
        notes = data.get("notes", {})
        return cls(**built, name=str(data.get("name", "custom")),
                   notes={str(k): str(v) for k, v in notes.items()} if isinstance(notes, dict)
                   else {}, standard_errors=dict(errors))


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
        "coulomb_friction_N": (
            "chosen: 5 N seal friction, 0.6 % of the specimen's 800 N (a low-friction"
            " servo-actuator with hydrostatic bearings)"
        ),
        "leakage_m3_per_s_Pa": (
            "chosen: 2e-13 m^3/(s Pa) across the piston, 4 cm^3/s at 20 MPa (0.5 % of K')"
        ),
        "frame_stiffness_N_per_m": (
            "chosen: 50 MN/m for the frame, grips and load cell in series - a table-top frame"
            " for this 7.5 kN actuator (columns and crosshead ~150 MN/m, wedge grips and a 5 kN"
            " load cell ~100 MN/m each); 5x the 10 MN/m oil column, so a steel bar (300 MN/m)"
            " deforms 1/7 of the piston travel and an elastomer (0.5 MN/m) 99 %; 0.15 mm"
            " deflection at the 7.5 kN capacity"
        ),
        "extensometer": (
            "chosen: a 25 mm clip-on extensometer, +-2 % strain full scale (+-0.5 mm) at 10 V,"
            " 2 ue (0.05 um) noise 1 sigma, its own 16-bit ADC (0.61 ue steps) as"
            " strain-conditioning cards have"
        ),
    }
    return Rig(
        actuator=Actuator(
            mass_kg=5.0,
            damping_N_s_per_m=2500.0,
            area_m2=area,
            total_volume_m3=5.0e-5,
            stroke_m=2.0 * INCH_m,
            coulomb_friction_N=5.0,
            leakage_m3_per_s_Pa=2.0e-13,
            frame_stiffness_N_per_m=50.0e6,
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
            extensometer_gauge_length_m=0.025,
            extensometer_range_m_per_m=0.02,
            strain_noise_m_per_m=2.0e-6,
            extensometer_adc_bits=16,
        ),
        limits=Limits(u_max_V=10.0, sample_rate_Hz=5000.0),
        name="paper",
        notes=notes,
    )
