"""C export of a design: the controller's own Functions as generated C, a thin wrapper.

Order (as acados does it): validate the design -> build the Functions from the
controller's structure (CSE on) -> generate C -> make it clean (unused parameters cast to
void; for float32 every literal and libm call made single precision) -> fill the
hand-written C from the templates in ``backstep/templates`` (wrapper, header, test,
Makefile) and write the golden vectors -> static analysis (cppcheck, MISRA add-on where
present) -> manifest. Compiling and comparing against Python is done by the tests and by
``make check`` in the exported folder.

What is generated and what is hand-written. Every structure (design model, integral
action, estimator, force feedback, delay, specimen) reaches C the same way: the
structure's measured step (:meth:`ControllerStructure.step_function` with saturation
on: estimator, law with its reduction schedule, integral with anti-windup, saturation,
delay), its full-state step and its initial state are CasADi Functions, generated as they
are; the simulator runs the very same step. The hand-written wrapper only keeps the
state vector (sized from the structure), the sample counters, the schedule time, and the
guard: a NaN/Inf input or a non-finite *unsaturated* command gives a fault code and
exactly 0 V, and the controller restarts from the next valid input.

The exported controller needs no heap, writes no globals and uses no variable-length
arrays: all memory, including CasADi's work vectors, is in ``<prefix>_state``.

Float32 error bound (stated in the manifest and checked by the self-test): for a
command computed as a sum of terms, the float32 error is bounded by ``K eps32 S`` with
``eps32 = 2^-24``, ``S`` the sum of the absolute values of the first-order contributions
to the command of the signals the step reads (|du/dv_i v_i| over the controller state,
the measurement or plant state and the reference: the size of the terms that cancel)
plus |u|, and ``K = 64`` covering the depth of the expression and the rounding of the inputs;
4 K along the measured path, whose estimator carries rounding from sample to sample.
``S`` is computed along the golden trajectory, so the bound follows the cancellation
where it actually happens (at 30 Hz on the paper rig S is ~10 V against |u| < 1 V).

Examples
--------
>>> import tempfile
>>> from backstep.design import Design
>>> from backstep.models import DesignModel
>>> from backstep.paper import paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.controller import BacksteppingController
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig), model=DesignModel.parse("orifice"),
...                               integral=True, estimator="spool")
>>> design = Design(rig=rig, controller=ctrl, reference=paper_reference(rig),
...                 initial_state=paper_initial_state(rig))
>>> out = export_c(design, tempfile.mkdtemp() + "/c", precision="float32", golden_samples=50,
...                analyse=False)
>>> out.manifest["structure"]["state_names"]
['x1_hat', 'x2_hat', 'P_prev', 'F_prev', 'x4_hat', 'xi', 'u_applied']
"""

from __future__ import annotations

import json
import math
import re
import shutil
import string
import subprocess
from dataclasses import dataclass
from fractions import Fraction
from importlib import resources
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep import __version__
from backstep.controller import BacksteppingController, schedule_expression, schedule_parameters
from backstep.design import Design, design_hash
from backstep.law import operation_count
from backstep.reference import SineReference, SweptSineReference
from backstep.rig import RIG_PARAMETERS
from backstep.simulation import SimulationOptions, simulate

__all__ = ["ExportedCode", "export_c", "controller_functions", "exported_functions", "template",
           "FLOAT32_BOUND_FACTOR", "MEASURED_PATH_FACTOR", "TEMPLATES"]

Precision = Literal["float32", "float64"]
FLOAT32_BOUND_FACTOR = 64.0
#: The measured path's tolerance is this multiple of the full-state path's.
MEASURED_PATH_FACTOR = 4.0
FLOAT64_REL_TOL = 1e-12
MAX_GOLDEN_SAMPLES = 100_000
_EPS32 = 2.0**-24
_LIBM = ("sqrt", "sin", "cos", "tan", "asin", "acos", "atan", "atan2", "sinh", "cosh", "tanh",
         "exp", "log", "pow", "fabs", "fmin", "fmax", "floor", "ceil", "fmod", "erf", "log1p",
         "expm1", "hypot", "copysign")
#: Hand-written C (and the Makefile) filled by :func:`template`; packaged with backstep.
TEMPLATES = ("controller.h.in", "controller.c.in", "test_controller.c.in", "Makefile.in")


@dataclass(frozen=True)
class ExportedCode:
    """What ``export_c`` wrote."""

    folder: Path
    prefix: str
    precision: Precision
    files: tuple[str, ...]
    manifest: dict[str, Any]


def template(name: str) -> string.Template:
    """One of :data:`TEMPLATES` as a ``string.Template`` (read from the installed package)."""
    if name not in TEMPLATES:
        raise ValueError(f"template: expected one of {', '.join(TEMPLATES)}, got {name!r}")
    text = resources.files("backstep").joinpath("templates", name).read_text(encoding="utf-8")
    return string.Template(text)


