"""The design file (``"schema": "backstep.design/2"``): everything to rebuild and re-run.

SI units throughout. A design is a rig, a controller (its structure: control mode,
design model,
integral action, force feedback, estimator, delay; and its values: gains named after the
controller's structure, schedule), the reference, the initial state, and what is known
of it: the prediction on the design model and on the validation plant, the stability
margin, a Monte-Carlo verification, the tuning record and the provenance. Validated on
load: every missing key, wrong type or impossible value raises ``ValueError`` naming the
file and the field. Version-1 files (``backstep.design/1``: the paper's law only) still
load. The schema is documented in ``docs/design-file.md``.

Examples
--------
>>> from backstep.controller import BacksteppingController
>>> from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig), PAPER_GAINS, PAPER_SCHEDULE)
>>> d = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
>>> again = design_from_dict(d.to_dict())
>>> again.controller == d.controller and design_hash(again) == design_hash(d)
True
>>> bad = d.to_dict()
>>> bad["controller"]["gains"]["C3"] = 0
>>> design_from_dict(bad)
Traceback (most recent call last):
...
ValueError: controller.gains.C3: expected a positive number, got 0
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
from backstep.controller import BacksteppingController, Schedule
from backstep.controller.backstepping import parse_gains as _gains
from backstep.controller.backstepping import parse_schedule as _schedule
from backstep.fields import boolean as _bool
from backstep.fields import number as _num
from backstep.fields import section as _section
from backstep.io import load_json, write_atomic
from backstep.modes import ControlMode, unit_scale
from backstep.reference import Reference, reference_from_dict
from backstep.rig import RIG_PARAMETERS, Actuator, Fluid, Limits, Rig, Sensors, Servovalve
from backstep.specimen import SpecimenModel, specimen_from_dict

__all__ = ["Design", "SCHEMA", "SCHEMA_V1", "load_design", "save_design", "design_hash",
           "design_from_dict", "provenance"]

SCHEMA = "backstep.design/2"
SCHEMA_V1 = "backstep.design/1"

#: Version-1 plant keys (a subset of RIG_PARAMETERS, plus the stroke).
_V1_PLANT_KEYS = ("mass_kg", "damping_N_s_per_m", "area_m2", "total_volume_m3",
                  "bulk_modulus_Pa", "flow_gain_m3_per_s", "valve_time_constant_s",
                  "valve_gain_per_V")
_V1_PLANT_OPTIONAL = ("supply_pressure_Pa", "valve_natural_frequency_Hz", "valve_damping_ratio")
_SENSOR_KEYS = ("displacement_V_per_m", "force_V_per_N")
_SENSOR_OPTIONAL = ("displacement_noise_m", "pressure_noise_Pa", "spool_noise", "force_noise_N",
                    "adc_step_V")


@dataclass(frozen=True)
class Design:
    """A complete controller design, with what is known of it."""

    rig: Rig
    controller: BacksteppingController
    reference: Reference
    initial_state: tuple[float, float, float, float]
    simulation_duration_s: float = 0.5
    predicted: dict[str, float] = field(default_factory=dict)
    validation: dict[str, Any] = field(default_factory=dict)
    stability: dict[str, Any] = field(default_factory=dict)
    verification: dict[str, Any] = field(default_factory=dict)
    tuning: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    display_unit: str | None = None
    #: Limits and their actions for the station (docs/station.md), as the design file's
    #: ``limits`` list holds them: tables in SI with the unit in each field's name.
    limits: tuple[dict[str, Any], ...] = ()

    def __post_init__(self) -> None:
        if not isinstance(self.rig, Rig):
            raise TypeError(f"rig: expected a Rig, got {type(self.rig).__name__}")
        if not isinstance(self.controller, BacksteppingController):
            raise TypeError(f"controller: expected a BacksteppingController, got"
                            f" {type(self.controller).__name__}")
        if not isinstance(self.reference, Reference):
            raise TypeError(f"reference: expected a Reference, got {type(self.reference).__name__}")
        x0 = tuple(float(v) for v in self.initial_state)
        if len(x0) != 4 or not all(math.isfinite(v) for v in x0):
            raise ValueError(f"initial_state: expected 4 finite numbers (x1..x4, SI), got"
                             f" {self.initial_state!r}")
        object.__setattr__(self, "initial_state", x0)
        self.controller.parameters(self.rig)  # the rig provides what the model needs
        if self.display_unit is not None:
            unit_scale(self.controller.mode.kind, self.display_unit)  # ValueError naming it
        if isinstance(self.limits, dict) or not isinstance(self.limits, list | tuple):
            raise ValueError(f"limits: expected a list of limit tables, got {self.limits!r}")
        object.__setattr__(self, "limits", tuple(dict(v) if isinstance(v, dict) else v
                                                 for v in self.limits))
        if self.limits:
            from backstep.program import design_limits

            design_limits(self)  # ValueError naming limits[k].field

    @property
    def mode(self) -> ControlMode:
        return self.controller.mode

    @property
    def unit(self) -> str:
        """The unit reports show the output in (the design's choice, or the mode's default)."""
        return self.display_unit or self.mode.default_unit

    @property
    def specimen(self) -> SpecimenModel:
        return self.controller.specimen

    @property
    def gains(self) -> tuple[float, ...]:
        assert self.controller.gains is not None
        return self.controller.gains

    @property
    def schedule(self) -> Schedule:
        return self.controller.schedule

    @property
    def force_feedback(self) -> bool:
        return self.controller.force_feedback

    @property
    def delay_samples(self) -> int:
        return self.controller.delay_samples

    def to_dict(self) -> dict[str, Any]:
        c = self.controller
        return {
            "schema": SCHEMA,
            "rig": self.rig.to_dict(),
            "controller": c.to_dict(),
            "specimen": c.specimen.to_dict(),
            "reference": self.reference.to_dict(),
            "initial_state": list(self.initial_state),
            "simulation": {"duration_s": self.simulation_duration_s},
            "predicted": dict(self.predicted),
            "validation": dict(self.validation),
            "stability": dict(self.stability),
            "verification": dict(self.verification),
            "tuning": dict(self.tuning),
            "provenance": dict(self.provenance),
        } | ({} if self.mode == ControlMode() and self.display_unit is None else {
            # Beside displacement control only: earlier files read and hash the same.
            "output": {"mode": self.mode.name, "si_unit": self.mode.si_unit,
                       "sensor": self.mode.sensor, "n_measured": self.mode.n_measured,
                       "display_unit": self.unit}}) | ({"limits": [dict(v) for v in self.limits]}
                                                   if self.limits else {})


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
    """Write atomically (temporary file, then rename).

    Raises
    ------
    TypeError
        ``design`` is not a :class:`Design` or ``path`` is no file name (str or Path).
    """
    if not isinstance(design, Design):
        raise TypeError(f"design: expected a backstep.design.Design, got {type(design).__name__}")
    if isinstance(path, bool) or not isinstance(path, str | Path):
        raise TypeError(f"path: expected a file name (str or Path), got {type(path).__name__}")
    write_atomic(path, json.dumps(design.to_dict(), indent=2, allow_nan=False) + "\n")


def design_hash(design: Design) -> str:
    """SHA-256 of what defines the controller (rig, controller, specimen, reference, x0).

    Predictions, verification, tuning record, provenance and the station's limits are
    excluded: re-verifying a design or setting its interlocks does not change its hash.
    """
    d = design.to_dict()
    for key in ("provenance", "predicted", "validation", "stability", "verification", "tuning",
                "limits"):
        d.pop(key, None)
    return hashlib.sha256(json.dumps(d, sort_keys=True).encode()).hexdigest()


def _rig_v2(data: dict[str, Any]) -> Rig:
    rig_d = _section(data, "rig")
    checked: dict[str, Any] = {"name": str(rig_d.get("name", "design"))}
    for sec in ("actuator", "valve", "fluid", "sensors", "limits"):
        s = dict(_section(rig_d, sec, "rig."))
        for k, v in s.items():
            if v is not None:
                s[k] = _num(f"rig.{sec}.{k}", v)
        checked[sec] = s
    if "standard_errors" in rig_d:
        se = _section(rig_d, "standard_errors", "rig.")
        checked["standard_errors"] = {k: _num(f"rig.standard_errors.{k}", v, nonneg=True)
                                      for k, v in se.items()}
    try:
        return Rig.from_dict(checked)
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith("rig") else f"rig: {msg}") from None


def _rig_v1(data: dict[str, Any]) -> Rig:
    from backstep.rig import paper_rig

    base = paper_rig()
    plant = _section(data, "plant")
    sections: dict[str, dict[str, Any]] = {
        "actuator": dataclasses.asdict(base.actuator), "valve": dataclasses.asdict(base.valve),
        "fluid": dataclasses.asdict(base.fluid)}
    # A v1 design knew nothing of friction and leakage.
    sections["actuator"]["coulomb_friction_N"] = None
    sections["actuator"]["leakage_m3_per_s_Pa"] = None
    for key in _V1_PLANT_KEYS:
        if key not in plant:
            raise ValueError(f"plant.{key}: missing")
        sec, attr = RIG_PARAMETERS[key][:2]
        sections[sec][attr] = _num(f"plant.{key}", plant[key],
                                   positive=key != "damping_N_s_per_m", nonneg=True)
    for key in _V1_PLANT_OPTIONAL:
        if key in plant:
            sec, attr = RIG_PARAMETERS[key][:2]
            sections[sec][attr] = _num(f"plant.{key}", plant[key], positive=True)
    if "stroke_m" in plant:
        sections["actuator"]["stroke_m"] = _num("plant.stroke_m", plant["stroke_m"], positive=True)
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
    return Rig(Actuator(**sections["actuator"]), Servovalve(**sections["valve"]),
               Fluid(**sections["fluid"]), Sensors(**sens),
               Limits(u_max_V=_num("u_max_V", data["u_max_V"], positive=True),
                      sample_rate_Hz=_num("sample_rate_Hz", data["sample_rate_Hz"],
                                          positive=True)),
               name="design")


def _controller_v2(data: dict[str, Any], specimen: SpecimenModel) -> BacksteppingController:
    return BacksteppingController.from_dict(_section(data, "controller"), specimen, "controller")


def _controller_v1(data: dict[str, Any], specimen: SpecimenModel) -> BacksteppingController:
    gains = _gains(_section(data, "gains"), ("C1", "C2", "C3", "C4"), "gains")
    schedule = _schedule(_section(data, "schedule"), 4, "schedule")
    ff = _bool("force_feedback", data.get("force_feedback", False))
    delay = data.get("delay_samples", 0)
    if delay not in (0, 1) or isinstance(delay, bool):
        raise ValueError(f"delay_samples: expected 0 or 1, got {delay!r}")
    return BacksteppingController(specimen, gains, schedule, force_feedback=ff,
                                  delay_samples=int(delay))


def _record(data: dict[str, Any], key: str) -> dict[str, Any]:
    v = data.get(key, {})
    if not isinstance(v, dict):
        raise ValueError(f"{key}: expected an object")
    return dict(v)


def design_from_dict(data: dict[str, Any]) -> Design:
    """Validate and build (v2, or v1 for files written before design models). Raises
    ValueError('field: what was expected')."""
    if not isinstance(data, dict):
        raise ValueError("expected a JSON object")
    schema = data.get("schema")
    if schema not in (SCHEMA, SCHEMA_V1):
        raise ValueError(f"schema: expected {SCHEMA!r} (or {SCHEMA_V1!r}), got {schema!r}")
    rig = _rig_v2(data) if schema == SCHEMA else _rig_v1(data)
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
    controller = (_controller_v2 if schema == SCHEMA else _controller_v1)(data, specimen)
    try:
        controller.parameters(rig)
    except ValueError as exc:
        raise ValueError(f"controller.design_model: {exc}") from None
    x0 = data.get("initial_state")
    if not isinstance(x0, list) or len(x0) != 4:
        raise ValueError("initial_state: expected a list of 4 numbers (x1..x4, SI)")
    x0v = tuple(_num(f"initial_state[{i}]", v) for i, v in enumerate(x0))
    if abs(x0v[0]) > rig.actuator.stroke_m:
        raise ValueError(f"initial_state[0]: position {x0v[0]:.4g} m is outside the stroke"
                         f" (+-{rig.actuator.stroke_m:.4g} m)")
    sim = data.get("simulation", {"duration_s": 0.5})
    if not isinstance(sim, dict):
        raise ValueError("simulation: expected an object")
    duration = _num("simulation.duration_s", sim.get("duration_s", 0.5), positive=True)
    predicted = _record(data, "predicted")
    for k, v in predicted.items():
        if k == "output_unit":  # the SI unit the metrics' *_output entries are in
            if v != controller.mode.si_unit:
                raise ValueError(f"predicted.output_unit: expected {controller.mode.si_unit!r}"
                                 f" (the SI unit of {controller.mode.name} control), got {v!r}")
            continue
        _num(f"predicted.{k}", v)
    display_unit = None
    if "output" in data:
        out = _section(data, "output")
        if out.get("mode", controller.mode.name) != controller.mode.name:
            raise ValueError(f"output.mode: {out.get('mode')!r} disagrees with controller.mode"
                             f" {controller.mode.name!r}")
        display_unit = out.get("display_unit")
        if display_unit is not None:
            try:
                unit_scale(controller.mode.kind, str(display_unit))
            except ValueError as exc:
                raise ValueError(f"output.display_unit: {exc}") from None
            display_unit = str(display_unit)
    limits = data.get("limits", [])
    if not isinstance(limits, list):
        raise ValueError(f"limits: expected a list of limit tables, got {limits!r}")
    return Design(rig=rig, controller=controller, reference=reference,
                  initial_state=x0v,  # type: ignore[arg-type]
                  limits=tuple(limits),
                  simulation_duration_s=duration, predicted=predicted,
                  validation=_record(data, "validation"), stability=_record(data, "stability"),
                  verification=_record(data, "verification"), tuning=_record(data, "tuning"),
                  provenance=_record(data, "provenance"), display_unit=display_unit)


def load_design(path: str | Path) -> Design:
    """Load and validate a design file. Raises ValueError naming file and field."""
    data = load_json(path)
    try:
        return design_from_dict(data)
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
