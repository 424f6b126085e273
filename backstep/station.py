"""A test station in the exported C: several designs (modes) for one rig, switched without
a bump, with limit detectors, interlocks, specimen-failure detection and a test program.

Structure and values as elsewhere: each mode is an exported :class:`~backstep.design.Design`
whose CasADi Functions (the controller's measured step and initial state, from
:func:`backstep.export.controller_functions`) are generated as they are, plus one
generated Function per mode, the *handover*: Newton steps on the integral state (derivative
by AD) so that the new law's command equals the old one's at the switch. The station logic
(reference blend, detectors, actions, program counters, peak/valley records) is hand-written
C in ``backstep/templates/station.[ch].in``; the detectors and the program are tables the
caller passes to ``<prefix>_station_init``, the program file's tables exported beside them.

The simulator runs that very C (:func:`simulate_station`): the station and the plant's
measurement and RK4 step (CasADi-generated, as :mod:`backstep.simulation` builds them) are
compiled into one library and looped in C, so what the simulation prints is what the DSP
does, sample for sample.

Examples
--------
>>> from backstep.paper import paper_initial_state, paper_reference
>>> from backstep.design import Design
>>> from backstep.rig import paper_rig
>>> from backstep.controller import BacksteppingController
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig), gains=(900.0,) * 5, integral=True,
...                               estimator="spool")
>>> d = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
>>> st = Station((StationMode("displacement", d),),
...              (Detector("range", "position", "fault", lower=0.0, upper=3e-3),))
>>> st.mode_index("displacement"), st.detectors[0].c_kind
(0, 0)
"""

from __future__ import annotations

import ctypes
import hashlib
import json
import math
import shutil
import subprocess
import tempfile
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep import __version__
from backstep.compile import cache_dir
from backstep.design import Design, design_hash
from backstep.program import WAVEFORMS, Program, phase_fraction

__all__ = ["StationMode", "Detector", "Station", "DesignOutput", "design_output",
           "station_functions", "export_station", "StationRun", "Event", "simulate_station",
           "station_events", "ACTIONS", "SIGNALS", "DETECTOR_KINDS",
           "STATION_TEMPLATES", "STATUS_BITS", "program_figure", "ExportedStation",
           "detector_rows", "segment_rows"]

DetectorKind = Literal["range", "constant", "stuck", "drop", "stiffness"]
Action = Literal["indicate", "hold", "ramp", "displacement-hold", "fault"]
Signal = Literal["position", "pressure", "spool", "force", "error", "command", "strain"]
DETECTOR_KINDS = ("range", "constant", "stuck", "drop", "stiffness")
#: Actions in rising severity (their C codes are 1..5).
ACTIONS = ("indicate", "hold", "ramp", "displacement-hold", "fault")
#: Signal name -> its unit suffix in the program file ("" for the dimensionless spool;
#: the tracking error is in the modes' unit).
SIGNALS = {"position": "m", "pressure": "Pa", "spool": "", "force": "N", "error": "",
           "command": "V", "strain": "m_per_m"}
_SIGNAL_CODE = {"position": 0, "pressure": 1, "spool": 2, "force": 3, "error": 4, "command": 5,
                "strain": 6}
#: Measured channel -> its signal name (y[4], the extensometer, only in a strain station).
CHANNEL_SIGNALS = ("position", "pressure", "spool", "force", "strain")
_KIND_CODE = {k: i for i, k in enumerate(DETECTOR_KINDS)}
_SEGMENT_CODE = {"ramp": 0, "hold": 1, "cyclic": 2, "end": 3}
MAX_DETECTORS = 16
DROP_WINDOW_MAX = 32
STATION_TEMPLATES = ("station.h.in", "station.c.in", "station_loop.c.in")
#: Status bits of ``<prefix>_station_step`` (non-negative returns).
STATUS_BITS = {"tripped": 1, "switched": 2, "cycle": 4, "program_done": 8}
FAULT_CODES = {-1: "input NaN/Inf", -2: "numeric", -3: "limit"}
#: The 9th-order smoothstep S9(s) = sum a_c s^c (c = 5..9): derivatives 1..4 vanish at 0, 1.
S9_COEFFICIENTS = (126.0, -420.0, 540.0, -315.0, 70.0)


@dataclass(frozen=True)
class DesignOutput:
    """What a design controls: its channel in y (0..4 = position, pressure, spool, force,
    extensometer strain) and the unit of its reference (the suffix of its fields in a
    program file: ``m``, ``N``, ``m_per_m``)."""

    name: str
    channel: int
    unit: str
    rest_level: float = 0.0


def design_output(design: Design) -> DesignOutput:
    """The output a design tracks: its channel in y and its unit, from the controller's
    mode where it has one (a name, or a mode object with ``measured_channel`` and
    ``si_unit``); a design without a mode is displacement control (y[0], m); a strain
    design reads the extensometer at y[4] (unit m/m, written ``m_per_m`` in field names).

    Raises
    ------
    ValueError
        For an output the station cannot read from one measured channel (the actuator
        force from two pressures, A (y[1])).
    """
    mode = getattr(design.controller, "mode", "displacement")
    name = str(getattr(mode, "name", mode))
    if name == "displacement":
        return DesignOutput("position", 0, "m", float(design.initial_state[0]))
    channel = getattr(mode, "measured_channel", 3 if name == "force" else None)
    sensor = getattr(mode, "force_sensor", "load_cell")
    if name == "force" and channel == 3 and sensor == "load_cell":
        return DesignOutput("force", 3, str(getattr(mode, "si_unit", "N")), 0.0)
    if name == "strain" and channel == 4:
        return DesignOutput("strain", 4, "m_per_m", 0.0)
    raise ValueError(f"controller.mode: the station runs displacement, load-cell force and"
                     f" strain designs (outputs y[0], y[3], y[4]), got {name!r}"
                     f"{f' ({sensor})' if name == 'force' else ''}")


@dataclass(frozen=True)
class StationMode:
    """One exported design under a name; ``safe_level`` (its output's units) is where the
    ``ramp`` action takes it."""

    name: str
    design: Design
    safe_level: float = 0.0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.isidentifier():
            raise ValueError(f"name: expected an identifier, got {self.name!r}")
        if not isinstance(self.design, Design):
            raise TypeError(f"design: expected a Design, got {type(self.design).__name__}")
        if not math.isfinite(self.safe_level):
            raise ValueError(f"safe_level: expected a finite number, got {self.safe_level!r}")

    @property
    def output(self) -> DesignOutput:
        return design_output(self.design)