def _fill(name: str, values: dict[str, Any]) -> str:
    tpl = template(name)
    missing = set(tpl.get_identifiers()) - set(values)
    if missing:  # a template and the exporter out of step: a bug, not user input
        raise RuntimeError(f"template {name}: no value for {sorted(missing)}")
    return tpl.substitute({k: str(v) for k, v in values.items()})


def _check_design(design: Design) -> BacksteppingController:
    if not isinstance(design, Design):
        raise TypeError(f"design: expected a backstep.design.Design, got {type(design).__name__}")
    return design.controller


def controller_functions(design: Design, prefix: str = "bs") -> dict[str, ca.Function]:
    """The Functions the C export generates, built from the controller's structure.

    ``measured(xc, y, yr, t_sched, C, sched) -> (xc_next, u_cmd, u)`` is the structure's
    step with saturation on (estimator, law, schedule ``rho(t_sched)``, integral with
    anti-windup, saturation, delay); ``full_state(xc, x, yr, t_sched, C, sched)`` the same
    from the plant state; ``init_measured(y, yr)`` and ``init_full(x, yr)`` the state
    before the first sample; ``reference(t) -> yr`` for analytic references. The plant
    parameters the controller believes are compiled in; gains and schedule are inputs.

    Raises
    ------
    ValueError
        If the structure needs a signal the rig does not measure (``controller.estimator``
        ``'true'`` reads the plant's true velocity).
    """
    ctrl = _check_design(design)
    rig = design.rig
    st = ctrl.structure
    p = ca.DM(ctrl.parameters(rig))
    nx, ng = len(st.state_names), st.n_gains
    xc = ca.SX.sym("xc", nx)
    y = ca.SX.sym("y", st.n_measured)  # 5 entries when the design reads the extensometer
    x = ca.SX.sym("x", 4)
    yr = ca.SX.sym("yr", st.n_ref)
    ts = ca.SX.sym("t_sched")
    C = ca.SX.sym("C", ng)
    sched = ca.SX.sym("sched", ng + 2)
    v_true = ca.SX.sym("v_true")
    rho = schedule_expression(ts, sched)
    step = st.step_function(rig, True)
    xc_next, u_cmd, u, _ = step(xc, y, v_true, yr, rho, C, p)
    if ca.depends_on(ca.vertcat(xc_next, u_cmd, u), v_true):
        raise ValueError(f"controller.estimator: {ctrl.estimator!r} reads the plant's true"
                         f" velocity, which the rig does not measure; export a design with"
                         f" estimator 'observer', 'spool' or 'kalman'")
    opts = {"cse": True}
    out = {"measured": ca.Function(
        f"{prefix}_measured", [xc, y, yr, ts, C, sched], [xc_next, u_cmd, u],
        ["xc", "y", "yr", "t_sched", "C", "sched"], ["xc_next", "u_cmd", "u"], opts)}
    full = st.full_state_step_function(rig, True)
    xf_next, uf_cmd, uf = full(xc, x, yr, rho, C, p)
    out["full_state"] = ca.Function(
        f"{prefix}_full_state", [xc, x, yr, ts, C, sched], [xf_next, uf_cmd, uf],
        ["xc", "x", "yr", "t_sched", "C", "sched"], ["xc_next", "u_cmd", "u"], opts)
    init = st.initial_state_function()
    out["init_measured"] = ca.Function(f"{prefix}_init_measured", [y, yr], [init(y, yr)],
                                       ["y", "yr"], ["xc"], opts)
    # The full-state path starts from the measurement the plant state would give.
    y_of_x = ctrl.model.simulation_function(ctrl.specimen, st.n_measured > 4)(x, 0, p)[1]
    out["init_full"] = ca.Function(f"{prefix}_init_full", [x, yr], [init(y_of_x, yr)],
                                   ["x", "yr"], ["xc"], opts)
    ref = design.reference
    if isinstance(ref, SineReference | SweptSineReference):
        t = ca.SX.sym("t")
        out["reference"] = ca.Function(f"{prefix}_reference_casadi", [t], [ref.function()(t)],
                                       ["t"], ["yr"], opts)
    return {name: _shorter_chains(_fewer_divisions(f)) for name, f in out.items()}


_Instruction = tuple[int, list[int], list[int], list[int]]
#: Latencies (cycles) of the operations, for the chains' lengths: x86-64 (Zen 2) and the
#: Cortex-M4F's are alike in ratio (add/mul 3 and 1, divide 13 and 14, sqrt 20 and 14).
_LATENCY = {ca.OP_DIV: 13, ca.OP_SQRT: 20, ca.OP_INPUT: 0, ca.OP_CONST: 0, ca.OP_OUTPUT: 0,
            ca.OP_NEG: 1, ca.OP_FABS: 1}


