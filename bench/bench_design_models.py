"""What each piece of the richer design models buys, judged on the validation plants.

The paper's test (30 Hz sine 0.8-1.8 V, Case 1 specimen, start at rest at 0.8 V, 0.5 s),
sensor noise and 12-bit quantisation on, on the two-chamber validation plant (v2, the
default judge) and the load-pressure plant side by side, both with the Case 1 curve as
the truth's static backbone. Every design model (paper, orifice, orifice+leakage,
orifice+friction, orifice+leakage+friction) x integral action {off, on} x estimator
{observer, spool}, with

* ``paper``: the paper's gains C1..C4 = 900, 1000, 1000, 1000 (C0 = 300 with integral
  action) and the reproduction's reduction schedule (rho0 0.3, 30 ms, smoothstep);
* ``c0``: a C0 sweep (100, 300, 1000, 3000) on the best structure of ``paper``;
* ``tuned``: gains and schedule by ``tune(rig, controller, reference,
  TuningOptions(scenarios=robust_scenarios()))`` on the design model (a failed tune is
  reported as such, with IPOPT's status);

and the same with the *controller's* rig wrong as identification will leave it
(``--perturb``): P_s, F_c, C_L by +-30 % and K' by +-5 %, each alone and all four at
once in both directions (``rig.with_parameters``); the truth is the unperturbed rig.
Designs tuned on the nominal rig keep their gains under a perturbation unless
``--retune-perturbed`` (then each perturbed rig is tuned on, as a user would). Errors in
displacement-sensor volts; mean (and standard deviation) over the noise seeds;
ratios are the paper's law with the paper's gains on the same plant (nominal rig, same
seeds) divided by the design's mean peak error.

``--rubber``: the README's rubber pad (``backstep example-data``, spline fit, robust tune
at 20 Hz 0.8-2.2 mm): the design-model prediction against both validation plants.

    .venv/bin/python bench/bench_design_models.py -o bench-out            # everything (long)
    .venv/bin/python bench/bench_design_models.py --gains paper --perturb none   # ~1 min
    .venv/bin/python bench/bench_design_models.py --models paper,orifice+leakage+friction \\
        --integral on --estimators spool --gains paper,tuned --perturb k
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import json
import math
import os
import platform
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from backstep.controller import BacksteppingController, EstimatorKind, Schedule
from backstep.law import input_gain_report
from backstep.models import DesignModel
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.plant import PlantModel
from backstep.reference import InfeasibleReference, Reference, SineReference
from backstep.rig import Rig, paper_rig
from backstep.simulation import SimulationDiverged, SimulationOptions, rest_state, simulate
from backstep.specimen import SpecimenModel, paper_case
from backstep.validation import ValidationSpecimen, Variant, validation_plant
from tuning import TuningFailed, TuningOptions, robust_scenarios, tune

MODELS = ("paper", "orifice", "orifice+leakage", "orifice+friction", "orifice+leakage+friction")
PLANTS: tuple[Variant, ...] = ("two-chamber", "load-pressure")
C0_SWEEP = (100.0, 300.0, 1000.0, 3000.0)
#: What identification leaves: P_s, F_c, C_L within +-30 %, K' within +-5 %.
PERTURBED = {"supply_pressure_Pa": 0.30, "coulomb_friction_N": 0.30,
             "leakage_m3_per_s_Pa": 0.30, "flow_gain_m3_per_s": 0.05}
SYMBOL = {"supply_pressure_Pa": "P_s", "coulomb_friction_N": "F_c",
          "leakage_m3_per_s_Pa": "C_L", "flow_gain_m3_per_s": "K'"}


@dataclass(frozen=True)
class Structure:
    """A controller structure of the study (values apart)."""

    model: str
    integral: bool
    estimator: EstimatorKind

    @property
    def label(self) -> str:
        return f"{self.model}, {'integral' if self.integral else 'no integral'}, {self.estimator}"

    def controller(self, specimen: SpecimenModel, gains: tuple[float, ...] | None = None,
                   schedule: Schedule = PAPER_SCHEDULE) -> BacksteppingController:
        return BacksteppingController(specimen, gains, schedule, model=DesignModel.parse(self.model),
                                      integral=self.integral, estimator=self.estimator)


PAPER_LAW = Structure("paper", False, "observer")


@dataclass(frozen=True)
class Perturbation:
    """The controller's rig: each named parameter times its factor."""

    name: str
    factors: tuple[tuple[str, float], ...] = ()

    def rig(self, truth: Rig) -> Rig:
        return truth.with_parameters(**{n: f * float(truth.value(n) or 0.0)
                                        for n, f in self.factors})