@dataclass(frozen=True)
class Detector:
    """A limit detector and its action.

    ``range``: the signal outside [lower, upper] (either may be None: unbounded);
    ``constant``: the signal bit-identical for ``time_s`` (a broken cable, a frozen ADC);
    ``stuck``: the applied valve command at +-u_max for ``time_s``; ``drop``: |signal|
    below (1 - ``fraction``) of its maximum over the last ``time_s`` (at most 32 samples),
    that maximum at least ``min_peak`` (specimen failure); ``stiffness``: the loop's
    apparent stiffness |dF/dx| (load-cell force over position) across the last ``time_s``
    (at most 16 samples) below ``min_stiffness_N_per_m`` while the piston moved by at least
    ``min_motion_m`` (specimen failure; signal ``force``). Signals in SI units; ``error`` is
    the tracking error of the active mode, ``command`` the last applied command in V.
    """

    kind: DetectorKind
    signal: Signal
    action: Action
    lower: float | None = None
    upper: float | None = None
    fraction: float = 0.0
    time_s: float = 0.0
    min_peak: float | None = None
    min_stiffness_N_per_m: float | None = None
    min_motion_m: float | None = None

    def __post_init__(self) -> None:
        if self.kind not in DETECTOR_KINDS:
            raise ValueError(f"kind: expected one of {', '.join(DETECTOR_KINDS)}, got"
                             f" {self.kind!r}")
        if self.signal not in SIGNALS:
            raise ValueError(f"signal: expected one of {', '.join(SIGNALS)}, got"
                             f" {self.signal!r}")
        if self.action not in ACTIONS:
            raise ValueError(f"action: expected one of {', '.join(ACTIONS)}, got"
                             f" {self.action!r}")
        for name in ("lower", "upper", "min_peak", "min_stiffness_N_per_m", "min_motion_m"):
            v = getattr(self, name)
            if v is not None and not (isinstance(v, int | float) and math.isfinite(v)):
                raise ValueError(f"{name}: expected a finite number or None, got {v!r}")
        if self.kind == "range":
            if self.lower is None and self.upper is None:
                raise ValueError("range: expected lower and/or upper")
            if self.lower is not None and self.upper is not None and not self.lower < self.upper:
                raise ValueError(f"lower: expected below upper ({self.upper!r}), got"
                                 f" {self.lower!r}")
        if self.kind != "range" and not self.time_s > 0:
            raise ValueError(f"time_s: expected a positive duration, got {self.time_s!r}")
        if self.kind == "stuck" and self.signal != "command":
            raise ValueError(f"signal: a stuck detector watches the command, got"
                             f" {self.signal!r}")
        if self.kind == "drop":
            if not 0 < self.fraction < 1:
                raise ValueError(f"fraction: expected in (0, 1), got {self.fraction!r}")
            if self.min_peak is None or not self.min_peak > 0:
                raise ValueError(f"min_peak: expected a positive level, got {self.min_peak!r}")
        if self.kind == "stiffness":
            if self.signal != "force":
                raise ValueError(f"signal: a stiffness detector reads the load-cell force (and"
                                 f" the position), got {self.signal!r}")
            for name in ("min_stiffness_N_per_m", "min_motion_m"):
                v = getattr(self, name)
                if v is None or not v > 0:
                    raise ValueError(f"{name}: expected a positive number, got {v!r}")

    @property
    def c_kind(self) -> int:
        return _KIND_CODE[self.kind]

    def samples(self, sample_rate_Hz: float) -> int:
        """``time_s`` in samples (at least one)."""
        return max(1, int(round(self.time_s * sample_rate_Hz)))


@dataclass(frozen=True)
class Station:
    """Modes (designs for one rig), detectors, and how actions move the reference:
    ``blend_time_s`` for a switch or a hold, ``ramp_time_s`` for the ``ramp`` action;
    ``hold_mode`` is the displacement mode the ``displacement-hold`` action switches to."""

    modes: tuple[StationMode, ...]
    detectors: tuple[Detector, ...] = ()
    hold_mode: str | None = None
    blend_time_s: float = 0.01
    ramp_time_s: float = 0.5

    def __post_init__(self) -> None:
        modes = tuple(self.modes)
        if not modes or not all(isinstance(m, StationMode) for m in modes):
            raise ValueError("modes: expected at least one StationMode")
        names = [m.name for m in modes]
        if len(set(names)) != len(names):
            raise ValueError(f"modes: names repeat ({names})")
        rig0 = modes[0].design.rig
        for m in modes[1:]:
            r = m.design.rig
            if (r.limits.sample_rate_Hz, r.limits.u_max_V) != (rig0.limits.sample_rate_Hz,
                                                                 rig0.limits.u_max_V):
                raise ValueError(f"modes: {m.name!r} runs at {r.limits.sample_rate_Hz:g} Hz,"
                                 f" +-{r.limits.u_max_V:g} V; {modes[0].name!r} at"
                                 f" {rig0.limits.sample_rate_Hz:g} Hz,"
                                 f" +-{rig0.limits.u_max_V:g} V: one rig, one loop rate")
        dets = tuple(self.detectors)
        if len(dets) > MAX_DETECTORS or not all(isinstance(d, Detector) for d in dets):
            raise ValueError(f"detectors: expected at most {MAX_DETECTORS} Detector values")
        fs = rig0.limits.sample_rate_Hz
        n_measured = 5 if any(m.output.channel == 4 for m in modes) else 4
        for i, d in enumerate(dets):
            if d.signal == "strain" and n_measured < 5:
                raise ValueError(f"detectors[{i}].signal: 'strain' reads the extensometer"
                                 f" (y[4]), which only a station with a strain mode has")
            if d.kind == "drop" and d.samples(fs) > DROP_WINDOW_MAX:
                raise ValueError(f"detectors[{i}].time_s: a drop window of at most"
                                 f" {DROP_WINDOW_MAX} samples ({DROP_WINDOW_MAX / fs:g} s),"
                                 f" got {d.time_s:g} s")
            if d.kind == "stiffness" and 2 * d.samples(fs) > DROP_WINDOW_MAX:
                raise ValueError(f"detectors[{i}].time_s: a stiffness window of at most"
                                 f" {DROP_WINDOW_MAX // 2} samples"
                                 f" ({DROP_WINDOW_MAX // 2 / fs:g} s), got {d.time_s:g} s")
        hold = names[0] if self.hold_mode is None else self.hold_mode
        if hold not in names:
            raise ValueError(f"hold_mode: expected one of {names}, got {hold!r}")
        if modes[names.index(hold)].output.channel != 0:
            raise ValueError(f"hold_mode: {hold!r} must track the position (displacement hold)")
        for name in ("blend_time_s", "ramp_time_s"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v)
                                                                             and v > 0):
                raise ValueError(f"{name}: expected a positive duration, got {v!r}")
        object.__setattr__(self, "modes", modes)
        object.__setattr__(self, "detectors", dets)
        object.__setattr__(self, "hold_mode", hold)

    @property
    def rig(self) -> Any:
        return self.modes[0].design.rig

    @property
    def n_measured(self) -> int:
        """Entries of y the station step reads: 5 when a mode is strain control (the
        extensometer at y[4]), else 4."""
        return 5 if any(m.output.channel == 4 for m in self.modes) else 4

    @property
    def sample_rate_Hz(self) -> float:
        return float(self.rig.limits.sample_rate_Hz)

    def mode_index(self, name: str) -> int:
        names = [m.name for m in self.modes]
        if name not in names:
            raise ValueError(f"mode: expected one of {names}, got {name!r}")
        return names.index(name)


