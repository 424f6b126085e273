"""The tuning NLP: exact constraints re-checked, the stability margin kept and active where it
binds, diverging points, failure paths, solvers, the derivative-free baseline, robustness."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.models import DesignModel
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import InfeasibleReference
from backstep.simulation import SimulationOptions, simulate
from backstep.stability import floquet_margin
from backstep.validation import ValidationSpecimen, validation_plant
from tuning import (
    NOMINAL,
    MarginOptions,
    Scenario,
    TuningFailed,
    TuningOptions,
    build_problem,
    tune,
)
from tuning.derivative_free import nelder_mead
from tuning.nlp import margin_delay, scenario_plant
from tuning.scenarios import robust_scenarios

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def ref(rig):  # type: ignore[no-untyped-def]
    return paper_reference(rig)


@pytest.fixture(scope="module")
def x0(rig):  # type: ignore[no-untyped-def]
    return paper_initial_state(rig)


@pytest.fixture(scope="module")
def robust(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    """The default: robust scenarios, the margin constraint, solver "auto" (SLSQP first)."""
    return tune(rig, BacksteppingController(case1), ref, TuningOptions(), initial_state=x0)


def test_options_are_validated():
    for bad, field in [({"solver": "bfgs"}, "solver"), ({"duration_s": 0}, "duration_s"),
                       ({"scenarios": ()}, "scenarios"), ({"u_margin": 2}, "u_margin"),
                       ({"max_iter": 0}, "max_iter"), ({"C_min": 0}, "C_min")]:
        with pytest.raises(ValueError, match=field):
            TuningOptions(**bad)
    with pytest.raises(ValueError, match="gain_scale"):
        MarginOptions(gain_scale=0.5)
    for bad in (0, -1.0, math.nan, math.inf, True, "10"):
        with pytest.raises(ValueError, match="max_time_s"):
            TuningOptions(max_time_s=bad)


def test_wrong_argument_types_are_type_errors_naming_the_argument(rig, case1, ref):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1)
    for args, name in [(("rig.toml", ctrl, ref), "rig: expected a Rig, got str"),
                       ((rig, "ctrl", ref), "controller: expected a BacksteppingController"),
                       ((rig, ctrl, "sine"), "reference: expected a Reference"),
                       ((rig, ctrl, ref, {"max_iter": 3}), "options: expected a TuningOptions or"
                                                           " None, got dict")]:
        with pytest.raises(TypeError, match=name):
            tune(*args)
    with pytest.raises(TypeError, match="progress: expected a callable"):
        tune(rig, ctrl, ref, progress="stderr")


def test_a_tune_past_its_time_bound_fails_at_an_iteration(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    lines: list[str] = []
    with pytest.raises(TuningFailed, match="stopped at --max-time") as exc:
        tune(rig, BacksteppingController(case1), ref,
             TuningOptions(duration_s=0.1, scenarios=NOMINAL, solver="ipopt", max_time_s=1e-3),
             initial_state=x0, progress=lines.append)
    assert exc.value.status == "max_time"
    # stopped before any solver iteration ran (the bound had passed when IPOPT was to start)
    assert not any("iteration" in ln for ln in lines)


def test_robust_default_keeps_the_margin_in_every_scenario(rig, case1, ref, x0, robust):  # type: ignore[no-untyped-def]
    res = robust
    assert res.solver == "slsqp" and "terminated successfully" in res.status
    assert res.objective < res.objective_start
    assert len(res.scenarios) == 7
    # The target: every scenario stays stable and within u_max with every gain x 1.25 and
    # one more sample of delay than the design assumes - measured here by the margin's own
    # definition, and by a plain simulation of each such loop with saturation and noise.
    ctrl = BacksteppingController(case1, res.gains, res.schedule)
    for sc in robust_scenarios(rig, ctrl.model):
        plant = scenario_plant(rig, ctrl, sc)
        d = margin_delay(ctrl, sc, MarginOptions())
        m = floquet_margin(rig, dataclasses.replace(ctrl, delay_samples=sc.delay_samples), ref,
                           plant, gain_scale=1.25, extra_delay=d - sc.delay_samples)
        assert m.meets(20.0 * 0.999), (sc.name, m)
        margin = dataclasses.replace(ctrl.with_gains(np.asarray(res.gains) * 1.25),
                                     delay_samples=d)
        run = simulate(rig, margin, ref, plant=plant, options=SimulationOptions(
            duration_s=1.0, noise=sc.noise, initial_state=x0),
            input_offset=np.full(5000, sc.input_bias_V) if sc.input_bias_V else None)
        assert run.metrics.max_abs_u_V <= rig.limits.u_max_V
    assert all(v["meets"] for v in res.margin.values())


def test_the_margin_constraint_binds_where_it_should(rig, case1, ref, x0, robust):  # type: ignore[no-untyped-def]
    # Built for it: the paper's structure (raw LVDT spool) cannot reach its best tracking
    # without losing the margin (gains x 1.25 and one more sample of delay): the
    # constraint is active at the optimum, and the same problem without it ends at higher
    # gains.
    prob = build_problem(rig, BacksteppingController(case1), ref, TuningOptions(),
                         initial_state=x0)
    theta = np.r_[np.log(np.asarray(robust.gains) / 1000.0), robust.schedule.rho0,
                  robust.schedule.duration_s / 0.01]
    if not robust.schedule.active:
        theta[-1] = prob.theta0[-1]
    ev = prob.evaluate(theta)
    decay = [g for g, lab in zip(ev.g, ev.labels, strict=True) if "decay" in lab]
    assert max(decay) == pytest.approx(0.0, abs=2e-3)
    # Without the margin nothing holds the start-up: a transient weight makes the
    # schedule's problem well posed (with none, the solvers wander along the flat rho0).
    free = tune(rig, BacksteppingController(case1), ref,
                TuningOptions(margin=MarginOptions(enabled=False), transient_weight=0.1),
                initial_state=x0)
    assert min(free.gains) > 1.05 * max(robust.gains)


def test_a_delay_the_margin_loop_cannot_model_is_refused(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, delay_samples=2)
    with pytest.raises(ValueError, match="delay_samples = 2"):
        tune(rig, ctrl, ref, TuningOptions(duration_s=0.1, scenarios=NOMINAL), initial_state=x0)


def test_a_fixed_schedule_is_the_controller_s_own(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    sched = dataclasses.replace(PAPER_SCHEDULE, applies_to="all", duration_s=0.025)
    ctrl = BacksteppingController(case1, schedule=sched)
    prob = build_problem(rig, ctrl, ref, TuningOptions(duration_s=0.1, scenarios=NOMINAL,
                                                       tune_schedule=False), initial_state=x0)
    _, decoded = prob.decode(prob.theta0)
    assert decoded == sched.resized(4)


def test_the_aggregated_limit_never_hides_a_violation(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    # A limit tight enough to bind: the KS bound holds it in the NLP, and the exact
    # per-sample re-check over every scenario (the simulator) confirms it.
    tight = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=1.2))
    # A transient weight lets the start-up trade against the limit, so that it binds.
    res = tune(tight, BacksteppingController(case1), ref,
               TuningOptions(duration_s=0.15, scenarios=NOMINAL, transient_weight=0.1),
               initial_state=x0)
    assert min(res.u_margin_V.values()) >= 1.2 * (1 - 0.98) - 1e-9
    assert np.max(np.abs(res.resimulation.u_cmd)) <= 1.2
    # The margin loop's start-up (gains x 1.25, one more sample of delay) is held too,
    # re-checked by the simulator; one of the two limits is active.
    start = res.margin["nominal"]["startup_max_abs_u_V"]
    assert start <= 0.98 * 1.2 * (1 + 1e-4)
    assert max(1.2 - min(res.u_margin_V.values()), start) > 0.98 * 1.2 - 0.05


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


def test_infeasible_limit_is_reported_not_returned(rig, case1, ref):  # type: ignore[no-untyped-def]
    impossible = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=0.1))
    with pytest.raises(InfeasibleReference, match="NOT feasible"):
        tune(impossible, BacksteppingController(case1), ref, TuningOptions(duration_s=0.1))


def test_non_convergence_is_a_failure(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    with pytest.raises(TuningFailed, match="did not converge: Maximum_Iterations_Exceeded") as exc:
        tune(rig, BacksteppingController(case1), ref,
             TuningOptions(duration_s=0.1, max_iter=1, scenarios=NOMINAL, solver="ipopt"),
             initial_state=x0)
    assert exc.value.status == "Maximum_Iterations_Exceeded"


def test_slsqp_reaches_the_same_optimum_as_ipopt(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    # With a transient weight: without one, the nominal design-model problem's optimum is
    # nearly flat (J ~ 3e-6 V^2) and IPOPT needs 80 iterations to an acceptable point.
    opts = TuningOptions(duration_s=0.15, scenarios=NOMINAL, solver="ipopt", transient_weight=0.1)
    a = tune(rig, BacksteppingController(case1), ref, opts, initial_state=x0)
    b = tune(rig, BacksteppingController(case1), ref, dataclasses.replace(opts, solver="slsqp"),
             initial_state=x0)
    assert a.solver == "ipopt" and a.status in ("Solve_Succeeded", "Solved_To_Acceptable_Level")
    assert b.solver == "slsqp"
    assert b.objective == pytest.approx(a.objective, rel=0.02)


def test_derivative_free_baseline_solves_the_same_problem(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    prob = build_problem(rig, BacksteppingController(case1), ref,
                         TuningOptions(duration_s=0.1, scenarios=NOMINAL), initial_state=x0)
    f0, g0 = prob.value(prob.theta0)
    ev0 = prob.evaluate(prob.theta0)
    # The value-only pass is the same problem: equal objective and constraints.
    assert f0 == pytest.approx(ev0.f, rel=1e-9)
    np.testing.assert_allclose(g0, ev0.g, rtol=1e-7, atol=1e-9)
    res = nelder_mead(prob, max_evaluations=150)
    assert res.evaluations <= 160
    assert res.objective <= prob.J0


def test_scenario_plants_apply_parameters_by_name(rig, case1):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, model=DesignModel.parse("orifice+friction"))
    sc = Scenario("x", {"supply_pressure_Pa": 0.5, "coulomb_friction_N": 2.0,
                        "leakage_m3_per_s_Pa": 3.0})  # leakage: not in this model, ignored
    plant = scenario_plant(rig, ctrl, sc)
    names = plant.parameter_names
    assert plant.parameters[names.index("supply_pressure_Pa")] == 0.5 * rig.supply_pressure_Pa
    assert plant.parameters[names.index("coulomb_friction_N")] == 10.0
    assert "leakage_m3_per_s_Pa" not in names


@pytest.mark.parametrize("estimator", ["spool", "kalman"])
def test_robust_richer_design_beats_the_paper_on_the_validation_plant(rig, case1, ref, x0,  # type: ignore[no-untyped-def]
                                                                      estimator):
    # The NLP differentiates through the estimator too (the Kalman filter's RK4 prediction).
    rich = BacksteppingController(case1, model=DesignModel.parse("orifice+leakage+friction"),
                                  integral=True, estimator=estimator)
    res = tune(rig, rich, ref, TuningOptions(), initial_state=x0)
    vp = validation_plant(rig, ValidationSpecimen(backbone=case1))

    def peak(ctrl):  # type: ignore[no-untyped-def]
        return np.mean([simulate(rig, ctrl, ref, plant=vp, options=SimulationOptions(
            duration_s=0.5, noise=True, quantise=True, seed=s, initial_state=x0)
        ).metrics.steady_state_peak_error_V for s in (0, 1)])

    tuned = peak(rich.with_gains(res.gains, res.schedule))
    paper = peak(BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE))
    assert tuned < paper / 2
