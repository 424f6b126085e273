"""tuning.derivative_free: Nelder-Mead on the same compiled problem."""

from __future__ import annotations

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from tuning.derivative_free import nelder_mead
from tuning.options import MarginOptions, TuningOptions
from tuning.problem import build_problem
from tuning.scenarios import NOMINAL


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_value_pass_follows_a_margin_loop_added_later(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    """After add_margin (a tune's second round) the value-only pass has the new terms too."""
    prob = build_problem(rig, BacksteppingController(case1), ref,
                         TuningOptions(duration_s=0.1, scenarios=NOMINAL,
                                       margin=MarginOptions(scenarios=())), initial_state=x0)
    n0 = prob.value(prob.theta0)[1].size
    assert prob.add_margin("nominal")
    f, g = prob.value(prob.theta0)
    ev = prob.evaluate(prob.theta0)
    assert g.size == ev.g.size > n0
    assert f == pytest.approx(ev.f, rel=1e-9)
    np.testing.assert_allclose(g, ev.g, rtol=1e-7, atol=1e-9)
