"""The NLP's solvers: SciPy's SLSQP and IPOPT (CasADi ``nlpsol``), with exact gradients.

Both call :meth:`tuning.problem.TuningProblem.evaluate` (objective, constraints and their
exact gradients from one pass of the compiled rollouts, cached per theta). IPOPT sees
the problem through two CasADi callbacks (values, and the Jacobian from the same
evaluation), with a limited-memory Hessian; NaN from a trial point that diverges makes
it shorten the step. Both print one progress line per iteration and honour the tune's
wall-time bound (:class:`Clock`) and stop signals (Ctrl-C, SIGTERM, SIGHUP) at their
iteration boundaries. Each returns a :class:`SolveOutcome`.
"""

from __future__ import annotations

import contextlib
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import scipy.optimize

from tuning.options import TuningFailed, TuningOptions
from tuning.problem import Evaluation, TuningProblem

__all__ = ["Clock", "SolveOutcome", "solve_ipopt", "solve_slsqp", "SOLVERS"]


@dataclass(frozen=True, eq=False)
class SolveOutcome:
    """One solve: the point reached, the solver's status and whether it converged."""

    theta: np.ndarray
    status: str
    success: bool
    iterations: int
    stats: dict[str, Any] = field(default_factory=dict)


class Clock:
    """The wall-clock bound of a tune (``TuningOptions.max_time_s``), checked at the
    solvers' iteration boundaries, and the stop request a signal leaves in a callback."""

    def __init__(self, max_time_s: float | None):
        self.max_time_s = max_time_s
        self.deadline = None if max_time_s is None else time.perf_counter() + max_time_s
        self.interrupted = False

    def expired(self) -> bool:
        return self.deadline is not None and time.perf_counter() > self.deadline

    def check(self, status: str = "", stats: dict[str, Any] | None = None) -> None:
        """Raise KeyboardInterrupt after a signal, TuningFailed past the bound."""
        if self.interrupted:
            raise KeyboardInterrupt
        if self.expired():
            raise TuningFailed(f"stopped at --max-time ({self.max_time_s:g} s of wall time) before"
                               f" the tune converged; allow more time, or fewer scenarios"
                               f" (--nominal) or a shorter --max-iter", "max_time",
                               {"solver_status": status, **(stats or {})})


