"""C export of the cyclic pre-compensator: ``<prefix>_cyclic.[ch]`` beside the controller.

The hand-written C lives in ``templates/cyclic.c.in`` / ``cyclic.h.in`` (its own struct
and calls ``<prefix>_cyclic_init``, ``_reference``, ``_update``; the controller's API is
untouched); this module fills in the compensator's constants (learning matrix, Q, the
harmonic table, bounds), records golden vectors from the Python mirror
(:class:`backstep.cyclic.CyclicRun`) in a simulation on the two-chamber validation plant
with noise and quantisation, and adds ``check-cyclic`` to the export's ``make check``.
"""

from __future__ import annotations

import math
import string
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from backstep import __version__
from backstep.cyclic import CyclicCompensator, CyclicOptions, cyclic_compensator
from backstep.design import Design

__all__ = ["write_cyclic_c", "CYCLIC_TEMPLATES", "CYCLIC_TOL"]

CYCLIC_TEMPLATES = ("cyclic.h.in", "cyclic.c.in", "test_cyclic.c.in", "cyclic.mk.in")
#: |C - Python| / max |Python| per derivative allowed by the self-check.
CYCLIC_TOL = {"float64": 1e-9, "float32": 2e-4}
#: The fundamental's cos/sin over one wrap as a table up to this many samples (else libm).
MAX_TABLE_SAMPLES = 5000
#: Golden vectors: this long a run (s).
GOLDEN_S = 0.5


def _fill(name: str, values: dict[str, Any]) -> str:
    text = resources.files("backstep").joinpath("templates", name).read_text(encoding="utf-8")
    tpl = string.Template(text)
    missing = set(tpl.get_identifiers()) - set(values)
    if missing:  # a template and the exporter out of step: a bug, not user input
        raise RuntimeError(f"template {name}: no value for {sorted(missing)}")
    return tpl.substitute({k: str(v) for k, v in values.items()})


def _lit(v: float, f32: bool) -> str:
    return f"{float(v):.9e}f" if f32 else f"{float(v):.17e}"


def _array(name: str, values: np.ndarray, ctype: str, f32: bool, shape: str = "") -> str:
    arr = np.asarray(values, dtype=float)
    if arr.ndim == 2:  # one brace pair per row (-Wmissing-braces)
        rows = ",\n  ".join("{" + ", ".join(_lit(v, f32) for v in row) + "}" for row in arr)
        return f"static const {ctype} {name}{shape} = {{\n  {rows}\n}};\n"
    vals = arr.ravel()
    if ctype == "int":
        body = ", ".join(str(int(v)) for v in vals) or "0"
    else:
        body = ",\n  ".join(", ".join(_lit(v, f32) for v in vals[i:i + 4])
                            for i in range(0, vals.size, 4)) or _lit(0.0, f32)
    return f"static const {ctype} {name}{shape} = {{\n  {body}\n}};\n"


def _lanes(f32: bool) -> int:
    """The slots' vector width: a 128-bit register of reals (SSE2, NEON)."""
    return 4 if f32 else 2


