"""The derivative-free baseline: scipy's Nelder-Mead on the same objective and limit.

The input limit enters as an exact penalty (squared excess over the limit, weighted so
that a violation always costs more than any objective gain); the same bounds are
enforced by clipping. Same objective Function, same scenarios as the NLP.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from backstep.compile import compiled
from tuning.nlp import TuningProblem

__all__ = ["DerivativeFreeResult", "nelder_mead"]


@dataclass(frozen=True)
class DerivativeFreeResult:
    theta: np.ndarray
    gains: tuple[float, ...]
    objective: float
    max_abs_u_V: float
    evaluations: int
    wall_time_s: float
    converged: bool
    message: str


def nelder_mead(problem: TuningProblem, *, max_evaluations: int = 2000,
                penalty: float = 1e3) -> DerivativeFreeResult:
    """Minimise the tuning objective with Nelder-Mead (bounds by clipping)."""
    t0 = time.perf_counter()
    J = compiled(problem.objective)
    U = compiled(problem.constraints)
    J0 = float(J(problem.theta0))
    lo, hi = problem.lbx, problem.ubx
    free = lo < hi

    def full(z: np.ndarray) -> np.ndarray:
        th = problem.theta0.copy()
        th[free] = z
        return np.clip(th, lo, hi)

    def cost(z: np.ndarray) -> float:
        th = full(z)
        j = float(J(th)) / J0
        excess = np.maximum(np.abs(np.asarray(U(th)).ravel()) - problem.u_limit, 0.0)
        val = j + penalty * float(np.sum((excess / problem.u_limit) ** 2))
        return val if np.isfinite(val) else 1e12

    res = scipy.optimize.minimize(cost, problem.theta0[free], method="Nelder-Mead",
                                  options={"maxfev": max_evaluations, "xatol": 1e-4,
                                           "fatol": 1e-6, "adaptive": True})
    th = full(res.x)
    gains, _ = problem.decode(th)
    return DerivativeFreeResult(
        theta=th, gains=tuple(float(g) for g in gains), objective=float(J(th)),
        max_abs_u_V=float(np.max(np.abs(np.asarray(U(th))))), evaluations=int(res.nfev),
        wall_time_s=time.perf_counter() - t0, converged=bool(res.success),
        message=str(res.message),
    )
