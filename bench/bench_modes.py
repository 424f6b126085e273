"""Issue 18's targets for force and strain control, measured on the validation plants.

Three tables, every run on the two-chamber validation plant (v2) with sensor noise and
12-bit quantisation, errors on the *true* controlled output (the load-train force from
the plant's ``load_train``, the extensometer's noise-free strain), over the final five
reference periods:

1. ``force``: the paper's Case 1 specimen (``backstep.specimens.paper_case1``), 30 Hz sine
   100-800 N, peak error as % of the 700 N range: the PIDF baseline
   (``backstep.baseline.tune_pidf`` at 450 N on the design model) on the plain plant
   and on the plant with every effect the rig describes (``rig_options``: the rig's
   50 MN/m frame in series, the 2 kHz load cell; the PIDF then tuned with that frame).
2. ``sweep``: the stiffness sweep at 10 Hz, 10-90 % of the rig's force capacity, frame
   and load cell on: the elastomer pad (0.5 MN/m), the aluminium coupon (49 MN/m) and
   the steel bar (302 MN/m, with its 2 um clearance); the PIDF tuned per specimen
   (tuning time), its peak error, max |u| against the valve limit, and the margin test
   (feedback gains x 1.25 and one more sample of delay): closed-loop eigenvalues of the
   linearised sampled loop and the nonlinear run. Case 1 is not in the sweep: its fit
   (Eq. 2) holds to 800 N only.
3. ``strain``: the aluminium coupon, 0.1 % strain amplitude (fully reversed), 1 Hz and
   10 Hz, frame compliance on: strain control through the paper's displacement law
   (integral action, spool estimate, default gains, the coupon's series stiffness with
   the frame as its specimen model)
   with the piston reference ``x1_r = L_g eps_r / s`` (strain as displacement times a
   gain: no compliance model) and with the frame's static compliance in the reference
   (``x1_r = d_r + phi(d_r) / k_f``): what the compliance model buys.

Backstepping force and strain designs (issue 18's ``mode``) appear beside the PIDF with
the toolkit's default gains on the mode's default model for the specimen
(``DesignModel.richest(rig, mode, specimen)``: the quasi-static chain for the coupon and the
bar); every row also runs with its gains x 1.25 and one more sample of delay. ``--tune``:
the sweep's designs robust-tuned as well (cold and warm tuning time), and the richest Case 1
force design tuned with ``tune --mode force``'s default options. ``--sections
diagnose``: the full against the quasi-static chain on the coupon, with and without the
valve's null opening, and where the full chain loses it.

    .venv/bin/python bench/bench_modes.py                     # force, sweep, strain, ~1 min
    .venv/bin/python bench/bench_modes.py --sections sweep --tune -o bench-out
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from backstep.baseline import (
    PIDFForceController,
    _closed_loop_stable,
    _filter_pole,
    _Loop,
    _sampled_force_loop,
    linearised_force_plant,
    tune_pidf,
)
from backstep.controller import BacksteppingController
from backstep.models import DesignModel
from backstep.modes import ControlMode
from backstep.plant import PlantModel
from backstep.reference import Reference, SineReference
from backstep.rig import Rig, paper_rig
from backstep.simulation import SimulationDiverged, SimulationOptions, simulate
from backstep.specimen import LinearSpecimen
from backstep.specimens import SpecimenSetEntry, specimen_set
from backstep.validation import TwoChamberOptions, rig_options, validation_plant


def _force_run(rig: Rig, ctrl: Any, entry: SpecimenSetEntry, plant: PlantModel, ref: Reference,
               frame: float | None, duration: float, seed: int) -> dict[str, float]:
    """One force-control run: peak and RMS error of the true load-train force (N)."""
    F0 = float(ref.evaluate(np.array([0.0]))[0, 0])
    d0 = entry.deformation_at(F0)
    x1 = d0 + (F0 / frame if frame else 0.0)
    opts = SimulationOptions(duration_s=duration, noise=True, quantise=True, seed=seed,
                             initial_state=(x1, 0.0, F0 / rig.actuator.area_m2, 0.0))
    res = simulate(rig, ctrl, ref, plant=plant, options=opts)
    assert plant.load_train is not None
    force = np.asarray(plant.load_train.map(res.t.size)(res.x, plant.parameters)[0]).ravel()
    sel = res.t >= duration - 5 * float(ref.period_s or duration) - 1e-12
    err = force[sel] - res.reference[0, sel]
    span = ref.span_m
    return {"peak_pct": 100 * float(np.max(np.abs(err))) / span,
            "rms_pct": 100 * float(np.sqrt(np.mean(err**2))) / span,
            "max_abs_u_V": float(np.max(np.abs(res.u_cmd))),
            "at_limit": float(np.mean(np.abs(res.u_applied) >= rig.limits.u_max_V - 1e-12))}


def _stressed_bs(ctrl: BacksteppingController) -> BacksteppingController:
    """The margin test's loop: every gain x 1.25 and one more sample of computation delay."""
    return dataclasses.replace(ctrl.with_gains(1.25 * np.asarray(ctrl.gains)),
                               delay_samples=ctrl.delay_samples + 1)


