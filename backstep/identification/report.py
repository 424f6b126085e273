"""What ``backstep identify`` prints and plots, and the identified rig file (TOML).

matplotlib is imported inside :func:`figure` only (never at package import).

Examples
--------
>>> import tomllib
>>> from backstep.rig import Rig, paper_rig
>>> rig = paper_rig()
>>> back = Rig.from_dict(tomllib.loads(rig_toml(rig)))
>>> back == rig, back.notes["area_m2"]
(True, 'stated: 0.56 in^2')
"""

from __future__ import annotations

import math
from typing import Any

from backstep.identification.identify import IdentificationResult
from backstep.rig import Rig

__all__ = ["report_lines", "figure", "rig_toml"]

_DISPLAY = {  # unit shown, factor from SI
    "mass_kg": ("kg", 1.0), "damping_N_s_per_m": ("N s/m", 1.0), "area_m2": ("cm^2", 1e4),
    "bulk_modulus_Pa": ("GPa", 1e-9), "flow_gain_m3_per_s": ("l/min", 6e4),
    "valve_gain_per_V": ("1/V", 1.0), "valve_natural_frequency_Hz": ("Hz", 1.0),
    "valve_damping_ratio": ("1", 1.0), "supply_pressure_Pa": ("MPa", 1e-6),
    "leakage_m3_per_s_Pa": ("m^3/(s Pa)", 1.0), "coulomb_friction_N": ("N", 1.0),
    "spool_null_bias": ("% opening", 100.0), "flow_gain_asymmetry": ("%", 100.0),
}
_SIGNAL_DISPLAY = {"position": ("mm", 1e3), "pressure": ("MPa", 1e-6), "spool": ("1", 1.0)}


def _num(v: float | None, factor: float = 1.0) -> str:
    return "-" if v is None else f"{v * factor:.5g}"


def report_lines(result: IdentificationResult) -> list[str]:
    """The report: check figures, parameters with errors, cost against noise, fits."""
    c = result.check
    f = result.fit
    whose = {"log": "the P_s the log implies", "rig": "the rig's P_s",
             "given": "the P_s given"}.get(c.supply_pressure_source, "P_s")
    if math.isfinite(c.supply_pressure_Pa):
        how = ", the equation-error estimate the check judges by" \
            if c.supply_pressure_source == "log" else ""
        whose += f" ({c.supply_pressure_Pa / 1e6:.4g} MPa{how})"
    lines = [
        f"log: {result.source}, {c.sample_rate_Hz:.5g} Hz; {100 * c.high_band_fraction:.3g} % of the"
        f" command's power above 150 Hz, {c.velocity_reversals} velocity reversals, |P_L| up to"
        f" {100 * c.pressure_fraction:.3g} % of {whose}, spool open"
        f" {100 * c.spool_fraction_each_way[0]:.3g} % / {100 * c.spool_fraction_each_way[1]:.3g} %"
        f" of the time each way",
        f"model: {result.model}; fitted {result.samples_fitted} samples, held out"
        f" {result.held_out.t.size}; V_t = {result.total_volume_m3:.4g} m^3 (the rig's: beta_e"
        f" is identified for it)",
        f"IPOPT: {f.status}, {f.iterations} iterations, {f.solve_time_s:.2f} s (NLP built in"
        f" {f.build_time_s:.2f} s); total {result.timings_s.get('total', math.nan):.2f} s",
        f"cost: {result.cost_per_residual:.4g} per residual (1 = the rig's sensor noise; held-out"
        f" part {result.held_out.cost_per_residual:.4g})",
        "",
        f"{'parameter':28s} {'value':>11s} {'+-1 sigma':>10s} {'rel':>7s} {'start':>11s}"
        f" {'rig':>11s}  unit        status",
    ]
    for p in result.parameters:
        unit, k = _DISPLAY.get(p.name, (p.unit, 1.0))
        rel = "-" if p.relative_error is None else f"{100 * p.relative_error:.2g}%"
        status = f"{p.status} (effective, sigma x{p.inflation:.2g})" \
            if p.effective and p.status == "identified" else p.status
        lines.append(f"{p.name:28s} {_num(p.value, k):>11s} {_num(p.standard_error, k):>10s}"
                     f" {rel:>7s} {_num(p.start, k):>11s} {_num(p.rig_value, k):>11s}  {unit:10s}"
                     f"  {status}")
    lines.append("")
    lines.append("residuals on the fitted part: " + "; ".join(
        f"{r.signal} RMS {r.rms_residual * _SIGNAL_DISPLAY[r.signal][1]:.3g}"
        f" {_SIGNAL_DISPLAY[r.signal][0]} ({r.rms_residual / r.noise:.3g} x noise)"
        for r in result.residuals))
    w = result.held_out.window_s
    for model, fits in result.held_out.fits.items():
        lines.append(f"held-out fit, {model} model ({1e3 * w:.3g} ms simulations from the fitted"
                     f" state): " + "; ".join(f"{r.signal} {r.fit_percent:.1f} %" for r in fits))
    if result.holdout is not None:
        h = result.holdout
        lines.append(f"separate held-out log {result.holdout_source or ''} ({h.t.size} samples):"
                     f" cost {h.cost_per_residual:.4g} per residual")
        for model, fits in h.fits.items():
            lines.append(f"held-out log, {model} model ({1e3 * h.window_s:.3g} ms simulations):"
                         f" " + "; ".join(f"{r.signal} {r.fit_percent:.1f} %" for r in fits))
    for p in result.parameters:
        if p.status != "identified":
            lines.append(f"{p.name}: {p.status}: {p.reason}")
    for key, note in result.notes.items():
        lines.append(f"note ({key}): {note}")
    return lines


def figure(result: IdentificationResult, title: str = "") -> Any:
    """The held-out part: measured and predicted signals, and the residuals, with units."""
    from backstep.plots import _plt

    plt = _plt()
    held = result.held_out
    n = len(held.signals)
    fig, axes = plt.subplots(n, 2, figsize=(13, 2.6 * n), sharex=True, squeeze=False)
    t = held.t - held.t[0]
    styles = {"physical": ("C0", "physical model"), "hydraulic": ("C0", "hydraulic model"),
              "design": ("C3", "4th-order design model")}
    for i, signal in enumerate(held.signals):
        unit, k = _SIGNAL_DISPLAY[signal]
        ax, axr = axes[i]
        ax.plot(t, held.measured[i] * k, color="0.55", lw=1.2, label="measured")
        for name, y in held.predicted.items():
            color, label = styles[name]
            ax.plot(t, y[i] * k, color=color, lw=0.8, label=label)
            axr.plot(t, (held.measured[i] - y[i]) * k, color=color, lw=0.6, label=label)
        ax.set_ylabel(f"{signal} [{unit}]")
        axr.set_ylabel(f"residual [{unit}]")
        if i == 0:
            ax.legend(loc="upper right", fontsize=8)
            axr.legend(loc="upper right", fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("time in the held-out part [s]")
    fig.suptitle(title or f"held-out fit ({1e3 * held.window_s:.3g} ms simulations from the"
                          f" fitted state); cost {result.held_out.cost_per_residual:.3g} per residual")
    fig.tight_layout()
    return fig


def rig_toml(rig: Rig) -> str:
    """A RIG.toml for ``rig`` (what :func:`backstep.io.load_rig` reads), notes included."""
    import tomli_w

    data = rig.to_dict()
    if rig.notes:
        data["notes"] = dict(rig.notes)
    return tomli_w.dumps(data)
