"""The controller object: sizes and names from the structure, validation, the spool
estimate, integral action with anti-windup, the delay FIFO, the full-state step."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backstep.controller import (
    DEFAULT_C0,
    PAPER_GAINS,
    BacksteppingController,
    PIDController,
    Schedule,
)
from backstep.models import DesignModel
from backstep.paper import paper_initial_state, paper_reference
from backstep.simulation import SimulationOptions, simulate
from backstep.validation import ValidationSpecimen, validation_plant


def test_sizes_and_names_come_from_the_structure(case1):
    c = BacksteppingController(case1, integral=True, estimator="spool", delay_samples=2,
                               model=DesignModel.parse("orifice+friction"))
    st = c.structure
    assert c.gains == (DEFAULT_C0, *PAPER_GAINS) and st.gain_names[0] == "C0"
    assert st.state_names == ("x1_hat", "x2_hat", "P_prev", "F_prev", "x4_hat", "xi",
                              "u_hist1", "u_hist2", "u_applied")
    assert st.parameter_names[-2:] == ("supply_pressure_Pa", "coulomb_friction_N")
    assert c.law.n == 5 and st.step_function.__self__ is st  # bound: built from the structure
    assert c.schedule.rho0 == (1.0,) * 5  # an inactive schedule follows the gain count
    assert c.with_gains((1.0,) * 5).structure == st  # re-tuning does not rebuild anything
    assert hash(st) == hash(dataclasses.replace(c, gains=(2.0,) * 5).structure)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"gains": (1.0, 2.0)}, "gains: expected 4 positive numbers C1, C2, C3, C4"),
    ({"gains": (1.0,) * 4, "integral": True}, "expected 5 positive numbers C0"),
    ({"schedule": Schedule((0.2, 0.5), 0.01)}, "schedule.rho0: expected 4 entries"),
    ({"estimator": "kalman"}, "estimator: expected one of"),
    ({"delay_samples": 3}, "delay_samples must be an integer 0..2"),
    ({"spool_gain": 2.0}, "spool_gain must be in"),
    ({"observer_bandwidth_Hz": -1.0}, "observer_bandwidth_Hz"),
])
def test_bad_values_name_the_field(case1, kwargs, match):
    with pytest.raises(ValueError, match=match):
        BacksteppingController(case1, **kwargs)


def test_bad_types_are_type_errors(case1):
    with pytest.raises(TypeError, match="specimen: expected a SpecimenModel"):
        BacksteppingController("case1")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="integral: expected True or False"):
        BacksteppingController(case1, integral=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PIDController.kp_V_per_m"):
        PIDController(kp_V_per_m=-1.0)


def test_a_uniform_schedule_resizes_a_mixed_one_does_not():
    assert Schedule((0.3,) * 4, 0.02).resized(5).rho0 == (0.3,) * 5
    with pytest.raises(ValueError, match="5 gains"):
        Schedule((0.3, 0.4, 0.3, 0.3), 0.02).resized(5)
    assert Schedule((0.3,) * 4, 0.02).describe().startswith("rho0 0.3 -> 1 over 20 ms")


def test_the_spool_estimate_removes_most_of_the_lvdt_noise(rig, case1):
    opts = SimulationOptions(duration_s=0.3, noise=True, initial_state=paper_initial_state(rig))
    ref = paper_reference(rig)
    res = simulate(rig, BacksteppingController(case1, estimator="spool"), ref, options=opts)
    names = BacksteppingController(case1, estimator="spool").structure.state_names
    assert res.controller_state is not None
    late = np.nonzero(res.t > 0.05)[0][:-1]
    # The controller state before sample k+1 holds the estimate made at sample k.
    est = res.controller_state[names.index("x4_hat"), late + 1]
    raw = res.measured[2, late]  # type: ignore[index]
    true = res.x[3, late]
    # Gain 0.02: the LVDT noise passes with sqrt(0.02/1.98) = 0.1 of its size.
    assert np.std(est - true) < 0.2 * np.std(raw - true)


def test_integral_action_removes_a_static_offset(rig, case1):
    # A constant error in the valve (a null bias of 0.1 % of full opening, as a command
    # offset): without integral action it leaves an offset, with it the offset goes.
    ref = paper_reference(rig)
    x0 = paper_initial_state(rig)
    n = 2500
    bias = np.full(n, 0.001 / rig.valve.amplifier_gain_per_V)
    offsets = {}
    for integral in (False, True):
        ctrl = BacksteppingController(case1, integral=integral)
        res = simulate(rig, ctrl, ref, options=SimulationOptions(duration_s=0.5, initial_state=x0),
                       input_offset=bias)
        offsets[integral] = abs(res.metrics.static_offset_V)
    assert offsets[False] > 0.005 and offsets[True] < 0.05 * offsets[False]


def test_anti_windup_holds_the_integral_while_saturated(rig, case1):
    tight = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=0.6))
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=0.3, initial_state=(0.5e-3, 0.0, 0.0, 0.0),
                             check_feasibility=False)
    runs = {}
    for aw in (True, False):
        ctrl = BacksteppingController(case1, integral=True, anti_windup=aw, gains=(1000.0,) * 5)
        res = simulate(tight, ctrl, ref, options=opts)
        xi = res.controller_state[ctrl.structure.state_names.index("xi")]  # type: ignore[index]
        runs[aw] = (res, xi)
    res, xi = runs[True]
    saturated = np.nonzero(np.abs(res.u_cmd[:-1]) > 0.6)[0]
    held = saturated[xi[saturated + 1] == xi[saturated]]
    assert saturated.size > 10 and held.size > 0.5 * saturated.size
    free = runs[False]
    free_sat = np.nonzero(np.abs(free[0].u_cmd[:-1]) > 0.6)[0]
    assert np.all(free[1][free_sat + 1] != free[1][free_sat])  # without it xi integrates on
    assert np.max(np.abs(free[1])) > 1.5 * np.max(np.abs(xi))


@pytest.mark.parametrize("d", [1, 2])
def test_the_delay_fifo_applies_the_command_d_samples_late(rig, case1, d):
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=0.02, initial_state=paper_initial_state(rig))
    res = simulate(rig, BacksteppingController(case1, delay_samples=d), ref, options=opts)
    sat = np.clip(res.u_cmd, -rig.limits.u_max_V, rig.limits.u_max_V)
    np.testing.assert_array_equal(res.u_applied[:d], 0.0)
    np.testing.assert_allclose(res.u_applied[d:], sat[:-d], rtol=1e-12)


def test_full_state_step_is_the_law_on_the_true_state(rig, case1):
    c = BacksteppingController(case1, model=DesignModel.parse("orifice+leakage"), integral=True,
                               estimator="spool")
    st = c.structure
    full = st.full_state_step_function(rig)
    x = np.array([1.2e-3, 0.05, 2e6, 0.05])
    yr = paper_reference(rig).evaluate(np.array([0.003]))[:, 0]
    xc = st.initial_state(np.array([x[0], x[2], x[3], 200.0]), yr)
    xc[st.state_names.index("xi")] = 2e-6
    _, u_cmd, _ = full(xc, x, yr, np.ones(5), c.gain_vector(), c.parameters(rig))
    u_law = c.law.control(np.r_[2e-6, x], yr, c.gain_vector(), c.parameters(rig))
    assert float(u_cmd) == pytest.approx(u_law, rel=1e-12)


def test_every_structure_tracks_on_the_validation_plant(rig, case1):
    # A smoke test that can fail: every model, integral on/off, both estimators stay
    # stable and track within 0.1 V on the two-chamber plant with the paper's gains.
    vp = validation_plant(rig, ValidationSpecimen(backbone=case1))
    ref = paper_reference(rig)
    for model in ("paper", "orifice", "orifice+leakage+friction"):
        for integral in (False, True):
            for est in ("observer", "spool"):
                c = BacksteppingController(case1, model=DesignModel.parse(model),
                                           integral=integral, estimator=est)
                res = simulate(rig, c, ref, plant=vp, options=SimulationOptions(
                    duration_s=0.3, noise=True, quantise=True,
                    initial_state=paper_initial_state(rig)))
                assert res.metrics.steady_state_peak_error_V < 0.1, (model, integral, est)
