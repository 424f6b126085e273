"""The tuning rollout with its sensitivities: values against the simulator, gradients
against central differences, the KS bound against the exact per-sample maximum."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backstep.controller import BacksteppingController, Schedule
from backstep.models import DesignModel, design_plant
from backstep.paper import paper_initial_state, paper_reference
from backstep.simulation import SimulationOptions, simulate
from tuning.sensitivity import ThetaMap, rollout_for

N = 600  # 0.12 s: a start-up and three periods of the 30 Hz test
KW = {"u_lim": 10.0, "rho_ks": 200.0, "volts_per_m": 1000.0}


def _setup(rig, ctrl):  # type: ignore[no-untyped-def]
    st = ctrl.structure
    plant = design_plant(rig, ctrl.specimen, ctrl.model)
    tmap = ThetaMap(st.n_gains, True, tuple(ctrl.schedule_vector()))
    yr = paper_reference(rig).evaluate(np.arange(N) / rig.limits.sample_rate_Hz)
    xp0 = plant.initial_state(np.array(paper_initial_state(rig)))
    y0 = np.asarray(plant.rhs(xp0, 0, plant.parameters)[1]).ravel()
    z0 = np.r_[xp0, st.initial_state(y0, yr[:, 0])]
    return plant, tmap, yr, z0


@pytest.fixture(scope="module", params=["paper", "rich"])
def case(request, rig, case1):  # type: ignore[no-untyped-def]
    if request.param == "paper":
        ctrl = BacksteppingController(case1)
    else:
        ctrl = BacksteppingController(case1, model=DesignModel.parse("orifice+leakage+friction"),
                                      integral=True, estimator="spool")
    plant, tmap, yr, z0 = _setup(rig, ctrl)
    roll = rollout_for(plant, ctrl.structure, rig, tmap, store=True)
    ng = ctrl.structure.n_gains
    theta = np.r_[np.log(np.asarray(ctrl.gains) / 1000.0), [0.4] * ng, 1.5]
    return ctrl, plant, tmap, yr, z0, roll, theta


def test_objective_and_trajectory_equal_the_simulator(rig, case):  # type: ignore[no-untyped-def]
    ctrl, plant, tmap, yr, z0, roll, theta = case
    w = np.linspace(0.5, 2.0, N) / N
    v = roll(theta, z0, yr, np.zeros((plant.n_sensors, N)), w, ctrl.parameters(rig), **KW)
    C, sched = tmap.numeric(theta)
    ng = ctrl.structure.n_gains
    sim_ctrl = ctrl.with_gains(C, Schedule(tuple(sched[:ng]), float(sched[ng]), "smoothstep"))
    res = simulate(rig, sim_ctrl, paper_reference(rig), plant=plant, options=SimulationOptions(
        duration_s=N / rig.limits.sample_rate_Hz, initial_state=paper_initial_state(rig)))
    # The same arithmetic in the same order: equal to rounding.
    assert v.J == pytest.approx(float(np.sum(w * res.error_V**2)), rel=1e-10)
    np.testing.assert_allclose(v.z[:plant.n_states], res.x, rtol=1e-10, atol=1e-14)
    np.testing.assert_allclose(v.u, res.u_cmd, rtol=1e-10, atol=1e-12)
    # KS bounds the largest (u/u_lim)^2 from above, by at most ln(N)/rho.
    s_max = float(np.max((res.u_cmd / 10.0) ** 2))
    assert s_max <= v.ks <= s_max + math.log(N) / 200.0 + 1e-12


def test_gradients_match_central_differences(rig, case):  # type: ignore[no-untyped-def]
    ctrl, plant, tmap, yr, z0, roll, theta = case
    rng = np.random.default_rng(1)
    noise = plant.sensor_noise[:, None] * rng.standard_normal((plant.n_sensors, N))
    w = np.ones(N) / N

    def run(th):  # type: ignore[no-untyped-def]
        return roll(th, z0, yr, noise, w, ctrl.parameters(rig), **KW)

    v = run(theta)
    for i in range(theta.size):
        h = 1e-6
        e = np.zeros_like(theta)
        e[i] = h
        vp, vm = run(theta + e), run(theta - e)
        scale_J = np.abs(v.grad_J).max()
        scale_k = np.abs(v.grad_ks).max()
        assert v.grad_J[i] == pytest.approx((vp.J - vm.J) / (2 * h), rel=1e-5,
                                            abs=1e-7 * scale_J)
        assert v.grad_ks[i] == pytest.approx((vp.ks - vm.ks) / (2 * h), rel=1e-5,
                                             abs=1e-7 * scale_k)


def test_a_diverging_rollout_is_non_finite_not_an_error(rig, case):  # type: ignore[no-untyped-def]
    ctrl, plant, tmap, yr, z0, roll, theta = case
    wild = theta.copy()
    wild[:ctrl.structure.n_gains] = math.log(20.0)  # 20,000 1/s: far beyond the sampled loop
    v = roll(wild, z0, yr, np.zeros((plant.n_sensors, N)), np.ones(N) / N,
             ctrl.parameters(rig), **KW)
    assert not v.finite


def test_a_fixed_schedule_carries_the_gain_directions_only(rig, case):  # type: ignore[no-untyped-def]
    """Without a tuned schedule (the margin loops) the rollout carries n_gains directions;
    the schedule's derivatives are zero and the gains' match central differences."""
    ctrl, plant, _, yr, z0, _, theta = case
    ng = ctrl.structure.n_gains
    fixed = ThetaMap(ng, False, tuple([1.0] * ng + [0.0, 0.0]))
    assert fixed.n_directions == ng and fixed.n_theta == 2 * ng + 1
    roll = rollout_for(plant, ctrl.structure, rig, fixed, store=True)
    assert roll.step.size2_in("S") == ng
    w = np.ones(N) / N

    def run(th):  # type: ignore[no-untyped-def]
        return roll(th, z0, yr, np.zeros((plant.n_sensors, N)), w, ctrl.parameters(rig), **KW)

    v = run(theta)
    assert v.grad_J.shape == v.grad_ks.shape == (2 * ng + 1,)
    assert v.S is not None and v.S.shape == (roll.nz, 2 * ng + 1, N)
    assert not np.any(v.grad_J[ng:]) and not np.any(v.grad_ks[ng:]) and not np.any(v.S[:, ng:])
    for i in range(ng):
        h = 1e-6
        e = np.zeros_like(theta)
        e[i] = h
        vp, vm = run(theta + e), run(theta - e)
        assert v.grad_J[i] == pytest.approx((vp.J - vm.J) / (2 * h), rel=1e-5,
                                            abs=1e-7 * np.abs(v.grad_J).max())
        np.testing.assert_allclose(v.S[:, i, -1], (vp.z[:, -1] - vm.z[:, -1]) / (2 * h),
                                   rtol=1e-4, atol=1e-6 * np.abs(v.S[:, i, -1]).max())


@pytest.mark.codegen
@pytest.mark.parametrize("gradient", [True, False])
def test_the_c_loop_gives_the_bits_of_the_chunked_mapaccum(rig, case, monkeypatch, gradient
                                                          ):  # type: ignore[no-untyped-def]
    """The rollout's step looped in C (the default) and the chunks' mapaccum (the path
    without it) are the same arithmetic: every output equal to the bit, stored states and
    sensitivities included, for a length that is not a whole number of chunks."""
    import tuning.sensitivity as sens

    ctrl, plant, tmap, yr, z0, loop, theta = case
    if not gradient:
        loop = rollout_for(plant, ctrl.structure, rig, tmap, store=True, gradient=False)
    monkeypatch.setattr(sens, "compiled_loop", lambda *a, **k: None)
    chunked = rollout_for(plant, ctrl.structure, rig, tmap, store=True, gradient=gradient)
    assert loop._loop is not None and chunked._loop is None
    rng = np.random.default_rng(2)
    n = N - 37
    noise = plant.sensor_noise[:, None] * rng.standard_normal((plant.n_sensors, n))
    args = (theta, z0, yr[:, :n], noise, np.ones(n) / n, ctrl.parameters(rig))
    a, b = loop(*args, **KW), chunked(*args, **KW)
    assert a.J == b.J and a.ks == b.ks
    for x, y in ((a.grad_J, b.grad_J), (a.grad_ks, b.grad_ks), (a.z, b.z), (a.S, b.S),
                 (a.u, b.u)):
        assert np.array_equal(x, y)