def exported_functions(design: Design, prefix: str = "bs") -> dict[str, ca.Function]:
    """:func:`controller_functions` as the export generates them: the design's gains and
    schedule compiled in, like the plant parameters.

    ``measured(xc, y, yr, t_sched)`` and ``full_state(xc, x, yr, t_sched)`` are the steps
    with ``C`` and ``sched`` replaced by the design's values before the rewrites run, so
    that CasADi folds rho0, 1 - rho0 and the gains' products with them (on the default
    structure 60-70 fewer instructions a call); the others are as in
    :func:`controller_functions`. The header's ``<PREFIX>_C*`` and ``<PREFIX>_RHO0_*`` say
    which values are compiled in; changing them means exporting again.
    """
    out = controller_functions(design, prefix)
    C, sched = ca.DM(design.controller.gain_vector()), ca.DM(design.controller.schedule_vector())
    for name in ("measured", "full_state"):
        f = out[name]
        ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(4)]
        folded = ca.Function(f.name(), ins, f(*ins, C, sched), f.name_in()[:4], f.name_out(),
                             {"cse": True})
        out[name] = _shorter_chains(_fewer_divisions(folded))
    return out


def _instructions(f: ca.Function) -> list[_Instruction]:
    """f's algorithm as (op, inputs, outputs, producers): ``producers`` are the indices of
    the instructions whose results the operation reads (work slots are reused)."""
    skip = (ca.OP_INPUT, ca.OP_CONST, ca.OP_PARAMETER)
    ops: list[_Instruction] = []
    producer: dict[int, int] = {}  # work slot -> the instruction that last wrote it
    for k in range(f.n_instructions()):
        op, i, o = f.instruction_id(k), f.instruction_input(k), f.instruction_output(k)
        src = [] if op in skip else [producer[j] for j in i]
        ops.append((op, i, o, src))
        if op != ca.OP_OUTPUT:
            producer[o[0]] = k
    return ops


_SUM_OPS = (ca.OP_ADD, ca.OP_SUB, ca.OP_NEG)


def _shorter_chains(f: ca.Function) -> ca.Function:
    """``f`` with its sums and products re-associated for a short critical path.

    The law's AD expressions are long left-leaning chains ``((a + b) + c) + d`` and
    ``((a b) c) d`` in which the operand that comes last (through the orifice's square
    roots) often enters first and then waits through every following operation. Each
    tree of additions/subtractions (or of multiplications) whose inner nodes have one use
    is flattened into its terms, and rebuilt by always combining the two terms that are
    ready first (Huffman's rule on the ready times of :data:`_LATENCY`): the late operand
    meets one operation instead of many. The result is the same up to float rounding of
    the re-ordered sums (products: a few ulp); the export's golden and random-point tests
    bound it.
    """
    import heapq

    ops = _instructions(f)
    uses = [0] * len(ops)
    for _, _, _, src in ops:
        for j in src:
            uses[j] += 1

    def family(op: int) -> int:
        return 1 if op in _SUM_OPS else 2 if op == ca.OP_MUL else 0

    absorbed = [False] * len(ops)
    for op, _, _, src in ops:
        for j in src:
            if family(op) and uses[j] == 1 and family(ops[j][0]) == family(op):
                absorbed[j] = True
    ins = [ca.SX.sym(f.name_in(j), f.sparsity_in(j)) for j in range(f.n_in())]
    outs = [ca.SX.zeros(f.sparsity_out(j)) for j in range(f.n_out())]
    val: dict[int, ca.SX] = {}
    ready: dict[int, float] = {}

    def leaves(k: int, sign: int) -> list[tuple[int, int]]:
        op, _, _, src = ops[k]
        if k != root and not absorbed[k]:
            return [(k, sign)]
        if op == ca.OP_NEG:
            return leaves(src[0], -sign)
        if op == ca.OP_SUB:
            return leaves(src[0], sign) + leaves(src[1], -sign)
        return leaves(src[0], sign) + leaves(src[1], sign)

    for k, (op, i, o, src) in enumerate(ops):
        if absorbed[k]:
            continue
        if op == ca.OP_INPUT:
            val[k], ready[k] = ins[i[0]].nz[i[1]], 0.0
        elif op == ca.OP_CONST:
            val[k], ready[k] = ca.SX(f.instruction_constant(k)), -math.inf
        elif op == ca.OP_OUTPUT:
            outs[o[0]].nz[o[1]] = val[src[0]]
        elif family(op):
            root = k
            heap = [(ready[j], n, val[j], sign) for n, (j, sign) in enumerate(leaves(k, 1))]
            heapq.heapify(heap)
            n = len(heap)
            while len(heap) > 1:
                ta, _, a, sa = heapq.heappop(heap)
                tb, _, b, sb = heapq.heappop(heap)
                if op == ca.OP_MUL:
                    e, sign = a * b, 1
                elif sa == sb:
                    e, sign = a + b, sa
                else:
                    e, sign = (a - b, sa) if sa > 0 else (b - a, sb)
                heapq.heappush(heap, (max(ta, tb) + 3.0, n, e, sign))
                n += 1
            t, _, e, sign = heap[0]
            val[k], ready[k] = (e, t) if sign > 0 else (-e, t + 1.0)
        else:
            val[k] = (ca.SX.unary(op, val[src[0]]) if len(src) == 1
                      else ca.SX.binary(op, val[src[0]], val[src[1]]))
            ready[k] = max(ready[j] for j in src) + _LATENCY.get(op, 3)
    return ca.Function(f.name(), ins, outs, f.name_in(), f.name_out(), {"cse": True})


