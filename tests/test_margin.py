"""The NLP's stability-margin constraint: its gradient against central differences, and
the Frobenius bound against the spectral radius it stands in for."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.law import reference_state
from backstep.models import DesignModel, design_plant
from backstep.paper import paper_reference
from backstep.stability import floquet_margin, state_scale
from tuning.margin import margin_value
from tuning.sensitivity import ThetaMap, rollout_for

N = 1250


@pytest.fixture(scope="module")
def loop(rig, case1):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, model=DesignModel.parse("orifice+leakage+friction"),
                                  integral=True, estimator="spool")
    margin = dataclasses.replace(ctrl, delay_samples=1)  # the margin loop: one more sample
    st = margin.structure
    plant = design_plant(rig, ctrl.specimen, ctrl.model)
    tmap = ThetaMap(st.n_gains, False, tuple([1.0] * st.n_gains + [0.0, 0.0]))
    ref = paper_reference(rig)
    yr = ref.evaluate(np.arange(N) / rig.limits.sample_rate_Hz)
    xr, _ = reference_state(ctrl.law, yr[:, :1], ctrl.parameters(rig))
    xp0 = plant.initial_state(xr[1:, 0])
    y0 = np.asarray(plant.rhs(xp0, 0, plant.parameters)[1]).ravel()
    z0 = np.r_[xp0, st.initial_state(y0, yr[:, 0])]
    roll = rollout_for(plant, st, rig, tmap, store=True)
    window = np.arange(N - 834, N)
    theta = np.r_[np.log(np.asarray(ctrl.gains) / 1000.0), [1.0] * st.n_gains, 1.0]

    def value(th: np.ndarray, gradient: bool = True):  # type: ignore[no-untyped-def]
        v = roll(th, z0, yr, np.zeros((plant.n_sensors, N)), np.ones(N) / N,
                 ctrl.parameters(rig), gamma=1.25, u_lim=10.0, rho_ks=200.0, volts_per_m=1e3)
        return margin_value(plant, st, rig, tmap, th, 1.25, ctrl.parameters(rig), v.z,
                            v.S if gradient else None, yr, window, state_scale(plant, margin))

    return ctrl, margin, plant, ref, theta, value


@pytest.mark.slow  # central differences over the margin loop
def test_bound_gradient_matches_central_differences(loop):  # type: ignore[no-untyped-def]
    ctrl, _, _, _, theta, value = loop
    m = value(theta)
    ng = ctrl.structure.n_gains
    for i in range(ng):  # the schedule entries do not enter the margin loop (checked below)
        h = 1e-5
        e = np.zeros_like(theta)
        e[i] = h
        fd = (value(theta + e, False).log_bound - value(theta - e, False).log_bound) / (2 * h)
        assert m.grad_log_bound[i] == pytest.approx(fd, rel=1e-5)
    np.testing.assert_allclose(m.grad_log_bound[ng:], 0.0, atol=1e-12)


def test_the_bound_lies_above_the_spectral_radius_and_matches_stability(rig, loop
                                                                        ):  # type: ignore[no-untyped-def]
    ctrl, _, plant, ref, theta, value = loop
    m = value(theta, False)
    assert m.log_bound >= m.log_radius
    # The same margin as backstep.stability computes it (its own simulation and Jacobians):
    # equal to the window's one-sample offset (833 vs 834 samples) in decay rate terms.
    fm = floquet_margin(rig, ctrl, ref, plant, gain_scale=1.25, extra_delay=1, duration_s=N / 5000)
    assert m.decay_rate_per_s == pytest.approx(fm.decay_rate_per_s, rel=0.01)
    assert m.guaranteed_decay_rate_per_s <= m.decay_rate_per_s
    assert math.isfinite(m.guaranteed_decay_rate_per_s)


@pytest.mark.codegen
def test_the_c_loops_give_the_bits_of_the_window_functions(loop, monkeypatch
                                                          ):  # type: ignore[no-untyped-def]
    """The two sweeps' steps looped in C (the default) and the window's mapaccum functions
    (the path without them): the same radius, bound and gradient, to the bit."""
    import tuning.margin as tm

    _, _, _, _, theta, value = loop
    a = value(theta)
    monkeypatch.setattr(tm, "compiled_loop", lambda *args, **kw: None)
    b = value(theta)
    assert (a.log_radius, a.log_bound) == (b.log_radius, b.log_bound)
    assert np.array_equal(a.grad_log_bound, b.grad_log_bound)
    assert np.isfinite(a.grad_log_bound).all() and np.any(a.grad_log_bound)
