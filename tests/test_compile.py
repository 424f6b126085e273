"""The compile cache: same results as the VM, one library per source, reused."""

from __future__ import annotations

import casadi as ca
import numpy as np

from backstep.compile import cache_dir, compiled, compiled_map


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
