"""C export of a design: CasADi-generated law and estimator, a thin hand-written wrapper.

Order (as acados does it): validate the design -> build the Functions (CSE on) ->
generate C -> make it clean (unused parameters cast to void; for float32 every literal
and libm call made single precision) -> write the wrapper, header constants, golden
vectors, test and Makefile -> static analysis (cppcheck, MISRA add-on where present) ->
manifest. Compiling and comparing against Python is done by the tests and by
``make check`` in the exported folder.

The exported controller needs no heap, writes no globals and uses no variable-length
arrays: all memory, including CasADi's work vectors, is in ``<prefix>_state``.

Float32 error bound (stated in the manifest and checked by the self-test): for a
command computed as a sum of terms, the float32 error is bounded by
``K eps32 S`` with ``eps32 = 2^-24``, ``S`` the sum of the absolute values of the
first-order contributions to u (|du/dx_i x_i| and |du/dy_j y_j|: the size of the terms
that cancel) and ``K = 64`` covering the depth of the expression and the rounding of the
inputs. ``S`` is computed along the golden trajectory, so the bound follows the
cancellation where it actually happens (at 30 Hz on the paper rig S is ~10 V against
|u| < 1 V).
"""

from __future__ import annotations

import dataclasses
import json
import math
import re
import shutil
import subprocess
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep import __version__
from backstep.design import Design, design_hash
from backstep.law import operation_count, scheduled_control
from backstep.reference import SineReference, SweptSineReference
from backstep.simulation import (
    SimulationOptions,
    controller_step_function,
    schedule_expression,
    schedule_parameters,
    simulate,
)

__all__ = ["ExportedCode", "export_c", "FLOAT32_BOUND_FACTOR"]

Precision = Literal["float32", "float64"]
FLOAT32_BOUND_FACTOR = 64.0
FLOAT64_REL_TOL = 1e-12
_EPS32 = 2.0**-24
_LIBM = ("sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh",
         "exp", "log", "pow", "fabs", "fmin", "fmax", "floor", "ceil", "fmod", "erf", "log1p",
         "expm1", "hypot", "copysign")


@dataclass(frozen=True)
class ExportedCode:
    """What ``export_c`` wrote."""

    folder: Path
    prefix: str
    precision: Precision
    files: tuple[str, ...]
    manifest: dict[str, Any]


def _supported(design: Design) -> None:
    c = design.controller
    if c.integral or c.estimator != "observer" or c.model.name != "paper":
        raise ValueError(f"export-c: this exporter handles the paper's design model with the"
                         f" velocity observer only; the design has {c.describe()}")


def _functions(design: Design, prefix: str) -> dict[str, ca.Function]:
    _supported(design)
    ctrl = design.controller
    law = ctrl.law
    rig = design.rig
    p = ctrl.parameters(rig)
    x = ca.SX.sym("x", 4)
    yr = ca.SX.sym("yr", 5)
    ts = ca.SX.sym("t_sched")
    C = ca.SX.sym("C", 4)
    sched = ca.SX.sym("sched", 6)
    rho = schedule_expression(ts, sched)
    # Full-state: with force feedback the load cell is not an input here; the specimen
    # model's force stands in (bs_step_measured uses the load cell).
    w = design.specimen.force_expr(x[0]) if law.n_w else None
    u = scheduled_control(law, x, yr, C, rho, p, w, ctrl.schedule.applies_to)
    f_law = ca.Function(f"{prefix}_law", [x, yr, ts, C, sched], [u],
                        ["x", "yr", "t_sched", "C", "sched"], ["u"], {"cse": True})
    xc = ca.SX.sym("xc", 4)
    y = ca.SX.sym("y", 4)
    step = controller_step_function(dataclasses.replace(ctrl, delay_samples=0), rig,
                                    saturate=False)
    xc_next, u_m, _, v_hat = step(ca.vertcat(xc, ca.DM.zeros(step.size1_in(0) - 4)), y, 0, yr,
                                  rho, C, p)
    f_meas = ca.Function(f"{prefix}_measured", [xc, y, yr, ts, C, sched],
                         [xc_next[:4], u_m, v_hat],
                         ["xc", "y", "yr", "t_sched", "C", "sched"], ["xc_next", "u", "v_hat"],
                         {"cse": True})
    out = {"law": f_law, "measured": f_meas}
    ref = design.reference
    if isinstance(ref, SineReference | SweptSineReference):
        t = ca.SX.sym("t")
        out["reference"] = ca.Function(f"{prefix}_reference", [t], [ref.function()(t)],
                                       ["t"], ["yr"], {"cse": True})
    return out


