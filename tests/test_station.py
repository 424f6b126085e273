"""The exported test station: bumpless switching, every detector and action, NaN latching,
the program's counters and peak/valley records, a fracture in closed loop, strict and
Cortex-M4 builds, the phase accumulator over a long run.

The closed-loop tests run the exported station C itself (``simulate_station``); the
detectors are checked against the small Python reference below, an independent reading of
their definitions, on the signals the C saw. The breaking specimen is the validation plant's
(``ValidationSpecimen.fracture_force_N``), and the station is run with two displacement
designs (force designs do not export yet).
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.export import controller_functions
from backstep.models import DesignModel
from backstep.paper import paper_initial_state, paper_reference
from backstep.program import Program, Segment, phase_fraction
from backstep.rig import paper_rig
from backstep.specimen import paper_case
from backstep.station import (
    Detector,
    Station,
    StationMode,
    _handover_function,
    export_station,
    simulate_station,
    station_events,
)
from backstep.validation import ValidationSpecimen, validation_plant

STRICT = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
FLOAT_STRICT = ["-Wdouble-promotion", "-Wfloat-conversion"]
CORTEX_M4 = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb"]
MEAN, AMP, FREQ = 1.4e-3, 0.4e-3, 10.0
FS = 5000.0


@pytest.fixture(scope="module")
def designs() -> tuple[Design, Design]:
    rig = paper_rig()
    spec = paper_case(1, rig)
    model = DesignModel.parse("orifice")
    a = BacksteppingController(spec, gains=(900.0,) * 5, integral=True, estimator="spool",
                               model=model)
    b = BacksteppingController(spec, gains=(600.0, 700.0, 700.0, 700.0, 700.0), integral=True,
                               estimator="observer", model=model)
    return (Design(rig, a, paper_reference(rig), paper_initial_state(rig)),
            Design(rig, b, paper_reference(rig), paper_initial_state(rig)))


@pytest.fixture(scope="module")
def station(designs: tuple[Design, Design]) -> Station:
    return Station((StationMode("disp", designs[0], safe_level=1.0e-3),
                    StationMode("soft", designs[1], safe_level=1.0e-3)),
                   hold_mode="disp", blend_time_s=0.01, ramp_time_s=0.05)


@pytest.fixture(scope="module")
def plant(designs: tuple[Design, Design]):  # type: ignore[no-untyped-def]
    d = designs[0]
    return validation_plant(d.rig, ValidationSpecimen(backbone=d.specimen))


def _program(*modes: str, cycles: int = 4, high: float = MEAN) -> Program:
    segs = [Segment("ramp", modes[0], level=high, duration_s=0.05)]
    segs += [Segment("cyclic", m, mean=high, amplitude=AMP, frequency_Hz=FREQ, cycles=cycles)
             for m in modes]
    return Program((*segs, Segment("end", modes[-1])))


# --- values (no compiler) ---------------------------------------------------------------------

def test_detector_options_are_validated() -> None:
    with pytest.raises(ValueError, match="action: expected one of"):
        Detector("range", "position", "explode", upper=1.0)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="lower: expected below upper"):
        Detector("range", "position", "fault", lower=2.0, upper=1.0)
    with pytest.raises(ValueError, match="range: expected lower and/or upper"):
        Detector("range", "force", "fault")
    with pytest.raises(ValueError, match="fraction: expected in"):
        Detector("drop", "force", "displacement-hold", fraction=1.5, time_s=1e-3, min_peak=100)
    with pytest.raises(ValueError, match="signal: a stuck detector watches the command"):
        Detector("stuck", "force", "fault", time_s=1e-3)
    with pytest.raises(ValueError, match="time_s: expected a positive duration"):
        Detector("constant", "pressure", "fault")
    with pytest.raises(ValueError, match="min_motion_m: expected a positive number"):
        Detector("stiffness", "force", "fault", time_s=1e-3, min_stiffness_N_per_m=1e5)
    with pytest.raises(ValueError, match="a stiffness detector reads the load-cell force"):
        Detector("stiffness", "position", "fault", time_s=1e-3, min_stiffness_N_per_m=1e5,
                 min_motion_m=1e-5)


def test_station_is_one_rig_and_holds_in_displacement(designs: tuple[Design, Design]) -> None:
    import dataclasses

    d0, d1 = designs
    fast = dataclasses.replace(d1, rig=dataclasses.replace(
        d1.rig, limits=dataclasses.replace(d1.rig.limits, sample_rate_Hz=10_000.0)))
    with pytest.raises(ValueError, match="one rig, one loop rate"):
        Station((StationMode("a", d0), StationMode("b", fast)))
    with pytest.raises(ValueError, match="hold_mode: expected one of"):
        Station((StationMode("a", d0),), hold_mode="b")
    with pytest.raises(ValueError, match="a drop window of at most 32 samples"):
        Station((StationMode("a", d0),), (Detector("drop", "force", "fault", fraction=0.5,
                                                   time_s=0.01, min_peak=10.0),))


def test_handover_solves_the_integral_for_the_command(designs: tuple[Design, Design]) -> None:
    d = designs[1]
    f = controller_functions(d, "t")["measured"]
    names = d.controller.structure.state_names
    h = _handover_function(f, names, "t")
    rng = np.random.default_rng(3)
    xc = np.array([1.3e-3, 0.01, 2e5, 200.0, 1e-6, 0.1])[:len(names)]
    y = np.array([1.31e-3, 2.1e5, 0.001, 210.0])
    yr = np.array([1.3e-3, 0.02, -1.0, 0.0, 0.0])
    C, sched = d.controller.gain_vector(), d.controller.schedule_vector()
    for target in rng.uniform(-2.0, 2.0, 5):
        xc_new = np.asarray(h(xc, y, yr, 1.0, C, sched, target)).ravel()
        u_cmd = float(f(xc_new, y, yr, 1.0, C, sched)[1])
        assert abs(u_cmd - target) < 1e-9 * max(1.0, abs(target))
        changed = np.nonzero(xc_new != xc)[0]
        assert list(changed) == [names.index("xi")]  # only the integral state moves


# --- closed loop through the station C --------------------------------------------------------

@pytest.mark.codegen
def test_program_counts_cycles_and_records_peak_valley(station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    prog = _program("disp", "soft", cycles=5)
    run = simulate_station(station, plant, prog.duration_s(FS) + 0.02, program=prog)
    step, mod = phase_fraction(FREQ, FS)
    assert (step, mod) == (1, 500)
    # Segment 1 starts after the 250-sample ramp; each cyclic block is 5 x 500 samples.
    starts = [int(np.argmax(run.segment == i)) for i in range(4)]
    assert starts == [0, 250, 250 + 2500, 250 + 5000]
    assert int(run.cycles[-1]) == 10
    pv = run.peak_valley
    assert pv.shape[1] == 10 and list(pv[0]) == list(range(1, 11))
    assert list(pv[1]) == [1] * 5 + [2] * 5
    # Peaks and valleys of the measured position: the reference's within the tracking error.
    assert np.all(np.abs(pv[2, 1:] - (MEAN + AMP)) < 2e-5)
    assert np.all(np.abs(pv[3, 1:] - (MEAN - AMP)) < 2e-5)
    ev = station_events(run, station, prog)
    assert [e.sample for e in ev if e.kind == "switch"] == [2750]
    assert [e.kind for e in ev].count("end") == 1


@pytest.mark.codegen
def test_float32_station_runs_the_same_program(station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    """The DSP's precision in the loop: the same events, the command within float32's
    rounding of the float64 station's."""
    prog = _program("disp", "soft", cycles=2)
    dur = prog.duration_s(FS)
    r64 = simulate_station(station, plant, dur, program=prog)
    r32 = simulate_station(station, plant, dur, program=prog, precision="float32")
    assert np.array_equal(r64.mode, r32.mode) and np.array_equal(r64.segment, r32.segment)
    assert int(r32.cycles[-1]) == 4 and r32.peak_valley.shape[1] == 4
    assert np.max(np.abs(r32.u - r64.u)) < 1e-3 * np.max(np.abs(r64.u))
    assert np.max(np.abs(r32.x[0] - r64.x[0])) < 1e-7


