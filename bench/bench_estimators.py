"""Estimators against sensor noise: the velocity observer, the spool estimate, the Kalman filter.

Issue 10, item 3. The paper's test (Case 1, 30 Hz sine 0.8-1.8 V, start at rest at 0.8 V,
0.5 s) on both validation plants (two-chamber, the default judge, and load-pressure, with
the viscoelastic specimen on the Case 1 backbone), sensor noise and 12-bit quantisation
on, mean over 5 noise seeds; for the paper's law (Eq. 5, no integral action) and for
``orifice+leakage+friction`` with integral action; with the paper's gains (C0 = 300 with
integral action, the reproduction's schedule) and with robust-tuned gains (``tune(rig,
ctrl, reference, TuningOptions(), initial_state=paper_initial_state(rig))``, each
estimator tuned for itself). Three more sections with the paper's gains: the law with
force feedback, a purely elastic specimen (no viscous or Maxwell force), and the
controller's K' off by +-5 %.

Estimators: ``observer`` (velocity from the measured acceleration; pressure and spool
raw), ``spool`` (plus the first-order valve estimate of the spool), ``kalman`` (the
steady-state Kalman filter on the design model, ``KalmanOptions()``: its force model the
law's), and the Kalman filter's design choices one at a time (study variants:
``KalmanOptions`` is not a design-file option): the other force model in x2', a
disturbance state (force or flow), the law on the measured position, the process noise
budget x0.3 and x3; and the true velocity (ideal, not realisable) to show what estimate
accuracy alone buys.

Columns: the steady-state peak error (V) with noise (mean +- standard deviation over the
seeds) and without noise or quantisation (what is left is model mismatch), and the RMS
estimate errors x_hat - x from t = 0.1 s over the seeds: velocity (mm/s), load pressure
P_L (kPa; two-chamber: P_A - P_B) and spool (1e-3 of full opening). Where an estimator
does not estimate pressure or spool, the raw signal's error is shown. Finally the cost in
C of ``bs_step_measured`` for each estimator (bench/bench_c.py's harness: float32 and
float64, gcc -O2, best of the rounds; the machine is shared: +-30 %).

    .venv/bin/python bench/bench_estimators.py                    # everything, ~3 min
    .venv/bin/python bench/bench_estimators.py --gains paper --no-c   # ~1 min
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from backstep.controller import (
    BacksteppingController,
    EstimatorKind,
    KalmanForce,
    KalmanOptions,
    Schedule,
)
from backstep.design import Design
from backstep.models import DesignModel
from backstep.paper import PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import InfeasibleReference
from backstep.rig import Rig, paper_rig
from backstep.simulation import SimulationDiverged, SimulationOptions, SimulationResult, simulate
from backstep.specimen import paper_case
from backstep.validation import PlantModel, ValidationSpecimen, Variant, validation_plant
from tuning import TuningFailed, TuningOptions, tune

PLANTS: tuple[Variant, ...] = ("two-chamber", "load-pressure")
#: (label, design model, integral action, force feedback in the law)
MODELS = (("paper law (Eq. 5)", "paper", False, False),
          ("orifice+leakage+friction, integral", "orifice+leakage+friction", True, False))
#: The force-feedback law: why the filter's force model follows the law's (paper gains).
FORCE_FEEDBACK = ("orifice+leakage+friction, integral, force feedback",
                  "orifice+leakage+friction", True, True)
#: The same law on plants whose specimen is purely elastic (the Case 1 backbone, no viscous
#: or Maxwell force): where the two force models of the filter differ only by noise.
ELASTIC = ("orifice+leakage+friction, integral; elastic specimen",
           "orifice+leakage+friction", True, False)
#: The controller's K' off by +-5 % (what identification leaves; the truth is the rig):
#: a model-based estimator believes the wrong flow gain too.
FLOW_GAIN_ERRORS = (0.95, 1.05)
#: Estimate errors from this time on (the start-up transient excluded), s.
ESTIMATE_WINDOW_START_s = 0.1


@dataclass(frozen=True)
class Row:
    """An estimator (or a variant of the Kalman filter) of the study."""

    label: str
    estimator: EstimatorKind
    kalman: KalmanOptions | None = None
    tune: bool = True

    def controller(self, model: str, integral: bool, force_feedback: bool = False,
                   gains: tuple[float, ...] | None = None, schedule: Schedule = PAPER_SCHEDULE,
                   rig: Rig | None = None) -> BacksteppingController:
        rig = rig or paper_rig()
        kw: dict[str, Any] = {"model": DesignModel.parse(model), "integral": integral,
                              "estimator": self.estimator, "force_feedback": force_feedback}
        if self.kalman is not None:
            kw["kalman"] = self.kalman
        return BacksteppingController(paper_case(1, rig), gains, schedule, **kw)


def rows(variants: bool, force_feedback: bool) -> list[Row]:
    """The estimators; ``kalman`` is ``KalmanOptions()`` (its force model the law's)."""
    default = KalmanOptions()
    mine = default.resolved(force_feedback).force
    other: KalmanForce = "specimen" if mine == "load-cell" else "load-cell"
    what = {"load-cell": "load-cell force as input to x2'",
            "specimen": "specimen model phi(x1) in x2'"}
    out = [Row("observer", "observer"), Row("spool", "spool"),
           Row(f"kalman ({what[mine]})", "kalman"),
           Row(f"kalman, {what[other]}", "kalman", dataclasses.replace(default, force=other))]
    if variants:
        out += [
            Row("kalman + force disturbance state", "kalman",
                dataclasses.replace(default, disturbance="force"), tune=False),
            Row("kalman + flow disturbance state", "kalman",
                dataclasses.replace(default, disturbance="flow"), tune=False),
            Row("kalman, law on the measured position", "kalman",
                dataclasses.replace(default, law_position="measured"), tune=False),
            Row("kalman, Q budget x0.3", "kalman",
                dataclasses.replace(default, process_noise_scale=0.3), tune=False),
            Row("kalman, Q budget x3", "kalman",
                dataclasses.replace(default, process_noise_scale=3.0), tune=False),
            Row("true velocity (ideal)", "true", tune=False),
        ]
    return out


def estimate_errors(ctrl: BacksteppingController, res: SimulationResult, plant: PlantModel
                    ) -> tuple[float, float, float]:
    """RMS of x_hat - x for velocity (m/s), load pressure (Pa) and spool (-)."""
    names = ctrl.structure.state_names
    xc, y = res.controller_state, res.measured
    assert xc is not None and y is not None
    k = np.nonzero(res.t >= ESTIMATE_WINDOW_START_s)[0][:-1]
    sn = plant.state_names
    truth_v = res.x[sn.index("velocity"), k]
    truth_p = (res.x[sn.index("pressure_A"), k] - res.x[sn.index("pressure_B"), k]
               if "pressure_A" in sn else res.x[sn.index("pressure"), k])
    truth_s = res.x[sn.index("spool"), k]
    # The controller state before sample k + 1 holds the estimate made at sample k.
    p_hat = xc[names.index("x3_hat"), k + 1] if "x3_hat" in names else y[1, k]
    s_hat = xc[names.index("x4_hat"), k + 1] if "x4_hat" in names else y[2, k]

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e**2)))

    return rms(res.velocity_estimate[k] - truth_v), rms(p_hat - truth_p), rms(s_hat - truth_s)