def _wrap_period_samples(design: Design) -> int:
    """Samples after which the reference repeats exactly (0: never; time then grows)."""
    ref = design.reference
    if not isinstance(ref, SineReference):
        return 0
    frac = Fraction(ref.frequency_Hz).limit_denominator(10**6) / Fraction(
        design.rig.limits.sample_rate_Hz).limit_denominator(10**6)
    # k f / fs integer <=> k multiple of denominator(f / fs)
    if abs(float(frac) - ref.frequency_Hz / design.rig.limits.sample_rate_Hz) > 1e-15:
        return 0
    n = frac.denominator
    return n if n <= 10**7 else 0


def _schedule_samples(design: Design) -> int:
    s = design.schedule
    return int(math.ceil(s.duration_s * design.rig.limits.sample_rate_Hz)) if s.active else 0


_FUNC_RE = re.compile(
    r"^((?:static |CASADI_SYMBOL_EXPORT )?[A-Za-z_][\w \*]*?[\s\*])([A-Za-z_]\w*)\(([^;{}]*?)\)\s*\{",
    re.M)


def _void_unused(src: str) -> str:
    """Cast every parameter of every function to void at its top (silences -Wextra)."""
    def repl(m: re.Match[str]) -> str:
        params = m.group(3).strip()
        if params in ("", "void"):
            return m.group(0)
        names = []
        for prm in params.split(","):
            tok = re.findall(r"[A-Za-z_]\w*", prm)
            if tok:
                names.append(tok[-1])
        casts = " ".join(f"(void){n};" for n in names)
        return m.group(0) + f"\n  {casts}"
    return _FUNC_RE.sub(repl, src)


_FLOAT_LIT = re.compile(r"(?<![\w.])((?:\d+\.\d*|\.\d+)(?:[eE][+-]?\d+)?|\d+[eE][+-]?\d+)(?![\w.])")


def _single_precision(src: str) -> str:
    """Every floating literal suffixed f, every libm call its float variant."""
    out = []
    for line in src.splitlines(keepends=True):
        if line.lstrip().startswith(("#", "/*", "*")) or '"' in line:
            out.append(line)
            continue
        line = _FLOAT_LIT.sub(lambda m: m.group(1) + "f", line)
        line = re.sub(r"(?<![\w.])(" + "|".join(_LIBM) + r")\(", lambda m: m.group(1) + "f(", line)
        out.append(line)
    return "".join(out)


def _generate(funcs: dict[str, ca.Function], name: str, folder: Path, real: str) -> None:
    cg = ca.CodeGenerator(f"{name}.c", {"casadi_real": real, "casadi_int": "int",
                                        "with_header": True})
    for f in funcs.values():
        cg.add(f)
    cg.generate(str(folder) + "/")
    src = (folder / f"{name}.c").read_text()
    src = _void_unused(src)
    if real == "float":
        src = _single_precision(src)
    (folder / f"{name}.c").write_text(src)


def _c_array(name: str, values: np.ndarray, ctype: str, suffix: str) -> str:
    vals = np.asarray(values, dtype=float).ravel()
    digits = 9 if suffix else 17
    body = ",\n  ".join(", ".join(f"{v:.{digits}e}{suffix}" if np.isfinite(v) else "0"
                                  for v in vals[i:i + 6]) for i in range(0, vals.size, 6))
    return f"static const {ctype} {name}[{max(vals.size, 1)}] = {{\n  {body or '0'}\n}};\n"


def _lit(v: float, sfx: str) -> str:
    return f"{float(v):.9e}f" if sfx else f"{float(v):.17e}"


