"""tuning.checks: the exact re-checks of an optimum, and predictions cut from the re-simulations."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE
from backstep.simulation import SimulationOptions, simulate
from tuning import tune
from tuning.checks import ScenarioChecks, check_input_limit, check_point, head, resimulate
from tuning.options import TuningFailed, TuningOptions
from tuning.problem import Evaluation
from tuning.scenarios import NOMINAL


@pytest.mark.slow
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


@pytest.fixture(scope="module")
def paper_ctrl(case1):  # type: ignore[no-untyped-def]
    return BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE)


def test_the_head_of_a_run_is_the_shorter_run_bit_for_bit(rig, ref, x0, paper_ctrl):  # type: ignore[no-untyped-def]
    def run(d):  # type: ignore[no-untyped-def]
        return simulate(rig, paper_ctrl, ref, options=SimulationOptions(duration_s=d,
                                                                         initial_state=x0))

    short, long = run(0.3), run(0.8)
    cut = head(long, short.t.size, ref, rig, paper_ctrl)
    assert cut.metrics == short.metrics  # a window of its own: not the long run's metrics
    assert cut.metrics != long.metrics
    for name in ("t", "x", "u_cmd", "u_applied", "reference", "error_m", "schedule",
                 "velocity_estimate", "measured", "controller_state"):
        assert np.array_equal(getattr(cut, name), getattr(short, name)), name
    with pytest.raises(ValueError, match="samples"):
        head(short, long.t.size, ref, rig, paper_ctrl)


@pytest.mark.parametrize("predict_s", [None, 0.3, 0.6, 1.3])
def test_resimulate_predicts_what_a_run_of_that_length_gives(rig, ref, x0, paper_ctrl, predict_s):  # type: ignore[no-untyped-def]
    # Within four horizons the prediction is cut from the run beyond the horizon; past
    # them, that run is lengthened to the prediction (one run either way).
    opts = TuningOptions(duration_s=0.25, scenarios=NOMINAL)
    runs = resimulate(rig, paper_ctrl, ref, opts, initial_state=x0, prediction_s=predict_s)
    want = simulate(rig, paper_ctrl, ref, options=SimulationOptions(
        duration_s=predict_s or 0.25, initial_state=x0))
    assert runs.prediction.metrics == want.metrics
    assert np.array_equal(runs.prediction.u_cmd, want.u_cmd)
    assert runs.horizon.t.size == 1250 and runs.beyond.t.size == 5000
    if predict_s is None:
        assert runs.prediction is runs.horizon


def test_resimulate_refuses_an_optimum_that_leaves_the_limit(rig, ref, x0, paper_ctrl):  # type: ignore[no-untyped-def]
    hot = paper_ctrl.with_gains((3000.0,) * 4)  # measured: max |u| 12.6 V over 0.1 s
    with pytest.raises(TuningFailed, match="re-simulation violates the limit") as exc:
        resimulate(rig, hot, ref, TuningOptions(duration_s=0.1), initial_state=x0,
                   status="Solve_Succeeded")
    assert exc.value.status == "Solve_Succeeded"


def test_a_point_or_a_scenario_past_its_constraint_is_a_failure(rig):  # type: ignore[no-untyped-def]
    opts = TuningOptions()
    ok = Evaluation(1.0, np.zeros(9), np.array([-0.5, 10 * opts.tol]), np.zeros((2, 9)),
                    ("a", "b"), {})
    check_point(ok, opts, "", {})
    for g in ([-0.5, 2e-4], [np.nan, -1.0]):
        bad = dataclasses.replace(ok, g=np.array(g))
        with pytest.raises(TuningFailed, match="violates a constraint: [ab]"):
            check_point(bad, opts, "", {})
    u_max = rig.limits.u_max_V
    check_input_limit(ScenarioChecks({"nominal": u_max * 0.03}), rig, opts, "", {})
    with pytest.raises(TuningFailed, match="exceeds the input limit in: valve"):
        check_input_limit(ScenarioChecks({"nominal": u_max * 0.03, "valve": u_max * 0.01}),
                          rig, opts, "", {})