@dataclass
class Judged:
    peak_V: float
    peak_std_V: float
    noise_free_peak_V: float
    errors: tuple[float, float, float]
    diverged: int


def judge(rig: Rig, ctrl: BacksteppingController, plant: PlantModel, seeds: int) -> Judged:
    ref, x0 = paper_reference(rig), paper_initial_state(rig)
    peaks, errs, diverged = [], [], 0
    for seed in range(seeds):
        opts = SimulationOptions(duration_s=0.5, noise=True, quantise=True, seed=seed,
                                 initial_state=x0)
        try:
            res = simulate(rig, ctrl, ref, plant=plant, options=opts)
        except SimulationDiverged:
            diverged += 1
            continue
        peaks.append(res.metrics.steady_state_peak_error_V)
        errs.append(estimate_errors(ctrl, res, plant))
    try:
        clean = simulate(rig, ctrl, ref, plant=plant, options=SimulationOptions(
            duration_s=0.5, initial_state=x0)).metrics.steady_state_peak_error_V
    except SimulationDiverged:
        clean = math.inf
    if not peaks:
        return Judged(math.inf, 0.0, clean, (math.nan,) * 3, diverged)
    e = np.mean(np.array(errs), axis=0)
    return Judged(math.inf if diverged else float(np.mean(peaks)), float(np.std(peaks)), clean,
                  (float(e[0]), float(e[1]), float(e[2])), diverged)


