"""tuning.options: every option is validated, naming the field."""

from __future__ import annotations

import math

import pytest

from tuning.options import RANGE_MAX_DRAWS, MarginOptions, PredictionOptions, TuningOptions


def test_tuning_options_are_validated():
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


def test_prediction_options_are_validated():
    assert PredictionOptions().duration_s is None and PredictionOptions().range_draws == 0
    for bad in (0, -1.0, math.nan, 61.0, True, "0.5"):
        with pytest.raises(ValueError, match="duration_s"):
            PredictionOptions(duration_s=bad)
    for bad in (-1, RANGE_MAX_DRAWS + 1, 2.0, True):
        with pytest.raises(ValueError, match="range_draws"):
            PredictionOptions(range_draws=bad)
    with pytest.raises(ValueError, match="validation=True"):
        PredictionOptions(range_draws=10, validation=False)


def test_the_margin_definition_names_its_numbers():
    text = MarginOptions(gain_scale=1.5, extra_delay=0, sigma_min_per_s=30.0).definition()
    assert "every gain x 1.5 and 0 more sample(s)" in text and "required >= 30 1/s" in text
