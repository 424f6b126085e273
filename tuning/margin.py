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
the rollout's forward sensitivities. It is computed by reverse AD in two compiled calls
(:func:`margin_steps`, looped in C by :func:`margin_loop_steps`; without gcc the
:func:`margin_window_functions`' mapaccums, the same arithmetic): the forward sweep
``B_(k+1) = J_k B_k`` renormalised at every sample (the log scales summed, so that
``ln ||Phi||_F`` itself is the output and AD of the normalisation cancels exactly), and the
reverse sweep, one step's reverse derivative run over the window backwards (the adjoints of
the ``B_k``, the trace forms differentiated in z and theta at every sample, contracted with
the S_k in the same step). No per-sample work in Python, and the C of both does not grow
with the window.
"""

from __future__ import annotations

import functools
import math
import threading
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from backstep.compile import column_function, compiled_loop
from backstep.plant import PlantModel
from backstep.rig import Rig
from backstep.simulation import closed_loop_step_function
from tuning.sensitivity import FLAGS, ThetaMap

__all__ = ["MarginValue", "margin_functions", "margin_value", "margin_window_functions",
           "margin_steps", "margin_loop_steps", "MARGIN_FLAGS"]

#: gcc flags of the compiled window functions (the default structure's reverse step is
#: ~490 kB of C, its forward sweep ~180 kB). Measured 2026-12-18 on the default structure:
#: -O0 compiles the reverse step 6x faster (1.2 s against 7.4 s) and took its cold tune from
#: 32.6 to 23.2 s, but its warm tune from 2.7 to 3.35 s; the cache pays gcc once.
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
    nxp, nxc = step.size1_in("xp"), step.size1_in("xc")
    nz, nth = nxp + nxc, tmap.n_theta
    z = ca.SX.sym("z", nz)
    k = ca.SX.sym("k")
    yr = ca.SX.sym("yr", step.size1_in("yr"))
    theta = ca.SX.sym("theta", nth)
    gamma = ca.SX.sym("gamma")
    pc = ca.SX.sym("pc", step.size1_in("pc"))
    pp = ca.SX.sym("pp", step.size1_in("pp"))
    D = ca.SX.sym("D", nz)
    C, sched = tmap.symbolic(theta)
    out = step(z[:nxp], z[nxp:], k, yr, ca.DM.zeros(step.size1_in("noise")), 0, gamma * C, sched, pc,
               pp)
    F = ca.vertcat(out[0], out[1])
    J = ca.jacobian(F, z)  # sparse (47 of 144 entries for the default structure)
    Js = ca.mtimes(ca.mtimes(ca.diag(1 / D), J), ca.diag(D))  # D^-1 J D, J's sparsity
    return ca.Function("margin_jacobian", [z, k, yr, theta, gamma, pc, pp, D], [Js],
                       ["z", "k", "yr", "theta", "gamma", "pc", "pp", "D"], ["J"])


@functools.lru_cache(maxsize=32)
def margin_steps(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap
                 ) -> tuple[ca.Function, ca.Function]:
    """One sample of the forward sweep and of its reverse (SX): ``margin_sweep_step(B, ls,
    z, k, yr, theta, gamma, pc, pp, D) -> (B_next, ls_next)`` and ``margin_adjoint_step(Bbar,
    acc, B, z, k, yr, theta, gamma, pc, pp, D, S_k) -> (Bbar_prev, acc_prev)``."""
    jac = margin_functions(plant, structure, rig, tmap)
    nz, nth = jac.size1_in("z"), tmap.n_theta
    # One SX step: the Jacobian at z_k and the sweep's product (fused: the reverse pass
    # recomputes J_k from z_k instead of storing n Jacobians, which spilled the cache).
    B = ca.SX.sym("B", nz, nz)
    ls = ca.SX.sym("ls")
    sx_in = [ca.SX.sym(jac.name_in(i), jac.sparsity_in(i)) for i in range(jac.n_in())]
    Pk = ca.mtimes(jac(*sx_in), B)
    sc = ca.mmax(ca.fabs(Pk))
    step = ca.Function("margin_sweep_step", [B, ls, *sx_in], [Pk / sc, ls + ca.log(sc)],
                       ["B", "ls", *jac.name_in()], ["B_next", "ls_next"])
    # The adjoint of one sweep step, written out (not left to AD of the mapaccum, whose
    # reverse mode unrolls the n calls into C that grows with the window: 800 kB at 834
    # samples). ls_next = ls + ln(sc) gives ls the adjoint 1 at every sample; the step's
    # reverse derivative then maps the next B's adjoint to this B's, z_k's and theta's, and
    # the chain rule through the rollout's sensitivities S_k (z_k = z_k(theta)) is
    # contracted in the same step: grad += theta_bar + S_k^T z_bar.
    th_i = jac.index_in("theta")
    z_i = jac.index_in("z")
    Bbar = ca.SX.sym("Bbar", nz, nz)
    acc = ca.SX.sym("acc", nth)
    s_k = ca.SX.sym("S_k", nz * nth)
    outs = step(B, ls, *sx_in)
    adj = ca.jtimes(ca.vertcat(ca.vec(outs[0]), outs[1]), ca.vertcat(ca.vec(B), *sx_in),
                    ca.vertcat(ca.vec(Bbar), 1), True)
    nb = nz * nz
    offsets = np.cumsum([nb] + [v.numel() for v in sx_in]).tolist()
    z_bar = adj[offsets[z_i]:offsets[z_i + 1]]
    th_bar = adj[offsets[th_i]:offsets[th_i + 1]]
    adjoint = ca.Function("margin_adjoint_step",
                          [Bbar, acc, B, *sx_in, s_k],
                          [ca.reshape(adj[:nb], nz, nz),
                           acc + th_bar + ca.mtimes(ca.reshape(s_k, nz, nth).T, z_bar)],
                          ["Bbar", "acc", "B", *jac.name_in(), "S_k"], ["Bbar_prev", "acc_prev"])
    return step, adjoint


@functools.lru_cache(maxsize=32)
def margin_loop_steps(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap
                      ) -> tuple[tuple[ca.Function, int, int], tuple[ca.Function, int, int]]:
    """The sweep's and the reverse sweep's steps as :func:`backstep.compile.compiled_loop`
    specifications ``(step, n_carry, n_sequences)``: the sweep carries (B, ls) over the
    samples' (z, k, yr); the reverse carries (Bbar, acc) over (B, z, k, yr, S_k); theta,
    gamma, pc, pp and D are constants. Their C does not depend on the window's length."""
    step, adjoint = margin_steps(plant, structure, rig, tmap)
    sweep = column_function(step, "margin_sweep_loop_step")
    n = adjoint.n_in()  # S_k (last) moves before the constants
    back = column_function(adjoint, "margin_adjoint_loop_step",
                           [0, 1, 2, 3, 4, 5, n - 1, *range(6, n - 1)])
    return (sweep, 2, 3), (back, 2, 5)