def _header(design: Design, prefix: str, precision: Precision, sizes: dict[str, int],
            has_ref: bool) -> str:
    P = prefix.upper()
    real = "float" if precision == "float32" else "double"
    sfx = "f" if precision == "float32" else ""
    sp = schedule_parameters(design.schedule)
    lines = [
        f"/* {prefix}_controller.h - backstepping controller exported by backstep {__version__}.",
        f" * Design {design_hash(design)[:16]}, {precision}. SI units: x = (position m, velocity m/s,",
        " * differential pressure Pa, spool position -), y = (position m, pressure Pa, spool -,",
        " * load-cell force N), yr = (y_r m, y_r' m/s, y_r'' m/s^2, y_r''' m/s^3, y_r'''' m/s^4),",
        " * command u in V. No heap, no writable globals: all memory is in the state struct. */",
        f"#ifndef {P}_CONTROLLER_H",
        f"#define {P}_CONTROLLER_H",
        "",
        f"typedef {real} {prefix}_real;",
        "",
        f"#define {P}_SAMPLE_RATE_HZ {_lit(design.rig.limits.sample_rate_Hz, sfx)}",
        f"#define {P}_SAMPLE_PERIOD_S {_lit(1.0 / design.rig.limits.sample_rate_Hz, sfx)}",
        f"#define {P}_U_MAX_V {_lit(design.rig.limits.u_max_V, sfx)}",
        *[f"#define {P}_C{i + 1} {_lit(g, sfx)}" for i, g in enumerate(design.gains)],
        *[f"#define {P}_RHO0_{i + 1} {_lit(r, sfx)}" for i, r in enumerate(sp[:4])],
        f"#define {P}_SCHEDULE_DURATION_S {_lit(sp[4], sfx)}",
        f"#define {P}_SCHEDULE_SMOOTHSTEP {int(sp[5])}",
        f"#define {P}_SCHEDULE_FEEDBACK_ONLY {int(design.schedule.applies_to == 'feedback')}",
        f"#define {P}_SCHEDULE_SAMPLES {_schedule_samples(design)}UL",
        f"#define {P}_REFERENCE_WRAP_SAMPLES {_wrap_period_samples(design)}UL",
        f"#define {P}_DELAY_SAMPLES {design.delay_samples}",
        f"#define {P}_FORCE_FEEDBACK {int(design.force_feedback)}",
        f"#define {P}_HAS_REFERENCE {int(has_ref)}",
        "",
        f"#define {P}_OK 0",
        f"#define {P}_FAULT_INPUT (-1)   /* an input was NaN or Inf: *u_V = 0 */",
        f"#define {P}_FAULT_NUMERIC (-2) /* the law produced NaN or Inf: *u_V = 0 */",
        "",
        f"#define {P}_SZ_ARG {sizes['arg']}",
        f"#define {P}_SZ_RES {sizes['res']}",
        f"#define {P}_SZ_IW {max(sizes['iw'], 1)}",
        f"#define {P}_SZ_W {max(sizes['w'], 1)}",
        "",
        "typedef struct {",
        "  unsigned long k;          /* samples since init, saturating at the schedule's end */",
        "  unsigned long k_ref;      /* samples into the reference (wraps at its period) */",
        "  int started;              /* estimator initialised from the first measurement */",
        f"  {prefix}_real xc[4];        /* estimator: x1_hat, x2_hat, P_prev, F_prev */",
        f"  {prefix}_real u_prev;       /* last saturated command (for the delay) */",
        f"  {prefix}_real v_hat;        /* velocity estimate, m/s */",
        f"  const {prefix}_real *arg[{P}_SZ_ARG];",
        f"  {prefix}_real *res[{P}_SZ_RES];",
        f"  int iw[{P}_SZ_IW];",
        f"  {prefix}_real w[{P}_SZ_W];",
        f"}} {prefix}_state;",
        "",
        "/* t = 0, estimator reset. */",
        f"void {prefix}_init({prefix}_state *s);",
        "/* One control period from the full state x. Applies gains, schedule (advancing t by",
        f"   1/fs per call), u_max and the delay. Returns {P}_OK or a negative fault code, in",
        "   which case *u_V is 0. With force feedback the specimen model's force is used. */",
        f"int {prefix}_step({prefix}_state *s, const {prefix}_real x[4], const {prefix}_real yr[5],"
        f" {prefix}_real *u_V);",
        "/* The same from what the rig measures: y = (position m, differential pressure Pa,",
        "   spool position, load-cell force N); velocity from the exported estimator. */",
        f"int {prefix}_step_measured({prefix}_state *s, const {prefix}_real y[4],"
        f" const {prefix}_real yr[5], {prefix}_real *u_V);",
        "/* The design's reference and its four derivatives at the current sample (zeros if",
        f"   {P}_HAS_REFERENCE is 0: a sampled profile is not exported). */",
        f"void {prefix}_reference(const {prefix}_state *s, {prefix}_real yr[5]);",
        "",
        f"#endif /* {P}_CONTROLLER_H */",
    ]
    return "\n".join(lines) + "\n"