NOMINAL = Perturbation("nominal")


def perturbations(which: str) -> list[Perturbation]:
    """``none``, ``k`` (K' +-5 % only) or ``all`` (each alone, then all at once)."""
    if which == "none":
        return []
    names = ["flow_gain_m3_per_s"] if which == "k" else list(PERTURBED)
    out = [Perturbation(f"{SYMBOL[n]} {sign * 100 * PERTURBED[n]:+.0f} %",
                        ((n, 1 + sign * PERTURBED[n]),)) for n in names for sign in (+1, -1)]
    if which == "all":
        for sign in (+1, -1):
            out.append(Perturbation(
                "all " + ("+" if sign > 0 else "-") + " (P_s, F_c, C_L 30 %, K' 5 %)",
                tuple((n, 1 + sign * f) for n, f in PERTURBED.items())))
    return out


@dataclass
class Stats:
    """One design on one plant: metrics over the seeds (V; a diverged run counts as such)."""

    peak_V: float
    peak_std_V: float
    offset_V: float
    rms_V: float
    max_abs_u_V: float
    saturated_fraction: float
    diverged: int
    seeds: int
    peaks_V: list[float] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def judge(truth: Rig, controller_rig: Rig, ctrl: BacksteppingController, plant: PlantModel,
          reference: Reference, initial_state: tuple[float, ...], seeds: Sequence[int],
          duration_s: float) -> Stats:
    """Mean metrics of ``ctrl`` (believing ``controller_rig``) on ``plant`` over the seeds."""
    rows = []
    diverged = 0
    for seed in seeds:
        opts = SimulationOptions(duration_s=duration_s, noise=True, quantise=True, seed=seed,
                                 initial_state=initial_state)
        try:
            m = simulate(controller_rig, ctrl, reference, plant=plant, options=opts).metrics
        except SimulationDiverged:
            diverged += 1
            continue
        rows.append((m.steady_state_peak_error_V, m.static_offset_V, m.rms_error_V,
                     m.max_abs_u_V, m.saturated_fraction))
    if not rows:
        return Stats(math.inf, 0.0, math.nan, math.nan, math.nan, math.nan, diverged, len(seeds))
    a = np.array(rows)
    peak = math.inf if diverged else float(a[:, 0].mean())
    return Stats(peak, float(a[:, 0].std()), float(a[:, 1].mean()), float(a[:, 2].mean()),
                 float(a[:, 3].max()), float(a[:, 4].mean()), diverged, len(seeds),
                 [float(v) for v in a[:, 0]])


@dataclass
class Tuned:
    """A robust tune of one structure on one controller rig: gains or the failure."""

    structure: Structure
    perturbation: str
    ok: bool
    status: str
    wall_time_s: float
    gains: tuple[float, ...] = ()
    schedule: dict[str, Any] = field(default_factory=dict)
    iterations: int = -1
    predicted_peak_V: float = math.nan
    message: str = ""

    def controller(self, specimen: SpecimenModel) -> BacksteppingController:
        sched = Schedule.from_dict(self.schedule) if self.schedule else Schedule()
        return self.structure.controller(specimen, self.gains, sched)

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["structure"] = dataclasses.asdict(self.structure)
        return d


