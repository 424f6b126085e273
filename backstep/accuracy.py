"""Cyclic accuracy as test labs state it: per-cycle peak, valley, amplitude and phase.

A fatigue or durability test runs the same waveform for thousands of cycles, and the
accuracy a lab quotes is per cycle: how far the measured peak and valley are from the
commanded ones, in % of the range (peak minus valley) of the cycle. ISO 4965-1 (dynamic
force calibration of uniaxial fatigue testing systems) and ASTM E467 (verification of
constant-amplitude dynamic forces in an axial fatigue testing system) state this for the
force: dynamic errors beyond 1 % of the force range are to be corrected, which is the
default class here. The same measure is applied to whichever output the run controls
(position here; force once a force mode exists): a class for displacement is the lab's
choice (``class_percent``).

Per cycle (one reference period, cut at ``t0 + c T``), from the controlled output ``y``
and its reference ``r``:

* **peak and valley**: the maximum and minimum of a least-squares fit of the cycle's
  samples by its mean and first ``harmonics`` harmonics (the maximum of raw noisy samples
  is biased by about 2.5 noise sigmas; ``peak_detection="raw"`` takes the samples' own);
* **amplitude and phase of the fundamental**: the fit's first harmonic of ``y`` against
  that of ``r`` (amplitude error in % of range and in % of the amplitude, phase in
  degrees, negative = lag);
* **pointwise**: the largest |y - r| of the cycle's samples.

The cycles to converge are the cycles before the first one from which every later cycle
has its peak and valley errors within ``converge_percent`` (default the class, and the
phase within ``phase_limit_deg`` if one is given), each cycle by itself or, with
``converge_window`` w > 1, as the mean of the w cycles from it on. The run passes when its final
``steady_cycles`` cycles are all within the class.

Examples
--------
>>> import numpy as np
>>> t = np.arange(5000) / 5000.0
>>> r = 1.3e-3 + 0.5e-3 * np.sin(2 * np.pi * 30 * t)
>>> y = 1.3e-3 + 0.502e-3 * np.sin(2 * np.pi * 30 * t - np.radians(1.5))
>>> acc = cycle_accuracy(t, y, r, 1 / 30)
>>> round(float(acc.amplitude_error_pct[-1]), 3), round(float(acc.phase_error_deg[-1]), 3)
(0.2, -1.5)
>>> acc.passed, acc.cycles_to_converge
(True, 0)
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

if TYPE_CHECKING:
    from backstep.design import Design
    from backstep.reference import Reference
    from backstep.simulation import SimulationResult

__all__ = ["AccuracyOptions", "CycleAccuracy", "cycle_accuracy", "accuracy_from_result",
           "accuracy_from_log", "read_accuracy_log", "harmonic_fit", "controlled_output",
           "accuracy_figure", "DEFAULT_CLASS_PERCENT"]

#: ISO 4965-1 / ASTM E467: dynamic errors beyond 1 % of the range are to be corrected.
DEFAULT_CLASS_PERCENT = 1.0
#: A work bound on the cycles analysed (a 2-minute log at 1 kHz reference is 120,000).
MAX_CYCLES = 200_000

PeakDetection = Literal["harmonic_fit", "raw"]
Signal = Literal["measured", "true"]


def _positive(name: str, v: Any, *, allow_none: bool = False) -> None:
    if v is None and allow_none:
        return
    if isinstance(v, bool) or not isinstance(v, int | float) or not (math.isfinite(v) and v > 0):
        raise ValueError(f"AccuracyOptions.{name}: expected a positive finite number"
                         f"{' or None' if allow_none else ''}, got {v!r}")


@dataclass(frozen=True)
class AccuracyOptions:
    """How cyclic accuracy is judged.

    Parameters
    ----------
    class_percent : float
        The accuracy class: peak and valley errors allowed, % of range (default 1 %,
        the ISO 4965-1 / ASTM E467 correction threshold).
    converge_percent : float or None
        The band the cycles to converge are counted against (None: the class).
    phase_limit_deg : float or None
        If given, convergence also needs |phase error| of the fundamental within it.
    steady_cycles : int
        The final cycles that must be within the class for a pass.
    converge_window : int
        Convergence judged on the mean over this many cycles from each cycle on (1: each
        cycle by itself, the strict count; with noise, single cycles cross the band long
        after the mean has settled).
    harmonics : int
        Harmonics of the per-cycle fit (peaks, valleys and the fundamental).
    peak_detection : {"harmonic_fit", "raw"}
        Peaks and valleys from the fit (default) or from the raw samples.
    range_si : float or None
        The range the errors are stated in % of (SI, e.g. m): None, each cycle's
        reference peak minus valley (the test's dynamic range, found as the peaks are).
    """

    class_percent: float = DEFAULT_CLASS_PERCENT
    converge_percent: float | None = None
    phase_limit_deg: float | None = None
    steady_cycles: int = 5
    converge_window: int = 1
    harmonics: int = 10
    peak_detection: PeakDetection = "harmonic_fit"
    range_si: float | None = None

    def __post_init__(self) -> None:
        _positive("class_percent", self.class_percent)
        _positive("converge_percent", self.converge_percent, allow_none=True)
        _positive("phase_limit_deg", self.phase_limit_deg, allow_none=True)
        _positive("range_si", self.range_si, allow_none=True)
        for name, lo, hi in (("steady_cycles", 1, 10_000), ("converge_window", 1, 1000),
                             ("harmonics", 1, 50)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or not lo <= v <= hi:
                raise ValueError(f"AccuracyOptions.{name}: expected an integer in {lo}..{hi},"
                                 f" got {v!r}")
        if self.peak_detection not in ("harmonic_fit", "raw"):
            raise ValueError(f"AccuracyOptions.peak_detection: expected 'harmonic_fit' or 'raw',"
                             f" got {self.peak_detection!r}")

    @property
    def band_percent(self) -> float:
        return self.class_percent if self.converge_percent is None else self.converge_percent


@dataclass(frozen=True)
class CycleAccuracy:
    """Per-cycle accuracy of a cyclic run; arrays have one entry per complete cycle.

    Errors are measured minus reference; ``*_pct`` in % of the range
    (:attr:`range_si`, per cycle), ``phase_error_deg`` negative for a lag.
    """

    signal: str
    unit: str
    period_s: float
    cycle_start_s: np.ndarray
    range_si: np.ndarray
    peak_error_pct: np.ndarray
    valley_error_pct: np.ndarray
    mean_error_pct: np.ndarray
    amplitude_error_pct: np.ndarray
    amplitude_ratio_error_pct: np.ndarray
    phase_error_deg: np.ndarray
    pointwise_error_pct: np.ndarray
    pointwise_error_si: np.ndarray
    cycles_to_converge: int | None
    passed: bool
    options: AccuracyOptions

    @property
    def n_cycles(self) -> int:
        return int(self.cycle_start_s.size)

    @property
    def peak_valley_error_pct(self) -> np.ndarray:
        """Per cycle, the larger of |peak error| and |valley error|, % of range."""
        return np.maximum(np.abs(self.peak_error_pct), np.abs(self.valley_error_pct))

    def steady(self) -> dict[str, float]:
        """Worst values over the final ``steady_cycles`` cycles (absolute values)."""
        sel = slice(max(0, self.n_cycles - self.options.steady_cycles), None)
        return {
            "peak_valley_error_pct": float(np.max(self.peak_valley_error_pct[sel])),
            "mean_error_pct": float(np.max(np.abs(self.mean_error_pct[sel]))),
            "amplitude_error_pct": float(np.max(np.abs(self.amplitude_error_pct[sel]))),
            "amplitude_ratio_error_pct": float(np.max(np.abs(self.amplitude_ratio_error_pct[sel]))),
            "phase_error_deg": float(np.max(np.abs(self.phase_error_deg[sel]))),
            "pointwise_error_pct": float(np.max(self.pointwise_error_pct[sel])),
            "pointwise_error_si": float(np.max(self.pointwise_error_si[sel])),
        }

    def summary(self, to_display: float = 1.0, display_unit: str | None = None) -> str:
        """Two lines for a report: the steady-state cycles and convergence."""
        s = self.steady()
        unit = display_unit or self.unit
        conv = ("never within the band" if self.cycles_to_converge is None else
                f"within {self.options.band_percent:g} % from cycle {self.cycles_to_converge + 1}")
        verdict = "PASS" if self.passed else "FAIL"
        return (f"  cyclic accuracy ({self.n_cycles} cycles of {1e3 * self.period_s:.4g} ms, final"
                f" {min(self.n_cycles, self.options.steady_cycles)}): peak/valley error"
                f" {s['peak_valley_error_pct']:.3g} % of range, mean {s['mean_error_pct']:.3g} %,"
                f" fundamental amplitude {s['amplitude_ratio_error_pct']:.3g} %, phase"
                f" {s['phase_error_deg']:.3g} deg, pointwise +-{to_display * s['pointwise_error_si']:.4g}"
                f" {unit}\n"
                f"  {verdict} against the {self.options.class_percent:g} % class"
                f" (ISO 4965-1 / ASTM E467 criterion); {conv}")

    def to_dict(self) -> dict[str, Any]:
        arrays = {f.name: getattr(self, f.name).tolist() for f in dataclasses.fields(self)
                  if isinstance(getattr(self, f.name), np.ndarray)}
        return {"signal": self.signal, "unit": self.unit, "period_s": self.period_s,
                "n_cycles": self.n_cycles, "cycles_to_converge": self.cycles_to_converge,
                "passed": self.passed, "steady": self.steady(),
                "options": dataclasses.asdict(self.options), "cycles": arrays}


def harmonic_fit(t: np.ndarray, values: np.ndarray, period_s: float, harmonics: int
                 ) -> np.ndarray:
    """Least-squares mean and harmonics of ``values`` over ``t``: ``[c0, a1, b1, ...]``
    with ``values ~ c0 + sum a_h cos(h w t) + b_h sin(h w t)``. Fewer samples than
    parameters use the harmonics the samples resolve."""
    w = 2 * math.pi / period_s
    h = np.arange(1, harmonics + 1)
    A = np.empty((t.size, 1 + 2 * harmonics))
    A[:, 0] = 1.0
    A[:, 1::2] = np.cos(np.outer(t, h * w))
    A[:, 2::2] = np.sin(np.outer(t, h * w))
    coef, *_ = np.linalg.lstsq(A, values, rcond=None)
    return np.asarray(coef)


def _evaluate_fit(coef: np.ndarray, t: np.ndarray, period_s: float) -> np.ndarray:
    w = 2 * math.pi / period_s
    H = (coef.size - 1) // 2
    h = np.arange(1, H + 1)
    return coef[0] + np.cos(np.outer(t, h * w)) @ coef[1::2] + np.sin(np.outer(t, h * w)) @ coef[2::2]


def _extremes(f: np.ndarray) -> tuple[float, float]:
    """Max and min of a periodic curve sampled on a uniform grid, each refined by the
    parabola through the extreme sample and its two neighbours (wrapping around)."""
    out = []
    for sign in (1.0, -1.0):
        g = sign * f
        k = int(np.argmax(g))
        a, b, c = g[k - 1], g[k], g[(k + 1) % g.size]
        den = a - 2 * b + c
        out.append(sign * (b - 0.125 * (c - a) ** 2 / den if den < 0 else b))
    return out[0], out[1]


def _cycles(t: np.ndarray, period_s: float) -> list[tuple[int, int]]:
    """Sample index ranges of the complete cycles (cut at t0 + c T)."""
    T = float(np.median(np.diff(t)))
    n_cycles = int(math.floor((t[-1] + T - t[0]) / period_s + 1e-9))
    if n_cycles > MAX_CYCLES:
        raise ValueError(f"{n_cycles} cycles of {period_s:g} s: expected at most {MAX_CYCLES}")
    edges = np.searchsorted(t, t[0] + period_s * np.arange(n_cycles + 1) - 1e-9 * T)
    return [(int(a), int(b)) for a, b in zip(edges[:-1], edges[1:], strict=True) if b - a >= 4]


def cycle_accuracy(t: np.ndarray, y: np.ndarray, r: np.ndarray, period_s: float,
                   options: AccuracyOptions | None = None, *, signal: str = "position",
                   unit: str = "m") -> CycleAccuracy:
    """Per-cycle accuracy of ``y`` against ``r`` (same sampling, SI).

    Raises
    ------
    ValueError
        Arrays of different shapes or non-finite, a non-positive period, no complete
        cycle, or a cycle whose reference has no range (and no ``range_si``).
    """
    options = options or AccuracyOptions()
    t, y, r = (np.asarray(a, dtype=float).ravel() for a in (t, y, r))
    if not (t.size == y.size == r.size) or t.size < 4:
        raise ValueError(f"accuracy: expected time, output and reference of one length (>= 4),"
                         f" got {t.size}, {y.size}, {r.size}")
    if not (np.isfinite(t).all() and np.isfinite(y).all() and np.isfinite(r).all()):
        raise ValueError("accuracy: expected finite time, output and reference samples")
    if np.any(np.diff(t) <= 0):
        raise ValueError("accuracy: expected strictly increasing times")
    if isinstance(period_s, bool) or not (math.isfinite(period_s) and period_s > 0):
        raise ValueError(f"accuracy: expected a positive period in s, got {period_s!r}")
    spans = _cycles(t, period_s)
    if not spans:
        raise ValueError(f"accuracy: {t[-1] - t[0]:.4g} s of samples hold no complete cycle of"
                         f" the reference's period {period_s:.4g} s")
    H = options.harmonics
    rows = []
    grid = np.linspace(0.0, period_s, 40 * H, endpoint=False)
    for a, b in spans:
        tc = t[a:b]
        hmax = max(1, min(H, (b - a - 1) // 2))
        cy = harmonic_fit(tc, y[a:b], period_s, hmax)
        cr = harmonic_fit(tc, r[a:b], period_s, hmax)
        if options.peak_detection == "raw":
            py, vy, pr, vr = y[a:b].max(), y[a:b].min(), r[a:b].max(), r[a:b].min()
        else:
            fy = _evaluate_fit(cy, tc[0] + grid, period_s)
            fr = _evaluate_fit(cr, tc[0] + grid, period_s)
            (py, vy), (pr, vr) = _extremes(fy), _extremes(fr)
        rng = options.range_si if options.range_si is not None else float(pr - vr)
        if not rng > 1e-12 * max(1.0, float(np.max(np.abs(r[a:b])))):
            raise ValueError(f"accuracy: the reference has no range in the cycle from"
                             f" t = {tc[0]:.4g} s (constant); give range_si")
        Y1 = complex(cy[1], -cy[2])  # a cos + b sin = Re{(a - i b) e^{i w t}}
        R1 = complex(cr[1], -cr[2])
        if abs(R1) == 0:
            raise ValueError(f"accuracy: the reference has no fundamental in the cycle from"
                             f" t = {tc[0]:.4g} s")
        pw = float(np.max(np.abs(y[a:b] - r[a:b])))
        rows.append((tc[0], rng, (py - pr) / rng, (vy - vr) / rng, (cy[0] - cr[0]) / rng,
                     (abs(Y1) - abs(R1)) / rng, abs(Y1) / abs(R1) - 1.0,
                     math.degrees(np.angle(Y1 / R1)), pw / rng, pw))
    m = np.array(rows).T
    pct = 100.0
    peak, valley, ph = pct * m[2], pct * m[3], m[7]
    pv = np.maximum(np.abs(peak), np.abs(valley))
    w = options.converge_window
    if w > 1:  # the mean over the next w cycles (fewer at the end)
        csum = np.r_[0.0, np.cumsum(pv)]
        csum_ph = np.r_[0.0, np.cumsum(np.abs(ph))]
        stop = np.minimum(np.arange(pv.size) + w, pv.size)
        cnt = stop - np.arange(pv.size)
        pv_c = (csum[stop] - csum[:-1]) / cnt
        ph_c = (csum_ph[stop] - csum_ph[:-1]) / cnt
    else:
        pv_c, ph_c = pv, np.abs(ph)
    inside = pv_c <= options.band_percent
    if options.phase_limit_deg is not None:
        inside &= ph_c <= options.phase_limit_deg
    outside = np.nonzero(~inside)[0]
    converge = 0 if outside.size == 0 else (None if outside[-1] == inside.size - 1
                                            else int(outside[-1] + 1))
    steady = pv[max(0, pv.size - options.steady_cycles):]
    return CycleAccuracy(
        signal=signal, unit=unit, period_s=float(period_s), cycle_start_s=m[0], range_si=m[1],
        peak_error_pct=peak, valley_error_pct=valley, mean_error_pct=pct * m[4],
        amplitude_error_pct=pct * m[5], amplitude_ratio_error_pct=pct * m[6],
        phase_error_deg=ph, pointwise_error_pct=pct * m[8], pointwise_error_si=m[9],
        cycles_to_converge=converge,
        passed=bool(np.all(steady <= options.class_percent)), options=options,
    )


_OUTPUTS = {"m": ("position", 0), "N": ("force", 3), "m/m": ("strain", 4)}


def controlled_output(result: SimulationResult, signal: Signal = "measured"
                      ) -> tuple[np.ndarray, np.ndarray, str, str, float]:
    """The controlled output of a run and its reference: ``(y, r, name, SI unit, V per SI)``.

    The output is the run's mode's (``metrics.output_unit``: position in m, the specimen
    force in N on the load cell, strain in m/m on the extensometer). ``signal="measured"``:
    what the transducer read (noise and ADC steps as the run had them), as a lab judges;
    ``"true"``: the plant's own output (the run's error plus its reference).
    """
    if signal not in ("measured", "true"):
        raise ValueError(f"signal: expected 'measured' or 'true', got {signal!r}")
    unit = getattr(result.metrics, "output_unit", "m")
    name, channel = _OUTPUTS.get(unit, ("position", 0))
    m = result.metrics
    peak_out = getattr(m, "steady_state_peak_error_output", 0.0)
    v_per_si = (m.steady_state_peak_error_V / peak_out if peak_out > 0
                else result.displacement_V_per_m)
    r = result.reference[0]
    if signal == "true":
        return result.error_m + r, r, name, unit, v_per_si
    if result.measured is None or result.measured.shape[0] <= channel:
        raise ValueError(f"signal 'measured': the run kept no measured {name}")
    return result.measured[channel], r, name, unit, v_per_si


def accuracy_from_result(result: SimulationResult, reference: Reference,
                         options: AccuracyOptions | None = None, signal: Signal = "measured"
                         ) -> CycleAccuracy:
    """Per-cycle accuracy of a simulated run of a periodic ``reference``."""
    period = reference.period_s
    if period is None:
        raise ValueError(f"accuracy: the {reference.kind} reference has no period (cyclic"
                         f" accuracy needs a periodic reference)")
    y, r, name, unit, _ = controlled_output(result, signal)
    return cycle_accuracy(result.t, y, r, period, options, signal=name, unit=unit)


def _log_columns(design: Design) -> tuple[Any, ...]:
    """The log's columns for the design's controlled output (with its calibration)."""
    from backstep.tables import ColumnSpec

    kind = getattr(getattr(design.controller, "mode", None), "kind", "displacement")
    sensors = design.rig.sensors
    if kind == "force":
        units: dict[str, float] = {"N": 1.0, "kN": 1e3}
        per_V: float | None = 1.0 / sensors.force_V_per_N
        name = "force"
        aliases_t: tuple[str, ...] = ("load",)
    elif kind == "strain":
        units, per_V, name, aliases_t = {"1": 1.0, "%": 1e-2, "ue": 1e-6}, None, "strain", ()
    else:
        units = {"m": 1.0, "mm": 1e-3, "um": 1e-6}
        per_V, name, aliases_t = 1.0 / sensors.displacement_V_per_m, "position", ("displacement",)
    return (ColumnSpec("time", {"s": 1.0, "ms": 1e-3}),
            ColumnSpec(name, units, per_V, aliases=aliases_t),
            ColumnSpec("reference", units, per_V, aliases=("setpoint", "demand"),
                       required=False))


def read_accuracy_log(path: str | Path, design: Design
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray, str]:
    """Time, controlled output and reference (SI) from a rig log CSV.

    Columns (units in the names, any dialect :func:`backstep.tables.read_table` reads):
    ``time_s`` / ``_ms``; the design's controlled output: ``position_m`` / ``_mm`` /
    ``_um`` / ``_V`` (also ``displacement_*``), in force control ``force_N`` / ``_kN`` /
    ``_V`` (also ``load_*``), in strain control ``strain_1`` / ``_%`` / ``_ue``;
    optionally ``reference_*`` (also ``setpoint_*``, ``demand_*``) in the same units.
    Without a reference column the design's reference is evaluated at the log's times
    (the log's t = 0 is the reference's). Returns ``(t, y, r, source)``.
    """
    from backstep.identification.log import MAX_LOG_ROWS
    from backstep.tables import read_table

    cols = _log_columns(design)
    output = cols[1].name
    table = read_table(path, cols, max_rows=MAX_LOG_ROWS)
    t = table.data["time"]
    if np.any(np.diff(t) <= 0):
        k = int(np.argmax(np.diff(t) <= 0))
        raise ValueError(f"{path}: column {table.header['time']!r}: times not increasing at data"
                         f" row {k + 2}")
    if "reference" in table.data:
        return t, table.data[output], table.data["reference"], f"column {table.header['reference']!r}"
    return (t, table.data[output], design.reference.evaluate(t)[0],
            f"the design's {design.reference.kind} reference at the log's times")


def _log_unit(design: Design) -> str:
    kind = getattr(getattr(design.controller, "mode", None), "kind", "displacement")
    return {"force": "N", "strain": "m/m"}.get(kind, "m")


def accuracy_from_log(path: str | Path, design: Design, options: AccuracyOptions | None = None
                      ) -> CycleAccuracy:
    """Per-cycle accuracy of a rig log CSV against the design's periodic reference."""
    period = design.reference.period_s
    if period is None:
        raise ValueError(f"{design.reference.kind} reference of the design has no period (cyclic"
                         f" accuracy needs a periodic reference)")
    t, y, r, _ = read_accuracy_log(path, design)
    try:
        return cycle_accuracy(t, y, r, period, options, signal=_log_columns(design)[1].name,
                              unit=_log_unit(design))
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None


