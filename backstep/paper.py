"""Reproduce the paper's experimental comparison on the validation plants.

The 30 Hz, 0.8-1.8 V sine with C = (900, 1000, 1000, 1000): Case 1, Case 2, Case 3,
Case 1 with force feedback, and a PI loop tuned with python-control, each on both
validation plants with sensor noise and quantisation (seed 0): the two-chamber plant
(v2, the default judge) and the load-pressure plant (the first one, kept for the paper
table as it stood). The same runs on the design model (no noise) separate what the
sampled-data law itself leaves from what the unmodelled dynamics add. Also, on each
plant: the two reduction-schedule variants, and the cost of the velocity observer
against ideal full-state feedback.

Then "beyond the paper" (:data:`BEYOND_STEPS`): the same test with the richer design
models of :mod:`backstep.models`, one piece added per row (orifice flow; leakage and
Coulomb friction; integral action; the spool estimate), the paper's gains throughout,
mean over :data:`BEYOND_SEEDS` noise seeds on both plants; and, when a ``tuner`` is
given, the best structure with robust-tuned gains.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backstep.baseline import PITuning, tune_pi
from backstep.controller import EstimatorKind
from backstep.models import DesignModel, design_plant
from backstep.plant import PlantModel
from backstep.reference import Reference, SineReference
from backstep.rig import Rig, paper_rig
from backstep.simulation import (
    BacksteppingController,
    Schedule,
    SimulationDiverged,
    SimulationOptions,
    SimulationResult,
    rest_state,
    simulate,
)
from backstep.specimen import SpecimenModel, paper_case
from backstep.validation import ValidationSpecimen, Variant, validation_plant

__all__ = ["PAPER_RESULTS_V", "PAPER_GAINS", "PAPER_PLANTS", "paper_reference", "PaperRun",
           "reproduce", "BeyondStep", "BEYOND_STEPS", "BEST_STRUCTURE", "BEYOND_SEEDS", "Tuner",
           "beyond_the_paper", "force_control", "FORCE_SEEDS"]

PAPER_GAINS = (900.0, 1000.0, 1000.0, 1000.0)
#: The paper's steady-state tracking errors (Figures 5-8), +-V.
PAPER_RESULTS_V = {"Case 1": 0.05, "Case 2": 0.1, "Case 3": 0.24, "Case 1 + force feedback": 0.008}
#: The reduction schedule of the reproduction (the paper gives none of its values).
PAPER_SCHEDULE = Schedule(rho0=(0.3, 0.3, 0.3, 0.3), duration_s=0.03, shape="smoothstep",
                          applies_to="all")


#: The validation plants of the reproduction: key -> (variant, how the tables name it).
PAPER_PLANTS: dict[str, tuple[Variant, str]] = {
    "validation_load_pressure": ("load-pressure", "load-pressure plant"),
    "validation_two_chamber": ("two-chamber", "two-chamber plant (v2)"),
}


@dataclass(frozen=True)
class BeyondStep:
    """One row of the "beyond the paper" table: a controller structure (values apart)."""

    label: str
    model: str
    integral: bool
    estimator: EstimatorKind

    def controller(self, specimen: SpecimenModel, gains: tuple[float, ...] | None = None,
                   schedule: Schedule = PAPER_SCHEDULE) -> BacksteppingController:
        """With the paper's gains (C0 = ``DEFAULT_C0`` first with integral action)."""
        return BacksteppingController(specimen, gains, schedule, model=DesignModel.parse(self.model),
                                      integral=self.integral, estimator=self.estimator)


#: Each row adds one piece to the row above; the paper's gains throughout.
BEYOND_STEPS = (
    BeyondStep("the paper's law (Eq. 5)", "paper", False, "observer"),
    BeyondStep("+ orifice flow (P_s)", "orifice", False, "observer"),
    BeyondStep("+ leakage and Coulomb friction", "orifice+leakage+friction", False, "observer"),
    BeyondStep("+ integral action (C0 = 300)", "orifice+leakage+friction", True, "observer"),
    BeyondStep("+ spool estimate", "orifice+leakage+friction", True, "spool"),
)
#: The structure of the tuned row: the last step (``bench/bench_design_models.py`` measures
#: every structure; this one is within the seeds' spread of the best on both plants).
BEST_STRUCTURE = BEYOND_STEPS[-1]
#: Noise seeds of the "beyond the paper" table (0..n-1).
BEYOND_SEEDS = 5
#: ``tuner(rig, controller, reference, initial_state) -> tuned controller`` for the tuned
#: row (e.g. ``tuning.tune`` with the robust scenarios; ``backstep`` does not import
#: ``tuning``). A ``RuntimeError`` or ``ValueError`` it raises is reported as a failed tune.
Tuner = Callable[[Rig, BacksteppingController, Reference, tuple[float, ...]],
                 BacksteppingController]