def _negative_reciprocal(ops: list[_Instruction],
                         val: dict[int, ca.SX], k: int) -> ca.SX:
    """-1/d for the value of instruction k; for d = sqrt(q), sqrt(q) * (-1/q): the
    division then runs beside the square root instead of after it (on x86 and the M4
    both take 13-20 cycles, and the orifice's nested roots are on the loop-carried path
    from the applied command to the next one)."""
    op, _, _, src = ops[k]
    if op == ca.OP_SQRT:
        return val[k] * ca.SX.binary(ca.OP_DIV, ca.SX(-1.0), val[src[0]])
    return ca.SX.binary(ca.OP_DIV, ca.SX(-1.0), val[k])


def _fewer_divisions(f: ca.Function) -> ca.Function:
    """``f`` with its divisions strength-reduced (the same values up to float rounding).

    A division costs a multiplication's 4-8 times (an x86 or Cortex-M4 divider: 13-14
    cycles latency, one every 4-5 cycles): ``x / c`` by a constant becomes ``x * (1/c)``;
    denominators shared by several divisions (``d``, ``2 d``: the square roots of the
    smoothed orifice and friction terms and their AD derivatives) get one reciprocal
    ``r = -1/d`` and ``x / d`` becomes ``-(x r)``, whose sign CasADi folds into the
    neighbouring sums (``-1/d``: ``1/d`` would be an ``inv`` node, and ``x * inv(d)`` is
    simplified back to ``x / d``). Each rewritten division rounds twice instead of once
    (within 1.5 ulp of the exact quotient), far below the export's tolerances.
    """
    ops = _instructions(f)

    def key(k: int) -> tuple[int, float]:
        """A denominator as (instruction, scale): 2 d is (d, 0.5), -d is (d, -1)."""
        if ops[k][0] == ca.OP_TWICE:
            return ops[k][3][0], 0.5
        if ops[k][0] == ca.OP_NEG:
            return ops[k][3][0], -1.0
        return k, 1.0

    uses: dict[int, int] = {}
    for op, _, _, src in ops:
        if op == ca.OP_DIV:
            uses[key(src[1])[0]] = uses.get(key(src[1])[0], 0) + 1
    ins = [ca.SX.sym(f.name_in(j), f.sparsity_in(j)) for j in range(f.n_in())]
    outs = [ca.SX.zeros(f.sparsity_out(j)) for j in range(f.n_out())]
    val: dict[int, ca.SX] = {}
    neg_recip: dict[int, ca.SX] = {}
    for k, (op, i, o, src) in enumerate(ops):
        if op == ca.OP_INPUT:
            val[k] = ins[i[0]].nz[i[1]]
        elif op == ca.OP_CONST:
            val[k] = ca.SX(f.instruction_constant(k))
        elif op == ca.OP_OUTPUT:
            outs[o[0]].nz[o[1]] = val[src[0]]
        elif op == ca.OP_DIV:
            x, d = val[src[0]], val[src[1]]
            base, scale = key(src[1])
            if d.is_constant() and float(d) != 0.0 and math.isfinite(1.0 / float(d)):
                val[k] = x * (1.0 / float(d))
            elif uses[base] > 1:
                if base not in neg_recip:
                    neg_recip[base] = _negative_reciprocal(ops, val, base)
                r = neg_recip[base] if scale == 1.0 else neg_recip[base] * scale
                val[k] = -(x * r)
            else:
                val[k] = x / d
        elif len(src) == 1:
            val[k] = ca.SX.unary(op, val[src[0]])
        else:
            val[k] = ca.SX.binary(op, val[src[0]], val[src[1]])
    return ca.Function(f.name(), ins, outs, f.name_in(), f.name_out(), {"cse": True})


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


_MINMAX_RE = re.compile(r"^casadi_real casadi_(fmin|fmax)\(casadi_real x, casadi_real y\) \{\n.*?^\}\n",
                        re.M | re.S)


def _inline_minmax(src: str) -> str:
    """CasADi's fmin/fmax helpers as static NaN-aware comparisons, not libm calls.

    A call clobbers every floating-point register (x86-64, AAPCS), so the compiler spills
    the live ones around the schedule's and the saturation's fmin/fmax; the comparison is
    C99's fmin/fmax for every input (a NaN operand gives the other one; the wrapper's guard
    reads the unsaturated command anyway)."""
    def repl(m: re.Match[str]) -> str:
        cmp = "<" if m.group(1) == "fmin" else ">"
        return (f"static casadi_real casadi_{m.group(1)}(casadi_real x, casadi_real y) {{\n"
                f"  return ((y != y) || (x {cmp} y)) ? x : y;\n}}\n")
    return _MINMAX_RE.sub(repl, src)


_ARG_RE = re.compile(r"arg\[(\d+)\]\? arg\[\1\]\[(\d+)\] : 0")
_RES_RE = re.compile(r"if \(res\[(\d+)\]!=0\) res\[\1\]")


