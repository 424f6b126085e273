"""Control modes: which output the law makes track the reference.

A testing machine runs in three modes (paper, Section 1): displacement, load (force) and
strain control. A :class:`ControlMode` is *structure*: which output ``y = h(x)`` the
backstepping recursion starts from (``z1 = h(x) - y_r``, :mod:`backstep.law`), which
measured channel gives its value, its SI unit, the display units a reference may be
written in, and how many measured entries a design reads (``n_measured``):

============================  ===============================  ===========  =====  ==========
mode                          output h(x)                      channel      unit   n_measured
============================  ===============================  ===========  =====  ==========
``displacement``              piston position x1               y[0]         m      4
``force`` (load cell)         specimen force phi_s(x1)         y[3]         N      4
``force`` (``pressure``)      actuator force A P_L = A x3      A y[1]       N      4
``strain``                    specimen deformation / L_g       y[4]         m/m    5
============================  ===============================  ===========  =====  ==========

The measured vector is always ``y = (position m, load pressure Pa, spool -, load-cell
force N[, extensometer strain m/m])``. ``phi_s`` is the force the specimen and the frame
carry: ``phi(x1)`` for a rigid frame, ``phi(delta(x1))`` with ``k_f (x1 - delta) =
phi(delta)`` when the design model has the frame's compliance (``+frame``,
:class:`backstep.models.DesignModel`). Strain is ``delta(x1) / L_g``: with the frame in the
model it is not the piston position times a gain.

With the design model ``+quasistatic`` (stiff specimens, :func:`backstep.models.mechanical_mode`)
force and strain are derived for the reduced chain P_L -> spool: relative degree 2 for
both (:meth:`ControlMode.chain_drop`), the law reads no position.

Where the output is not a state (load-cell force, strain), the law takes its *value* from
the measurement and its derivatives from the design model, the way force feedback treats
the specimen force (:func:`backstep.law.hydraulic_law`): ``z1`` is then the measured
tracking error, and a specimen model that is off in its value leaves no steady error.

Examples
--------
>>> m = ControlMode.parse("force")
>>> m.name, m.si_unit, m.measured_channel, m.n_measured
('force', 'N', 3, 4)
>>> ControlMode.parse("strain").n_measured
5
>>> ControlMode.parse("force-pressure").relative_degree_drop
2
>>> to_si("strain", 1000.0, "ue")
0.001
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

__all__ = ["ControlMode", "ModeKind", "ForceSensor", "MODES", "UNITS", "DEFAULT_UNITS",
           "to_si", "from_si", "unit_scale"]

ModeKind = Literal["displacement", "force", "strain"]
ForceSensor = Literal["load_cell", "pressure"]
MODES: tuple[str, ...] = ("displacement", "force", "strain")

#: Display units per mode: name -> SI per unit.
UNITS: dict[str, dict[str, float]] = {
    "displacement": {"m": 1.0, "mm": 1e-3, "um": 1e-6},
    "force": {"N": 1.0, "kN": 1e3},
    "strain": {"m/m": 1.0, "%": 1e-2, "ue": 1e-6},
}
#: The unit a report uses when none is asked for.
DEFAULT_UNITS: dict[str, str] = {"displacement": "mm", "force": "N", "strain": "ue"}


def unit_scale(kind: str, unit: str) -> float:
    """SI per ``unit`` for a mode; ValueError naming the mode's units otherwise."""
    if kind not in UNITS:
        raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {kind!r}")
    table = UNITS[kind]
    if unit not in table:
        raise ValueError(f"units: {unit!r} is not a unit of {kind} control; allowed:"
                         f" {', '.join(table)}")
    return table[unit]


def to_si(kind: str, value: float, unit: str) -> float:
    """``value`` in ``unit`` of mode ``kind`` as SI (m, N or m/m)."""
    return float(value) * unit_scale(kind, unit)


def from_si(kind: str, value: float, unit: str) -> float:
    """An SI value of mode ``kind`` in ``unit``."""
    return float(value) / unit_scale(kind, unit)


