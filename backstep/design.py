"""The design file (``"schema": "backstep.design/1"``): everything to rebuild and re-run.

SI units throughout. Validated on load: every missing key, wrong type or non-positive
value raises ``ValueError`` naming the file and the field. The schema is documented in
``docs/design-file.md``.

Examples
--------
>>> from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> d = Design(rig, paper_case(1, rig), paper_reference(rig), PAPER_GAINS, PAPER_SCHEDULE,
...            paper_initial_state(rig))
>>> again = design_from_dict(d.to_dict())
>>> again.gains == d.gains and design_hash(again) == design_hash(d)
True
>>> bad = d.to_dict()
>>> bad["gains"]["C3"] = 0
>>> design_from_dict(bad)
Traceback (most recent call last):
...
ValueError: gains.C3: expected a positive number, got 0
"""

from __future__ import annotations

import dataclasses
import datetime as _dt
import hashlib
import json
import math
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from backstep import __version__
from backstep.io import load_json, write_atomic
from backstep.reference import Reference, reference_from_dict
from backstep.rig import Actuator, Fluid, Limits, Rig, Sensors, Servovalve
from backstep.simulation import BacksteppingController, Schedule
from backstep.specimen import SpecimenModel, specimen_from_dict

__all__ = ["Design", "SCHEMA", "load_design", "save_design", "design_hash"]

SCHEMA = "backstep.design/1"

_PLANT_KEYS = {
    "mass_kg": ("actuator", "mass_kg"),
    "damping_N_s_per_m": ("actuator", "damping_N_s_per_m"),
    "area_m2": ("actuator", "area_m2"),
    "total_volume_m3": ("actuator", "total_volume_m3"),
    "bulk_modulus_Pa": ("fluid", "bulk_modulus_Pa"),
    "flow_gain_m3_per_s": ("valve", "flow_gain_m3_per_s"),
    "valve_time_constant_s": ("valve", "time_constant_s"),
    "valve_gain_per_V": ("valve", "amplifier_gain_per_V"),
}
#: Optional plant fields (the validation plant needs them; defaults from the paper rig).
_PLANT_OPTIONAL = {
    "supply_pressure_Pa": ("fluid", "supply_pressure_Pa"),
    "stroke_m": ("actuator", "stroke_m"),
    "valve_natural_frequency_Hz": ("valve", "true_natural_frequency_Hz"),
    "valve_damping_ratio": ("valve", "true_damping_ratio"),
}
_SENSOR_KEYS = ("displacement_V_per_m", "force_V_per_N")
_SENSOR_OPTIONAL = ("displacement_noise_m", "pressure_noise_Pa", "spool_noise", "force_noise_N",
                    "adc_step_V")


@dataclass(frozen=True)
class Design:
    """A complete controller design."""

    rig: Rig
    specimen: SpecimenModel
    reference: Reference
    gains: tuple[float, float, float, float]
    schedule: Schedule
    initial_state: tuple[float, float, float, float]
    force_feedback: bool = False
    delay_samples: int = 0
    simulation_duration_s: float = 0.5
    predicted: dict[str, float] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    tuning: dict[str, Any] = field(default_factory=dict)

    @property
    def controller(self) -> BacksteppingController:
        return BacksteppingController(self.specimen, self.gains, self.schedule,
                                      force_feedback=self.force_feedback,
                                      delay_samples=self.delay_samples)

    def to_dict(self) -> dict[str, Any]:
        r = self.rig
        plant = {}
        for key, (section, attr) in {**_PLANT_KEYS, **_PLANT_OPTIONAL}.items():
            plant[key] = getattr(getattr(r, section), attr)
        sensors = {k: getattr(r.sensors, k) for k in (*_SENSOR_KEYS, *_SENSOR_OPTIONAL)}
        return {
            "schema": SCHEMA,
            "plant": plant,
            "sensors": sensors,
            "specimen": self.specimen.to_dict(),
            "reference": self.reference.to_dict(),
            "sample_rate_Hz": r.limits.sample_rate_Hz,
            "u_max_V": r.limits.u_max_V,
            "initial_state": list(self.initial_state),
            "force_feedback": self.force_feedback,
            "delay_samples": self.delay_samples,
            "gains": {f"C{i + 1}": g for i, g in enumerate(self.gains)},
            "schedule": self.schedule.to_dict(),
            "simulation": {"duration_s": self.simulation_duration_s},
            "predicted": dict(self.predicted),
            "tuning": dict(self.tuning),
            "provenance": dict(self.provenance),
        }


def provenance(argv: list[str] | None = None, inputs: list[Path] | None = None) -> dict[str, Any]:
    hashes = {}
    for p in inputs or []:
        try:
            hashes[str(p)] = hashlib.sha256(Path(p).read_bytes()).hexdigest()
        except OSError:
            continue
    return {
        "toolkit": f"backstep {__version__}",
        "casadi": ca.__version__,
        "numpy": np.__version__,
        "python": sys.version.split()[0],
        "command_line": " ".join(argv if argv is not None else sys.argv),
        "time_utc": _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds"),
        "input_sha256": hashes,
    }


