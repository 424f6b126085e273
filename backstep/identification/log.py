"""The experiment log ``identify`` reads, and its checks.

A log is a CSV with units in the column names, as the specimen CSVs (read by
:func:`backstep.tables.read_table`, so in any of the lab dialects it accepts): ``time_s``
(or ``_ms``), ``command_V`` (the command sent to the servo amplifier, dither included),
``position_m`` / ``_mm`` / ``_um`` / ``_V``, ``pressure_Pa`` / ``_kPa`` / ``_MPa`` / ``_bar``
(the load pressure P_L = P_A - P_B), and optionally ``spool_1`` (dimensionless, +-1 at full
opening; also ``spool_-``, ``spool_%`` or a bare ``spool``, read as dimensionless and said so
in :attr:`ExperimentLog.assumptions`) or ``spool_V`` (LVDT, 10 V at full opening) and
``force_N`` / ``_kN`` / ``_V`` (load cell). Volts are converted with the rig's calibrations.
Other columns are ignored.

:func:`check_log` finds what makes a log unusable (``defect``: sampling, gaps, a saturated
command, clipped sensors) and what it lacks for some parameters (``excitation``: power
above ~150 Hz, velocity reversals, the pressure range and both spool directions), each one
line naming the column and the problem.

Examples
--------
>>> import numpy as np
>>> from backstep.rig import paper_rig
>>> t = np.arange(2000) / 5000.0
>>> log = ExperimentLog(t, np.sin(2 * np.pi * 5 * t), 1.3e-3 + 0 * t, 0 * t)
>>> check = check_log(log, paper_rig())
>>> [i.message for i in check.defects]
["column 'position_mm': constant (0.0013 SI): no signal", "column 'pressure_MPa': constant (0 SI): no signal"]
>>> [i.column for i in check.lacks][:1]     # a plain 5 Hz command: no dither band
['command_V']
"""

from __future__ import annotations

import io
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.signal

from backstep.plant import measurement_quantisation
from backstep.rig import Rig
from backstep.tables import ColumnSpec, read_table

__all__ = ["ExperimentLog", "LogIssue", "LogCheck", "LogDefect", "log_columns", "read_log",
           "write_log", "check_log", "MAX_LOG_ROWS", "LOG_HEADER"]

#: At most 2 minutes at 5 kHz: the reader refuses longer files (bounded memory and work;
#: identification fits at most ``IdentificationOptions.max_fit_s`` of it).
MAX_LOG_ROWS = 600_000
#: Header written by :func:`write_log` (and read back by :func:`read_log`).
LOG_HEADER = ("time_s", "command_V", "position_mm", "pressure_MPa", "spool_1", "force_N")
#: Below this the valve (~250 Hz) and the oil column are not resolved.
MIN_SAMPLE_RATE_Hz = 2000.0
MIN_DURATION_s = 0.25
#: The band the dither must reach: the valve's and the oil column's dynamics (Section "what
#: an experiment must excite" in docs/identification.md).
HIGH_BAND_Hz = 150.0
#: Thresholds (measured on excitation logs and plain sine tests; see the docs).
MIN_HIGH_BAND_FRACTION = 0.02
MIN_VELOCITY_REVERSALS = 20
REVERSAL_VELOCITY_m_per_s = 5.0e-3
#: Against the supply pressure the log implies (:func:`~backstep.identification.equation_error.
#: implied_supply_pressure`), not the rig file's: P_s came out within 1 % (standard error
#: 0.3-0.9 %) from 2 s logs at 17 % down to 6 % of the true P_s (``bench_identify.py
#: --supply``); a parameter whose standard error exceeds 10 % is not identified anyway.
MIN_PRESSURE_FRACTION = 0.05
#: A log whose rate is off the rig's ``limits.sample_rate_Hz`` by more than this is refused:
#: a wrong time base scales the identified mass (T^2) and every rate (T).
SAMPLE_RATE_TOLERANCE = 0.01
#: A force beyond this multiple of the actuator's P_s A is a unit slip, not a measurement.
FORCE_PLAUSIBLE_FACTOR = 2.0
#: A spool reading beyond this (full opening is +-1) is a unit slip.
SPOOL_PLAUSIBLE_MAX = 1.5
MIN_SPOOL_FRACTION_EACH_WAY = 0.05


