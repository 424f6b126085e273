"""Control modes (issue 18): the exported C per mode against the displacement law, and
force-mode tracking on the design-model plant.

For each mode (displacement, force from the load cell with and without the frame's
compliance in the design model, force from the chamber pressures, strain with the
frame), the richest design model, integral action and the spool estimator: ns per
``bs_step_measured`` in C (float and double, gcc -O2, the golden trajectory replayed,
best of ``--repeat`` rounds: bench_c.py's method) as a ratio to the displacement law's
in the same run, the operation count of the measured step and the Cortex-M4 code size.
Then the paper's 30 Hz test in force units (Case 1, 100-800 N) on the design model with
noise and 12-bit ADCs, per estimator, with the paper's gains (untuned): peak error in N
and % of the range. The validation-plant targets are the ``plants`` bench's.

Then strain control of the aluminium coupon on the two-chamber plant with the frame's
compliance and the extensometer (1 and 10 Hz, 0.1 % strain amplitude), the law with and
without ``+frame``; and force control of the steel bar at 10 Hz, 10-90 % of the capacity,
with one transducer's noise at a time.

    .venv/bin/python bench/bench_modes_design.py [--repeat 30] [--no-tracking] [--no-c]
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from pathlib import Path

import numpy as np
from bench_c import arm_text_bytes, c_ns_per_call  # run as bench/bench_modes_design.py: bench/ is on sys.path

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.export import export_c
from backstep.models import DesignModel, design_plant
from backstep.modes import ControlMode
from backstep.paper import PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import SineReference
from backstep.rig import paper_rig
from backstep.simulation import SimulationOptions, rest_position, simulate
from backstep.specimen import paper_case

#: (label, mode, design model, specimen: Case 1 unless named)
CASES: tuple[tuple[str, str, str, str | None], ...] = (
    ("displacement", "displacement", "orifice+leakage+friction", None),
    ("force (load cell)", "force", "orifice+leakage+friction", None),
    ("force (load cell, +frame)", "force", "orifice+leakage+friction+frame", None),
    ("force (A P_L)", "force-pressure", "orifice+leakage+friction", None),
    ("strain (+frame)", "strain", "orifice+leakage+friction+frame", None),
    ("force (steel bar, quasi-st.)", "force", "orifice+null+leakage+friction+frame+quasistatic",
     "steel_bar"),
    ("strain (coupon, quasi-st.)", "strain", "orifice+null+leakage+friction+frame+quasistatic",
     "aluminium_coupon"),
)


def mode_design(mode: str, model: str, estimator: str = "spool",
                specimen: str | None = None) -> Design:
    """The design of a case: Case 1 (or the named entry of the specimen set), integral
    action, the paper's gains and schedule."""
    from backstep.specimens import specimen_set

    rig = paper_rig()
    m = ControlMode.parse(mode)
    if m.kind == "strain" and specimen is None:
        # Case 1 deforms 0.9-1.7 mm over the 25 mm gauge (3.6-6.8 % strain): beyond the paper
        # rig's +-2 % extensometer, so a large-strain one (+-10 %) for this case.
        rig = dataclasses.replace(rig, sensors=dataclasses.replace(
            rig.sensors, extensometer_range_m_per_m=0.1))
    spec = paper_case(1, rig)
    if specimen is not None:
        entry = specimen_set(rig)[specimen]
        kf = float(rig.values(("frame_stiffness_N_per_m",))[0])
        spec = entry.gauge_model(kf)[0] if m.kind == "strain" else entry.design
    dm = DesignModel.parse(model)
    ctrl = BacksteppingController(spec, schedule=PAPER_SCHEDULE.resized(
        5 - m.chain_drop(dm.quasi_static)), model=dm, integral=True,
        estimator=estimator, mode=m)  # type: ignore[arg-type]
    if m.kind == "displacement":
        return Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
    cap = rig.max_force_N
    if specimen is not None:
        ref = SineReference(10.0, 0.1 * cap, 0.9 * cap) if m.kind == "force" else \
            SineReference(10.0, -1e-3, 1e-3)
    else:
        ref = SineReference(30.0, 100.0, 800.0) if m.kind == "force" else \
            SineReference(30.0, 0.036, 0.068)  # Case 1 deformed 0.9..1.7 mm over the 25 mm gauge
    x1 = rest_position(ctrl, ref.evaluate(np.array([0.0]))[:, 0], ctrl.parameters(rig))
    x0 = design_plant(rig, spec, ctrl.model, extensometer=m.n_measured > 4).rest_state(x1)
    return Design(rig, ctrl, ref, tuple(float(v) for v in x0))  # type: ignore[arg-type]