def save_design(design: Design, path: str | Path) -> None:
    """Write atomically (temporary file, then rename)."""
    write_atomic(path, json.dumps(design.to_dict(), indent=2, allow_nan=False) + "\n")


def design_hash(design: Design) -> str:
    """SHA-256 of the design's content (provenance excluded)."""
    d = design.to_dict()
    d.pop("provenance", None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _num(where: str, value: Any, *, positive: bool = False, nonneg: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{where}: expected a finite number, got {value!r}")
    if positive and value <= 0:
        raise ValueError(f"{where}: expected a positive number, got {value!r}")
    if nonneg and value < 0:
        raise ValueError(f"{where}: expected a non-negative number, got {value!r}")
    return float(value)


def _section(data: dict[str, Any], key: str) -> dict[str, Any]:
    if key not in data:
        raise ValueError(f"{key}: missing")
    if not isinstance(data[key], dict):
        raise ValueError(f"{key}: expected an object")
    return data[key]


def design_from_dict(data: dict[str, Any]) -> Design:
    """Validate and build. Raises ValueError('field: what was expected')."""
    from backstep.rig import paper_rig

    if data.get("schema") != SCHEMA:
        raise ValueError(f"schema: expected {SCHEMA!r}, got {data.get('schema')!r}")
    base = paper_rig()
    plant = _section(data, "plant")
    sections: dict[str, dict[str, float]] = {
        "actuator": dataclasses.asdict(base.actuator), "valve": dataclasses.asdict(base.valve),
        "fluid": dataclasses.asdict(base.fluid)}
    for key, (sec, attr) in _PLANT_KEYS.items():
        if key not in plant:
            raise ValueError(f"plant.{key}: missing")
        sections[sec][attr] = _num(f"plant.{key}", plant[key],
                                   positive=key != "damping_N_s_per_m", nonneg=True)
    for key, (sec, attr) in _PLANT_OPTIONAL.items():
        if key in plant:
            sections[sec][attr] = _num(f"plant.{key}", plant[key], positive=True)
    sens_in = _section(data, "sensors")
    sens = dataclasses.asdict(base.sensors)
    for key in _SENSOR_KEYS:
        if key not in sens_in:
            raise ValueError(f"sensors.{key}: missing")
        sens[key] = _num(f"sensors.{key}", sens_in[key], positive=True)
    for key in _SENSOR_OPTIONAL:
        if key in sens_in:
            sens[key] = _num(f"sensors.{key}", sens_in[key], nonneg=True)
    for key in ("sample_rate_Hz", "u_max_V"):
        if key not in data:
            raise ValueError(f"{key}: missing")
    rig = Rig(Actuator(**sections["actuator"]), Servovalve(**sections["valve"]),
              Fluid(**sections["fluid"]), Sensors(**sens),
              Limits(u_max_V=_num("u_max_V", data["u_max_V"], positive=True),
                     sample_rate_Hz=_num("sample_rate_Hz", data["sample_rate_Hz"], positive=True)),
              name="design")
    try:
        specimen = specimen_from_dict(_section(data, "specimen"))
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith("specimen") else f"specimen: {msg}") from None
    try:
        reference = reference_from_dict(_section(data, "reference"))
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith("reference") else f"reference: {msg}") from None
    g = _section(data, "gains")
    gains = []
    for k in ("C1", "C2", "C3", "C4"):
        if k not in g:
            raise ValueError(f"gains.{k}: missing")
        gains.append(_num(f"gains.{k}", g[k], positive=True))
    try:
        schedule = Schedule.from_dict(_section(data, "schedule"))
    except (ValueError, TypeError) as exc:
        raise ValueError(f"schedule: {exc}") from None
    x0 = data.get("initial_state")
    if not isinstance(x0, list) or len(x0) != 4:
        raise ValueError("initial_state: expected a list of 4 numbers (x1..x4, SI)")
    x0v = tuple(_num(f"initial_state[{i}]", v) for i, v in enumerate(x0))
    ff = data.get("force_feedback", False)
    if not isinstance(ff, bool):
        raise ValueError(f"force_feedback: expected true or false, got {ff!r}")
    delay = data.get("delay_samples", 0)
    if delay not in (0, 1) or isinstance(delay, bool):
        raise ValueError(f"delay_samples: expected 0 or 1, got {delay!r}")
    sim = data.get("simulation", {"duration_s": 0.5})
    if not isinstance(sim, dict):
        raise ValueError("simulation: expected an object")
    duration = _num("simulation.duration_s", sim.get("duration_s", 0.5), positive=True)
    return Design(rig=rig, specimen=specimen, reference=reference,
                  gains=tuple(gains),  # type: ignore[arg-type]
                  schedule=schedule, initial_state=x0v,  # type: ignore[arg-type]
                  force_feedback=ff, delay_samples=int(delay), simulation_duration_s=duration,
                  predicted=dict(data.get("predicted", {})),
                  provenance=dict(data.get("provenance", {})),
                  tuning=dict(data.get("tuning", {})))


def load_design(path: str | Path) -> Design:
    """Load and validate a design file. Raises ValueError naming file and field."""
    data = load_json(path)
    try:
        return design_from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
