"""Multiple shooting on a model of :mod:`backstep.identification.model` (CasADi + IPOPT).

The log is cut into intervals of ``m`` samples (2 ms); each interval starts from its own
state (decision variables, scaled), is integrated sample by sample with RK4 (command held,
measured force or velocity linear between samples) and must end where the next one starts.
The objective is half the sum of squared residuals of the measured outputs, each divided by
its sensor noise (1 sigma, ADC steps included); the parameters are scaled (log or
normalised, :class:`~backstep.identification.model.ParameterSpec`).

Structure apart from values: the NLP depends only on the model, ``m``, the sample period
and the number of intervals ``N``; the data (commands, measurements, weights, start values,
scales, V_t) are its parameters. It is built once per structure and kept
(:func:`shooting_problem`). Building IPOPT's derivatives of an N-fold map by CasADi's AD took
6 s at N = 1000 (and grew faster than N) and 0.3 s per Hessian evaluation, so the gradient,
the constraint Jacobian and a Gauss-Newton Hessian are assembled here from the per-interval
blocks (each a small SX Function mapped over the intervals, derivatives by AD) through fixed
sparsity patterns: 0.2 s to build at N = 1000.

The Gauss-Newton Hessian J_r' J_r leaves out the residuals' and the constraints' curvature;
at a fit to noise level both are small against J_r' J_r (measured: 5-6 iterations from the
equation-error start). Standard errors come from the same J_r at the optimum, on the
constraint manifold (a Schur complement of the banded state block, see ``_covariance``),
scaled by the residual variance.

Examples
--------
>>> from backstep.identification.model import physical_model
>>> prob = shooting_problem(physical_model(), 10, 2e-4, 50)
>>> prob.n_w, prob.solver.name()                  # 13 parameters + 5 states x 50 intervals
(263, 'identify_physical_50')
>>> shooting_problem(physical_model(), 10, 2e-4, 50) is prob   # built once per structure
True
"""

from __future__ import annotations

import contextlib
import functools
import math
import signal
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.sparse
import scipy.sparse.linalg

from backstep.errors import SolverFailed
from backstep.identification.model import (
    N_PARAMETERS,
    PARAMETERS,
    IdentificationModel,
    ModelName,
    decode_parameters,
    interval_functions,
    model_by_name,
    parameter_bounds,
)

__all__ = ["ShootingProblem", "ShootingData", "ShootingFit", "shooting_problem", "solve",
           "start_cost", "relative_errors", "ACCEPTED_STATUSES"]

#: IPOPT statuses accepted as converged.
ACCEPTED_STATUSES = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