def log_columns(rig: Rig) -> tuple[ColumnSpec, ...]:
    """The columns of a log, with the rig's calibrations for volt columns."""
    s = rig.sensors
    return (
        ColumnSpec("time", {"s": 1.0, "ms": 1e-3}),
        ColumnSpec("command", {"mV": 1e-3}, 1.0, aliases=("u",)),
        ColumnSpec("position", {"m": 1.0, "mm": 1e-3, "um": 1e-6}, 1.0 / s.displacement_V_per_m,
                   aliases=("displacement",)),
        ColumnSpec("pressure", {"Pa": 1.0, "kPa": 1e3, "MPa": 1e6, "bar": 1e5},
                   aliases=("load_pressure",)),
        ColumnSpec("spool", {"1": 1.0, "-": 1.0, "%": 0.01}, 0.1, required=False,
                   dimensionless="1"),
        ColumnSpec("force", {"N": 1.0, "kN": 1e3}, 1.0 / s.force_V_per_N, required=False),
    )


def _column_array(name: str, values: Any, n: int | None) -> np.ndarray:
    arr = np.asarray(values, dtype=float)
    if arr.ndim != 1 or (n is not None and arr.size != n):
        raise ValueError(f"log.{name}: expected a 1-D array of {n} samples, got shape {arr.shape}")
    if not np.isfinite(arr).all():
        raise ValueError(f"log.{name}: expected finite values")
    return arr


@dataclass(frozen=True, eq=False)
class ExperimentLog:
    """A logged experiment in SI, one value per sample (arrays of equal length).

    ``spool`` and ``force_N`` are None when the rig did not log them. ``columns`` maps the
    canonical names to the column headers of the file (used in messages); ``assumptions``
    what the reader assumed (encoding, delimiter, units, a unitless ``spool`` column read as
    dimensionless).
    """

    time_s: np.ndarray
    command_V: np.ndarray
    position_m: np.ndarray
    pressure_Pa: np.ndarray
    spool: np.ndarray | None = None
    force_N: np.ndarray | None = None
    source: str = ""
    columns: dict[str, str] = field(default_factory=lambda: dict(zip(
        ("time", "command", "position", "pressure", "spool", "force"), LOG_HEADER, strict=True)))
    assumptions: tuple[str, ...] = ()

    def __post_init__(self) -> None:
        t = _column_array("time_s", self.time_s, None)
        object.__setattr__(self, "time_s", t)
        for name in ("command_V", "position_m", "pressure_Pa", "spool", "force_N"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, _column_array(name, getattr(self, name), t.size))
        if t.size < 2:
            raise ValueError("log: expected at least 2 samples")

    @property
    def n_samples(self) -> int:
        return int(self.time_s.size)

    @property
    def sample_period_s(self) -> float:
        """The median sample spacing."""
        return float(np.median(np.diff(self.time_s)))

    @property
    def sample_rate_Hz(self) -> float:
        return 1.0 / self.sample_period_s

    @property
    def duration_s(self) -> float:
        return self.n_samples * self.sample_period_s

    def column(self, name: str) -> str:
        """The header of the canonical column ``name`` (as in the file)."""
        return self.columns.get(name, name)

    def segment(self, start: int, stop: int) -> ExperimentLog:
        """Samples ``start:stop`` as a log of their own."""
        def cut(a: np.ndarray | None) -> np.ndarray | None:
            return None if a is None else a[start:stop]

        return ExperimentLog(self.time_s[start:stop], self.command_V[start:stop],
                             self.position_m[start:stop], self.pressure_Pa[start:stop],
                             cut(self.spool), cut(self.force_N), self.source, dict(self.columns))

    def without(self, *names: str) -> ExperimentLog:
        """The same log with the optional signals ``"spool"`` and/or ``"force"`` removed."""
        unknown = set(names) - {"spool", "force"}
        if unknown:
            raise ValueError(f"log.without: only 'spool' and 'force' can be removed, got {unknown}")
        return ExperimentLog(self.time_s, self.command_V, self.position_m, self.pressure_Pa,
                             None if "spool" in names else self.spool,
                             None if "force" in names else self.force_N, self.source,
                             dict(self.columns))

    def to_csv(self) -> str:
        """CSV text with the header :data:`LOG_HEADER` (columns given only)."""
        cols = [("time_s", self.time_s), ("command_V", self.command_V),
                ("position_mm", self.position_m * 1e3), ("pressure_MPa", self.pressure_Pa * 1e-6)]
        if self.spool is not None:
            cols.append(("spool_1", self.spool))
        if self.force_N is not None:
            cols.append(("force_N", self.force_N))
        buf = io.StringIO()
        np.savetxt(buf, np.column_stack([c for _, c in cols]), fmt="%.10g", delimiter=",",
                   header=",".join(n for n, _ in cols), comments="")
        return buf.getvalue()