def paper_reference(rig: Rig) -> SineReference:
    sd = rig.sensors.displacement_V_per_m
    return SineReference(frequency_Hz=30.0, low_m=0.8 / sd, high_m=1.8 / sd)


def paper_initial_state(rig: Rig) -> tuple[float, float, float, float]:
    """At rest at the sine's low level (0.8 V), the pressure holding the specimen."""
    return rest_state(rig, paper_case(1, rig), 0.8 / rig.sensors.displacement_V_per_m)


@dataclass(frozen=True)
class PaperRun:
    label: str
    paper_V: float | None
    validation: SimulationResult | None
    model: SimulationResult | None
    note: str = ""

    def row(self) -> dict[str, Any]:
        def peak(r: SimulationResult | None) -> float | None:
            return None if r is None else r.metrics.steady_state_peak_error_V

        v = self.validation
        return {
            "case": self.label,
            "paper_V": self.paper_V,
            "ours_validation_V": peak(v),
            "ours_model_V": peak(self.model),
            "rms_validation_V": None if v is None else v.metrics.rms_error_V,
            "max_abs_u_V": None if v is None else v.metrics.max_abs_u_V,
            "saturated_fraction": None if v is None else v.metrics.saturated_fraction,
            "note": self.note,
        }


def _run(rig: Rig, ctrl: Any, plant: Any, noisy: bool, duration_s: float) -> SimulationResult:
    opts = SimulationOptions(duration_s=duration_s, noise=noisy, quantise=noisy, seed=0,
                             initial_state=paper_initial_state(rig))
    return simulate(rig, ctrl, paper_reference(rig), plant=plant, options=opts)


def _try(label: str, fn: Callable[..., SimulationResult], *args: Any
         ) -> tuple[SimulationResult | None, str]:
    try:
        return fn(*args), ""
    except SimulationDiverged as exc:
        return None, f"{label} diverged: {exc}"


def _plant_runs(rig: Rig, vplant: PlantModel, configs: list[tuple[str, SpecimenModel, bool]],
                model_runs: dict[str, tuple[SimulationResult | None, str]], pi: PITuning,
                duration_s: float) -> dict[str, Any]:
    """The paper's table, the schedule variants and the velocity estimate on one plant."""
    case1 = paper_case(1, rig)
    runs: list[PaperRun] = []
    for label, spec, ff in configs:
        ctrl = BacksteppingController(spec, PAPER_GAINS, PAPER_SCHEDULE, force_feedback=ff)
        v, note = _try(label, _run, rig, ctrl, vplant, True, duration_s)
        m, note_m = model_runs[label]
        runs.append(PaperRun(label, PAPER_RESULTS_V[label], v, m, note or note_m))
    v, note = _try("PI", _run, rig, pi.controller, vplant, True, duration_s)
    m, _ = model_runs["PI"]
    runs.append(PaperRun(
        f"PI baseline (kp {pi.controller.kp_V_per_m:.0f} V/m, ki {pi.controller.ki_V_per_m_s:.3g}"
        f" V/(m s))", None, v, m,
        note or f"GM {pi.gain_margin_dB:.1f} dB, PM {pi.phase_margin_deg:.0f} deg, crossover"
                f" {pi.crossover_Hz:.0f} Hz on the linearised model"))
    schedule_runs = []
    for label, sch in [
        ("no schedule", Schedule()),
        ("applies_to=all (rho C in the whole law)", PAPER_SCHEDULE),
        ("applies_to=feedback (paper's literal scheme)",
         Schedule(PAPER_SCHEDULE.rho0, PAPER_SCHEDULE.duration_s, PAPER_SCHEDULE.shape, "feedback")),
    ]:
        ctrl = BacksteppingController(case1, PAPER_GAINS, sch)
        res, note = _try(label, _run, rig, ctrl, vplant, True, duration_s)
        schedule_runs.append((label, res, note))
    observer_runs = []
    velocities: list[tuple[str, EstimatorKind]] = [
        ("observer (measured signals only)", "observer"), ("true velocity (ideal)", "true")]
    for label, vel in velocities:
        ctrl = BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE, estimator=vel)
        res, note = _try(label, _run, rig, ctrl, vplant, True, duration_s)
        observer_runs.append((label, res, note))
    return {"runs": runs, "schedule": schedule_runs, "observer": observer_runs}