@functools.lru_cache(maxsize=32)
def margin_window_functions(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap, n: int
                            ) -> tuple[ca.Function, ca.Function]:
    """(sweep, adjoint) of the margin over an ``n``-sample window, as MX Functions.

    ``sweep`` takes ``x = [vec(z_window); theta]`` (z_window: (nz, n), the states at the
    window's samples), ``k`` (1, n) their sample indices, ``yr`` (n_ref, n), ``gamma``,
    ``pc``, ``pp`` and ``D`` (nz), and gives every renormalised product ``B`` (nz, nz n) of
    the scaled Jacobians and ``log_scale``: the last block of ``B`` is ``P``, Phi divided by
    ``exp(log_scale)``.
    ``adjoint`` is the reverse sweep: from ``Bbar_n`` = d ln||Phi||_F / dP, the products
    each step started from, the window's states, sample indices and references (all in
    reverse sample order), theta and the constants, and ``S_rev`` (nz n_theta, n; the
    states' sensitivities, column-major per sample, reversed) it gives ``grad``
    (n_theta), the total derivative of ``ln ||Phi||_F`` in theta. Each is a mapaccum of
    one SX step: their C does not grow with ``n``.
    """
    jac = margin_functions(plant, structure, rig, tmap)
    nz, nth = jac.size1_in("z"), tmap.n_theta
    step, adjoint = margin_steps(plant, structure, rig, tmap)
    fwd = step.mapaccum("margin_sweep", n, 2)
    back = adjoint.mapaccum("margin_adjoint", n, 2)
    x = ca.MX.sym("x", nz * n + nth)
    kk = ca.MX.sym("k", 1, n)
    yr = ca.MX.sym("yr", jac.size1_in("yr"), n)
    gamma = ca.MX.sym("gamma")
    pc = ca.MX.sym("pc", jac.size1_in("pc"))
    pp = ca.MX.sym("pp", jac.size1_in("pp"))
    D = ca.MX.sym("D", nz)
    Z = ca.reshape(x[:nz * n], nz, n)
    th = x[nz * n:]
    consts = [ca.repmat(v, 1, n) for v in (th, gamma, pc, pp, D)]
    Bs, lss = fwd(ca.DM.eye(nz), 0, Z, kk, yr, *consts)
    ins = [x, kk, yr, gamma, pc, pp, D]
    names = ["x", "k", "yr", "gamma", "pc", "pp", "D"]
    sweep = ca.Function("margin_window_sweep", ins, [Bs, lss[0, n - 1]], names,
                        ["B", "log_scale"])
    # The reverse sweep takes its sequences in reverse sample order (reversed in NumPy by
    # margin_value: reversing inside the graph writes index tables of the window's size
    # into the C).
    Bbar_n = ca.MX.sym("Bbar_n", nz, nz)
    B_rev = ca.MX.sym("B_rev", nz, nz * n)
    Z_rev = ca.MX.sym("z_rev", nz, n)
    S_rev = ca.MX.sym("S_rev", nz * nth, n)
    k_rev = ca.MX.sym("k_rev", 1, n)
    yr_rev = ca.MX.sym("yr_rev", jac.size1_in("yr"), n)
    th_in = ca.MX.sym("theta", nth)
    consts = [ca.repmat(v, 1, n) for v in (th_in, gamma, pc, pp, D)]
    _, accs = back(Bbar_n, ca.DM.zeros(nth), B_rev, Z_rev, k_rev, yr_rev, *consts, S_rev)
    adjoint = ca.Function("margin_window_adjoint",
                          [Bbar_n, B_rev, Z_rev, k_rev, yr_rev, th_in, gamma, pc, pp, D, S_rev],
                          [accs[:, n - 1]],
                          ["Bbar_n", "B_rev", "z_rev", "k_rev", "yr_rev", "theta", "gamma", "pc",
                           "pp", "D", "S_rev"], ["grad"])
    return sweep, adjoint


