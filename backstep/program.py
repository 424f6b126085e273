"""Test programs: ramp, hold, cyclic blocks and end, as the exported station runs them.

A program is a list of :class:`Segment` values in SI units (the level, mean and amplitude
in the units of the segment mode's output: m for a displacement design, N for a force
design). The exported C runs it with integer counters only: samples per ramp or hold,
cycles per cyclic block, and a phase accumulator with ``f / fs = phase_step /
phase_modulus`` exactly (:func:`phase_fraction`), so that a 10^8-cycle block keeps its phase
(no floating-point time). A ``PROGRAM.toml`` holds the station (its modes, the design files
they come from, limits with their actions) and the segments; :func:`load_program_file`
validates one, every error a ``ValueError`` naming the file and the field.

Examples
--------
>>> seg = Segment("cyclic", mode="displacement", mean=1.3e-3, amplitude=0.5e-3,
...               frequency_Hz=30.0, cycles=100)
>>> phase_fraction(seg.frequency_Hz, 5000.0)
(3, 500)
>>> Program((Segment("ramp", "displacement", level=1e-3, duration_s=0.1), seg,
...          Segment("end", "displacement"))).duration_s(5000.0)
3.4334
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

if TYPE_CHECKING:
    from backstep.station import Detector, Station

__all__ = ["Segment", "Program", "SEGMENT_KINDS", "WAVEFORMS", "phase_fraction", "waveform",
           "load_program_file", "ProgramFile", "MAX_PHASE_MODULUS", "parse_limit",
           "design_limits", "MAX_LIMITS"]

SegmentKind = Literal["ramp", "hold", "cyclic", "end"]
SEGMENT_KINDS = ("ramp", "hold", "cyclic", "end")
#: Detectors a station runs (the design files' limits and the program file's together).
MAX_LIMITS = 16
#: The law needs four continuous derivatives of its reference: a sine has them; the
#: triangle and the trapezoid get them from smoothed corners (:func:`waveform`).
WAVEFORMS = ("sine", "triangle", "trapezoid")
#: The 9th-order smoothstep S9(s) = sum a_c s^c, c = 5..9 (as the station's blend).
_S9 = (126.0, -420.0, 540.0, -315.0, 70.0)


def _s9(s: float, order: int) -> float:
    """d^order S9 / ds^order at s (order -1: the integral from 0)."""
    out = 0.0
    for j, a in enumerate(_S9):
        c = j + 5
        if order == -1:
            out += a * s ** (c + 1) / (c + 1)
        else:
            k = math.prod(range(c - order + 1, c + 1))
            out += a * k * s ** (c - order) if c >= order else 0.0
    return out


def waveform(kind: str, theta: float, corner_fraction: float = 0.0,
             hold_fraction: float = 0.0) -> tuple[float, float, float, float, float]:
    """The unit waveform w(theta) in [-1, 1] over one cycle (theta in [0, 1), w(0) = 0 rising,
    as the sine) and its derivatives 1..4 in theta, as the station's C computes them.

    ``triangle`` and ``trapezoid``: linear ramps whose corners are smoothed over
    ``corner_fraction`` of a cycle each, the slope going to and from zero as the smoothstep
    S9 (its derivatives 1..4 vanish at both ends, so w has five continuous derivatives); a
    trapezoid holds its peak and valley for ``hold_fraction`` of a cycle each. The ramps'
    slope is V = 2 / (L + c), L = 1/2 - 2c - h their length.

    >>> [round(v, 12) + 0.0 for v in waveform("triangle", 0.25, 0.05)[:2]]  # the peak
    [1.0, 0.0]
    """
    if kind == "sine":
        th = 2 * math.pi * theta
        w = 2 * math.pi
        return (math.sin(th), w * math.cos(th), -w**2 * math.sin(th), -w**3 * math.cos(th),
                w**4 * math.sin(th))
    c, h = corner_fraction, hold_fraction
    sign = 1.0
    if theta >= 0.5:
        theta, sign = theta - 0.5, -1.0
    lin = 0.5 - 2 * c - h
    v = 2.0 / (lin + c)
    b1, b2, b3 = lin / 2, lin / 2 + c, lin / 2 + c + h
    if theta < b1:
        out = (v * theta, v, 0.0, 0.0, 0.0)
    elif theta < b2 or (b3 <= theta < b3 + c):
        first = theta < b2
        sc = (theta - (b1 if first else b3)) / c
        w0 = (v * b1 + v * c * (sc - _s9(sc, -1))) if first else 1.0 - v * c * _s9(sc, -1)
        w1 = v * (1.0 - _s9(sc, 0)) if first else -v * _s9(sc, 0)
        out = (w0, w1, -v * _s9(sc, 1) / c, -v * _s9(sc, 2) / c**2, -v * _s9(sc, 3) / c**3)
    elif theta < b3:
        out = (1.0, 0.0, 0.0, 0.0, 0.0)
    else:
        out = (1.0 - v * c / 2 - v * (theta - b3 - c), -v, 0.0, 0.0, 0.0)
    return tuple(sign * x for x in out)  # type: ignore[return-value]
#: The phase accumulator's modulus fits a 32-bit unsigned long with room for one step.
MAX_PHASE_MODULUS = 2**31 - 1
#: Longest ramp or hold the C counts in one segment (32-bit sample counter).
MAX_SEGMENT_SAMPLES = 2**32 - 1


def phase_fraction(frequency_Hz: float, sample_rate_Hz: float) -> tuple[int, int]:
    """``f / fs`` as (phase_step, phase_modulus), the closest fraction with a modulus of at
    most :data:`MAX_PHASE_MODULUS` (exact for a rational f / fs such as 30 / 5000)."""
    frac = (Fraction(frequency_Hz) / Fraction(sample_rate_Hz)).limit_denominator(
        MAX_PHASE_MODULUS)
    return frac.numerator, frac.denominator


@dataclass(frozen=True)
class Segment:
    """One program segment. ``mode`` is a station mode name; ``level``, ``mean`` and
    ``amplitude`` are in that mode's output units (SI)."""

    kind: SegmentKind
    mode: str
    level: float = 0.0
    duration_s: float = 0.0
    mean: float = 0.0
    amplitude: float = 0.0
    frequency_Hz: float = 0.0
    cycles: int = 0
    waveform: Literal["sine", "triangle", "trapezoid"] = "sine"
    corner_fraction: float = 0.0
    hold_fraction: float = 0.0

    def __post_init__(self) -> None:
        if self.kind not in SEGMENT_KINDS:
            raise ValueError(f"kind: expected one of {', '.join(SEGMENT_KINDS)}, got {self.kind!r}")
        if not isinstance(self.mode, str) or not self.mode:
            raise ValueError(f"mode: expected a mode name, got {self.mode!r}")
        if self.waveform not in WAVEFORMS:
            raise ValueError(f"waveform: expected one of {', '.join(WAVEFORMS)} (the law needs"
                             f" four continuous derivatives), got {self.waveform!r}")
        for name in ("level", "duration_s", "mean", "amplitude", "frequency_Hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        if self.kind in ("ramp", "hold") and not self.duration_s > 0:
            raise ValueError(f"time_s: expected a positive duration for a {self.kind}, got"
                             f" {self.duration_s!r}")
        for name in ("corner_fraction", "hold_fraction"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"{name}: expected a finite number, got {v!r}")
        if self.waveform == "sine" and (self.corner_fraction or self.hold_fraction):
            raise ValueError("corner_fraction: a sine has no corners (triangle, trapezoid)")
        if self.waveform in ("triangle", "trapezoid"):
            if not 0 < self.corner_fraction:
                raise ValueError(f"corner_fraction: expected a positive fraction of a cycle"
                                 f" (the corners must be smoothed), got {self.corner_fraction!r}")
            if self.waveform == "triangle" and self.hold_fraction:
                raise ValueError("hold_fraction: a triangle does not hold (trapezoid)")
            if self.waveform == "trapezoid" and not self.hold_fraction > 0:
                raise ValueError(f"hold_fraction: expected a positive fraction of a cycle,"
                                 f" got {self.hold_fraction!r}")
            if not 4 * self.corner_fraction + 2 * self.hold_fraction < 1:
                raise ValueError(f"corner_fraction: 4 corners and 2 holds must leave room for"
                                 f" the ramps (4 x {self.corner_fraction:g} + 2 x"
                                 f" {self.hold_fraction:g} < 1)")
        if self.kind == "cyclic":
            if not self.frequency_Hz > 0:
                raise ValueError(f"frequency_Hz: expected a positive frequency, got"
                                 f" {self.frequency_Hz!r}")
            if not self.amplitude > 0:
                raise ValueError(f"amplitude: expected a positive amplitude, got"
                                 f" {self.amplitude!r}")
            if isinstance(self.cycles, bool) or not isinstance(self.cycles, int) \
                    or not 1 <= self.cycles <= 2**32 - 1:
                raise ValueError(f"cycles: expected an integer in 1..{2**32 - 1}, got"
                                 f" {self.cycles!r}")

    def samples(self, sample_rate_Hz: float) -> int:
        """Samples of a ramp or hold (at least one)."""
        return max(1, int(round(self.duration_s * sample_rate_Hz)))


@dataclass(frozen=True)
class Program:
    """Segments run in order; the last is an ``end`` (the station then holds)."""

    segments: tuple[Segment, ...]

    def __post_init__(self) -> None:
        segs = tuple(self.segments)
        if not segs or not all(isinstance(s, Segment) for s in segs):
            raise ValueError("segments: expected at least one Segment")
        if segs[-1].kind != "end":
            raise ValueError(f"segments[{len(segs) - 1}].kind: the last segment must be 'end',"
                             f" got {segs[-1].kind!r}")
        if any(s.kind == "end" for s in segs[:-1]):
            raise ValueError("segments: 'end' only as the last segment")
        object.__setattr__(self, "segments", segs)

    def duration_s(self, sample_rate_Hz: float) -> float:
        """Samples until the end segment, in seconds (cycles at their exact f / fs)."""
        n = 0
        for s in self.segments:
            if s.kind in ("ramp", "hold"):
                n += s.samples(sample_rate_Hz)
            elif s.kind == "cyclic":
                step, modulus = phase_fraction(s.frequency_Hz, sample_rate_Hz)
                n += -(-s.cycles * modulus // step)  # ceil: the sample the last cycle closes
        return n / sample_rate_Hz

    def modes(self) -> tuple[str, ...]:
        return tuple(dict.fromkeys(s.mode for s in self.segments))


@dataclass(frozen=True)
class ProgramFile:
    """A validated PROGRAM.toml: the station it runs on and its program."""

    path: Path
    station: Station
    program: Program
    design_paths: tuple[Path, ...] = ()
    #: Where each of ``station.detectors`` was written: "<design file> limits[k]" (a
    #: design file's, first, mode by mode) or "<program file> limit[k]".
    limit_sources: tuple[str, ...] = ()


def _where(path: Path | None, field: str) -> str:
    return field if path is None else f"{path}: {field}"


def _number(path: Path | None, field: str, value: Any, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise ValueError(f"{_where(path, field)}: expected a finite number, got {value!r}")
    if positive and not value > 0:
        raise ValueError(f"{_where(path, field)}: expected a positive number, got {value!r}")
    return float(value)


def _only(path: Path | None, where: str, table: dict[str, Any], allowed: set[str]) -> None:
    extra = sorted(set(table) - allowed)
    if extra:
        raise ValueError(f"{_where(path, f'{where}.{extra[0]}')}: unknown field (expected"
                         f" {', '.join(sorted(allowed))})")


def _unit_field(path: Path | None, where: str, table: dict[str, Any], base: str, unit: str,
                required: bool = True) -> float | None:
    key = f"{base}_{unit}" if unit else base
    others = [k for k in table if k.startswith(f"{base}_") or k == base]
    if key not in table:
        if others:
            raise ValueError(f"{_where(path, f'{where}.{others[0]}')}: expected {key} (this"
                             f" output is in {unit or 'no unit'})")
        if required:
            raise ValueError(f"{_where(path, f'{where}.{key}')}: missing")
        return None
    return _number(path, f"{where}.{key}", table[key])


def parse_limit(path: Path | None, where: str, lim: Any, units: dict[str, str], *,
                error_allowed: bool = True) -> Detector:
    """One limit table (a PROGRAM.toml ``[[limit]]``, a design file's ``limits`` entry) as a
    :class:`~backstep.station.Detector`: kind, signal, action and the kind's fields with
    their units in their names (a signal's unit; the modes' for ``error``, which needs
    modes of one unit, ``units`` by mode name).

    Raises
    ------
    ValueError
        Naming ``path`` (when given) and the field: an unknown kind, signal, action or
        field, a field in another unit, a missing or impossible value.
    """
    from backstep.station import ACTIONS, DETECTOR_KINDS, SIGNALS, Detector

    if not isinstance(lim, dict):
        raise ValueError(f"{_where(path, where)}: expected a table")
    kind = lim.get("kind", "range")
    if kind not in DETECTOR_KINDS:
        raise ValueError(f"{_where(path, where + '.kind')}: expected one of"
                         f" {', '.join(DETECTOR_KINDS)}, got {kind!r}")
    signal = lim.get("signal", {"stuck": "command", "stiffness": "force"}.get(kind))
    if signal not in SIGNALS:
        raise ValueError(f"{_where(path, where + '.signal')}: expected one of"
                         f" {', '.join(SIGNALS)}, got {signal!r}")
    action = lim.get("action")
    if action not in ACTIONS:
        raise ValueError(f"{_where(path, where + '.action')}: expected one of"
                         f" {', '.join(ACTIONS)}, got {action!r}")
    if signal == "error":
        if not error_allowed:
            raise ValueError(f"{_where(path, where + '.signal')}: 'error' is the active"
                             f" mode's tracking error: set its limit in the program file")
        if len(set(units.values())) != 1:
            raise ValueError(f"{_where(path, where + '.signal')}: a tracking-error limit"
                             f" needs modes of one unit, got {units}")
        unit = next(iter(units.values()))
    else:
        unit = SIGNALS[signal]
    common = {"kind", "signal", "action"}
    lower = upper = min_peak = stiffness = motion = None
    fraction = 0.0
    time_s = 0.0
    if kind == "range":
        lower = _unit_field(path, where, lim, "lower", unit, required=False)
        upper = _unit_field(path, where, lim, "upper", unit, required=False)
        _only(path, where, lim, common | {f"lower_{unit}" if unit else "lower",
                                          f"upper_{unit}" if unit else "upper"})
        if lower is None and upper is None:
            raise ValueError(f"{_where(path, where)}: a range limit needs lower_{unit}"
                             f" and/or upper_{unit}")
    elif kind in ("constant", "stuck"):
        _only(path, where, lim, common | {"time_s"})
        time_s = _number(path, f"{where}.time_s", lim.get("time_s"), positive=True)
    elif kind == "stiffness":
        _only(path, where, lim, common | {"window_s", "min_stiffness_N_per_m",
                                          "min_motion_m"})
        time_s = _number(path, f"{where}.window_s", lim.get("window_s"), positive=True)
        stiffness = _number(path, f"{where}.min_stiffness_N_per_m",
                            lim.get("min_stiffness_N_per_m"), positive=True)
        motion = _number(path, f"{where}.min_motion_m", lim.get("min_motion_m"),
                         positive=True)
    else:
        min_peak = _unit_field(path, where, lim, "min_peak", unit)
        _only(path, where, lim, common | {"fraction", "window_s",
                                          f"min_peak_{unit}" if unit else "min_peak"})
        fraction = _number(path, f"{where}.fraction", lim.get("fraction"), positive=True)
        time_s = _number(path, f"{where}.window_s", lim.get("window_s"), positive=True)
    try:
        return Detector(kind, signal, action, lower=lower, upper=upper, fraction=fraction,
                        time_s=time_s, min_peak=min_peak, min_stiffness_N_per_m=stiffness,
                        min_motion_m=motion)
    except ValueError as exc:
        raise ValueError(f"{_where(path, where)}: {exc}") from None


def design_limits(design: Any) -> tuple[Detector, ...]:
    """The limits a design file carries (its ``limits`` list, :attr:`Design.limits`) as
    detectors, in the design's output unit; a tracking-error limit is the program file's.

    Raises
    ------
    ValueError
        Naming the field (``limits[2].upper_m``) as :func:`parse_limit` does.
    """
    from backstep.station import design_output

    units = {"design": design_output(design).unit}
    return tuple(parse_limit(None, f"limits[{k}]", lim, units, error_allowed=False)
                 for k, lim in enumerate(getattr(design, "limits", ())))


def load_program_file(path: str | Path) -> ProgramFile:
    """Read and validate a PROGRAM.toml (station, limits, segments; see docs/c-api.md).

    Raises
    ------
    ValueError
        Naming the file and the field: unknown fields, units that do not match the output
        (``level_N`` for a displacement mode), a design that does not load, modes that are
        not the same rig, an empty program.
    """
    from backstep.design import load_design
    from backstep.station import (
        Station,
        StationMode,
        design_output,
    )

    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"{path}: not valid TOML ({exc})") from None
    except UnicodeDecodeError:
        raise ValueError(f"{path}: not a UTF-8 text file") from None
    _only(path, "", data, {"station", "limit", "segment"})
    st = data.get("station")
    if not isinstance(st, dict):
        raise ValueError(f"{_where(path, 'station')}: missing ([station] with modes)")
    _only(path, "station", st, {"modes", "hold_mode", "blend_time_s", "ramp_time_s"})
    raw_modes = st.get("modes")
    if not isinstance(raw_modes, list) or not raw_modes:
        raise ValueError(f"{_where(path, 'station.modes')}: expected a list of"
                         f" {{name, design}} tables")
    modes = []
    design_paths = []
    for i, m in enumerate(raw_modes):
        where = f"station.modes[{i}]"
        if not isinstance(m, dict):
            raise ValueError(f"{_where(path, where)}: expected a table {{name, design}}")
        name, design_file = m.get("name"), m.get("design")
        if not isinstance(name, str) or not name.isidentifier():
            raise ValueError(f"{_where(path, where + '.name')}: expected a name (letters, digits,"
                             f" _), got {name!r}")
        if not isinstance(design_file, str):
            raise ValueError(f"{_where(path, where + '.design')}: expected a design file name")
        design_path = (path.parent / design_file)
        design_paths.append(design_path)
        try:
            design = load_design(design_path)
        except (ValueError, OSError) as exc:
            raise ValueError(f"{_where(path, where + '.design')}: {exc}") from None
        out = design_output(design)
        safe = _unit_field(path, where, m, "safe_level", out.unit, required=False)
        _only(path, where, m, {"name", "design", f"safe_level_{out.unit}"})
        modes.append(StationMode(name, design, safe_level=out.rest_level if safe is None
                                 else safe))
    names = [m.name for m in modes]
    if len(set(names)) != len(names):
        raise ValueError(f"{_where(path, 'station.modes')}: mode names repeat ({names})")
    units = {m.name: design_output(m.design).unit for m in modes}
    hold = st.get("hold_mode", names[0])
    if hold not in names:
        raise ValueError(f"{_where(path, 'station.hold_mode')}: expected one of {names}, got"
                         f" {hold!r}")
    blend = _number(path, "station.blend_time_s", st.get("blend_time_s", 0.01), positive=True)
    ramp = _number(path, "station.ramp_time_s", st.get("ramp_time_s", 0.5), positive=True)
    detectors = [d for m in modes for d in design_limits(m.design)]
    sources = [f"{design_paths[j]} limits[{k}]" for j, m in enumerate(modes)
               for k in range(len(design_limits(m.design)))]
    for i, lim in enumerate(data.get("limit", [])):
        detectors.append(parse_limit(path, f"limit[{i}]", lim, units))
        sources.append(f"{path} limit[{i}]")
    if len(detectors) > MAX_LIMITS:
        raise ValueError(f"{_where(path, 'limit')}: at most {MAX_LIMITS} limits in all, the"
                         f" design files' and this file's; got {len(detectors)}")
    try:
        station = Station(tuple(modes), tuple(detectors), hold_mode=hold, blend_time_s=blend,
                          ramp_time_s=ramp)
    except ValueError as exc:
        m = re.match(r"detectors\[(\d+)\]\.?(.*)", str(exc))
        if m:  # name the file and the entry the limit came from
            raise ValueError(f"{sources[int(m.group(1))]}{'.' if m.group(2)[:1] != ':' else ''}"
                             f"{m.group(2)}".replace(f"{path} limit", f"{path}: limit", 1)
                             ) from None
        raise ValueError(f"{_where(path, 'station')}: {exc}") from None
    fs = station.sample_rate_Hz
    raw_segs = data.get("segment")
    if not isinstance(raw_segs, list) or not raw_segs:
        raise ValueError(f"{_where(path, 'segment')}: missing ([[segment]] tables: ramp, hold,"
                         f" cyclic, end)")
    segments = []
    mode = names[0]
    for i, sg in enumerate(raw_segs):
        where = f"segment[{i}]"
        if not isinstance(sg, dict):
            raise ValueError(f"{_where(path, where)}: expected a table")
        kind = sg.get("kind")
        if kind not in SEGMENT_KINDS:
            raise ValueError(f"{_where(path, where + '.kind')}: expected one of"
                             f" {', '.join(SEGMENT_KINDS)}, got {kind!r}")
        mode = sg.get("mode", mode)
        if mode not in names:
            raise ValueError(f"{_where(path, where + '.mode')}: expected one of {names}, got"
                             f" {mode!r}")
        unit = units[mode]
        kw: dict[str, Any] = {}
        if kind == "ramp":
            kw["level"] = _unit_field(path, where, sg, "level", unit)
            _only(path, where, sg, {"kind", "mode", f"level_{unit}", "time_s"})
            kw["duration_s"] = _number(path, f"{where}.time_s", sg.get("time_s"), positive=True)
        elif kind == "hold":
            _only(path, where, sg, {"kind", "mode", "time_s"})
            kw["duration_s"] = _number(path, f"{where}.time_s", sg.get("time_s"), positive=True)
        elif kind == "cyclic":
            kw["mean"] = _unit_field(path, where, sg, "mean", unit)
            kw["amplitude"] = _unit_field(path, where, sg, "amplitude", unit)
            _only(path, where, sg, {"kind", "mode", "waveform", f"mean_{unit}",
                                    f"amplitude_{unit}", "frequency_Hz", "cycles",
                                    "corner_fraction", "hold_fraction"})
            for name in ("corner_fraction", "hold_fraction"):
                if name in sg:
                    kw[name] = _number(path, f"{where}.{name}", sg[name])
            kw["frequency_Hz"] = _number(path, f"{where}.frequency_Hz", sg.get("frequency_Hz"),
                                         positive=True)
            if not kw["frequency_Hz"] < fs / 20:
                raise ValueError(f"{_where(path, where + '.frequency_Hz')}: expected below"
                                 f" fs/20 = {fs / 20:g} Hz, got {kw['frequency_Hz']:g}")
            kw["cycles"] = sg.get("cycles")
            kw["waveform"] = sg.get("waveform", "sine")
        else:
            _only(path, where, sg, {"kind", "mode"})
        try:
            segments.append(Segment(kind, mode, **kw))
        except ValueError as exc:
            raise ValueError(f"{_where(path, where)}: {exc}") from None
        if kind in ("ramp", "hold") and segments[-1].samples(fs) > MAX_SEGMENT_SAMPLES:
            raise ValueError(f"{_where(path, where + '.time_s')}: more than"
                             f" {MAX_SEGMENT_SAMPLES} samples")
    try:
        program = Program(tuple(segments))
    except ValueError as exc:
        raise ValueError(f"{_where(path, 'segment')}: {exc}") from None
    return ProgramFile(path, station, program, tuple(design_paths), tuple(sources))
