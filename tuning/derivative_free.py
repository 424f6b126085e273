"""The derivative-free baseline: SciPy's Nelder-Mead on the same compiled problem.

Same scenarios, same objective and constraints as the NLP, evaluated by the same
compiled rollouts without their sensitivities (:meth:`TuningProblem.value`, called
through ``Function.buffer``: as fast as this problem can be evaluated). The constraints
enter as a quadratic penalty on their excess (weight 1e3 on the O(1)-scaled
constraints: not exact, so the result's worst constraint is reported with it); a point
that diverges costs more than any other; the bounds are enforced by clipping.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from tuning.problem import TuningProblem

__all__ = ["DerivativeFreeResult", "nelder_mead"]


@dataclass(frozen=True)
class DerivativeFreeResult:
    theta: np.ndarray
    gains: tuple[float, ...]
    objective: float
    worst_constraint: float
    evaluations: int
    wall_time_s: float
    converged: bool
    message: str


def nelder_mead(problem: TuningProblem, *, max_evaluations: int = 2000,
                penalty: float = 1e3) -> DerivativeFreeResult:
    """Minimise the tuning objective with Nelder-Mead (bounds by clipping)."""
    t0 = time.perf_counter()
    lo, hi = problem.lbx, problem.ubx
    free = lo < hi

    def full(z: np.ndarray) -> np.ndarray:
        th = problem.theta0.copy()
        th[free] = z
        return np.clip(th, lo, hi)

    def cost(z: np.ndarray) -> float:
        f, g = problem.value(full(z))
        if not (np.isfinite(f) and np.all(np.isfinite(g))):
            return 1e12
        return f + penalty * float(np.sum(np.maximum(g, 0.0) ** 2))

    res = scipy.optimize.minimize(cost, problem.theta0[free], method="Nelder-Mead",
                                  options={"maxfev": max_evaluations, "xatol": 1e-4,
                                           "fatol": 1e-6, "adaptive": True})
    th = full(res.x)
    gains, _ = problem.decode(th)
    f, g = problem.value(th)
    return DerivativeFreeResult(
        theta=th, gains=tuple(float(v) for v in gains), objective=float(f) * problem.J0,
        worst_constraint=float(np.max(g)) if g.size else 0.0, evaluations=int(res.nfev),
        wall_time_s=time.perf_counter() - t0, converged=bool(res.success),
        message=str(res.message))