def _stressed_pidf(ctrl: PIDFForceController) -> PIDFForceController:
    return dataclasses.replace(ctrl, kp_V_per_N=1.25 * ctrl.kp_V_per_N,
                               ki_V_per_N_s=1.25 * ctrl.ki_V_per_N_s,
                               kd_V_s_per_N=1.25 * ctrl.kd_V_s_per_N,
                               kdp_V_per_Pa=1.25 * ctrl.kdp_V_per_Pa,
                               delay_samples=ctrl.delay_samples + 1)


def _margin_run(run: Any, *args: Any) -> float | str:
    """Peak % of the margin test's run ``run(*args)``, or why it failed."""
    try:
        return float(run(*args)["peak_pct"])
    except SimulationDiverged as exc:
        return f"diverged ({str(exc)[:40]})"


def _mean(rows: list[dict[str, float]]) -> dict[str, Any]:
    out = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
    out.update({f"{k}_std": float(np.std([r[k] for r in rows])) for k in ("peak_pct",)})
    out["max_abs_u_V"] = float(np.max([r["max_abs_u_V"] for r in rows]))
    return out


def force_table(rig: Rig, seeds: Sequence[int], log: Any, tuned: bool = False) -> list[dict[str, Any]]:
    entry = specimen_set(rig)["paper_case1"]
    ref = SineReference(30.0, 100.0, 800.0)
    rows = []
    for label, opts in (("v2 (rigid frame, ideal load cell)", TwoChamberOptions()),
                        ("v2 + frame 50 MN/m + load cell 2 kHz", rig_options(rig, extensometer=False))):
        frame = opts.frame_stiffness_N_per_m
        t0 = time.perf_counter()
        tuning = tune_pidf(rig, entry.design, 450.0, frame_stiffness_N_per_m=frame)
        t_tune = time.perf_counter() - t0
        plant = validation_plant(rig, entry.truth, options=opts)
        runs = [_force_run(rig, tuning.controller, entry, plant, ref, frame, 0.5, s) for s in seeds]
        no_ff = dataclasses.replace(tuning.controller, kff_V_s_per_N=0.0)
        runs_noff = [_force_run(rig, no_ff, entry, plant, ref, frame, 0.5, s) for s in seeds]
        row: dict[str, Any] = {"plant": label, "controller": "PIDF + feed-forward + Delta-P (tuned)",
               "margin_run_peak_pct": _margin_run(_force_run, rig, _stressed_pidf(tuning.controller),
                                                  entry, plant, ref, frame, 0.5, seeds[0]),
               "tune_s": t_tune, "crossover_Hz": tuning.crossover_Hz,
               "gain_margin_dB": tuning.gain_margin_dB, "phase_margin_deg": tuning.phase_margin_deg,
               "kdp_V_per_Pa": tuning.controller.kdp_V_per_Pa,
               "resonance_damping": tuning.resonance_damping, **_mean(runs)}
        rows.append(row)
        rows.append({"plant": label, "controller": "the same PIDF without feed-forward",
                     **_mean(runs_noff)})
        log(f"force: {label}: PIDF peak {row['peak_pct']:.3g} % of range")
        rig_c = rig if frame else dataclasses.replace(rig, actuator=dataclasses.replace(
            rig.actuator, frame_stiffness_N_per_m=None))  # the design knows what the plant has
        for name, ctrl in _force_designs(rig_c, entry):
            bs = _force_row(rig_c, ctrl, entry, plant, ref, frame, 0.5, seeds)
            if "peak_pct" in bs:
                bs["ratio_to_pidf"] = float(row["peak_pct"]) / bs["peak_pct"]
            rows.append({"plant": label, "controller": name, **bs})
            log(f"force: {label}: {name}: {bs.get('peak_pct', 'diverged')}")
        if tuned:
            rows.append(_tuned_force_row(rig_c, _force_designs(rig_c, entry)[-1][1], entry, plant,
                                         ref, frame, seeds, float(row["peak_pct"]), label, log))
    return rows


