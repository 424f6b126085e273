"""Monte-Carlo verification: statistics equal to the draws run by hand, an unstable design
counted as such, the same report whatever the number of workers, the bound on P(unstable)
against the binomial distribution, the sequential stopping rule, options validated, the
summary JSON-ready."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.simulation import SimulationOptions, simulate
from backstep.verification import (
    VerificationOptions,
    clopper_pearson,
    combine,
    look_schedule,
    verify,
    verify_task,
)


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
                       ({"duration_s": 100.0}, "duration_s"), ({"jobs": 0}, "jobs"),
                       ({"jobs": 2.0}, "jobs"), ({"confidence": 1.0}, "confidence"),
                       ({"max_unstable_probability": 0.0}, "max_unstable_probability")]:
        with pytest.raises(ValueError, match=field):
            VerificationOptions(**bad)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="design"):
        verify("design.json")  # type: ignore[arg-type]


def test_the_report_does_not_depend_on_the_number_of_workers(design):  # type: ignore[no-untyped-def]
    opts = VerificationOptions(samples=26, plant="validation", seed=5, duration_s=0.2)
    one = verify(design, dataclasses.replace(opts, jobs=1))
    two = verify(design, dataclasses.replace(opts, jobs=2))
    assert one.jobs == 1 and two.jobs == 2
    np.testing.assert_array_equal(one.peaks_V, two.peaks_V)
    for k in one.draws:
        np.testing.assert_array_equal(one.draws[k], two.draws[k])
    a, b = one.to_dict(), two.to_dict()
    for d in (a, b):
        del d["wall_time_s"], d["jobs"]
    assert a == b
    assert np.unique(one.peaks_V).size == 26  # every draw is its own plant and noise


def test_clopper_pearson_bounds_against_the_binomial():
    from scipy.stats import binom

    for k, n, c in [(0, 1000, 0.95), (3, 200, 0.95), (10, 10, 0.9), (1, 7, 0.99)]:
        lo, hi = clopper_pearson(k, n, c)
        # The upper bound is the p at which k or fewer unstable draws have probability
        # 1 - c; the lower bound the p at which k or more have.
        if k < n:
            assert binom.cdf(k, n, hi) == pytest.approx(1 - c, rel=1e-9)
        else:
            assert hi == 1.0
        if k > 0:
            assert binom.sf(k - 1, n, lo) == pytest.approx(1 - c, rel=1e-9)
        else:
            assert lo == 0.0
    assert clopper_pearson(0, 1000, 0.95)[1] == pytest.approx(1 - 0.05 ** (1 / 1000))
    assert 2.9 / 1000 < clopper_pearson(0, 1000, 0.95)[1] < 3.0 / 1000  # the rule of three
    with pytest.raises(ValueError, match="unstable"):
        clopper_pearson(5, 4, 0.95)
    assert look_schedule(150, True) == [100, 150] and look_schedule(100, True) == [100]


def test_the_sequential_rule_stops_at_the_first_deciding_look(design):  # type: ignore[no-untyped-def]
    bad = dataclasses.replace(design, controller=design.controller.with_gains((5.0,) * 4))
    res = verify(bad, VerificationOptions(samples=1000, plant="load-pressure",
                                          max_unstable_probability=0.05, duration_s=0.2))
    assert res.samples == 100 and res.decision == "rejected" and res.unstable_draws == 100
    assert res.peaks_V.shape == (100,) and res.draws["specimen_level"].shape == (100,)
    assert "rejected after 100 draws" in res.stopping
    good = verify(design, VerificationOptions(samples=400, plant="model", duration_s=0.2,
                                              max_unstable_probability=0.1))
    # None unstable in 100 draws, each of the 3 looks judged at 1 - 0.05 / 3.
    assert good.samples == 100 and good.decision == "accepted" and good.unstable_draws == 0
    assert good.unstable_upper_bound == pytest.approx(1 - (0.05 / 3) ** (1 / 100))
    assert good.unstable_upper_bound < 0.1
    undecided = verify(design, VerificationOptions(samples=30, plant="model", duration_s=0.2,
                                                   max_unstable_probability=0.01))
    assert undecided.samples == 30 and undecided.decision == "undecided"
    assert undecided.unstable_upper_bound > 0.01


def test_a_campaign_in_tasks_combines_to_the_statistics_of_all_draws(design):  # type: ignore[no-untyped-def]
    import concurrent.futures
    import multiprocessing

    # The distributed recipe of docs/verification.md on a local pool: one task per seed,
    # the design as its file's dict, the results merged.
    opts = {"samples": 9, "plant": "model", "duration_s": 0.2}
    with concurrent.futures.ProcessPoolExecutor(
            2, mp_context=multiprocessing.get_context("fork")) as pool:
        parts = list(pool.map(verify_task, [design.to_dict()] * 2,
                              [{**opts, "seed": s} for s in (10, 11)]))
    here = verify(design, VerificationOptions(**opts, seed=10, jobs=1))  # type: ignore[arg-type]
    np.testing.assert_array_equal(parts[0].peaks_V, here.peaks_V)  # the file's dict: same draws
    both = combine(parts)
    peaks = np.concatenate([p.peaks_V for p in parts])
    assert both.samples == 18 and both.jobs == 2
    assert both.p95_peak_error_V == pytest.approx(np.percentile(peaks, 95))
    assert both.worst_peak_error_V == max(p.worst_peak_error_V for p in parts)
    assert both.unstable_upper_bound == pytest.approx(1 - 0.05 ** (1 / 18))
    np.testing.assert_array_equal(both.draws["specimen_level"],
                                  np.concatenate([p.draws["specimen_level"] for p in parts]))
    with pytest.raises(ValueError, match="different plants"):
        combine([parts[0], verify(design, VerificationOptions(samples=2, plant="load-pressure",
                                                              duration_s=0.2, jobs=1))])
    with pytest.raises(TypeError, match="results"):
        combine([])


def test_an_interrupt_stops_the_workers_at_once(design):  # type: ignore[no-untyped-def]
    import multiprocessing

    def interrupt(done: int, n: int) -> None:
        if done > 3:  # the first batch back from a worker
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        verify(design, VerificationOptions(samples=400, plant="model", duration_s=0.2, jobs=2),
               progress=interrupt)
    assert multiprocessing.active_children() == []  # terminated and joined, none left