def _all_pointers_given(src: str) -> str:
    """Drop CasADi's per-entry null tests (``arg[i]? arg[i][j] : 0``, ``if (res[i]!=0)``):
    a test and a branch per input read and output write, for callers that pass every
    argument and result (the controller wrapper does); a note at the top says so."""
    note = ("/* backstep: every argument and result pointer must be non-null (CasADi's null"
            " tests per entry removed; the wrapper passes all of them). */\n")
    return note + _RES_RE.sub(r"res[\1]", _ARG_RE.sub(r"arg[\1][\2]", src))


def _generate(funcs: dict[str, ca.Function], name: str, folder: Path, real: str,
              all_pointers: bool = False) -> None:
    """Generate ``funcs`` into ``folder/name.[ch]``, made warning-free; with
    ``all_pointers`` the callers pass every argument and result (:func:`_all_pointers_given`)."""
    cg = ca.CodeGenerator(f"{name}.c", {"casadi_real": real, "casadi_int": "int",
                                        "with_header": True})
    for f in funcs.values():
        cg.add(f)
    cg.generate(str(folder) + "/")
    src = (folder / f"{name}.c").read_text()
    src = _void_unused(_inline_minmax(src))
    if all_pointers:
        src = _all_pointers_given(src)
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


def _macro(name: str) -> str:
    return re.sub(r"\W", "_", name).upper()


def _structure(design: Design) -> dict[str, Any]:
    """What the exported controller is (the manifest's ``structure``)."""
    c = design.controller
    st = c.structure
    p = c.parameters(design.rig)
    d = c.to_dict()
    order = ("design_model", "design_model_options", "integral", "anti_windup", "estimator",
             "observer_bandwidth_Hz", "spool_gain", "force_feedback", "delay_samples")
    out: dict[str, Any] = {k: d.pop(k) for k in order}
    out.update({
        "specimen": c.specimen.kind,
        "schedule": d.pop("schedule"),
        "schedule_variant": st.schedule_variant,
        "gain_names": list(st.gain_names),
        "gains": d.pop("gains"),
        "state_names": list(st.state_names),
        "parameter_names": d.pop("parameter_names"),
        "parameters": {n: float(v) for n, v in zip(st.parameter_names, p, strict=True)},
        "parameter_units": {n: RIG_PARAMETERS[n][2] for n in st.parameter_names},
    })
    out.update(d)  # what the controller adds beyond these (Kalman options)
    return out


def _header(design: Design, prefix: str, precision: Precision, sizes: dict[str, int],
            has_ref: bool) -> str:
    P = prefix.upper()
    c = design.controller
    st = c.structure
    sfx = "f" if precision == "float32" else ""
    sp = schedule_parameters(design.schedule, st.n_gains)
    units = {n: RIG_PARAMETERS[n][2] for n in st.parameter_names}
    params = c.parameters(design.rig)
    return _fill("controller.h.in", {
        **_range_fields(design, prefix, precision),
        "prefix": prefix, "PREFIX": P, "version": __version__,
        "design_hash": design_hash(design)[:16], "precision": precision,
        "design_model": c.model.name,
        **_mode_fields(design),
        "integral_text": "integral action" if c.integral else "no integral action",
        "estimator": c.estimator,
        "force_feedback_text": "force feedback" if c.force_feedback else "no force feedback",
        "parameter_comment": "\n".join(f" *   {n} = {v:.9g} {units[n]}"
                                       for n, v in zip(st.parameter_names, params, strict=True)),
        "real": "float" if precision == "float32" else "double",
        "sample_rate_Hz": _lit(design.rig.limits.sample_rate_Hz, sfx),
        "sample_period_s": _lit(1.0 / design.rig.limits.sample_rate_Hz, sfx),
        "u_max_V": _lit(design.rig.limits.u_max_V, sfx),
        "integral": int(c.integral), "anti_windup": int(c.anti_windup),
        "force_feedback": int(c.force_feedback), "delay_samples": c.delay_samples,
        "n_gains": st.n_gains, "gain_names": " ".join(st.gain_names),
        "gain_defines": "\n".join(f"#define {P}_{g} {_lit(v, sfx)}"
                                  for g, v in zip(st.gain_names, design.gains, strict=True)),
        "schedule_variant": st.schedule_variant,
        "rho_defines": "\n".join(f"#define {P}_RHO0_{g[1:]} {_lit(r, sfx)}"
                                 for g, r in zip(st.gain_names, sp[:st.n_gains], strict=True)),
        "schedule_duration_s": _lit(sp[st.n_gains], sfx),
        "schedule_smoothstep": int(sp[st.n_gains + 1]),
        "schedule_feedback_only": int(design.schedule.applies_to == "feedback"),
        "schedule_samples": _schedule_samples(design),
        "wrap_samples": _wrap_period_samples(design),
        "has_reference": int(has_ref),
        "state_comment": "\n".join(f" *   xc[{i}] {n}" for i, n in enumerate(st.state_names)),
        "n_state": len(st.state_names),
        "state_defines": "\n".join(f"#define {P}_XC_{_macro(n)} {i}"
                                   for i, n in enumerate(st.state_names)),
        "sz_arg": sizes["arg"], "sz_res": sizes["res"], "sz_iw": max(sizes["iw"], 1),
        "sz_w": max(sizes["w"], 1),
    })