def _block_pattern(rows_of: np.ndarray, cols_of: np.ndarray, shape: tuple[int, int]
                   ) -> tuple[ca.Sparsity, np.ndarray, np.ndarray]:
    """A CCS pattern from (row, col) entries that may repeat; returns (pattern, the unique
    entry each input entry adds to, order of unique entries)."""
    key = cols_of.astype(np.int64) * shape[0] + rows_of
    unique, inverse = np.unique(key, return_inverse=True)
    rows = (unique % shape[0]).astype(np.int64)
    cols = (unique // shape[0]).astype(np.int64)
    colind = np.searchsorted(cols, np.arange(shape[1] + 1))
    return ca.Sparsity(shape[0], shape[1], colind.tolist(), rows.tolist()), inverse, unique


def _scatter(values: ca.MX, inverse: np.ndarray, n_unique: int) -> ca.MX:
    """Sum ``values`` (a column) into ``n_unique`` entries by ``inverse`` (a constant matrix)."""
    S = ca.DM(ca.Sparsity.triplet(n_unique, inverse.size, inverse.tolist(),
                                  list(range(inverse.size))), 1.0)
    return ca.mtimes(S, values)


@dataclass(frozen=True, eq=False)
class ShootingProblem:
    """The NLP for one structure: ``solver`` (nlpsol) and the pieces for standard errors."""

    model: IdentificationModel
    samples_per_interval: int
    sample_period_s: float
    intervals: int
    solver: ca.Function
    objective: ca.Function
    gauss_newton: ca.Function
    constraint_jacobian: ca.Function
    predict: ca.Function
    build_time_s: float

    @property
    def n_w(self) -> int:
        return N_PARAMETERS + self.model.n_states * self.intervals


@functools.lru_cache(maxsize=8)
def _problem(name: ModelName, m: int, h: float, N: int, max_iter: int, max_wall_s: float,
             tol: float) -> ShootingProblem:
    t0 = time.perf_counter()
    model = model_by_name(name)
    nx, ny, nth = model.n_states, model.n_outputs, N_PARAMETERS
    blocks = interval_functions(model, m, h)
    nz = blocks.n_z
    nw = nth + nx * N
    ng = nx * (N - 1)
    w = ca.MX.sym("w", nw)
    U = ca.MX.sym("U", m, N)
    Wx = ca.MX.sym("Wx", m + 1, N)
    Y = ca.MX.sym("Y", ny * m, N)
    wt = ca.MX.sym("wt", ny)
    p_ref = ca.MX.sym("p_ref", nth)
    x_scale = ca.MX.sym("x_scale", nx)
    Vt = ca.MX.sym("Vt")
    P = ca.vertcat(ca.vec(U), ca.vec(Wx), ca.vec(Y), wt, p_ref, x_scale, Vt)
    theta = w[:nth]
    X = ca.reshape(w[nth:], nx, N)
    Z = ca.vertcat(ca.repmat(theta, 1, N), X)
    data = [U, Wx, Y, ca.repmat(wt, 1, N), ca.repmat(p_ref, 1, N), ca.repmat(x_scale, 1, N),
            ca.repmat(Vt, 1, N)]

    def mapped(f: ca.Function) -> ca.Function:
        return f.map(N, "serial")

    cost, x_end = mapped(blocks.value)(Z, *data)
    f = ca.sum2(cost)
    g = ca.vec(x_end[:, :-1] - X[:, 1:])
    grads = mapped(blocks.gradient)(Z, *data)
    grad_f = ca.vertcat(ca.sum2(grads[:nth, :]), ca.vec(grads[nth:, :]))

    def global_index(local: np.ndarray, interval: np.ndarray) -> np.ndarray:
        """Index in w of entry ``local`` of z in ``interval``."""
        return np.where(local < nth, local, nth + nx * interval + (local - nth))

    # Constraint Jacobian: d x_end_i / d z_i (nx x nz, column-major per block) and -I on X_(i+1).
    i_idx, c_idx, r_idx = np.meshgrid(np.arange(N - 1), np.arange(nz), np.arange(nx), indexing="ij")
    rows = (nx * i_idx + r_idx).ravel()
    cols = global_index(c_idx, i_idx).ravel()
    src = (i_idx * nx * nz + c_idx * nx + r_idx).ravel()
    eye_i, eye_r = np.meshgrid(np.arange(N - 1), np.arange(nx), indexing="ij")
    rows = np.r_[rows, (nx * eye_i + eye_r).ravel()]
    cols = np.r_[cols, (nth + nx * (eye_i + 1) + eye_r).ravel()]
    src = np.r_[src, np.full(eye_i.size, N * nx * nz)]
    jac_sp, jac_inv, _ = _block_pattern(rows, cols, (ng, nw))
    jac_blocks = mapped(blocks.jacobian)(Z, *data)
    jac_values = ca.vertcat(ca.vec(jac_blocks), -1.0)[src.tolist()]
    jac_g = ca.sparsity_cast(_scatter(jac_values, jac_inv, jac_sp.nnz()), jac_sp)

    # Gauss-Newton Hessian, upper triangle: blocks J_r' J_r of every interval summed.
    hi, hc, hr = np.meshgrid(np.arange(N), np.arange(nz), np.arange(nz), indexing="ij")
    upper = (hr <= hc).ravel()
    h_rows = global_index(hr, hi).ravel()[upper]
    h_cols = global_index(hc, hi).ravel()[upper]
    h_src = (hi * nz * nz + hc * nz + hr).ravel()[upper]
    hess_sp, hess_inv, _ = _block_pattern(h_rows, h_cols, (nw, nw))
    gn_blocks = mapped(blocks.gauss_newton)(Z, *data)
    gn = ca.sparsity_cast(_scatter(ca.vec(gn_blocks)[h_src.tolist()], hess_inv, hess_sp.nnz()),
                          hess_sp)
    lam_f = ca.MX.sym("lam_f")
    lam_g = ca.MX.sym("lam_g", ng)
    opts = {
        "ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
        "ipopt.max_iter": max_iter, "ipopt.max_wall_time": max_wall_s, "ipopt.tol": tol,
        "grad_f": ca.Function("id_grad_f", [w, P], [f, grad_f], ["x", "p"], ["f", "grad_f"]),
        "jac_g": ca.Function("id_jac_g", [w, P], [g, jac_g], ["x", "p"], ["g", "jac_g_x"]),
        "hess_lag": ca.Function("id_hess_lag", [w, P, lam_f, lam_g], [lam_f * gn],
                                ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"]),
    }
    solver = ca.nlpsol(f"identify_{name}_{N}", "ipopt", {"x": w, "f": f, "g": g, "p": P}, opts)
    yhat = mapped(blocks.predict)(Z, *data)
    return ShootingProblem(
        model=model, samples_per_interval=m, sample_period_s=h, intervals=N, solver=solver,
        objective=ca.Function("id_objective", [w, P], [f, ca.norm_inf(g)], ["w", "p"],
                              ["f", "g_inf"]),
        gauss_newton=ca.Function("id_gauss_newton", [w, P], [gn], ["w", "p"], ["gn"]),
        constraint_jacobian=ca.Function("id_jac", [w, P], [jac_g], ["w", "p"], ["jac"]),
        predict=ca.Function("id_predict", [w, P], [yhat], ["w", "p"], ["yhat"]),
        build_time_s=time.perf_counter() - t0,
    )


def shooting_problem(model: IdentificationModel, samples_per_interval: int,
                     sample_period_s: float, intervals: int, *, max_iter: int = 100,
                     max_wall_s: float = 120.0, tol: float = 1e-8) -> ShootingProblem:
    """The multiple-shooting NLP for this structure (built once per process, then reused).

    ``max_iter`` and ``max_wall_s`` bound IPOPT; ``tol`` is its (scaled) tolerance.
    """
    if intervals < 2:
        raise ValueError(f"multiple shooting needs >= 2 intervals, got {intervals}")
    return _problem(model.name, int(samples_per_interval), float(sample_period_s),
                    int(intervals), int(max_iter), float(max_wall_s), float(tol))


@dataclass(frozen=True, eq=False)
class ShootingData:
    """The numbers of one fit, arranged per interval (see :func:`ShootingData.build`)."""

    U: np.ndarray            # (m, N) command, V
    W: np.ndarray            # (m + 1, N) measured force N or velocity m/s
    Y: np.ndarray            # (n_y m, N) measured outputs, SI, sample-major
    weights: np.ndarray      # (n_y,) 1/sigma, 0 for a signal not fitted
    p_ref: np.ndarray
    x_scale: np.ndarray
    total_volume_m3: float

    @property
    def vector(self) -> np.ndarray:
        return np.r_[self.U.ravel(order="F"), self.W.ravel(order="F"), self.Y.ravel(order="F"),
                     self.weights, self.p_ref, self.x_scale, self.total_volume_m3]

    @classmethod
    def build(cls, m: int, command: np.ndarray, exogenous: np.ndarray, outputs: np.ndarray,
              weights: np.ndarray, p_ref: np.ndarray, x_scale: np.ndarray,
              total_volume_m3: float) -> ShootingData:
        """From per-sample signals (``outputs`` (n_y, n)); uses N = (n - 1) // m intervals."""
        n = command.size
        N = (n - 1) // m
        ny = outputs.shape[0]
        U = command[:N * m].reshape(N, m).T
        idx = np.arange(N)[None, :] * m + np.arange(m + 1)[:, None]
        W = exogenous[idx]
        Y = outputs[:, :N * m].reshape(ny, N, m).transpose(2, 0, 1).reshape(m * ny, N)
        return cls(U, W, Y, np.asarray(weights, float), p_ref, x_scale, total_volume_m3)


@dataclass(frozen=True, eq=False)
class ShootingFit:
    """The optimum: parameters (SI), their covariance (free ones; 0 for fixed), the states."""

    parameters: np.ndarray
    covariance: np.ndarray
    free: np.ndarray
    at_bound: tuple[str, ...]
    states: np.ndarray          # (n_x, N) SI, at the interval starts
    predicted: np.ndarray       # (n_y, N m) SI
    cost: float
    n_residuals: int
    residual_variance: float
    status: str
    iterations: int
    solve_time_s: float
    build_time_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"cost": self.cost, "n_residuals": self.n_residuals,
                "residual_variance": self.residual_variance, "status": self.status,
                "iterations": self.iterations, "solve_time_s": self.solve_time_s,
                "build_time_s": self.build_time_s}


def _to_scipy(M: ca.DM) -> scipy.sparse.csc_matrix:
    sp = M.sparsity()
    r, c = sp.get_triplet()
    return scipy.sparse.csc_matrix((np.asarray(M.nonzeros()), (r, c)), shape=M.shape)


@contextlib.contextmanager
def _interrupts_recorded() -> Iterator[list[int]]:
    """Record SIGINT while IPOPT runs (CasADi stops IPOPT on it and reports a status)."""
    received: list[int] = []
    if threading.current_thread() is not threading.main_thread():
        yield received
        return

    def handler(signum: int, frame: Any) -> None:
        received.append(signum)
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGINT, handler)
    try:
        yield received
    finally:
        signal.signal(signal.SIGINT, previous)


