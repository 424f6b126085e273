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

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from backstep.rig import Rig
from backstep.specimen import (
    BSplineSpecimen,
    LinearSpecimen,
    PiecewiseLinearSpecimen,
    PolynomialSpecimen,
    SpecimenModel,
)
from backstep.tables import ColumnSpec, read_table

if TYPE_CHECKING:  # SciPy is loaded where a fit needs it: the CLI's start-up (issue 21)
    import scipy.interpolate

__all__ = ["SpecimenData", "specimen_columns", "load_specimen_csv", "FitReport", "FitResult",
           "fit_specimen", "compare_models", "report_table", "specimen_file", "MODEL_KINDS"]

ModelKind = Literal["poly", "linear", "pwl", "spline"]
MODEL_KINDS: tuple[str, ...] = ("poly", "linear", "pwl", "spline")

#: Beyond these the numbers are not a material test on a servo-hydraulic frame.
MAX_ABS_DISPLACEMENT_m = 1.0
MAX_ABS_FORCE_N = 1.0e7
#: Below this the displacements are one position measured with noise, not a curve.
MIN_SPAN_m = 1e-9
#: Above this many distinct displacements the pwl breakpoints are searched on binned data.
PWL_SEARCH_BINS = 2000


@dataclass(frozen=True)
class SpecimenData:
    """Force-displacement samples in SI, as read (unsorted, repeats allowed).

    ``assumptions`` are what the CSV reader assumed (encoding, delimiter, decimal
    comma, skipped lines, the columns it took); see :func:`backstep.tables.read_table`.
    """

    displacement_m: np.ndarray
    force_N: np.ndarray
    source: str = ""
    assumptions: tuple[str, ...] = ()

    @property
    def range_m(self) -> tuple[float, float]:
        return float(np.min(self.displacement_m)), float(np.max(self.displacement_m))


def specimen_columns(rig: Rig) -> tuple[ColumnSpec, ColumnSpec]:
    """The displacement and force columns of a specimen CSV, volts through ``rig``'s sensors."""
    return (ColumnSpec("displacement", {"m": 1.0, "mm": 1e-3},
                       volts_to_si=1.0 / rig.sensors.displacement_V_per_m),
            ColumnSpec("force", {"N": 1.0, "kN": 1e3}, volts_to_si=1.0 / rig.sensors.force_V_per_N))


def load_specimen_csv(path: str | Path, rig: Rig) -> SpecimenData:
    """Read and validate a specimen CSV (any dialect :func:`backstep.tables.read_table` reads).

    Raises
    ------
    ValueError
        Naming the file, the line and the column and what was expected; also for
        magnitudes no servo-hydraulic test has (a wrong unit) and a zero span.
    TypeError
        ``rig`` is not a :class:`~backstep.rig.Rig`.

    Examples
    --------
    >>> import tempfile, pathlib
    >>> from backstep.rig import paper_rig
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "d.csv"
    >>> _ = p.write_text("Displacement (mm);Force (N)\\n0,8;100\\n1,2;300\\n", encoding="utf-8-sig")
    >>> data = load_specimen_csv(p, paper_rig())
    >>> data.force_N.tolist(), data.assumptions[0]
    ([100.0, 300.0], 'encoding: UTF-8 with a byte-order mark')
    """
    if not isinstance(rig, Rig):
        raise TypeError(f"rig: expected a backstep.rig.Rig, got {rig!r}")
    table = read_table(path, specimen_columns(rig))
    path = table.path
    x, f = table.data["displacement"], table.data["force"]
    d_col, f_col = table.header["displacement"], table.header["force"]
    if np.max(np.abs(x)) > MAX_ABS_DISPLACEMENT_m:
        raise ValueError(f"{path}: column {d_col!r}: |displacement| up to {np.max(np.abs(x)):.3g} m,"
                         f" expected below {MAX_ABS_DISPLACEMENT_m:g} m (wrong unit?)")
    if np.max(np.abs(f)) > MAX_ABS_FORCE_N:
        raise ValueError(f"{path}: column {f_col!r}: |force| up to {np.max(np.abs(f)):.3g} N,"
                         f" expected below {MAX_ABS_FORCE_N:g} N (wrong unit?)")
    span = float(np.ptp(x))
    if span < MIN_SPAN_m:
        what = "zero displacement span" if span == 0 else f"displacement span {span:.3g} m"
        raise ValueError(f"{path}: column {d_col!r}: {what}, expected data over a range of"
                         f" displacements (at least {MIN_SPAN_m:g} m)")
    return SpecimenData(x, f, str(path), table.assumptions)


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
    import scipy.signal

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