def read_log(path: str | Path, rig: Rig, *, max_rows: int = MAX_LOG_ROWS) -> ExperimentLog:
    """Read a log CSV (units in the column names). ValueError naming file, line, column.

    TypeError if ``path`` is not a path or ``rig`` not a Rig.
    """
    if isinstance(path, bool) or not isinstance(path, str | os.PathLike):
        raise TypeError(f"read_log: path must be a str or pathlib.Path, got {type(path).__name__}")
    if not isinstance(rig, Rig):
        raise TypeError(f"read_log: rig must be a backstep.rig.Rig (see backstep.io.load_rig),"
                        f" got {type(rig).__name__}")
    table = read_table(path, log_columns(rig), max_rows=max_rows)
    d = table.data
    return ExperimentLog(d["time"], d["command"], d["position"], d["pressure"], d.get("spool"),
                         d.get("force"), str(path), dict(table.header), table.assumptions)


def write_log(path: str | Path, log: ExperimentLog) -> None:
    """Write ``log`` as CSV atomically (the format :func:`read_log` reads)."""
    from backstep.io import write_atomic

    write_atomic(path, log.to_csv())


IssueKind = Literal["defect", "excitation"]


@dataclass(frozen=True)
class LogIssue:
    """One problem of a log: ``defect`` (unusable) or ``excitation`` (some parameters lack
    information: ``parameters`` names them)."""

    column: str
    problem: str
    kind: IssueKind = "defect"
    parameters: tuple[str, ...] = ()

    @property
    def message(self) -> str:
        return f"column {self.column!r}: {self.problem}"


class LogDefect(ValueError):
    """A log that cannot be identified from; ``issues`` holds every problem found."""

    def __init__(self, source: str, issues: tuple[LogIssue, ...]):
        self.issues = issues
        more = f" (and {len(issues) - 1} more problem(s))" if len(issues) > 1 else ""
        super().__init__(f"{source}: {issues[0].message}{more}")


@dataclass(frozen=True)
class LogCheck:
    """What :func:`check_log` found, and the figures it judged by."""

    issues: tuple[LogIssue, ...]
    sample_rate_Hz: float
    high_band_fraction: float
    velocity_reversals: int
    pressure_fraction: float
    spool_fraction_each_way: tuple[float, float]
    supply_pressure_Pa: float = math.nan
    supply_pressure_source: Literal["log", "rig", "given", ""] = ""

    @property
    def defects(self) -> tuple[LogIssue, ...]:
        return tuple(i for i in self.issues if i.kind == "defect")

    @property
    def lacks(self) -> tuple[LogIssue, ...]:
        return tuple(i for i in self.issues if i.kind == "excitation")

    def to_dict(self) -> dict[str, Any]:
        return {"issues": [{"column": i.column, "problem": i.problem, "kind": i.kind,
                            "parameters": list(i.parameters)} for i in self.issues],
                "sample_rate_Hz": self.sample_rate_Hz,
                "high_band_fraction": self.high_band_fraction,
                "velocity_reversals": self.velocity_reversals,
                "pressure_fraction": self.pressure_fraction,
                "spool_fraction_each_way": list(self.spool_fraction_each_way),
                "supply_pressure_Pa": self.supply_pressure_Pa,
                "supply_pressure_source": self.supply_pressure_source}


