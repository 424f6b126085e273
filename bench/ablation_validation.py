"""What each effect of the two-chamber validation plant costs a design, alone and together.

Each effect of ``validation_plant`` v2 is switched on alone on an otherwise ideal plant
(the two-chamber structure reduced to the design model: first-order valve, each edge
linear in its opening at 1,000 x the supply pressure, no bias, asymmetry, tank pressure,
leakage or Coulomb/Stribeck friction, equal chambers with mid-stroke at the test's centre,
the static Case 1 specimen, exact sensors), and switched off alone from the full plant
("all but this one"). The paper's test: 30 Hz sine 0.8-1.8 V, start at rest at 0.8 V,
0.5 s; steady-state peak error and static offset (the mean error) over the final 5
periods, in displacement volts, mean over the noise seeds where the run is noisy.

    .venv/bin/python bench/ablation_validation.py [--seeds 3] [--duration-s 0.5]
        [--controllers paper,best] [--experiment paper|rubber]

Other designs are added by passing more controller factories to :func:`ablation`
(``(rig, specimen) -> controller``); ``best`` is the best structure of
``bench_design_models.py`` (orifice+leakage+friction design model, integral action, spool
estimate, the paper's gains with C0 = 300). ``--experiment rubber`` runs the README's
rubber pad instead (``backstep example-data``, spline fit, 20 Hz 0.8-2.2 mm, start at rest
where the sine starts, as ``backstep tune`` does), its fitted curve the truth's static backbone.
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import os
import platform
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import casadi as ca
import numpy as np

from backstep.models import DesignModel
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import Reference, SineReference
from backstep.rig import Rig, paper_rig
from backstep.simulation import (
    BacksteppingController,
    Controller,
    SimulationDiverged,
    SimulationOptions,
    rest_state,
    simulate,
)
from backstep.specimen import SpecimenModel, paper_case
from backstep.validation import TwoChamberOptions, ValidationSpecimen, validation_plant

ControllerFactory = Callable[[Rig, SpecimenModel], Controller]


@dataclass(frozen=True)
class Experiment:
    """The test the ablation runs: specimen (the truth's backbone and the law's model),
    reference and the rest state it starts from."""

    name: str
    specimen: SpecimenModel
    reference: Reference
    initial_state: tuple[float, ...]


def paper_experiment(rig: Rig) -> Experiment:
    """The paper's test: Case 1, 30 Hz 0.8-1.8 V, at rest at 0.8 V."""
    return Experiment("Case 1, 30 Hz 0.8-1.8 V", paper_case(1, rig), paper_reference(rig),
                      paper_initial_state(rig))


def rubber_experiment(rig: Rig) -> Experiment:
    """The README's rubber pad: the spline fit of ``rubber_mm_N.csv``, 20 Hz 0.8-2.2 mm,
    starting as ``backstep tune`` does: at rest where the sine starts (its mean, 1.5 mm)."""
    import tempfile
    from pathlib import Path

    from backstep.datasets import write_examples
    from backstep.fitting import fit_specimen, load_specimen_csv

    with tempfile.TemporaryDirectory() as tmp:
        write_examples(tmp)
        data = load_specimen_csv(Path(tmp) / "rubber_mm_N.csv", rig)
    spec = fit_specimen(data.displacement_m, data.force_N, "spline").model
    ref = SineReference(20.0, 0.8e-3, 2.2e-3)
    return Experiment("rubber pad, 20 Hz 0.8-2.2 mm", spec, ref,
                      rest_state(rig, spec, float(ref.evaluate(np.zeros(1))[0, 0])))


@dataclass(frozen=True)
class Truth:
    """One configuration of the two-chamber plant and its sensors."""

    options: TwoChamberOptions
    leakage_m3_per_s_Pa: float
    coulomb_friction_N: float
    viscoelastic: bool
    noise: bool


def full_truth(rig: Rig) -> Truth:
    """The plant as it judges (``validation_plant(rig)``, noise and quantisation on)."""
    return Truth(TwoChamberOptions(), float(rig.actuator.leakage_m3_per_s_Pa or 0.0),
                 float(rig.actuator.coulomb_friction_N or 0.0), True, True)