def _force_row(rig: Rig, ctrl: BacksteppingController, entry: SpecimenSetEntry, plant: Any,
               ref: Any, frame: Any, duration_s: float, seeds: Sequence[int]) -> dict[str, Any]:
    """A backstepping row: the mean over ``seeds`` and the gains x1.25 + one more delay
    sample run (seed ``seeds[0]``), or the divergence."""
    try:
        bs = _mean([_force_run(rig, ctrl, entry, plant, ref, frame, duration_s, s) for s in seeds])
        bs["margin_run_peak_pct"] = _margin_run(_force_run, rig, _stressed_bs(ctrl), entry, plant,
                                                ref, frame, duration_s, seeds[0])
    except SimulationDiverged as exc:
        return {"diverged": str(exc)[:80]}
    return bs


def _tuned_force_row(rig: Rig, ctrl: BacksteppingController, entry: SpecimenSetEntry,
                     plant: PlantModel, ref: Reference, frame: float | None, seeds: Sequence[int],
                     pidf_peak: float, label: str, log: Any) -> dict[str, Any]:
    """The richest design robust-tuned with the default options (``tune --mode force``'s:
    the mode's scenarios and start, the margin), then run on ``plant`` like the others."""
    from tuning import TuningOptions, tune

    F0 = float(ref.evaluate(np.array([0.0]))[0, 0])
    x0 = (entry.deformation_at(F0) + (F0 / frame if frame else 0.0), 0.0,
          F0 / rig.actuator.area_m2, 0.0)
    row: dict[str, Any] = {"plant": label, "controller": f"{ctrl.model.name}, integral, spool,"
                           " robust-tuned (default options)"}
    try:
        times = []
        for _ in range(2):  # the second solve of the same problem: the warm time
            t0, c0 = time.perf_counter(), time.process_time()
            res = tune(rig, ctrl, ref, TuningOptions(), initial_state=x0)
            times.append((time.perf_counter() - t0, time.process_time() - c0))
        ctrl_t = ctrl.with_gains(np.asarray(res.gains), res.schedule)
        row.update(_mean([_force_run(rig, ctrl_t, entry, plant, ref, frame, 0.5, s) for s in seeds]))
        row.update({"ratio_to_pidf": pidf_peak / row["peak_pct"], "tune_cold_s": times[0][0],
                    "tune_warm_s": times[1][0], "tune_warm_cpu_s": times[1][1],
                    "rounds": res.rounds, "gains": [round(float(g), 1) for g in res.gains],
                    "margin_met": all(v["meets"] for v in res.margin.values()),
                    "margin_run_peak_pct": _margin_run(_force_run, rig, _stressed_bs(ctrl_t), entry,
                                                       plant, ref, frame, 0.5, seeds[0])})
        row["controller"] += f" {row['gains']}, warm {times[1][0]:.0f} s"
    except (RuntimeError, ValueError) as exc:  # TuningFailed, InfeasibleReference
        row["diverged"] = f"tune failed: {str(exc).splitlines()[0][:70]}"
    log(f"force: {label}: tuned: {row.get('peak_pct', row.get('diverged'))}")
    return row


def _force_designs(rig: Rig, entry: SpecimenSetEntry) -> list[tuple[str, BacksteppingController]]:
    """Backstepping force designs (load cell) with the toolkit's default gains: the paper's
    Eq. 5 law with the observer, and the mode's default model for this specimen
    (``DesignModel.richest(rig, mode, specimen)``: orifice with the valve's null opening,
    leakage, friction, the frame's compliance when the rig has k_f, and the quasi-static
    chain where ``mechanical_mode`` picks it) with integral action and the spool estimate."""
    force = ControlMode("force")
    model = DesignModel.richest(rig, force, entry.design)
    return [("backstepping force, Eq. 5, observer, default gains",
             BacksteppingController(entry.design, mode=force)),
            (f"backstepping force, {model.name}, integral, spool, default gains",
             BacksteppingController(entry.design, mode=force, integral=True, estimator="spool",
                                    model=model))]