def _handover_function(measured: ca.Function, names: tuple[str, ...], prefix: str,
                       iterations: int = 3) -> ca.Function:
    """(xc, y, yr, t, C, sched, u_target) -> xc with the integral state solved (Newton,
    derivative by AD) so that the step's unsaturated command is u_target."""
    ins = [ca.SX.sym(measured.name_in(i), measured.sparsity_in(i)) for i in range(6)]
    u_target = ca.SX.sym("u_target")
    xc = ins[0]
    if "xi" in names:
        i = names.index("xi")
        xi = ca.SX.sym("xi")
        u_xi = measured(ca.vertcat(xc[:i], xi, xc[i + 1:]), *ins[1:])[1]
        newton = ca.Function("newton", [xi, *ins], [u_xi, ca.jacobian(u_xi, xi)])
        for _ in range(iterations):
            u_cmd, g = newton(xc[i], xc, *ins[1:])
            ok = ca.fabs(g) > 1e-12
            step = ca.if_else(ok, (u_cmd - u_target) / ca.if_else(ok, g, 1.0), 0.0)
            xc = ca.vertcat(xc[:i], xc[i] - step, xc[i + 1:])
    return ca.Function(f"{prefix}_handover", [*ins, u_target], [xc],
                       [*measured.name_in(), "u_target"], ["xc_out"], {"cse": True})


def _output_map(design: Design) -> ca.Function:
    """(x1) -> the design's output at piston position x1 in its own model (position; the
    load-cell force phi_s(x1), with the frame's compliance where the model has it; the
    strain delta(x1)/L_g): the static map the law's output is of the position."""
    ctrl = design.controller
    st = ctrl.structure
    out = design_output(design)
    x1 = ca.SX.sym("x1")
    if out.channel == 0:
        return ca.Function("h", [x1], [x1])
    x = ca.vertcat(x1, ca.SX.zeros(3))
    y = ctrl.model.simulation_function(ctrl.specimen, st.n_measured > 4)(
        x, 0, ca.DM(ctrl.parameters(design.rig)))[1]
    return ca.Function("h", [x1], [y[out.channel]])


def _taylor_derivatives(h: ca.Function, x0: ca.SX, p: list[Any]) -> list[ca.SX]:
    """d^k/dt^k h(x(t)) at t = 0 (k = 1..4) for x(t) = x0 + sum_k p[k] t^k / k! (AD)."""
    t = ca.SX.sym("t")
    xt = x0 + sum(p[k] * t**k / math.factorial(k) for k in range(1, 5))
    f = h(xt)
    out = []
    for _ in range(4):
        f = ca.jacobian(f, t)
        out.append(ca.substitute(f, t, 0.0))
    return out


def _reference_maps(design: Design, prefix: str) -> tuple[ca.Function, ca.Function]:
    """The reference handover at a switch between outputs, through the position: ``ref_in``
    (x1, r[5]) -> p[5], the position's derivatives 1..4 along a trajectory on which this
    design's output has derivatives r[1..4] at position x1 (the output map inverted order
    by order: each order is linear in the new derivative, with coefficient h'(x1));
    ``ref_out`` (x1, p[5]) -> r[5], this output's derivatives along a position
    trajectory (the chain rule by AD). Entry 0: x1, h(x1). A flat map (h'(x1) = 0) gives
    non-finite values (the C then falls back to the measured rate)."""
    h = _output_map(design)
    x1 = ca.SX.sym("x1")
    pv = ca.SX.sym("p", 5)  # pv[0] unused: the position is x1
    ps = [x1] + [pv[k] for k in range(1, 5)]
    fwd = _taylor_derivatives(h, x1, ps)
    ref_out = ca.Function(f"{prefix}_ref_out", [x1, pv], [ca.vertcat(h(x1), *fwd)],
                          ["x1", "p"], ["r"], {"cse": True})
    r = ca.SX.sym("r", 5)
    slope = ca.jacobian(h(x1), x1)
    sol: list[Any] = [x1]
    for k in range(1, 5):
        zeroed = ca.substitute(fwd[k - 1], ps[k], 0.0)  # order k without p_k
        lower = ca.substitute([zeroed], ps[1:k], sol[1:k])[0] if k > 1 else zeroed
        sol.append((r[k] - lower) / slope)
    ref_in = ca.Function(f"{prefix}_ref_in", [x1, r], [ca.vertcat(*sol)], ["x1", "r"], ["p"],
                         {"cse": True})
    return ref_in, ref_out


def station_functions(station: Station, prefix: str = "bs") -> dict[str, ca.Function]:
    """Every generated Function of the station, by ``"<mode index>.<kind>"`` with kind
    ``measured``, ``init``, ``handover``, ``ref_in`` or ``ref_out`` (the reference handed
    over between outputs through the position, :func:`_reference_maps`); named
    ``<prefix>_m<index>_<kind>``."""
    from backstep.export import controller_functions

    out: dict[str, ca.Function] = {}
    for i, m in enumerate(station.modes):
        p = f"{prefix}_m{i}"
        f = controller_functions(m.design, p)
        out[f"{i}.measured"] = f["measured"]
        out[f"{i}.init"] = f["init_measured"]
        out[f"{i}.handover"] = _handover_function(f["measured"],
                                                  m.design.controller.structure.state_names, p)
        out[f"{i}.ref_in"], out[f"{i}.ref_out"] = _reference_maps(m.design, p)
    return out


def _template(name: str) -> str:
    return resources.files("backstep").joinpath("templates", name).read_text(encoding="utf-8")


def _fill(name: str, values: dict[str, Any]) -> str:
    import string

    tpl = string.Template(_template(name))
    missing = set(tpl.get_identifiers()) - set(values)
    if missing:
        raise RuntimeError(f"template {name}: no value for {sorted(missing)}")
    return tpl.substitute({k: str(v) for k, v in values.items()})


#: Samples of the measurement the station keeps for the rate at a switch (station.h.in).
Y_HISTORY = 8


def _slope_weights(sample_rate_Hz: float) -> np.ndarray:
    """Weights w_i with sum w_i y_i = the least-squares slope (1/s) of Y_HISTORY equally
    spaced samples (i = 0 the oldest)."""
    i = np.arange(Y_HISTORY) - (Y_HISTORY - 1) / 2
    return i / np.sum(i**2) * sample_rate_Hz


def _lit(v: float, f32: bool) -> str:
    return f"{float(v):.9e}f" if f32 else f"{float(v):.17e}"