def ideal_truth(rig: Rig, experiment: Experiment | None = None) -> Truth:
    """The two-chamber structure with every effect at its neutral value (mid-stroke at
    the centre of the experiment's reference, the paper's by default)."""
    ref = (experiment or paper_experiment(rig)).reference
    low, high = float(np.min(ref.evaluate(np.linspace(0, 1, 2001))[0])), \
        float(np.max(ref.evaluate(np.linspace(0, 1, 2001))[0]))
    ideal = TwoChamberOptions(
        chamber_A_volume_share=0.5, mid_stroke_position_m=0.5 * (low + high),
        tank_pressure_Pa=0.0, flow_gain_asymmetry=0.0, spool_null_bias=0.0,
        breakaway_to_coulomb_ratio=1.0, supply_pressure_Pa=1e3 * rig.supply_pressure_Pa,
        valve="first-order")
    return Truth(ideal, 0.0, 0.0, False, False)


def _options(t: Truth, **kw: object) -> Truth:
    return dataclasses.replace(t, options=dataclasses.replace(t.options, **kw))


Apply = Callable[[Truth, Truth], Truth]


def effects(rig: Rig) -> list[tuple[str, Apply, Apply]]:
    """Each effect as (name, alone, remove): ``alone(ideal, full)`` switches it on in the
    ideal plant, ``remove(full, ideal)`` switches it off in the full one; each takes the
    effect's values from its second argument."""
    def opt(*names: str) -> Apply:
        return lambda tgt, src: _options(tgt, **{n: getattr(src.options, n) for n in names})

    def attr(*names: str) -> Apply:
        return lambda tgt, src: dataclasses.replace(tgt, **{n: getattr(src, n) for n in names})

    def friction(tgt: Truth, src: Truth) -> Truth:
        return dataclasses.replace(_options(tgt, breakaway_to_coulomb_ratio=(
            src.options.breakaway_to_coulomb_ratio)), coulomb_friction_N=src.coulomb_friction_N)

    def both(name: str, apply: Apply) -> tuple[str, Apply, Apply]:
        return name, apply, apply

    return [
        both("flow-gain (port) asymmetry 4 %", opt("flow_gain_asymmetry")),
        both("spool null bias 0.1 %", opt("spool_null_bias")),
        both("chamber volume split 45/55 %", opt("chamber_A_volume_share")),
        both("test off mid-stroke (mid-stroke at -10 mm)", opt("mid_stroke_position_m")),
        both("orifice per edge at P_s (tank at 0)", opt("supply_pressure_Pa")),
        # Alone, a tank pressure does nothing to linear edges: it is shown on top of the orifice.
        ("tank pressure 0.3 MPa (alone: with the orifice)",
         opt("supply_pressure_Pa", "tank_pressure_Pa"), opt("tank_pressure_Pa")),
        both("Coulomb 5 N + Stribeck (breakaway 10 N)", friction),
        both("cross-port leakage 2e-13 m^3/(s Pa)", attr("leakage_m3_per_s_Pa")),
        both("valve 2nd order 250 Hz + spool velocity limit", opt("valve")),
        both("viscoelastic specimen (viscous + Maxwell)", attr("viscoelastic")),
        both("sensor noise + quantisation (5 transducers)", attr("noise")),
    ]


@dataclass(frozen=True)
class Outcome:
    peak_V: float
    offset_V: float
    diverged: bool = False


def run(rig: Rig, truth: Truth | None, controller: Controller, seeds: Sequence[int],
        duration_s: float, experiment: Experiment | None = None) -> Outcome:
    """Mean steady-state peak error and static offset over the seeds (one run if noise-free).

    ``truth=None`` is the load-pressure validation plant with noise, for comparison.
    """
    exp = experiment or paper_experiment(rig)
    case1 = exp.specimen
    if truth is None:
        plant, noisy = validation_plant(rig, ValidationSpecimen(case1), variant="load-pressure"), True
    else:
        spec = ValidationSpecimen(case1) if truth.viscoelastic else \
            ValidationSpecimen(case1, 0.0, 0.0, ValidationSpecimen(case1).maxwell_time_constant_s)
        plant = validation_plant(rig, spec, leakage_m3_per_s_Pa=truth.leakage_m3_per_s_Pa,
                                 coulomb_friction_N=truth.coulomb_friction_N, options=truth.options)
        noisy = truth.noise
    peaks, offsets = [], []
    for seed in (seeds if noisy else seeds[:1]):
        opts = SimulationOptions(duration_s=duration_s, noise=noisy, quantise=noisy,
                                 seed=seed, initial_state=exp.initial_state)
        try:
            res = simulate(rig, controller, exp.reference, plant=plant, options=opts)
        except SimulationDiverged:
            return Outcome(float("inf"), float("nan"), True)
        window = res.t >= res.t[-1] + res.t[1] - res.metrics.window_s - 1e-12
        peaks.append(res.metrics.steady_state_peak_error_V)
        offsets.append(float(np.mean(res.error_V[window])))
    return Outcome(float(np.mean(peaks)), float(np.mean(offsets)))