def _beyond_row(label: str, ctrl: BacksteppingController | None, results: list[SimulationResult],
                diverged: int, prediction: SimulationResult | None, note: str = "") -> dict[str, Any]:
    row: dict[str, Any] = {"design": label, "note": note, "diverged": diverged,
                           "seeds": len(results) + diverged}
    if ctrl is not None:
        row.update(structure=ctrl.describe(), gains=ctrl.gain_vector().tolist(),
                   gain_names=list(ctrl.structure.gain_names), schedule=ctrl.schedule.to_dict())
    row["design_model_V"] = None if prediction is None else \
        prediction.metrics.steady_state_peak_error_V
    if not results or diverged:
        row["peak_V"] = None
        return row
    m = [r.metrics for r in results]
    peaks = np.array([x.steady_state_peak_error_V for x in m])
    row.update(peak_V=float(peaks.mean()), peak_std_V=float(peaks.std()),
               peaks_V=peaks.tolist(),
               static_offset_V=float(np.mean([x.static_offset_V for x in m])),
               rms_V=float(np.mean([x.rms_error_V for x in m])),
               max_abs_u_V=float(max(x.max_abs_u_V for x in m)),
               saturated_fraction=float(np.mean([x.saturated_fraction for x in m])))
    return row


def _seeded_runs(rig: Rig, ctrl: BacksteppingController, plant: PlantModel, seeds: int,
                 duration_s: float) -> tuple[list[SimulationResult], int]:
    results, diverged = [], 0
    for seed in range(seeds):
        opts = SimulationOptions(duration_s=duration_s, noise=True, quantise=True, seed=seed,
                                 initial_state=paper_initial_state(rig))
        try:
            results.append(simulate(rig, ctrl, paper_reference(rig), plant=plant, options=opts))
        except SimulationDiverged:
            diverged += 1
    return results, diverged