def robust_tune(rig: Rig, structure: Structure, specimen: SpecimenModel, reference: Reference,
                initial_state: tuple[float, ...], perturbation: str, max_iter: int,
                duration_s: float = 0.25) -> Tuned:
    """``tune`` with the robust scenarios (the library's defaults otherwise)."""
    t0 = time.perf_counter()
    ctrl = structure.controller(specimen)
    options = TuningOptions(duration_s=duration_s, scenarios=robust_scenarios(), max_iter=max_iter)
    try:
        res = tune(rig, ctrl, reference, options, initial_state=initial_state)
    except (TuningFailed, InfeasibleReference) as exc:
        status = getattr(exc, "status", "") or type(exc).__name__
        return Tuned(structure, perturbation, False, status, time.perf_counter() - t0,
                     message=str(exc).splitlines()[0][:300])
    return Tuned(structure, perturbation, True, res.status, time.perf_counter() - t0,
                 tuple(res.gains), res.schedule.to_dict(), res.iterations,
                 res.resimulation.metrics.steady_state_peak_error_V)


# ---------------------------------------------------------------------------- the study
@dataclass
class Study:
    truth: Rig
    seeds: tuple[int, ...]
    duration_s: float
    plants: tuple[Variant, ...]
    rows: list[dict[str, Any]] = field(default_factory=list)
    tunes: list[Tuned] = field(default_factory=list)
    baseline: dict[str, Stats] = field(default_factory=dict)
    #: Judged runs by (controller, the parameters it believes, plant): a perturbation of a
    #: parameter the design model does not use is the nominal run.
    _judged: dict[tuple[Any, ...], Stats] = field(default_factory=dict)
    _tuned: dict[tuple[Any, ...], Tuned] = field(default_factory=dict)

    def __post_init__(self) -> None:
        self.specimen = paper_case(1, self.truth)
        self.reference = paper_reference(self.truth)
        self.x0 = paper_initial_state(self.truth)
        spec = ValidationSpecimen(backbone=self.specimen)
        self.plant_models = {v: validation_plant(self.truth, spec, variant=v) for v in self.plants}
        ctrl = PAPER_LAW.controller(self.specimen, PAPER_GAINS)
        self.baseline = {v: self._judge(self.truth, ctrl, v) for v in self.plants}

    def _judge(self, controller_rig: Rig, ctrl: BacksteppingController, variant: Variant) -> Stats:
        key = (ctrl, tuple(ctrl.parameters(controller_rig).tolist()), variant)
        if key not in self._judged:
            self._judged[key] = judge(self.truth, controller_rig, ctrl, self.plant_models[variant],
                                      self.reference, self.x0, self.seeds, self.duration_s)
        return self._judged[key]

    def add(self, section: str, structure: Structure, gains_label: str,
            ctrl: BacksteppingController | None, perturbation: Perturbation = NOMINAL,
            note: str = "") -> dict[str, Any]:
        """Judge ``ctrl`` on every plant (``None``: a failed tune, recorded as such)."""
        row: dict[str, Any] = {"section": section, "structure": structure.label,
                               "model": structure.model, "integral": structure.integral,
                               "estimator": structure.estimator, "gains_label": gains_label,
                               "perturbation": perturbation.name, "note": note, "plants": {}}
        if ctrl is not None:
            row["gains"] = list(ctrl.gains)
            row["schedule"] = ctrl.schedule.to_dict()
            crig = perturbation.rig(self.truth)
            for v in self.plants:
                s = self._judge(crig, ctrl, v)
                row["plants"][v] = {**s.to_dict(), "ratio": self.baseline[v].peak_V / s.peak_V}
        self.rows.append(row)
        return row

    def tuned(self, structure: Structure, perturbation: Perturbation, max_iter: int) -> Tuned:
        crig = perturbation.rig(self.truth)
        key = (structure, tuple(DesignModel.parse(structure.model).parameters(crig).tolist()))
        if key not in self._tuned:
            t = robust_tune(crig, structure, self.specimen, self.reference, self.x0,
                            perturbation.name, max_iter)
            self.tunes.append(t)
            self._tuned[key] = t
        return self._tuned[key]


def best_structure(rows: list[dict[str, Any]], judge: str) -> Structure | None:
    """The structure with the lowest mean peak error on ``judge``."""
    best, score = None, math.inf
    for r in rows:
        if not r["plants"]:
            continue
        s = r["plants"][judge]["peak_V"]
        if s < score:
            best, score = Structure(r["model"], r["integral"], r["estimator"]), s
    return best


