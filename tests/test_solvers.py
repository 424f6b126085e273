"""tuning.solvers: SLSQP and IPOPT reach the same optimum, non-convergence and the time bound are failures."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from backstep.controller import BacksteppingController
from tuning import tune
from tuning.options import TuningFailed, TuningOptions
from tuning.problem import Evaluation
from tuning.scenarios import NOMINAL


@pytest.mark.slow
def test_a_tune_past_its_time_bound_fails_at_an_iteration(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    lines: list[str] = []
    with pytest.raises(TuningFailed, match="stopped at --max-time") as exc:
        tune(rig, BacksteppingController(case1), ref,
             TuningOptions(duration_s=0.1, scenarios=NOMINAL, solver="ipopt", max_time_s=1e-3),
             initial_state=x0, progress=lines.append)
    assert exc.value.status == "max_time"
    # stopped before any solver iteration ran (the bound had passed when IPOPT was to start)
    assert not any("iteration" in ln for ln in lines)


@pytest.mark.slow
def test_non_convergence_is_a_failure(rig, case1, ref, x0):  # type: ignore[no-untyped-def]
    with pytest.raises(TuningFailed, match="did not converge: Maximum_Iterations_Exceeded") as exc:
        tune(rig, BacksteppingController(case1), ref,
             TuningOptions(duration_s=0.1, max_iter=1, scenarios=NOMINAL, solver="ipopt"),
             initial_state=x0)
    assert exc.value.status == "Maximum_Iterations_Exceeded"


@pytest.mark.slow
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


def test_the_clock_fails_past_its_bound_and_raises_a_noted_signal():
    from tuning.solvers import Clock

    Clock(None).check()  # no bound: never expires
    clock = Clock(1e-9)
    assert clock.expired()
    with pytest.raises(TuningFailed, match="stopped at --max-time") as exc:
        clock.check("Solve_Succeeded", {"iter_count": 3})
    assert exc.value.status == "max_time" and exc.value.stats["solver_status"] == "Solve_Succeeded"
    clock.interrupted = True
    with pytest.raises(KeyboardInterrupt):
        clock.check()


class _CliffProblem:
    """min (t - 3)^2 subject to t^3/8 - 1 <= 0, the constraint +inf beyond t = 4 (a trial
    point whose run diverges). From t = 0 the linearised constraint is flat, so SLSQP's first
    full step goes to t = 6, into the cliff, and its line search backs off."""

    lbx = np.array([-10.0])
    ubx = np.array([10.0])

    def __init__(self) -> None:
        self.seen: list[float] = []

    def labels(self) -> tuple[str, ...]:
        return ("cliff",)

    def evaluate(self, th: np.ndarray) -> Evaluation:
        t = float(np.asarray(th).ravel()[0])
        self.seen.append(t)
        g = np.array([t**3 / 8 - 1 if t <= 4 else np.inf])
        jg = np.array([[3 * t**2 / 8 if t <= 4 else np.nan]])
        return Evaluation(f=(t - 3) ** 2, grad_f=np.array([2 * (t - 3)]), g=g, jac_g=jg,
                          labels=("cliff",), raw={})


def test_slsqp_reports_its_accepted_iterates_not_line_search_trials():
    from tuning.solvers import Clock, solve_slsqp

    prob = _CliffProblem()
    lines: list[str] = []
    out = solve_slsqp(prob, np.array([0.0]), TuningOptions(), lines.append,  # type: ignore[arg-type]
                      Clock(None))
    assert out.success and out.theta[0] == pytest.approx(2.0, abs=1e-4)
    assert any(t > 4 for t in prob.seen)  # a trial went over the cliff ...
    assert lines and not any("inf" in ln for ln in lines)  # ... and was never reported
    assert lines[-1].startswith("  iteration") and "+" in lines[-1]
    assert len(lines) == out.iterations or len(lines) == out.iterations - 1
