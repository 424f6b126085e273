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

``d ln||Phi||_F = sum_k tr(A_k^T dJ_k B_k) / ||Phi||_F^2``

with ``B_k = J_(k-1) ... J_0`` and ``A_k = (J_(N-1) ... J_(k+1))^T Phi``, ``dJ_k`` the total
derivative of the step's Jacobian along the trajectory, ``d/dtheta + (d/dz) S_k`` with S_k
the rollout's forward sensitivities. It is computed by reverse AD through one compiled
function of the window (:func:`margin_window_functions`): the step's Jacobians mapped over
the window, the forward sweep ``B_(k+1) = J_k B_k`` renormalised at every sample (the log
scales summed, so that ``ln ||Phi||_F`` itself is the output and AD of the normalisation
cancels exactly), and its adjoint (the backward sweep of the ``A_k``, and the trace forms
differentiated in z and theta at every sample) contracted with the S_k inside the same
code: one call per evaluation, no per-sample work in Python.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from backstep.plant import PlantModel
from backstep.rig import Rig
from backstep.simulation import closed_loop_step_function
from tuning.sensitivity import FLAGS, ThetaMap

__all__ = ["MarginValue", "margin_functions", "margin_value", "margin_window_functions",
           "MARGIN_FLAGS"]

#: gcc flags of the compiled window functions: -O0 compiles the gradient's 800 kB of C in
#: 1.7 s of CPU instead of 10.7 s but runs it 9x slower (272 vs 30 ms per call, measured
#: here on the default structure's 834-sample window): the cache pays gcc once.
MARGIN_FLAGS = FLAGS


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
def margin_functions(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap) -> ca.Function:
    """The step's Jacobian in z, scaled (``D^-1 J D``, D the states' typical magnitudes),
    as an SX Function (with the Jacobian's sparsity)."""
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
    D = ca.SX.sym("D", nz)
    C, sched = tmap.symbolic(theta)
    out = step(z[:nxp], z[nxp:], k, yr, ca.DM.zeros(step.size1_in(4)), 0, gamma * C, sched, pc,
               pp)
    F = ca.vertcat(out[0], out[1])
    J = ca.jacobian(F, z)  # sparse (47 of 144 entries for the default structure)
    Js = ca.mtimes(ca.mtimes(ca.diag(1 / D), J), ca.diag(D))  # D^-1 J D, J's sparsity
    return ca.Function("margin_jacobian", [z, k, yr, theta, gamma, pc, pp, D], [Js],
                       ["z", "k", "yr", "theta", "gamma", "pc", "pp", "D"], ["J"])


