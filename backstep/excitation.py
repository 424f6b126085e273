"""A safe excitation experiment for identification, and running it on a plant.

The experiment (:func:`design_experiment`) is what a test engineer can run on the rig
without a model of it:

* a **PI position loop** tuned conservatively with :func:`backstep.baseline.tune_pi`
  (10 dB gain margin, 60 degrees phase margin on the rig file's linearised plant, against
  the baseline's 6 dB / 45 degrees): it holds the piston in the safe part of the stroke
  whatever the hydraulics really are;
* a **multisine position reference**, tones from 1 to 40 Hz (log-spaced on a 1 Hz grid,
  amplitudes falling as 1/sqrt(f)) within the middle ``position_fraction`` of the specimen's
  valid range (all of it by default; the stroke bounds it too): slow, large motion with
  velocity reversals (Coulomb friction, damping, the mass through the force balance) and a
  load pressure that follows the specimen;
* a **dither** added to the command, tones from 50 to 400 Hz every 10 Hz with amplitudes
  falling as 1/f (``dither_slope`` -1; displacement then falls as 1/f^2): it excites the
  valve (a natural frequency near 250 Hz) and the oil column (~230 Hz: beta_e/V_t against
  the mass), reverses the motion hundreds of times a second with the low tones carrying
  most of the displacement (Coulomb friction and leakage show in the slow reversals), and
  drives the spool both ways at every instant so that the load pressure swings across a
  sizeable part of the supply pressure with the spool open in both directions - what
  separates P_s from K' in the orifice flow. Measured (``bench/bench_identify.py``, 10 logs
  of 2 s): with amplitudes rising as f instead, F_c came out up to 12.5 % off (C_L 3.1 %),
  with 1/f within 2.1 % (C_L 2.0 %); the other nine parameters within 0.9 % either way.
  The reference takes ``reference_fraction`` of the range and leaves the rest to the dither.

Both multisines use random phases from a fixed seed, the lowest crest factor of
``phase_draws`` draws. The dither's amplitude is set by simulating the experiment on the
rig file's own (nominal) validation plant: the largest scale that keeps |u| below
``max_command_fraction`` of u_max and the position inside that range, aiming at
max |P_L| = ``target_pressure_fraction`` of P_s (on the paper rig the range binds first, at
|P_L| = 17 % of P_s and |u| = 1.1 V).

Examples
--------
>>> from backstep.rig import paper_rig
>>> exp = design_experiment(paper_rig(), ExcitationOptions(duration_s=0.5))
>>> exp.predicted["max_abs_command_V"] < 0.5 * 10.0
True
>>> experiment_from_dict(exp.to_dict()).reference == exp.reference
True
"""

from __future__ import annotations

import dataclasses
import io
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np

from backstep.identification.log import ExperimentLog, check_log
from backstep.models import design_plant
from backstep.plant import PlantModel
from backstep.reference import MultisineReference
from backstep.rig import Rig
from backstep.simulation import PIDController, SimulationOptions, simulate
from backstep.specimen import SpecimenModel, paper_case, specimen_from_dict
from backstep.validation import validation_plant

__all__ = ["EXPERIMENT_SCHEMA", "Multisine", "ExcitationOptions", "Experiment",
           "design_experiment", "run_experiment", "load_experiment", "is_experiment_file",
           "experiment_from_dict", "low_crest_phases", "load_pressure_plant"]

EXPERIMENT_SCHEMA = "backstep.experiment/1"
#: Experiments longer than this are refused (bounded simulation and log size).
MAX_DURATION_s = 60.0


def load_pressure_plant(rig: Rig) -> PlantModel:
    """The load-pressure validation plant: the structure the identified model shares."""
    return validation_plant(rig, variant="load-pressure")


