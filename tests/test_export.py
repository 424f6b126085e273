"""C export of every controller structure: strict builds and self-checks, a Cortex-M4
cross-compile without double precision, C against Python at 10,000 random points, the C
controller in the Python loop, the fail-safe, sanitizers, manifest, templates, bad input.

Each structure is exported once per precision (module-scoped cache) and shared by the
tests that read it.
"""

from __future__ import annotations

import ctypes
import json
import re
import shutil
import subprocess
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest

from backstep.cli import main as cli_main
from backstep.controller import BacksteppingController, Schedule, schedule_expression
from backstep.design import Design, save_design
from backstep.export import (
    FLOAT32_BOUND_FACTOR,
    MEASURED_PATH_FACTOR,
    TEMPLATES,
    export_c,
    exported_functions,
    measurement_ranges,
    template,
)
from backstep.fitting import fit_specimen
from backstep.models import DesignModel, design_plant
from backstep.paper import PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.simulation import SimulationOptions, _plant_integrator, simulate
from backstep.specimen import paper_case

pytestmark = pytest.mark.codegen
STRICT = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
FLOAT_STRICT = ["-Wdouble-promotion", "-Wfloat-conversion"]
CORTEX_M4 = ["-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard", "-mthumb"]
ROOT = Path(__file__).parent.parent


@dataclass(frozen=True)
class Case:
    model: str
    integral: bool
    estimator: str
    specimen: int | str
    force_feedback: bool = False
    delay: int = 0
    schedule: Schedule = field(default=PAPER_SCHEDULE)


#: Every design model, integral on/off, every estimator (the Kalman filter with either
#: force model: the specimen's, or the load cell's with force feedback), force feedback,
#: delay, both schedule variants (and none), every specimen kind.
CASES = {
    "paper": Case("paper", False, "observer", 1),
    "paper_integral_spool_bspline": Case("paper", True, "spool", "bspline"),
    "orifice_integral_pwl": Case("orifice", True, "observer", 2),
    "orifice_leakage_spool_ff_linear": Case("orifice+leakage", False, "spool", 3,
                                            force_feedback=True),
    "orifice_friction_delay_feedback": Case(
        "orifice+friction", True, "spool", 1, delay=1,
        schedule=Schedule((0.8,) * 4, 0.02, "linear", "feedback")),
    "richest": Case("orifice+leakage+friction", True, "spool", 1),
    "richest_observer_no_schedule": Case("orifice+leakage+friction", False, "observer", 1,
                                         schedule=Schedule()),
    "richest_kalman": Case("orifice+leakage+friction", True, "kalman", 1),
    "richest_kalman_ff": Case("orifice+leakage+friction", True, "kalman", 1, force_feedback=True),
}
RICHEST = "richest"


def _design(rig, case: Case) -> Design:  # type: ignore[no-untyped-def]
    if case.specimen == "bspline":
        x = np.linspace(0.8e-3, 1.8e-3, 200)
        specimen = fit_specimen(x, paper_case(1, rig).evaluate(x)[0], "spline",
                                segments=4).model
    else:
        specimen = paper_case(int(case.specimen), rig)
    ctrl = BacksteppingController(specimen, schedule=case.schedule,
                                  force_feedback=case.force_feedback,
                                  estimator=case.estimator,  # type: ignore[arg-type]
                                  delay_samples=case.delay, model=DesignModel.parse(case.model),
                                  integral=case.integral)
    return Design(rig=rig, controller=ctrl, reference=paper_reference(rig),
                  initial_state=paper_initial_state(rig))


@pytest.fixture(scope="module")
def designs(rig) -> dict[str, Design]:  # type: ignore[no-untyped-def]
    return {name: _design(rig, case) for name, case in CASES.items()}


@pytest.fixture(scope="module")
def exported(designs, tmp_path_factory):  # type: ignore[no-untyped-def]
    """``exported(name, precision)`` -> folder, each exported once for the module."""
    cache: dict[tuple[str, str], Path] = {}

    def get(name: str, precision: str) -> Path:
        if (name, precision) not in cache:
            folder = tmp_path_factory.mktemp(f"{name}_{precision}") / "c"
            export_c(designs[name], folder, precision=precision,  # type: ignore[arg-type]
                     analyse=False)
            cache[name, precision] = folder
        return cache[name, precision]

    return get