@contextlib.contextmanager
def _signals_noted(clock: Clock) -> Iterator[None]:
    """While IPOPT runs: a stop signal whose handler raises (Ctrl-C's default, the CLI's
    SIGTERM/SIGHUP) is noted on ``clock`` first, because CasADi turns the exception into
    an IPOPT status (NonIpopt_Exception_Thrown) that would read as a solver failure."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous: dict[int, Any] = {}

    def handler(signum: int, frame: Any) -> None:
        clock.interrupted = True
        previous[signum](signum, frame)

    for sig in (signal.SIGINT, signal.SIGTERM, signal.SIGHUP):
        h = signal.getsignal(sig)
        if callable(h):
            previous[sig] = h
            signal.signal(sig, handler)
    try:
        yield
    finally:
        for signum, h in previous.items():
            signal.signal(signum, h)


class _NLPFunction(ca.Callback):
    """theta -> (f, g) for IPOPT, with the exact Jacobian from the same evaluation."""

    def __init__(self, problem: TuningProblem, ng: int, clock: Clock,
                 name: str = "tuning_nlp"):
        ca.Callback.__init__(self)
        self.problem, self.nth, self.ng, self.clock = problem, problem.tmap.n_theta, ng, clock
        self._jac: _NLPJacobian | None = None
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 1

    def get_n_out(self) -> int:
        return 2

    def get_name_in(self, i: int) -> str:
        return "theta"

    def get_name_out(self, i: int) -> str:
        return ("f", "g")[i]

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.nth)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1) if i == 0 else ca.Sparsity.dense(self.ng)

    def eval(self, arg: list[Any]) -> list[Any]:
        # A signal here must not become a CasADi exception (and its warning lines): note it
        # and answer NaN, which ends IPOPT at once (solve_ipopt raises it again).
        if not self.clock.interrupted:
            try:
                ev = self.problem.evaluate(np.asarray(arg[0]).ravel())
                return [ev.f, ev.g]
            except KeyboardInterrupt:
                self.clock.interrupted = True
        return [np.nan, np.full(self.ng, np.nan)]

    def has_jacobian(self) -> bool:
        return True

    def get_jacobian(self, name: str, inames: list[str], onames: list[str], opts: dict[str, Any]
                     ) -> ca.Function:
        self._jac = _NLPJacobian(self.problem, self.ng, name, inames, onames, self.clock)
        return self._jac


class _NLPJacobian(ca.Callback):
    def __init__(self, problem: TuningProblem, ng: int, name: str, inames: list[str],
                 onames: list[str], clock: Clock):
        ca.Callback.__init__(self)
        self.problem, self.nth, self.ng, self.clock = problem, problem.tmap.n_theta, ng, clock
        self.inames, self.onames = inames, onames
        self.construct(name, {"enable_fd": False})

    def get_n_in(self) -> int:
        return 3

    def get_n_out(self) -> int:
        return 2

    def get_name_in(self, i: int) -> str:
        return self.inames[i]

    def get_name_out(self, i: int) -> str:
        return self.onames[i]

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return [ca.Sparsity.dense(self.nth), ca.Sparsity.dense(1), ca.Sparsity.dense(self.ng)][i]

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(1, self.nth) if i == 0 else ca.Sparsity.dense(self.ng, self.nth)

    def eval(self, arg: list[Any]) -> list[Any]:
        if not self.clock.interrupted:
            try:
                ev = self.problem.evaluate(np.asarray(arg[0]).ravel())
                return [ev.grad_f.reshape(1, -1), ev.jac_g]
            except KeyboardInterrupt:
                self.clock.interrupted = True
        return [np.full((1, self.nth), np.nan), np.full((self.ng, self.nth), np.nan)]


def solve_ipopt(problem: TuningProblem, theta0: np.ndarray, options: TuningOptions,
                say: Callable[[str], None], clock: Clock) -> SolveOutcome:
    """IPOPT from ``theta0`` (limited-memory Hessian, ``options.ipopt_options`` on top)."""
    ng = problem.evaluate(theta0).g.size
    fun = _NLPFunction(problem, ng, clock)
    th = ca.MX.sym("theta", problem.tmap.n_theta)
    f, g = fun(th)
    ipopt = {"max_iter": options.max_iter, "tol": options.tol,
             "acceptable_tol": options.acceptable_tol, "acceptable_iter": 3,
             "hessian_approximation": "limited-memory", "print_level": 0, "sb": "yes",
             "theta_max_fact": 0.05,
             # A longer quasi-Newton memory than IPOPT's 6: measured on the default
             # structure (8 scenarios, margin), Solve_Succeeded in 49 iterations where the
             # default history ended in Restoration_Failed after 87 (or reached only the
             # acceptable level, depending on the gradient's last bits); the paper's law: 9
             # iterations either way (bench/bench_tuning.py).
             "limited_memory_max_history": 20,
             **options.ipopt_options}
    iters: list[int] = []

    def report(k: int, fk: float, gk: np.ndarray) -> None:
        iters.append(k)
        say(f"  iteration {k:3d}: {_objective_text(fk)}, " + _worst(problem, gk))

    printer = _IterationPrinter(problem.tmap.n_theta, ng, report, clock)
    solver = ca.nlpsol("tuning", "ipopt", {"x": th, "f": f, "g": g},
                       {"ipopt": ipopt, "print_time": False, "iteration_callback": printer,
                        "show_eval_warnings": False})
    with _signals_noted(clock):
        sol = solver(x0=theta0, lbx=problem.lbx, ubx=problem.ubx, lbg=-np.inf, ubg=0.0)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if printer.interrupted or clock.interrupted:
        raise KeyboardInterrupt
    clock.check(status, _plain(stats))  # the printer stopped IPOPT at the time bound
    if status == "User_Requested_Stop":
        raise KeyboardInterrupt
    ok = bool(stats.get("success", False))
    return SolveOutcome(np.asarray(sol["x"]).ravel(), status, ok,
                        int(stats.get("iter_count", -1)), _plain(stats))


def solve_slsqp(problem: TuningProblem, theta0: np.ndarray, options: TuningOptions,
                say: Callable[[str], None], clock: Clock) -> SolveOutcome:
    """SciPy's SLSQP from ``theta0`` (the constraints g <= 0 as ``ineq``: -g >= 0)."""

    def fun(th: np.ndarray) -> tuple[float, np.ndarray]:
        ev = problem.evaluate(th)
        if not np.isfinite(ev.f):
            return 1e6, np.zeros_like(th)  # a diverged trial: far worse than any design
        return ev.f, ev.grad_f

    def cons(th: np.ndarray) -> np.ndarray:
        g = problem.evaluate(th).g
        return -np.where(np.isfinite(g), g, 1e3)

    # The progress line is the accepted iterate's. SLSQP asks for the constraints' Jacobian
    # at the start and at each point its line search accepts, and nowhere else; its callback
    # runs when an iteration starts, at the line search's first trial point (a full step that
    # may be rejected: reported there, a trial into a diverging region read as an iterate
    # at +inf).
    accepted: list[bytes] = []

    def accept(th: np.ndarray) -> Evaluation:
        ev = problem.evaluate(th)
        key = np.asarray(th, dtype=float).tobytes()
        if accepted and key == accepted[-1]:
            return ev
        if accepted:  # the first request is the start's
            say(f"  iteration {len(accepted):3d}: {_objective_text(ev.f)}, "
                + _worst(problem, ev.g))
        accepted.append(key)
        return ev

    def cons_jac(th: np.ndarray) -> np.ndarray:
        jg = accept(th).jac_g
        return -np.where(np.isfinite(jg), jg, 0.0)

    def callback(th: np.ndarray) -> None:
        clock.check()

    res = scipy.optimize.minimize(fun, theta0, jac=True, method="SLSQP",
                                  bounds=list(zip(problem.lbx, problem.ubx, strict=True)),
                                  constraints=[{"type": "ineq", "fun": cons, "jac": cons_jac}],
                                  callback=callback,
                                  options={"maxiter": options.max_iter, "ftol": options.tol})
    accept(np.asarray(res.x, dtype=float))  # the last accepted point: no Jacobian asked there
    status = str(res.message)
    return SolveOutcome(np.asarray(res.x), status, bool(res.success), int(res.nit),
                        {"message": res.message})


