"""C export: strict builds, self-check, sanitizers, and C against Python over >= 10,000 points."""

from __future__ import annotations

import ctypes
import json
import shutil
import subprocess

import numpy as np
import pytest

from backstep.design import Design
from backstep.export import FLOAT32_BOUND_FACTOR, export_c
from backstep.fitting import fit_specimen
from backstep.paper import paper_initial_state, paper_reference
from backstep.simulation import (
    BacksteppingController,
    Schedule,
    SimulationOptions,
    _plant_integrator,
    simulate,
)
from backstep.specimen import paper_case
from backstep.validation import model_plant

pytestmark = pytest.mark.codegen
STRICT = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic"]
FLOAT_STRICT = ["-Wdouble-promotion", "-Wfloat-conversion"]


def _design(rig, specimen, *, ff=False, delay=0, schedule=None):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(
        specimen, (900.0, 1000.0, 1000.0, 1000.0),
        schedule or Schedule((0.3,) * 4, 0.02, "smoothstep", "all"), force_feedback=ff,
        delay_samples=delay)
    return Design(rig=rig, controller=ctrl, reference=paper_reference(rig),
                  initial_state=paper_initial_state(rig))


def _spline(rig):  # type: ignore[no-untyped-def]
    x = np.linspace(0.8e-3, 1.8e-3, 200)
    return fit_specimen(x, paper_case(1, rig).evaluate(x)[0], "spline", segments=4).model


@pytest.fixture(scope="module")
def designs(rig):
    return {
        "polynomial": _design(rig, paper_case(1, rig)),
        "piecewise_linear": _design(rig, paper_case(2, rig)),
        "linear": _design(rig, paper_case(3, rig)),
        "bspline": _design(rig, _spline(rig)),
        "force_feedback": _design(rig, paper_case(1, rig), ff=True),
        "delay_feedback_schedule": _design(
            rig, paper_case(1, rig), delay=1,
            schedule=Schedule((0.8,) * 4, 0.02, "linear", "feedback")),
    }


