"""From a specimen's force-displacement data to a stiffness model, with a selection report.

Data come as CSV with a header naming quantity and unit: displacement in
``displacement_m``, ``displacement_mm`` or ``displacement_V``; force in ``force_N``,
``force_kN`` or ``force_V`` (volts through the rig's calibrations). Cyclic data
(loading and unloading branches, hysteresis, noise, unsorted or repeated
displacements) is normal input: every model is a least-squares fit through the cloud,
i.e. through the mean of the branches.

Models (all fitted by numpy/scipy): ``poly`` (``numpy.polynomial.Polynomial.fit``),
``linear``, ``pwl`` (continuous piecewise linear: a degree-1 least-squares B-spline,
``scipy.interpolate.make_lsq_spline``, breakpoints at quantiles or optimised), and
``spline`` (a quintic least-squares B-spline with few knots: phi'' is C3 and the law's
phi, phi', phi'' stay smooth).

The report judges what the law uses: besides the residuals of phi, it compares the
model's phi' and phi'' with derivatives estimated from the data alone (local cubic
regression on the binned mean curve, Savitzky-Golay), over the test range.

Examples
--------
>>> import numpy as np
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> x = np.linspace(0.8e-3, 1.8e-3, 200)
>>> f = paper_case(1, rig).evaluate(x)[0]
>>> fit = fit_specimen(x, f, "poly", degree=4)
>>> fit.report.rms_residual_N < 1e-6
True
"""

from __future__ import annotations

import csv
import math
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import scipy.interpolate
import scipy.optimize
import scipy.signal

from backstep.rig import Rig
from backstep.specimen import (
    BSplineSpecimen,
    LinearSpecimen,
    PiecewiseLinearSpecimen,
    PolynomialSpecimen,
    SpecimenModel,
)

__all__ = ["SpecimenData", "load_specimen_csv", "FitReport", "FitResult", "fit_specimen",
           "compare_models", "MODEL_KINDS"]

ModelKind = Literal["poly", "linear", "pwl", "spline"]
MODEL_KINDS: tuple[str, ...] = ("poly", "linear", "pwl", "spline")

_DISPLACEMENT_UNITS = {"m": 1.0, "mm": 1e-3, "V": None}
_FORCE_UNITS = {"N": 1.0, "kN": 1e3, "V": None}
#: Beyond these the numbers are not a material test on a servo-hydraulic frame.
MAX_ABS_DISPLACEMENT_m = 1.0
MAX_ABS_FORCE_N = 1.0e7


@dataclass(frozen=True)
class SpecimenData:
    """Force-displacement samples in SI, as read (unsorted, repeats allowed)."""

    displacement_m: np.ndarray
    force_N: np.ndarray
    source: str = ""

    @property
    def range_m(self) -> tuple[float, float]:
        return float(np.min(self.displacement_m)), float(np.max(self.displacement_m))