class _IterationPrinter(ca.Callback):
    """IPOPT iteration callback: one progress line per iteration; Ctrl-C stops the solve."""

    def __init__(self, nx: int, ng: int, report: Callable[[int, float, np.ndarray], None],
                 clock: Clock):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.report, self.k, self.clock = nx, ng, report, 0, clock
        self.interrupted = False
        self.construct("tuning_progress", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: list[Any]) -> list[Any]:
        names = [ca.nlpsol_out(i) for i in range(ca.nlpsol_n_out())]
        try:
            self.report(self.k, float(arg[names.index("f")]),
                        np.asarray(arg[names.index("g")]).ravel())
        except KeyboardInterrupt:
            self.interrupted = True
            return [1]  # non-zero: IPOPT stops with User_Requested_Stop
        self.k += 1
        return [1 if self.clock.expired() else 0]  # past --max-time: stop (solve_ipopt says so)


def _objective_text(f: float) -> str:
    if not np.isfinite(f):
        return "objective not finite (a scenario diverged at this point; the solver backs off)"
    return f"objective {f:.4g} (relative to the start)"


def _worst(problem: TuningProblem, g: np.ndarray) -> str:
    if not g.size:
        return "no constraints"
    labels = problem.labels()
    gg = np.where(np.isfinite(g), g, np.inf)
    i = int(np.argmax(gg))
    state = "holds" if gg[i] <= 1e-6 else "violated"
    return f"tightest constraint {gg[i]:+.3g} ({labels[i] if i < len(labels) else i}, {state})"




def _plain(stats: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in stats.items() if isinstance(v, bool | int | float | str)}


#: The solvers by name (``TuningOptions.solver``; "auto" runs SLSQP, then IPOPT).
SOLVERS: dict[str, Callable[[TuningProblem, np.ndarray, TuningOptions, Callable[[str], None],
                             Clock], SolveOutcome]] = {"slsqp": solve_slsqp, "ipopt": solve_ipopt}