def _mode_fields(design: Design) -> dict[str, Any]:
    """The header's words for the control mode: output, unit, sensor, measured entries."""
    mode = design.controller.mode
    u = mode.si_unit
    output = {"displacement": "the piston position", "force": "the specimen force",
              "strain": "the specimen strain (deformation / gauge length)"}[mode.kind]
    if mode.name == "force-pressure":
        output = "the actuator force A (P_A - P_B)"
    n_ref = design.controller.structure.n_ref
    derivs = ", ".join(f"{u}/s^{k}" if k > 1 else f"{u}/s" for k in range(1, 5))
    note = "" if n_ref == 5 else f"; the law reads the first {n_ref}"
    return {"mode": mode.name, "mode_unit": u, "mode_sensor": mode.sensor,
            "mode_output": f"{output} ({u})", "n_measured": mode.n_measured,
            "strain_entry": ", extensometer strain m/m" if mode.n_measured > 4 else "",
            "yr_text": f"(y_r {u}, its derivatives in {derivs}{note})"}


def quantities(design: Design) -> dict[str, list[str]]:
    """The physical quantity of each entry of the C API's x, y and yr."""
    mode = design.controller.mode
    u = mode.si_unit
    y = ["position m", "differential pressure Pa", "spool -", "load-cell force N"]
    if mode.n_measured > 4:
        y.append("extensometer strain m/m")
    ticks = ["", "'", "'" * 2, "'" * 3, "'" * 4]
    return {"x": ["position m", "velocity m/s", "differential pressure Pa", "spool -"],
            "y": y,
            "yr": [f"y_r{t} {u}" + (f"/s^{k}" if k > 1 else "/s" if k else "")
                   for k, t in enumerate(ticks)]}


def _nonfinite_sum(n: int) -> str:
    """``(v[0] - v[0]) + ...`` over n entries as a balanced tree (short dependency chains)."""
    terms = [f"(v[{i}] - v[{i}])" for i in range(n)]
    while len(terms) > 1:
        pairs = [f"({a} + {b})" for a, b in zip(terms[::2], terms[1::2], strict=False)]
        terms = pairs + (terms[-1:] if len(terms) % 2 else [])
    return terms[0][1:-1] if n > 1 else terms[0]  # the outer pair: the return's own


def measurement_ranges(design: Design) -> list[float]:
    """The plausible magnitude of each measured entry (SI), beyond which the exported
    controller faults as on a NaN (a broken transducer or a wrong scaling): twice the
    stroke, twice the supply pressure, twice full spool opening, four times the
    actuator's P_s A (the load cell may see more than the actuator: a preload), twice the
    extensometer's range."""
    rig = design.rig
    out = [2.0 * rig.actuator.stroke_m, 2.0 * rig.supply_pressure_Pa, 2.0,
           4.0 * rig.supply_pressure_Pa * rig.actuator.area_m2]
    if design.controller.structure.n_measured > 4:
        out.append(2.0 * float(rig.sensors.extensometer_range_m_per_m or 1.0))
    return out


def _range_fields(design: Design, prefix: str, precision: Precision) -> dict[str, str]:
    P = prefix.upper()
    sfx = "f" if precision == "float32" else ""
    names = ["POSITION", "PRESSURE", "SPOOL", "FORCE", "STRAIN"]
    units = ["m", "Pa", "-", "N", "m/m"]
    r = measurement_ranges(design)
    return {
        "range_text": ", ".join(f"y[{i}] {names[i].lower()} +-{v:.4g} {units[i]}"
                                for i, v in enumerate(r)),
        "range_defines": "\n".join(f"#define {P}_RANGE_{names[i]} {_lit(v, sfx)}"
                                   for i, v in enumerate(r)),
        "range_test": _max_tree([f"({'fabsf' if sfx else 'fabs'}(v[{i}]) - {P}_RANGE_{names[i]})"
                                 for i in range(len(r))], prefix),
    }


def _max_tree(terms: list[str], prefix: str) -> str:
    """The largest of ``terms`` as a balanced tree of ``<prefix>_max2`` calls."""
    while len(terms) > 1:
        pairs = [f"{prefix}_max2({a}, {b})" for a, b in zip(terms[::2], terms[1::2], strict=False)]
        terms = pairs + (terms[-1:] if len(terms) % 2 else [])
    return terms[0]


def _wrapper(design: Design, prefix: str, precision: Precision) -> str:
    P = prefix.upper()
    st = design.controller.structure
    return _fill("controller.c.in", {
        **_range_fields(design, prefix, precision),
        "prefix": prefix, "PREFIX": P,
        "sum_x": _nonfinite_sum(4), "sum_y": _nonfinite_sum(st.n_measured),
        "sum_yr": _nonfinite_sum(5), "sum_xc": _nonfinite_sum(len(st.state_names)),
        "zero": "0.0f" if precision == "float32" else "0.0",
    })