@dataclass(frozen=True)
class Multisine:
    """sum_i a_i sin(2 pi f_i t + phase_i), in V (the dither)."""

    frequencies_Hz: tuple[float, ...]
    amplitudes_V: tuple[float, ...]
    phases_rad: tuple[float, ...]

    def __post_init__(self) -> None:
        for name in ("frequencies_Hz", "amplitudes_V", "phases_rad"):
            try:
                values = tuple(float(v) for v in getattr(self, name))
            except (TypeError, ValueError):
                raise ValueError(f"dither.{name} must be a list of numbers") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"dither.{name} must be finite")
            object.__setattr__(self, name, values)
        n = len(self.frequencies_Hz)
        if n == 0 or len(self.amplitudes_V) != n or len(self.phases_rad) != n:
            raise ValueError("dither: expected >= 1 tone and as many amplitudes and phases as"
                             " frequencies")
        if any(f <= 0 for f in self.frequencies_Hz):
            raise ValueError("dither.frequencies_Hz must be positive")

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        t = np.asarray(t, dtype=float)
        f = np.asarray(self.frequencies_Hz)[:, None]
        a = np.asarray(self.amplitudes_V)[:, None]
        ph = np.asarray(self.phases_rad)[:, None]
        return np.sum(a * np.sin(2 * np.pi * f * t[None, :] + ph), axis=0)

    def scaled(self, factor: float) -> Multisine:
        return Multisine(self.frequencies_Hz, tuple(a * factor for a in self.amplitudes_V),
                         self.phases_rad)

    def to_dict(self) -> dict[str, Any]:
        return {"kind": "multisine", "frequencies_Hz": list(self.frequencies_Hz),
                "amplitudes_V": list(self.amplitudes_V), "phases_rad": list(self.phases_rad)}


def _crest(frequencies: np.ndarray, amplitudes: np.ndarray, phases: np.ndarray,
           t: np.ndarray) -> float:
    y = np.sum(amplitudes[:, None] * np.sin(2 * np.pi * frequencies[:, None] * t + phases[:, None]),
               axis=0)
    return float(np.max(np.abs(y)) / np.sqrt(np.mean(y**2)))


def low_crest_phases(frequencies_Hz: np.ndarray, amplitudes: np.ndarray, seed: int,
                     draws: int = 64) -> tuple[np.ndarray, float]:
    """The random phases (uniform, ``seed``) with the lowest crest factor of ``draws`` draws,
    judged over one common period (1 s for tones on a 1 Hz grid); returns (phases, crest)."""
    f = np.asarray(frequencies_Hz, float)
    a = np.asarray(amplitudes, float)
    t = np.arange(0.0, 1.0, 1.0 / (20 * f.max()))
    rng = np.random.default_rng(seed)
    best: tuple[np.ndarray, float] | None = None
    for _ in range(draws):
        ph = rng.uniform(0.0, 2 * np.pi, f.size)
        c = _crest(f, a, ph, t)
        if best is None or c < best[1]:
            best = (ph, c)
    assert best is not None
    return best


@dataclass(frozen=True)
class ExcitationOptions:
    """How to design the experiment (see the module docstring for the reasons)."""

    duration_s: float = 2.0
    reference_band_Hz: tuple[float, float] = (1.0, 40.0)
    reference_tones: int = 10
    dither_band_Hz: tuple[float, float] = (50.0, 400.0)
    dither_step_Hz: float = 10.0
    dither_slope: float = -1.0
    position_fraction: float = 1.0
    reference_fraction: float = 0.35
    target_pressure_fraction: float = 0.3
    max_command_fraction: float = 0.5
    gain_margin_dB: float = 10.0
    phase_margin_deg: float = 60.0
    seed: int = 0
    phase_draws: int = 64

    def __post_init__(self) -> None:
        def bad(name: str, allowed: str) -> ValueError:
            return ValueError(f"ExcitationOptions.{name} must be {allowed}, got"
                              f" {getattr(self, name)!r}")

        if not (math.isfinite(self.duration_s) and 0.25 <= self.duration_s <= MAX_DURATION_s):
            raise bad("duration_s", f"in [0.25, {MAX_DURATION_s:g}] s")
        for name in ("reference_band_Hz", "dither_band_Hz"):
            lo, hi = getattr(self, name)
            if not (0 < lo < hi and math.isfinite(hi)):
                raise bad(name, "(low, high) with 0 < low < high")
        if not (isinstance(self.reference_tones, int) and 1 <= self.reference_tones <= 50):
            raise bad("reference_tones", "an integer in [1, 50]")
        if not 0 < self.dither_step_Hz <= self.dither_band_Hz[1] - self.dither_band_Hz[0]:
            raise bad("dither_step_Hz", "positive and within the band")
        for name in ("position_fraction", "reference_fraction", "target_pressure_fraction",
                     "max_command_fraction"):
            if not 0 < getattr(self, name) <= 1:
                raise bad(name, "in (0, 1]")
        if not (self.gain_margin_dB > 0 and 0 < self.phase_margin_deg < 90):
            raise bad("gain_margin_dB", "positive (and phase_margin_deg in (0, 90))")
        if not (isinstance(self.phase_draws, int) and 1 <= self.phase_draws <= 10_000):
            raise bad("phase_draws", "an integer in [1, 10000]")