def _samples(x: Any, f: Any) -> tuple[np.ndarray, np.ndarray]:
    """Validated, flat float arrays of the data (TypeError/ValueError naming x or f)."""
    out = []
    for name, v in (("x", x), ("f", f)):
        if isinstance(v, str | bytes) or v is None:
            raise TypeError(f"{name}: expected an array of numbers, got {type(v).__name__}")
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            raise TypeError(f"{name}: expected an array of numbers, got {type(v).__name__}") from None
        if a.ndim == 0 or a.size != max(a.shape):
            raise ValueError(f"{name}: expected a 1-D array, got shape {a.shape}")
        a = a.ravel()
        bad = ~np.isfinite(a)
        if bad.any():
            k = int(np.argmax(bad))
            raise ValueError(f"{name}: expected finite numbers, got {a[k]} at index {k}")
        out.append(a)
    if out[0].size != out[1].size:
        raise ValueError(f"x and f: expected arrays of equal length, got {out[0].size} and"
                         f" {out[1].size}")
    if out[0].size == 0:
        raise ValueError("x and f: expected data, got empty arrays")
    return out[0], out[1]


def _count(name: str, value: Any, lo: int, hi: int) -> int:
    if isinstance(value, bool) or not isinstance(value, int | np.integer):
        raise TypeError(f"{name}: expected an integer {lo}..{hi}, got {value!r}")
    if not lo <= value <= hi:
        raise ValueError(f"{name}: expected {lo}..{hi}, got {value}")
    return int(value)