def _test_c(prefix: str, precision: Precision) -> str:
    f32 = precision == "float32"
    return _fill("test_controller.c.in", {
        "prefix": prefix, "PREFIX": prefix.upper(), "precision": precision,
        "zero": "0.0f" if f32 else "0.0", "fmt": "%.9g" if f32 else "%.17g",
        "huge": "FLT_MAX" if f32 else "DBL_MAX",
    })


def _makefile(prefix: str, precision: Precision) -> str:
    return _fill("Makefile.in", {
        "prefix": prefix, "precision": precision,
        "float_flags": " -Wdouble-promotion -Wfloat-conversion" if precision == "float32" else "",
    })


def _term_scale(f: ca.Function) -> ca.Function:
    """S = |u_cmd| + sum of |du_cmd/dv v| over the signals a step reads (its first three
    inputs: controller state, measurement or plant state, reference): the size of the
    terms that cancel."""
    ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    u_cmd = f(*ins)[1]
    terms = [ca.sum1(ca.fabs(ca.jacobian(u_cmd, v).T * v)) for v in ins[:3]]
    return ca.Function(f"{f.name()}_scale", ins, [sum(terms) + ca.fabs(u_cmd)])


def _golden(design: Design, funcs: dict[str, ca.Function], n: int) -> dict[str, np.ndarray]:
    """A design-model run of the simulator (start-up with the schedule, then steady state):
    the measured path's commands are the simulation's own; the full-state path is replayed
    on the simulated plant states with the generated full-state step."""
    rig = design.rig
    ctrl = design.controller
    fs = rig.limits.sample_rate_Hz
    res = simulate(rig, ctrl, design.reference, options=SimulationOptions(
        duration_s=n / fs, initial_state=design.initial_state))
    assert res.measured is not None and res.controller_state is not None
    x, y = res.x[:4], res.measured[:ctrl.structure.n_measured]
    # The C API takes five reference entries in every mode; a law of lower relative degree
    # reads the first n_ref of them.
    yr5 = design.reference.evaluate(res.t)
    yr = yr5[:ctrl.structure.n_ref]
    ks = _schedule_samples(design)
    t_s = np.minimum(np.arange(n), ks) / fs
    full = funcs["full_state"]
    xc = np.asarray(funcs["init_full"](x[:, 0], yr[:, 0])).ravel()
    xc_full = np.zeros((xc.size, n))
    u_full = np.zeros(n)
    for k in range(n):
        xc_full[:, k] = xc
        xn, _, u = full(xc, x[:, k], yr[:, k], t_s[k])
        u_full[k] = float(u)
        xc = np.asarray(xn).ravel()
    scale_full = np.asarray(_term_scale(full).map(n)(xc_full, x, yr, t_s[None, :])).ravel()
    scale_meas = np.asarray(_term_scale(funcs["measured"]).map(n)(
        res.controller_state, y, yr, t_s[None, :])).ravel()
    return {"x": x.T, "y": y.T, "yr": yr5.T, "u_full": u_full, "u_measured": res.u_applied,
            "scale_full": scale_full, "scale_measured": scale_meas}