def _margin_test(rig: Rig, entry: SpecimenSetEntry, ctrl: PIDFForceController, force: float,
                 frame: float | None) -> bool:
    """Linear closed loop with feedback gains x 1.25 and one more sample of delay."""
    T = 1.0 / rig.limits.sample_rate_Hz
    lin = linearised_force_plant(rig, entry.design, force, frame)
    loop = _Loop.of(*_sampled_force_loop(rig, lin, ctrl.delay_samples + 1, 1.25 * ctrl.kdp_V_per_Pa,
                                         ctrl.dp_highpass_Hz), T, points=8)
    return _closed_loop_stable(loop, 1.25 * ctrl.kp_V_per_N, 1.25 * ctrl.ki_V_per_N_s,
                               1.25 * ctrl.kd_V_s_per_N, _filter_pole(ctrl.derivative_filter_Hz, T))


def _tune_force(rig: Rig, ctrl: BacksteppingController, ref: Reference,
                x0: tuple[float, float, float, float]) -> tuple[BacksteppingController, float, float]:
    """Robust-tune a force design (``tuning.tune``, the mode's scenarios, started without the
    reduction schedule as on ``forcetune``): (tuned controller, first and second wall time s).

    The second solve of the same problem is the warm time (compiled code cached on disk)."""
    from backstep.controller import Schedule
    from tuning import TuningOptions, tune
    from tuning.scenarios import robust_scenarios

    options = TuningOptions(scenarios=robust_scenarios(rig, ctrl.model, ctrl.mode),
                            schedule_start=Schedule((1.0,) * ctrl.structure.n_gains, 0.0))
    times = []
    for _ in range(2):
        t0 = time.perf_counter()
        res = tune(rig, ctrl, ref, options, initial_state=x0)
        times.append(time.perf_counter() - t0)
    tuned = dataclasses.replace(ctrl.with_gains(np.asarray(res.gains)), schedule=res.schedule)
    return tuned, times[0], times[1]


def sweep_table(rig: Rig, seeds: Sequence[int], log: Any, tuned: bool = False
                ) -> list[dict[str, Any]]:
    entries = specimen_set(rig)
    cap = rig.max_force_N
    ref = SineReference(10.0, 0.1 * cap, 0.9 * cap)
    opts = rig_options(rig, extensometer=False)
    frame = opts.frame_stiffness_N_per_m
    rows = []
    for name in ("elastomer_pad", "aluminium_coupon", "steel_bar"):
        entry = entries[name]
        t0 = time.perf_counter()
        tuning = tune_pidf(rig, entry.design, 0.5 * cap, frame_stiffness_N_per_m=frame)
        t_tune = time.perf_counter() - t0
        ctrl = tuning.controller
        plant = validation_plant(rig, entry.truth, options=opts)
        runs = [_force_run(rig, ctrl, entry, plant, ref, frame, 1.0, s) for s in seeds]
        margin_peak = _margin_run(_force_run, rig, _stressed_pidf(ctrl), entry, plant, ref, frame,
                                  1.0, seeds[0])
        d_mid = entry.deformation_at(0.5 * cap)
        k_mid = float(entry.design.evaluate(np.array([d_mid]))[1][0])
        row = {"specimen": name, "stiffness_MN_per_m": k_mid / 1e6,
               "series_MN_per_m": tuning.stiffness_N_per_m / 1e6, "tune_s": t_tune,
               "crossover_Hz": tuning.crossover_Hz, "gain_margin_dB": tuning.gain_margin_dB,
               "phase_margin_deg": tuning.phase_margin_deg, **_mean(runs),
               "margin_linear_stable": _margin_test(rig, entry, ctrl, 0.5 * cap, frame),
               "margin_run_peak_pct": margin_peak}
        rows.append(row)
        log(f"sweep: {name}: PIDF peak {row['peak_pct']:.3g} % of range")
        label, bs_ctrl = _force_designs(rig, entry)[1]
        bs = _force_row(rig, bs_ctrl, entry, plant, ref, frame, 1.0, seeds)
        rows.append({"specimen": name, "controller": label, **bs})
        log(f"sweep: {name}: {label}: {bs.get('peak_pct', 'diverged')}")
        if tuned:
            # At rest on the reference's start, as the runs (_force_run) and `backstep tune`
            # start (before 2026-12-18 the tune started at 10 % of capacity, 0.4 capacity
            # off the sine's first value: on the pad a 5 mm step that no start survived).
            F0 = float(ref.evaluate(np.array([0.0]))[0, 0])
            x0 = (entry.deformation_at(F0) + (F0 / frame if frame else 0.0), 0.0,
                  F0 / rig.actuator.area_m2, 0.0)
            row_t: dict[str, Any] = {"specimen": name, "controller": label.replace(
                "default gains", "robust-tuned gains")}
            try:
                ctrl_t, cold, warm = _tune_force(rig, bs_ctrl, ref, x0)
                row_t.update(_mean([_force_run(rig, ctrl_t, entry, plant, ref, frame, 1.0, s)
                                    for s in seeds]))
                row_t.update({"tune_cold_s": cold, "tune_warm_s": warm,
                              "gains": [round(float(g), 1) for g in ctrl_t.gain_vector()],
                              "margin_run_peak_pct": _margin_run(
                                  _force_run, rig, _stressed_bs(ctrl_t), entry, plant, ref, frame,
                                  1.0, seeds[0])})
            except (RuntimeError, ValueError) as exc:  # TuningFailed, InfeasibleReference
                row_t["diverged"] = f"tune failed: {str(exc).splitlines()[0][:70]}"
            rows.append(row_t)
            log(f"sweep: {name}: tuned: {row_t.get('peak_pct', row_t.get('diverged'))}"
                f" (warm {row_t.get('tune_warm_s', float('nan')):.1f} s)")
    return rows