def _slots(comp: CyclicCompensator, f32: bool) -> tuple[int, int, int]:
    """(lowest learned harmonic, learned harmonics, slots padded to the vector width)."""
    hs = [h for h, _ in comp.learn_index if h > 0]
    lanes = _lanes(f32)
    h_lo = min(hs or [1])
    n = (max(hs) - h_lo + 1) if hs else 0
    return h_lo, n, max(lanes, -(-n // lanes) * lanes)


def _tables(comp: CyclicCompensator, real: str, f32: bool) -> str:
    idx = list(comp.learn_index)
    n = max(1, len(idx))
    lanes = _lanes(f32)
    n_pad = -(-n // lanes) * lanes
    w = 2 * math.pi / comp.period_s
    h = np.array([i[0] for i in idx] or [0])
    kind = np.array([i[1] for i in idx] or [0])
    h_max = max(1, int(h.max()))
    h_lo, n_learned, n_slot = _slots(comp, f32)
    hw = np.zeros(n_slot)  # h w per slot, zero in the padding
    hw[:n_learned] = (h_lo + np.arange(n_learned)) * w
    L = comp.learning_matrix if idx else np.zeros((1, 1))
    Lt = np.zeros((n, n_pad))  # by columns: row p holds L[:, p], padded
    Lt[:, :L.shape[0]] = L.T
    q = comp.q if idx else np.zeros(1)
    table = 0 < comp.wrap <= MAX_TABLE_SAMPLES
    k = np.arange(comp.wrap if table else 1)
    tk = k / comp.sample_rate_Hz
    return "\n".join([
        f"#define CYC_H_MAX {h_max}",
        "/* the learned harmonics: the mean (CYC_DC) and CYC_H_LO.. in CYC_N_LEARNED slots */",
        f"#define CYC_DC {int((0, 0) in idx)}",
        f"#define CYC_H_LO {h_lo}",
        f"#define CYC_N_LEARNED {n_learned}",
        f"#define CYC_LANES {lanes}",

        f"#define CYC_N_COEF_PAD {n_pad}",
        f"#define CYC_TABLE {int(table)}",
        _array("cyc_cos_table", np.cos(w * tk), real, f32, f"[{k.size}]") if table else "",
        _array("cyc_sin_table", np.sin(w * tk), real, f32, f"[{k.size}]") if table else "",
        f"#define HUGE_VAL_REAL {'HUGE_VALF' if f32 else 'HUGE_VAL'}",
        _array("cyc_h", h, "int", f32, f"[{n}]"),
        _array("cyc_kind", kind, "int", f32, f"[{n}]"),
        "/* per slot: cos/sin of h w Ts (one sample's turn), h w and (h w)^2 */",
        _array("cyc_turn_c", np.where(hw > 0, np.cos(hw / comp.sample_rate_Hz), 0.0), real, f32,
               f"[{n_slot}]") if table else "",
        _array("cyc_turn_s", np.sin(hw / comp.sample_rate_Hz), real, f32,
               f"[{n_slot}]") if table else "",
        _array("cyc_k1", hw, real, f32, f"[{n_slot}]"),
        _array("cyc_k2", hw ** 2, real, f32, f"[{n_slot}]"),
        _array("cyc_q", q, real, f32, f"[{n}]"),
        "/* the learning matrix by columns: cyc_learning_t[p][q] = L[q][p] */",
        _array("cyc_learning_t", Lt, real, f32, f"[{n}][{n_pad}]"),
    ])


def _sine_mid_m(design: Design) -> float:
    """The sine's mid level: the C shifts the sine in time by rotating it about it."""
    from backstep.reference import SineReference

    ref = design.reference
    if not isinstance(ref, SineReference):  # wrap_samples > 0 only for a sine: a bug here
        raise RuntimeError(f"cyclic C: expected a sine reference, got {ref.kind}")
    return 0.5 * (ref.low_m + ref.high_m)


def _golden(design: Design, comp: CyclicCompensator) -> dict[str, np.ndarray]:
    from backstep.simulation import SimulationOptions, simulate
    from backstep.validation import ValidationSpecimen, validation_plant

    plant = validation_plant(design.rig, ValidationSpecimen(backbone=design.specimen),
                             variant="two-chamber")
    res = simulate(design.rig, design.controller, design.reference, plant=plant,
                   options=SimulationOptions(duration_s=GOLDEN_S, noise=True, quantise=True,
                                             initial_state=design.initial_state),
                   cyclic=comp)
    assert res.measured is not None and res.commanded_reference is not None
    assert res.cyclic is not None
    from backstep.simulation import controlled_mode, measured_output_channel

    row = measured_output_channel(controlled_mode(design.controller))
    return {"y": res.measured[row], "r": res.reference[0], "nominal": res.reference.T,
            "cmd": res.commanded_reference.T,
            "scale": np.max(np.abs(res.commanded_reference), axis=1),
            "cycles": np.array(len(res.cyclic["amplitude_gain"]))}


def write_cyclic_c(folder: Path, design: Design, options: CyclicOptions, prefix: str,
                   precision: str, has_reference: bool) -> tuple[list[str], str, dict[str, Any]]:
    """Write the cyclic C files into ``folder``; return (files, Makefile fragment, manifest).

    Raises
    ------
    ValueError
        The design's reference is not a sine that repeats on the sample grid (the C
        shifts the sine in time by rotating the nominal reference with its derivative and
        wraps its time), or the
        learning's stability condition fails (:class:`backstep.cyclic.LearningUnstable`).
    """
    from backstep.export import _single_precision

    comp = cyclic_compensator(design.rig, design.controller, design.reference, options)
    if not isinstance(comp, CyclicCompensator):
        raise ValueError(f"--cyclic: {comp.reason}")
    if not has_reference or comp.wrap <= 0:
        raise ValueError(f"--cyclic: the C compensator needs a sine reference whose period is a"
                         f" rational number of samples (it shifts the sine in time by rotation"
                         f" and wraps its time); the design's is a {design.reference.kind}")
    f32 = precision == "float32"
    real = "float" if f32 else "double"
    o = comp.options
    P = prefix.upper()
    cycles_per_wrap = int(round(comp.wrap / comp.period_samples))
    n_slot = _slots(comp, f32)[2]
    # the struct's reals: the coefficients; per slot cos/sin, 2 sums, the coefficients, pre-
    # scaled and their changes (12); the mean, its change and sum, cos/sin of the fundamental;
    # amplitude/phase state and its shift's cos/sin, its sums and the peaks
    state_reals = max(1, comp.n_coefficients) + 12 * n_slot + 5 + 22
    mem = (4 if f32 else 8) * state_reals
    method_text = {"amplitude_phase": "amplitude/phase correction per cycle",
                   "learning": "harmonic learning (repetitive control) per cycle",
                   "both": "amplitude/phase correction and harmonic learning per cycle"}[o.method]
    from backstep.simulation import controlled_mode, measured_output_channel

    mode = controlled_mode(design.controller)
    header = _fill("cyclic.h.in", {
        "output_channel": measured_output_channel(mode),
        "output_name": f"{mode.kind}, {mode.si_unit}",
        "prefix": prefix, "PREFIX": P, "version": __version__, "precision": precision,
        "method_text": method_text, "memory_bytes": mem,
        "amplitude_phase": int(o.amplitude_phase),
        "peak_valley": int(o.amplitude_from == "peak_valley"),
        "period_s": _lit(comp.period_s, f32), "period_samples": _lit(comp.period_samples, f32),
        "wrap": comp.wrap, "cycles_per_wrap": cycles_per_wrap,
        "blend_samples": comp.blend_samples, "start_cycles": o.start_cycles,
        "n_coef": comp.n_coefficients, "n_coef_array": max(1, comp.n_coefficients),
        "n_slot_array": n_slot})
    w = 2 * math.pi / comp.period_s
    src = _fill("cyclic.c.in", {
        "prefix": prefix, "PREFIX": P,
        "mean_m": _lit(comp.mean_m, f32),
        "mid_m": _lit(_sine_mid_m(design), f32),
        "gain": _lit(o.gains[0], f32),
        "g_max": _lit(o.max_amplitude_correction, f32),
        "m_max": _lit(o.max_mean_fraction * comp.range_m, f32),
        "tau_max": _lit(math.radians(o.max_phase_deg) / w, f32),
        "coef_max": _lit(o.max_learned_fraction * comp.range_m, f32),
        "omega": _lit(w, f32), "sample_period_s": _lit(1.0 / comp.sample_rate_Hz, f32),
        "sample_rate_Hz": _lit(comp.sample_rate_Hz, f32),
        "tables": _tables(comp, real, f32)})
    if f32:
        src = _single_precision(src)
    gold = _golden(design, comp)
    n = gold["y"].size
    tol = CYCLIC_TOL[precision]
    golden = "\n".join([
        f"/* Golden vectors: {n} samples of the Python simulation with the cyclic compensator"
        f" on the two-chamber validation plant (noise and quantisation, seed 0). */",
        f"#include \"{prefix}_cyclic.h\"",
        f"#define CYC_GOLDEN_N {n}UL",
        f"#define CYC_GOLDEN_CYCLES {int(gold['cycles'])}UL",
        f"#define CYC_GOLDEN_TOL {_lit(tol, f32)}",
        _array("cyc_golden_y", gold["y"], f"{prefix}_real", f32, f"[{n}]"),
        _array("cyc_golden_r", gold["r"], f"{prefix}_real", f32, f"[{n}]"),
        _array("cyc_golden_nominal", gold["nominal"].ravel(), f"{prefix}_real", f32, f"[{5 * n}]"),
        _array("cyc_golden_cmd", gold["cmd"].ravel(), f"{prefix}_real", f32, f"[{5 * n}]"),
        _array("cyc_golden_scale", gold["scale"], f"{prefix}_real", f32, "[5]"),
    ])
    test = _fill("test_cyclic.c.in", {"prefix": prefix})
    files = {f"{prefix}_cyclic.h": header, f"{prefix}_cyclic.c": src,
             f"golden_{prefix}_cyclic.h": golden, f"test_{prefix}_cyclic.c": test}
    for name, text in files.items():
        (folder / name).write_text(text)
    manifest = {**comp.to_dict(), "api": {
        f"{prefix}_cyclic_init": "no correction; the first cycle starts at the next sample",
        f"{prefix}_cyclic_reference": {"outputs": {"yr": ["y_r m", "y_r' m/s", "y_r'' m/s^2",
                                                          "y_r''' m/s^3", "y_r'''' m/s^4"]}},
        f"{prefix}_cyclic_update": {"inputs": {
            "y": f"measured controlled output: y[{measured_output_channel(mode)}] ({mode.kind},"
                 f" {mode.si_unit})",
            "r": f"nominal reference ({mode.si_unit})"},
                                    "returns": "1 at a cycle's end, 0, -1 for a NaN/Inf input"}},
        "state_reals": state_reals, "state_real_bytes": mem,
        "tolerance": {"rule": "|C - Python| <= tol * max |Python| per derivative", "tol": tol}}
    return list(files), _fill("cyclic.mk.in", {"prefix": prefix}), manifest