def _fmt_stats(s: dict[str, Any] | None) -> str:
    if not s:
        return "– | – | – | – | – | – |"
    if s["diverged"]:
        return f"diverged ({s['diverged']}/{s['seeds']}) | | | | | |"
    return (f"±{s['peak_V']:.4f} ({s['peak_std_V']:.4f}) | {s['offset_V']:+.4f} | {s['rms_V']:.4f} |"
            f" {s['max_abs_u_V']:.2f} | {100 * s['saturated_fraction']:.2g} % | {s['ratio']:.2f}× |")


def markdown(rows: list[dict[str, Any]], plants: Sequence[str], title: str) -> str:
    head = "| design | gains |" + "".join(
        f" {p}: peak [V] (std) | offset [V] | RMS [V] | max abs u [V] | saturated | ratio |"
        for p in plants)
    lines = [f"#### {title}", "", head, "|---|---|" + "---|---|---|---|---|---|" * len(plants)]
    for r in rows:
        label = r["structure"] + (f" [{r['perturbation']}]" if r["perturbation"] != "nominal" else "")
        gains = r["gains_label"] if "gains" not in r else (
            r["gains_label"] + ": " + ", ".join(f"{g:.0f}" for g in r["gains"]))
        if not r["plants"]:
            lines.append(f"| {label} | {r['gains_label']}: {r['note']} |"
                         + " – | | | | | |" * len(plants))
            continue
        lines.append(f"| {label} | {gains} |" + "".join(
            f" {_fmt_stats(r['plants'].get(p))}" for p in plants))
    return "\n".join(lines)


