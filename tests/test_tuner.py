"""tuning.tuner: the robust default keeps the margin everywhere, binds where it should, refuses what it cannot do."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.models import DesignModel
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE
from backstep.reference import InfeasibleReference
from backstep.simulation import SimulationOptions, simulate
from backstep.stability import floquet_margin
from backstep.validation import ValidationSpecimen, validation_plant
from tuning import tune
from tuning.options import MarginOptions, PredictionOptions, TuningOptions
from tuning.problem import build_problem, margin_delay, scenario_plant
from tuning.scenarios import NOMINAL, robust_scenarios


@pytest.fixture(scope="module")
def robust(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    """The default: robust scenarios, the margin constraint, solver "auto" (SLSQP first)."""
    return tune(rig, BacksteppingController(case1), ref, TuningOptions(), initial_state=x0)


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
    with pytest.raises(TypeError, match="prediction: expected a PredictionOptions or None"):
        tune(rig, ctrl, ref, prediction=0.5)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="initial_state"):
        tune(rig, ctrl, ref, prediction=PredictionOptions(range_draws=5))


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_margin_constraint_binds_where_it_should(rig, case1, ref, x0, robust):  # type: ignore[no-untyped-def]
    # Built for it: the paper's structure (raw LVDT spool) cannot reach its best tracking
    # without losing the margin (gains x 1.25 and one more sample of delay): the
    # constraint is active at the optimum, and the same problem without it ends at higher
    # gains.
    prob = build_problem(rig, BacksteppingController(case1), ref, TuningOptions(),
                         initial_state=x0)
    theta = prob.encode(robust.gains, robust.schedule)
    ev = prob.evaluate(theta)
    decay = [g for g, lab in zip(ev.g, ev.labels, strict=True) if "decay" in lab]
    assert max(decay) == pytest.approx(0.0, abs=2e-3)
    # Without the margin nothing holds the start-up: a transient weight makes the
    # schedule's problem well posed (with none, the solvers wander along the flat rho0).
    free = tune(rig, BacksteppingController(case1), ref,
                TuningOptions(margin=MarginOptions(enabled=False), transient_weight=0.1),
                initial_state=x0)
    assert min(free.gains) > 1.05 * max(robust.gains)


@pytest.mark.slow
def test_a_delay_the_margin_loop_cannot_model_is_refused(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, delay_samples=2)
    with pytest.raises(ValueError, match="delay_samples = 2"):
        tune(rig, ctrl, ref, TuningOptions(duration_s=0.1, scenarios=NOMINAL), initial_state=x0)


@pytest.mark.slow
def test_infeasible_limit_is_reported_not_returned(rig, case1, ref):  # type: ignore[no-untyped-def]
    impossible = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=0.1))
    with pytest.raises(InfeasibleReference, match="NOT feasible"):
        tune(impossible, BacksteppingController(case1), ref, TuningOptions(duration_s=0.1))


@pytest.mark.slow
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


@pytest.mark.slow  # a robust tune of a stiff specimen in force control (~15 s)
def test_a_stiff_specimen_tunes_in_force_control_from_the_default_options(rig):  # type: ignore[no-untyped-def]
    """The mode's own scenarios (specimen both ways, P_s -5 %) and start (rho0 = 1 where
    the reduced start diverges): the aluminium coupon on the quasi-static chain tunes with
    the margin met in every scenario, and the design stays off the valve limit."""
    from backstep.modes import ControlMode
    from backstep.reference import SineReference
    from backstep.specimens import aluminium_coupon

    mode = ControlMode("force")
    spec = aluminium_coupon().design
    model = DesignModel.richest(rig, mode, spec)
    assert model.quasi_static
    ctrl = BacksteppingController(spec, model=model, integral=True, estimator="spool", mode=mode)
    cap = rig.max_force_N
    prob = build_problem(rig, ctrl, SineReference(10.0, 0.1 * cap, 0.9 * cap), TuningOptions())
    names = [s.name for s in prob.scenarios]
    assert any("softer" in n for n in names) and names == [
        s.name for s in robust_scenarios(rig, model, mode)]
    res = tune(rig, ctrl, SineReference(10.0, 0.1 * cap, 0.9 * cap), TuningOptions())
    assert all(v["meets"] for v in res.margin.values()), res.margin
    assert max(res.u_margin_V.values()) < rig.limits.u_max_V


@pytest.mark.slow  # two 0.25 s closed-loop runs of the full force chain (~10 s with compiling)
def test_case1_softer_scenario_keeps_its_margin_loop_on_the_fit_in_force_control(rig, case1):  # type: ignore[no-untyped-def]
    """Case 1 at 100-800 N in force control: the mode's 10 % softer scenario (about the fit's
    least-loaded end) runs its margin loop (default gains x 1.25, one more sample of delay)
    within the input limit and without reaching the fit's near-zero stiffness below 0.9 mm;
    the same specimen 10 % softer about the fit's middle (the set before) puts the low force
    point lower on the fit, and the loop there limit-cycles beyond the limit."""
    from backstep.modes import ControlMode
    from backstep.reference import SineReference
    from backstep.simulation import rest_position

    mode = ControlMode("force")
    ctrl = BacksteppingController(case1, model=DesignModel.richest(rig, mode, case1), integral=True,
                                  estimator="spool", mode=mode)
    ref = SineReference(30.0, 100.0, 800.0)
    softer = next(s for s in robust_scenarios(rig, ctrl.model, mode) if "softer" in s.name)
    stressed = dataclasses.replace(ctrl.with_gains(1.25 * np.asarray(ctrl.gains)),
                                   delay_samples=ctrl.delay_samples + 1)
    x1 = rest_position(ctrl, ref.evaluate(np.array([0.0]))[:, 0], ctrl.parameters(rig))
    peaks = {}
    for sc in (softer, dataclasses.replace(softer, specimen_pivot="middle")):
        plant = scenario_plant(rig, stressed, sc)
        run = simulate(rig, stressed, ref, plant=plant, options=SimulationOptions(
            duration_s=0.25, initial_state=tuple(plant.rest_state(x1)), check_feasibility=False))
        peaks[sc.specimen_pivot] = (run.metrics.max_abs_u_V, float(np.min(run.x[0])))
    assert softer.specimen_pivot == "least-loaded"
    assert peaks["least-loaded"][0] < 0.98 * rig.limits.u_max_V, peaks
    assert peaks["least-loaded"][1] > 0.9e-3 and peaks["middle"][1] < 0.9e-3, peaks
    assert peaks["middle"][0] > rig.limits.u_max_V, peaks