def accuracy_figure(acc: CycleAccuracy, title: str) -> Any:
    """Error envelope over cycles: peak and valley error (% of range) with the class
    band, and the fundamental's amplitude and phase error."""
    from backstep.plots import _plt

    plt = _plt()
    n = np.arange(1, acc.n_cycles + 1)
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    ax = axes[0]
    ax.plot(n, acc.peak_error_pct, "-o", ms=2.5, lw=1.0, label="peak error")
    ax.plot(n, acc.valley_error_pct, "-s", ms=2.5, lw=1.0, label="valley error")
    ax.fill_between(n, -acc.pointwise_error_pct, acc.pointwise_error_pct, color="0.85",
                    label="pointwise |error| envelope")
    c = acc.options.class_percent
    for s in (-1, 1):
        ax.axhline(s * c, color="r", ls="--", lw=0.8, label=f"{c:g} % class" if s > 0 else None)
    if acc.cycles_to_converge is not None:
        ax.axvline(acc.cycles_to_converge + 1, color="k", ls=":", lw=0.8, label="converged")
    # symlog: the start-up cycles (tens of %) and the class (1 %) on one axis
    ax.set_yscale("symlog", linthresh=c)
    ax.set(ylabel=f"{acc.signal} error [% of range] (symlog)", title=title)
    ax.legend(fontsize=8, ncol=2)
    ax2 = axes[1]
    ax2.plot(n, acc.amplitude_ratio_error_pct, "-o", ms=2.5, lw=1.0, color="C2",
             label="fundamental amplitude error [% of amplitude]")
    ax2.set_yscale("symlog", linthresh=0.1)
    ax2.set(ylabel="amplitude error [% of amplitude]", xlabel="cycle")
    ax3 = ax2.twinx()
    ax3.plot(n, acc.phase_error_deg, "-^", ms=2.5, lw=1.0, color="C3", label="phase error [deg]")
    ax3.set_yscale("symlog", linthresh=0.1)
    ax3.set_ylabel("phase error [deg] (negative: lag)")
    lines = ax2.get_lines() + ax3.get_lines()
    ax2.legend(lines, [ln.get_label() for ln in lines], fontsize=8)
    fig.tight_layout()
    return fig