def _make_check(folder, extra=()):  # type: ignore[no-untyped-def]
    cflags = " ".join(STRICT + list(extra))
    proc = subprocess.run(["make", "-C", str(folder), "check", f"CFLAGS={cflags}"],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "warning" not in proc.stderr
    return proc.stdout


@pytest.mark.parametrize("kind", ["polynomial", "piecewise_linear", "linear", "bspline",
                                  "force_feedback", "delay_feedback_schedule"])
@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_export_builds_strictly_and_passes_its_self_check(designs, kind, precision, tmp_path):
    exp = export_c(designs[kind], tmp_path / "out", precision=precision, prefix="bs",
                   analyse=False)
    assert {"bs_controller.h", "bs_controller.c", "manifest.json", "Makefile",
            "test_bs_controller.c"} <= set(exp.files)
    out = _make_check(tmp_path / "out", FLOAT_STRICT if precision == "float32" else ())
    assert "0 failure(s)" in out
    src = (tmp_path / "out" / "bs_casadi.c").read_text() + (tmp_path / "out" / "bs_controller.c").read_text()
    assert "malloc" not in src and "calloc" not in src
    if precision == "float32":
        assert "double" not in (tmp_path / "out" / "bs_controller.h").read_text()


def test_sanitizers_and_prefix(designs, tmp_path):
    export_c(designs["force_feedback"], tmp_path / "o", precision="float32", prefix="rig7",
             analyse=False)
    proc = subprocess.run(["make", "-C", str(tmp_path / "o"), "sanitize",
                           "CFLAGS=" + " ".join(STRICT + FLOAT_STRICT)],
                          capture_output=True, text=True)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "runtime error" not in proc.stderr and "AddressSanitizer" not in proc.stderr
    assert "rig7_step_measured" in (tmp_path / "o" / "rig7_controller.h").read_text()
    with pytest.raises(ValueError, match="prefix"):
        export_c(designs["polynomial"], tmp_path / "p", prefix="9bad")
    assert not (tmp_path / "p").exists()


def test_manifest_and_static_analysis(designs, tmp_path):
    exp = export_c(designs["polynomial"], tmp_path / "m", precision="float64")
    man = json.loads((tmp_path / "m" / "manifest.json").read_text())
    assert man["design_sha256"] == exp.manifest["design_sha256"]
    assert man["operation_counts"]["law"] > 50
    sa = man["static_analysis"]
    if shutil.which("cppcheck"):
        assert sa["available"] and "by_rule" in sa["cppcheck"]
    else:
        assert not sa["available"]


class _CController:
    """The exported package built as a shared library, driven through ctypes."""

    def __init__(self, folder, prefix, precision):  # type: ignore[no-untyped-def]
        so = folder / "lib.so"
        subprocess.run(["gcc", "-O2", "-shared", "-fPIC", "-o", str(so),
                        str(folder / f"{prefix}_controller.c"), str(folder / f"{prefix}_casadi.c"),
                        "-lm"], check=True)
        self.lib = ctypes.CDLL(str(so))
        self.real = ctypes.c_float if precision == "float32" else ctypes.c_double
        self.np_real = np.float32 if precision == "float32" else np.float64
        self.state = ctypes.create_string_buffer(1 << 16)
        self.p = prefix
        self.u = self.real()

    def init(self) -> None:
        getattr(self.lib, f"{self.p}_init")(self.state)

    def _arr(self, v):  # type: ignore[no-untyped-def]
        a = np.ascontiguousarray(v, dtype=self.np_real)
        return a, a.ctypes.data_as(ctypes.POINTER(self.real))

    def step(self, x, yr, measured=False) -> tuple[int, float]:  # type: ignore[no-untyped-def]
        a, pa = self._arr(x)
        b, pb = self._arr(yr)
        fn = getattr(self.lib, f"{self.p}_step_measured" if measured else f"{self.p}_step")
        rc = fn(self.state, pa, pb, ctypes.byref(self.u))
        return rc, float(self.u.value)


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_c_matches_python_law_at_10000_points(designs, rig, precision, tmp_path):
    d = designs["polynomial"]
    export_c(d, tmp_path / "c", precision=precision, analyse=False)
    c = _CController(tmp_path / "c", "bs", precision)
    law = d.controller.law
    p = rig.parameter_vector()
    rho0 = np.asarray(d.schedule.rho0)
    C = np.asarray(d.gains)
    rng = np.random.default_rng(5)
    ref = d.reference
    ts = rng.uniform(0, 0.1, 10000)
    yrs = ref.evaluate(np.sort(ts))
    worst = 0.0
    import casadi as ca

    xs = ca.SX.sym("x", 4)
    ys = ca.SX.sym("y", 5)
    u_s = law.function(xs, ys, rho0 * C, p)[0]
    grad = ca.Function("g", [xs, ys], [u_s, ca.fabs(ca.jacobian(u_s, xs).T * xs),
                                       ca.fabs(ca.jacobian(u_s, ys).T * ys)])
    for k in range(10000):
        yr = yrs[:, k]
        x = np.array([yr[0] + 2e-5 * rng.standard_normal(), yr[1] + 0.01 * rng.standard_normal(),
                      2e6 * rng.uniform(-1, 1), 0.05 * rng.uniform(-1, 1)])
        c.init()
        rc, u_c = c.step(x, yr)
        u_py, a, b = grad(x, yr)
        u_py = float(np.clip(float(u_py), -10, 10))
        scale = float(np.sum(np.asarray(a)) + np.sum(np.asarray(b))) + abs(u_py)
        assert rc == 0
        err = abs(u_c - u_py) / scale
        worst = max(worst, err)
    bound = FLOAT32_BOUND_FACTOR * 2.0**-24 if precision == "float32" else 1e-12
    assert worst <= bound, worst


@pytest.mark.parametrize("precision", ["float64", "float32"])
def test_c_controller_in_the_python_loop_reproduces_the_simulation(designs, rig, precision,
                                                                   tmp_path):
    d = designs["polynomial"]
    export_c(d, tmp_path / "c", precision=precision, analyse=False)
    c = _CController(tmp_path / "c", "bs", precision)
    c.init()
    plant = model_plant(rig, d.specimen)
    step = _plant_integrator(plant, 1 / rig.limits.sample_rate_Hz, 2)
    n = 1500
    py = simulate(rig, d.controller, d.reference,
                  options=SimulationOptions(duration_s=n / 5000, initial_state=d.initial_state))
    x = np.array(d.initial_state)
    e = np.zeros(n)
    u_c = np.zeros(n)
    for k in range(n):
        y = np.asarray(plant.rhs(x, 0, plant.parameters)[1]).ravel()
        rc, u = c.step(y, py.reference[:, k], measured=True)
        assert rc == 0
        u_c[k] = u
        e[k] = (x[0] - py.reference[0, k]) * rig.sensors.displacement_V_per_m
        x = np.asarray(step(x0=x, u=u, p=plant.parameters)["xf"]).ravel()
    peak_c = np.max(np.abs(e[-833:]))
    tol = 1e-9 if precision == "float64" else 2e-3
    assert peak_c == pytest.approx(py.metrics.steady_state_peak_error_V, rel=tol)
    np.testing.assert_allclose(u_c, py.u_applied, atol=1e-9 if precision == "float64" else 2e-3)


def test_nan_and_inf_never_reach_the_valve(designs, tmp_path):
    export_c(designs["polynomial"], tmp_path / "c", precision="float32", analyse=False)
    c = _CController(tmp_path / "c", "bs", "float32")
    yr = np.array([1.3e-3, 0.09, 0.0, -3e3, 0.0])
    for bad in (np.nan, np.inf, -np.inf):
        for i in range(4):
            y = np.array([1.3e-3, 1e6, 0.01, 200.0])
            y[i] = bad
            c.init()
            rc, u = c.step(y, yr, measured=True)
            assert rc == -1 and u == 0.0
        c.init()
        rc, u = c.step(np.array([1.3e-3, 0.1, 1e6, 0.01]), np.r_[yr[:4], bad])
        assert rc == -1 and u == 0.0
    # A finite but absurd state saturates, it does not fault.
    c.init()
    rc, u = c.step(np.array([1.0, 0.0, 0.0, 0.0]), yr)
    assert rc == 0 and abs(u) == pytest.approx(10.0)