@functools.lru_cache(maxsize=32)
def margin_window_functions(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap, n: int
                            ) -> tuple[ca.Function, ca.Function]:
    """(value, gradient) of the margin over an ``n``-sample window, as MX Functions.

    Both take ``x = [vec(z_window); theta]`` (z_window: (nz, n), the states at the
    window's samples), ``k`` (1, n) their sample indices, ``yr`` (n_ref, n), ``gamma``,
    ``pc``, ``pp`` and ``D`` (nz); the gradient's also ``S`` (nz n_theta, n): the states'
    sensitivities, column-major per sample. Outputs: ``P`` (nz, nz), Phi of the scaled
    Jacobians divided by ``exp(log_scale)``, and ``log_scale``; the gradient's adds
    ``grad`` (n_theta), the total derivative of ``ln ||Phi||_F`` in theta.
    """
    jac = margin_functions(plant, structure, rig, tmap)
    nz, nth = jac.size1_in(0), tmap.n_theta
    # One SX step: the Jacobian at z_k and the sweep's product (fused: the reverse pass
    # recomputes J_k from z_k instead of storing n Jacobians, which spilled the cache).
    B = ca.SX.sym("B", nz, nz)
    ls = ca.SX.sym("ls")
    sx_in = [ca.SX.sym(jac.name_in(i), jac.sparsity_in(i)) for i in range(jac.n_in())]
    Pk = ca.mtimes(jac(*sx_in), B)
    sc = ca.mmax(ca.fabs(Pk))
    fwd = ca.Function("margin_sweep_step", [B, ls, *sx_in], [Pk / sc, ls + ca.log(sc)],
                      ["B", "ls", *jac.name_in()], ["B_next", "ls_next"]
                      ).mapaccum("margin_sweep", n, 2)
    x = ca.MX.sym("x", nz * n + nth)
    kk = ca.MX.sym("k", 1, n)
    yr = ca.MX.sym("yr", jac.size1_in(2), n)
    gamma = ca.MX.sym("gamma")
    pc = ca.MX.sym("pc", jac.size1_in(5))
    pp = ca.MX.sym("pp", jac.size1_in(6))
    D = ca.MX.sym("D", nz)
    S = ca.MX.sym("S", nz * nth, n)
    Z = ca.reshape(x[:nz * n], nz, n)
    th = x[nz * n:]
    Bs, lss = fwd(ca.DM.eye(nz), 0, Z, kk, yr,
                  *[ca.repmat(v, 1, n) for v in (th, gamma, pc, pp, D)])
    P, log_scale = Bs[:, (n - 1) * nz:], lss[0, n - 1]
    log_bound = 0.5 * ca.log(ca.sumsqr(P)) + log_scale
    ins = [x, kk, yr, gamma, pc, pp, D]
    names = ["x", "k", "yr", "gamma", "pc", "pp", "D"]
    value = ca.Function("margin_window", ins, [P, log_scale], names, ["P", "log_scale"])
    g = ca.gradient(log_bound, x)
    gz = ca.reshape(g[:nz * n], nz, n)
    s_k = ca.MX.sym("s", nz * nth)
    g_k = ca.MX.sym("g", nz)
    chain = ca.Function("margin_chain", [s_k, g_k], [ca.mtimes(ca.reshape(s_k, nz, nth).T, g_k)]
                        ).map("margin_chain_window", "serial", n, [], [0])
    grad = g[nz * n:] + chain(S, gz)
    gradient = ca.Function("margin_window_gradient", [*ins, S], [P, log_scale, grad],
                           [*names, "S"], ["P", "log_scale", "grad"])
    return value, gradient


def _call(f: ca.Function, *args: np.ndarray) -> list[np.ndarray]:
    """``f`` compiled, on numpy arrays through a buffer (no DM conversion)."""
    from backstep.compile import BufferedFunction, compiled

    key = id(f)
    if key not in _BUFFERS:
        _BUFFERS[key] = (f, BufferedFunction(compiled(f, flags=MARGIN_FLAGS)))
    call = _BUFFERS[key][1]
    outs = [np.zeros((f.size1_out(i), f.size2_out(i)), order="F") for i in range(f.n_out())]
    call([np.asfortranarray(np.atleast_1d(np.asarray(a, dtype=float))) for a in args], outs)
    return outs


_BUFFERS: dict[int, tuple[ca.Function, Any]] = {}


def margin_value(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap,
                 theta: np.ndarray, gamma: float, pc: np.ndarray, z: np.ndarray,
                 S: np.ndarray | None, yr: np.ndarray, samples: np.ndarray, scale: np.ndarray
                 ) -> MarginValue:
    """ln r and ln ||Phi||_F of the window ``samples`` (indices into the rollout), and the
    latter's gradient (zeros when ``S`` is None: values only).

    ``z`` (nz, N) and ``S`` (nz, n_theta, N) are the rollout's stored states and
    sensitivities, ``scale`` the states' typical magnitudes.
    """
    n = samples.size
    value, gradient = margin_window_functions(plant, structure, rig, tmap, n)
    nz, nth = z.shape[0], tmap.n_theta
    fs = rig.limits.sample_rate_Hz
    args = [np.r_[z[:, samples].ravel(order="F"), np.asarray(theta, float).ravel()],
            samples.astype(float).reshape(1, -1), yr[:, samples], np.array([gamma]),
            np.asarray(pc, float), np.asarray(plant.parameters, float), np.asarray(scale, float)]
    if S is None:
        P, ls = _call(value, *args)
        grad = np.zeros(nth)
    else:
        P, ls, g = _call(gradient, *args, S[:, :, samples].reshape(nz * nth, n, order="F"))
        grad = g.ravel()
    log_s = float(ls[0, 0])
    if not (np.all(np.isfinite(P)) and math.isfinite(log_s) and np.all(np.isfinite(grad))):
        return MarginValue(math.inf, math.inf, np.zeros(nth), n / fs)
    log_r = math.log(float(np.max(np.abs(np.linalg.eigvals(P))))) + log_s
    log_b = math.log(float(np.linalg.norm(P))) + log_s
    return MarginValue(log_r, log_b, grad, n / fs)
