"""The stability margin as an NLP constraint, with its exact gradient.

:mod:`backstep.stability` defines the margin: the decay rate ``sigma = -ln(r)/(N T)`` of
the transition matrix ``Phi = J_(N-1) ... J_0`` over the steady-state window (r its
spectral radius), in the margin loop (gains x 1.25, one more sample of delay). The
spectral radius is not differentiable where two eigenvalues of different modulus cross
(measured here: the leading mode switches within a few per cent of gain, and IPOPT and
SLSQP then oscillate between feasible and unstable points), so the NLP constrains a
smooth upper bound instead: the Frobenius norm of Phi in scaled coordinates,
``r(Phi) <= ||D^-1 Phi D||_F``. ``-ln ||.||_F / (N T) >= sigma_min`` therefore
*guarantees* ``sigma >= sigma_min``; on the paper rig the bound is 10-30 1/s below the
spectral decay rate (the leading modes' eigenvector conditioning over a 5-period
window). Its gradient, exactly:

``d ln||Phi||_F = sum_k tr(A_k^T dJ_k B_k) / tr(A_k^T J_k B_k)``

with ``B_k = J_(k-1) ... J_0`` and ``A_k = (J_(N-1) ... J_(k+1))^T Phi`` (every term's
denominator equals ``||Phi||_F^2``, so the matrices may be rescaled freely as they are
propagated). ``dJ_k`` is the total derivative of the step's Jacobian along the
trajectory, ``d/dtheta + (d/dz) S_k`` with S_k the rollout's forward sensitivities: the
form ``tr(A^T J B)`` is differentiated by AD (``jtimes`` inside ``ca.gradient``), mapped
over the window, compiled.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from backstep.compile import map_columns
from backstep.plant import PlantModel
from backstep.rig import Rig
from backstep.simulation import closed_loop_step_function
from tuning.sensitivity import FLAGS, ThetaMap

__all__ = ["MarginValue", "margin_functions", "margin_value", "propagation_functions"]


@functools.lru_cache(maxsize=16)
def propagation_functions(nz: int, n: int) -> tuple[ca.Function, ca.Function]:
    """Sweeps over the window's (scaled) Jacobians, each step renormalised:
    forward ``B_(k+1) = J_k B_k / |J_k B_k|_max`` from ``B_0 = I`` (outputs every B_k, the
    last product and the sum of the log scales), and backward ``A_k = J_(k+1)^T A_(k+1)``
    from ``A_(N-1)`` (outputs every A_k). Jacobians come as one (nz, nz n) matrix."""
    B = ca.SX.sym("B", nz, nz)
    J = ca.SX.sym("J", nz, nz)
    ls = ca.SX.sym("ls")
    P = ca.mtimes(J, B)
    sc = ca.mmax(ca.fabs(P))
    fwd_step = ca.Function("fwd", [B, ls, J], [P / sc, ls + ca.log(sc), B])
    fwd = fwd_step.mapaccum("window_forward", n, 2)
    A = ca.SX.sym("A", nz, nz)
    Q = ca.mtimes(J.T, A)
    bwd_step = ca.Function("bwd", [A, J], [Q / ca.mmax(ca.fabs(Q)), A])
    bwd = bwd_step.mapaccum("window_backward", n, 1)
    return fwd, bwd


def _call(f: ca.Function, *args: np.ndarray) -> list[np.ndarray]:
    """``f`` compiled, on numpy arrays through a buffer (no DM conversion)."""
    from backstep.compile import BufferedFunction, compiled

    key = id(f)
    if key not in _BUFFERS:
        _BUFFERS[key] = (f, BufferedFunction(compiled(f, flags=FLAGS)))
    call = _BUFFERS[key][1]
    outs = [np.zeros((f.size1_out(i), f.size2_out(i)), order="F") for i in range(f.n_out())]
    call([np.asfortranarray(np.atleast_1d(np.asarray(a, dtype=float))) for a in args], outs)
    return outs


_BUFFERS: dict[int, tuple[ca.Function, Any]] = {}


@dataclass(frozen=True)
class MarginValue:
    """The window's spectral radius and Frobenius bound (ln), the bound's gradient."""

    log_radius: float
    log_bound: float
    grad_log_bound: np.ndarray
    window_s: float

    @property
    def decay_rate_per_s(self) -> float:
        """From the spectral radius (the margin as defined)."""
        return -self.log_radius / self.window_s

    @property
    def guaranteed_decay_rate_per_s(self) -> float:
        """From the Frobenius bound (what the NLP constrains; <= the decay rate)."""
        return -self.log_bound / self.window_s


@functools.lru_cache(maxsize=32)
def margin_functions(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap
                     ) -> tuple[ca.Function, ca.Function]:
    """(Jacobian of the step in z, gradient of the bilinear forms) as SX Functions."""
    step = closed_loop_step_function(plant, structure, rig, substeps=2, saturate=False)
    nxp, nxc = step.size1_in(0), step.size1_in(1)
    nz, nth = nxp + nxc, tmap.n_theta
    z = ca.SX.sym("z", nz)
    k = ca.SX.sym("k")
    yr = ca.SX.sym("yr", step.size1_in(3))
    theta = ca.SX.sym("theta", nth)
    gamma = ca.SX.sym("gamma")
    pc = ca.SX.sym("pc", step.size1_in(8))
    pp = ca.SX.sym("pp", step.size1_in(9))
    C, sched = tmap.symbolic(theta)
    out = step(z[:nxp], z[nxp:], k, yr, ca.DM.zeros(step.size1_in(4)), 0, gamma * C, sched, pc,
               pp)
    F = ca.vertcat(out[0], out[1])
    J = ca.densify(ca.jacobian(F, z))
    jac = ca.Function("margin_jacobian", [z, k, yr, theta, gamma, pc, pp], [J],
                      ["z", "k", "yr", "theta", "gamma", "pc", "pp"], ["J"])
    A = ca.SX.sym("A", nz, nz)
    B = ca.SX.sym("B", nz, nz)
    q = ca.sum1(ca.sum2(A * ca.jtimes(F, z, B)))  # tr(A^T J B)
    dq = ca.densify(ca.gradient(q, ca.vertcat(z, theta)))  # nz + n_theta
    bil = ca.Function("margin_trace_form", [z, k, yr, theta, gamma, pc, pp,
                                            ca.reshape(A, nz * nz, 1), ca.reshape(B, nz * nz, 1)],
                      [dq], ["z", "k", "yr", "theta", "gamma", "pc", "pp", "A", "B"], ["dq"])
    return jac, bil


def margin_value(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap,
                 theta: np.ndarray, gamma: float, pc: np.ndarray, z: np.ndarray,
                 S: np.ndarray | None, yr: np.ndarray, samples: np.ndarray, scale: np.ndarray
                 ) -> MarginValue:
    """ln r and ln ||Phi||_F of the window ``samples`` (indices into the rollout), and the
    latter's gradient (zeros when ``S`` is None: values only).

    ``z`` (nz, N) and ``S`` (nz, n_theta, N) are the rollout's stored states and
    sensitivities, ``scale`` the states' typical magnitudes.
    """
    jac, bil = margin_functions(plant, structure, rig, tmap)
    nz, nth = z.shape[0], tmap.n_theta
    n = samples.size
    fs = rig.limits.sample_rate_Hz
    th = np.asarray(theta, float)
    args = [z[:, samples], samples.astype(float).reshape(1, -1), yr[:, samples], th,
            np.array([gamma]), np.asarray(pc, float), np.asarray(plant.parameters, float)]
    Jall = np.asarray(map_columns(jac, *args, flags=FLAGS)[0]).reshape(nz, n, nz).transpose(0, 2, 1)
    if not np.all(np.isfinite(Jall)):
        return MarginValue(math.inf, math.inf, np.zeros(nth), n / fs)
    D = np.asarray(scale, float)
    Js = Jall * (D[None, :, None] / D[:, None, None])  # D^-1 J_k D
    fwd, bwd = propagation_functions(nz, n)
    Jcat = np.asfortranarray(Js.transpose(0, 2, 1).reshape(nz, n * nz))  # [J_0, J_1, ...]
    # B_k = J_(k-1) ... J_0 (normalised) and the product Phi = J_(N-1) B_(N-1).
    Bn, lsn, Bk_all = _call(fwd, np.eye(nz), np.zeros(1), Jcat)
    P = Bn[:, -nz:]
    log_s = float(lsn[0, -1])
    if not (np.all(np.isfinite(P)) and math.isfinite(log_s)):
        return MarginValue(math.inf, math.inf, np.zeros(nth), n / fs)
    log_r = math.log(float(np.max(np.abs(np.linalg.eigvals(P))))) + log_s
    log_b = math.log(float(np.linalg.norm(P))) + log_s
    if S is None:
        return MarginValue(log_r, log_b, np.zeros(nth), n / fs)
    Bm = Bk_all.reshape(nz, n, nz).transpose(0, 2, 1)
    # A_k = (J_(N-1) ... J_(k+1))^T Phi, swept backward (the Jacobians in reverse order,
    # each used at the step after it: A_(k) = J_(k+1)^T A_(k+1)).
    Jrev = np.asfortranarray(np.concatenate([Js[:, :, k] for k in range(n - 1, 0, -1)]
                                            + [np.eye(nz)], axis=1))  # J_(N-1) .. J_1, unused
    _, Ak_all = _call(bwd, P / np.max(np.abs(P)), Jrev)
    Am = Ak_all.reshape(nz, n, nz).transpose(0, 2, 1)[:, :, ::-1]
    q = np.einsum("ijk,ijk->k", Am, np.einsum("ijk,jlk->ilk", Js, Bm))
    # Back to unscaled coordinates for the AD form: tr(A~^T D^-1 J D B~).
    A_u = (Am / D[:, None, None]).reshape(nz * nz, n, order="F")
    B_u = (Bm * D[:, None, None]).reshape(nz * nz, n, order="F")
    dq = np.asarray(map_columns(bil, *args, np.asfortranarray(A_u), np.asfortranarray(B_u),
                                flags=FLAGS)[0])
    dq_z, dq_th = dq[:nz], dq[nz:]
    total = dq_th + np.einsum("ik,ijk->jk", dq_z, S[:, :, samples])
    grad = np.sum(total / q[None, :], axis=1)
    return MarginValue(log_r, log_b, grad, n / fs)