def start_cost(problem: ShootingProblem, data: ShootingData, theta: np.ndarray, x0: np.ndarray
               ) -> float:
    """The objective plus the continuity violation (scaled, as the NLP sees it) at a start."""
    out = problem.objective(np.r_[theta, np.asarray(x0, float).ravel(order="F")], data.vector)
    return float(out[0]) + float(out[1])


def solve(problem: ShootingProblem, data: ShootingData, theta0: np.ndarray, x0: np.ndarray,
          fixed: np.ndarray) -> ShootingFit:
    """Solve from ``theta0`` and scaled node states ``x0`` (n_x, N); ``fixed`` (bool per
    parameter) pins those at theta0.

    Raises
    ------
    SolverFailed
        If IPOPT does not converge (status not in :data:`ACCEPTED_STATUSES`) or a free log
        parameter ends on its bound (the log does not determine it, or the start is wrong).
    KeyboardInterrupt
        If IPOPT was interrupted.
    """
    nth = N_PARAMETERS
    model = problem.model
    lb, ub = parameter_bounds()
    theta0 = np.clip(theta0, lb, ub)
    lb = np.where(fixed, theta0, lb)
    ub = np.where(fixed, theta0, ub)
    nw = problem.n_w
    lbx = np.r_[lb, np.full(nw - nth, -np.inf)]
    ubx = np.r_[ub, np.full(nw - nth, np.inf)]
    w0 = np.r_[theta0, np.asarray(x0, float).ravel(order="F")]
    pv = data.vector
    t0 = time.perf_counter()
    with _interrupts_recorded() as interrupted:
        try:
            sol = problem.solver(x0=w0, p=pv, lbx=lbx, ubx=ubx, lbg=0.0, ubg=0.0)
        except RuntimeError as exc:
            if interrupted:
                raise KeyboardInterrupt from None
            raise SolverFailed(f"IPOPT failed inside the multiple-shooting fit: {exc}") from None
    if interrupted:  # CasADi turns Ctrl-C into an IPOPT status: make it an interrupt again
        raise KeyboardInterrupt
    elapsed = time.perf_counter() - t0
    stats = problem.solver.stats()
    status = str(stats.get("return_status", "unknown"))
    iterations = int(stats.get("iter_count", -1))
    if status not in ACCEPTED_STATUSES:
        raise SolverFailed(f"multiple shooting did not converge: IPOPT {status} after"
                           f" {iterations} iterations ({elapsed:.1f} s)")
    w_opt = np.asarray(sol["x"]).ravel()
    theta = w_opt[:nth]
    free = ~np.asarray(fixed, bool)
    log_scaled = np.array([s.scaling in ("log", "offset") for s in PARAMETERS])
    margin = 1e-4
    at_low = free & (theta <= lb + margin)
    at_high = free & (theta >= ub - margin)
    if np.any(log_scaled & (at_low | at_high)):
        names = [PARAMETERS[i].name for i in np.nonzero(log_scaled & (at_low | at_high))[0]]
        raise SolverFailed(f"multiple shooting ended on the bound of {', '.join(names)} (a factor"
                           f" 5 from the start, or 20 times an offset's scale): the log does not"
                           f" determine it or the start is wrong; IPOPT said {status}")
    at_bound = tuple(PARAMETERS[i].name for i in np.nonzero(at_low | at_high)[0])
    p = decode_parameters(theta, data.p_ref)
    yhat = np.asarray(problem.predict(w_opt, pv))
    ny, m, N = model.n_outputs, problem.samples_per_interval, problem.intervals
    # yhat row k n_y + j, column i -> predicted[j, i m + k]
    predicted = yhat.reshape(ny, m, N, order="F").transpose(0, 2, 1).reshape(ny, N * m)
    n_res = int(np.count_nonzero(data.weights) * m * N)
    cost = float(sol["f"])
    estimable = free & ~(at_low | at_high)
    dof = max(n_res - int(estimable.sum()) - model.n_states, 1)
    s2 = 2 * cost / dof
    cov = _covariance(problem, w_opt, pv, estimable) * s2
    # Back to SI: dp = p dtheta (log) or p_ref dtheta (linear, offset).
    jac = np.array([p[i] if s.scaling == "log" else data.p_ref[i] for i, s in enumerate(PARAMETERS)])
    cov_si = cov * np.outer(jac, jac)
    states = w_opt[nth:].reshape(model.n_states, N, order="F") * data.x_scale[:, None]
    return ShootingFit(p, cov_si, estimable, at_bound, states, predicted, cost, n_res, s2, status,
                       iterations, elapsed, problem.build_time_s)