@dataclass(frozen=True)
class Experiment:
    """An excitation experiment: the loop, the reference, the dither, for this rig.

    ``predicted`` holds what the design simulation on the rig's nominal validation plant
    gave (max |u|, position range, max |P_L| / P_s, spool range, power above 150 Hz).
    """

    rig: Rig
    specimen: SpecimenModel
    controller: PIDController
    reference: MultisineReference
    dither: Multisine
    duration_s: float
    margins: dict[str, float] = field(default_factory=dict)
    predicted: dict[str, float] = field(default_factory=dict)
    excites: str = ""

    def samples(self) -> int:
        return int(round(self.duration_s * self.rig.limits.sample_rate_Hz))

    def time_s(self) -> np.ndarray:
        return np.arange(self.samples()) / self.rig.limits.sample_rate_Hz

    def to_dict(self) -> dict[str, Any]:
        c = self.controller
        return {
            "schema": EXPERIMENT_SCHEMA,
            "rig": self.rig.to_dict(),
            "specimen": self.specimen.to_dict(),
            "controller": {"kind": "pi", "kp_V_per_m": float(c.kp_V_per_m),
                           "ki_V_per_m_s": float(c.ki_V_per_m_s), **self.margins},
            "reference": self.reference.to_dict(),
            "dither": self.dither.to_dict(),
            "duration_s": self.duration_s,
            "predicted": dict(self.predicted),
            "excites": self.excites,
        }

    def csv(self) -> str:
        """The profile as CSV: time_s, reference_m, dither_V."""
        t = self.time_s()
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([t, self.reference.evaluate(t)[0], self.dither.evaluate(t)]),
                   fmt="%.10g", delimiter=",", header="time_s,reference_m,dither_V", comments="")
        return buf.getvalue()


EXCITES = (
    "1-40 Hz multisine position reference under a conservative PI loop: large slow motion and"
    " velocity reversals (mass, damping, Coulomb friction through the measured force balance);"
    " 50-400 Hz dither on the command: the valve's natural frequency and damping, the oil"
    " column (beta_e/V_t), and the spool open both ways with |P_L| a sizeable fraction of P_s"
    " (P_s apart from K')")


def _section(data: dict[str, Any], key: str) -> dict[str, Any]:
    if not isinstance(data.get(key), dict):
        raise ValueError(f"{key}: missing or not an object")
    return data[key]


def experiment_from_dict(data: dict[str, Any]) -> Experiment:
    """Validate and build an experiment from :meth:`Experiment.to_dict` output."""
    if data.get("schema") != EXPERIMENT_SCHEMA:
        raise ValueError(f"schema: expected {EXPERIMENT_SCHEMA!r}, got {data.get('schema')!r}")
    try:
        rig = Rig.from_dict(_section(data, "rig"))
    except ValueError as exc:
        raise ValueError(f"rig: {exc}") from None
    specimen = specimen_from_dict(_section(data, "specimen"))
    ctrl = _section(data, "controller")
    if ctrl.get("kind") != "pi":
        raise ValueError(f"controller.kind: expected 'pi', got {ctrl.get('kind')!r}")
    try:
        controller = PIDController(float(ctrl["kp_V_per_m"]), float(ctrl["ki_V_per_m_s"]))
    except KeyError as exc:
        raise ValueError(f"controller.{exc.args[0]}: missing") from None
    except (TypeError, ValueError) as exc:
        raise ValueError(f"controller: {exc}") from None
    ref = _section(data, "reference")
    if ref.get("kind") != "multisine":
        raise ValueError(f"reference.kind: expected 'multisine', got {ref.get('kind')!r}")
    try:
        reference = MultisineReference.from_dict(ref)
    except KeyError as exc:
        raise ValueError(f"reference.{exc.args[0]}: missing") from None
    dith = _section(data, "dither")
    try:
        dither = Multisine(tuple(dith["frequencies_Hz"]), tuple(dith["amplitudes_V"]),
                           tuple(dith["phases_rad"]))
    except KeyError as exc:
        raise ValueError(f"dither.{exc.args[0]}: missing") from None
    except TypeError:
        raise ValueError("dither: frequencies_Hz, amplitudes_V and phases_rad must be lists"
                         ) from None
    duration = data.get("duration_s")
    if isinstance(duration, bool) or not isinstance(duration, int | float) or \
            not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_s):
        raise ValueError(f"duration_s: expected a duration in (0, {MAX_DURATION_s:g}] s, got"
                         f" {duration!r}")
    margins = {k: float(v) for k, v in ctrl.items()
               if k in ("gain_margin_dB", "phase_margin_deg", "crossover_Hz")}
    predicted = data.get("predicted", {})
    return Experiment(rig, specimen, controller, reference, dither, float(duration), margins,
                      dict(predicted) if isinstance(predicted, dict) else {},
                      str(data.get("excites", "")))