def strain_table(rig: Rig, seeds: Sequence[int], log: Any) -> list[dict[str, Any]]:
    entry = specimen_set(rig)["aluminium_coupon"]
    opts = rig_options(rig)
    kf = opts.frame_stiffness_N_per_m
    assert kf is not None and rig.sensors.extensometer_gauge_length_m is not None
    Lg, share = rig.sensors.extensometer_gauge_length_m, entry.truth.gauge_deformation_share
    k = entry.stiffness_N_per_m
    series = k * kf / (k + kf)
    # The displacement law's specimen model: what the piston sees (specimen + frame).
    piston_model = LinearSpecimen(valid_range_m=(-2e-4, 2e-4), coefficients_N=(0.0, series))
    # The toolkit's displacement design with integral action and the spool estimate (its
    # default gains): the paper's law alone leaves 99 um on this coupon (measured).
    ctrl = BacksteppingController(piston_model, integral=True, estimator="spool")
    plant = validation_plant(rig, entry.truth, options=opts)
    amp = 1e-3
    d_amp = amp * Lg / share  # the specimen's deformation at 0.1 % in the gauge
    rows = []
    for f in (1.0, 10.0):
        for label, x_amp in (("x1_r = L_g eps_r / s (no compliance model)", d_amp),
                             ("x1_r = d_r + phi(d_r) / k_f (frame compliance)", d_amp * (1 + k / kf))):
            ref = SineReference(f, -x_amp, x_amp)
            strain_ref = SineReference(f, -amp, amp)
            duration = 5.5 / f
            peaks = []
            for seed in seeds:
                res = simulate(rig, ctrl, ref, plant=plant, options=SimulationOptions(
                    duration_s=duration, noise=True, quantise=True, seed=seed,
                    check_feasibility=False, initial_state=(0.0, 0.0, 0.0, 0.0)))
                y = np.asarray(plant.rhs.map(res.t.size)(res.x, 0.0, plant.parameters)[1])
                strain = y[4]
                target = strain_ref.evaluate(res.t)[0]
                sel = res.t >= duration - 5 / f - 1e-12
                peaks.append(100 * float(np.max(np.abs(strain[sel] - target[sel]))) / (2 * amp))
            rows.append({"frequency_Hz": f, "reference": label, "peak_pct": float(np.mean(peaks)),
                         "peak_pct_std": float(np.std(peaks))})
            log(f"strain {f:g} Hz: {label}: {rows[-1]['peak_pct']:.3g} % of range")
    # The strain law (mode "strain", y[4]) on the coupon's gauge model: the gauge length's
    # stiffness, the rest of the coupon in series with the frame (SpecimenSetEntry.gauge_model).
    gauge, kf_eff = entry.gauge_model(kf)
    rig_eff = rig.with_parameters(frame_stiffness_N_per_m=kf_eff)
    strain_mode = ControlMode("strain")
    for f in (1.0, 10.0):
        for with_frame in (True, False):
            # The mode's default for this specimen (quasi-static chain, +null, +frame), and
            # the same law without the frame's compliance.
            model = dataclasses.replace(DesignModel.richest(rig_eff, strain_mode, gauge),
                                        frame=with_frame)
            ctrl_s = BacksteppingController(gauge, mode=strain_mode, integral=True, estimator="spool",
                                            model=model)
            label = (f"strain law, {model.name}, integral, spool, default gains"
                     if with_frame else f"the same law without the frame compliance ({model.name})")
            # The quasi-static strain law reads the pressure, the spool and the extensometer:
            # the load cell's dynamics do not enter (the rig's 2 kHz one is in the plant).
            pl = validation_plant(rig, entry.truth, options=opts)

            def strain_run(c: BacksteppingController, seed: int, f: float = f,
                           pl: PlantModel = pl) -> dict[str, float]:
                res = simulate(rig_eff, c, SineReference(f, -amp, amp), plant=pl,
                               options=SimulationOptions(duration_s=5.5 / f, noise=True,
                                                         quantise=True, seed=seed,
                                                         check_feasibility=False))
                return {"peak_pct": 100 * res.metrics.peak_error_fraction_of_range,
                        "max_abs_u_V": res.metrics.max_abs_u_V,
                        "at_limit": res.metrics.saturated_fraction}

            runs = [strain_run(ctrl_s, seed) for seed in seeds]
            rows.append({"frequency_Hz": f, "reference": label,
                         "peak_pct": float(np.mean([r["peak_pct"] for r in runs])),
                         "peak_pct_std": float(np.std([r["peak_pct"] for r in runs])),
                         "max_abs_u_cmd_V": float(np.max([r["max_abs_u_V"] for r in runs])),
                         "at_limit": float(np.max([r["at_limit"] for r in runs])),
                         "margin_run_peak_pct": _margin_run(strain_run, _stressed_bs(ctrl_s),
                                                            seeds[0])})
            log(f"strain {f:g} Hz: {rows[-1]['reference']}: {rows[-1]['peak_pct']:.3g} %")
    return rows


