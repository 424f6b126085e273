"""tuning.problem: the NLP's typed terms, theta's encoding, starts that diverge, scenario plants."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.models import DesignModel
from backstep.paper import PAPER_SCHEDULE
from tuning import tune
from tuning.options import MarginOptions, TuningOptions
from tuning.problem import TermSpec, build_problem, margin_delay, scenario_plant
from tuning.scenarios import NOMINAL, Scenario


def test_scenario_plants_apply_parameters_by_name(rig, case1):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, model=DesignModel.parse("orifice+friction"))
    sc = Scenario("x", {"supply_pressure_Pa": 0.5, "coulomb_friction_N": 2.0,
                        "leakage_m3_per_s_Pa": 3.0})  # leakage: not in this model, ignored
    plant = scenario_plant(rig, ctrl, sc)
    names = plant.parameter_names
    assert plant.parameters[names.index("supply_pressure_Pa")] == 0.5 * rig.supply_pressure_Pa
    assert plant.parameters[names.index("coulomb_friction_N")] == 10.0
    assert "leakage_m3_per_s_Pa" not in names


def test_a_scenario_s_plant_is_the_same_object_every_time(rig, case1):  # type: ignore[no-untyped-def]
    """So the compiled rollouts keyed by it are reused by the next tune (the second-order
    valve's plant too)."""
    ctrl = BacksteppingController(case1, model=DesignModel.parse("orifice+friction"))
    for sc in (Scenario("valve", valve_damping_ratio=0.7),
               Scenario("p", {"supply_pressure_Pa": 0.5}, specimen_scale=1.15)):
        assert scenario_plant(rig, ctrl, sc) is scenario_plant(rig, ctrl, sc)
    a = scenario_plant(rig, ctrl, Scenario("valve", valve_damping_ratio=0.7))
    b = scenario_plant(rig, ctrl, Scenario("valve", valve_damping_ratio=0.5))
    assert a is not b and a.n_states == 5


@pytest.mark.slow
def test_a_fixed_schedule_is_the_controller_s_own(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    sched = dataclasses.replace(PAPER_SCHEDULE, applies_to="all", duration_s=0.025)
    ctrl = BacksteppingController(case1, schedule=sched)
    prob = build_problem(rig, ctrl, ref, TuningOptions(duration_s=0.1, scenarios=NOMINAL,
                                                       tune_schedule=False), initial_state=x0)
    _, decoded = prob.decode(prob.theta0)
    assert decoded == sched.resized(4)


@pytest.mark.slow
def test_a_diverging_start_is_lowered_and_diverging_points_are_nan(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, gains=(4000.0,) * 4)
    opts = TuningOptions(duration_s=0.15, scenarios=NOMINAL)
    prob = build_problem(rig, ctrl, ref, opts, initial_state=x0)
    assert np.all(1000 * np.exp(prob.theta0[:4]) < 4000.0)  # lowered until finite
    wild = prob.theta0.copy()
    wild[:4] = math.log(30.0)  # 30,000 1/s: the rollouts blow up
    ev = prob.evaluate(wild)
    assert not (np.isfinite(ev.f) and np.all(np.isfinite(ev.g)))
    res = tune(rig, ctrl, ref, opts, initial_state=x0)
    assert res.solver in ("slsqp", "ipopt") and all(v["meets"] for v in res.margin.values())


def test_theta_encodes_gains_and_schedule_and_decodes_back(rig, case1):  # type: ignore[no-untyped-def]
    from backstep.controller import Schedule
    from tuning.sensitivity import ThetaMap

    tmap = ThetaMap(4, True, (1.0,) * 6)
    sched = Schedule((0.3, 0.4, 0.5, 0.6), 0.025, "smoothstep", "all")
    theta = tmap.encode((200.0, 900.0, 1100.0, 3000.0), sched)
    C, s = tmap.numeric(theta)
    np.testing.assert_allclose(C, (200.0, 900.0, 1100.0, 3000.0), rtol=1e-14)
    np.testing.assert_allclose(s, (0.3, 0.4, 0.5, 0.6, 0.025, 1.0), rtol=1e-14)
    # An inactive schedule is rho0 = 1 (the gains unreduced).
    assert list(tmap.encode((1e3,) * 4, Schedule((1.0,) * 4))[4:8]) == [1.0] * 4


@pytest.mark.slow
def test_the_problem_s_terms_are_typed_and_encode_inverts_decode(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1)
    prob = build_problem(rig, ctrl, ref, TuningOptions(duration_s=0.15, scenarios=NOMINAL),
                         initial_state=x0)
    kinds = {t.spec.kind: t for t in prob.terms}
    assert set(kinds) == {"scenario", "margin", "startup"} and len(prob.terms) == 3
    assert all(isinstance(t.spec, TermSpec) for t in prob.terms)
    scen, margin, start = kinds["scenario"], kinds["margin"], kinds["startup"]
    assert scen.spec.weight == 1.0 and scen.spec.gamma == 1.0 and not scen.margin
    assert margin.margin and margin.spec.weight == 0.0 and margin.spec.gamma == 1.25
    assert margin.spec.controller.delay_samples == margin_delay(ctrl, NOMINAL[0], MarginOptions())
    assert start.label.startswith("margin start-up:") and start.n < prob.n_samples
    with pytest.raises(dataclasses.FrozenInstanceError):
        scen.spec.weight = 2.0  # type: ignore[misc]
    theta = prob.theta0 + 0.01
    gains, sched = prob.decode(theta)
    np.testing.assert_allclose(prob.encode(gains, sched), theta, rtol=1e-12)


@pytest.mark.slow
def test_terms_in_threads_give_the_same_bits_as_in_one(rig, case1, ref, x0, monkeypatch
                                                       ):  # type: ignore[no-untyped-def]
    """The robust problem's terms run in threads; the sums keep their order, so the
    evaluation (values and gradients, and the value-only pass) does not depend on it."""
    ctrl = BacksteppingController(case1)
    prob = build_problem(rig, ctrl, ref, TuningOptions(duration_s=0.15), initial_state=x0)
    assert len(prob.terms) > 2
    theta = prob.theta0 + 0.01
    out = {}
    for n in ("1", "3"):
        monkeypatch.setenv("BACKSTEP_TUNING_THREADS", n)
        prob._cache = None
        ev = prob.evaluate(theta)
        out[n] = (ev.f, ev.grad_f, ev.g, ev.jac_g, prob.value(theta))
    for a, b in zip(out["1"][:4], out["3"][:4], strict=True):
        np.testing.assert_array_equal(a, b)
    assert out["1"][4][0] == out["3"][4][0]
    np.testing.assert_array_equal(out["1"][4][1], out["3"][4][1])


def test_a_bad_thread_count_is_named(monkeypatch):  # type: ignore[no-untyped-def]
    from tuning.problem import tuning_threads

    monkeypatch.setenv("BACKSTEP_TUNING_THREADS", "two")
    with pytest.raises(ValueError, match="BACKSTEP_TUNING_THREADS"):
        tuning_threads()
    monkeypatch.setenv("BACKSTEP_TUNING_THREADS", "2")
    assert tuning_threads() == 2


def test_the_limit_constraint_is_linear_within_the_limit_and_logarithmic_beyond():
    from tuning.problem import _limit

    assert _limit(0.5, 2.0) == (0.25 - 1.0, 0.5)
    assert _limit(8.0, 2.0) == (math.log(4.0), 1.0 / 8.0)
    # the two forms meet at the limit with the same value and slope
    h = 1e-7
    below, above = _limit(2.0 - h, 2.0), _limit(2.0 + h, 2.0)
    assert below[0] == pytest.approx(-h / 2, rel=1e-6) and above[0] == pytest.approx(h / 2, rel=1e-6)
    assert below[1] == 0.5 and above[1] == pytest.approx(0.5, rel=1e-6)
    assert _limit(1e20, 1.0)[0] == pytest.approx(46.05, rel=1e-3)  # a runaway: finite, O(10)
    assert math.isnan(_limit(math.nan, 1.0)[0])


@pytest.mark.slow
def test_the_limit_constraints_have_exact_gradients(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    """g from KS (scenarios, start-ups: bound u_margin^2; margin loops: 1), the value-only
    pass gives the same g, the Jacobian against central differences: within the limit, and
    beyond it (u_margin 0.15: the paper law's 0.3-0.4 V over it)."""
    from tuning.problem import _limit

    for u_margin, beyond in ((0.98, False), (0.15, True)):
        prob = build_problem(rig, BacksteppingController(case1), ref,
                             TuningOptions(duration_s=0.15, scenarios=NOMINAL, u_margin=u_margin),
                             initial_state=x0)
        theta = prob.theta0 + 0.01
        ev = prob.evaluate(theta)
        limits = [i for i, lab in enumerate(ev.labels) if "|u| <=" in lab]
        assert len(limits) == 3
        for i in limits:
            ks = ev.raw["terms"][ev.labels[i].split(": |u|")[0]]["ks"]
            bound = 1.0 if ev.labels[i].startswith("margin:") else u_margin**2
            assert ev.g[i] == _limit(ks, bound)[0]
            assert (ev.g[i] > 0) == (beyond and bound < 1.0)
        np.testing.assert_array_equal(prob.value(theta)[1], ev.g)
        h = 1e-6
        for j in (0, 3, prob.tmap.n_gains):  # C0, C3 and the first rho0
            e = np.zeros_like(theta)
            e[j] = h
            gp, gm = prob.evaluate(theta + e).g, prob.evaluate(theta - e).g
            fd = (gp[limits] - gm[limits]) / (2 * h)
            np.testing.assert_allclose(ev.jac_g[limits, j], fd, rtol=2e-4, atol=1e-7)


@pytest.mark.slow
def test_a_small_tuned_reduction_is_kept(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    """decode drops the schedule only where the solver left rho0 at 1: a reduction of 0.5 %
    (dropped below 0.995 until 2026-12-18) held a start-up 3 % under the limit."""
    from backstep.controller import Schedule

    prob = build_problem(rig, BacksteppingController(case1), ref,
                         TuningOptions(duration_s=0.15, scenarios=NOMINAL), initial_state=x0)
    kept = Schedule((1.0, 0.9996, 0.9951, 0.9951), 0.0188, "smoothstep", "all")
    _, sched = prob.decode(prob.encode((1e3,) * 4, kept))
    np.testing.assert_allclose(sched.rho0, kept.rho0, rtol=1e-12)
    _, none = prob.decode(prob.encode((1e3,) * 4, Schedule((1.0,) * 4)))
    assert not none.active


@pytest.mark.slow
def test_the_check_runs_are_every_scenario_s_re_check(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    """One description of the exact re-checks' runs: check_scenarios runs it and the NLP's
    gcc batch builds it (_check_builds)."""
    ctrl = BacksteppingController(case1)
    prob = build_problem(rig, ctrl, ref, TuningOptions(duration_s=0.15), initial_state=x0)
    runs = prob.check_runs(ctrl)
    assert [r.scenario for r in runs] == list(prob.scenarios)
    assert any(r.scenario.noise for r in runs) and any(r.scenario.delay_samples for r in runs)
    for r in runs:
        assert r.plant is scenario_plant(rig, ctrl, r.scenario)
        assert r.controller == dataclasses.replace(ctrl, delay_samples=r.scenario.delay_samples)
        if r.scenario.noise:
            assert r.margin_extra_delay is None
        else:
            assert r.margin_extra_delay == (margin_delay(ctrl, r.scenario, MarginOptions())
                                            - r.scenario.delay_samples)
    loops, _ = prob._check_builds()
    assert len(loops) >= len(runs) + 1  # every scenario's run and the design model's
