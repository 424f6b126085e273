"""Reproduce the paper's experimental comparison on the validation plant.

The 30 Hz, 0.8-1.8 V sine with C = (900, 1000, 1000, 1000): Case 1, Case 2, Case 3,
Case 1 with force feedback, and a PI loop tuned with python-control, all on the
validation plant with sensor noise and quantisation (seed 0). The same runs on the
design model (no noise) separate what the sampled-data law itself leaves from what the
unmodelled dynamics add. Also: the two reduction-schedule variants, and the cost of the
velocity observer against ideal full-state feedback.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backstep.baseline import tune_pi
from backstep.controller import EstimatorKind
from backstep.reference import SineReference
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
from backstep.specimen import paper_case
from backstep.validation import ValidationSpecimen, model_plant, validation_plant

__all__ = ["PAPER_RESULTS_V", "PAPER_GAINS", "paper_reference", "PaperRun", "reproduce"]

PAPER_GAINS = (900.0, 1000.0, 1000.0, 1000.0)
#: The paper's steady-state tracking errors (Figures 5-8), +-V.
PAPER_RESULTS_V = {"Case 1": 0.05, "Case 2": 0.1, "Case 3": 0.24, "Case 1 + force feedback": 0.008}
#: The reduction schedule of the reproduction (the paper gives none of its values).
PAPER_SCHEDULE = Schedule(rho0=(0.3, 0.3, 0.3, 0.3), duration_s=0.03, shape="smoothstep",
                          applies_to="all")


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


def reproduce(out_dir: Path, *, duration_s: float = 0.5,
              progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Run everything, write ``results.md``, ``results.json`` and the figures to ``out_dir``."""
    from backstep import plots

    say = progress or (lambda _msg: None)
    t_start = time.perf_counter()
    rig = paper_rig()
    truth = ValidationSpecimen(backbone=paper_case(1, rig))
    vplant = validation_plant(rig, truth)
    cases = {1: paper_case(1, rig), 2: paper_case(2, rig), 3: paper_case(3, rig)}
    configs = [
        ("Case 1", cases[1], False),
        ("Case 2", cases[2], False),
        ("Case 3", cases[3], False),
        ("Case 1 + force feedback", cases[1], True),
    ]
    steps = len(configs) + 4
    runs: list[PaperRun] = []
    for k, (label, spec, ff) in enumerate(configs, start=1):
        say(f"[{k}/{steps}] {label}: validation plant and design model")
        ctrl = BacksteppingController(spec, PAPER_GAINS, PAPER_SCHEDULE, force_feedback=ff)
        v, note = _try(label, _run, rig, ctrl, vplant, True, duration_s)
        m, note_m = _try(label, _run, rig, ctrl, model_plant(rig, cases[1]), False, duration_s)
        runs.append(PaperRun(label, PAPER_RESULTS_V[label], v, m, note or note_m))

    say(f"[{len(configs) + 1}/{steps}] PI baseline tuned with python-control")
    pi = tune_pi(rig, cases[1], 1.3 / rig.sensors.displacement_V_per_m)
    v, note = _try("PI", _run, rig, pi.controller, vplant, True, duration_s)
    m, _ = _try("PI", _run, rig, pi.controller, model_plant(rig, cases[1]), False, duration_s)
    runs.append(PaperRun(
        f"PI baseline (kp {pi.controller.kp_V_per_m:.0f} V/m, ki {pi.controller.ki_V_per_m_s:.3g}"
        f" V/(m s))", None, v, m,
        note or f"GM {pi.gain_margin_dB:.1f} dB, PM {pi.phase_margin_deg:.0f} deg, crossover"
                f" {pi.crossover_Hz:.0f} Hz on the linearised model"))

    say(f"[{len(configs) + 2}/{steps}] reduction schedule variants")
    schedule_runs = []
    for label, sch in [
        ("no schedule", Schedule()),
        ("applies_to=all (rho C in the whole law)", PAPER_SCHEDULE),
        ("applies_to=feedback (paper's literal scheme)",
         Schedule(PAPER_SCHEDULE.rho0, PAPER_SCHEDULE.duration_s, PAPER_SCHEDULE.shape, "feedback")),
    ]:
        ctrl = BacksteppingController(cases[1], PAPER_GAINS, sch)
        res, note = _try(label, _run, rig, ctrl, vplant, True, duration_s)
        schedule_runs.append((label, res, note))

    say(f"[{len(configs) + 3}/{steps}] velocity observer against full-state feedback")
    observer_runs = []
    velocities: list[tuple[str, EstimatorKind]] = [
        ("observer (measured signals only)", "observer"), ("true velocity (ideal)", "true")]
    for label, vel in velocities:
        ctrl = BacksteppingController(cases[1], PAPER_GAINS, PAPER_SCHEDULE, estimator=vel)
        res, note = _try(label, _run, rig, ctrl, vplant, True, duration_s)
        observer_runs.append((label, res, note))

    say(f"[{steps}/{steps}] figures and tables")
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
    for fig_no, run in zip((5, 6, 7, 8), runs[:4], strict=True):
        if run.validation is not None:
            plots.save_figure(plots.tracking_error_figure(
                [(f"{run.label}, validation plant", run.validation, run.paper_V)],
                f"Figure {fig_no} analogue: {run.label}"), out_dir / f"fig{fig_no}_error.png")
    plots.save_figure(plots.tracking_error_figure(
        [(r.label, r.validation, r.paper_V) for r in runs if r.validation is not None],
        "Tracking errors on the validation plant, 30 Hz 0.8-1.8 V sine"),
        out_dir / "fig_errors_all.png")
    plots.save_figure(plots.schedule_figure([(lbl, r) for lbl, r, _ in schedule_runs
                                             if r is not None], rig.limits.u_max_V),
                      out_dir / "fig_schedule.png")
    rows = [r.row() for r in runs]
    plots.save_figure(plots.table_figure([r for r in rows if r["ours_validation_V"] is not None],
                                         "Steady-state peak tracking error"),
                      out_dir / "fig_table.png")

    def sched_row(label: str, res: SimulationResult | None, note: str) -> dict[str, Any]:
        if res is None:
            return {"variant": label, "diverged": True, "note": note}
        e_start = float(np.max(np.abs(res.error_V[res.t < 0.05])))
        return {"variant": label, "diverged": False, **res.metrics.to_dict(),
                "max_abs_error_first_50ms_V": e_start}

    summary = {
        "rig": rig.name,
        "reference": paper_reference(rig).to_dict(),
        "gains": PAPER_GAINS,
        "schedule": PAPER_SCHEDULE.to_dict(),
        "initial_state": paper_initial_state(rig),
        "duration_s": duration_s,
        "results": rows,
        "schedule_variants": [sched_row(*r) for r in schedule_runs],
        "velocity_estimation": [sched_row(*r) for r in observer_runs],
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
        " 0.8 V. Steady-state peak error over the final 5 periods, in displacement volts.",
        "",
        "| case | paper (experiment) | ours, validation plant | ours, design model"
        " | RMS (validation) | max abs u | saturated |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in summary["results"]:
        paper = "-" if r["paper_V"] is None else f"+-{r['paper_V']:g} V"
        val = _fmt(r["ours_validation_V"])
        sat = r["saturated_fraction"]
        sat_txt = "-" if sat is None else f"{100 * sat:.2g} %"
        lines.append(
            f"| {r['case']} | {paper} | +-{val} V | +-{_fmt(r['ours_model_V'])} V |"
            f" {_fmt(r['rms_validation_V'])} V | {_fmt(r['max_abs_u_V'])} V |"
            f" {sat_txt} |"
        )
    lines += ["", "### Reduction schedule variants (Case 1, validation plant)", "",
              "| variant | steady-state peak | max abs u | saturated | settling time | max abs error, first 50 ms |",
              "|---|---|---|---|---|---|"]
    for r in summary["schedule_variants"]:
        if r["diverged"]:
            lines.append(f"| {r['variant']} | diverged | | | | |")
        else:
            lines.append(
                f"| {r['variant']} | +-{r['steady_state_peak_error_V']:.3g} V |"
                f" {r['max_abs_u_V']:.3g} V | {100 * r['saturated_fraction']:.2g} % |"
                f" {1e3 * r['settling_time_s']:.1f} ms | {r['max_abs_error_first_50ms_V']:.3g} V |")
    lines += ["", "### Velocity estimation (Case 1, validation plant)", "",
              "| velocity from | steady-state peak | RMS |", "|---|---|---|"]
    for r in summary["velocity_estimation"]:
        if r["diverged"]:
            lines.append(f"| {r['variant']} | diverged | |")
        else:
            lines.append(f"| {r['variant']} | +-{r['steady_state_peak_error_V']:.3g} V |"
                         f" {r['rms_error_V']:.3g} V |")
    notes = [r for r in summary["results"] if r.get("note")]
    if notes:
        lines += ["", "Notes:"] + [f"- {r['case']}: {r['note']}" for r in notes]
    lines += ["", f"Wall time {summary['wall_time_s']:.1f} s."]
    return "\n".join(lines) + "\n"