def c_table(repeat: int) -> None:
    print("exported C per mode: richest design model, integral, spool estimator, gcc -O2;"
          " ratio to the displacement law in this run")
    print(f"{'mode':28s} {'ops':>6s} {'f32 ns':>8s} {'ratio':>6s} {'f64 ns':>8s} {'ratio':>6s}"
          f" {'M4 text B':>10s}")
    base: dict[str, float] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for label, mode, model, specimen in CASES:
            d = mode_design(mode, model, specimen=specimen)
            row = {}
            ops = None
            for prec in ("float32", "float64"):
                folder = Path(tmp) / f"{mode}_{model}_{prec}".replace("+", "_")
                exp = export_c(d, folder, precision=prec, analyse=False)  # type: ignore[arg-type]
                ops = exp.manifest["operation_counts"]["measured"]
                row[prec] = c_ns_per_call(folder, repeat)
                if prec == "float32":
                    text = arm_text_bytes(folder)
            if label == "displacement":
                base = dict(row)
            print(f"{label:28s} {ops:6d} {row['float32']:8.1f} {row['float32'] / base['float32']:6.2f}"
                  f" {row['float64']:8.1f} {row['float64'] / base['float64']:6.2f}"
                  f" {text if text is not None else 'n/a':>10}")


def tracking_table() -> None:
    rig = paper_rig()
    print("\nforce control on the design model: Case 1, 30 Hz sine 100-800 N, noise and 12-bit"
          " ADCs, 0.5 s, the paper's gains (untuned), richest model + frame, integral")
    print(f"{'estimator':10s} {'peak N':>8s} {'% range':>8s} {'RMS N':>7s} {'max|u| V':>9s}"
          f" {'wall s':>7s}")
    for est in ("observer", "spool", "kalman"):
        d = mode_design("force", "orifice+leakage+friction+frame", est)
        t0 = time.perf_counter()
        res = simulate(rig, d.controller, d.reference, options=SimulationOptions(
            duration_s=0.5, noise=True, quantise=True, initial_state=d.initial_state))
        m = res.metrics
        print(f"{est:10s} {m.steady_state_peak_error_output:8.3f}"
              f" {100 * m.peak_error_fraction_of_range:8.3f} {m.rms_error_output:7.3f}"
              f" {m.max_abs_u_V:9.3f} {time.perf_counter() - t0:7.2f}")


def strain_table() -> None:
    from backstep.specimens import aluminium_coupon
    from backstep.validation import TwoChamberOptions, validation_plant

    rig = paper_rig()
    coupon = aluminium_coupon()
    kf = rig.value("frame_stiffness_N_per_m")
    gauge_spec, kf_design = coupon.gauge_model(kf)  # the coupon outside the gauge joins the frame
    rig_d = rig.with_parameters(frame_stiffness_N_per_m=kf_design)
    plant = validation_plant(rig, coupon.truth, options=TwoChamberOptions(
        frame_stiffness_N_per_m=kf, extensometer=True))
    print("\nstrain control, aluminium coupon, two-chamber plant + frame + extensometer, noise,"
          " Kalman, integral, the paper's gains (untuned), +-0.1 % strain")
    for f in (1.0, 10.0):
        ref = SineReference(f, -1e-3, 1e-3)
        for model in ("orifice+leakage+friction+frame", "orifice+leakage+friction"):
            c = BacksteppingController(gauge_spec, model=DesignModel.parse(model), integral=True,
                                       estimator="kalman", mode=ControlMode("strain"))
            m = simulate(rig_d, c, ref, plant=plant, options=SimulationOptions(
                duration_s=5.0 / f + 0.5 if f < 5 else 1.0, noise=True, quantise=True)).metrics
            print(f"  {f:4g} Hz {model:32s} peak {1e6 * m.steady_state_peak_error_output:7.1f} ue"
                  f" ({100 * m.peak_error_fraction_of_range:.3g} % of range)")


def steel_table() -> None:
    import dataclasses

    from backstep.specimens import steel_bar

    base = paper_rig()
    bar = steel_bar()
    ref = SineReference(10.0, 0.1 * base.max_force_N, 0.9 * base.max_force_N)
    print("\nforce control, steel bar, design model (+frame), 10 Hz 10-90 % of capacity, Kalman,"
          " position from the load cell, the paper's gains: one transducer's noise at a time")
    names = ("displacement_noise_m", "pressure_noise_Pa", "spool_noise", "force_noise_N",
             "adc_step_V")
    for keep in (None, *names, "all"):
        kw = {n: (getattr(base.sensors, n) if keep in (n, "all") else 0.0) for n in names}
        rig = dataclasses.replace(base, sensors=dataclasses.replace(base.sensors, **kw))
        c = BacksteppingController(bar.design, model=DesignModel.parse(
            "orifice+leakage+friction+frame"), integral=True, estimator="kalman",
            mode=ControlMode("force"), position_from_load_cell=True)
        p = c.parameters(rig)
        x1 = rest_position(c, ref.evaluate(np.array([0.0]))[:, 0], p)
        x0 = tuple(float(v) for v in design_plant(rig, bar.design, c.model).rest_state(x1))
        m = simulate(rig, c, ref, options=SimulationOptions(
            duration_s=0.6, noise=True, quantise=True, initial_state=x0)).metrics
        print(f"  {keep or 'none':22s} {100 * m.peak_error_fraction_of_range:7.3f} % of range,"
              f" max |u| {m.max_abs_u_V:.3g} V")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=30, help="timing rounds (best is kept)")
    ap.add_argument("--no-tracking", action="store_true")
    ap.add_argument("--no-c", action="store_true")
    args = ap.parse_args()
    if not args.no_c:
        c_table(args.repeat)
    if not args.no_tracking:
        tracking_table()
        strain_table()
        steel_table()


if __name__ == "__main__":
    main()