def _peak(j: Judged) -> str:
    if not math.isfinite(j.peak_V):
        return f"diverged ({j.diverged} seed(s))"
    return f"{j.peak_V:.4f} +- {j.peak_std_V:.4f}"


def c_costs(rig: Rig, structures: list[tuple[str, str, bool, bool, Row]], repeat: int
            ) -> list[dict[str, Any]]:
    """ns per bs_step_measured (float32, float64) and operation counts (bench_c's harness)."""
    sys.path.insert(0, str(Path(__file__).parent))
    from bench_c import CYCLES, c_ns_per_call, op_mix

    from backstep.export import controller_functions, export_c

    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for label, model, integral, ff, row in structures:
            ctrl = row.controller(model, integral, ff, rig=rig)
            design = Design(rig=rig, controller=ctrl, reference=paper_reference(rig),
                            initial_state=paper_initial_state(rig))
            ns = {}
            for precision in ("float32", "float64"):
                folder = Path(tmp) / f"{model}_{row.estimator}_{precision}"
                export_c(design, folder, precision=precision, analyse=False)  # type: ignore[arg-type]
                ns[precision] = c_ns_per_call(folder, repeat)
            mix = op_mix(controller_functions(design)["measured"])
            out.append({"model": label, "estimator": row.label, "ns_float32": ns["float32"],
                        "ns_float64": ns["float64"], "ops": sum(mix.values()),
                        "dsp_cycles": 2 * sum(CYCLES[k] * v for k, v in mix.items())})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--gains", default="paper,tuned", help="paper, tuned or both")
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--no-variants", action="store_true",
                    help="only observer, spool and the two Kalman force models")
    ap.add_argument("--no-c", action="store_true", help="skip the C timing")
    ap.add_argument("--repeat", type=int, default=30, help="C timing rounds (best is kept)")
    ap.add_argument("--json", type=Path, help="also write the results as JSON here")
    args = ap.parse_args()
    gain_sets = [g.strip() for g in args.gains.split(",") if g.strip()]
    rig = paper_rig()
    spec = ValidationSpecimen(backbone=paper_case(1, rig))
    elastic = ValidationSpecimen(backbone=paper_case(1, rig), damping_N_s_per_m=0.0,
                                 maxwell_stiffness_N_per_m=0.0)
    plant_sets = {specimen: {v: validation_plant(rig, specimen, variant=v) for v in PLANTS}
                  for specimen in (spec, elastic)}
    results: list[dict[str, Any]] = []
    tunes: list[dict[str, Any]] = []
    print(f"# Estimators (issue 10.3): Case 1, 30 Hz, noise + quantisation, {args.seeds} seeds\n")
    sections = [(m, gain_sets, rows(not args.no_variants, m[3]), spec, 1.0) for m in MODELS]
    if "paper" in gain_sets:
        sections.append((FORCE_FEEDBACK, ["paper"], rows(False, True), spec, 1.0))
        sections.append((ELASTIC, ["paper"], rows(False, False)[1:4], elastic, 1.0))
        for factor in FLOW_GAIN_ERRORS:
            name, model, integral, ff = MODELS[1]
            sections.append(((f"{name}; controller's K' x{factor:g}", model, integral, ff),
                             ["paper"], rows(False, False)[1:3], spec, factor))
    for (label, model, integral, ff), section_gains, study_rows, specimen, k_factor in sections:
        plants = plant_sets[specimen]
        controller_rig = rig.with_parameters(
            flow_gain_m3_per_s=k_factor * rig.valve.flow_gain_m3_per_s)
        for gains in section_gains:
            for row in study_rows:
                if gains == "tuned" and not row.tune:
                    continue
                ctrl = row.controller(model, integral, ff, rig=rig)
                note = ""
                if gains == "tuned":
                    t0 = time.perf_counter()
                    try:
                        tr = tune(rig, ctrl, paper_reference(rig), TuningOptions(),
                                  initial_state=paper_initial_state(rig))
                    except (TuningFailed, InfeasibleReference) as exc:
                        tunes.append({"model": label, "estimator": row.label, "ok": False,
                                      "status": getattr(exc, "status", type(exc).__name__),
                                      "message": str(exc)[:200]})
                        print(f"  tune failed: {label}, {row.label}: {exc}", file=sys.stderr)
                        continue
                    wall = time.perf_counter() - t0
                    ctrl = ctrl.with_gains(tr.gains, tr.schedule)
                    tunes.append({"model": label, "estimator": row.label, "ok": True,
                                  "status": tr.status, "wall_time_s": wall,
                                  "gains": [float(g) for g in tr.gains],
                                  "schedule": tr.schedule.describe()})
                    note = f"{tr.status.split(':')[0]}, {wall:.0f} s"
                judged = {v: judge(controller_rig, ctrl, plants[v], args.seeds) for v in PLANTS}
                results.append({"model": label, "gains": gains, "estimator": row.label,
                                "note": note,
                                "plants": {v: dataclasses.asdict(j) for v, j in judged.items()}})
                print(f"  {label:36s} {gains:6s} {row.label:42s} "
                      + "  ".join(f"{_peak(j)}" for j in judged.values()), file=sys.stderr,
                      flush=True)

    print("## Tracking: steady-state peak error (V)\n")
    print("| design model | gains | estimator | two-chamber | (noise-free) | load-pressure |"
          " (noise-free) |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        tc, lp = (r["plants"][v] for v in PLANTS)
        cells = []
        for p in (tc, lp):
            j = Judged(**{**p, "errors": tuple(p["errors"])})
            cells += [_peak(j), f"{j.noise_free_peak_V:.4f}"]
        print(f"| {r['model']} | {r['gains']} | {r['estimator']} | " + " | ".join(cells) + " |")

    print("\n## Estimate errors: RMS of x_hat - x (noise and quantisation on, from t = 0.1 s)\n")
    print("| design model | gains | estimator | plant | velocity mm/s | P_L kPa | spool 1e-3 |")
    print("|---|---|---|---|---|---|---|")
    for r in results:
        for v in PLANTS:
            e = r["plants"][v]["errors"]
            print(f"| {r['model']} | {r['gains']} | {r['estimator']} | {v} | {1e3 * e[0]:.2f} |"
                  f" {1e-3 * e[1]:.1f} | {1e3 * e[2]:.2f} |")

    if tunes:
        print("\n## Robust-tuned gains\n")
        print("| design model | estimator | status | time | gains | schedule |")
        print("|---|---|---|---|---|---|")
        for t in tunes:
            if t["ok"]:
                print(f"| {t['model']} | {t['estimator']} | {t['status']} |"
                      f" {t['wall_time_s']:.0f} s | {', '.join(f'{g:.0f}' for g in t['gains'])}"
                      f" | {t['schedule']} |")
            else:
                print(f"| {t['model']} | {t['estimator']} | failed: {t['status']} | | | |")

    costs: list[dict[str, Any]] = []
    if not args.no_c:
        structures = [(label, model, integral, ff, row) for label, model, integral, ff in MODELS
                      for row in rows(False, ff)[:3]]
        costs = c_costs(rig, structures, args.repeat)
        print("\n## Cost in C: bs_step_measured (gcc -O2, this machine; cycle model of"
              " bench/bench_c.py)\n")
        print("| design model | estimator | float32 ns | float64 ns | operations | DSP cycles |")
        print("|---|---|---|---|---|---|")
        for c in costs:
            print(f"| {c['model']} | {c['estimator']} | {c['ns_float32']:.1f} |"
                  f" {c['ns_float64']:.1f} | {c['ops']} | {c['dsp_cycles']} |")
    if args.json:
        args.json.write_text(json.dumps({"results": results, "tunes": tunes, "c": costs},
                                        indent=2) + "\n")


if __name__ == "__main__":
    main()