@pytest.mark.codegen
def test_switch_is_bumpless(station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    """disp -> soft -> disp during a 10 Hz test: the command changes by <= 1 % of u_max in
    the sample of the switch, and the output differs from the run without switches by <= 0.5 %
    of its range over the 25 samples after it."""
    prog = _program("disp", "soft", "disp", cycles=3)
    same = _program("disp", "disp", "disp", cycles=3)
    dur = prog.duration_s(FS)
    run = simulate_station(station, plant, dur, program=prog)
    ref = simulate_station(station, plant, dur, program=same)
    switches = np.nonzero(np.diff(run.mode))[0] + 1
    assert list(switches) == [250 + 1500, 250 + 3000]
    u_max = station.rig.limits.u_max_V
    for k in switches:
        assert abs(run.u[k] - run.u[k - 1]) <= 0.01 * u_max
        # The reference stays continuous with all derivatives (the blend's purpose).
        assert np.allclose(run.yr[:, k], ref.yr[:, k], rtol=0, atol=1e-9 * np.array(
            [1, 1e3, 1e6, 1e9, 1e12]))
        # The output: no transient from the switch itself (the first 5 ms after it; later
        # the soft design's own, larger, tracking error shows).
        assert np.max(np.abs(run.x[0, k:k + 25] - ref.x[0, k:k + 25])) <= 0.005 * 2 * AMP


@pytest.mark.codegen
def test_set_mode_continues_the_program_on_the_same_output(station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    prog = _program("disp", cycles=4)
    run = simulate_station(station, plant, prog.duration_s(FS), program=prog,
                           commands={900: "mode:soft"})
    assert run.mode[899] == 0 and np.all(run.mode[900:] == 1)
    assert int(run.cycles[-1]) == 4  # the program ran on
    assert abs(run.u[900] - run.u[899]) < 0.01 * station.rig.limits.u_max_V


def _first_trips(det: list[Detector], y: np.ndarray, yr: np.ndarray, u: np.ndarray,
                 u_max: float) -> list[int | None]:
    """The Python reference: the first sample each detector trips on these signals."""
    out: list[int | None] = []
    n = y.shape[1]
    for d in det:
        idx = {"position": 0, "pressure": 1, "spool": 2, "force": 3}
        if d.signal == "error":
            v = y[0] - yr[0]
        elif d.signal == "command":
            v = np.concatenate([[0.0], u[:-1]])
        else:
            v = y[idx[d.signal]]
        first = None
        count = 0
        window: list[float] = []
        N = d.samples(FS)
        for k in range(n):
            if d.kind == "range":
                lo = -np.inf if d.lower is None else d.lower
                hi = np.inf if d.upper is None else d.upper
                hit = not lo <= v[k] <= hi
            elif d.kind == "constant":
                count = count + 1 if k > 0 and v[k] == v[k - 1] else 0
                hit = count >= N
            elif d.kind == "stuck":
                count = count + 1 if abs(v[k]) >= u_max else 0
                hit = count >= N
            elif d.kind == "stiffness":
                assert d.min_motion_m is not None and d.min_stiffness_N_per_m is not None
                dx = abs(y[0, k] - y[0, k - N]) if k >= N else 0.0
                dF = abs(y[3, k] - y[3, k - N]) if k >= N else 0.0
                hit = k >= N and dx >= d.min_motion_m and dF < d.min_stiffness_N_per_m * dx
            else:
                peak = max(window) if window else 0.0
                hit = bool(window) and peak >= d.min_peak and abs(v[k]) < (1 - d.fraction) * peak
                window = (window + [abs(v[k])])[-N:]
            if hit:
                first = k
                break
        out.append(first)
    return out


def _trip_samples(run, n_det: int) -> list[int | None]:  # type: ignore[no-untyped-def]
    out: list[int | None] = []
    for i in range(n_det):
        hit = np.nonzero(run.tripped >> i & 1)[0]
        out.append(int(hit[0]) if hit.size else None)
    return out


@pytest.mark.codegen
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_every_detector_trips_at_the_sample_its_threshold_is_crossed(station: Station, plant,
                                                                     seed: int) -> None:  # type: ignore[no-untyped-def]
    """Random thresholds; every detector 'indicate' so the loop is the same as without them;
    the C's first trip sample equals the reference's (same sample, not merely within one)."""
    rng = np.random.default_rng(seed)
    prog = _program("disp", cycles=6)
    dur = prog.duration_s(FS)
    n = int(round(dur * FS))
    k0 = int(rng.integers(1000, 1500))
    inject = {1: np.full(n, np.nan), 3: np.full(n, np.nan), 0: np.full(n, np.nan)}
    inject[1][k0:k0 + 600] = 3.0e5 + rng.uniform(-1e4, 1e4)   # broken pressure cable
    kd = int(rng.integers(1600, 1700))
    inject[3][kd:kd + 20] = rng.uniform(0.0, 200.0)            # the force collapses
    kf = int(rng.integers(1800, 1900))
    inject[3][kf:kf + 30] = 350.0                              # a force frozen, piston moving
    ks = int(rng.integers(2000, 2100))
    inject[0][ks:ks + 40] = 4.0e-3                             # a position 2.6 mm off
    det = [
        Detector("range", "position", "indicate", upper=float(rng.uniform(1.5e-3, 1.75e-3))),
        Detector("range", "position", "indicate", lower=float(rng.uniform(1.05e-3, 1.3e-3))),
        Detector("range", "error", "indicate", lower=-float(rng.uniform(2e-6, 2e-5)),
                 upper=float(rng.uniform(2e-6, 2e-5))),
        Detector("range", "force", "indicate", upper=float(rng.uniform(400.0, 700.0))),
        Detector("range", "pressure", "indicate", lower=float(rng.uniform(2.5e5, 6e5))),
        Detector("range", "command", "indicate", upper=float(rng.uniform(0.05, 0.2))),
        Detector("constant", "pressure", "indicate", time_s=float(rng.uniform(0.01, 0.1))),
        Detector("drop", "force", "indicate", fraction=float(rng.uniform(0.3, 0.6)),
                 time_s=float(rng.integers(2, 33)) / FS, min_peak=float(rng.uniform(150, 250))),
        Detector("stuck", "command", "indicate", time_s=float(rng.integers(1, 5)) / FS),
        Detector("stiffness", "force", "indicate", time_s=float(rng.integers(2, 17)) / FS,
                 min_stiffness_N_per_m=float(rng.uniform(1e4, 1e5)),
                 min_motion_m=float(rng.uniform(2e-6, 5e-6))),
    ]
    run = simulate_station(station, plant, dur, program=prog, detectors=tuple(det),
                           inject=inject, initial_state=plant.rest_state(MEAN))
    assert run.diverged_at is None
    expected = _first_trips(det, run.y, run.yr, run.u, station.rig.limits.u_max_V)
    assert all(e is not None and e > 0 for e in expected), str((expected, _trip_samples(run, len(det))))
    assert _trip_samples(run, len(det)) == expected


@pytest.mark.codegen
def test_nan_latches_zero_volts_until_reset(station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    prog = _program("disp", cycles=3)
    run = simulate_station(station, plant, 0.5, program=prog,
                           commands={1000: "nan", 1500: "reset"})
    assert np.all(run.u[1000:1500] == 0.0) and np.all(run.status[1000:1500] == -1)
    assert run.u[999] != 0.0 and np.all(run.status[:1000] >= 0)
    # After the reset the controller restarts and holds where the piston is.
    assert np.all(run.status[1500:] >= 0) and np.any(run.u[1500:] != 0.0)
    assert np.ptp(run.yr[0, 1500:]) == 0.0
    assert abs(run.x[0, -1] - run.y[0, 1500]) < 2e-5


@pytest.mark.codegen
@pytest.mark.parametrize("action", ["indicate", "hold", "ramp", "displacement-hold", "fault"])
def test_each_action(station: Station, plant, action: str) -> None:  # type: ignore[no-untyped-def]
    """An upper position limit in the soft mode, crossed in the second cycle."""
    prog = _program("soft", cycles=4)
    limit = MEAN + 0.8 * AMP
    det = (Detector("range", "position", action, upper=limit),)  # type: ignore[arg-type]
    run = simulate_station(station, plant, prog.duration_s(FS), program=prog, detectors=det)
    k = int(np.argmax(run.tripped & 1))
    assert k > 250 and run.y[0, k] > limit and np.all(run.y[0, :k] <= limit)
    after = slice(k + 1, None)
    if action == "indicate":
        assert int(run.cycles[-1]) == 4 and np.all(run.action[k:] == 1)
    elif action == "hold":
        assert run.cycles[-1] == run.cycles[k]  # paused
        blend = int(station.blend_time_s * FS)
        assert np.ptp(run.yr[0, k + blend:]) == 0.0 and np.all(run.mode == 1)
    elif action == "ramp":
        ramp = int(station.ramp_time_s * FS)
        assert np.all(run.yr[0, k + ramp:] == pytest.approx(1.0e-3, abs=1e-15))
        assert abs(run.x[0, -1] - 1.0e-3) < 2e-5
    elif action == "displacement-hold":
        assert np.all(run.mode[k:] == 0) and np.all(run.mode[:k] == 1)
        assert np.all(run.yr[0, k:] == run.y[0, k])
        assert np.max(np.abs(run.x[0, after] - run.y[0, k])) < 0.1e-3
    else:
        assert np.all(run.u[k:] == 0.0) and np.all(run.status[k:] == -3)
        assert np.all(run.u[:k] != 0.0)


@pytest.mark.codegen
@pytest.mark.parametrize("kind", ["drop", "stiffness"])
def test_fracture_is_detected_and_the_piston_held(station: Station, plant, kind: str) -> None:  # type: ignore[no-untyped-def]
    """Cyclic displacement test up to ~1.9 mm on Case 1 (~900 N): the specimen breaks at
    800 N; the force-drop (or the stiffness-collapse) detector moves to displacement hold."""
    d = station.modes[0].design
    broken = validation_plant(d.rig, ValidationSpecimen(backbone=d.specimen,
                                                        fracture_force_N=800.0,
                                                        residual_friction_N=5.0))
    prog = _program("disp", cycles=4, high=1.45e-3)
    prog = Program(tuple(Segment(s.kind, s.mode, level=s.level, duration_s=s.duration_s,
                                 mean=s.mean, amplitude=0.45e-3 if s.kind == "cyclic" else 0.0,
                                 frequency_Hz=s.frequency_Hz, cycles=s.cycles)
                         for s in prog.segments))
    det = (Detector("drop", "force", "displacement-hold", fraction=0.5, time_s=2e-3,
                    min_peak=300.0) if kind == "drop" else
           Detector("stiffness", "force", "displacement-hold", time_s=2e-3,
                    min_stiffness_N_per_m=5e4, min_motion_m=2e-5),)
    # Started at the mean: Case 1's stiffness has its minimum near 0.8 mm (where the design
    # starts), which a stiffness detector cannot tell from a failure.
    run = simulate_station(station, broken, prog.duration_s(FS), program=prog, detectors=det,
                           noise=True, quantise=True, initial_state=broken.rest_state(1.45e-3))
    assert run.diverged_at is None
    k_break = int(np.argmax(run.x[broken.state_names.index("damage")] > 0))
    k_det = int(np.argmax(run.tripped & 1))
    assert 0 < k_break <= k_det <= k_break + 25
    x_break, x_det = run.x[0, k_break], run.y[0, k_det]
    # The force drop sees the break at once: the piston held within 0.5 mm of where it
    # broke (the target). The stiffness collapse needs the piston to move first:
    # held where it was detected.
    if kind == "drop":
        assert np.max(np.abs(run.x[0, k_det:] - x_break)) < 0.5e-3
    else:
        assert 0.2e-3 < abs(x_det - x_break) < 0.5e-3
        assert np.max(np.abs(run.x[0, k_det:] - x_det)) < 0.5e-3
        assert abs(run.x[0, -1] - x_det) < 2e-5
    assert np.all(np.abs(run.u[k_det:]) < station.rig.limits.u_max_V)
    assert np.all(run.mode[k_det:] == 0) and np.all(run.action[k_det:] == 4)


# --- the C itself -----------------------------------------------------------------------------

_MAIN = r"""
#include <stdio.h>
#include "bs_station.h"
int main(void) {
  static bs_station s;
  bs_st_real y[4] = {1.3e-3f, 2.0e5f, 0.0f, 220.0f};
  bs_st_real u = 0.0f;
  bs_peak_valley rec;
  int k, rc = bs_station_init(&s, 0, bs_station_detectors, bs_station_n_detectors,
                              bs_station_program, bs_station_n_segments);
  bs_program_start(&s);
  for (k = 0; k < 100; ++k) rc |= bs_station_step(&s, y, &u);
  rc |= bs_set_mode(&s, 1);
  rc |= bs_station_step(&s, y, &u);
  bs_fault_reset(&s);
  while (bs_peak_valley_read(&s, &rec)) {}
  return rc < 0 ? 1 : 0;
}
"""


def _export(station: Station, tmp: Path, precision: str) -> Path:
    prog = _program("disp", "soft")
    det = (Detector("range", "position", "fault", lower=0.0, upper=3e-3),
           Detector("drop", "force", "displacement-hold", fraction=0.5, time_s=2e-3,
                    min_peak=300.0))
    st = Station(station.modes, det, station.hold_mode, station.blend_time_s,
                 station.ramp_time_s)
    out = tmp / precision
    export_station(st, out, prog, precision=precision)  # type: ignore[arg-type]
    return out


@pytest.mark.codegen
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_exported_station_builds_strict_and_runs(station: Station, tmp_path: Path,
                                                 precision: str) -> None:
    folder = _export(station, tmp_path, precision)
    main = folder / "main.c"
    main.write_text(_MAIN if precision == "float32" else _MAIN.replace("f,", ",")
                    .replace("f};", "};").replace("0.0f;", "0.0;"))
    flags = STRICT + (FLOAT_STRICT if precision == "float32" else [])
    srcs = [str(folder / f) for f in ("bs_station.c", "bs_station_casadi.c", "bs_program.c")]
    proc = subprocess.run(["gcc", *flags, "-I", str(folder), "-o", str(folder / "main"), *srcs,
                           str(main), "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    assert subprocess.run([str(folder / "main")]).returncode == 0


@pytest.mark.codegen
def test_float32_station_cross_compiles_for_cortex_m4_without_double(station: Station,
                                                                     tmp_path: Path) -> None:
    gcc = shutil.which("arm-none-eabi-gcc")
    assert gcc is not None, "arm-none-eabi-gcc not found: install gcc-arm-none-eabi"
    folder = _export(station, tmp_path, "float32")
    (folder / "main.c").write_text(_MAIN)
    flags = STRICT + FLOAT_STRICT + CORTEX_M4
    objs = []
    for f in ("bs_station.c", "bs_station_casadi.c", "bs_program.c"):
        obj = tmp_path / (f + ".o")
        proc = subprocess.run([gcc, *flags, "-c", str(folder / f), "-o", str(obj)],
                              capture_output=True, text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr
        objs.append(str(obj))
    elf = tmp_path / "station.elf"
    proc = subprocess.run([gcc, *flags, "--specs=nosys.specs", "-I", str(folder), "-o", str(elf),
                           str(folder / "main.c"), *objs, "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    symbols = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True,
                             check=True).stdout.split()
    assert not [s for s in symbols if s.startswith("__aeabi_d")]
    double_libm = {"sin", "cos", "tan", "tanh", "sqrt", "exp", "log", "pow", "fabs", "fmin",
                   "fmax", "atan", "atan2", "sinh", "cosh", "floor", "ceil"}
    assert not double_libm & set(symbols), double_libm & set(symbols)
    assert "sinf" in symbols and "cosf" in symbols


_PHASE_MAIN = r"""
#include <stdio.h>
#include "bs_station.h"
int main(int argc, char **argv) {
  static bs_station s;
  bs_segment seg[2] = {{BS_SEG_CYCLIC, 0, 0.0, 0UL, 0.0, 1.0, 188.49555921538757, %(step)dUL,
                        %(mod)dUL, %(cycles)dUL, BS_WAVE_SINE, 0.0, 0.0},
                       {BS_SEG_END, 0, 0.0, 0UL, 0.0, 0.0, 0.0, 0UL, 1UL, 0UL, BS_WAVE_SINE, 0.0, 0.0}};
  unsigned long long k, n = %(samples)dULL, closed = 0ULL;
  (void)argc; (void)argv;
  if (bs_station_init(&s, 0, 0, 0, seg, 2) != 0) return 2;
  bs_program_start(&s);
  for (k = 0ULL; k < n; ++k) closed += (unsigned long long)bs_program_advance(&s);
  printf("%%llu %%lu %%d %%lu\n", closed, s.cycles, s.segment, s.phase);
  return 0;
}
"""


@pytest.mark.codegen
def test_phase_accumulator_counts_every_cycle_exactly(station: Station, tmp_path: Path) -> None:
    """10^6 cycles at 30 Hz (1.67e8 samples) of the C's own counters: every cycle counted,
    the segment ended at the sample the last one closed, the phase exactly where the integer
    arithmetic puts it (within one sample's step of the cycle boundary)."""
    folder = _export(station, tmp_path, "float64")
    step, mod = phase_fraction(30.0, FS)
    cycles = 10**6
    samples = -(-cycles * mod // step)  # the sample at which the last cycle closes
    (folder / "phase.c").write_text(_PHASE_MAIN % {"step": step, "mod": mod, "cycles": cycles,
                                                   "samples": samples})
    srcs = [str(folder / f) for f in ("bs_station.c", "bs_station_casadi.c", "bs_program.c")]
    exe = folder / "phase"
    proc = subprocess.run(["gcc", *STRICT, "-I", str(folder), "-o", str(exe), *srcs,
                           str(folder / "phase.c"), "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    out = subprocess.run([str(exe)], capture_output=True, text=True, check=True).stdout.split()
    # The phase left over is exactly samples * f/fs - cycles: less than one sample's step.
    assert [int(v) for v in out] == [cycles, cycles, 1, samples * step - cycles * mod]
    assert 0 <= samples * step - cycles * mod < step


_TWIN_MAIN = r"""
#include <stdio.h>
#include <string.h>
#include "bs_station.h"
/* The exported table runs as generated code; a copy of it through the generic loop. Both
   must give the same trips and commands, sample for sample. */
int main(void) {
  static bs_station a, b;
  static bs_detector copy[BS_ST_MAX_DETECTORS];
  bs_st_real y[4], ua, ub;
  unsigned long seed = 12345UL, k, all = 0UL;
  int ra, rb, bad = 0, trips = 0;
  memcpy(copy, bs_station_detectors, sizeof(bs_detector) * (size_t)bs_station_n_detectors);
  if (bs_station_init(&a, 0, bs_station_detectors, bs_station_n_detectors, bs_station_program,
                      bs_station_n_segments) != 0) return 2;
  if (bs_station_init(&b, 0, copy, bs_station_n_detectors, bs_station_program,
                      bs_station_n_segments) != 0) return 2;
  bs_program_start(&a);
  bs_program_start(&b);
  for (k = 0UL; k < 20000UL; ++k) {
    double r;
    seed = seed * 1103515245UL + 12345UL;
    r = (double)((seed >> 8) & 0xffffUL) / 65536.0 - 0.5;
    y[0] = (bs_st_real)(1.3e-3 + 2e-4 * r + ((k / 3000UL) % 2UL) * 4e-4);
    y[1] = (k > 6000UL && k < 7000UL) ? (bs_st_real)3e5 : (bs_st_real)(2e5 + 1e5 * r);
    y[2] = (bs_st_real)(0.01 * r);
    y[3] = (k > 9000UL && k < 9100UL) ? (bs_st_real)10.0 : (bs_st_real)(400.0 + 300.0 * r);
    ra = bs_station_step(&a, y, &ua);
    rb = bs_station_step(&b, y, &ub);
    if (ra != rb || ua != ub || a.tripped != b.tripped) ++bad;
    all |= a.tripped;
    if (a.tripped != 0UL && k % 4000UL == 0UL) { bs_fault_reset(&a); bs_fault_reset(&b); ++trips; }
  }
  printf("%d %d %lu\n", bad, trips, all);
  return 0;
}
"""


@pytest.mark.codegen
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_exported_table_code_equals_the_generic_loop(station: Station, tmp_path: Path,
                                                     precision: str) -> None:
    det = (Detector("range", "position", "indicate", upper=1.6e-3),
           Detector("range", "position", "indicate", lower=1.25e-3, upper=1.9e-3),
           Detector("range", "error", "indicate", lower=-1e-4, upper=1e-4),
           Detector("range", "command", "indicate", lower=-5.0),
           Detector("constant", "pressure", "indicate", time_s=0.05),
           Detector("stuck", "command", "indicate", time_s=4e-4),
           Detector("drop", "force", "indicate", fraction=0.5, time_s=2e-3, min_peak=300.0),
           # the same window: one position counter for both in the generated code
           Detector("drop", "force", "indicate", fraction=0.3, time_s=2e-3, min_peak=500.0),
           Detector("drop", "pressure", "indicate", fraction=0.4, time_s=3e-3, min_peak=2.5e5),
           Detector("stiffness", "force", "indicate", time_s=2e-3, min_stiffness_N_per_m=1e5,
                    min_motion_m=1e-5))
    st = Station(station.modes, det, station.hold_mode, station.blend_time_s,
                 station.ramp_time_s)
    out = tmp_path / "c"
    export_station(st, out, _program("disp", "soft"), precision=precision)  # type: ignore[arg-type]
    src = (out / "bs_station.c").read_text()
    assert "hits |= (unsigned long)((sig[0] > 1.6" in src  # limits compiled in
    assert "static unsigned long detect_exported(" in src  # beside detect(): inlined
    (out / "twin.c").write_text(_TWIN_MAIN)
    flags = STRICT + (FLOAT_STRICT if precision == "float32" else [])
    flags = [f for f in flags if f != "-Wfloat-conversion"]  # the harness's own literals
    srcs = [str(out / f) for f in ("bs_station.c", "bs_station_casadi.c", "bs_program.c")]
    exe = out / "twin"
    proc = subprocess.run(["gcc", *flags, "-Wno-double-promotion", "-I", str(out), "-o",
                           str(exe), *srcs, str(out / "twin.c"), "-lm"], capture_output=True,
                          text=True)
    assert proc.returncode == 0, proc.stderr
    bad, resets, tripped = (int(v) for v in subprocess.run(
        [str(exe)], capture_output=True, text=True, check=True).stdout.split())
    assert bad == 0 and resets >= 3 and tripped == 2 ** len(det) - 1  # every one tripped


def test_simulate_station_refuses_bad_arguments(station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(ValueError, match="duration_s: expected at least 2 samples"):
        simulate_station(station, plant, 1e-4)
    with pytest.raises(ValueError, match="detectors: expected at most 16"):
        simulate_station(station, plant, 0.01, detectors=(Detector(
            "range", "position", "fault", upper=1.0),) * 17)


@pytest.fixture(scope="module")
def force_station(designs: tuple[Design, Design]) -> Station:
    """Displacement and load-cell force control of the same rig and specimen."""
    from backstep.modes import ControlMode
    from backstep.reference import SineReference

    d = designs[0]
    f = BacksteppingController(d.specimen, integral=True, estimator="spool", model=d.controller.model,
                               mode=ControlMode.parse("force"))
    df = Design(d.rig, f, SineReference(10.0, 100.0, 700.0), d.initial_state)
    return Station((StationMode("disp", d, safe_level=1.0e-3),
                    StationMode("force", df, safe_level=200.0)), hold_mode="disp")


@pytest.mark.codegen
def test_switch_between_displacement_and_force_is_bumpless(force_station: Station, plant) -> None:  # type: ignore[no-untyped-def]
    """disp -> force -> disp during a 10 Hz test: the command changes by <= 1 % of u_max in
    the sample of the switch and the next; the new reference starts at the measured output
    (value; its derivatives the old reference's through the position) and the new mode's
    error stays within 0.5 % of the test's range over the 25 samples after (the issue's
    target; 0.76 % into force when only the measured rate was handed over)."""
    st = force_station
    prog = Program((Segment("ramp", "disp", level=MEAN, duration_s=0.05),
                    Segment("cyclic", "disp", mean=MEAN, amplitude=AMP, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("cyclic", "force", mean=400.0, amplitude=300.0, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("cyclic", "disp", mean=MEAN, amplitude=AMP, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("end", "disp")))
    run = simulate_station(st, plant, prog.duration_s(FS), program=prog)
    assert run.diverged_at is None and int(run.cycles[-1]) == 9
    switches = np.nonzero(np.diff(run.mode))[0] + 1
    assert list(switches) == [1750, 3250]
    u_max = st.rig.limits.u_max_V
    for k, ch, tol in ((switches[0], 3, 0.005 * 600.0), (switches[1], 0, 0.005 * 2 * AMP)):
        assert abs(run.u[k] - run.u[k - 1]) <= 0.01 * u_max
        assert abs(run.u[k + 1] - run.u[k]) <= 0.01 * u_max
        assert run.yr[0, k] == run.y[ch, k]  # the new reference starts at the measurement
        assert np.max(np.abs(run.y[ch, k:k + 25] - run.yr[0, k:k + 25])) <= tol


def test_reference_maps_hand_derivatives_through_the_position(force_station: Station) -> None:
    """ref_out is the chain rule of the design's output map (checked against finite
    differences of h(x(t)) along a sine), ref_in its inverse order by order."""
    from backstep.station import _output_map, _reference_maps

    d = force_station.modes[1].design
    ref_in, ref_out = _reference_maps(d, "t")
    h = _output_map(d)
    w, t0 = 2 * np.pi * FREQ, 0.013
    p = np.array([MEAN + AMP * np.sin(w * t0)] + [AMP * w**k * np.sin(w * t0 + k * np.pi / 2)
                                                  for k in range(1, 5)])
    r = np.asarray(ref_out(p[0], p)).ravel()

    def force(t: float) -> float:
        return float(h(MEAN + AMP * np.sin(w * t)))

    dt = 1e-5
    assert r[0] == pytest.approx(force(t0), rel=1e-12)
    assert r[1] == pytest.approx((force(t0 + dt) - force(t0 - dt)) / (2 * dt), rel=1e-6)
    assert r[2] == pytest.approx((force(t0 + dt) - 2 * force(t0) + force(t0 - dt)) / dt**2,
                                 rel=1e-4)
    np.testing.assert_allclose(np.asarray(ref_in(p[0], r)).ravel(), p, rtol=1e-9)


@pytest.mark.codegen
def test_fracture_in_force_control_is_held_in_displacement(force_station: Station) -> None:
    """The issue's case: force control of the two-chamber validation plant, the specimen
    breaks at 800 N; the force drop switches to displacement hold within 25 samples, the
    piston held within 0.5 mm of where it broke, no sample at the valve limit after."""
    st = force_station
    d = st.modes[0].design
    broken = validation_plant(d.rig, ValidationSpecimen(backbone=d.specimen,
                                                        fracture_force_N=800.0,
                                                        residual_friction_N=5.0))
    prog = Program((Segment("ramp", "force", level=450.0, duration_s=0.05),
                    Segment("cyclic", "force", mean=450.0, amplitude=400.0, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("end", "force")))
    det = (Detector("drop", "force", "displacement-hold", fraction=0.5, time_s=2e-3,
                    min_peak=300.0),)
    run = simulate_station(st, broken, prog.duration_s(FS), program=prog, detectors=det,
                           noise=True, quantise=True, initial_state=broken.rest_state(1.45e-3))
    assert run.diverged_at is None
    k_break = int(np.argmax(run.x[broken.state_names.index("damage")] > 0))
    k_det = int(np.argmax(run.tripped & 1))
    assert 0 < k_break <= k_det <= k_break + 25
    assert np.all(run.mode[:k_det] == 1) and np.all(run.mode[k_det:] == 0)
    assert np.max(np.abs(run.x[0, k_det:] - run.x[0, k_break])) < 0.5e-3
    assert np.all(np.abs(run.u[k_det:]) < st.rig.limits.u_max_V)


@pytest.fixture(scope="module")
def strain_station(designs: tuple[Design, Design]) -> Station:
    """Displacement and strain control (the extensometer at y[4]) of the same rig and
    specimen, the strain design's model with the frame's compliance."""
    from backstep.modes import ControlMode
    from backstep.reference import SineReference

    d = designs[0]
    lg = d.rig.value("extensometer_gauge_length_m")
    mode = ControlMode.parse("strain")
    s = BacksteppingController(d.specimen, integral=True, estimator="spool",
                               model=DesignModel.richest(d.rig, mode), mode=mode)
    ds = Design(d.rig, s, SineReference(10.0, (MEAN - AMP) / lg, (MEAN + AMP) / lg),
                d.initial_state)
    return Station((StationMode("disp", d, safe_level=1.0e-3),
                    StationMode("strain", ds, safe_level=1.0e-3 / lg)), hold_mode="disp")


@pytest.fixture(scope="module")
def strain_plant(strain_station: Station):  # type: ignore[no-untyped-def]
    from backstep.simulation import mode_validation_plant

    d = strain_station.modes[1].design
    return mode_validation_plant(d.rig, d.controller, d.specimen)


def test_strain_station_reads_five_channels(strain_station: Station, station: Station,
                                            plant) -> None:  # type: ignore[no-untyped-def]
    assert strain_station.n_measured == 5 and station.n_measured == 4
    assert strain_station.modes[1].output.channel == 4
    assert strain_station.modes[1].output.unit == "m_per_m"
    with pytest.raises(ValueError, match=r"detectors\[0\].signal: 'strain' reads the"
                                         r" extensometer"):
        Station(station.modes, (Detector("range", "strain", "fault", upper=0.1),))
    with pytest.raises(ValueError, match="plant: the station reads 5 measured channels"):
        simulate_station(strain_station, plant, 0.01)  # the rigid plant: no extensometer


@pytest.mark.codegen
def test_switch_into_strain_is_bumpless_on_the_compliant_frame(strain_station: Station,
                                                               strain_plant) -> None:  # type: ignore[no-untyped-def]
    """disp -> strain -> disp during a 10 Hz test on the two-chamber plant with the frame's
    compliance and the extensometer: the command changes by <= 1 % of u_max over the
    switch's sample and the next, the strain reference starts at the extensometer's
    reading, and a strain limit trips the displacement hold in closed loop."""
    st = strain_station
    lg = st.modes[1].design.rig.value("extensometer_gauge_length_m")
    e_mean, e_amp = MEAN / lg, AMP / lg
    prog = Program((Segment("ramp", "disp", level=MEAN, duration_s=0.05),
                    Segment("cyclic", "disp", mean=MEAN, amplitude=AMP, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("cyclic", "strain", mean=e_mean, amplitude=e_amp, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("cyclic", "disp", mean=MEAN, amplitude=AMP, frequency_Hz=FREQ,
                            cycles=3),
                    Segment("end", "disp")))
    run = simulate_station(st, strain_plant, prog.duration_s(FS), program=prog)
    assert run.diverged_at is None and int(run.cycles[-1]) == 9 and run.y.shape[0] == 5
    switches = np.nonzero(np.diff(run.mode))[0] + 1
    assert list(switches) == [1750, 3250]
    u_max = st.rig.limits.u_max_V
    for k, ch, rng in ((switches[0], 4, 2 * e_amp), (switches[1], 0, 2 * AMP)):
        assert abs(run.u[k] - run.u[k - 1]) <= 0.01 * u_max
        assert abs(run.u[k + 1] - run.u[k]) <= 0.01 * u_max
        assert run.yr[0, k] == run.y[ch, k]  # the new reference starts at the measurement
        assert np.max(np.abs(run.y[ch, k:k + 25] - run.yr[0, k:k + 25])) <= 0.01 * rng
    seg = slice(switches[0] + 500, switches[1])  # strain control settled: the extensometer
    assert np.max(np.abs(run.y[4, seg] - run.yr[0, seg])) <= 0.01 * 2 * e_amp
    # A strain limit above the displacement cycles' peaks, below the strain cycles' (now
    # larger): it trips in strain control and the position is held where it was.
    limit = e_mean + 1.1 * e_amp
    big = Program(tuple(Segment("cyclic", "strain", mean=e_mean, amplitude=1.25 * e_amp,
                                frequency_Hz=FREQ, cycles=3) if g.mode == "strain" else g
                        for g in prog.segments))
    det = (Detector("range", "strain", "displacement-hold", upper=limit),)
    run = simulate_station(st, strain_plant, big.duration_s(FS), program=big, detectors=det)
    k_det = int(np.argmax(run.tripped & 1))
    assert run.y[4, k_det] > limit and np.all(run.y[4, :k_det] <= limit)
    assert k_det > switches[0] and run.mode[k_det - 1] == 1 and np.all(run.mode[k_det:] == 0)
    assert np.max(np.abs(run.x[0, k_det:] - run.y[0, k_det])) < 0.1e-3


@pytest.mark.codegen
def test_strain_station_builds_strict_in_float32_and_cross_compiles(strain_station: Station,
                                                                    tmp_path: Path) -> None:
    """The five-channel station (BS_ST_N_MEASURED 5, a strain limit in the exported table)
    builds under the strict float32 flags, runs, and has no double routine on the M4."""
    lg = strain_station.modes[1].design.rig.value("extensometer_gauge_length_m")
    st = Station(strain_station.modes, (Detector("range", "strain", "fault", upper=3e-3 / lg),
                                        Detector("range", "position", "hold", upper=3e-3)),
                 "disp")
    export_station(st, tmp_path / "s", _program("disp", "strain"), precision="float32")
    folder = tmp_path / "s"
    assert "#define BS_ST_N_MEASURED 5" in (folder / "bs_station.h").read_text()
    # ... and a NaN on the extensometer alone latches 0 V (the fifth channel is checked).
    main = _MAIN.replace("bs_st_real y[4] = {1.3e-3f, 2.0e5f, 0.0f, 220.0f};",
                         "bs_st_real y[5] = {1.3e-3f, 2.0e5f, 0.0f, 220.0f, 0.05f};")
    main = main.replace("  return rc < 0 ? 1 : 0;", "  if (rc < 0) return 1;\n"
                        "  y[4] = NAN;\n"
                        "  if (bs_station_step(&s, y, &u) != BS_ST_FAULT_INPUT || u != 0.0f)"
                        " return 3;\n  return 0;")
    assert "y[4] = NAN" in main
    (folder / "main.c").write_text("#include <math.h>\n" + main)
    srcs = [str(folder / f) for f in ("bs_station.c", "bs_station_casadi.c", "bs_program.c")]
    proc = subprocess.run(["gcc", *STRICT, *FLOAT_STRICT, "-I", str(folder), "-o",
                           str(folder / "main"), *srcs, str(folder / "main.c"), "-lm"],
                          capture_output=True, text=True)
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    assert subprocess.run([str(folder / "main")]).returncode == 0
    gcc = shutil.which("arm-none-eabi-gcc")
    assert gcc is not None, "arm-none-eabi-gcc not found: install gcc-arm-none-eabi"
    proc = subprocess.run([gcc, *STRICT, *FLOAT_STRICT, *CORTEX_M4, "--specs=nosys.specs", "-I",
                           str(folder), "-o", str(tmp_path / "s.elf"), *srcs,
                           str(folder / "main.c"), "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    symbols = subprocess.run(["arm-none-eabi-nm", str(tmp_path / "s.elf")], capture_output=True,
                             text=True, check=True).stdout.split()
    assert not [s for s in symbols if s.startswith("__aeabi_d")]



@pytest.mark.codegen
@pytest.mark.parametrize("kind, corner, hold", [("triangle", 0.05, 0.0),
                                                ("trapezoid", 0.04, 0.1)])
def test_smoothed_waveform_in_closed_loop(station: Station, plant, kind: str, corner: float,  # type: ignore[no-untyped-def]
                                          hold: float) -> None:
    """A cyclic block of a triangle / trapezoid with smoothed corners: the reference the C
    gives the law is backstep.program.waveform's (value and four derivatives), the piston
    follows it, every cycle is counted and its peak/valley recorded."""
    from backstep.program import waveform

    prog = Program((Segment("ramp", "disp", level=MEAN, duration_s=0.05),
                    Segment("cyclic", "disp", mean=MEAN, amplitude=AMP, frequency_Hz=FREQ,
                            cycles=3, waveform=kind, corner_fraction=corner,  # type: ignore[arg-type]
                            hold_fraction=hold),
                    Segment("end", "disp")))
    run = simulate_station(station, plant, prog.duration_s(FS), program=prog)
    assert run.diverged_at is None and int(run.cycles[-1]) == 3 and run.peak_valley.shape[1] == 3
    k0 = 250
    step, mod = phase_fraction(FREQ, FS)
    ks = np.arange(k0 + 100, k0 + 1500)  # past the blend into the segment
    want = np.array([waveform(kind, ((k - k0) * step % mod) / mod, corner, hold) for k in ks]).T
    scale = AMP * FREQ ** np.arange(5)[:, None]
    ref = np.vstack([MEAN + AMP * want[0], (scale * want)[1:]])
    err = np.abs(run.yr[:, ks] - ref) / (scale[:, 0] * np.max(np.abs(want), axis=1))[:, None]
    assert np.max(err) < 1e-9
    # the piston follows the waveform; the records hold its peak and valley
    assert np.max(np.abs(run.x[0, ks] - run.yr[0, ks])) < 0.03 * 2 * AMP
    np.testing.assert_allclose(run.peak_valley[2], MEAN + AMP, atol=0.03 * AMP)
    np.testing.assert_allclose(run.peak_valley[3], MEAN - AMP, atol=0.03 * AMP)
