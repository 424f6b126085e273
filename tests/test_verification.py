"""Monte-Carlo verification: statistics equal to the draws run by hand, an unstable design
counted as such, options validated, the summary JSON-ready."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.simulation import SimulationOptions, simulate
from backstep.verification import VerificationOptions, verify


@pytest.fixture(scope="module")
def design(rig, case1):  # type: ignore[no-untyped-def]
    return Design(rig, BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE),
                  paper_reference(rig), paper_initial_state(rig), simulation_duration_s=0.25)


def test_statistics_are_those_of_the_draws(rig, design):  # type: ignore[no-untyped-def]
    # A known case: with zero standard errors and no specimen spread, every draw is the
    # nominal design model with its own noise seed: the same numbers by hand.
    known = dataclasses.replace(design, rig=dataclasses.replace(
        rig, standard_errors={"mass_kg": 0.0}))
    opts = VerificationOptions(samples=12, plant="model", specimen_sigma=0.0, seed=3)
    res = verify(known, opts)
    seeds = np.random.default_rng([3, 1]).integers(2**31, size=12)
    by_hand = []
    for seed in seeds:
        by_hand.append(simulate(rig, design.controller, design.reference, options=SimulationOptions(
            duration_s=0.25, noise=True, quantise=True, seed=int(seed),
            initial_state=design.initial_state)).metrics.steady_state_peak_error_V)
    np.testing.assert_allclose(res.peaks_V, by_hand, rtol=1e-12)
    assert res.p50_peak_error_V == pytest.approx(np.percentile(by_hand, 50))
    assert res.p95_peak_error_V == pytest.approx(np.percentile(by_hand, 95))
    assert res.worst_peak_error_V == pytest.approx(max(by_hand))
    assert res.fraction_unstable == 0.0 and res.fraction_saturated == 0.0
    assert "identified standard errors" in res.uncertainty
    json.dumps(res.to_dict(), allow_nan=False)


def test_parameter_uncertainty_spreads_the_error(rig, design):  # type: ignore[no-untyped-def]
    res = verify(design, VerificationOptions(samples=30, plant="validation"))
    assert res.p95_peak_error_V > res.p50_peak_error_V > 0
    assert "default relative uncertainties" in res.uncertainty
    assert set(res.draws) >= {"bulk_modulus_Pa", "flow_gain_m3_per_s", "specimen_level"}


def test_an_unstable_design_is_counted_unstable(rig, case1, design):  # type: ignore[no-untyped-def]
    bad = dataclasses.replace(design, controller=design.controller.with_gains((5.0,) * 4))
    res = verify(bad, VerificationOptions(samples=6, plant="load-pressure"))
    assert res.fraction_unstable == 1.0
    d = res.to_dict()
    assert d["p50_peak_error_V"] is None and d["fraction_unstable"] == 1.0
    json.dumps(d, allow_nan=False)


def test_options_are_validated():
    for bad, field in [({"samples": 0}, "samples"), ({"plant": "real"}, "plant"),
                       ({"seed": -1}, "seed"), ({"specimen_sigma": 0.9}, "specimen_sigma"),
                       ({"duration_s": 100.0}, "duration_s")]:
        with pytest.raises(ValueError, match=field):
            VerificationOptions(**bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="design"):
        verify("design.json")  # type: ignore[arg-type]