def diagnose_table(rig: Rig, seeds: Sequence[int], log: Any) -> list[dict[str, Any]]:
    """What each part of the stiff-specimen design buys on the coupon (seed ``seeds[0]``):
    the full chain (x1 -> x2 -> P_L -> spool) against the quasi-static chain, with and
    without the valve's null opening, on v2 with the frame and load cell; then the full
    chain on its design model and on v2 with its valve effects removed one by one."""
    entry = specimen_set(rig)["aluminium_coupon"]
    cap = rig.max_force_N
    ref = SineReference(10.0, 0.1 * cap, 0.9 * cap)
    force = ControlMode("force")
    default = DesignModel.richest(rig, force, entry.design)
    rows: list[dict[str, Any]] = []
    opts_v2 = rig_options(rig, extensometer=False)
    plant_v2 = validation_plant(rig, entry.truth, options=opts_v2)
    for quasi in (False, True):
        for null in (False, True):
            model = dataclasses.replace(default, quasi_static=quasi, null_flow=null)
            c = BacksteppingController(entry.design, mode=force, integral=True, estimator="spool",
                                       model=model)
            try:
                r = _force_run(rig, c, entry, plant_v2, ref, opts_v2.frame_stiffness_N_per_m, 1.0,
                               seeds[0])
                rows.append({"plant": "v2 + frame + load cell", "controller": model.name,
                             "peak_pct": r["peak_pct"], "max_abs_u_V": r["max_abs_u_V"],
                             "at_limit": r["at_limit"]})
            except SimulationDiverged as exc:
                rows.append({"plant": "v2 + frame + load cell", "controller": model.name,
                             "diverged": str(exc)[:80]})
            log(f"diagnose: {model.name}: {rows[-1].get('peak_pct', 'diverged')}")
    label = "full chain: " + dataclasses.replace(default, quasi_static=False, null_flow=False).name
    ctrl = BacksteppingController(entry.design, mode=force, integral=True, estimator="spool",
                                  model=dataclasses.replace(default, quasi_static=False,
                                                            null_flow=False))
    first = len(rows)
    for name, noisy in (("design model, no noise or ADC", False), ("design model, noise and ADC", True)):
        res = simulate(rig, ctrl, ref, options=SimulationOptions(duration_s=1.0, noise=noisy,
                                                                  quantise=noisy, seed=seeds[0]))
        rows.append({"plant": name, "peak_pct": 100 * res.metrics.peak_error_fraction_of_range,
                     "max_abs_u_V": res.metrics.max_abs_u_V, "at_limit": res.metrics.saturated_fraction})
    off = {"extensometer": False, "load_cell_natural_frequency_Hz": None}
    ideal = {"valve": "first-order", "spool_null_bias": 0.0, "flow_gain_asymmetry": 0.0,
             "tank_pressure_Pa": 0.0, "supply_pressure_Pa": 1e3 * rig.supply_pressure_Pa}
    for name, kw in (("v2 + frame", {}), ("v2 + frame, first-order valve", {"valve": "first-order"}),
                     ("v2 + frame, first-order valve, no bias or asymmetry, 1000 x P_s", ideal)):
        opts = rig_options(rig, **off, **kw)  # type: ignore[arg-type]
        plant = validation_plant(rig, entry.truth, options=opts)
        try:
            r = _force_run(rig, ctrl, entry, plant, ref, opts.frame_stiffness_N_per_m, 1.0, seeds[0])
            rows.append({"plant": name, "peak_pct": r["peak_pct"], "max_abs_u_V": r["max_abs_u_V"],
                         "at_limit": r["at_limit"]})
        except SimulationDiverged as exc:
            rows.append({"plant": name, "diverged": str(exc)[:80]})
        log(f"diagnose: {name}: {rows[-1].get('peak_pct', 'diverged')}")
    for row in rows[first:]:
        row["controller"] = label
    return rows