def _golden_header(gold: dict[str, np.ndarray], prefix: str, precision: Precision, n: int
                   ) -> str:
    sfx = "f" if precision == "float32" else ""
    tol = FLOAT32_BOUND_FACTOR * _EPS32 if precision == "float32" else FLOAT64_REL_TOL
    lines = [f"/* Golden vectors: {n} samples of the Python simulation of the design on its"
             f" design model (start-up from the design's initial state with the schedule, then"
             f" steady state), with the term scale S_k of each path. */",
             f"#include \"{prefix}_controller.h\"",
             f"#define GOLDEN_N {n}UL",
             f"#define GOLDEN_TOL {_lit(tol, sfx)}",
             f"#define GOLDEN_TOL_MEASURED {_lit(MEASURED_PATH_FACTOR * tol, sfx)}"]
    for name in ("x", "y", "yr", "u_full", "u_measured", "scale_full", "scale_measured"):
        lines.append(_c_array(f"golden_{name}", gold[name], f"{prefix}_real", sfx))
    return "\n".join(lines)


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
             prefix: str = "bs", golden_samples: int = 1000, analyse: bool = True,
             cyclic: Any = None) -> ExportedCode:
    """Write the C99 package for ``design`` into ``folder`` (atomically: all or nothing).

    Any controller structure exports: every design model, integral action on or off,
    the ``observer``, ``spool`` and ``kalman`` estimators, force feedback, 0 or 1 sample of delay,
    every specimen kind. Files: ``<prefix>_controller.[ch]`` (the API), ``<prefix>_casadi.[ch]``
    (generated), ``golden_<prefix>.h`` and ``test_<prefix>_controller.c`` (``make check``,
    ``make sanitize``), ``Makefile``, ``manifest.json`` and, with ``analyse``, the
    cppcheck reports. With ``cyclic`` (:class:`backstep.cyclic.CyclicOptions`), also the
    cyclic pre-compensator (``<prefix>_cyclic.[ch]``, its golden vectors and test, in
    ``make check``; :mod:`backstep.cyclic_export`).

    Raises
    ------
    ValueError
        Naming the field: ``precision``, ``prefix``, ``golden_samples``, or a design the C
        API cannot run (``controller.estimator``).
    """
    from backstep.io import atomic_directory

    if precision not in ("float32", "float64"):
        raise ValueError(f"precision: expected float32 or float64, got {precision!r}")
    if not isinstance(prefix, str) or not re.fullmatch(r"[a-z][a-z0-9_]{0,15}", prefix):
        raise ValueError(f"prefix: expected a C identifier of lower-case letters, digits and _"
                         f" (max 16), got {prefix!r}")
    if isinstance(golden_samples, bool) or not isinstance(golden_samples, int) \
            or not 2 <= golden_samples <= MAX_GOLDEN_SAMPLES:
        raise ValueError(f"golden_samples: expected an integer in 2..{MAX_GOLDEN_SAMPLES}, got"
                         f" {golden_samples!r}")
    funcs = exported_functions(design, prefix)
    has_ref = "reference" in funcs
    sizes = {"arg": max(f.sz_arg() for f in funcs.values()),
             "res": max(f.sz_res() for f in funcs.values()),
             "iw": max(f.sz_iw() for f in funcs.values()),
             "w": max(f.sz_w() for f in funcs.values())}
    real = "float" if precision == "float32" else "double"
    gold = _golden(design, funcs, golden_samples)
    bound = FLOAT32_BOUND_FACTOR * _EPS32 if precision == "float32" else FLOAT64_REL_TOL
    structure = _structure(design)
    out_path = Path(folder)
    with atomic_directory(out_path) as tmp:
        _generate(funcs, f"{prefix}_casadi", tmp, real, all_pointers=True)
        (tmp / f"{prefix}_controller.h").write_text(
            _header(design, prefix, precision, sizes, has_ref))
        (tmp / f"{prefix}_controller.c").write_text(_wrapper(design, prefix, precision))
        (tmp / f"golden_{prefix}.h").write_text(
            _golden_header(gold, prefix, precision, golden_samples))
        (tmp / f"test_{prefix}_controller.c").write_text(_test_c(prefix, precision))
        (tmp / "Makefile").write_text(_makefile(prefix, precision))
        analysis = _cppcheck(tmp, prefix) if analyse else {"available": False, "note": "skipped"}
        cyclic_manifest = None
        if cyclic is not None:
            from backstep.cyclic_export import write_cyclic_c

            _, rules, cyclic_manifest = write_cyclic_c(tmp, design, cyclic, prefix, precision,
                                                       has_ref)
            with (tmp / "Makefile").open("a") as mk:
                mk.write("\n" + rules)
        q = quantities(design)
        mode = design.controller.mode
        manifest = {
            "schema": "backstep.export/2",
            "design_sha256": design_hash(design),
            "toolkit": f"backstep {__version__}",
            "casadi": ca.__version__,
            "precision": precision,
            "prefix": prefix,
            "structure": structure,
            "mode": {"name": mode.name, "unit": mode.si_unit, "sensor": mode.sensor,
                     "measured_channel": mode.measured_channel, "n_measured": mode.n_measured,
                     "display_unit": design.unit,
                     "reference_entries_read": design.controller.structure.n_ref},
            "api": {
                f"{prefix}_step": {"inputs": {"x": q["x"], "yr": q["yr"]},
                                   "outputs": {"u_V": "servovalve command, V, saturated"}},
                f"{prefix}_step_measured": {"inputs": {"y": q["y"],
                                                       "yr": q["yr"]},
                                            "outputs": {"u_V": "servovalve command, V,"
                                                               " saturated"}},
                f"{prefix}_state": {"xc": structure["state_names"]},
                "return_codes": {f"{prefix.upper()}_OK": 0,
                                 f"{prefix.upper()}_FAULT_INPUT": -1,
                                 f"{prefix.upper()}_FAULT_NUMERIC": -2},
            },
            "generated_functions": {name: {"name": f.name(), "inputs": f.name_in(),
                                           "outputs": f.name_out()}
                                    for name, f in funcs.items()},
            "operation_counts": {name: operation_count(f) for name, f in funcs.items()},
            "work_sizes": sizes,
            "tolerance": {
                "rule": "|u_C - u_Python| <= tol * S_k, S_k = |u_cmd| + sum over the signals"
                        " v the step reads (controller state, measurement or plant state,"
                        " reference) of |du_cmd/dv v| at sample k; "
                        f"{MEASURED_PATH_FACTOR:g} tol on the measured path",
                "tol": bound,
                "tol_measured": MEASURED_PATH_FACTOR * bound,
                "max_S_V": float(max(np.max(gold["scale_full"]), np.max(gold["scale_measured"]))),
                "max_abs_u_V": float(np.max(np.abs(gold["u_measured"]))),
            },
            "static_analysis": analysis,
            **({} if cyclic_manifest is None else {"cyclic": cyclic_manifest}),
            "files": sorted(p.name for p in tmp.iterdir()),
        }
        (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
        files = tuple(manifest["files"]) + ("manifest.json",)
    return ExportedCode(out_path, prefix, precision, files, manifest)