def perturbed_summary(rows: list[dict[str, Any]], plants: Sequence[str]) -> str:
    """Per design: nominal, K' +-5 % and the worst over all perturbations (peak, ratio)."""
    groups: dict[tuple[str, str], dict[str, dict[str, Any]]] = {}
    for r in rows:
        if r["plants"]:
            groups.setdefault((r["structure"], r["gains_label"]), {})[r["perturbation"]] = r
    cols = [p for p in plants]
    head = "| design | gains |" + "".join(
        f" {p}: nominal | K' +5 % | K' −5 % | worst (which) |" for p in cols)
    lines = [head, "|---|---|" + "---|---|---|---|" * len(cols)]
    for (label, gains), by in groups.items():
        cells = ""
        for p in cols:
            def cell(name: str, p: str = p, by: dict[str, dict[str, Any]] = by) -> str:
                r = by.get(name)
                if r is None:
                    return "–"
                s = r["plants"][p]
                return "diverged" if s["diverged"] else f"±{s['peak_V']:.4f} ({s['ratio']:.1f}×)"
            worst = max(by.values(), key=lambda r, p=p: r["plants"][p]["peak_V"])
            cells += (f" {cell('nominal')} | {cell('K' + chr(39) + ' +5 %')} |"
                      f" {cell('K' + chr(39) + ' -5 %')} | {cell(worst['perturbation'])}"
                      f" ({worst['perturbation']}) |")
        lines.append(f"| {label} | {gains} |{cells}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- rubber pad
def rubber_pad(rig: Rig, structures: Sequence[Structure], seeds: Sequence[int], max_iter: int,
               plants: Sequence[Variant]) -> list[dict[str, Any]]:
    """The README's rubber pad: prediction on the design model against the validation plants.

    As the CLI does it (``example-data``, ``fit --model spline``, ``tune --robust`` at 20 Hz
    0.8-2.2 mm from rest where the sine starts, ``simulate`` 0.5 s): the truth's backbone
    is the fitted curve. "paper gains" start without a reduction schedule, as ``tune``'s
    controller does.
    """
    from backstep.datasets import write_examples
    from backstep.fitting import fit_specimen, load_specimen_csv

    with tempfile.TemporaryDirectory() as tmp:
        write_examples(tmp)
        data = load_specimen_csv(Path(tmp) / "rubber_mm_N.csv", rig)
    spec = fit_specimen(data.displacement_m, data.force_N, "spline").model
    ref = SineReference(20.0, 0.8e-3, 2.2e-3)
    x0 = rest_state(rig, spec, float(ref.evaluate(np.zeros(1))[0, 0]))
    vspec = ValidationSpecimen(backbone=spec)
    out = []
    for st in structures:
        designs: list[tuple[str, BacksteppingController | None, str]] = [
            ("paper gains", st.controller(spec, None, Schedule()), "")]
        t = robust_tune(rig, st, spec, ref, x0, "nominal", max_iter)
        designs.append(("robust-tuned", t.controller(spec) if t.ok else None,
                        f"{t.status} in {t.wall_time_s:.0f} s" + ("" if t.ok else f": {t.message}")))
        for label, ctrl, note in designs:
            row: dict[str, Any] = {"structure": st.label, "gains_label": label, "note": note}
            if ctrl is not None:
                row["gains"] = list(ctrl.gains)
                try:
                    pred = simulate(rig, ctrl, ref, options=SimulationOptions(
                        duration_s=0.5, initial_state=x0)).metrics.steady_state_peak_error_V
                except SimulationDiverged:
                    pred = math.inf
                row["predicted_V"] = pred
                for v in plants:
                    s = judge(rig, rig, ctrl, validation_plant(rig, vspec, variant=v), ref, x0,
                              seeds, 0.5)
                    row[v] = {**s.to_dict(), "validation_over_prediction": s.peak_V / pred}
            out.append(row)
    return out


def rubber_markdown(rows: list[dict[str, Any]], plants: Sequence[str]) -> str:
    head = "| design | gains | predicted (design model) [V] |" + "".join(
        f" {p} [V] (std) | ÷ prediction |" for p in plants)
    lines = [head, "|---|---|---|" + "---|---|" * len(plants)]
    for r in rows:
        if "predicted_V" not in r:
            lines.append(f"| {r['structure']} | {r['gains_label']}: {r['note']} | – |"
                         + " – | – |" * len(plants))
            continue
        g = ", ".join(f"{c:.0f}" for c in r["gains"])
        cells = "".join(
            f" ±{r[p]['peak_V']:.4f} ({r[p]['peak_std_V']:.4f}) | {r[p]['validation_over_prediction']:.1f}× |"
            for p in plants)
        lines.append(f"| {r['structure']} | {r['gains_label']}: {g} | ±{r['predicted_V']:.4f} |{cells}")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- input gain
def input_gain_study(rig: Rig) -> list[dict[str, Any]]:
    """Where each orifice chain loses its input on the paper rig's envelope (Case 1)."""
    out = []
    for frac in (0.5, 0.7, 0.8, 0.9, 0.95, 0.99):
        for name in ("orifice", "orifice+leakage+friction"):
            for integral in (False, True):
                ctrl = Structure(name, integral, "spool").controller(paper_case(1, rig))
                rep = input_gain_report(ctrl.law, rig, ctrl.parameters(rig), pressure_fraction=frac)
                out.append({"model": name, "integral": integral, "pressure_fraction": frac,
                            "ok": rep.ok, "min_ratio": min(rep.ratio),
                            "ratio": dict(zip(rep.gains, rep.ratio, strict=True)),
                            "worst": dict(zip(rep.gains, rep.worst, strict=True)),
                            "message": rep.message})
    return out


def input_gain_markdown(rows: list[dict[str, Any]]) -> str:
    lines = ["| model | integral | envelope abs P_L up to | min gamma ratio (which) | at |",
             "|---|---|---|---|---|"]
    for r in rows:
        which = min(r["ratio"], key=r["ratio"].get)
        at = ", ".join(f"{k} {v:.3g}" for k, v in r["worst"][which].items())
        lines.append(f"| {r['model']} | {'on' if r['integral'] else 'off'} |"
                     f" {100 * r['pressure_fraction']:.0f} % of P_s | {r['min_ratio']:.3g} ({which}) | {at} |")
    return "\n".join(lines)


# ---------------------------------------------------------------------------- main
def _structures(models: Sequence[str], integral: Sequence[bool], estimators: Sequence[str]
                ) -> list[Structure]:
    est: list[EstimatorKind] = []
    for e in estimators:
        if e not in ("observer", "spool"):
            raise SystemExit(f"--estimators: expected observer and/or spool, got {e!r}")
        est.append("observer" if e == "observer" else "spool")
    return [Structure(m, i, e) for m in models for i in integral for e in est]


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(__doc__.split("\n")[1:]))
    ap.add_argument("-o", "--output", metavar="DIR",
                    help="folder for bench_design_models.json and .md (not in git)")
    ap.add_argument("--models", default=",".join(MODELS), help="comma-separated design models")
    ap.add_argument("--integral", default="off,on", help="off, on or off,on")
    ap.add_argument("--estimators", default="observer,spool", help="observer, spool or both")
    ap.add_argument("--plants", default=",".join(PLANTS), help="two-chamber and/or load-pressure")
    ap.add_argument("--seeds", type=int, default=5, help="noise seeds 0..n-1 per run")
    ap.add_argument("--duration-s", type=float, default=0.5)
    ap.add_argument("--gains", default="paper,c0,tuned",
                    help="which gain sets: paper, c0 (sweep on the best structure), tuned")
    ap.add_argument("--perturb", choices=("none", "k", "all"), default="all",
                    help="controller-rig errors: none, K' +-5 %% only, or all (P_s, F_c, C_L +-30 %%"
                         " and K' +-5 %%, alone and together)")
    ap.add_argument("--retune-perturbed", action="store_true",
                    help="tune again on each perturbed rig (default: keep the nominal tune's gains)")
    ap.add_argument("--tune-max-iter", type=int, default=TuningOptions().max_iter,
                    help="IPOPT iteration limit of each tune (default: the library's)")
    ap.add_argument("--best", default=None, metavar="MODEL,on|off,ESTIMATOR",
                    help="the structure for the C0 sweep (default: the best of the paper-gain runs)")
    ap.add_argument("--rubber", action="store_true", help="also the README's rubber-pad example")
    ap.add_argument("--input-gain", action="store_true",
                    help="also input_gain_report of the orifice chains over the paper rig's envelope")
    args = ap.parse_args(argv)

    t_start = time.perf_counter()
    models = [m.strip() for m in args.models.split(",") if m.strip()]
    for m in models:
        DesignModel.parse(m)
    integral = [{"off": False, "on": True}[s.strip()] for s in args.integral.split(",")]
    structures = _structures(models, integral, [e.strip() for e in args.estimators.split(",")])
    plants: tuple[Variant, ...] = tuple(
        "two-chamber" if p.strip() == "two-chamber" else "load-pressure"
        for p in args.plants.split(",") if p.strip() in PLANTS)
    gain_sets = {g.strip() for g in args.gains.split(",")}
    perts = perturbations(args.perturb)
    rig = paper_rig()
    study = Study(rig, tuple(range(args.seeds)), args.duration_s, plants)
    md: list[str] = []

    def say(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:6.0f} s] {msg}", file=sys.stderr, flush=True)

    header = (f"{datetime.date.today()}, {platform.machine()} {platform.system()} {platform.release()},"
              f" {os.cpu_count()} CPUs, Python {platform.python_version()}, CasADi {ca.__version__};"
              f" paper rig, Case 1, 30 Hz 0.8-1.8 V, {args.duration_s:g} s per run, noise and"
              f" quantisation, seeds 0..{args.seeds - 1}")
    md.append(header)
    base = " / ".join(f"{v} ±{study.baseline[v].peak_V:.4f} V" for v in plants)
    md.append(f"\nBaseline (ratio 1): the paper's law, paper gains, nominal rig: {base}.")

    if "paper" in gain_sets:
        say("paper gains, every structure")
        for st in structures:
            study.add("paper", st, "paper", st.controller(study.specimen))
        md += ["", markdown([r for r in study.rows if r["section"] == "paper"], plants,
                            "Paper's gains (C0 = 300 with integral action), nominal rig")]
    best = None
    if args.best:
        m, i, e = args.best.split(",")
        best = _structures([m], [i == "on"], [e])[0]
    else:
        best = best_structure([r for r in study.rows if r["section"] == "paper"], plants[0])
    if best is None:
        best = Structure("orifice+leakage+friction", True, "spool")
    md.append(f"\nBest structure (lowest mean peak on the {plants[0]} plant, paper gains): {best.label}")
    if "c0" in gain_sets and best.integral:
        say(f"C0 sweep on {best.label}")
        for c0 in C0_SWEEP:
            study.add("c0", best, f"C0 = {c0:g}", best.controller(study.specimen, (c0, *PAPER_GAINS)))
        md += ["", markdown([r for r in study.rows if r["section"] == "c0"], plants,
                            f"C0 sweep, C1..C4 the paper's: {best.label}")]
    if "tuned" in gain_sets:
        for st in structures:
            say(f"robust tune of {st.label}")
            t = study.tuned(st, NOMINAL, args.tune_max_iter)
            note = f"{t.status}, {t.iterations} it., {t.wall_time_s:.0f} s" if t.ok else \
                f"tune failed ({t.status} after {t.wall_time_s:.0f} s)"
            study.add("tuned", st, "robust-tuned", t.controller(study.specimen) if t.ok else None,
                      note=note)
        md += ["", markdown([r for r in study.rows if r["section"] == "tuned"], plants,
                            "Robust-tuned gains (tune with robust_scenarios(), nominal rig)")]
        md += ["", "| design | tune | wall time | gains | predicted peak (design model) |",
               "|---|---|---|---|---|"]
        for t in study.tunes:
            g = ", ".join(f"{c:.0f}" for c in t.gains) if t.ok else t.message
            pred = f"±{t.predicted_peak_V:.4f}" if t.ok else "–"
            md.append(f"| {t.structure.label} | {t.status} | {t.wall_time_s:.0f} s | {g} | {pred} |")
    if perts:
        for st in structures:
            say(f"perturbed rigs: {st.label}")
            nominal = {r["gains_label"]: r for r in study.rows
                       if r["structure"] == st.label and r["section"] in ("paper", "tuned")}
            for pert in perts:
                if "paper" in gain_sets:
                    study.add("perturbed", st, "paper", st.controller(study.specimen), pert)
                if "tuned" in gain_sets:
                    t = study.tuned(st, pert if args.retune_perturbed else NOMINAL,
                                    args.tune_max_iter)
                    note = "tuned on the perturbed rig" if args.retune_perturbed else \
                        "tuned on the nominal rig"
                    study.add("perturbed", st, "robust-tuned",
                              t.controller(study.specimen) if t.ok else None, pert,
                              note=note if t.ok else f"tune failed ({t.status})")
            for r in nominal.values():
                study.rows.append({**r, "section": "perturbed"})
        md += ["", "#### The controller's rig wrong (truth unperturbed): peak error and ratio", "",
               perturbed_summary([r for r in study.rows if r["section"] == "perturbed"], plants)]
    rubber: list[dict[str, Any]] = []
    if args.rubber:
        say("rubber pad")
        rubber = rubber_pad(rig, [PAPER_LAW, best], study.seeds, args.tune_max_iter, plants)
        md += ["", "#### Rubber pad (README), 20 Hz 0.8-2.2 mm: prediction against validation", "",
               rubber_markdown(rubber, plants)]
    gain_rows: list[dict[str, Any]] = []
    if args.input_gain:
        gain_rows = input_gain_study(rig)
        md += ["", "#### input_gain_report: the orifice chains over the paper rig's envelope", "",
               input_gain_markdown(gain_rows)]
    wall = time.perf_counter() - t_start
    md.append(f"\nWall time {wall:.0f} s.")
    text = "\n".join(md)
    print(text)
    if args.output:
        out = Path(args.output)
        out.mkdir(parents=True, exist_ok=True)
        doc = {"header": header, "argv": list(sys.argv if argv is None else argv),
               "baseline": {v: s.to_dict() for v, s in study.baseline.items()},
               "best_structure": dataclasses.asdict(best), "rows": study.rows,
               "tunes": [t.to_dict() for t in study.tunes], "rubber_pad": rubber,
               "input_gain": gain_rows, "wall_time_s": wall}
        (out / "bench_design_models.json").write_text(json.dumps(doc, indent=1, default=float) + "\n")
        (out / "bench_design_models.md").write_text(text + "\n")
        print(f"\nwrote {out / 'bench_design_models.json'} and .md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    np.seterr(all="ignore")
    sys.exit(main())