def _wrapper(prefix: str, precision: Precision, has_ref: bool) -> str:
    P = prefix.upper()
    r = f"{prefix}_real"
    zero = "0.0f" if precision == "float32" else "0.0"
    return f"""/* {prefix}_controller.c - hand-written wrapper around the CasADi-generated code. */
#include <math.h>
#include "{prefix}_controller.h"
#include "{prefix}_casadi.h"

static const {r} {prefix}_gains[4] = {{{P}_C1, {P}_C2, {P}_C3, {P}_C4}};
static const {r} {prefix}_sched[6] = {{{P}_RHO0_1, {P}_RHO0_2, {P}_RHO0_3, {P}_RHO0_4,
                                     {P}_SCHEDULE_DURATION_S, ({r}){P}_SCHEDULE_SMOOTHSTEP}};

static int {prefix}_finite(const {r} *v, int n) {{
  int i;
  for (i = 0; i < n; ++i) {{
    if (!isfinite(v[i])) return 0;
  }}
  return 1;
}}

static const unsigned long {prefix}_schedule_samples = {P}_SCHEDULE_SAMPLES;
static const unsigned long {prefix}_wrap_samples = {P}_REFERENCE_WRAP_SAMPLES;

/* Schedule time t = min(k, K_r)/fs from the sample count (no accumulated rounding). */
static {r} {prefix}_t_sched(const {prefix}_state *s) {{
  unsigned long k = s->k < {prefix}_schedule_samples ? s->k : {prefix}_schedule_samples;
  return ({r})k * {P}_SAMPLE_PERIOD_S;
}}

static void {prefix}_advance({prefix}_state *s) {{
  if (s->k < {prefix}_schedule_samples) s->k += 1UL; /* saturates: only the schedule uses it */
  s->k_ref += 1UL;
  if ({prefix}_wrap_samples > 0UL && s->k_ref >= {prefix}_wrap_samples) s->k_ref = 0UL;
}}

/* Guard, saturate, delay: a non-finite command never reaches the valve. */
static int {prefix}_finish({prefix}_state *s, {r} u, {r} *u_V) {{
  {r} u_sat;
  if (!isfinite(u)) {{
    *u_V = {zero};
    {prefix}_advance(s);
    return {P}_FAULT_NUMERIC;
  }}
  u_sat = u > {P}_U_MAX_V ? {P}_U_MAX_V : (u < -{P}_U_MAX_V ? -{P}_U_MAX_V : u);
  if ({P}_DELAY_SAMPLES) {{
    *u_V = s->u_prev;
  }} else {{
    *u_V = u_sat;
  }}
  s->u_prev = u_sat;
  {prefix}_advance(s);
  return {P}_OK;
}}

void {prefix}_init({prefix}_state *s) {{
  int i;
  s->k = 0UL;
  s->k_ref = 0UL;
  s->started = 0;
  for (i = 0; i < 4; ++i) s->xc[i] = {zero};
  s->u_prev = {zero};
  s->v_hat = {zero};
}}

int {prefix}_step({prefix}_state *s, const {r} x[4], const {r} yr[5], {r} *u_V) {{
  {r} t, u = {zero};
  if (!{prefix}_finite(x, 4) || !{prefix}_finite(yr, 5)) {{
    *u_V = {zero};
    {prefix}_advance(s);
    return {P}_FAULT_INPUT;
  }}
  t = {prefix}_t_sched(s);
  s->arg[0] = x;
  s->arg[1] = yr;
  s->arg[2] = &t;
  s->arg[3] = {prefix}_gains;
  s->arg[4] = {prefix}_sched;
  s->res[0] = &u;
  if ({prefix}_law(s->arg, s->res, s->iw, s->w, 0) != 0) u = ({r})NAN;
  return {prefix}_finish(s, u, u_V);
}}

int {prefix}_step_measured({prefix}_state *s, const {r} y[4], const {r} yr[5], {r} *u_V) {{
  {r} t, u = {zero}, xc_next[4];
  int i;
  if (!{prefix}_finite(y, 4) || !{prefix}_finite(yr, 5)) {{
    *u_V = {zero};
    {prefix}_advance(s);
    return {P}_FAULT_INPUT;
  }}
  if (!s->started) {{
    s->xc[0] = y[0];
    s->xc[1] = {zero};
    s->xc[2] = y[1];
    s->xc[3] = y[3];
    s->started = 1;
  }}
  t = {prefix}_t_sched(s);
  s->arg[0] = s->xc;
  s->arg[1] = y;
  s->arg[2] = yr;
  s->arg[3] = &t;
  s->arg[4] = {prefix}_gains;
  s->arg[5] = {prefix}_sched;
  s->res[0] = xc_next;
  s->res[1] = &u;
  s->res[2] = &s->v_hat;
  if ({prefix}_measured(s->arg, s->res, s->iw, s->w, 0) != 0) u = ({r})NAN;
  if ({prefix}_finite(xc_next, 4)) {{
    for (i = 0; i < 4; ++i) s->xc[i] = xc_next[i];
  }} else {{
    s->started = 0; /* re-initialise the estimator from the next measurement */
    u = ({r})NAN;
  }}
  return {prefix}_finish(s, u, u_V);
}}
""" + (f"""
void {prefix}_reference(const {prefix}_state *s, {r} yr[5]) {{
  {r} t = ({r})s->k_ref * {P}_SAMPLE_PERIOD_S;
  const {r} *arg[{P}_SZ_ARG];
  {r} *res[{P}_SZ_RES];
  int iw[{P}_SZ_IW];
  {r} w[{P}_SZ_W];
  arg[0] = &t;
  res[0] = yr;
  (void){prefix}_reference_casadi(arg, res, iw, w, 0);
}}
""" if has_ref else f"""
void {prefix}_reference(const {prefix}_state *s, {r} yr[5]) {{
  int i;
  (void)s;
  for (i = 0; i < 5; ++i) yr[i] = {zero};
}}
""")


