"""tuning.result: the finished design a tune returns, its design file and predictions."""

from __future__ import annotations

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.simulation import SimulationOptions, mode_validation_plant, simulate
from tuning import tune
from tuning.options import PredictionOptions, TuningOptions
from tuning.result import MISMATCH_RATIO, ValidationHints, ValidationPrediction
from tuning.scenarios import NOMINAL


def test_a_diverged_validation_run_is_recorded_not_raised():
    v = ValidationPrediction(None, "state left the envelope at t = 0.1 s")
    assert v.to_dict() == {"plant": "two-chamber validation plant",
                           "diverged": "state left the envelope at t = 0.1 s"}
    assert not v.mismatch and not v.hints.any
    assert ValidationPrediction(None, error_ratio=MISMATCH_RATIO * 1.01).mismatch
    assert not ValidationPrediction(None, error_ratio=MISMATCH_RATIO).mismatch
    assert ValidationHints(integral=True).any


@pytest.mark.slow
def test_the_tune_returns_the_finished_design_with_its_predictions(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1, integral=True)
    res = tune(rig, ctrl, ref, TuningOptions(duration_s=0.15, scenarios=NOMINAL),
               initial_state=x0, prediction=PredictionOptions(duration_s=0.4, range_draws=8))
    assert res.controller == ctrl.with_gains(res.gains, res.schedule)
    # The predictions are what a separate run of the tuned controller gives.
    model = simulate(rig, res.controller, ref, options=SimulationOptions(duration_s=0.4,
                                                                        initial_state=x0))
    assert res.prediction.metrics == model.metrics and res.prediction_duration_s == 0.4
    assert res.resimulation.t.size == 750
    vp = mode_validation_plant(rig, res.controller, case1, "two-chamber")
    val = simulate(rig, res.controller, ref, plant=vp, options=SimulationOptions(
        duration_s=0.4, noise=True, quantise=True, seed=0, initial_state=x0))
    assert res.validation is not None and res.validation.run is not None
    assert res.validation.run.metrics == val.metrics
    assert res.validation.error_ratio == pytest.approx(
        val.metrics.steady_state_peak_error_V / model.metrics.steady_state_peak_error_V)
    # The paper's model on the built-in rig: a richer one exists, integral is on, the rig
    # has no standard errors.
    assert res.validation.hints == ValidationHints(richer_model="orifice+leakage+friction",
                                                   integral=False, identify_rig=True)
    assert res.monte_carlo is not None and res.monte_carlo.samples == 8
    name, decay = res.slowest_margin()  # type: ignore[misc]
    assert name == "nominal" and decay == res.margin["nominal"]["decay_rate_per_s"] >= 20
    assert res.startup_max_abs_u_V() == res.margin["nominal"]["startup_max_abs_u_V"]
    d = res.design(display_unit=None, provenance={"command_line": "test"})
    assert d.simulation_duration_s == 0.4 and d.predicted == model.metrics.to_dict()
    assert d.validation["metrics"] == val.metrics.to_dict()
    assert d.validation["monte_carlo"] == res.monte_carlo.to_dict()
    assert d.stability["scenarios"] == res.margin and d.stability["gain_scale"] == 1.25
    assert d.tuning == res.to_dict() and d.provenance == {"command_line": "test"}
    assert np.array_equal(d.controller.gains, res.gains)
