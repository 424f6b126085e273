"""The tuning rollout with its exact gradient, compiled once per structure.

One closed-loop sample (the simulator's ``closed_loop_step``, saturation left out so
that it is smooth) is augmented with its forward sensitivities ``S = dz/dtheta`` (z:
plant and controller state; theta: the NLP's variables) and with running
accumulators, so that one pass over the horizon returns

* the objective ``J = sum_k w_k e_k^2`` (e_k the tracking error in displacement volts)
  and its gradient;
* the input constraint as a Kreisselmeier-Steinhauser aggregate of ``s_k = (u_k /
  u_lim)^2`` over every sample, ``KS = max s + ln(sum exp(rho (s_k - max s))) / rho``,
  an upper bound of the largest ``s_k`` by at most ``ln(N)/rho`` (the NLP re-checks the
  exact per-sample limit afterwards), and its gradient;
* optionally the state and its sensitivities at every sample (for the stability
  margin's transition matrix, :mod:`tuning.margin`).

The augmented step is an SX Function (forward mode with one direction per variable,
``jtimes``), looped over chunks of samples in C (:func:`backstep.compile.compiled_loop`,
in place; the accumulators carry over; only the stored states are read when asked),
compiled with gcc once per structure (content-hashed cache, :mod:`backstep.compile`);
without gcc, a chunk's ``mapaccum`` in CasADi's VM (the same arithmetic, to the bit).
Scenarios that differ only in numbers (plant parameters, noise, gain scale) share the
compiled code.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from backstep.compile import BufferedFunction, column_function, compiled, compiled_loop
from backstep.plant import PlantModel
from backstep.rig import Rig
from backstep.simulation import closed_loop_step_function

__all__ = ["ThetaMap", "SensitivityRollout", "RolloutValue", "PaddedInputs", "rollout_for", "rollout_graph",
           "FLAGS"]

#: gcc flags of the tuning's compiled functions: -O1 measured here as fast as -O2 for these
#: graphs at about half the compile time (bench/bench_tuning.py measures cold and warm).
FLAGS = ("-O1",)


@dataclass(frozen=True)
class ThetaMap:
    """How the NLP's variables become gains and schedule parameters.

    ``theta = (ln(C_i / C_ref) for the n gains, rho0_i for the n gains, T_r / 10 ms)``;
    with ``tune_schedule`` off the schedule is the constant ``schedule_vector``.
    """

    n_gains: int
    tune_schedule: bool
    schedule_vector: tuple[float, ...]
    C_ref: float = 1000.0

    @property
    def n_theta(self) -> int:
        return 2 * self.n_gains + 1

    @property
    def n_directions(self) -> int:
        """How many of the variables (the first ones) the loop depends on: all, or only the
        gains when the schedule is fixed (the rollouts carry sensitivities in these
        directions only; the others' are zero)."""
        return self.n_theta if self.tune_schedule else self.n_gains

    def symbolic(self, theta: ca.SX) -> tuple[ca.SX, ca.SX]:
        n = self.n_gains
        C = self.C_ref * ca.exp(theta[:n])
        if self.tune_schedule:
            sched = ca.vertcat(theta[n:2 * n], theta[2 * n] * 0.01, 1.0)
        else:
            sched = ca.DM(list(self.schedule_vector)) + 0 * theta[0]
        return C, sched

    def encode(self, gains: Any, schedule: Any) -> np.ndarray:
        """theta of gains (1/s) and a :class:`~backstep.controller.Schedule`: the inverse of
        :meth:`numeric` (an inactive schedule as rho0 = 1)."""
        rho = schedule.rho0 if schedule.active else (1.0,) * self.n_gains
        return np.r_[np.log(np.asarray(gains, float) / self.C_ref), rho,
                     max(schedule.duration_s, 0.001) / 0.01]

    def bounds(self, C_min: float, C_max: float) -> tuple[np.ndarray, np.ndarray]:
        """Bounds of theta: C_i in [C_min, C_max], rho0_i in [0.05, 1], T_r in [1, 100] ms."""
        ng = self.n_gains
        lbx = np.r_[[math.log(C_min / self.C_ref)] * ng, [0.05] * ng, 0.1]
        ubx = np.r_[[math.log(C_max / self.C_ref)] * ng, [1.0] * ng, 10.0]
        return lbx, ubx

    def numeric(self, theta: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        theta = np.asarray(theta, dtype=float).ravel()
        n = self.n_gains
        C = self.C_ref * np.exp(theta[:n])
        if self.tune_schedule:
            sched = np.r_[theta[n:2 * n], theta[2 * n] * 0.01, 1.0]
        else:
            sched = np.asarray(self.schedule_vector, dtype=float)
        return C, sched


@dataclass(frozen=True)
class RolloutValue:
    """One pass: objective, KS input aggregate, their gradients, optional trajectory."""

    J: float
    grad_J: np.ndarray
    ks: float
    grad_ks: np.ndarray
    z: np.ndarray | None = None  # (nz, N): state at the start of every sample
    S: np.ndarray | None = None  # (nz, n_theta, N): its sensitivities
    u: np.ndarray | None = None  # (N,): unsaturated command

    @property
    def finite(self) -> bool:
        return bool(np.isfinite(self.J) and np.isfinite(self.ks)
                    and np.all(np.isfinite(self.grad_J)) and np.all(np.isfinite(self.grad_ks)))


@functools.lru_cache(maxsize=64)
def _augmented_step(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap, store: bool,
                    gradient: bool = True) -> ca.Function:
    step = closed_loop_step_function(plant, structure, rig, substeps=2, saturate=False)
    nxp, nxc = step.size1_in("xp"), step.size1_in("xc")
    nz, nth_all = nxp + nxc, tmap.n_theta
    nth = tmap.n_directions if gradient else 0  # sensitivity directions
    z = ca.SX.sym("z", nz)
    S = ca.SX.sym("S", nz, nth)
    acc = ca.SX.sym("acc", 2 * nth + 3)  # J, grad J, KS max, KS sum, KS weighted gradient
    k = ca.SX.sym("k")
    yr = ca.SX.sym("yr", step.size1_in("yr"))
    noise = ca.SX.sym("noise", step.size1_in("noise"))
    w = ca.SX.sym("w", 2)  # objective weight, and 1/0: this sample counts in the KS bound
    theta = ca.SX.sym("theta", nth_all)
    gamma = ca.SX.sym("gamma")  # gain scale (the stability margin's 1.25)
    pc = ca.SX.sym("pc", step.size1_in("pc"))
    pp = ca.SX.sym("pp", step.size1_in("pp"))
    consts = ca.SX.sym("consts", 4)  # u_lim, KS sharpness rho, volts per metre, input bias V
    u_lim, rho_ks, sd, bias = consts[0], consts[1], consts[2], consts[3]
    C, sched = tmap.symbolic(theta)
    out = step(z[:nxp], z[nxp:], k, yr, noise, bias, gamma * C, sched, pc, pp)
    z_next = ca.vertcat(out[0], out[1])
    u = out[3]
    if gradient:
        zt = ca.vertcat(z, theta)
        seeds = ca.vertcat(S, ca.SX.eye(nth_all)[:, :nth])
        S_next = ca.jtimes(z_next, zt, seeds)
        du = ca.jtimes(u, zt, seeds)  # 1 x n_theta
    else:
        S_next, du = S, ca.SX(1, 0)
    # The controlled output (noise-free): position, the specimen force (load cell; both
    # force variants) or the strain, in its sensor's volts (sd: volts per output unit).
    mode = getattr(structure, "mode", None)
    kind = getattr(mode, "kind", "displacement")
    if kind == "displacement":
        y_out, dy = z[0], S[0, :]
    else:
        y_plant = plant.rhs(z[:nxp], 0, pp)[1]
        y_out = y_plant[3] if kind == "force" else y_plant[4]
        dy = ca.mtimes(ca.jacobian(y_out, z), S)
    e = (y_out - yr[0]) * sd
    de = sd * dy
    J, gJ = acc[0], acc[1:1 + nth]
    m, A, B = acc[1 + nth], acc[2 + nth], acc[3 + nth:]
    s = w[1] * (u / u_lim) ** 2
    ds = w[1] * 2 * u / u_lim**2 * du
    m_next = ca.fmax(m, s)
    shrink = ca.exp(rho_ks * (m - m_next))
    grow = ca.exp(rho_ks * (s - m_next))
    acc_next = ca.vertcat(J + w[0] * e**2, gJ + 2 * w[0] * e * de.T, m_next, A * shrink + grow,
                          B * shrink + grow * ds.T)
    ins = [z, S, acc, k, yr, noise, w, theta, gamma, pc, pp, consts]
    names = ["z", "S", "acc", "k", "yr", "noise", "w", "theta", "gamma", "pc", "pp", "consts"]
    outs = [z_next, S_next, acc_next, k + 1]
    out_names = ["z_next", "S_next", "acc_next", "k_next"]
    if store:
        outs += [z, ca.reshape(S, nz * nth, 1), u]
        out_names += ["z_k", "S_k", "u_k"]
    return ca.Function("tuning_step", ins, outs, names, out_names)


@functools.lru_cache(maxsize=64)
def rollout_graph(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap, store: bool,
                  chunk: int, gradient: bool = True) -> tuple[ca.Function, ca.Function]:
    """(augmented step, chunk rollout) as Functions, not compiled yet (built once)."""
    step = _augmented_step(plant, structure, rig, tmap, store, gradient)
    acc = step.mapaccum("tuning_rollout_acc", chunk, 4)
    ins = [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(4)]
    ins += [ca.MX.sym(step.name_in(i), step.size1_in(i), chunk) for i in range(4, 7)]
    ins += [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(7, step.n_in())]
    args = ins[:7] + [ca.repmat(v, 1, chunk) for v in ins[7:]]
    roll = ca.Function("tuning_rollout", ins, acc(*args), step.name_in(), step.name_out())
    return step, roll


@functools.lru_cache(maxsize=64)
def loop_step(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap, store: bool,
              gradient: bool = True) -> ca.Function:
    """The augmented step with every input and output a column (S as its nz n_theta
    entries, column-major: the same memory as the matrix), for
    :func:`backstep.compile.compiled_loop`: the same operations as the step."""
    return column_function(_augmented_step(plant, structure, rig, tmap, store, gradient),
                           "tuning_loop_step")


#: The loop's carried inputs (z, S, acc, k) and per-sample ones (yr, noise, w).
LOOP_CARRY, LOOP_SEQUENCES = 4, 3


@dataclass(frozen=True, eq=False)
class PaddedInputs:
    """A rollout's per-sample inputs padded to whole chunks (column-major): the
    reference, the noise and the two weight rows (objective, KS mask) of ``n`` samples."""

    n: int
    chunk: int
    yr: np.ndarray
    noise: np.ndarray
    weights: np.ndarray


class SensitivityRollout:
    """A scenario's rollout with exact gradients (see the module docstring)."""

    def __init__(self, plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap,
                 *, store: bool = False, chunk: int = 250, gradient: bool = True):
        self.plant, self.structure, self.rig, self.tmap = plant, structure, rig, tmap
        self.store, self.chunk, self.gradient = store, chunk, gradient
        self.step = _augmented_step(plant, structure, rig, tmap, store, gradient)
        # The step looped in C, in place (measured on the default structure: 17 % faster
        # than the chunk's mapaccum with sensitivities, 37 % without; the same bits);
        # without gcc, the chunk's mapaccum in CasADi's VM.
        self._loop = compiled_loop(loop_step(plant, structure, rig, tmap, store, gradient),
                                   LOOP_CARRY, LOOP_SEQUENCES, flags=FLAGS)
        if self._loop is None:
            roll = rollout_graph(plant, structure, rig, tmap, store, chunk, gradient)[1]
            self._call = BufferedFunction(compiled(roll, flags=FLAGS))
        self.nz = self.step.size1_in("z")

    def padded(self, yr: np.ndarray, noise: np.ndarray, weights: np.ndarray,
               ks_mask: np.ndarray | None = None) -> PaddedInputs:
        """The per-sample inputs padded to whole chunks (what :meth:`__call__` computes
        from them; a caller that runs the same inputs at many theta can keep it)."""
        n = yr.shape[1]
        pad = (-n) % self.chunk
        mask = np.ones(n) if ks_mask is None else np.asarray(ks_mask, dtype=float)
        # Padding weighs 0 in both (its KS term exp(rho (0 - max)) only loosens the bound).
        return PaddedInputs(
            n, self.chunk, np.asfortranarray(np.pad(yr, ((0, 0), (0, pad)), mode="edge")),
            np.asfortranarray(np.pad(noise, ((0, 0), (0, pad)))),
            np.asfortranarray(np.vstack([np.pad(weights, (0, pad)), np.pad(mask, (0, pad))])))

    def __call__(self, theta: np.ndarray, z0: np.ndarray, yr: np.ndarray, noise: np.ndarray,
                 weights: np.ndarray, pc: np.ndarray, *, ks_mask: np.ndarray | None = None,
                 gamma: float = 1.0, u_lim: float,
                 rho_ks: float, volts_per_m: float, input_bias_V: float = 0.0,
                 progress: Callable[[], None] | None = None,
                 padded: PaddedInputs | None = None) -> RolloutValue:
        """One pass from ``z0`` over the samples of ``yr`` (``padded``: those inputs
        already padded by :meth:`padded`, with the same chunk)."""
        if padded is None or padded.chunk != self.chunk or padded.n != yr.shape[1]:
            padded = self.padded(yr, noise, weights, ks_mask)
        n = padded.n
        c = self.chunk
        pad = (-n) % c
        nth = self.tmap.n_directions if self.gradient else 0
        yr_p, nz_p, w_p = padded.yr, padded.noise, padded.weights
        z = np.asarray(z0, dtype=float).copy()
        S = np.zeros((self.nz, nth), order="F") if self._loop is None else \
            np.zeros(self.nz * nth)
        acc = np.zeros(2 * nth + 3)
        k = np.zeros(1)
        consts = [np.asarray(theta, float).ravel().copy(), np.array([gamma], float),
                  np.asarray(pc, float), np.asarray(self.plant.parameters, float),
                  np.array([u_lim, rho_ks, volts_per_m, input_bias_V])]
        Zn = np.zeros((self.nz, c), order="F")
        Sn = np.zeros((self.nz, nth * c) if self._loop is None else (self.nz * nth, c), order="F")
        An = np.zeros((acc.size, c), order="F")
        Kn = np.zeros((1, c), order="F")
        total = n + pad
        if self.store:
            Zk = np.zeros((self.nz, total), order="F")
            Sk = np.zeros((self.nz * nth, total), order="F")
            Uk = np.zeros((1, total), order="F")
        for k0 in range(0, total, c):
            sl = slice(k0, k0 + c)
            k[0] = float(k0)
            outs = [Zn, Sn, An, Kn]
            if self.store:
                outs += [Zk[:, sl], Sk[:, sl], Uk[:, sl]]
            args = [z, S, acc, k, yr_p[:, sl], nz_p[:, sl], w_p[:, sl], *consts]
            if self._loop is None:
                self._call(args, outs)
                S = np.asfortranarray(Sn[:, -nth:])
            else:
                self._loop(args, outs, c)
                S = Sn[:, -1].copy()
            z = Zn[:, -1].copy()
            acc = An[:, -1].copy()
            if not np.isfinite(acc[0]):
                break  # diverged: the caller sees a non-finite value
            if progress is not None:
                progress()
        J, gJ = acc[0], acc[1:1 + nth]
        m, A, B = acc[1 + nth], acc[2 + nth], acc[3 + nth:]
        with np.errstate(all="ignore"):
            ks = m + np.log(A) / rho_ks
            gks = B / A
        # The directions not carried (a fixed schedule) have zero derivatives.
        n_all = self.tmap.n_theta if self.gradient else 0
        grads = [np.r_[gJ, np.zeros(n_all - nth)], np.r_[gks, np.zeros(n_all - nth)]]
        if not self.store:
            return RolloutValue(float(J), grads[0], float(ks), grads[1])
        S_all = np.zeros((self.nz, n_all, n))
        S_all[:, :nth, :] = Sk[:, :n].reshape(self.nz, nth, n, order="F")
        return RolloutValue(float(J), grads[0], float(ks), grads[1], Zk[:, :n].copy(), S_all,
                            Uk[0, :n].copy())


def rollout_for(plant: PlantModel, structure: Any, rig: Rig, tmap: ThetaMap, *,
                store: bool = False, chunk: int = 250, gradient: bool = True
                ) -> SensitivityRollout:
    """The compiled rollout for a structure (built once per process and structure)."""
    return SensitivityRollout(plant, structure, rig, tmap, store=store, chunk=chunk,
                              gradient=gradient)