@dataclass(frozen=True)
class ControlMode:
    """The controlled output (structure only; its numbers come from the rig).

    ``kind`` is ``displacement``, ``force`` or ``strain``; ``force_sensor`` chooses the
    force variant: ``load_cell`` (y = phi_s(x1), relative degree 4, the law divides by the
    stiffness phi_s') or ``pressure`` (y = A P_L, relative degree 2: the mass-spring-damper
    ``M x1'' + b x1' + phi(x1) = F_r`` remains as zero dynamics, stable for phi' > 0).
    """

    kind: ModeKind = "displacement"
    force_sensor: ForceSensor = "load_cell"

    def __post_init__(self) -> None:
        if self.kind not in MODES:
            raise ValueError(f"mode: expected one of {', '.join(MODES)}, got {self.kind!r}")
        if self.force_sensor not in ("load_cell", "pressure"):
            raise ValueError(f"mode.force_sensor: expected 'load_cell' or 'pressure', got"
                             f" {self.force_sensor!r}")
        if self.force_sensor == "pressure" and self.kind != "force":
            raise ValueError(f"mode.force_sensor: 'pressure' is a force-control variant, not"
                             f" one of {self.kind} control")

    @property
    def name(self) -> str:
        """``displacement``, ``force``, ``force-pressure`` or ``strain``."""
        return "force-pressure" if self.force_sensor == "pressure" else self.kind

    @classmethod
    def parse(cls, text: str) -> ControlMode:
        """From a name of :attr:`name` (ValueError listing the allowed ones)."""
        t = str(text).strip().lower().replace("_", "-")
        if t == "force-pressure":
            return cls("force", "pressure")
        if t in MODES:
            return cls(t)  # type: ignore[arg-type]
        raise ValueError(f"mode: expected one of displacement, force, force-pressure, strain,"
                         f" got {text!r}")

    @property
    def si_unit(self) -> str:
        return {"displacement": "m", "force": "N", "strain": "m/m"}[self.kind]

    @property
    def units(self) -> tuple[str, ...]:
        """The display units a reference of this mode may be given in."""
        return tuple(UNITS[self.kind])

    @property
    def default_unit(self) -> str:
        return DEFAULT_UNITS[self.kind]

    @property
    def measured_channel(self) -> int:
        """Index into y of the sensor that measures the output (pressure: y[1] times A)."""
        if self.kind == "force":
            return 1 if self.force_sensor == "pressure" else 3
        return {"displacement": 0, "strain": 4}[self.kind]

    @property
    def sensor(self) -> str:
        """The transducer that measures the output, in words (manifest, reports)."""
        if self.kind == "force":
            return ("chamber pressure transducers (A P_L)" if self.force_sensor == "pressure"
                    else "load cell")
        return {"displacement": "position transducer", "strain": "extensometer"}[self.kind]

    @property
    def n_measured(self) -> int:
        """How many entries of y a design of this mode reads (4, or 5 with the extensometer)."""
        return 5 if self.kind == "strain" else 4

    @property
    def measured_output(self) -> bool:
        """Whether the output is not a plant state, so its value comes from the sensor."""
        return self.kind == "strain" or (self.kind == "force" and self.force_sensor == "load_cell")

    @property
    def relative_degree_drop(self) -> int:
        """States before the chain (zero dynamics): 2 for force from the pressures, else 0."""
        return 2 if self.force_sensor == "pressure" else 0

    def chain_drop(self, quasi_static: bool = False) -> int:
        """States before the chain for a design model with or without ``+quasistatic``.

        The quasi-static chain (:meth:`backstep.models.DesignModel.law_plant`) starts at
        the load pressure for force and strain alike: 2 there, else
        :attr:`relative_degree_drop`.
        """
        return 2 if quasi_static and self.kind != "displacement" else self.relative_degree_drop

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """Rig parameters the output reads beyond the design model's."""
        return ("extensometer_gauge_length_m",) if self.kind == "strain" else ()

    @property
    def identifier(self) -> str:
        return self.name.replace("-", "_")

    def describe(self) -> str:
        return f"{self.name} control ({self.sensor}, {self.si_unit})"