def _sampling_issues(log: ExperimentLog, rig: Rig) -> list[LogIssue]:
    col = log.column("time")
    dt = np.diff(log.time_s)
    bad = np.nonzero(dt <= 0)[0]
    if bad.size:
        k = int(bad[0]) + 1
        return [LogIssue(col, f"not increasing at sample {k} (data line {k + 2}, t ="
                              f" {log.time_s[k]:.6g} s)")]
    T = float(np.median(dt))
    issues = []
    gaps = np.nonzero(dt > 1.5 * T)[0]
    if gaps.size:
        k = int(gaps[0])
        issues.append(LogIssue(col, f"{gaps.size} gap(s) in the sampling, the first of"
                                    f" {1e3 * dt[k]:.4g} ms at t = {log.time_s[k]:.6g} s (data line"
                                    f" {k + 2}; sample period {1e3 * T:.4g} ms)"))
    jitter = np.abs(dt - T) > 0.01 * T
    jitter &= dt <= 1.5 * T
    if jitter.any():
        k = int(np.argmax(jitter))
        issues.append(LogIssue(col, f"not uniformly sampled: {int(jitter.sum())} interval(s)"
                                    f" differ from the median {1e3 * T:.4g} ms by more than 1 %,"
                                    f" the first at t = {log.time_s[k]:.6g} s"))
    fs = 1.0 / T
    rig_fs = rig.limits.sample_rate_Hz
    if abs(fs / rig_fs - 1) > SAMPLE_RATE_TOLERANCE:
        issues.insert(0, LogIssue(col, f"sampled at {fs:.6g} Hz but the rig's loop runs at"
                                       f" {rig_fs:.6g} Hz (limits.sample_rate_Hz): a time base"
                                       f" {fs / rig_fs:.4g}x off would scale the identified mass by"
                                       f" {(rig_fs / fs) ** 2:.3g} and every rate by {fs / rig_fs:.3g};"
                                       f" fix the time column's unit or the rig file"))
    if fs < MIN_SAMPLE_RATE_Hz:
        issues.append(LogIssue(col, f"sampled at {fs:.4g} Hz; the valve and the oil column"
                                    f" (~250 Hz) need at least {MIN_SAMPLE_RATE_Hz:g} Hz"))
    if log.n_samples * T < MIN_DURATION_s:
        issues.append(LogIssue(col, f"{log.n_samples * T:.3g} s of log; at least"
                                    f" {MIN_DURATION_s:g} s needed"))
    return issues


def _flat_extremes(x: np.ndarray, min_run: int = 5, min_places: int = 2) -> tuple[float, int] | None:
    """A value at the signal's max or min held for >= ``min_run`` samples at >= ``min_places``
    places, entered steeply (10 quanta within 3 samples): the signature of a clipped signal.
    Returns (level, samples held) or None."""
    steps = np.abs(np.diff(x))
    positive = steps[steps > 0]
    if positive.size == 0:
        return None
    quantum = float(positive.min())
    for level in (float(x.max()), float(x.min())):
        at = np.r_[False, x == level, False]
        starts = np.nonzero(~at[:-1] & at[1:])[0]
        ends = np.nonzero(at[:-1] & ~at[1:])[0]
        runs = [(s, e) for s, e in zip(starts, ends, strict=True) if e - s >= min_run]
        steep = [(s, e) for s, e in runs if s >= 3 and abs(x[s] - x[s - 3]) >= 10 * quantum]
        if len(steep) >= min_places:
            return level, int(sum(e - s for s, e in steep))
    return None


def _peak(values: np.ndarray) -> tuple[float, int]:
    """The largest magnitude in ``values`` and the index where it is reached."""
    k = int(np.argmax(np.abs(values)))
    return float(abs(values[k])), k


def _plausibility_issues(log: ExperimentLog, rig: Rig) -> list[LogIssue]:
    """Values no rig of this kind can log: a unit slip or a wrong column, said before any fit.

    Each entry is (channel, logged values, the largest magnitude a rig can log, what the
    excess says); the time of the peak is added to the message.
    """
    t = log.time_s
    ps = rig.supply_pressure_Pa
    stroke = rig.actuator.stroke_m
    psa = ps * rig.actuator.area_m2
    checks: list[tuple[str, np.ndarray | None, float, Callable[[float], str]]] = [
        ("pressure", log.pressure_Pa, ps + 5 * rig.sensors.pressure_noise_Pa,
         lambda v: f"|P_L| reaches {v / 1e6:.4g} MPa at t = {{t}} s, above the rig's supply"
                   f" pressure {ps / 1e6:.4g} MPa, which a load pressure cannot exceed: a unit"
                   f" slip (bar labelled MPa is 10x, Pa labelled kPa 1000x) or the rig file's"
                   f" fluid.supply_pressure_Pa too low"),
        ("position", log.position_m, stroke,
         lambda v: f"reaches {v:.4g} m at t = {{t}} s, beyond the actuator's stroke"
                   f" +-{1e3 * stroke:.4g} mm (actuator.stroke_m): a unit slip (mm labelled _m"
                   f" is 1000x)?"),
        ("force", log.force_N, FORCE_PLAUSIBLE_FACTOR * psa,
         lambda v: f"|F| reaches {v:.4g} N at t = {{t}} s, more than"
                   f" {FORCE_PLAUSIBLE_FACTOR:g}x the actuator's P_s A = {psa:.4g} N: a unit"
                   f" slip (N labelled kN is 1000x)?"),
        ("spool", log.spool, SPOOL_PLAUSIBLE_MAX,
         lambda v: f"reaches {v:.4g} at t = {{t}} s; the spool is +-1 at full opening: a unit"
                   f" slip (% labelled _1 is 100x)?"),
    ]
    issues = []
    for channel, values, limit, says in checks:
        if values is None:
            continue
        v, k = _peak(values)
        if v > limit:
            issues.append(LogIssue(log.column(channel), says(v).format(t=f"{t[k]:.6g}")))
    return issues