def _cflags(precision: str) -> list[str]:
    return STRICT + (FLOAT_STRICT if precision == "float32" else [])


def _tolerance(precision: str) -> float:
    return FLOAT32_BOUND_FACTOR * 2.0**-24 if precision == "float32" else 1e-12


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("name", list(CASES))
def test_export_builds_strictly_and_passes_its_self_check(exported, name, precision):
    folder = exported(name, precision)
    proc = subprocess.run(["make", "-C", str(folder), "check",
                           "CFLAGS=" + " ".join(_cflags(precision))],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "warning" not in proc.stderr
    m = re.search(r"full-state ([\d.e+-]+), measured ([\d.e+-]+).*; 0 failure\(s\)", proc.stdout)
    assert m, proc.stdout
    tol = _tolerance(precision)
    assert float(m.group(1)) <= tol and float(m.group(2)) <= MEASURED_PATH_FACTOR * tol
    hand_written = [folder / "bs_controller.c", folder / "bs_controller.h",
                    folder / "test_bs_controller.c", folder / "Makefile"]
    src = "".join(p.read_text() for p in [folder / "bs_casadi.c", *hand_written])
    assert "malloc" not in src and "calloc" not in src
    assert not any("${" in p.read_text() for p in hand_written)  # every placeholder filled
    if precision == "float32":
        for f in ("bs_casadi.c", "bs_controller.c", "bs_controller.h"):
            assert "double" not in (folder / f).read_text(), f


def _arm_main(folder: Path) -> Path:
    main = folder / "arm_main.c"
    main.write_text(
        '#include "bs_controller.h"\n'
        "int main(void) {\n"
        "  static bs_state s;\n"
        "  static const bs_real y[4] = {1.0e-3f, 1.0e6f, 1.0e-2f, 100.0f};\n"
        "  bs_real yr[5];\n"
        "  bs_real u = 0.0f;\n"
        "  int rc;\n"
        "  bs_init(&s);\n"
        "  bs_reference(&s, yr);\n"
        "  rc = bs_step_measured(&s, y, yr, &u);\n"
        "  rc += bs_step(&s, y, yr, &u);\n"
        "  return rc + (int)u;\n"
        "}\n")
    return main


@pytest.mark.parametrize("name", list(CASES))
def test_float32_cross_compiles_for_cortex_m4_without_double_precision(exported, name, tmp_path):
    gcc = shutil.which("arm-none-eabi-gcc")
    assert gcc is not None, "arm-none-eabi-gcc not found: install gcc-arm-none-eabi"
    folder = exported(name, "float32")
    flags = _cflags("float32") + CORTEX_M4
    src = [str(folder / "bs_controller.c"), str(folder / "bs_casadi.c")]
    objs = []
    for s in src:
        obj = tmp_path / (Path(s).stem + ".o")
        proc = subprocess.run([gcc, *flags, "-c", s, "-o", str(obj)], capture_output=True,
                              text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr
        objs.append(str(obj))
    elf = tmp_path / "controller.elf"
    proc = subprocess.run([gcc, *flags, "--specs=nosys.specs", "-I", str(folder), "-o", str(elf),
                           str(_arm_main(tmp_path)), *objs, "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    symbols = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True,
                             check=True).stdout.split()
    assert not [s for s in symbols if s.startswith("__aeabi_d")]
    double_libm = {"sin", "cos", "tan", "tanh", "sqrt", "exp", "log", "pow", "fabs", "fmin",
                   "fmax", "atan", "atan2", "sinh", "cosh", "floor", "ceil", "expm1", "log1p"}
    assert not double_libm & set(symbols), double_libm & set(symbols)
    # The orifice models need square roots (the orifice, the algebraic sign smoothing),
    # in single precision; nothing needs an exponential.
    assert "sqrtf" in symbols or CASES[name].model == "paper"
    assert "tanhf" not in symbols and "expf" not in symbols
    size = subprocess.run(["arm-none-eabi-size", *objs], capture_output=True, text=True,
                          check=True).stdout.splitlines()[1:]
    text = sum(int(line.split()[0]) for line in size)
    # Eq. 5: 5.5 kB; the richest structure 7.6 kB; a B-spline specimen's tables add ~5 kB.
    assert 1000 < text < 16_000


class _Lib:
    """The exported package as a shared library: the API and the generated functions."""

    def __init__(self, folder: Path, precision: str) -> None:
        so = folder / "lib.so"
        subprocess.run(["gcc", "-O2", "-shared", "-fPIC", "-o", str(so),
                        str(folder / "bs_controller.c"), str(folder / "bs_casadi.c"), "-lm"],
                       check=True)
        self.lib = ctypes.CDLL(str(so))
        self.real = ctypes.c_float if precision == "float32" else ctypes.c_double
        self.np_real = np.float32 if precision == "float32" else np.float64
        self.state = ctypes.create_string_buffer(1 << 16)
        self.u = self.real()
        self.ptr = ctypes.POINTER(self.real)

    def init(self) -> None:
        self.lib.bs_init(self.state)

    def _arr(self, v: Any) -> Any:
        a = np.ascontiguousarray(v, dtype=self.np_real)
        return a, a.ctypes.data_as(self.ptr)

    def step(self, x: Any, yr: Any, measured: bool = False) -> tuple[int, float]:
        a, pa = self._arr(x)
        b, pb = self._arr(yr)
        fn = self.lib.bs_step_measured if measured else self.lib.bs_step
        rc = fn(self.state, pa, pb, ctypes.byref(self.u))
        return rc, float(self.u.value)

    def call(self, f: ca.Function, inputs: list[np.ndarray]) -> list[np.ndarray]:
        """A generated function ``bs_<name>`` on one point, as CasADi's calling convention."""
        keep = [np.ascontiguousarray(np.atleast_1d(v), dtype=self.np_real) for v in inputs]
        outs = [np.zeros(f.numel_out(i), dtype=self.np_real) for i in range(f.n_out())]
        arg = (self.ptr * max(f.sz_arg(), 1))(*[a.ctypes.data_as(self.ptr) for a in keep])
        res = (self.ptr * max(f.sz_res(), 1))(*[o.ctypes.data_as(self.ptr) for o in outs])
        iw = (ctypes.c_int * max(f.sz_iw(), 1))()
        w = (self.real * max(f.sz_w(), 1))()
        assert getattr(self.lib, f.name())(arg, res, iw, w, 0) == 0
        return [o.astype(float) for o in outs]


@pytest.fixture(scope="module")
def libs(exported):  # type: ignore[no-untyped-def]
    cache: dict[tuple[str, str], _Lib] = {}

    def get(name: str, precision: str) -> _Lib:
        if (name, precision) not in cache:
            cache[name, precision] = _Lib(exported(name, precision), precision)
        return cache[name, precision]

    return get


def _random_points(design: Design, f: ca.Function, path: str, n: int, rng: np.random.Generator
                   ) -> list[np.ndarray]:
    """Points around a simulated trajectory: each signal perturbed by a multiple of its own
    spread (generic in the structure), a third of them far enough out to saturate."""
    rig = design.rig
    ctrl = design.controller
    res = simulate(rig, ctrl, design.reference, options=SimulationOptions(
        duration_s=0.1, initial_state=design.initial_state))
    assert res.controller_state is not None and res.measured is not None
    signals = [res.controller_state, res.measured if path == "measured" else res.x,
               res.reference]
    k = rng.integers(0, res.t.size, n)
    spread = np.where(np.arange(n) % 3 == 0, 10.0, 0.1)
    pts = []
    for s in signals:
        sigma = np.std(s, axis=1, keepdims=True) + 1e-6 * np.max(np.abs(s), axis=1, keepdims=True)
        pts.append(s[:, k] + spread * sigma * rng.standard_normal((s.shape[0], n)))
    t_r = design.schedule.duration_s or 0.01
    pts.append(rng.uniform(0, 1.5 * t_r, (1, n)))
    return pts


def _divisions(f: ca.Function) -> int:
    return sum(f.instruction_id(k) == ca.OP_DIV for k in range(f.n_instructions()))


@pytest.mark.parametrize("name", list(CASES))
def test_generated_steps_are_the_structure_steps_up_to_rounding(designs, name):
    """The export's rewrites (gains compiled in, divisions strength-reduced, sums and
    products re-associated) against the structure's own step, as the simulator runs it."""
    design = designs[name]
    ctrl = design.controller
    st = ctrl.structure
    p, C = ca.DM(ctrl.parameters(design.rig)), ca.DM(ctrl.gain_vector())
    rng = np.random.default_rng(11)
    n = 2000
    for path in ("measured", "full_state"):
        f = exported_functions(design)[path]
        ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
        rho = schedule_expression(ins[3], ca.DM(ctrl.schedule_vector()))
        if path == "measured":
            ref = st.step_function(design.rig, True)(ins[0], ins[1], 0, ins[2], rho, C, p)[:3]
        else:
            ref = st.full_state_step_function(design.rig, True)(ins[0], ins[1], ins[2], rho, C,
                                                                 p)
        outs = f(*ins)
        scales = [ca.fabs(r) + sum(ca.mtimes(ca.fabs(ca.jacobian(r, v)), ca.fabs(v))
                                   for v in ins[:3]) for r in ref]
        err = [ca.fabs(o - r) / ca.fmax(s_, 1e-300) for o, r, s_ in zip(outs, ref, scales,
                                                                         strict=True)]
        check = ca.Function("check", ins, [ca.mmax(e) for e in err]).map(n)
        errors = np.max(np.asarray(check(*_random_points(design, f, path, n, rng))), axis=0)
        # The anti-windup's switch may flip where the command sits on its threshold to
        # rounding: a handful of points at most.
        assert np.sum(errors > 1e-12) <= n // 500, (path, np.sort(errors)[-5:])
        assert np.median(errors) < 1e-14
        f_struct = ca.Function("s", ins, ref)
        if ctrl.model.name != "paper":  # the orifice's roots: shared denominators
            assert _divisions(f) < _divisions(f_struct) / 2


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("name", [RICHEST, "orifice_friction_delay_feedback", "richest_kalman"])
def test_c_matches_python_at_10000_random_points(designs, libs, name, precision):
    design = designs[name]
    ctrl = design.controller
    lib = libs(name, precision)
    funcs = exported_functions(design)
    u_max = design.rig.limits.u_max_V
    tol = _tolerance(precision)
    rng = np.random.default_rng(5)
    n = 10_000
    ix = {s: i for i, s in enumerate(ctrl.structure.state_names)}
    for path in ("measured", "full_state"):
        f = funcs[path]
        pts = _random_points(design, f, path, n, rng)
        ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
        outs = f(*ins)
        # Each output's first-order terms over the signals: the bound's S, per output.
        scales = [ca.fabs(o) + sum(ca.mtimes(ca.fabs(ca.jacobian(o, v)), ca.fabs(v))
                                   for v in ins[:3]) for o in outs]
        ref = ca.Function("ref", ins, [*outs, *scales]).map(n)
        py = [np.asarray(v) for v in ref(*pts)]
        worst = 0.0
        saturated = frozen = 0
        for j in range(n):
            args = [p[:, j] for p in pts]
            xc_next, u_cmd, u = lib.call(f, args)
            for c_out, py_out, s in ((xc_next, py[0][:, j], py[3][:, j]),
                                     (u_cmd, py[1][:, j], py[4][:, j]),
                                     (u, py[2][:, j], py[5][:, j])):
                err = np.max(np.abs(c_out - py_out) / np.maximum(s, 1e-300))
                worst = max(worst, float(err))
            if abs(py[1][0, j]) > u_max:
                saturated += 1
                assert abs(u_cmd[0]) > u_max
                assert abs(u[0]) <= u_max or ctrl.delay_samples  # delayed: last sample's
            if ctrl.integral and py[0][ix["xi"], j] == pts[0][ix["xi"], j]:
                # Anti-windup held the integral: C holds it exactly too.
                frozen += 1
                assert xc_next[ix["xi"]] == float(lib.np_real(pts[0][ix["xi"], j]))
        assert worst <= tol, (path, worst)
        assert saturated > n // 10  # the limit and the anti-windup are exercised
        if ctrl.integral:
            assert frozen > n // 100


@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("name", list(CASES))
def test_c_controller_in_the_python_loop_reproduces_the_simulation(designs, libs, rig, name,
                                                                   precision):
    d = designs[name]
    c = libs(name, precision)
    c.init()
    plant = design_plant(rig, d.specimen, d.controller.model)
    step = _plant_integrator(plant, 1 / rig.limits.sample_rate_Hz, 2)
    sensors = plant.sensor_function()
    n = 1500
    py = simulate(rig, d.controller, d.reference,
                  options=SimulationOptions(duration_s=n / 5000, initial_state=d.initial_state))
    x = plant.initial_state(np.asarray(d.initial_state))
    e = np.zeros(n)
    u_c = np.zeros(n)
    for k in range(n):
        y = plant.sensor_matrix @ np.asarray(sensors(x, plant.parameters)).ravel()
        rc, u = c.step(y, py.reference[:, k], measured=True)
        assert rc == 0
        u_c[k] = u
        e[k] = (x[0] - py.reference[0, k]) * rig.sensors.displacement_V_per_m
        x = np.asarray(step(x0=x, u=u, p=plant.parameters)["xf"]).ravel()
    peak_c = np.max(np.abs(e[-833:]))
    tol = 1e-9 if precision == "float64" else 2e-3
    assert peak_c == pytest.approx(py.metrics.steady_state_peak_error_V, rel=tol, abs=1e-7)
    np.testing.assert_allclose(u_c, py.u_applied, atol=1e-9 if precision == "float64" else 2e-3)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_nan_inf_and_overflow_never_reach_the_valve(designs, libs, precision):
    c = libs(RICHEST, precision)
    d = designs[RICHEST]
    yr = d.reference.evaluate(np.array([0.01]))[:, 0]
    y_ok = np.array([1.3e-3, 1e6, 0.01, 200.0])
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(4):
            y = y_ok.copy()
            y[i] = bad
            c.init()
            assert c.step(y, yr, measured=True) == (-1, 0.0)
            assert c.step(y, yr) == (-1, 0.0)
        c.init()
        assert c.step(y_ok, np.r_[yr[:4], bad], measured=True) == (-1, 0.0)
    # A finite position so large that the law overflows: without the guard before the
    # saturation this would be a full-scale command.
    huge = np.finfo(np.float32 if precision == "float32" else np.float64).max
    c.init()
    assert c.step(np.r_[huge, y_ok[1:]], yr, measured=True) == (-1, 0.0)
    # Beyond a transducer's plausible range (export.measurement_ranges) is an input fault
    # too, entry by entry; just inside it the step runs.
    ranges = measurement_ranges(d)
    for i, r in enumerate(ranges):
        for scale, code in ((1.01, -1), (0.99, 0)):
            y = y_ok.copy()
            y[i] = scale * r
            c.init()
            rc, u = c.step(y, yr, measured=True)
            assert rc == code and (u == 0.0 if code else abs(u) <= d.rig.limits.u_max_V), (i, scale)
    # A finite position so large that the law overflows, on the full-state path (which
    # has no transducer ranges): without the guard before the saturation this would be a
    # full-scale command.
    c.init()
    assert c.step(np.r_[huge, 0.0, 0.0, 0.0], yr) == (-2, 0.0)
    # The controller restarts from the next valid input: as if freshly initialised.
    after_fault = [c.step(y_ok, yr, measured=True) for _ in range(3)]
    c.init()
    fresh = [c.step(y_ok, yr, measured=True) for _ in range(3)]
    assert after_fault[0][0] == 0 and [u for _, u in after_fault] == [u for _, u in fresh]
    # A finite but absurd state saturates, it does not fault.
    c.init()
    rc, u = c.step(np.array([1.0, 0.0, 0.0, 0.0]), yr)
    assert rc == 0 and abs(u) == pytest.approx(d.rig.limits.u_max_V)


def test_sanitizers_and_prefix(designs, tmp_path):
    export_c(designs[RICHEST], tmp_path / "o", precision="float32", prefix="rig7",
             analyse=False)
    proc = subprocess.run(["make", "-C", str(tmp_path / "o"), "sanitize",
                           "CFLAGS=" + " ".join(_cflags("float32"))],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    assert "0 failure(s)" in proc.stdout
    header = (tmp_path / "o" / "rig7_controller.h").read_text()
    n_state = len(designs[RICHEST].controller.structure.state_names)
    assert "rig7_step_measured" in header and f"RIG7_N_STATE {n_state}" in header


def test_manifest_header_and_static_analysis(designs, rig, tmp_path):
    d = designs[RICHEST]
    exp = export_c(d, tmp_path / "m", precision="float64")
    man = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert man["design_sha256"] == exp.manifest["design_sha256"]
    st = man["structure"]
    assert st["design_model"] == "orifice+leakage+friction" and st["integral"]
    assert st["estimator"] == "spool"
    assert st["gain_names"] == ["C0", "C1", "C2", "C3", "C4"]
    assert st["state_names"] == list(d.controller.structure.state_names)
    assert st["parameters"]["supply_pressure_Pa"] == rig.supply_pressure_Pa
    assert set(st["parameters"]) == set(d.controller.model.parameter_names)
    assert man["operation_counts"]["measured"] > 100
    header = (tmp_path / "m" / "bs_controller.h").read_text()
    for i, name in enumerate(st["state_names"]):
        assert f"xc[{i}] {name}" in header
    assert "#define BS_N_GAINS 5" in header and "#define BS_C0 3.0" in header
    assert '#define BS_DESIGN_MODEL "orifice+leakage+friction"' in header
    sa = man["static_analysis"]
    if shutil.which("cppcheck"):
        assert sa["available"] and "by_rule" in sa["cppcheck"]
        # The hand-written wrapper is clean; the findings are in the generated code.
        findings = (tmp_path / "m" / "cppcheck_cppcheck.txt").read_text()
        findings += (tmp_path / "m" / "cppcheck_misra.txt").read_text()
        assert "bs_controller.c" not in findings
    else:
        assert not sa["available"]


def test_bad_input_is_a_value_error_naming_the_field(designs, tmp_path):
    d = designs["paper"]
    for kwargs, field_name in (({"precision": "float16"}, "precision"),
                               ({"prefix": "9bad"}, "prefix"),
                               ({"prefix": "Bad"}, "prefix"),
                               ({"golden_samples": 0}, "golden_samples"),
                               ({"golden_samples": True}, "golden_samples")):
        with pytest.raises(ValueError, match=field_name):
            export_c(d, tmp_path / "p", **kwargs)  # type: ignore[arg-type]
    ideal = Design(rig=d.rig, controller=BacksteppingController(d.specimen, estimator="true"),
                   reference=d.reference, initial_state=d.initial_state)
    with pytest.raises(ValueError, match="controller.estimator"):
        export_c(ideal, tmp_path / "p")
    with pytest.raises(TypeError, match="design"):
        export_c("design.json", tmp_path / "p")  # type: ignore[arg-type]
    assert not (tmp_path / "p").exists()


def test_templates_are_packaged_and_read_as_c():
    package_data = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"][
        "package-data"]["backstep"]
    assert "templates/*.in" in package_data
    for name in TEMPLATES:
        text = template(name).template
        assert "$prefix" in text or "${prefix}" in text
        if name.endswith((".c.in", ".h.in")):
            # C with placeholders, not Python: no f-string braces, balanced C braces.
            assert text.count("{") - text.count("${") == text.count("}") - text.count("${")
    with pytest.raises(ValueError, match="template"):
        template("nope.c.in")


def test_cli_exports_a_rich_design_file(designs, tmp_path, capsys):
    path = tmp_path / "rich.json"
    save_design(designs["orifice_leakage_spool_ff_linear"], path)
    code = cli_main(["export-c", str(path), "-o", str(tmp_path / "c"), "--precision", "float32"])
    out = capsys.readouterr().out
    assert code == 0, out
    assert json.loads((tmp_path / "c" / "manifest.json").read_text())["structure"][
        "force_feedback"]


# --------------------------------------------------------------------- control modes
#: Force (load cell, frame compliance), force from the chamber pressures, strain (reads y[4]).
MODE_CASES = {
    "force_frame_spool": ("force", "orifice+leakage+friction+frame", "spool"),
    "force_pressure_observer": ("force-pressure", "orifice+leakage+friction", "observer"),
    "strain_frame_kalman": ("strain", "orifice+leakage+friction+frame", "kalman"),
}


def _mode_design(rig, mode: str, model: str, estimator: str) -> Design:  # type: ignore[no-untyped-def]
    from backstep.modes import ControlMode
    from backstep.reference import SineReference
    from backstep.simulation import rest_position
    from backstep.specimens import aluminium_coupon

    m = ControlMode.parse(mode)
    if m.kind == "strain":
        specimen, ref = aluminium_coupon().design, SineReference(10.0, -1e-3, 1e-3)
    else:
        specimen, ref = paper_case(1, rig), SineReference(30.0, 100.0, 800.0)
    ctrl = BacksteppingController(specimen, schedule=PAPER_SCHEDULE.resized(
        4 - m.relative_degree_drop + 1), estimator=estimator,  # type: ignore[arg-type]
        model=DesignModel.parse(model), integral=True, mode=m)
    x1 = rest_position(ctrl, ref.evaluate(np.array([0.0]))[:, 0], ctrl.parameters(rig))
    plant = design_plant(rig, specimen, ctrl.model, extensometer=m.n_measured > 4)
    x0 = tuple(float(v) for v in plant.rest_state(x1))
    return Design(rig=rig, controller=ctrl, reference=ref, initial_state=x0,  # type: ignore[arg-type]
                  display_unit="kN" if m.kind == "force" else "ue")


@pytest.fixture(scope="module")
def mode_exported(rig, tmp_path_factory):  # type: ignore[no-untyped-def]
    cache: dict[tuple[str, str], tuple[Design, Path]] = {}

    def get(name: str, precision: str) -> tuple[Design, Path]:
        if (name, precision) not in cache:
            d = _mode_design(rig, *MODE_CASES[name])
            folder = tmp_path_factory.mktemp(f"{name}_{precision}") / "c"
            export_c(d, folder, precision=precision, analyse=False)  # type: ignore[arg-type]
            cache[name, precision] = (d, folder)
        return cache[name, precision]

    return get


@pytest.mark.slow
@pytest.mark.parametrize("precision", ["float64", "float32"])
@pytest.mark.parametrize("name", list(MODE_CASES))
def test_mode_export_passes_make_check_and_states_its_mode(mode_exported, name, precision):
    d, folder = mode_exported(name, precision)
    mode = d.controller.mode
    proc = subprocess.run(["make", "-C", str(folder), "check",
                           "CFLAGS=" + " ".join(_cflags(precision))],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = re.search(r"full-state ([\d.e+-]+), measured ([\d.e+-]+).*; 0 failure\(s\)", proc.stdout)
    assert m, proc.stdout
    tol = _tolerance(precision)
    assert float(m.group(1)) <= tol and float(m.group(2)) <= MEASURED_PATH_FACTOR * tol
    header = (folder / "bs_controller.h").read_text()
    assert f"#define BS_N_MEASURED {mode.n_measured}\n" in header
    assert f'#define BS_MODE "{mode.name}"' in header
    assert f'#define BS_MODE_UNIT "{mode.si_unit}"' in header
    assert f'#define BS_MODE_SENSOR "{mode.sensor}"' in header
    # The C API keeps its four calls and their arguments.
    assert ("int bs_step_measured(\n    bs_state *s, const bs_real y[BS_N_MEASURED], const bs_real"
            " yr[5], bs_real *u_V);") in header
    manifest = json.loads((folder / "manifest.json").read_text())
    assert manifest["mode"]["name"] == mode.name and manifest["mode"]["unit"] == mode.si_unit
    assert manifest["mode"]["n_measured"] == mode.n_measured
    assert len(manifest["api"]["bs_step_measured"]["inputs"]["y"]) == mode.n_measured
    assert manifest["mode"]["display_unit"] == d.unit
    if precision == "float32":
        for f in ("bs_casadi.c", "bs_controller.c", "bs_controller.h"):
            assert "double" not in (folder / f).read_text(), f


@pytest.mark.slow
@pytest.mark.parametrize("name", list(MODE_CASES))
def test_mode_float32_cross_compiles_for_cortex_m4_without_double(mode_exported, name, tmp_path):
    gcc = shutil.which("arm-none-eabi-gcc")
    assert gcc is not None, "arm-none-eabi-gcc not found: install gcc-arm-none-eabi"
    _, folder = mode_exported(name, "float32")
    flags = _cflags("float32") + CORTEX_M4
    objs = []
    for s in (folder / "bs_controller.c", folder / "bs_casadi.c"):
        obj = tmp_path / (s.stem + ".o")
        proc = subprocess.run([gcc, *flags, "-c", str(s), "-o", str(obj)], capture_output=True,
                              text=True)
        assert proc.returncode == 0 and not proc.stderr, proc.stderr
        objs.append(str(obj))
    main = tmp_path / "arm_main.c"
    main.write_text(
        '#include "bs_controller.h"\n'
        "int main(void) {\n"
        "  static bs_state s;\n"
        "  static const bs_real y[BS_N_MEASURED] = {1.0e-3f, 1.0e6f, 1.0e-2f, 100.0f};\n"
        "  bs_real yr[5] = {100.0f, 0.0f, 0.0f, 0.0f, 0.0f};\n"
        "  bs_real u = 0.0f;\n"
        "  bs_init(&s);\n"
        "  return bs_step_measured(&s, y, yr, &u) + (int)u;\n"
        "}\n")
    elf = tmp_path / "controller.elf"
    proc = subprocess.run([gcc, *flags, "--specs=nosys.specs", "-I", str(folder), "-o", str(elf),
                           str(main), *objs, "-lm"], capture_output=True, text=True)
    assert proc.returncode == 0, proc.stderr
    symbols = subprocess.run(["arm-none-eabi-nm", str(elf)], capture_output=True, text=True,
                             check=True).stdout.split()
    assert not [s for s in symbols if s.startswith("__aeabi_d")]
    double_libm = {"sin", "cos", "tan", "tanh", "sqrt", "exp", "log", "pow", "fabs", "fmin",
                   "fmax", "atan", "atan2", "sinh", "cosh", "floor", "ceil", "expm1", "log1p"}
    assert not double_libm & set(symbols), double_libm & set(symbols)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["strain_frame_kalman", "force_frame_spool"])
def test_mode_c_in_the_python_loop_reads_its_sensors(mode_exported, rig, name):
    d, folder = mode_exported(name, "float64")
    c = _Lib(folder, "float64")
    c.init()
    mode = d.controller.mode
    plant = design_plant(rig, d.specimen, d.controller.model, extensometer=mode.n_measured > 4)
    step = _plant_integrator(plant, 1 / rig.limits.sample_rate_Hz, 2)
    sensors = plant.sensor_function()
    n = 800
    py = simulate(rig, d.controller, d.reference,
                  options=SimulationOptions(duration_s=n / 5000, initial_state=d.initial_state))
    yr5 = d.reference.evaluate(py.t)
    x = plant.initial_state(np.asarray(d.initial_state))
    u_c = np.zeros(n)
    for k in range(n):
        y = plant.sensor_matrix @ np.asarray(sensors(x, plant.parameters)).ravel()
        assert y.size == mode.n_measured
        rc, u = c.step(y, yr5[:, k], measured=True)
        assert rc == 0
        u_c[k] = u
        x = np.asarray(step(x0=x, u=u, p=plant.parameters)["xf"]).ravel()
    np.testing.assert_allclose(u_c, py.u_applied, atol=1e-9)
    # A NaN in the extensometer (strain) or load cell reading: a fault and 0 V.
    y = plant.sensor_matrix @ np.asarray(sensors(x, plant.parameters)).ravel()
    y[mode.measured_channel] = np.nan
    assert c.step(y, yr5[:, 0], measured=True) == (-1, 0.0)