def _golden(design: Design, funcs: dict[str, ca.Function], n: int) -> dict[str, np.ndarray]:
    """Replay the wrapper's logic in Python on a design-model run (start-up + steady state)."""
    rig = design.rig
    ctrl = design.controller
    res = simulate(rig, ctrl, design.reference, options=SimulationOptions(
        duration_s=n / rig.limits.sample_rate_Hz, initial_state=design.initial_state))
    from backstep.simulation import default_plant

    plant = default_plant(rig, ctrl)
    y = np.asarray(plant.rhs(res.x, 0, plant.parameters)[1])
    yr = res.reference
    C = np.asarray(design.gains)
    sp = schedule_parameters(design.schedule)
    T = 1.0 / rig.limits.sample_rate_Hz
    ks = _schedule_samples(design)
    u_max = rig.limits.u_max_V
    u_full = np.zeros(n)
    u_meas = np.zeros(n)
    scale = np.zeros(n)
    xc = np.array([y[0, 0], 0.0, y[1, 0], y[3, 0]])
    prev_full = prev_meas = 0.0
    x_sym = ca.SX.sym("x", 4)
    y_sym = ca.SX.sym("y", 5)
    t_sym = ca.SX.sym("t")
    u_sym = funcs["law"](x_sym, y_sym, t_sym, C, sp)
    contrib = ca.Function("contrib", [x_sym, y_sym, t_sym],
                          [ca.fabs(ca.jacobian(u_sym, x_sym).T * x_sym),
                           ca.fabs(ca.jacobian(u_sym, y_sym).T * y_sym)])
    for k in range(n):
        t_s = min(k, ks) * T
        u = float(funcs["law"](res.x[:4, k], yr[:, k], t_s, C, sp))
        a, b = contrib(res.x[:4, k], yr[:, k], t_s)
        scale[k] = float(np.sum(np.asarray(a)) + np.sum(np.asarray(b))) + abs(u)
        us = min(max(u, -u_max), u_max)
        u_full[k] = prev_full if design.delay_samples else us
        prev_full = us
        xn, um, _ = funcs["measured"](xc, y[:, k], yr[:, k], t_s, C, sp)
        xc = np.asarray(xn).ravel()
        um = min(max(float(um), -u_max), u_max)
        u_meas[k] = prev_meas if design.delay_samples else um
        prev_meas = um
    return {"x": res.x[:4].T, "y": y.T, "yr": yr.T, "u_full": u_full, "u_measured": u_meas,
            "scale": scale, "u_applied_sim": res.u_applied}