def _signal_issues(log: ExperimentLog, rig: Rig, skip: frozenset[str] = frozenset()
                   ) -> list[LogIssue]:
    issues = []
    u_max = rig.limits.u_max_V
    col = log.column("command")
    sat = np.abs(log.command_V) >= u_max * (1 - 1e-6)
    if sat.any():
        k = int(np.argmax(sat))
        issues.append(LogIssue(col, f"{int(sat.sum())} sample(s) at the +-{u_max:g} V limit, the"
                                    f" first at t = {log.time_s[k]:.6g} s: the valve input is not"
                                    f" known while saturated; lower the excitation"))
    quantum = dict(zip(("position", "pressure", "spool", "force"), measurement_quantisation(rig),
                       strict=True))
    full_scale = {"position": 10.0 / rig.sensors.displacement_V_per_m,
                  "spool": 1.0, "force": 10.0 / rig.sensors.force_V_per_N}
    signals: list[tuple[str, np.ndarray | None]] = [
        ("command", log.command_V), ("position", log.position_m), ("pressure", log.pressure_Pa),
        ("spool", log.spool), ("force", log.force_N)]
    for name, x in signals:
        col = log.column(name)
        if x is None or col in skip:
            continue
        if name in full_scale:
            at_fs = np.abs(x) >= full_scale[name] * (1 - 1e-3) - quantum[name]
            if at_fs.any():
                k = int(np.argmax(at_fs))
                issues.append(LogIssue(col, f"{int(at_fs.sum())} sample(s) at the transducer's"
                                            f" full scale (+-{full_scale[name]:.4g} SI), the first"
                                            f" at t = {log.time_s[k]:.6g} s: clipped"))
                continue
        if np.ptp(x) == 0:
            issues.append(LogIssue(col, f"constant ({x[0]:.6g} SI): no signal"))
            continue
        flat = _flat_extremes(x)
        if flat is not None and not (name == "command" and sat.any()):
            level, held = flat
            issues.append(LogIssue(col, f"held at its extreme {level:.6g} (SI) for {held} samples,"
                                        f" entered steeply: clipped (a transducer or amplifier"
                                        f" range)"))
    return issues


def _velocity(log: ExperimentLog) -> np.ndarray:
    from backstep.identification.equation_error import smoothed

    return smoothed(log.position_m, log.sample_period_s, 1)


def _reversals(v: np.ndarray, threshold: float) -> int:
    """Sign changes of ``v`` counted with hysteresis +-``threshold``."""
    signs = np.sign(v[np.abs(v) > threshold])
    return int(np.count_nonzero(np.diff(signs)))