def _covariance(problem: ShootingProblem, w: np.ndarray, pv: np.ndarray, free: np.ndarray
                ) -> np.ndarray:
    """(J_r' J_r)^-1 on the continuity constraints' null space, theta block (unit variance).

    The KKT matrix [[H, G'], [G, 0]] (H = J_r' J_r over the free parameters and all
    states, G the continuity Jacobian) has a dense border (the parameters touch every
    interval), which made a direct sparse LU fill in (1.8 s at N = 800). The states and
    multipliers are eliminated instead: M = [[H_xx, G_x'], [G_x, 0]] is banded, and the
    parameters' information is the Schur complement S = H_tt - R' M^-1 R with
    R = [H_xt; G_t] (0.02 s); the covariance is S^-1.
    """
    nth = N_PARAMETERS
    cov = np.zeros((nth, nth))
    t = np.nonzero(free)[0]
    if t.size == 0:
        return cov
    H = _to_scipy(problem.gauss_newton(w, pv))
    H = (H + scipy.sparse.triu(H, 1).T).tocsr()
    G = _to_scipy(problem.constraint_jacobian(w, pv)).tocsc()
    s = np.arange(nth, problem.n_w)
    M = scipy.sparse.bmat([[H[s][:, s], G[:, s].T], [G[:, s], None]], format="csc")
    R = np.vstack([H[s][:, t].toarray(), G[:, t].toarray()])
    try:
        Z = scipy.sparse.linalg.splu(M).solve(R)
        S = H[t][:, t].toarray() - R.T @ Z
        block = np.linalg.inv(0.5 * (S + S.T))
    except (RuntimeError, np.linalg.LinAlgError) as exc:  # singular: something not determined
        raise SolverFailed(f"the fit's information matrix is singular ({exc}): some parameter"
                           f" or the initial state is not determined by this log") from None
    cov[np.ix_(t, t)] = 0.5 * (block + block.T)
    if not np.all(np.isfinite(cov)) or np.any(np.diag(cov) < 0):
        raise SolverFailed("the fit's covariance is not positive: some parameter is not"
                           " determined by this log")
    return cov


def relative_errors(fit: ShootingFit) -> np.ndarray:
    """1-sigma standard errors relative to the values (inf where a value is 0); offsets
    (null bias, asymmetry) relative to their scale instead (0.1 % and 1 %)."""
    se = np.sqrt(np.clip(np.diag(fit.covariance), 0, None))
    scale = np.array([s.scale_si if s.scaling == "offset" else math.nan for s in PARAMETERS])
    with np.errstate(divide="ignore", invalid="ignore"):
        rel = np.where(fit.parameters != 0, se / np.abs(fit.parameters), math.inf)
        rel = np.where(np.isnan(scale), rel, se / scale)
    return np.where(fit.free, rel, 0.0)