def _test_c(prefix: str, precision: Precision, n: int) -> str:
    r = f"{prefix}_real"
    P = prefix.upper()
    fmt = "%.9g" if precision == "float32" else "%.17g"
    tol_line = (f"    {r} tol = ({r})({FLOAT32_BOUND_FACTOR!r} * {_EPS32!r}) * golden_scale[k];"
                if precision == "float32" else
                f"    {r} tol = {FLOAT64_REL_TOL!r} * golden_scale[k];")
    return f"""/* test_{prefix}_controller.c - replays golden vectors recorded from the Python
   simulation (start-up with the schedule active, then steady state) and exits non-zero on
   a mismatch beyond the stated tolerance; also checks the NaN/Inf fail-safe. */
#include <math.h>
#include <stdio.h>
#include "{prefix}_controller.h"
#include "golden_{prefix}.h"

int main(void) {{
  {prefix}_state full, meas, fs;
  unsigned long k;
  int failures = 0, rc;
  {r} u, worst_full = 0, worst_meas = 0, bad[4], yr0[5];
  {prefix}_init(&full);
  {prefix}_init(&meas);
  for (k = 0; k < {n}UL; ++k) {{
{tol_line}
    {r} d;
    rc = {prefix}_step(&full, &golden_x[4 * k], &golden_yr[5 * k], &u);
    d = ({r})fabs((double)(u - golden_u_full[k]));
    if (rc != {P}_OK || d > tol) {{
      if (failures < 5) printf("full-state sample %lu: u = {fmt}, expected {fmt} (tol {fmt})\\n", k, (double)u, (double)golden_u_full[k], (double)tol);
      ++failures;
    }}
    if (d / golden_scale[k] > worst_full) worst_full = d / golden_scale[k];
    rc = {prefix}_step_measured(&meas, &golden_y[4 * k], &golden_yr[5 * k], &u);
    d = ({r})fabs((double)(u - golden_u_measured[k]));
    if (rc != {P}_OK || d > 4 * tol) {{
      if (failures < 5) printf("measured sample %lu: u = {fmt}, expected {fmt} (tol {fmt})\\n", k, (double)u, (double)golden_u_measured[k], (double)(4 * tol));
      ++failures;
    }}
    if (d / golden_scale[k] > worst_meas) worst_meas = d / golden_scale[k];
  }}
  /* Fail-safe: NaN or Inf in any input gives a fault code and exactly 0 V. */
  {prefix}_init(&fs);
  for (k = 0; k < 4; ++k) bad[k] = golden_y[k];
  for (k = 0; k < 5; ++k) yr0[k] = golden_yr[k];
  bad[2] = ({r})NAN;
  rc = {prefix}_step_measured(&fs, bad, yr0, &u);
  if (rc != {P}_FAULT_INPUT || u != 0) {{ printf("NaN input not caught\\n"); ++failures; }}
  bad[2] = ({r})INFINITY;
  rc = {prefix}_step(&fs, bad, yr0, &u);
  if (rc != {P}_FAULT_INPUT || u != 0) {{ printf("Inf input not caught\\n"); ++failures; }}
  yr0[4] = ({r})-INFINITY;
  rc = {prefix}_step(&fs, golden_x, yr0, &u);
  if (rc != {P}_FAULT_INPUT || u != 0) {{ printf("-Inf reference not caught\\n"); ++failures; }}
  printf("{prefix} self-check ({precision}): {n} samples, worst error / term scale: full-state %.3g,"
         " measured %.3g; %d failure(s)\\n", (double)worst_full, (double)worst_meas, failures);
  return failures ? 1 : 0;
}}
"""