def load_experiment(path: str | Path) -> Experiment:
    """Read an experiment file written by ``backstep excite`` (ValueError naming the field)."""
    from backstep.io import load_json

    try:
        return experiment_from_dict(load_json(path))
    except ValueError as exc:
        msg = str(exc)
        raise ValueError(msg if msg.startswith(str(path)) else f"{path}: {msg}") from None


def is_experiment_file(path: str | Path) -> bool:
    """True if ``path`` is a JSON file whose ``schema`` is an experiment's."""
    import json

    p = Path(path)
    if p.suffix.lower() != ".json" or not p.is_file():
        return False
    try:
        data = json.loads(p.read_text())
    except (OSError, ValueError):
        return False
    return isinstance(data, dict) and data.get("schema") == EXPERIMENT_SCHEMA


PlantKind = Literal["validation", "load-pressure", "model"]


def run_experiment(experiment: Experiment, *, rig: Rig | None = None,
                   plant: PlantKind | PlantModel = "validation", noise: bool = True,
                   seed: int = 0, duration_s: float | None = None) -> ExperimentLog:
    """Run the experiment on a plant and return the log the rig's DSP would record.

    ``rig`` is the truth (default: the experiment's own rig); ``plant``: ``"validation"``
    its validation plant (the toolkit's default judge), ``"load-pressure"`` the load-pressure
    validation plant (the identified model's own structure: parameter recovery is measured
    on it), ``"model"`` the design model, or a PlantModel.
    With ``noise`` the sensors add their noise and 12-bit quantisation (``seed``). The log's
    command is the one applied to the valve (PI output plus dither, saturated).

    Raises
    ------
    backstep.simulation.SimulationDiverged
        If the loop leaves the plant's envelope.
    """
    truth = rig or experiment.rig
    duration = experiment.duration_s if duration_s is None else duration_s
    if not (math.isfinite(duration) and 0 < duration <= MAX_DURATION_s):
        raise ValueError(f"duration_s: expected (0, {MAX_DURATION_s:g}] s, got {duration!r}")
    if isinstance(plant, PlantModel):
        model = plant
    elif plant == "validation":
        model = validation_plant(truth)
    elif plant == "load-pressure":
        model = load_pressure_plant(truth)
    elif plant == "model":
        model = design_plant(truth, experiment.specimen)
    else:
        raise ValueError(f"plant must be 'validation', 'load-pressure' or 'model', got {plant!r}")
    fs = truth.limits.sample_rate_Hz
    t = np.arange(int(round(duration * fs))) / fs
    res = simulate(truth, experiment.controller, experiment.reference, plant=model,
                   options=SimulationOptions(duration_s=duration, noise=noise, quantise=noise,
                                             seed=seed, check_feasibility=False),
                   input_offset=experiment.dither.evaluate(t))
    if res.measured is not None:
        y = res.measured
    else:
        y = np.asarray(model.rhs.map(t.size)(res.x, 0, model.parameters)[1])
    return ExperimentLog(res.t, res.u_applied, y[0], y[1], y[2], y[3],
                         source=f"{model.name} plant")


def _summary(log: ExperimentLog, rig: Rig, mid: float, half: float) -> dict[str, float]:
    check = check_log(log, rig)
    spool = log.spool if log.spool is not None else np.zeros(1)
    return {
        "max_abs_command_V": float(np.max(np.abs(log.command_V))),
        "position_min_m": float(log.position_m.min()),
        "position_max_m": float(log.position_m.max()),
        "position_excursion_fraction": float(np.max(np.abs(log.position_m - mid)) / half),
        "max_abs_pressure_fraction": float(np.max(np.abs(log.pressure_Pa)) / rig.supply_pressure_Pa),
        "spool_min": float(spool.min()),
        "spool_max": float(spool.max()),
        "high_band_fraction": check.high_band_fraction,
        "velocity_reversals": float(check.velocity_reversals),
    }