def _mode_tables(station: Station, prefix: str, f32: bool) -> str:
    """The C tables of the modes: gains, schedule, state maps and the mode table."""
    from backstep.controller import schedule_parameters
    from backstep.export import _schedule_samples

    P = prefix
    real = f"{P}_st_real"
    lines = []
    rows = []
    n = len(station.modes)
    for i, m in enumerate(station.modes):
        d = m.design
        st = d.controller.structure
        gains = ", ".join(_lit(g, f32) for g in d.gains)
        sp = schedule_parameters(d.schedule, st.n_gains)
        lines.append(f"static const {real} m{i}_gains[{st.n_gains}] = {{{gains}}};")
        lines.append(f"static const {real} m{i}_sched[{st.n_gains + 2}] = "
                     f"{{{', '.join(_lit(v, f32) for v in sp)}}};")
        maps = []
        for j, src in enumerate(station.modes):
            src_names = src.design.controller.structure.state_names
            # States by name; the integral only between modes of one output (a force
            # integral in N s is no position integral): otherwise it starts at 0 and the
            # handover solves it.
            same_output = (src.output.channel, src.output.unit) == (m.output.channel, m.output.unit)
            idx = [src_names.index(nm) if nm in src_names and (nm != "xi" or same_output)
                   else -1 for nm in st.state_names]
            lines.append(f"static const int m{i}_from_m{j}[{len(idx)}] = "
                         f"{{{', '.join(str(v) for v in idx)}}};")
            maps.append(f"m{i}_from_m{j}")
        lines.append(f"static const int *const m{i}_map[{n}] = {{{', '.join(maps)}}};")
        rows.append(f"  {{{len(st.state_names)}, {m.output.channel}, {P}_m{i}_measured,"
                    f" {P}_m{i}_init_measured, {P}_m{i}_handover, {P}_m{i}_ref_in, {P}_m{i}_ref_out,"
                    f" m{i}_gains, m{i}_sched,"
                    f" {_schedule_samples(d)}UL, {_lit(m.safe_level, f32)}, m{i}_map}}")
    lines.append(f"static const {P}_st_mode modes[{P.upper()}_ST_N_DESIGNS] = {{")
    lines.append(",\n".join(rows))
    lines.append("};")
    return "\n".join(lines)


def detector_rows(station: Station) -> list[tuple[int, int, int, float, float, float, int]]:
    """The detectors as the C table holds them: (kind, signal, action, lower, upper,
    fraction, samples)."""
    fs = station.sample_rate_Hz
    big = 3.0e38
    rows = []
    for d in station.detectors:
        if d.kind == "drop":
            lower, upper = float(d.min_peak or 0.0), 0.0
        elif d.kind == "stiffness":
            lower, upper = float(d.min_stiffness_N_per_m or 0.0), float(d.min_motion_m or 0.0)
        else:
            lower = -big if d.lower is None else float(d.lower)
            upper = big if d.upper is None else float(d.upper)
        rows.append((d.c_kind, _SIGNAL_CODE[d.signal], ACTIONS.index(d.action) + 1, lower, upper,
                     float(d.fraction), d.samples(fs) if d.kind != "range" else 0))
    return rows


def segment_rows(station: Station, program: Program
                 ) -> list[tuple[int, int, float, int, float, float, float, int, int, int, int,
                                 float, float]]:
    """The program as the C table holds it: (kind, mode, level, samples, mean, amplitude,
    omega, phase_step, phase_modulus, cycles, waveform, corner, hold)."""
    fs = station.sample_rate_Hz
    rows = []
    for s in program.segments:
        mode = station.mode_index(s.mode)
        step, modulus = phase_fraction(s.frequency_Hz, fs) if s.kind == "cyclic" else (0, 1)
        rows.append((_SEGMENT_CODE[s.kind], mode, float(s.level),
                     s.samples(fs) if s.kind in ("ramp", "hold") else 0, float(s.mean),
                     float(s.amplitude), 2 * math.pi * step / modulus * fs if step else 0.0,
                     step, modulus, int(s.cycles), WAVEFORMS.index(s.waveform),
                     float(s.corner_fraction), float(s.hold_fraction)))
    return rows


def _tables_c(station: Station, program: Program | None, prefix: str, f32: bool) -> str:
    P = prefix
    det = detector_rows(station)
    lines = [f"/* {P}_program.c - the program file's detectors and segments (generated). */",
             "#include <math.h>", f"#include \"{P}_station.h\"", ""]
    body = ",\n".join(f"  {{{k}, {s}, {a}, {_lit(lo, f32)}, {_lit(hi, f32)}, {_lit(fr, f32)},"
                      f" {n}UL}}" for k, s, a, lo, hi, fr, n in det) or "  {0, 0, 1, 0, 0, 0, 0UL}"
    lines += [f"const {P}_detector {P}_station_detectors[{max(len(det), 1)}] = {{", body, "};",
              f"const int {P}_station_n_detectors = {len(det)};", ""]
    seg = segment_rows(station, program) if program is not None else []
    body = ",\n".join(f"  {{{k}, {m}, {_lit(lv, f32)}, {n}UL, {_lit(mu, f32)}, {_lit(a, f32)},"
                      f" {_lit(w, f32)}, {st}UL, {md}UL, {c}UL, {wf}, {_lit(cf, f32)},"
                      f" {_lit(hf, f32)}}}"
                      for k, m, lv, n, mu, a, w, st, md, c, wf, cf, hf in seg) \
        or "  {3, 0, 0, 0UL, 0, 0, 0, 0UL, 1UL, 0UL, 0, 0, 0}"
    lines += [f"const {P}_segment {P}_station_program[{max(len(seg), 1)}] = {{", body, "};",
              f"const int {P}_station_n_segments = {len(seg)};", ""]
    return "\n".join(lines)