def _makefile(prefix: str, precision: Precision) -> str:
    extra = " -Wdouble-promotion -Wfloat-conversion" if precision == "float32" else ""
    return f"""# Builds and runs the self-check of the exported controller.
CC ?= gcc
CFLAGS ?= -std=c99 -O2 -Wall -Wextra -Werror -pedantic{extra}
SRC = {prefix}_controller.c {prefix}_casadi.c

all: test_{prefix}_controller

test_{prefix}_controller: $(SRC) test_{prefix}_controller.c {prefix}_controller.h {prefix}_casadi.h golden_{prefix}.h
\t$(CC) $(CFLAGS) -o $@ $(SRC) test_{prefix}_controller.c -lm

check: test_{prefix}_controller
\t./test_{prefix}_controller

sanitize:
\t$(CC) $(CFLAGS) -g -fsanitize=address,undefined -fno-sanitize-recover=all -o test_{prefix}_sanitized $(SRC) test_{prefix}_controller.c -lm
\t./test_{prefix}_sanitized

clean:
\trm -f test_{prefix}_controller test_{prefix}_sanitized

.PHONY: all check sanitize clean
"""


def _cppcheck(folder: Path, prefix: str) -> dict[str, Any]:
    exe = shutil.which("cppcheck")
    if exe is None:
        return {"available": False, "note": "cppcheck not installed; no static analysis run"}
    files = [f"{prefix}_controller.c", f"{prefix}_casadi.c"]
    out: dict[str, Any] = {"available": True}
    version = subprocess.run([exe, "--version"], capture_output=True, text=True).stdout.strip()
    out["version"] = version
    for label, addon in (("cppcheck", []), ("misra", ["--addon=misra"])):
        proc = subprocess.run(
            [exe, "--enable=warning,style,performance,portability", "--std=c99",
             "--inline-suppr", "--template={id}|{severity}|{file}:{line}|{message}",
             "--suppress=missingIncludeSystem", *addon, *files],
            cwd=folder, capture_output=True, text=True)
        lines = [ln for ln in proc.stderr.splitlines() if ln.count("|") >= 3]
        if label == "misra" and ("MISRA" not in proc.stderr and "misra" not in proc.stderr
                                 and proc.returncode != 0 and not lines):
            out["misra"] = {"available": False, "note": proc.stderr.strip()[:300]}
            continue
        counts: dict[str, int] = {}
        for ln in lines:
            rule = ln.split("|", 1)[0]
            counts[rule] = counts.get(rule, 0) + 1
        if label == "misra":
            counts = {k: v for k, v in counts.items() if k.startswith("misra")}
        out[label] = {"findings": sum(counts.values()), "by_rule": dict(sorted(counts.items()))}
        (folder / f"cppcheck_{label}.txt").write_text("\n".join(lines) + "\n")
    out["note"] = ("findings reported, not fixed or suppressed; no MISRA compliance is claimed."
                   " The MISRA add-on checks rules without the rule texts (not shipped).")
    return out