def check_log(log: ExperimentLog, rig: Rig, *, supply_pressure_Pa: float | None = None
              ) -> LogCheck:
    """Check a log before identification; thresholds as the module constants.

    Defects (any of them: nothing can be identified): values no such rig can log (|P_L|
    above the rig's P_s, a position beyond the stroke, a force beyond twice P_s A, a spool
    beyond +-1.5: unit slips, said first); time not increasing, a rate off the rig's
    ``sample_rate_Hz`` by more than 1 % (a wrong time base), gaps, non-uniform sampling, too
    slow or too short; a command at the limit; a sensor at its full scale or held flat at
    its extreme; a constant signal. Lacks (these parameters cannot be identified): less
    than 2 % of the command's power above 150 Hz (valve dynamics), fewer than 20 velocity
    reversals (Coulomb friction), max |P_L| below 5 % of the supply pressure or a spool
    (command, without spool signal) that does not move both ways (P_s).

    The supply pressure the |P_L| rule is judged against is ``supply_pressure_Pa`` when
    given, else the one the log implies (the equation-error estimate,
    :func:`~backstep.identification.equation_error.implied_supply_pressure`: a rig whose P_s
    is off the rig file's is judged by what it is), else the rig file's; the
    :class:`LogCheck` says which.

    Raises
    ------
    TypeError
        If ``log`` is not an :class:`ExperimentLog` or ``rig`` not a Rig.
    """
    if not isinstance(log, ExperimentLog):
        raise TypeError(f"check_log: log must be an ExperimentLog (see read_log), got"
                        f" {type(log).__name__}")
    if not isinstance(rig, Rig):
        raise TypeError(f"check_log: rig must be a backstep.rig.Rig (see backstep.io.load_rig),"
                        f" got {type(rig).__name__}")
    issues = _sampling_issues(log, rig)
    if issues and "not increasing" in issues[0].problem:
        return LogCheck(tuple(issues), math.nan, math.nan, 0, math.nan, (math.nan, math.nan))
    implausible = _plausibility_issues(log, rig)
    issues = implausible + issues
    issues += _signal_issues(log, rig, frozenset(i.column for i in implausible))
    fs = log.sample_rate_Hz
    u = log.command_V
    f, psd = scipy.signal.welch(u - u.mean(), fs=fs, nperseg=min(u.size, 1024))
    total = float(np.sum(psd))
    hf = float(np.sum(psd[f >= HIGH_BAND_Hz]) / total) if total > 0 else 0.0
    if hf < MIN_HIGH_BAND_FRACTION:
        issues.append(LogIssue(log.column("command"),
                               f"{100 * hf:.2g} % of its power above {HIGH_BAND_Hz:g} Hz (need"
                               f" >= {100 * MIN_HIGH_BAND_FRACTION:g} %): the experiment lacks the"
                               f" dither band that shows the valve's natural frequency and damping"
                               f" (run `backstep excite`)", "excitation",
                               ("valve_natural_frequency_Hz", "valve_damping_ratio")))
    reversals = _reversals(_velocity(log), REVERSAL_VELOCITY_m_per_s) if log.n_samples > 20 else 0
    if reversals < MIN_VELOCITY_REVERSALS:
        issues.append(LogIssue(log.column("position"),
                               f"{reversals} velocity reversal(s) beyond +-{1e3 * REVERSAL_VELOCITY_m_per_s:g}"
                               f" mm/s (need >= {MIN_VELOCITY_REVERSALS}): Coulomb friction shows"
                               f" only where the motion reverses", "excitation",
                               ("coulomb_friction_N",)))
    ps_source: Literal["log", "rig", "given"] = "given"
    ps = supply_pressure_Pa
    if ps is None:
        ps, ps_source = rig.supply_pressure_Pa, "rig"
        if not implausible and not any(i.column == log.column("time") for i in issues):
            from backstep.identification.equation_error import implied_supply_pressure

            implied = implied_supply_pressure(log, rig)
            if implied is not None:
                ps, ps_source = implied, "log"
    elif not (math.isfinite(ps) and ps > 0):
        raise ValueError(f"check_log: supply_pressure_Pa must be a positive finite pressure,"
                         f" got {ps!r}")
    p_frac = float(np.max(np.abs(log.pressure_Pa)) / ps)
    if p_frac < MIN_PRESSURE_FRACTION:
        whose = {"log": f"the supply pressure the log implies, {ps / 1e6:.4g} MPa (the rig file"
                        f" says {rig.supply_pressure_Pa / 1e6:.4g} MPa)",
                 "rig": f"the rig's supply pressure {ps / 1e6:.4g} MPa",
                 "given": f"the supply pressure given, {ps / 1e6:.4g} MPa"}[ps_source]
        issues.append(LogIssue(log.column("pressure"),
                               f"|P_L| reaches {100 * p_frac:.2g} % of {whose} (need >="
                               f" {100 * MIN_PRESSURE_FRACTION:g} %): the supply pressure shows"
                               f" only in the flow at a sizeable load; raise --pressure-fraction"
                               f" of `backstep excite`", "excitation", ("supply_pressure_Pa",)))
    opening = log.spool if log.spool is not None else log.command_V * rig.valve.amplifier_gain_per_V
    name = "spool" if log.spool is not None else "command"
    each = (float(np.mean(opening > 0.01)), float(np.mean(opening < -0.01)))
    if min(each) < MIN_SPOOL_FRACTION_EACH_WAY:
        way = "positive" if each[0] < each[1] else "negative"
        issues.append(LogIssue(log.column(name),
                               f"the spool is {way} (beyond 1 % opening) in only"
                               f" {100 * min(each):.2g} % of the samples (need >="
                               f" {100 * MIN_SPOOL_FRACTION_EACH_WAY:g} % each way): the supply"
                               f" pressure shows in the difference between the two directions",
                               "excitation", ("supply_pressure_Pa",)))
    return LogCheck(tuple(issues), fs, hf, reversals, p_frac, each, ps, ps_source)