def _binned(xs: np.ndarray, fs: np.ndarray, bins: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean x and f per equal-width bin of sorted data, and sqrt(count) as LSQ weights.

    Least squares on the means, weighted by the counts, has the normal equations of
    the raw data up to the spread of x inside a bin (1/bins of the range).
    """
    lo, hi = xs[0], xs[-1]
    idx = np.minimum(((xs - lo) * (bins / (hi - lo))).astype(np.int64), bins - 1)
    counts = np.bincount(idx, minlength=bins)
    keep = counts > 0
    n = counts[keep]
    return (np.bincount(idx, xs, bins)[keep] / n, np.bincount(idx, fs, bins)[keep] / n,
            np.sqrt(n.astype(float)))


def fit_specimen(x: np.ndarray, f: np.ndarray, kind: ModelKind, *, degree: int = 4,
                 segments: int = 3, optimise_breakpoints: bool = True) -> FitResult:
    """Fit one model kind to force-displacement data.

    Parameters
    ----------
    x, f : array_like
        Displacements (m) and forces (N), equal length, finite, in any order.
    kind : {"poly", "linear", "pwl", "spline"}
    degree : int
        Polynomial degree (poly), 0..12.
    segments : int
        Segments (pwl) or knot intervals (spline), 1..50.
    optimise_breakpoints : bool
        pwl: move the interior breakpoints to minimise the squared residual
        (Nelder-Mead; on the data binned into ``PWL_SEARCH_BINS`` bins when there
        are more distinct displacements, so the search costs the same for any row
        count; the final fit uses every point). False: breakpoints at quantiles.

    Returns
    -------
    FitResult

    Raises
    ------
    TypeError, ValueError
        Naming the argument: non-numeric, NaN or infinite data, unequal lengths,
        an unknown kind, degree or segments out of range, too few distinct points.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.linspace(0.0, 2e-3, 50)
    >>> fit = fit_specimen(x, 3e5 * x + 10.0, "linear")
    >>> [round(c, 3) for c in fit.model.coefficients_N]
    [10.0, 300000.0]
    """
    import scipy.interpolate
    import scipy.optimize

    x, f = _samples(x, f)
    if not isinstance(kind, str) or kind not in MODEL_KINDS:
        raise ValueError(f"model: expected one of {', '.join(MODEL_KINDS)}, got {kind!r}")
    if kind == "poly":
        degree = _count("degree", degree, 0, 12)
    if kind in ("pwl", "spline"):
        segments = _count("segments", segments, 1, 50)
    if not isinstance(optimise_breakpoints, bool | np.bool_):
        raise TypeError(f"optimise_breakpoints: expected True or False, got {optimise_breakpoints!r}")
    n_unique = np.unique(x).size
    lo, hi = float(np.min(x)), float(np.max(x))
    valid = (lo, hi)
    need = {"poly": degree + 1, "linear": 2, "pwl": segments + 1, "spline": segments + 6}[kind]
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
        def lsq(interior: np.ndarray, xd: np.ndarray, fd: np.ndarray,
                w: np.ndarray | None = None) -> scipy.interpolate.BSpline:
            t = np.r_[lo, lo, np.sort(interior), hi, hi]
            return scipy.interpolate.make_lsq_spline(xd, fd, t, k=1, w=w)

        interior = _knots_at_quantiles(xs, segments - 1)
        if optimise_breakpoints and segments > 1:
            # The search evaluates hundreds of fits: on bins when the data are many.
            xb, fb, wb = (_binned(xs, fs, PWL_SEARCH_BINS) if n_unique > PWL_SEARCH_BINS
                          else (xs, fs, None))

            def sse(z: np.ndarray) -> float:
                zi = np.sort(np.clip(z, lo, hi))
                if np.any(np.diff(np.r_[lo, zi, hi]) < 1e-3 * (hi - lo)):
                    return 1e300
                try:
                    r = lsq(zi, xb, fb, wb)(xb) - fb
                except (ValueError, np.linalg.LinAlgError):
                    return 1e300
                return float(np.sum((r if wb is None else wb * r) ** 2))

            res = scipy.optimize.minimize(sse, interior, method="Nelder-Mead",
                                          options={"xatol": 1e-6 * (hi - lo), "maxiter": 2000})
            if res.fun < sse(interior):
                interior = np.sort(res.x)
        spl = lsq(interior, xs, fs)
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
    report, derivs = _report(model, kind, x, f, n_unique)
    model = _with_stats(model, report)
    return FitResult(model, report, derivs)


def _with_stats(model: SpecimenModel, report: FitReport) -> SpecimenModel:
    import dataclasses

    stats = {k: v for k, v in report.to_dict().items() if isinstance(v, float | int)}
    return dataclasses.replace(model, fit_statistics=stats)


def _report(model: SpecimenModel, kind: str, x: np.ndarray, f: np.ndarray, n_unique: int
            ) -> tuple[FitReport, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    # Residuals over every point (linear in the row count); the derivative report on
    # the binned mean curve, at most 60 bins whatever the row count.
    phi = model.evaluate(x)[0]
    resid = f - phi
    xm, fm, d1_data, d2_data = _mean_curve(x, f, bins=min(60, max(8, n_unique // 4)))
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


def compare_models(x: np.ndarray, f: np.ndarray, *, degree: int = 4, segments: int = 3,
                   progress: Callable[[str], None] | None = None) -> list[FitResult]:
    """Fit every kind for the model-selection table (kinds the data cannot support skipped).

    ``progress``, if given, is called with one line before each fit. Misuse (non-numeric,
    NaN or mismatched data, a degree or segment count out of range) raises as in
    :func:`fit_specimen`; only a kind the data are too few for is skipped.

    Examples
    --------
    >>> import numpy as np
    >>> x = np.linspace(0.0, 2e-3, 4)
    >>> [r.report.model for r in compare_models(x, 3e5 * x)]   # 4 points: no poly 4, no spline
    ['linear', 'pwl']
    """
    x, f = _samples(x, f)
    _count("degree", degree, 0, 12)
    _count("segments", segments, 1, 50)
    n_unique = np.unique(x).size
    out = []
    for k, kind in enumerate(MODEL_KINDS, start=1):
        need = {"poly": degree + 1, "linear": 2, "pwl": segments + 1, "spline": segments + 6}[kind]
        if n_unique < need:
            continue
        if progress is not None:
            progress(f"  fitting {kind} ({k}/{len(MODEL_KINDS)})")
        try:
            out.append(fit_specimen(x, f, kind, degree=degree, segments=segments))  # type: ignore[arg-type]
        except ValueError:  # e.g. a spline the knots cannot support
            continue
    return out


def report_table(results: list[FitResult], chosen: str | None = None) -> str:
    """Plain-text model-selection table."""
    if isinstance(results, FitResult) or not all(isinstance(r, FitResult) for r in results):
        raise TypeError(f"results: expected a list of FitResult, got {results!r:.80}")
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
    if not isinstance(model, SpecimenModel):
        raise TypeError(f"model: expected a SpecimenModel, got {model!r}")
    if not isinstance(source, str) or not isinstance(units_note, str):
        raise TypeError("source, units_note: expected strings")
    from backstep import __version__
    from backstep.io import SPECIMEN_SCHEMA

    return {"schema": SPECIMEN_SCHEMA, "specimen": model.to_dict(), "source": source,
            "toolkit": f"backstep {__version__}", **({"note": units_note} if units_note else {})}