def export_c(design: Design, folder: str | Path, *, precision: Precision = "float64",
             prefix: str = "bs", golden_samples: int = 1000, analyse: bool = True
             ) -> ExportedCode:
    """Write the C99 package for ``design`` into ``folder`` (atomically: all or nothing)."""
    from backstep.io import atomic_directory

    if precision not in ("float32", "float64"):
        raise ValueError(f"--precision: expected float32 or float64, got {precision!r}")
    if not re.fullmatch(r"[a-z][a-z0-9_]{0,15}", prefix):
        raise ValueError(f"--prefix: expected a C identifier of lower-case letters, digits and _"
                         f" (max 16), got {prefix!r}")
    funcs = _functions(design, prefix)
    has_ref = "reference" in funcs
    if has_ref:
        funcs["reference"] = ca.Function(f"{prefix}_reference_casadi",
                                         funcs["reference"].sx_in(),
                                         funcs["reference"].call(funcs["reference"].sx_in()),
                                         ["t"], ["yr"])
    sizes = {"arg": max(f.sz_arg() for f in funcs.values()),
             "res": max(f.sz_res() for f in funcs.values()),
             "iw": max(f.sz_iw() for f in funcs.values()),
             "w": max(f.sz_w() for f in funcs.values())}
    real = "float" if precision == "float32" else "double"
    sfx = "f" if precision == "float32" else ""
    gold = _golden(design, funcs, golden_samples)
    bound = FLOAT32_BOUND_FACTOR * _EPS32 if precision == "float32" else FLOAT64_REL_TOL
    out_path = Path(folder)
    with atomic_directory(out_path) as tmp:
        _generate(funcs, f"{prefix}_casadi", tmp, real)
        (tmp / f"{prefix}_controller.h").write_text(
            _header(design, prefix, precision, sizes, has_ref))
        (tmp / f"{prefix}_controller.c").write_text(_wrapper(prefix, precision, has_ref))
        golden = [f"/* Golden vectors: {golden_samples} samples of the Python simulation of the"
                  f" design on its model plant (start-up from the design's initial state with the"
                  f" schedule, then steady state). */", f"#include \"{prefix}_controller.h\""]
        for name, key in (("golden_x", "x"), ("golden_y", "y"), ("golden_yr", "yr"),
                          ("golden_u_full", "u_full"), ("golden_u_measured", "u_measured"),
                          ("golden_scale", "scale")):
            golden.append(_c_array(name, gold[key], f"{prefix}_real", sfx))
        (tmp / f"golden_{prefix}.h").write_text("\n".join(golden))
        (tmp / f"test_{prefix}_controller.c").write_text(_test_c(prefix, precision, golden_samples))
        (tmp / "Makefile").write_text(_makefile(prefix, precision))
        analysis = _cppcheck(tmp, prefix) if analyse else {"available": False, "note": "skipped"}
        manifest = {
            "schema": "backstep.export/1",
            "design_sha256": design_hash(design),
            "toolkit": f"backstep {__version__}",
            "casadi": ca.__version__,
            "precision": precision,
            "prefix": prefix,
            "api": {
                f"{prefix}_step": {"inputs": {"x": ["position m", "velocity m/s",
                                                    "differential pressure Pa", "spool -"],
                                              "yr": ["y_r m", "y_r' m/s", "y_r'' m/s^2",
                                                     "y_r''' m/s^3", "y_r'''' m/s^4"]},
                                   "outputs": {"u_V": "servovalve command, V, saturated"}},
                f"{prefix}_step_measured": {"inputs": {"y": ["position m",
                                                             "differential pressure Pa",
                                                             "spool -", "load-cell force N"],
                                                       "yr": "as above"},
                                            "outputs": {"u_V": "V"}},
            },
            "operation_counts": {name: operation_count(f) for name, f in funcs.items()},
            "work_sizes": sizes,
            "tolerance": {
                "rule": "|u_C - u_Python| <= tol * S_k, S_k = sum of |first-order terms| of u"
                        " at sample k (4 tol for the estimator path)",
                "tol": bound,
                "max_S_V": float(np.max(gold["scale"])),
                "max_abs_u_V": float(np.max(np.abs(gold["u_full"]))),
            },
            "static_analysis": analysis,
            "files": sorted(p.name for p in tmp.iterdir()),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        files = tuple(manifest["files"]) + ("manifest.json",)
    return ExportedCode(out_path, prefix, precision, files, manifest)