def _detect_exported_c(station: Station, prefix: str, f32: bool) -> list[str]:
    """The exported detector table as straight-line C with its limits compiled in (the
    generic loop reads them from the table). Range limits: one test of each signal against
    the tightest of its limits first (exact: no limit is crossed unless that one is), the
    detectors' own bits only when it fails; constant and stuck counters branch-free; the
    drop detectors' window maxima (van Herk, as ``<prefix>_station_drop``) inlined with
    their window, fraction and peak as constants."""
    P = prefix
    fabs = "fabsf" if f32 else "fabs"
    real = f"{P}_st_real"
    rows = detector_rows(station)
    dets = station.detectors
    out = [f"static unsigned long detect_exported({P}_station *s, const {real} sig[7]) {{",
           "  unsigned long hits = 0UL;"]
    if any(d.kind in ("constant", "stuck") for d in dets):
        out.append("  unsigned long c;")
    if any(d.kind == "drop" for d in dets):
        out += [f"  {real} a;", f"  {real} m;", f"  {real} cur;", f"  {real} *r;",
                "  unsigned long p;"]
    if not any(d.kind != "range" for d in dets):
        out.append("  (void)s;")  # only range limits (or none): no detector state
    if not rows:
        out.append("  (void)sig;")
    ranges = [(i, d, row) for i, (d, row) in enumerate(zip(dets, rows, strict=True))
              if d.kind == "range"]
    if ranges:
        envelope: dict[int, list[float | None]] = {}
        for _, d, row in ranges:
            lo_hi = envelope.setdefault(row[1], [None, None])
            if d.lower is not None:
                lo_hi[0] = row[3] if lo_hi[0] is None else max(lo_hi[0], row[3])
            if d.upper is not None:
                lo_hi[1] = row[4] if lo_hi[1] is None else min(lo_hi[1], row[4])
        tests = []
        for sig_code, (lo, hi) in sorted(envelope.items()):
            if lo is not None and hi is not None and lo == -hi:  # exact: -x, |x| are
                tests.append(f"({fabs}(sig[{sig_code}]) > {_lit(hi, f32)})")
                continue
            if lo is not None:
                tests.append(f"(sig[{sig_code}] < {_lit(lo, f32)})")
            if hi is not None:
                tests.append(f"(sig[{sig_code}] > {_lit(hi, f32)})")
        out.append("  /* range limits: the tightest of each signal's first */")
        out.append(f"  if (({' | '.join(tests)}) != 0) {{")
        for i, d, row in ranges:
            v = f"sig[{row[1]}]"
            parts = []
            if d.lower is not None:
                parts.append(f"({v} < {_lit(row[3], f32)})")
            if d.upper is not None:
                parts.append(f"({v} > {_lit(row[4], f32)})")
            out.append(f"    hits |= (unsigned long)({' | '.join(parts)}) << {i}U; /* {i}:"
                       f" {d.signal} -> {d.action} */")
        out.append("  }")
    for i, (d, row) in enumerate(zip(dets, rows, strict=True)):
        v = f"sig[{row[1]}]"
        if d.kind == "range":
            continue
        out.append(f"  /* {i}: {d.kind} {d.signal} -> {d.action} */")
        if d.kind == "constant":  # det_prev is NaN after a reset: never the same
            out += [f"  c = ({v} == s->det_prev[{i}]) ? s->det_count[{i}] + 1UL : 0UL;",
                    f"  s->det_count[{i}] = c;",
                    f"  s->det_prev[{i}] = {v};",
                    f"  hits |= (unsigned long)(c >= {row[6]}UL) << {i}U;"]
        elif d.kind == "stuck":
            out += [f"  c = ({fabs}({v}) >= {P.upper()}_ST_U_MAX_V) ? s->det_count[{i}] + 1UL"
                    f" : 0UL;",
                    f"  s->det_count[{i}] = c;",
                    f"  hits |= (unsigned long)(c >= {row[6]}UL) << {i}U;"]
        elif d.kind == "drop":
            continue  # below, by window
        else:
            out.append(f"  hits |= {P}_station_stiffness(s, {i}, sig[0], sig[3],"
                       f" &{P}_station_detectors[{i}]) << {i}U;")
    # Drop detectors of one window advance in lockstep (every sample, reset together):
    # one position counter (the first one's det_pos) for them all.
    windows: dict[int, list[int]] = {}
    for i, (d, row) in enumerate(zip(dets, rows, strict=True)):
        if d.kind == "drop":
            windows.setdefault(row[6], []).append(i)
    for w, group in windows.items():
        out.append(f"  /* drop detectors {', '.join(map(str, group))}: window {w} samples */")
        out.append(f"  p = s->det_pos[{group[0]}];")
        for i in group:
            d, row = dets[i], rows[i]
            keep = (float(np.float32(1.0) - np.float32(row[5])) if f32 else 1.0 - row[5])
            out += [f"  a = {fabs}(sig[{row[1]}]); /* {i}: {d.signal} -> {d.action} */",
                    f"  r = s->det_ring[{i}];",
                    f"  cur = s->det_max[{i}];",
                    f"  m = (r[{w}UL + p] > cur) ? r[{w}UL + p] : cur;",
                    f"  hits |= (unsigned long)((m >= {_lit(row[3], f32)})"
                    f" & (a < {_lit(keep, f32)} * m)) << {i}U;",
                    "  r[p] = a;",
                    f"  s->det_max[{i}] = (a > cur) ? a : cur;"]
        out.append(f"  if (++p == {w}UL) {{ /* the block closed: its suffix maxima */")
        for i in group:
            out += [f"    r = s->det_ring[{i}];",
                    f"    r[{2 * w - 1}] = r[{w - 1}];",
                    *[f"    r[{w + j}] = (r[{j}] > r[{w + j + 1}]) ? r[{j}] : r[{w + j + 1}];"
                      for j in range(w - 2, -1, -1)],
                    f"    s->det_max[{i}] = {_lit(0.0, f32)};"]
        out += ["    p = 0UL;", "  }", f"  s->det_pos[{group[0]}] = p;"]
    out += ["  return hits;", "}", ""]
    return out


def _sources(station: Station, program: Program | None, prefix: str, precision: str,
             folder: Path) -> dict[str, Any]:
    """Write the station's C (generated and from templates) into ``folder``; sizes back."""
    from backstep.export import _generate

    f32 = precision == "float32"
    funcs = station_functions(station, prefix)
    real = "float" if f32 else "double"
    _generate(funcs, f"{prefix}_station_casadi", folder, real)
    sizes = {"arg": max(f.sz_arg() for f in funcs.values()),
             "res": max(f.sz_res() for f in funcs.values()),
             "iw": max(max(f.sz_iw() for f in funcs.values()), 1),
             "w": max(max(f.sz_w() for f in funcs.values()), 1)}
    rig = station.rig
    fs = station.sample_rate_Hz
    modes = station.modes
    common = {"prefix": prefix, "PREFIX": prefix.upper()}
    header = _fill("station.h.in", {
        **common, "version": __version__, "precision": precision, "n_designs": len(modes),
        "mode_comment": "\n".join(f" *   {i}: {m.name}, y[{m.output.channel}]"
                                  f" ({m.output.name}), {m.output.unit}; design"
                                  f" {design_hash(m.design)[:16]}"
                                  for i, m in enumerate(modes)),
        "real": real, "sample_rate_Hz": _lit(fs, f32), "sample_period_s": _lit(1.0 / fs, f32),
        "u_max_V": _lit(rig.limits.u_max_V, f32),
        "max_state": max(len(m.design.controller.structure.state_names) for m in modes),
        "mode_defines": "\n".join(f"#define {prefix.upper()}_MODE_{m.name.upper()} {i}"
                                  for i, m in enumerate(modes)),
        "mode_names": " ".join(m.name for m in modes),
        "mode_units": " ".join(m.output.unit for m in modes),
        "n_measured": station.n_measured,
        "sz_arg": sizes["arg"], "sz_res": sizes["res"], "sz_iw": sizes["iw"],
        "sz_w": sizes["w"]})
    sfx = "f" if f32 else ""
    lit = (lambda v: f"{v:.1f}{sfx}")  # noqa: E731
    source = _fill("station.c.in", {
        **common, "mode_tables": _mode_tables(station, prefix, f32),
        "hold_mode": station.mode_index(str(station.hold_mode)),
        "blend_samples": max(1, int(round(station.blend_time_s * fs))),
        "ramp_samples": max(1, int(round(station.ramp_time_s * fs))),
        "zero": lit(0), "one": lit(1), "two": lit(2), "three": lit(3), "four": lit(4),
        "six": lit(6), "s9_coefficients": ", ".join(lit(c) for c in S9_COEFFICIENTS),
        "inv_factorials": ", ".join(_lit(1.0 / math.factorial(i), f32) for i in range(5)),
        "slope_weights": ", ".join(_lit(w, f32) for w in _slope_weights(fs)),
        "two_pi": _lit(2 * math.pi, f32), "huge": "FLT_MAX" if f32 else "DBL_MAX",
        "sin": "sinf" if f32 else "sin", "cos": "cosf" if f32 else "cos",
        "fabs": "fabsf" if f32 else "fabs",
        "strain_signal": "y[4]" if station.n_measured > 4 else lit(0),
        "detect_exported": "\n".join(_detect_exported_c(station, prefix, f32))})
    (folder / f"{prefix}_station.h").write_text(header)
    (folder / f"{prefix}_station.c").write_text(source)
    (folder / f"{prefix}_program.c").write_text(_tables_c(station, program, prefix, f32))
    return {"sizes": sizes, "functions": funcs}