def _markdown(results: dict[str, list[dict[str, Any]]], seeds: Sequence[int]) -> str:
    out = [f"noise and quantisation on; mean over seeds {', '.join(map(str, seeds))}", ""]
    if "force" in results:
        out += ["### Force control, Case 1, 30 Hz 100-800 N (peak error % of the 700 N range)", "",
                "| plant | controller | peak % (std) | RMS % | max abs u V | at limit | x1.25 + delay: run peak %"
                " | crossover Hz | GM dB | PM deg | tune s |", "|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in results["force"]:
            if "diverged" in r:
                out.append(f"| {r['plant']} | {r['controller']} | {r['diverged']} | | | | | | | | |")
                continue
            extra = f" (PIDF / this: {r['ratio_to_pidf']:.2f}x)" if "ratio_to_pidf" in r else ""
            mp = r.get("margin_run_peak_pct", "")
            mp_s = f"{mp:.3f}" if isinstance(mp, float) else mp
            out.append(f"| {r['plant']} | {r['controller']} | {r['peak_pct']:.3f} ({r['peak_pct_std']:.3f}){extra}"
                       f" | {r['rms_pct']:.3f} | {r['max_abs_u_V']:.2f} | {r['at_limit']:.3f} | {mp_s} | "
                       + (f"{r['crossover_Hz']:.1f} | {r['gain_margin_dB']:.2f} | {r['phase_margin_deg']:.1f}"
                          f" | {r['tune_s']:.2f} |" if "crossover_Hz" in r else " | | | |"))
        out += ["", "Targets: backstepping <= 0.5 % and >= 5x lower than the tuned PIDF. The backstepping"
                " rows use the toolkit's default gains.", ""]
    if "sweep" in results:
        out += ["### Stiffness sweep, 10 Hz, 10-90 % of capacity, frame 50 MN/m + load cell on (PIDF)", "",
                "| specimen | k at 50 % MN/m | with the frame MN/m | peak % (std) | max abs u V | at limit"
                " | crossover Hz | GM dB | PM deg | x1.25 + delay: linear stable | x1.25 + delay: run peak %"
                " | tune s |",
                "|---|---|---|---|---|---|---|---|---|---|---|---|"]
        for r in results["sweep"]:
            if "controller" in r:
                if "diverged" in r:
                    out.append(f"| {r['specimen']}: {r['controller']} | | | {r['diverged']} |"
                               " | | | | | | | |")
                    continue
                mp = r["margin_run_peak_pct"]
                mp_s = f"{mp:.3f}" if isinstance(mp, float) else mp
                tune_s = (f"{r['tune_warm_s']:.1f} warm ({r['tune_cold_s']:.0f} first),"
                          f" gains {r['gains']}" if "tune_warm_s" in r else "")
                out.append(f"| {r['specimen']}: {r['controller']} | | | {r['peak_pct']:.3f}"
                           f" ({r['peak_pct_std']:.3f}) | {r['max_abs_u_V']:.2f} | {r['at_limit']:.3f}"
                           f" | | | | | {mp_s} | {tune_s} |")
                continue
            mp = r["margin_run_peak_pct"]
            mp_s = f"{mp:.3f}" if isinstance(mp, float) else mp
            out.append(f"| {r['specimen']} | {r['stiffness_MN_per_m']:.3g} | {r['series_MN_per_m']:.3g} |"
                       f" {r['peak_pct']:.3f} ({r['peak_pct_std']:.3f}) | {r['max_abs_u_V']:.2f} |"
                       f" {r['at_limit']:.3f} | {r['crossover_Hz']:.1f} | {r['gain_margin_dB']:.2f} |"
                       f" {r['phase_margin_deg']:.1f} | {r['margin_linear_stable']} | {mp_s} |"
                       f" {r['tune_s']:.2f} |")
        out.append("")
    if "strain" in results:
        out += ["### Strain control, aluminium coupon, +-0.1 %, frame 50 MN/m", "",
                "| Hz | design (the displacement design with integral action and spool estimate on a piston"
                " reference, or the strain law) | peak % of range (std) | max abs u_cmd V | at limit"
                " | x1.25 + delay: run peak % |", "|---|---|---|---|---|---|"]
        for r in results["strain"]:
            mp = r.get("margin_run_peak_pct", "")
            mp_s = f"{mp:.3f}" if isinstance(mp, float) else mp
            u = (f"{r['max_abs_u_cmd_V']:.3g} | {r['at_limit']:.3f}" if "max_abs_u_cmd_V" in r
                 else " | ")
            out.append(f"| {r['frequency_Hz']:g} | {r['reference']} | {r['peak_pct']:.3f}"
                       f" ({r['peak_pct_std']:.3f}) | {u} | {mp_s} |")
        out.append("")
    if "diagnose" in results:
        out += ["### Diagnosis: backstepping force designs (integral, spool, default gains) on the"
                " aluminium coupon, 10 Hz 10-90 % (seed 0, noise and ADC)", "",
                "| plant | design model | peak % | max abs u_cmd V | at the valve limit |",
                "|---|---|---|---|---|"]
        for r in results["diagnose"]:
            if "diverged" in r:
                out.append(f"| {r['plant']} | {r['controller']} | {r['diverged']} | | |")
            else:
                out.append(f"| {r['plant']} | {r['controller']} | {r['peak_pct']:.3f} |"
                           f" {r['max_abs_u_V']:.3g} | {r['at_limit']:.3f} |")
        out.append("")
    return "\n".join(out)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sections", default="force,sweep,strain",
                    help="comma-separated: force, sweep, strain, diagnose (default: the first three)")
    ap.add_argument("--seeds", default="0,1,2", help="noise seeds (default 0,1,2)")
    ap.add_argument("-o", "--out", type=Path, help="directory for bench_modes.json and .md")
    ap.add_argument("--tune", action="store_true",
                    help="sweep: also robust-tune each backstepping design (tuning.tune; the"
                         " first solve compiles, the second is the warm time); force: the"
                         " richest Case 1 design tuned with the default options")
    args = ap.parse_args(argv)
    sections = [s.strip() for s in args.sections.split(",") if s.strip()]
    bad = [s for s in sections if s not in ("force", "sweep", "strain", "diagnose")]
    if bad:
        print(f"bench_modes: --sections: unknown {', '.join(bad)}; allowed: force, sweep, strain,"
              f" diagnose",
              file=sys.stderr)
        return 2
    try:
        seeds = [int(s) for s in args.seeds.split(",")]
    except ValueError:
        print(f"bench_modes: --seeds: expected comma-separated integers, got {args.seeds!r}",
              file=sys.stderr)
        return 2
    rig = paper_rig()
    t_start = time.perf_counter()

    def log(msg: str) -> None:
        print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", file=sys.stderr, flush=True)

    tables = {"force": lambda r, s, lg: force_table(r, s, lg, tuned=args.tune),
              "sweep": lambda r, s, lg: sweep_table(r, s, lg, tuned=args.tune),
              "strain": strain_table, "diagnose": diagnose_table}
    results = {name: tables[name](rig, seeds, log) for name in sections}
    text = _markdown(results, seeds)
    print(text)
    if args.out is not None:
        args.out.mkdir(parents=True, exist_ok=True)
        for suffix, content in (("json", json.dumps(results, indent=1, default=str)), ("md", text)):
            target = args.out / f"bench_modes.{suffix}"
            fd, tmp = tempfile.mkstemp(dir=args.out, prefix=".bench_modes.")
            with os.fdopen(fd, "w") as fh:
                fh.write(content)
            os.replace(tmp, target)
        print(f"\nwrote {args.out / 'bench_modes.json'} and .md", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