def beyond_the_paper(rig: Rig, plants: dict[str, PlantModel], *, seeds: int = BEYOND_SEEDS,
                     duration_s: float = 0.5, tuner: Tuner | None = None,
                     progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """The "beyond the paper" rows (:data:`BEYOND_STEPS`) on each plant, mean over seeds.

    Each row: mean (and standard deviation) of the steady-state peak error, the static
    offset, RMS, max |u| and the saturated fraction over seeds 0..``seeds``-1, the ratio
    of the paper's law's peak error to the row's on the same plant, and the prediction
    (the design's own model, no noise). With ``tuner``, a last row: :data:`BEST_STRUCTURE`
    with the gains it returns (a failed tune is a row that says so).
    """
    say = progress or (lambda _msg: None)
    case1 = paper_case(1, rig)
    designs: list[tuple[str, BacksteppingController | None, str]] = [
        (step.label, step.controller(case1), "") for step in BEYOND_STEPS]
    if tuner is not None:
        label = (f"{BEST_STRUCTURE.model}, {'integral, ' if BEST_STRUCTURE.integral else ''}"
                 f"{BEST_STRUCTURE.estimator} estimate: robust-tuned gains")
        t0 = time.perf_counter()
        say("  tuning the best structure (robust scenarios)")
        try:
            tuned = tuner(rig, BEST_STRUCTURE.controller(case1), paper_reference(rig),
                          paper_initial_state(rig))
            designs.append((label, tuned, f"tuned in {time.perf_counter() - t0:.0f} s"))
        except (RuntimeError, ValueError) as exc:
            designs.append((label, None, f"tune failed after {time.perf_counter() - t0:.0f} s:"
                                         f" {str(exc).splitlines()[0]}"))
    predictions: list[SimulationResult | None] = []
    for _, ctrl, _ in designs:
        if ctrl is None:
            predictions.append(None)
            continue
        opts = SimulationOptions(duration_s=duration_s, initial_state=paper_initial_state(rig))
        try:
            predictions.append(simulate(rig, ctrl, paper_reference(rig), options=opts))
        except SimulationDiverged:
            predictions.append(None)
    out: dict[str, list[dict[str, Any]]] = {}
    for key, plant in plants.items():
        rows = []
        for (label, ctrl, note), pred in zip(designs, predictions, strict=True):
            results, diverged = ([], 0) if ctrl is None else _seeded_runs(rig, ctrl, plant, seeds,
                                                                          duration_s)
            rows.append(_beyond_row(label, ctrl, results, diverged, pred, note))
        base = rows[0]["peak_V"]
        for r in rows:
            r["ratio"] = None if base is None or not r["peak_V"] else base / r["peak_V"]
        out[key] = rows
    return {"seeds": list(range(seeds)), "gains": "paper's (C0 = 300 with integral action)",
            "steps": [{"label": s.label, "model": s.model, "integral": s.integral,
                       "estimator": s.estimator} for s in BEYOND_STEPS],
            "tuned_row": tuner is not None, "plants": out}


#: Noise seeds of the force-control tables (0..n-1).
FORCE_SEEDS = 2


def _force_peak(rig: Rig, ctrl: Any, entry: Any, plant: PlantModel, ref: SineReference,
                frame: float | None, duration_s: float, seed: int) -> dict[str, float]:
    """One force-control run from rest on the reference: the true load-train force's peak
    and RMS error over the final 5 periods (% of the reference's range), max |u|."""
    F0 = float(ref.evaluate(np.array([0.0]))[0, 0])
    x1 = entry.deformation_at(F0) + (F0 / frame if frame else 0.0)
    opts = SimulationOptions(duration_s=duration_s, noise=True, quantise=True, seed=seed,
                             initial_state=(x1, 0.0, F0 / rig.actuator.area_m2, 0.0))
    res = simulate(rig, ctrl, ref, plant=plant, options=opts)
    assert plant.load_train is not None
    force = np.asarray(plant.load_train.map(res.t.size)(res.x, plant.parameters)[0]).ravel()
    sel = res.t >= duration_s - 5 / ref.frequency_Hz - 1e-12
    err = force[sel] - res.reference[0, sel]
    return {"peak_pct": 100 * float(np.max(np.abs(err))) / ref.span_m,
            "rms_pct": 100 * float(np.sqrt(np.mean(err**2))) / ref.span_m,
            "max_abs_u_V": float(np.max(np.abs(res.u_cmd)))}


def _force_rows(rig: Rig, entry: Any, ref: SineReference, force_N: float, variant: str,
                seeds: int, duration_s: float, tuner: Tuner | None,
                say: Callable[[str], None]) -> list[dict[str, Any]]:
    """PIDF (tuned at ``force_N``) and backstepping (``variant``, the mode's default model
    for the specimen, integral action, spool estimate; default gains, and tuned with
    ``tuner``) on the rig's validation plant (its frame and load cell, noise and
    quantisation)."""
    from backstep.baseline import tune_pidf
    from backstep.modes import ControlMode
    from backstep.validation import rig_options

    opts = rig_options(rig, extensometer=False)
    frame = opts.frame_stiffness_N_per_m
    plant = validation_plant(rig, entry.truth, options=opts)
    pidf = tune_pidf(rig, entry.design, force_N, frame_stiffness_N_per_m=frame).controller
    mode = ControlMode.parse(variant)
    model = DesignModel.richest(rig, mode, entry.design)
    bs = BacksteppingController(entry.design, mode=mode, integral=True, estimator="spool",
                                model=model)
    designs: list[tuple[str, Any, str]] = [
        ("PIDF + feed-forward + Delta-P (python-control, tuned)", pidf, ""),
        (f"backstepping {variant}, {model.name}, integral, spool: default gains", bs, "")]
    if tuner is not None:
        t0 = time.perf_counter()
        F0 = float(ref.evaluate(np.array([0.0]))[0, 0])
        x0 = (entry.deformation_at(F0) + (F0 / frame if frame else 0.0), 0.0,
              F0 / rig.actuator.area_m2, 0.0)
        label = f"backstepping {variant}, {model.name}, integral, spool: robust-tuned gains"
        try:
            designs.append((label, tuner(rig, bs, ref, x0),
                            f"tuned in {time.perf_counter() - t0:.0f} s"))
        except (RuntimeError, ValueError) as exc:
            designs.append((label, None, f"tune failed after {time.perf_counter() - t0:.0f} s:"
                                         f" {str(exc).splitlines()[0]}"))
    rows: list[dict[str, Any]] = []
    for label, ctrl, note in designs:
        row: dict[str, Any] = {"specimen": entry.name, "design": label, "note": note,
                               "peak_pct": None}
        if ctrl is not None:
            try:
                runs = [_force_peak(rig, ctrl, entry, plant, ref, frame, duration_s, k)
                        for k in range(seeds)]
                row.update({k: float(np.mean([r[k] for r in runs])) for k in runs[0]})
                row["peak_std_pct"] = float(np.std([r["peak_pct"] for r in runs]))
                row["max_abs_u_V"] = float(np.max([r["max_abs_u_V"] for r in runs]))
            except SimulationDiverged as exc:
                row["note"] = (note + "; " if note else "") + f"diverged: {str(exc)[:60]}"
        rows.append(row)
        say(f"  force control, {entry.name}: {label}: "
            + ("diverged" if row["peak_pct"] is None else f"{row['peak_pct']:.3g} % of range"))
    base = rows[0]["peak_pct"]
    for r in rows:
        r["ratio_to_pidf"] = None if base is None or not r["peak_pct"] else base / r["peak_pct"]
    return rows


def force_control(rig: Rig, *, seeds: int = FORCE_SEEDS, tuner: Tuner | None = None,
                  progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Force control beyond the paper: Case 1 at 30 Hz in force units, and the stiffness
    sweep (issue 18): the PIDF a lab uses against backstepping, on the rig's validation plant.

    ``case1``: the paper's Case 1 specimen, 30 Hz sine 100-800 N (the paper's test in
    force units), load-cell force law. ``sweep``: 10 Hz at 10-90 % of the rig's force
    capacity on the elastomer pad, the aluminium coupon and the steel bar
    (:func:`backstep.specimens.specimen_set`), the load-cell force law on the mode's default
    model for each specimen (:meth:`backstep.models.DesignModel.richest`: the full chain for
    the pad, the quasi-static chain P_L -> spool for the coupon and the bar, whose
    piston-specimen mode is too fast for the sample rate; ``bench/bench_modes.py``). Peak
    error of the true load-train
    force over the final 5 periods, % of the range, mean over seeds 0..``seeds``-1; the
    robust-tuned rows only with ``tuner``.
    """
    from backstep.specimens import specimen_set

    say = progress or (lambda _msg: None)
    entries = specimen_set(rig)
    cap = rig.max_force_N
    case1 = _force_rows(rig, entries["paper_case1"], SineReference(30.0, 100.0, 800.0), 450.0,
                        "force", seeds, 0.5, tuner, say)
    sweep: list[dict[str, Any]] = []
    for name in ("elastomer_pad", "aluminium_coupon", "steel_bar"):
        sweep += _force_rows(rig, entries[name], SineReference(10.0, 0.1 * cap, 0.9 * cap),
                             0.5 * cap, "force", seeds, 1.0, tuner, say)
    return {"seeds": list(range(seeds)), "tuned_rows": tuner is not None,
            "capacity_N": cap, "case1": case1, "sweep": sweep}


def reproduce(out_dir: Path, *, duration_s: float = 0.5,
              progress: Callable[[str], None] | None = None,
              beyond_seeds: int = BEYOND_SEEDS, tuner: Tuner | None = None) -> dict[str, Any]:
    """Run everything, write ``results.md``, ``results.json`` and the figures to ``out_dir``.

    ``results.json`` holds, under ``plants``, the paper's table, the schedule variants and
    the velocity-estimation runs on each validation plant (:data:`PAPER_PLANTS`); the
    top-level ``results``, ``schedule_variants`` and ``velocity_estimation`` repeat those
    of the default judge (``judge``, the two-chamber plant). ``beyond`` holds the "beyond
    the paper" table (:func:`beyond_the_paper`, ``beyond_seeds`` seeds; the tuned row
    only with a ``tuner``).
    """
    from backstep import plots

    say = progress or (lambda _msg: None)
    t_start = time.perf_counter()
    rig = paper_rig()
    truth = ValidationSpecimen(backbone=paper_case(1, rig))
    cases = {1: paper_case(1, rig), 2: paper_case(2, rig), 3: paper_case(3, rig)}
    configs = [
        ("Case 1", cases[1], False),
        ("Case 2", cases[2], False),
        ("Case 3", cases[3], False),
        ("Case 1 + force feedback", cases[1], True),
    ]
    steps = len(PAPER_PLANTS) + 4
    say(f"[1/{steps}] the design model (Case 1, 2, 3, force feedback) and the PI baseline")
    model_runs: dict[str, tuple[SimulationResult | None, str]] = {}
    for label, spec, ff in configs:
        ctrl = BacksteppingController(spec, PAPER_GAINS, PAPER_SCHEDULE, force_feedback=ff)
        model_runs[label] = _try(label, _run, rig, ctrl, design_plant(rig, cases[1]), False, duration_s)
    pi = tune_pi(rig, cases[1], 1.3 / rig.sensors.displacement_V_per_m)
    model_runs["PI"] = _try("PI", _run, rig, pi.controller, design_plant(rig, cases[1]), False,
                            duration_s)
    per_plant: dict[str, dict[str, Any]] = {}
    for k, (key, (variant, title)) in enumerate(PAPER_PLANTS.items(), start=2):
        say(f"[{k}/{steps}] {title}: the paper's table, schedule variants, velocity estimate")
        per_plant[key] = _plant_runs(rig, validation_plant(rig, truth, variant=variant), configs,
                                     model_runs, pi, duration_s)

    say(f"[{steps - 2}/{steps}] beyond the paper: richer design models, {beyond_seeds} seeds")
    beyond = beyond_the_paper(
        rig, {key: validation_plant(rig, truth, variant=variant)
              for key, (variant, _) in PAPER_PLANTS.items()},
        seeds=beyond_seeds, duration_s=duration_s, tuner=tuner, progress=say)
    say("  force control: Case 1 at 30 Hz in newtons and the stiffness sweep (PIDF, backstepping)")
    # Default gains only in the main job: a robust force tune per specimen costs minutes of gcc
    # on a first run (tuned rows: force_control(rig, tuner=...)).
    force = force_control(rig, progress=say)

    say(f"[{steps - 1}/{steps}] figures")
    out_dir.mkdir(parents=True, exist_ok=True)
    data = truth.cyclic_test(0.75 / rig.sensors.displacement_V_per_m,
                             1.85 / rig.sensors.displacement_V_per_m, 1.0)
    for k, name in ((1, "Case 1: 4th-order polynomial (Eq. 2)"),
                    (2, "Case 2: three lines (Eq. 3)"), (3, "Case 3: one line (Eq. 4)")):
        plots.save_figure(plots.fit_figure(rig, {f"Case {k}": cases[k]}, data, name),
                          out_dir / f"fig{k + 1}_case{k}_fit.png")
    plots.save_figure(plots.fit_figure(rig, {f"Case {k}": cases[k] for k in (1, 2, 3)}, data,
                                       "The three fits and their derivatives"),
                      out_dir / "fig_fits_derivatives.png")
    judge, other = "validation_two_chamber", "validation_load_pressure"
    for fig_no, k in zip((5, 6, 7, 8), range(4), strict=True):
        panels = [(f"{per_plant[key]['runs'][k].label}, {PAPER_PLANTS[key][1]}",
                   per_plant[key]["runs"][k].validation, per_plant[key]["runs"][k].paper_V)
                  for key in (judge, other) if per_plant[key]["runs"][k].validation is not None]
        if panels:
            plots.save_figure(plots.tracking_error_figure(
                panels, f"Figure {fig_no} analogue: {configs[k][0]} on the"
                        f" {PAPER_PLANTS[judge][1]} and the {PAPER_PLANTS[other][1]}"),
                out_dir / f"fig{fig_no}_error.png")
    for key, suffix in ((judge, ""), (other, "_load_pressure")):
        title = PAPER_PLANTS[key][1]
        runs = per_plant[key]["runs"]
        plots.save_figure(plots.tracking_error_figure(
            [(r.label, r.validation, r.paper_V) for r in runs if r.validation is not None],
            f"Tracking errors on the {title}, 30 Hz 0.8-1.8 V sine"),
            out_dir / f"fig_errors_all{suffix}.png")
        plots.save_figure(plots.schedule_figure(
            [(lbl, r) for lbl, r, _ in per_plant[key]["schedule"] if r is not None],
            rig.limits.u_max_V, title=f"Start-up on the {title}: commanded input (limit dashed)"),
            out_dir / f"fig_schedule{suffix}.png")
        rows = [r.row() for r in runs]
        plots.save_figure(plots.table_figure([r for r in rows if r["ours_validation_V"] is not None],
                                             f"Steady-state peak tracking error, {title}"),
                          out_dir / f"fig_table{suffix}.png")

    plots.save_figure(plots.grouped_bar_figure(
        [r["design"] for r in beyond["plants"][judge]],
        {PAPER_PLANTS[key][1]: ([r["peak_V"] for r in beyond["plants"][key]],
                                [r.get("peak_std_V") for r in beyond["plants"][key]])
         for key in (judge, other)},
        f"Beyond the paper: Case 1, mean of {beyond_seeds} seeds (the paper's gains"
        f"{'; the last bar robust-tuned' if tuner is not None else ''})",
        "steady-state peak error [+-V]"), out_dir / "fig_beyond.png")

    say(f"[{steps}/{steps}] tables")

    def sched_row(label: str, res: SimulationResult | None, note: str) -> dict[str, Any]:
        if res is None:
            return {"variant": label, "diverged": True, "note": note}
        e_start = float(np.max(np.abs(res.error_V[res.t < 0.05])))
        return {"variant": label, "diverged": False, **res.metrics.to_dict(),
                "max_abs_error_first_50ms_V": e_start}

    plants = {key: {"variant": PAPER_PLANTS[key][0], "title": PAPER_PLANTS[key][1],
                    "results": [r.row() for r in per_plant[key]["runs"]],
                    "schedule_variants": [sched_row(*r) for r in per_plant[key]["schedule"]],
                    "velocity_estimation": [sched_row(*r) for r in per_plant[key]["observer"]]}
              for key in PAPER_PLANTS}
    summary = {
        "rig": rig.name,
        "reference": paper_reference(rig).to_dict(),
        "gains": PAPER_GAINS,
        "schedule": PAPER_SCHEDULE.to_dict(),
        "initial_state": paper_initial_state(rig),
        "duration_s": duration_s,
        "judge": judge,
        "results": plants[judge]["results"],
        "schedule_variants": plants[judge]["schedule_variants"],
        "velocity_estimation": plants[judge]["velocity_estimation"],
        "plants": plants,
        "beyond": beyond,
        "force_control": force,
        "wall_time_s": time.perf_counter() - t_start,
    }
    (out_dir / "results.json").write_text(json.dumps(summary, indent=2, default=float))
    (out_dir / "results.md").write_text(results_markdown(summary))
    return summary


def _fmt(v: float | None, digits: int = 3) -> str:
    return "diverged" if v is None else f"{v:.{digits}g}"


def results_markdown(summary: dict[str, Any]) -> str:
    lines = [
        "## The paper's comparison, reproduced",
        "",
        "30 Hz sine between 0.8 and 1.8 V, C = (900, 1000, 1000, 1000), 5 kHz, start at rest at"
        " 0.8 V. Steady-state peak error over the final 5 periods, in displacement volts. Each"
        " table is on one validation plant (noise and quantisation, seed 0); the design-model"
        " column is the same in both.",
    ]
    plants = summary.get("plants") or {"validation": {"title": "validation plant",
                                                      "results": summary["results"],
                                                      "schedule_variants": summary["schedule_variants"],
                                                      "velocity_estimation": summary["velocity_estimation"]}}
    order = sorted(plants, key=lambda k: k != summary.get("judge"))
    for key in order:
        lines += _plant_markdown(plants[key], default=key == summary.get("judge"))
    if summary.get("beyond"):
        lines += _beyond_markdown(summary["beyond"], order, {k: plants[k]["title"] for k in order},
                                  summary.get("judge"))
    if summary.get("force_control"):
        lines += _force_markdown(summary["force_control"])
    lines += ["", f"Wall time {summary['wall_time_s']:.1f} s."]
    return "\n".join(lines) + "\n"


def _plant_markdown(plant: dict[str, Any], default: bool) -> list[str]:
    title = plant["title"]
    lines = [
        "",
        f"### On the {title}{', the default judge' if default else ''}",
        "",
        f"| case | paper (experiment) | ours, {title} | ours, design model"
        " | RMS (validation) | max abs u | saturated |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in plant["results"]:
        paper = "-" if r["paper_V"] is None else f"+-{r['paper_V']:g} V"
        val = _fmt(r["ours_validation_V"])
        sat = r["saturated_fraction"]
        sat_txt = "-" if sat is None else f"{100 * sat:.2g} %"
        lines.append(
            f"| {r['case']} | {paper} | +-{val} V | +-{_fmt(r['ours_model_V'])} V |"
            f" {_fmt(r['rms_validation_V'])} V | {_fmt(r['max_abs_u_V'])} V |"
            f" {sat_txt} |"
        )
    lines += ["", f"#### Reduction schedule variants (Case 1, {title})", "",
              "| variant | steady-state peak | max abs u | saturated | settling time | max abs error, first 50 ms |",
              "|---|---|---|---|---|---|"]
    for r in plant["schedule_variants"]:
        if r["diverged"]:
            lines.append(f"| {r['variant']} | diverged | | | | |")
        else:
            lines.append(
                f"| {r['variant']} | +-{r['steady_state_peak_error_V']:.3g} V |"
                f" {r['max_abs_u_V']:.3g} V | {100 * r['saturated_fraction']:.2g} % |"
                f" {1e3 * r['settling_time_s']:.1f} ms | {r['max_abs_error_first_50ms_V']:.3g} V |")
    lines += ["", f"#### Velocity estimation (Case 1, {title})", "",
              "| velocity from | steady-state peak | RMS |", "|---|---|---|"]
    for r in plant["velocity_estimation"]:
        if r["diverged"]:
            lines.append(f"| {r['variant']} | diverged | |")
        else:
            lines.append(f"| {r['variant']} | +-{r['steady_state_peak_error_V']:.3g} V |"
                         f" {r['rms_error_V']:.3g} V |")
    notes = [r for r in plant["results"] if r.get("note")]
    if notes:
        lines += ["", "Notes:"] + [f"- {r['case']}: {r['note']}" for r in notes]
    return lines


def _beyond_markdown(beyond: dict[str, Any], order: list[str], titles: dict[str, str],
                     judge: str | None) -> list[str]:
    n = len(beyond["seeds"])
    lines = [
        "",
        "## Beyond the paper: what each piece of a richer design model buys",
        "",
        "The same test (Case 1, 30 Hz 0.8-1.8 V) and the paper's gains (C0 = 300 with integral"
        " action), each row adding one piece to the row above; noise and quantisation, mean"
        f" (standard deviation) over seeds 0..{n - 1}. Ratio: the paper's law's peak error over"
        " the row's, on the same plant. Prediction: the row's own design model, no noise."
        + ("" if beyond["tuned_row"] else " (The robust-tuned row is off: `reproduce-paper"
                                          " --beyond-tuned`.)"),
    ]
    for key in order:
        default = ", the default judge" if key == judge else ""
        lines += ["", f"### Beyond the paper, on the {titles[key]}{default}", "",
                  "| design | peak [V] (std) | static offset [V] | RMS [V] | max abs u | saturated"
                  " | ratio | prediction [V] |",
                  "|---|---|---|---|---|---|---|---|"]
        for r in beyond["plants"][key]:
            pred = "-" if r["design_model_V"] is None else f"+-{r['design_model_V']:.3g}"
            if r["peak_V"] is None:
                what = f"diverged ({r['diverged']}/{r['seeds']} seeds)" if r["diverged"] else "-"
                lines.append(f"| {r['design']} | {what} | | | | | | {pred} |")
            else:
                lines.append(
                    f"| {r['design']} | +-{r['peak_V']:.3g} ({r['peak_std_V']:.2g}) |"
                    f" {r['static_offset_V']:+.3g} | {r['rms_V']:.3g} | {r['max_abs_u_V']:.3g} V |"
                    f" {100 * r['saturated_fraction']:.2g} % | {r['ratio']:.2f}x | {pred} |")
        notes = [r for r in beyond["plants"][key] if r.get("note")]
        if notes and key == order[0]:
            lines += [""] + [f"- {r['design']}: {r['note']}" for r in notes]
    return lines


def _force_markdown(force: dict[str, Any]) -> list[str]:
    n = len(force["seeds"])
    lines = [
        "",
        "## Beyond the paper: force control",
        "",
        "The two-chamber plant with the rig's 50 MN/m frame and 2 kHz load cell, noise and"
        f" quantisation; peak error of the true load-train force over the final 5 periods, % of"
        f" the range, mean (standard deviation) over seeds 0..{n - 1}; ratio: the PIDF's peak"
        " over the row's."
        + ("" if force["tuned_rows"] else " Backstepping with its default gains: robust-tuned"
                                           " rows come from `backstep.paper.force_control(rig,"
                                           " tuner=...)`, minutes per specimen on a first run."),
    ]
    for key, title in (("case1", "Case 1, 30 Hz sine 100-800 N (the paper's test in newtons)"),
                       ("sweep", f"The stiffness sweep: 10 Hz, 10-90 % of the"
                                 f" {force['capacity_N']:.0f} N capacity")):
        lines += ["", f"### {title}", "",
                  "| specimen | design | peak % (std) | RMS % | max abs u | ratio to PIDF | note |",
                  "|---|---|---|---|---|---|---|"]
        for r in force[key]:
            if r["peak_pct"] is None:
                lines.append(f"| {r['specimen']} | {r['design']} | diverged | | | | {r['note']} |")
                continue
            ratio = "-" if r["ratio_to_pidf"] is None else f"{r['ratio_to_pidf']:.2f}x"
            lines.append(f"| {r['specimen']} | {r['design']} | {r['peak_pct']:.3g}"
                         f" ({r['peak_std_pct']:.2g}) | {r['rms_pct']:.3g} |"
                         f" {r['max_abs_u_V']:.3g} V | {ratio} | {r['note']} |")
    return lines