@dataclass(frozen=True)
class ExportedStation:
    """What :func:`export_station` wrote."""

    folder: Path
    prefix: str
    precision: str
    files: tuple[str, ...]
    manifest: dict[str, Any]


def export_station(station: Station, folder: str | Path, program: Program | None = None, *,
                   precision: Literal["float32", "float64"] = "float64", prefix: str = "bs"
                   ) -> ExportedStation:
    """Write the station's C99 (``<prefix>_station.[ch]``, ``<prefix>_station_casadi.[ch]``,
    ``<prefix>_program.c`` with the detector and program tables, ``station_manifest.json``)
    into ``folder``, atomically. It sits beside a single-design export in the same folder
    without touching its files.

    Raises
    ------
    ValueError
        Naming the field: ``precision``, ``prefix``, a program mode the station lacks.
    """
    import re

    from backstep.io import atomic_directory

    if precision not in ("float32", "float64"):
        raise ValueError(f"precision: expected float32 or float64, got {precision!r}")
    if not isinstance(prefix, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,15}", prefix):
        raise ValueError(f"prefix: expected a C identifier of lower-case letters, digits and _"
                         f" (max 16), got {prefix!r}")
    if program is not None:
        for i, s in enumerate(program.segments):
            try:
                station.mode_index(s.mode)
            except ValueError as exc:
                raise ValueError(f"program.segments[{i}].{exc}") from None
    out = Path(folder)
    with atomic_directory(out) as tmp:
        info = _sources(station, program, prefix, precision, tmp)
        funcs = info["functions"]
        manifest = {
            "schema": "backstep.station/1",
            "toolkit": f"backstep {__version__}",
            "casadi": ca.__version__,
            "precision": precision,
            "prefix": prefix,
            "modes": [{"index": i, "name": m.name, "design_sha256": design_hash(m.design),
                       "output": m.output.name, "channel": m.output.channel,
                       "unit": m.output.unit, "safe_level": m.safe_level,
                       "state_names": list(m.design.controller.structure.state_names)}
                      for i, m in enumerate(station.modes)],
            "hold_mode": station.hold_mode,
            "blend_time_s": station.blend_time_s,
            "ramp_time_s": station.ramp_time_s,
            "detectors": [dict(kind=d.kind, signal=d.signal, action=d.action, lower=d.lower,
                               upper=d.upper, fraction=d.fraction, time_s=d.time_s,
                               min_peak=d.min_peak,
                               min_stiffness_N_per_m=d.min_stiffness_N_per_m,
                               min_motion_m=d.min_motion_m) for d in station.detectors],
            "program": None if program is None else [
                {k: getattr(s, k) for k in ("kind", "mode", "level", "duration_s", "mean",
                                             "amplitude", "frequency_Hz", "cycles",
                                             "waveform", "corner_fraction",
                                             "hold_fraction")} for s in program.segments],
            "generated_functions": {k: {"name": f.name(), "inputs": f.name_in(),
                                        "outputs": f.name_out()} for k, f in funcs.items()},
            "work_sizes": info["sizes"],
            "files": sorted(p.name for p in tmp.iterdir()),
        }
        (tmp / "station_manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        files = tuple(manifest["files"]) + ("station_manifest.json",)
    return ExportedStation(out, prefix, precision, files, manifest)


# --- the closed loop: the station's C with the plant's generated step -----------------------

def _plant_functions(plant: Any, rig: Any, substeps: int, quantise: bool
                     ) -> tuple[ca.Function, ca.Function]:
    from backstep.simulation import _measure, _plant_integrator

    fs = rig.limits.sample_rate_Hz
    integ = _plant_integrator(plant, 1.0 / fs, substeps)
    xp = ca.SX.sym("xp", plant.n_states)
    nz = ca.SX.sym("noise", plant.n_sensors)
    pp = ca.SX.sym("pp", plant.n_parameters)
    u = ca.SX.sym("u")
    measure = ca.Function("station_plant_measure", [xp, nz, pp],
                          [_measure(plant, xp, pp, nz, quantise)], ["xp", "noise", "pp"], ["y"])
    advance = ca.Function("station_plant_advance", [xp, u, pp],
                          [integ(x0=xp, u=u, p=pp)["xf"]], ["xp", "u", "pp"], ["xp_next"])
    return measure, advance


class _Loop:
    """The compiled closed loop (station C + plant C) loaded with ctypes."""

    def __init__(self, library: Path, real: type, n_states: int, n_sensors: int, n_params: int):
        self.lib = ctypes.CDLL(str(library))
        self.real = real
        self.n_states, self.n_sensors, self.n_params = n_states, n_sensors, n_params
        self.size = int(self.lib.st_sizeof())
        R = real

        class DetectorC(ctypes.Structure):
            _fields_ = [("kind", ctypes.c_int), ("signal", ctypes.c_int),
                        ("action", ctypes.c_int), ("lower", R), ("upper", R), ("fraction", R),
                        ("samples", ctypes.c_ulong)]

        class SegmentC(ctypes.Structure):
            _fields_ = [("kind", ctypes.c_int), ("mode", ctypes.c_int), ("level", R),
                        ("samples", ctypes.c_ulong), ("mean", R), ("amplitude", R),
                        ("omega", R), ("phase_step", ctypes.c_ulong),
                        ("phase_modulus", ctypes.c_ulong), ("cycles", ctypes.c_ulong),
                        ("waveform", ctypes.c_int), ("corner", R), ("hold", R)]

        class PeakValleyC(ctypes.Structure):
            _fields_ = [("cycle", ctypes.c_ulong), ("segment", ctypes.c_int), ("peak", R),
                        ("valley", R)]

        self.DetectorC, self.SegmentC, self.PeakValleyC = DetectorC, SegmentC, PeakValleyC
        self.lib.st_run.restype = ctypes.c_int
        self.lib.st_init.restype = ctypes.c_int


_LOOPS: dict[str, _Loop] = {}


def _compile_loop(station: Station, plant: Any, precision: str, substeps: int,
                  quantise: bool) -> _Loop:
    from backstep.export import _generate

    with tempfile.TemporaryDirectory() as tmpdir:
        tmp = Path(tmpdir)
        _sources(station, None, "bs", precision, tmp)
        measure, advance = _plant_functions(plant, station.rig, substeps, quantise)
        _generate({"m": measure, "a": advance}, "station_plant", tmp, "double")
        f32 = precision == "float32"
        loop = _fill("station_loop.c.in", {
            "prefix": "bs", "PREFIX": "BS", "n_states": plant.n_states,
            "n_sensors": plant.n_sensors, "n_plant_measured": plant.n_measured,
            "sz_arg": max(measure.sz_arg(), advance.sz_arg()),
            "sz_res": max(measure.sz_res(), advance.sz_res()),
            "sz_iw": max(measure.sz_iw(), advance.sz_iw(), 1),
            "sz_w": max(measure.sz_w(), advance.sz_w(), 1)})
        (tmp / "station_loop.c").write_text(loop)
        files = ["bs_station.c", "bs_station_casadi.c", "bs_program.c", "station_plant.c",
                 "station_loop.c"]
        digest = hashlib.sha256(b"".join((tmp / f).read_bytes() for f in files)
                                + precision.encode()).hexdigest()[:20]
        if digest in _LOOPS:
            return _LOOPS[digest]
        so = cache_dir() / f"station_loop_{digest}.so"
        if not so.exists():
            cc = shutil.which("gcc") or shutil.which("cc")
            if cc is None:
                raise RuntimeError("simulate_station: needs a C compiler (gcc): it runs the"
                                   " exported station C itself")
            flags = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
            if f32:
                flags += ["-Wdouble-promotion", "-Wfloat-conversion"]
            built = tmp / "loop.so"
            # The plant (double) and the loop glue are not target code: strict flags on the
            # station's files only.
            objs = []
            for f in files:
                strict = f.startswith("bs_")
                obj = tmp / (f + ".o")
                proc = subprocess.run([cc, *(flags if strict else ["-O2"]), "-fPIC", "-c",
                                       str(tmp / f), "-o", str(obj)], capture_output=True,
                                      text=True)
                if proc.returncode != 0:
                    raise RuntimeError(f"compiling {f} failed: {proc.stderr[:800]}")
                objs.append(str(obj))
            proc = subprocess.run([cc, "-shared", "-o", str(built), *objs, "-lm"],
                                  capture_output=True, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"linking the station loop failed: {proc.stderr[:800]}")
            partial = so.with_suffix(".tmp")
            shutil.copyfile(built, partial)
            partial.replace(so)
    real = ctypes.c_float if precision == "float32" else ctypes.c_double
    out = _Loop(so, real, plant.n_states, plant.n_sensors, int(plant.parameters.size))
    _LOOPS[digest] = out
    return out


@dataclass(frozen=True)
class StationRun:
    """A closed-loop run of the exported station; arrays indexed (signal, time).

    ``status`` is the step's return (status bits, or a negative fault code); ``mode``,
    ``action``, ``tripped`` (bit i: detector i), ``segment`` and ``cycles`` are the station's
    after each sample. ``peak_valley`` holds the records read out each sample (cycle,
    segment, peak, valley)."""

    t: np.ndarray
    x: np.ndarray
    y: np.ndarray
    u: np.ndarray
    yr: np.ndarray
    status: np.ndarray
    mode: np.ndarray
    action: np.ndarray
    tripped: np.ndarray
    segment: np.ndarray
    cycles: np.ndarray
    peak_valley: np.ndarray
    mode_names: tuple[str, ...]
    state_names: tuple[str, ...] = field(default=())
    diverged_at: int | None = None


@dataclass(frozen=True)
class Event:
    """Something the station did at a sample."""

    sample: int
    time_s: float
    kind: str
    text: str


def simulate_station(station: Station, plant: Any, duration_s: float, *,
                     program: Program | None = None, detectors: tuple[Detector, ...] | None = None,
                     precision: Literal["float32", "float64"] = "float64",
                     noise: bool = False, quantise: bool = False, seed: int = 0,
                     initial_state: np.ndarray | None = None, start_mode: str | None = None,
                     inject: dict[int, np.ndarray] | None = None,
                     commands: dict[int, str] | None = None, substeps: int = 2) -> StationRun:
    """Run the exported station C in closed loop with ``plant`` (compiled, sample for
    sample what the DSP runs).

    ``inject`` maps a measured channel (0..3, 0..4 in a station with a strain mode) to a
    per-sample array of values that replace the measurement (NaN in the array: no
    replacement; a NaN input is the ``"nan"`` command). ``detectors`` replaces the station's
    table for this run (the C takes it at ``<prefix>_station_init``; nothing is recompiled).
    ``commands`` maps a sample to ``"mode:<name>"`` (``set_mode``), ``"reset"``
    (``fault_reset``), ``"start"`` (``program_start``) or ``"nan"`` (a NaN on every input at
    that sample). The program starts at sample 0. A run that leaves the plant's envelope
    stops there (``diverged_at``; arrays cut).

    Raises
    ------
    ValueError
        Naming the argument: a duration under 2 samples, a plant without the extensometer
        for a strain station, an injected channel outside 0..3 (0..4) or
        of the wrong length, a command at a sample outside the run or not one of the above,
        a table the C refuses.
    RuntimeError
        Without a C compiler (the simulation is the exported C).
    """
    fs = station.sample_rate_Hz
    n = int(round(duration_s * fs))
    if n < 2:
        raise ValueError(f"duration_s: expected at least 2 samples, got {duration_s!r}")
    run_station = Station(station.modes, tuple(detectors) if detectors is not None
                          else station.detectors, station.hold_mode, station.blend_time_s,
                          station.ramp_time_s)  # validates a replacement table
    det_rows = detector_rows(run_station)
    seg_rows = segment_rows(station, program) if program is not None else []
    mode0 = station.mode_index(start_mode or (program.segments[0].mode if program else
                                              station.modes[0].name))
    pp = np.ascontiguousarray(plant.parameters, dtype=float)
    if initial_state is None:  # at rest where the first mode's design starts
        xp = plant.rest_state(float(station.modes[mode0].design.initial_state[0]))
    else:
        xp = np.asarray(initial_state, dtype=float).copy()
    xp = np.ascontiguousarray(xp, dtype=float)
    nz = (plant.sensor_noise[:, None] * np.random.default_rng(seed).standard_normal(
        (plant.n_sensors, n)) if noise else np.zeros((plant.n_sensors, n)))
    noise_a = np.asfortranarray(nz)
    nm = station.n_measured
    if plant.n_measured < nm:
        raise ValueError(f"plant: the station reads {nm} measured channels (a strain mode"
                         f" reads the extensometer at y[4]); {plant.name} gives"
                         f" {plant.n_measured}: use TwoChamberOptions(extensometer=True)")
    mask = np.zeros((nm, n), order="F")
    value = np.zeros((nm, n), order="F")
    for ch, arr in (inject or {}).items():
        if ch not in range(nm):
            raise ValueError(f"inject: expected measured channels 0..{nm - 1}, got {ch!r}")
        a = np.asarray(arr, dtype=float).ravel()
        if a.shape != (n,):
            raise ValueError(f"inject[{ch}]: expected {n} values, got {a.shape}")
        sel = np.isfinite(a)
        mask[ch, sel] = 1.0
        value[ch, sel] = a[sel]
    cmd = np.full(n, -1, dtype=np.int32)
    for k, c in (commands or {}).items():
        if not (isinstance(k, int) and 0 <= k < n):
            raise ValueError(f"commands: expected samples in 0..{n - 1}, got {k!r}")
        if c == "reset":
            cmd[k] = -2
        elif c == "start":
            cmd[k] = -3
        elif c == "nan":
            cmd[k] = -4
        elif c.startswith("mode:"):
            cmd[k] = station.mode_index(c[5:])
        else:
            raise ValueError(f"commands[{k}]: expected 'mode:<name>', 'reset', 'start' or 'nan',"
                             f" got {c!r}")
    loop = _compile_loop(station, plant, precision, substeps, quantise)
    det = (loop.DetectorC * max(len(det_rows), 1))(*[loop.DetectorC(*r) for r in det_rows])
    seg = (loop.SegmentC * max(len(seg_rows), 1))(*[loop.SegmentC(*r) for r in seg_rows])
    buf = ctypes.create_string_buffer(loop.size)
    rc = loop.lib.st_init(buf, mode0, det, len(det_rows), seg, len(seg_rows))
    if rc != 0:
        raise ValueError("station: the C refused the detector or program table")
    if program is not None:
        loop.lib.st_program_start(buf)
    X = np.zeros((plant.n_states, n), order="F")
    Y = np.zeros((nm, n), order="F")
    U = np.zeros(n)
    YR = np.zeros((5, n), order="F")
    info = np.zeros((6, n), dtype=np.int64, order="F")
    pv = np.zeros((4, n), order="F")
    npv = ctypes.c_int(0)
    dp = ctypes.POINTER(ctypes.c_double)

    def ptr(a: np.ndarray) -> Any:
        return a.ctypes.data_as(dp)

    done = loop.lib.st_run(buf, ctypes.c_int(n), ptr(xp), ptr(pp), ptr(noise_a), ptr(mask),
                           ptr(value), cmd.ctypes.data_as(ctypes.POINTER(ctypes.c_int)),
                           ptr(X), ptr(Y), ptr(U), ptr(YR),
                           info.ctypes.data_as(ctypes.POINTER(ctypes.c_longlong)), ptr(pv),
                           ctypes.byref(npv))
    m = n if done == 0 else done
    bounds = plant.divergence_bounds
    diverged = None if done == 0 else done - 1
    if bounds.size:
        with np.errstate(invalid="ignore"):
            bad = ~(np.abs(X[:, :m]) <= bounds[:, None]).all(axis=0)
        if bad.any():
            diverged = int(np.argmax(bad))
            m = diverged
    sl = slice(0, m)
    return StationRun(
        t=np.arange(m) / fs, x=X[:, sl].copy(), y=Y[:, sl].copy(), u=U[sl].copy(),
        yr=YR[:, sl].copy(), status=info[0, sl].copy(), mode=info[1, sl].copy(),
        action=info[2, sl].copy(), tripped=info[3, sl].copy(), segment=info[4, sl].copy(),
        cycles=info[5, sl].copy(), peak_valley=pv[:, :npv.value].copy(),
        mode_names=tuple(md.name for md in station.modes), state_names=plant.state_names,
        diverged_at=diverged)


def station_events(run: StationRun, station: Station, program: Program | None = None
                   ) -> list[Event]:
    """The events of a run, in sample order: detector trips (with the action in effect),
    mode switches, segment starts, end-of-count, faults, a divergence."""
    fs = station.sample_rate_Hz
    ev: list[Event] = []
    prev_trip = 0
    prev_mode = int(run.mode[0]) if run.mode.size else 0
    prev_seg = -1
    prev_fault = 0
    done = False
    seg_cycles0 = 0
    for k in range(run.t.size):
        trip = int(run.tripped[k])
        new = trip & ~prev_trip
        for i in range(MAX_DETECTORS):
            if new >> i & 1:
                d = station.detectors[i] if i < len(station.detectors) else None
                what = (f"{d.kind} {d.signal}" if d else f"detector {i}")
                ev.append(Event(k, k / fs, "trip", f"detector {i} ({what}) tripped; action"
                                f" {ACTIONS[int(run.action[k]) - 1] if run.action[k] else 'none'}"))
        prev_trip = trip
        seg = int(run.segment[k])
        if program is not None and seg != prev_seg and seg < len(program.segments):
            s = program.segments[seg]
            before = int(run.cycles[k - 1]) if k else 0
            if prev_seg >= 0 and program.segments[prev_seg].kind == "cyclic":
                ev.append(Event(k, k / fs, "count", f"segment {prev_seg} (cyclic) counted"
                                f" {before - seg_cycles0} of"
                                f" {program.segments[prev_seg].cycles} cycles; program total"
                                f" {before}"))
            seg_cycles0 = before
            ev.append(Event(k, k / fs, "segment", f"segment {seg}: {s.kind} in {s.mode}"))
            prev_seg = seg
        if int(run.mode[k]) != prev_mode:
            ev.append(Event(k, k / fs, "switch", f"mode {run.mode_names[prev_mode]} ->"
                            f" {run.mode_names[int(run.mode[k])]}"))
            prev_mode = int(run.mode[k])
        st = int(run.status[k])
        if st >= 0 and st & STATUS_BITS["program_done"] and not done:
            done = True
            ev.append(Event(k, k / fs, "end", f"program done: {int(run.cycles[k])} cycle(s)"
                            f" counted"))
        if st < 0 and prev_fault >= 0:
            ev.append(Event(k, k / fs, "fault", f"fault latched ({FAULT_CODES.get(st, st)}):"
                            f" 0 V"))
        prev_fault = st
    if run.diverged_at is not None:
        k = run.diverged_at
        ev.append(Event(k, k / fs, "diverged", "the plant left its envelope; run stopped"))
    return ev


def program_figure(run: StationRun, events: list[Event], station: Station, title: str) -> Any:
    """A whole program run: the active mode's output and reference, the command, the mode
    and the action in effect, with every event marked (trips red, switches blue)."""
    from backstep.plots import _plt

    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(11, 7.5), sharex=True,
                             gridspec_kw={"height_ratios": [3, 2, 1]})
    t = run.t
    ch = np.array([station.modes[int(m)].output.channel for m in run.mode], dtype=int)
    out = run.y[ch, np.arange(t.size)] if t.size else np.zeros(0)
    units = sorted({m.output.unit for m in station.modes})
    axes[0].plot(t, out, lw=0.8, label="measured output of the active mode")
    axes[0].plot(t, run.yr[0], lw=0.8, ls="--", label="reference")
    axes[0].set_ylabel(f"output ({', '.join(units)})")
    axes[1].plot(t, run.u, lw=0.6, color="k")
    u_max = station.rig.limits.u_max_V
    for s in (-1, 1):
        axes[1].axhline(s * u_max, color="r", lw=0.6, ls=":")
    axes[1].set_ylabel("command (V)")
    axes[2].step(t, run.mode, where="post", label="mode")
    axes[2].step(t, run.action, where="post", label="action")
    axes[2].set_yticks(range(max(len(station.modes), len(ACTIONS) + 1)))
    axes[2].set_ylabel("mode / action")
    axes[2].set_xlabel("time (s)")
    colours = {"trip": "r", "switch": "b", "fault": "m", "diverged": "m", "count": "g"}
    for e in events:
        if e.kind in colours:
            for ax in axes:
                ax.axvline(e.time_s, color=colours[e.kind], lw=0.6, alpha=0.7)
            axes[0].annotate(e.kind, (e.time_s, 1.0), xycoords=("data", "axes fraction"),
                             fontsize=7, rotation=90, va="top", color=colours[e.kind])
    axes[0].legend(loc="lower right", fontsize=8)
    axes[2].legend(loc="upper right", fontsize=8)
    axes[0].set_title(title)
    fig.tight_layout()
    return fig