def load_specimen_csv(path: str | Path, rig: Rig) -> SpecimenData:
    """Read and validate a specimen CSV. Raises ValueError naming file, field, expectation."""
    path = Path(path)
    try:
        with path.open(newline="") as fh:
            rows = [r for r in csv.reader(fh) if any(c.strip() for c in r)]
    except FileNotFoundError:
        raise ValueError(f"{path}: file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: cannot read ({exc})") from None
    expected = "a header like 'displacement_mm,force_N'"
    if not rows:
        raise ValueError(f"{path}: empty file, expected {expected}")
    header = [h.strip() for h in rows[0]]
    d_cols = [h for h in header if h.startswith("displacement_")]
    f_cols = [h for h in header if h.startswith("force_")]
    if len(d_cols) != 1 or len(f_cols) != 1:
        raise ValueError(f"{path}: header {header}: expected one displacement_<m|mm|V> and one"
                         f" force_<N|kN|V> column")
    d_col, f_col = d_cols[0], f_cols[0]
    d_unit, f_unit = d_col.split("_", 1)[1], f_col.split("_", 1)[1]
    if d_unit not in _DISPLACEMENT_UNITS:
        raise ValueError(f"{path}: column {d_col!r}: unit must be m, mm or V")
    if f_unit not in _FORCE_UNITS:
        raise ValueError(f"{path}: column {f_col!r}: unit must be N, kN or V")
    if len(rows) < 2:
        raise ValueError(f"{path}: header only, expected data rows below {header}")
    di, fi = header.index(d_col), header.index(f_col)
    xs: list[float] = []
    fs: list[float] = []
    for n, row in enumerate(rows[1:], start=2):
        for col, idx, out in ((d_col, di, xs), (f_col, fi, fs)):
            try:
                v = float(row[idx])
            except IndexError:
                raise ValueError(f"{path}: line {n}: missing value in column {col!r}") from None
            except ValueError:
                raise ValueError(f"{path}: line {n}: column {col!r}: expected a number, got"
                                 f" {row[idx]!r}") from None
            if not math.isfinite(v):
                raise ValueError(f"{path}: line {n}: column {col!r}: expected a finite number,"
                                 f" got {row[idx]!r}")
            out.append(v)
    x = np.array(xs)
    f = np.array(fs)
    x = x / rig.sensors.displacement_V_per_m if d_unit == "V" else x * _DISPLACEMENT_UNITS[d_unit]
    f = f / rig.sensors.force_V_per_N if f_unit == "V" else f * _FORCE_UNITS[f_unit]
    if np.max(np.abs(x)) > MAX_ABS_DISPLACEMENT_m:
        raise ValueError(f"{path}: column {d_col!r}: |displacement| up to {np.max(np.abs(x)):.3g} m,"
                         f" expected below {MAX_ABS_DISPLACEMENT_m:g} m (wrong unit?)")
    if np.max(np.abs(f)) > MAX_ABS_FORCE_N:
        raise ValueError(f"{path}: column {f_col!r}: |force| up to {np.max(np.abs(f)):.3g} N,"
                         f" expected below {MAX_ABS_FORCE_N:g} N (wrong unit?)")
    if np.ptp(x) <= 0:
        raise ValueError(f"{path}: column {d_col!r}: zero displacement span, expected data over"
                         f" a range of displacements")
    return SpecimenData(x, f, str(path))


@dataclass(frozen=True)
class FitReport:
    """Residuals and derivative quality of one model over the data's range."""

    model: str
    rms_residual_N: float
    max_residual_N: float
    dphi_rms_error_rel: float
    ddphi_rms_error_rel: float
    ddphi_jump_N_per_m2: float
    parameters: int

    def to_dict(self) -> dict[str, float | str | int]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


@dataclass(frozen=True)
class FitResult:
    model: SpecimenModel
    report: FitReport
    data_derivatives: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] = field(repr=False)