def design_experiment(rig: Rig, options: ExcitationOptions | None = None,
                      specimen: SpecimenModel | None = None) -> Experiment:
    """Design the excitation experiment for ``rig`` (see the module docstring).

    ``specimen`` is what the rig holds (default: the paper's Case 1 curve, the validation
    plant's backbone); its valid range bounds the motion and the PI loop is tuned on it.

    Raises
    ------
    ValueError
        If no PI gains meet the margins, or no dither scale keeps the limits.
    """
    from backstep.baseline import tune_pi

    options = options or ExcitationOptions()
    specimen = specimen or paper_case(1, rig)
    lo, hi = specimen.valid_range_m
    stroke = rig.actuator.stroke_m
    lo, hi = max(lo, -stroke), min(hi, stroke)
    if not lo < hi:
        raise ValueError(f"specimen range {lo:g}..{hi:g} m lies outside the stroke +-{stroke:g} m")
    mid = 0.5 * (lo + hi)
    half = 0.5 * (hi - lo) * options.position_fraction
    tuning = tune_pi(rig, specimen, mid, gain_margin_dB=options.gain_margin_dB,
                     phase_margin_deg=options.phase_margin_deg)
    f_lo, f_hi = options.reference_band_Hz
    f_ref = np.unique(np.round(np.geomspace(f_lo, f_hi, options.reference_tones)))
    a_ref = 1.0 / np.sqrt(f_ref)
    ph_ref, _ = low_crest_phases(f_ref, a_ref, options.seed, options.phase_draws)
    t_period = np.arange(0.0, 1.0, 1.0 / (20 * f_ref.max()))
    shape = np.sum(a_ref[:, None] * np.sin(2 * np.pi * f_ref[:, None] * t_period + ph_ref[:, None]),
                   axis=0)
    a_ref *= options.reference_fraction * half / float(np.max(np.abs(shape)))
    reference = MultisineReference(mid, tuple(f_ref.tolist()), tuple(a_ref.tolist()),
                                   tuple(ph_ref.tolist()))
    d_lo, d_hi = options.dither_band_Hz
    if d_hi >= 0.45 * rig.limits.sample_rate_Hz:
        raise ValueError(f"dither band up to {d_hi:g} Hz: must stay below 0.45 x the sample rate"
                         f" ({rig.limits.sample_rate_Hz:g} Hz)")
    f_d = np.arange(d_lo, d_hi + 1e-9, options.dither_step_Hz)
    a_d = (f_d / d_lo) ** options.dither_slope
    ph_d, _ = low_crest_phases(f_d, a_d, options.seed + 1, options.phase_draws)
    a_d = a_d / float(np.sqrt(np.sum(a_d**2) / 2))  # unit RMS
    unit = Multisine(tuple(f_d.tolist()), tuple(a_d.tolist()), tuple(ph_d.tolist()))
    margins = {"gain_margin_dB": tuning.gain_margin_dB, "phase_margin_deg": tuning.phase_margin_deg,
               "crossover_Hz": tuning.crossover_Hz}
    u_limit = options.max_command_fraction * rig.limits.u_max_V
    scale = 0.05 * rig.limits.u_max_V  # first guess: 0.5 V RMS on a +-10 V amplifier
    best: tuple[float, dict[str, float]] | None = None
    for _ in range(6):
        exp = Experiment(rig, specimen, tuning.controller, reference, unit.scaled(scale),
                         options.duration_s, margins)
        summary = _summary(run_experiment(exp, plant="load-pressure", noise=False), rig, mid,
                           half)
        ok = summary["max_abs_command_V"] <= u_limit and summary["position_excursion_fraction"] <= 1
        if ok and (best is None or scale > best[0]):
            best = (scale, summary)
        # Each limit scales about linearly with the dither: grow to the first one reached.
        growth = min(options.target_pressure_fraction / max(summary["max_abs_pressure_fraction"], 1e-6),
                     u_limit / summary["max_abs_command_V"],
                     1.0 / max(summary["position_excursion_fraction"], 1e-6))
        if ok and abs(growth - 1) < 0.05:
            break
        scale *= float(np.clip(0.97 * growth, 0.3, 3.0))
    if best is None:
        raise ValueError("no dither amplitude keeps |u| below"
                         f" {100 * options.max_command_fraction:g} % of u_max and the motion within"
                         " the specimen's range on this rig")
    scale, summary = best
    return dataclasses.replace(exp, dither=unit.scaled(scale), predicted=summary, excites=EXCITES)