def _call(f: ca.Function, *args: np.ndarray) -> list[np.ndarray]:
    """``f`` compiled, on numpy arrays through a buffer (no DM conversion)."""
    from backstep.compile import BufferedFunction, compiled

    key = (id(f), threading.get_ident())  # a buffer per thread: the NLP runs terms in threads
    if key not in _BUFFERS:
        _BUFFERS[key] = (f, BufferedFunction(compiled(f, flags=MARGIN_FLAGS)))
    call = _BUFFERS[key][1]
    outs = [np.zeros((f.size1_out(i), f.size2_out(i)), order="F") for i in range(f.n_out())]
    call([np.asfortranarray(np.atleast_1d(np.asarray(a, dtype=float))) for a in args], outs)
    return outs


_BUFFERS: dict[tuple[int, int], tuple[ca.Function, Any]] = {}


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
    nz, nth = z.shape[0], tmap.n_theta
    fs = rig.limits.sample_rate_Hz
    theta = np.asarray(theta, float).ravel()
    zw, kw, yw = z[:, samples], samples.astype(float).reshape(1, -1), yr[:, samples]
    consts = [np.array([gamma]), np.asarray(pc, float), np.asarray(plant.parameters, float),
              np.asarray(scale, float)]
    sweep_spec, back_spec = margin_loop_steps(plant, structure, rig, tmap)
    sweep_loop = compiled_loop(*sweep_spec, flags=MARGIN_FLAGS)
    back_loop = compiled_loop(*back_spec, flags=MARGIN_FLAGS)
    if sweep_loop is not None and back_loop is not None:
        # The two sweeps' steps looped in C in place (the same arithmetic as the mapaccum
        # functions below, to the bit, without copying the constants to every sample).
        Bs = np.zeros((nz * nz, n), order="F")
        lss = np.zeros((1, n), order="F")
        sweep_loop([np.eye(nz).ravel(), np.zeros(1), np.asfortranarray(zw), kw,
                    np.asfortranarray(yw), theta, *consts], [Bs, lss], n)
        P = Bs[:, n - 1].reshape(nz, nz, order="F")
        log_s = float(lss[0, n - 1])
    else:
        sweep, adjoint = margin_window_functions(plant, structure, rig, tmap, n)
        Bm, ls = _call(sweep, np.r_[zw.ravel(order="F"), theta], kw, yw, *consts)
        P = Bm[:, (n - 1) * nz:]
        log_s = float(ls[0, 0])
    if S is None:
        grad = np.zeros(nth)
    else:
        bn = float(np.sum(P * P))
        S_w = S[:, :, samples].reshape(nz * nth, n, order="F")
        if back_loop is not None and sweep_loop is not None:
            # B_k, the product each step starts from: I, then the sweep's first n - 1.
            B_rev = np.empty((nz * nz, n), order="F")
            B_rev[:, n - 1] = np.eye(nz).ravel()
            B_rev[:, :n - 1] = Bs[:, :n - 1][:, ::-1]
            Bbar = np.zeros((nz * nz, n), order="F")
            accs = np.zeros((nth, n), order="F")
            back_loop([(P / bn if bn > 0 else P).ravel(order="F"), np.zeros(nth), B_rev,
                       np.asfortranarray(zw[:, ::-1]), np.asfortranarray(kw[:, ::-1]),
                       np.asfortranarray(yw[:, ::-1]), np.asfortranarray(S_w[:, ::-1]), theta,
                       *consts], [Bbar, accs], n)
            grad = accs[:, n - 1].copy()
        else:
            B_in = np.hstack([np.eye(nz), Bm[:, :(n - 1) * nz]]).reshape(nz, nz, n, order="F")
            (g,) = _call(adjoint, P / bn if bn > 0 else P,
                         B_in[:, :, ::-1].reshape(nz, nz * n, order="F"), zw[:, ::-1],
                         kw[:, ::-1], yw[:, ::-1], theta, *consts, S_w[:, ::-1])
            grad = g.ravel()
    if not (np.all(np.isfinite(P)) and math.isfinite(log_s) and np.all(np.isfinite(grad))):
        return MarginValue(math.inf, math.inf, np.zeros(nth), n / fs)
    log_r = math.log(float(np.max(np.abs(np.linalg.eigvals(P))))) + log_s
    log_b = math.log(float(np.linalg.norm(P))) + log_s
    return MarginValue(log_r, log_b, grad, n / fs)