def _mean_curve(data_x: np.ndarray, data_f: np.ndarray, bins: int
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Binned mean curve (branches averaged) and its derivatives (Savitzky-Golay)."""
    order = np.argsort(data_x)
    x, f = data_x[order], data_f[order]
    edges = np.linspace(x[0], x[-1], bins + 1)
    idx = np.clip(np.searchsorted(edges, x, side="right") - 1, 0, bins - 1)
    counts = np.bincount(idx, minlength=bins)
    keep = counts > 0
    xm = (np.bincount(idx, x, bins)[keep] / counts[keep])
    fm = (np.bincount(idx, f, bins)[keep] / counts[keep])
    h = (x[-1] - x[0]) / bins
    win = max(7, (len(xm) // 6) | 1)
    win = min(win, len(xm) - (1 - len(xm) % 2))
    if win < 5:
        return xm, fm, np.gradient(fm, xm), np.gradient(np.gradient(fm, xm), xm)
    d1 = scipy.signal.savgol_filter(fm, win, 3, deriv=1, delta=h)
    d2 = scipy.signal.savgol_filter(fm, win, 3, deriv=2, delta=h)
    return xm, fm, d1, d2


def _knots_at_quantiles(x: np.ndarray, n_interior: int) -> np.ndarray:
    return np.quantile(x, np.linspace(0, 1, n_interior + 2)[1:-1])


def _pwl_from_spline(spl: scipy.interpolate.BSpline, breaks: np.ndarray, valid: tuple[float, float]
                     ) -> PiecewiseLinearSpecimen:
    vals = spl(breaks)
    slopes = np.diff(vals) / np.diff(breaks)
    intercepts = vals[:-1] - slopes * breaks[:-1]
    return PiecewiseLinearSpecimen(valid_range_m=valid, breakpoints_m=tuple(breaks),
                                   slopes_N_per_m=tuple(slopes), intercepts_N=tuple(intercepts))


def fit_specimen(x: np.ndarray, f: np.ndarray, kind: ModelKind, *, degree: int = 4,
                 segments: int = 3, optimise_breakpoints: bool = True) -> FitResult:
    """Fit one model kind. ``degree`` for poly; ``segments`` for pwl (segments) and spline
    (knot intervals). Raises ValueError for too few points."""
    x = np.asarray(x, dtype=float).ravel()
    f = np.asarray(f, dtype=float).ravel()
    if kind not in MODEL_KINDS:
        raise ValueError(f"model: expected one of {', '.join(MODEL_KINDS)}, got {kind!r}")
    n_unique = np.unique(x).size
    lo, hi = float(np.min(x)), float(np.max(x))
    valid = (lo, hi)
    need = {"poly": degree + 1, "linear": 2, "pwl": segments + 1, "spline": segments + 6}[kind]
    if kind == "poly" and not 0 <= degree <= 12:
        raise ValueError(f"degree: expected 0..12, got {degree}")
    if kind in ("pwl", "spline") and not 1 <= segments <= 50:
        raise ValueError(f"segments: expected 1..50, got {segments}")
    if n_unique < need:
        raise ValueError(f"data: {n_unique} distinct displacements, the {kind} model needs at"
                         f" least {need}")
    order = np.argsort(x, kind="stable")
    xs, fs = x[order], f[order]
    model: SpecimenModel
    if kind in ("poly", "linear"):
        deg = 1 if kind == "linear" else degree
        coef = np.polynomial.Polynomial.fit(x, f, deg).convert().coef
        coef = np.r_[coef, np.zeros(deg + 1 - coef.size)]
        cls = LinearSpecimen if kind == "linear" else PolynomialSpecimen
        model = cls(valid_range_m=valid, coefficients_N=tuple(coef))
    elif kind == "pwl":
        def lsq(interior: np.ndarray) -> scipy.interpolate.BSpline:
            t = np.r_[lo, lo, np.sort(interior), hi, hi]
            return scipy.interpolate.make_lsq_spline(xs, fs, t, k=1)

        interior = _knots_at_quantiles(xs, segments - 1)
        if optimise_breakpoints and segments > 1:
            def sse(z: np.ndarray) -> float:
                zi = np.sort(np.clip(z, lo, hi))
                if np.any(np.diff(np.r_[lo, zi, hi]) < 1e-3 * (hi - lo)):
                    return 1e300
                try:
                    return float(np.sum((lsq(zi)(xs) - fs) ** 2))
                except (ValueError, np.linalg.LinAlgError):
                    return 1e300

            res = scipy.optimize.minimize(sse, interior, method="Nelder-Mead",
                                          options={"xatol": 1e-6 * (hi - lo), "maxiter": 2000})
            if res.fun < sse(interior):
                interior = np.sort(res.x)
        spl = lsq(interior)
        model = _pwl_from_spline(spl, np.r_[lo, interior, hi], valid)
    else:
        k = 5
        t = np.r_[[lo] * (k + 1), _knots_at_quantiles(xs, segments - 1), [hi] * (k + 1)]
        try:
            spl = scipy.interpolate.make_lsq_spline(xs, fs, t, k=k)
        except (ValueError, np.linalg.LinAlgError) as exc:
            raise ValueError(f"data: the spline fit failed ({exc}); use fewer segments") from None
        model = BSplineSpecimen(valid_range_m=valid, knots_m=tuple(spl.t),
                                coefficients_N=tuple(spl.c), degree=k)
    report, derivs = _report(model, kind, x, f)
    model = _with_stats(model, report)
    return FitResult(model, report, derivs)


def _with_stats(model: SpecimenModel, report: FitReport) -> SpecimenModel:
    import dataclasses

    stats = {k: v for k, v in report.to_dict().items() if isinstance(v, float | int)}
    return dataclasses.replace(model, fit_statistics=stats)


def _report(model: SpecimenModel, kind: str, x: np.ndarray, f: np.ndarray
            ) -> tuple[FitReport, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    phi = model.evaluate(x)[0]
    resid = f - phi
    xm, fm, d1_data, d2_data = _mean_curve(x, f, bins=min(60, max(8, np.unique(x).size // 4)))
    _, d1, d2 = model.evaluate(xm)
    inner = slice(2, -2) if xm.size > 8 else slice(None)  # the filter's edges are poor

    def rel(a: np.ndarray, b: np.ndarray) -> float:
        scale = np.sqrt(np.mean(b[inner] ** 2))
        return float(np.sqrt(np.mean((a[inner] - b[inner]) ** 2)) / scale) if scale > 0 else 0.0

    fine = np.linspace(xm[0], xm[-1], 2001)
    d2_fine = model.evaluate(fine)[2]
    jump = float(np.max(np.abs(np.diff(d2_fine)))) if fine.size > 1 else 0.0
    n_par = {"poly": getattr(model, "coefficients_N", ()),
             "linear": getattr(model, "coefficients_N", ())}.get(kind)
    params = len(n_par) if n_par is not None else (
        2 * len(getattr(model, "slopes_N_per_m", ())) if kind == "pwl"
        else len(getattr(model, "coefficients_N", ())))
    rep = FitReport(
        model=kind,
        rms_residual_N=float(np.sqrt(np.mean(resid**2))),
        max_residual_N=float(np.max(np.abs(resid))),
        dphi_rms_error_rel=rel(d1, d1_data),
        ddphi_rms_error_rel=rel(d2, d2_data),
        ddphi_jump_N_per_m2=jump,
        parameters=params,
    )
    return rep, (xm, fm, d1_data, d2_data)


def compare_models(x: np.ndarray, f: np.ndarray, *, degree: int = 4, segments: int = 3
                   ) -> list[FitResult]:
    """Fit every kind for the model-selection table (kinds the data cannot support skipped)."""
    out = []
    for kind in MODEL_KINDS:
        try:
            out.append(fit_specimen(x, f, kind, degree=degree, segments=segments))  # type: ignore[arg-type]
        except ValueError:
            continue
    return out


def report_table(results: list[FitResult], chosen: str | None = None) -> str:
    """Plain-text model-selection table."""
    lines = [f"{'model':8s} {'params':>6s} {'RMS resid [N]':>14s} {'max resid [N]':>14s}"
             f" {'phi-prime err':>13s} {'phi-2prime err':>14s}"]
    for r in results:
        rep = r.report
        mark = " <" if rep.model == chosen else ""
        lines.append(f"{rep.model:8s} {rep.parameters:6d} {rep.rms_residual_N:14.4g}"
                     f" {rep.max_residual_N:14.4g} {100 * rep.dphi_rms_error_rel:12.1f}%"
                     f" {100 * rep.ddphi_rms_error_rel:13.1f}%{mark}")
    lines.append("(derivative errors: RMS against phi' and phi'' estimated from the binned data,"
                 " relative to their RMS)")
    return "\n".join(lines)


def specimen_file(model: SpecimenModel, source: str, units_note: str = "") -> dict[str, Any]:
    """The JSON document ``backstep fit`` writes."""
    from backstep import __version__
    from backstep.io import SPECIMEN_SCHEMA

    return {"schema": SPECIMEN_SCHEMA, "specimen": model.to_dict(), "source": source,
            "toolkit": f"backstep {__version__}", **({"note": units_note} if units_note else {})}
