"""The tuning NLP: gradients, the limit in re-simulation, failure paths, robustness."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import InfeasibleReference
from backstep.simulation import BacksteppingController, SimulationOptions, simulate
from backstep.validation import validation_plant
from tuning import Scenario, TuningFailed, TuningOptions, build_problem, robust_scenarios, tune
from tuning.derivative_free import nelder_mead


@pytest.fixture(scope="module")
def ref(rig):
    return paper_reference(rig)


def test_objective_gradient_matches_finite_differences(rig, case1, ref):
    import casadi as ca

    opts = TuningOptions(duration_s=0.08, scenarios=(Scenario("nominal"),
                                                     Scenario("noise", noise=True)))
    prob = build_problem(rig, BacksteppingController(case1), ref, opts, initial_state=paper_initial_state(rig))
    th = ca.MX.sym("th", 9)
    grad = ca.Function("g", [th], [ca.gradient(prob.objective(th), th)])
    theta = prob.theta0 + np.array([0.05, -0.03, 0.02, 0.04, -0.1, -0.1, -0.1, -0.1, 0.5])
    g = np.asarray(grad(theta)).ravel()
    for i in range(9):
        h = 1e-6
        e = np.zeros(9)
        e[i] = h
        fd = (float(prob.objective(theta + e)) - float(prob.objective(theta - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-9 * np.abs(g).max())


@pytest.mark.slow
def test_nominal_tuning_honours_the_limit_in_resimulation(rig, case1, ref):
    res = tune(rig, BacksteppingController(case1), ref, TuningOptions(duration_s=0.2),
               initial_state=paper_initial_state(rig))
    assert res.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert res.objective < res.objective_start
    assert np.max(np.abs(res.resimulation.u_cmd)) <= rig.limits.u_max_V
    assert min(res.u_margin_V.values()) >= 0
    d = res.to_dict()
    assert set(d["gains"]) == {"C1", "C2", "C3", "C4"} and d["ipopt_status"] == res.status


def test_a_tight_limit_binds_and_still_holds(rig, case1, ref):
    tight = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=1.0))
    res = tune(tight, BacksteppingController(case1), ref, TuningOptions(duration_s=0.15),
               initial_state=paper_initial_state(rig))
    assert np.max(np.abs(res.resimulation.u_cmd)) <= 1.0
    assert min(res.u_margin_V.values()) < 0.1  # the constraint is active


def test_infeasible_limit_is_reported_not_returned(rig, case1, ref):
    impossible = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=0.1))
    with pytest.raises(InfeasibleReference, match="NOT feasible"):
        tune(impossible, BacksteppingController(case1), ref, TuningOptions(duration_s=0.1))


def test_non_convergence_is_a_failure(rig, case1, ref):
    with pytest.raises(TuningFailed, match="did not converge: Maximum_Iterations_Exceeded") as exc:
        tune(rig, BacksteppingController(case1), ref, TuningOptions(duration_s=0.1, max_iter=1),
             initial_state=paper_initial_state(rig))
    assert exc.value.status == "Maximum_Iterations_Exceeded"


def test_options_are_validated():
    for bad, field in [({"objective": "max"}, "objective"), ({"duration_s": 0}, "duration_s"),
                       ({"scenarios": ()}, "scenarios"), ({"u_margin": 2}, "u_margin")]:
        with pytest.raises(ValueError, match=field):
            TuningOptions(**bad)
    with pytest.raises(ValueError, match="unknown"):
        Scenario("x", {"mass": 2.0})


@pytest.mark.slow
def test_robust_tuning_beats_nominal_and_paper_on_validation_plant(rig, case1, ref):
    x0 = paper_initial_state(rig)
    nominal = tune(rig, BacksteppingController(case1), ref, TuningOptions(), initial_state=x0)
    robust = tune(rig, BacksteppingController(case1), ref,
                  TuningOptions(scenarios=robust_scenarios()), initial_state=x0)
    vp = validation_plant(rig)
    opts = SimulationOptions(duration_s=0.5, noise=True, quantise=True, initial_state=x0)

    def peak(gains, schedule):  # type: ignore[no-untyped-def]
        try:
            return simulate(rig, BacksteppingController(case1, gains, schedule), ref, plant=vp,
                            options=opts).metrics.steady_state_peak_error_V
        except Exception:
            return np.inf

    p_nom = peak(nominal.gains, nominal.schedule)
    p_rob = peak(robust.gains, robust.schedule)
    p_paper = peak(PAPER_GAINS, PAPER_SCHEDULE)
    assert p_rob < p_nom
    assert p_rob < p_paper


@pytest.mark.slow
def test_derivative_free_baseline_runs_on_the_same_problem(rig, case1, ref):
    prob = build_problem(rig, BacksteppingController(case1), ref, TuningOptions(duration_s=0.1),
                         initial_state=paper_initial_state(rig))
    res = nelder_mead(prob, max_evaluations=150)
    assert res.evaluations <= 160
    assert res.objective <= float(prob.objective(prob.theta0))


def test_compiled_nlp_gives_the_same_optimum(rig, case1, ref):
    opts = TuningOptions(duration_s=0.06)
    x0 = paper_initial_state(rig)
    vm = tune(rig, BacksteppingController(case1), ref, opts, initial_state=x0)
    comp = tune(rig, BacksteppingController(case1), ref, dataclasses.replace(opts, compile="O0"), initial_state=x0)
    np.testing.assert_allclose(comp.gains, vm.gains, rtol=1e-6)
    assert comp.status == vm.status
