"""Figures. matplotlib is imported inside each function (never at package import).

Every figure states its units on its axes; volts are those of the rig's sensors, as
the paper plots them.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from backstep.rig import Rig
    from backstep.simulation import SimulationResult
    from backstep.specimen import SpecimenModel

__all__ = ["save_figure", "fit_figure", "fit_report_figure", "tracking_error_figure", "schedule_figure",
           "simulation_figure", "table_figure", "verification_figure", "grouped_bar_figure"]


#: The specimen kinds by the names ``backstep fit --model`` gives them.
MODEL_NAMES = {"polynomial": "poly", "linear": "linear", "piecewise_linear": "pwl",
               "bspline": "spline"}


def _error_axis(ax: Any, t: np.ndarray, e: np.ndarray, peak: float, window_s: float) -> None:
    """The steady-state window shaded; the whole error on the axis: linear within 3x the
    steady-state peak, symmetric-log beyond it (so a large start-up stays visible)."""
    if t.size:
        ax.axvspan(max(float(t[-1]) - window_s, float(t[0])), float(t[-1]), color="C2",
                   alpha=0.12, lw=0, label=f"steady-state window (final {window_s:.3g} s)")
    finite = e[np.isfinite(e)]
    worst = float(np.max(np.abs(finite))) if finite.size else 0.0
    if peak > 0 and worst > 3 * peak:
        ax.set_yscale("symlog", linthresh=peak)
        ax.set_ylim(-1.3 * worst, 1.3 * worst)


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    plt.rcParams.update({"figure.dpi": 110, "axes.grid": True, "grid.alpha": 0.3,
                         "axes.spines.top": False, "axes.spines.right": False})
    return plt


def save_figure(fig: Any, path: str | Path) -> None:
    """Save atomically (temporary file, then rename, the umask's mode) and close."""
    from backstep.io import atomic_path

    try:
        with atomic_path(path) as tmp:
            fig.savefig(tmp, bbox_inches="tight")
    finally:
        _plt().close(fig)


def fit_figure(rig: Rig, models: dict[str, SpecimenModel], data: tuple[np.ndarray, np.ndarray],
               title: str) -> Any:
    """Data and fitted curves in volts, with phi' and phi'' (what the law uses)."""
    plt = _plt()
    sd = rig.sensors.displacement_V_per_m
    sf = rig.sensors.force_V_per_N
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    x, f = data
    axes[0].plot(x * sd, f * sf, ".", ms=2, color="0.6", label="measured")
    lo = min(m.valid_range_m[0] for m in models.values())
    hi = max(m.valid_range_m[1] for m in models.values())
    xs = np.linspace(lo, hi, 600)
    for name, m in models.items():
        phi, d1, d2 = m.evaluate(xs)
        axes[0].plot(xs * sd, phi * sf, lw=1.6, label=name)
        axes[1].plot(xs * sd, d1 * sf / sd, lw=1.6, label=name)
        axes[2].plot(xs * sd, d2 * sf / sd**2, lw=1.6, label=name)
    axes[0].set(xlabel="displacement [V]", ylabel="load cell [V]", title=title)
    axes[1].set(xlabel="displacement [V]", ylabel="phi' [V/V]", title="slope (enters z4)")
    axes[2].set(xlabel="displacement [V]", ylabel="phi'' [V/V^2]", title="curvature (enters u)")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def fit_report_figure(rig: Rig, model: SpecimenModel, x: np.ndarray, f: np.ndarray,
                      data_derivs: tuple[np.ndarray, np.ndarray, np.ndarray], title: str) -> Any:
    """Data and fit (SI), and the model's phi', phi'' against estimates from the data."""
    plt = _plt()
    fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
    xs = np.linspace(x.min(), x.max(), 600)
    phi, d1, d2 = model.evaluate(xs)
    xm, e1, e2 = data_derivs
    axes[0].plot(x * 1e3, f, ".", ms=2, color="0.6", label="data")
    axes[0].plot(xs * 1e3, phi, lw=1.6, label=f"fit ({MODEL_NAMES.get(model.kind, model.kind)})")
    axes[0].set(xlabel="displacement [mm]", ylabel="force [N]", title=title)
    axes[1].plot(xm * 1e3, e1 * 1e-3, "o", ms=3, color="0.5", label="from data")
    axes[1].plot(xs * 1e3, d1 * 1e-3, lw=1.6, label="model")
    axes[1].set(xlabel="displacement [mm]", ylabel="phi' [N/mm]", title="slope")
    axes[2].plot(xm * 1e3, e2 * 1e-6, "o", ms=3, color="0.5", label="from data")
    axes[2].plot(xs * 1e3, d2 * 1e-6, lw=1.6, label="model")
    axes[2].set(xlabel="displacement [mm]", ylabel="phi'' [N/mm^2]", title="curvature")
    for ax in axes:
        ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def tracking_error_figure(results: Sequence[tuple[str, SimulationResult, float | None]],
                          title: str = "Tracking error") -> Any:
    """One panel per run: error in V against time, the paper's band dashed."""
    plt = _plt()
    n = len(results)
    fig, axes = plt.subplots(n, 1, figsize=(10, 1.9 * n + 0.6), sharex=True, squeeze=False)
    for ax, (label, res, paper_band) in zip(axes[:, 0], results, strict=True):
        e = res.error_V
        ax.plot(res.t, e, lw=0.7, color="C0")
        peak = res.metrics.steady_state_peak_error_V
        ax.axhline(peak, color="C3", lw=0.9)
        ax.axhline(-peak, color="C3", lw=0.9, label=f"ours: +-{peak:.3g} V")
        if paper_band is not None:
            ax.axhline(paper_band, color="k", ls="--", lw=0.9)
            ax.axhline(-paper_band, color="k", ls="--", lw=0.9, label=f"paper: +-{paper_band:g} V")
        lim = max(3 * peak, 1.3 * (paper_band or 0))
        ax.set_ylim(-lim, lim)
        _error_axis(ax, res.t, e, lim / 3, res.metrics.window_s)
        ax.set_ylabel("error [V]")
        ax.set_title(label, fontsize=9, loc="left")
        ax.legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    return fig


def schedule_figure(results: Sequence[tuple[str, SimulationResult]], u_max_V: float,
                    t_end_s: float = 0.06,
                    title: str = "Start-up: commanded input (limit dashed)") -> Any:
    """Start-up command and tracking error for schedule variants (``title`` on top)."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for label, res in results:
        sel = res.t <= t_end_s
        axes[0].plot(res.t[sel] * 1e3, res.u_cmd[sel], lw=0.9, label=label)
        axes[1].plot(res.t[sel] * 1e3, res.error_V[sel], lw=0.9, label=label)
        axes[2].plot(res.t[sel] * 1e3, res.schedule[0, sel], lw=0.9, label=label)
    for s in (-1, 1):
        axes[0].axhline(s * u_max_V, color="k", ls="--", lw=0.8)
    axes[0].set(ylabel="commanded u [V]", title=title)
    axes[1].set(ylabel="error [V]", title="tracking error")
    axes[2].set(ylabel="rho_1 [-]", xlabel="time [ms]", title="reduction factor")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    return fig


def simulation_figure(res: SimulationResult, u_max_V: float, title: str) -> Any:
    """Reference and position, error, and input of one run."""
    plt = _plt()
    sd = res.displacement_V_per_m
    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    axes[0].plot(res.t, res.reference[0] * sd, lw=1.0, label="reference")
    axes[0].plot(res.t, res.x[0] * sd, lw=0.8, ls="--", label="position")
    axes[0].set(ylabel="displacement [V]", title=title)
    axes[0].legend(fontsize=8)
    axes[1].plot(res.t, res.error_V, lw=0.7)
    m = res.metrics
    _error_axis(axes[1], res.t, res.error_V, m.steady_state_peak_error_V, m.window_s)
    axes[1].legend(fontsize=8, loc="upper right")
    axes[1].set(ylabel="error [V]",
                title=f"steady-state peak +-{m.steady_state_peak_error_V:.3g} V,"
                      f" RMS {m.rms_error_V:.3g} V")
    axes[2].plot(res.t, res.u_cmd, lw=0.7, label="commanded")
    axes[2].plot(res.t, res.u_applied, lw=0.7, label="applied")
    for s in (-1, 1):
        axes[2].axhline(s * u_max_V, color="k", ls="--", lw=0.8)
    axes[2].set(ylabel="u [V]", xlabel="time [s]",
                title=f"max |u| {m.max_abs_u_V:.3g} V, saturated {100 * m.saturated_fraction:.2g} %")
    axes[2].legend(fontsize=8)
    fig.tight_layout()
    return fig


def table_figure(rows: Sequence[dict[str, Any]], title: str) -> Any:
    """Bar chart of our steady-state peak error next to the paper's."""
    import textwrap

    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(8.0, 1.7 * len(rows)), 4.0))
    # Wrapped to the width of a bar pair (about 20 characters at 8 pt), so that long
    # labels such as the PI loop's gains do not run into their neighbours.
    labels = ["\n".join(textwrap.wrap(str(r["case"]), width=20, break_long_words=False))
              for r in rows]
    ours = [r["ours_validation_V"] for r in rows]
    paper = [r["paper_V"] if r["paper_V"] is not None else np.nan for r in rows]
    k = np.arange(len(rows))
    ax.bar(k - 0.2, paper, 0.4, label="paper (experiment)", color="0.6")
    ax.bar(k + 0.2, ours, 0.4, label="ours (validation plant)", color="C0")
    ax.set_xticks(k, labels, fontsize=8)
    ax.set_yscale("log")
    ax.set(ylabel="steady-state peak error [+-V]", title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def verification_figure(result: Any, title: str) -> Any:
    """Histogram of the Monte-Carlo steady-state peak errors, with p50/p95 marked."""
    plt = _plt()
    peaks = np.asarray(result.peaks_V)
    finite = peaks[np.isfinite(peaks)]
    fig, ax = plt.subplots(figsize=(8, 4))
    if finite.size:
        ax.hist(finite, bins=min(40, max(5, finite.size // 10)), color="0.55")
        for q, ls, name in ((result.p50_peak_error_V, "-", "median"),
                            (result.p95_peak_error_V, "--", "95th percentile")):
            ax.axvline(q, color="k", ls=ls, lw=1.0, label=f"{name} {q:.3g} V")
        ax.legend(fontsize=8)
    ax.set(xlabel="steady-state peak tracking error [V]", ylabel="draws",
           title=f"{title}\n{result.samples} draws: {100 * result.fraction_unstable:.2g} %"
                 f" unstable, {100 * result.fraction_saturated:.2g} % saturated")
    fig.tight_layout()
    return fig


def grouped_bar_figure(labels: Sequence[str],
                       series: dict[str, tuple[Sequence[float | None], Sequence[float | None]]],
                       title: str, ylabel: str) -> Any:
    """Bars per label, one colour per series ``name: (values, error bars)``; log scale.

    A missing value (None: a diverged run or a failed tune) leaves its bar out.
    """
    import textwrap

    plt = _plt()
    fig, ax = plt.subplots(figsize=(max(8.0, 1.7 * len(labels)), 4.2))
    k = np.arange(len(labels))
    width = 0.8 / max(len(series), 1)
    for i, (name, (values, errors)) in enumerate(series.items()):
        v = np.array([np.nan if x is None else x for x in values], dtype=float)
        e = np.array([0.0 if x is None else x for x in errors], dtype=float)
        ax.bar(k + (i - (len(series) - 1) / 2) * width, v, width, yerr=e, capsize=2, label=name,
               color=f"C{i}")
    ax.set_xticks(k, ["\n".join(textwrap.wrap(str(lb), width=20, break_long_words=False))
                      for lb in labels], fontsize=8)
    ax.set_yscale("log")
    ax.set(ylabel=ylabel, title=title)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig
