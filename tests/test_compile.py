"""The compile cache: same results as the VM, one library per source, reused."""

from __future__ import annotations

import subprocess
import sys

import casadi as ca
import numpy as np
import pytest

import backstep.compile
from backstep.compile import (
    cache_dir,
    compile_many,
    compiled,
    compiled_loop,
    compiled_map,
    content_key,
    is_loop_compiled,
)


def test_compiled_function_matches_vm_and_is_cached(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    x = ca.SX.sym("x", 2)
    f = ca.Function("cache_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 3)])
    g = compiled(f)
    v = np.array([0.3, -1.2])
    np.testing.assert_allclose(np.asarray(g(v)).ravel(), np.asarray(f(v)).ravel(), rtol=1e-15)
    libs = list(cache_dir().glob("cache_probe_*.so"))
    assert len(libs) == 1
    assert compiled(f) is g  # same Function object: the loaded library is reused
    f2 = ca.Function("cache_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 3)])
    compiled(f2)  # same source: no second library
    assert list(cache_dir().glob("cache_probe_*.so")) == libs
    m = compiled_map(f, 5)
    V = np.random.default_rng(0).standard_normal((2, 5))
    np.testing.assert_allclose(np.asarray(m(V)), np.asarray(f(V)), rtol=1e-15)


def _probe_step() -> ca.Function:
    """x+ = A x + b u + c (carried x, per-sample u, constant c); also y = x0 * u."""
    x = ca.SX.sym("x", 2)
    u = ca.SX.sym("u")
    c = ca.SX.sym("c", 2)
    A = ca.DM([[0.9, 0.1], [-0.2, 0.95]])
    xn = ca.mtimes(A, x) + ca.vertcat(0.0, 1.0) * u + c
    return ca.Function("loop_probe", [x, u, c], [xn, x[0] * u], ["x", "u", "c"], ["xn", "y"])


def test_compiled_loop_matches_mapaccum_and_checks_its_arrays(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    step = _probe_step()
    loop = compiled_loop(step, 1, 1)
    assert loop is not None and compiled_loop(step, 1, 1) is loop  # cached
    n = 7
    x0 = np.array([0.5, -0.25])
    U = np.asfortranarray(np.random.default_rng(1).standard_normal((1, n)))
    c = np.array([0.01, -0.02])
    X = np.zeros((2, n), order="F")
    Y = np.zeros((1, n), order="F")
    loop([x0, U, c], [X, Y], n)
    acc = step.mapaccum("acc", n, 1)
    Xr, Yr = acc(x0, U, ca.repmat(c, 1, n))
    np.testing.assert_allclose(X, np.asarray(Xr), rtol=1e-15, atol=1e-15)
    np.testing.assert_allclose(Y, np.asarray(Yr), rtol=1e-15, atol=1e-15)
    # A run over the first columns of Fortran arrays (as simulate's chunks) is in place.
    X2 = np.zeros((2, n), order="F")
    loop([x0, U[:, :3], c], [X2[:, :3], np.zeros((1, 3), order="F")], 3)
    np.testing.assert_allclose(X2[:, :3], X[:, :3], rtol=1e-15)
    assert not X2[:, 3:].any()
    with pytest.raises(ValueError, match="column-major"):
        loop([x0, U, c], [np.zeros((2, n)), Y], n)  # C-ordered output
    with pytest.raises(TypeError, match="float64"):
        loop([x0.astype(np.float32), U, c], [X, Y], n)
    with pytest.raises(ValueError, match="loop_probe x"):
        loop([np.zeros(3), U, c], [X, Y], n)
    with pytest.raises(ValueError, match="at least one sample"):
        loop([x0, U, c], [X, Y], 0)


def test_compiled_loop_rejects_a_step_it_cannot_carry():
    x = ca.SX.sym("x", 2)
    f = ca.Function("bad_carry", [x], [x[0]])
    with pytest.raises(ValueError, match="differ in size"):
        compiled_loop(f, 1, 0)
    with pytest.raises(ValueError, match="do not fit"):
        compiled_loop(f, 2, 0)


_KEY_PROBE = """
import casadi as ca
from backstep.compile import content_key
x = ca.SX.sym("x", 2)
f = ca.Function("cache_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1], x[0] ** 3)])
print(content_key(f, ("-O2",)))
"""


def _probe(expr_scale: float = 1.0) -> ca.Function:
    x = ca.SX.sym("x", 2)
    return ca.Function("cache_probe", [x], [ca.vertcat(ca.sin(x[0]) * x[1] * expr_scale,
                                                       x[0] ** 3)])


def test_the_cache_key_is_the_content_and_stable_across_processes():
    key = content_key(_probe(), ("-O2",))
    assert key is not None and len(key) == 20
    assert content_key(_probe(), ("-O2",)) == key  # another object, the same graph
    out = subprocess.run([sys.executable, "-c", _KEY_PROBE], capture_output=True, text=True,
                         check=True).stdout.split()
    assert out == [key]  # a fresh process computes the same key
    assert content_key(_probe(2.0), ("-O2",)) != key  # another graph
    assert content_key(_probe(), ("-O1",)) != key  # other flags
    assert content_key(_probe(), ("-O2",), "loop") != key


def test_a_cached_library_loads_without_generating_c(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    f = _probe(3.0)
    g = compiled(f)
    step = _probe_step()
    compiled_loop(step, 1, 1)
    h = _probe(5.0)
    compile_many([h], [(f, 4)])
    # A fresh process: nothing loaded; every library is in the cache, none is generated.
    monkeypatch.setattr(backstep.compile, "_LOADED", {})
    monkeypatch.setattr(backstep.compile, "_LOOPS", {})

    def no_codegen(*_a, **_k):  # type: ignore[no-untyped-def]
        raise AssertionError("generated C for a cached library")

    monkeypatch.setattr(ca, "CodeGenerator", no_codegen)
    g2 = compiled(_probe(3.0))
    v = np.array([0.3, -1.2])
    np.testing.assert_allclose(np.asarray(g2(v)), np.asarray(g(v)), rtol=1e-15)
    assert compiled_loop(_probe_step(), 1, 1) is not None
    compile_many([_probe(5.0)], [(_probe(3.0), 4)])
    with pytest.raises(AssertionError, match="generated C"):
        compiled(_probe(7.0))  # not in the cache: generated


def test_compile_many_builds_one_library_per_distinct_graph(tmp_path, monkeypatch, gcc_builds):
    """Two Function objects with the same graph (e.g. the plants of two scenarios that
    differ only in numbers) share one build; both load and evaluate."""
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    built = gcc_builds
    f, g, h = _probe(11.0), _probe(11.0), _probe(12.0)
    assert f is not g and content_key(f, ("-O1",)) == content_key(g, ("-O1",))
    compile_many([f, g, h], flags=("-O1",))
    assert len(built) == 2  # f and g once, h once
    v = np.array([0.3, -1.2])
    for fn in (f, g, h):
        np.testing.assert_allclose(np.asarray(compiled(fn, flags=("-O1",))(v)),
                                   np.asarray(fn(v)), rtol=1e-15)


def test_compile_many_builds_loops_beside_functions(tmp_path, monkeypatch, gcc_builds):
    """Loops asked of compile_many are built in the same batch (a graph seen twice once)
    and then found by compiled_loop without another build; the loop runs in several
    threads at once (the tuning's terms), each call with its own arrays."""
    import concurrent.futures

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    monkeypatch.setattr(backstep.compile, "_LOOPS", {})
    built = gcc_builds
    step, twin, f = _probe_step(), _probe_step(), _probe(13.0)
    assert not is_loop_compiled(step, 1, 1, ("-O1",))
    compile_many([f], flags=("-O1",), loops=[(step, 1, 1), (twin, 1, 1)])
    assert sorted(built) == sorted(["loop_probe_loop", f.name()])
    assert is_loop_compiled(step, 1, 1, ("-O1",)) and is_loop_compiled(twin, 1, 1, ("-O1",))
    loop = compiled_loop(step, 1, 1, flags=("-O1",))
    assert loop is not None and len(built) == 2
    n = 400
    rng = np.random.default_rng(4)
    inputs = [np.asfortranarray(rng.standard_normal((1, n))) for _ in range(8)]
    x0, c = np.array([0.5, -0.25]), np.array([0.01, -0.02])

    def run(U):  # type: ignore[no-untyped-def]
        X, Y = np.zeros((2, n), order="F"), np.zeros((1, n), order="F")
        loop([x0, U, c], [X, Y], n)
        return X

    alone = [run(U) for U in inputs]
    with concurrent.futures.ThreadPoolExecutor(4) as pool:
        together = list(pool.map(run, inputs * 4))
    for k, X in enumerate(together):
        assert np.array_equal(X, alone[k % len(inputs)])