def paper_controller(rig: Rig, specimen: SpecimenModel) -> Controller:
    """The paper's law: C = (900, 1000, 1000, 1000), the reproduction's schedule."""
    return BacksteppingController(specimen, PAPER_GAINS, PAPER_SCHEDULE)


def best_controller(rig: Rig, specimen: SpecimenModel) -> Controller:
    """The best structure measured (``bench_design_models.py``), the paper's gains, C0 = 300."""
    return BacksteppingController(specimen, None, PAPER_SCHEDULE,
                                  model=DesignModel.parse("orifice+leakage+friction"),
                                  integral=True, estimator="spool")


FACTORIES: dict[str, tuple[str, ControllerFactory]] = {
    "paper": ("paper law", paper_controller),
    "best": ("orifice+leakage+friction, integral, spool", best_controller),
}


def ablation(rig: Rig, controllers: dict[str, ControllerFactory], seeds: Sequence[int] = (0, 1, 2),
             duration_s: float = 0.5, experiment: Experiment | None = None
             ) -> list[dict[str, object]]:
    """Rows: ideal, each effect alone (and all but it), everything; per controller."""
    exp = experiment or paper_experiment(rig)
    ideal, full = ideal_truth(rig, exp), full_truth(rig)
    ctrls = {name: make(rig, exp.specimen) for name, make in controllers.items()}
    rows: list[dict[str, object]] = []

    def outcomes(truth: Truth | None) -> dict[str, Outcome]:
        return {name: run(rig, truth, c, seeds, duration_s, exp) for name, c in ctrls.items()}

    rows.append({"effect": "none (ideal plant)", "alone": outcomes(ideal), "all_but": None})
    for name, alone, remove in effects(rig):
        rows.append({"effect": name, "alone": outcomes(alone(ideal, full)),
                     "all_but": outcomes(remove(full, ideal))})
    rows.append({"effect": "all (validation_plant(rig), noise on)", "alone": outcomes(full),
                 "all_but": None})
    rows.append({"effect": "for comparison: the load-pressure plant, noise on",
                 "alone": outcomes(None), "all_but": None})
    return rows


def _cell(o: Outcome | None) -> str:
    if o is None:
        return "|"
    if o.diverged:
        return "diverged |"
    return f"±{o.peak_V:.4f} | {o.offset_V:+.4f} |"


def markdown(rows: list[dict[str, object]], controllers: Sequence[str]) -> str:
    head = "| effect |" + "".join(
        f" {c}: alone, peak [V] | offset [V] | all but this, peak [V] | offset [V] |"
        for c in controllers)
    lines = [head, "|---|" + "---|---|---|---|" * len(controllers)]
    for r in rows:
        cells = ""
        for c in controllers:
            alone = r["alone"][c]  # type: ignore[index]
            but = None if r["all_but"] is None else r["all_but"][c]  # type: ignore[index]
            cells += f" {_cell(alone)} {_cell(but) if but is not None else '– | – |'}"
        lines.append(f"| {r['effect']} |{cells}")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3, help="noise seeds (0..n-1) per noisy run")
    ap.add_argument("--duration-s", type=float, default=0.5)
    ap.add_argument("--controllers", default="paper", help=f"comma-separated: {', '.join(FACTORIES)}")
    ap.add_argument("--experiment", choices=("paper", "rubber"), default="paper")
    args = ap.parse_args()
    rig = paper_rig()
    t0 = time.perf_counter()
    controllers = dict(FACTORIES[k.strip()] for k in args.controllers.split(","))
    exp = paper_experiment(rig) if args.experiment == "paper" else rubber_experiment(rig)
    rows = ablation(rig, controllers, tuple(range(args.seeds)), args.duration_s, exp)
    print(f"{datetime.date.today()}, {platform.machine()} {platform.system()} {platform.release()},"
          f" {os.cpu_count()} CPUs, Python {platform.python_version()}, CasADi {ca.__version__};"
          f" {exp.name}; {args.seeds} seeds, {args.duration_s:g} s per run,"
          f" {time.perf_counter() - t0:.0f} s wall")
    print(markdown(rows, list(controllers)))


if __name__ == "__main__":
    main()
