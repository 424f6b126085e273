"""The industry baselines, tuned with python-control on the linearised plant.

A PI position loop (:func:`tune_pi`) and a PIDF force loop with feed-forward and
Delta-P damping (:func:`tune_pidf`, :class:`PIDFForceController`).

The plant of Eq. 5 is linearised at an operating point (position, at rest, the pressure
holding the specimen), discretised with a zero-order hold at the sample rate (plus the
computation delay, if any), and the PI gains are the largest proportional gain whose
loop keeps a 6 dB gain margin and a 45 degree phase margin, the integral corner a fifth
of the resulting crossover: what a test engineer would set by hand on the rig, done by
the book.

Examples
--------
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> tuning = tune_pi(rig, paper_case(1, rig), 1.3e-3)
>>> tuning.gain_margin_dB >= 6 and tuning.phase_margin_deg >= 45
True
"""

from __future__ import annotations

import functools
import math
import warnings
from dataclasses import dataclass

import casadi as ca
import control
import numpy as np

from backstep.controller import Y_FORCE, Y_PRESSURE, Schedule
from backstep.modes import ControlMode
from backstep.plant import plant_function
from backstep.rig import Rig
from backstep.simulation import PIDController, rest_state
from backstep.specimen import SpecimenModel

__all__ = ["linearised_plant", "PITuning", "tune_pi", "PIDFForceController", "PIDFForceStructure",
           "PIDFTuning", "linearised_force_plant", "tune_pidf"]


def linearised_plant(rig: Rig, specimen: SpecimenModel, position_m: float) -> control.StateSpace:
    """Continuous ``StateSpace`` from u (V) to x1 (m) at rest at ``position_m``."""
    f = plant_function(specimen)
    p = rig.parameter_vector()
    x0 = np.array(rest_state(rig, specimen, position_m))
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    xdot = f(x, u, p)[0]
    A = np.asarray(ca.Function("A", [x, u], [ca.jacobian(xdot, x)])(x0, 0.0))
    B = np.asarray(ca.Function("B", [x, u], [ca.jacobian(xdot, u)])(x0, 0.0))
    return control.ss(A, B, np.array([[1.0, 0.0, 0.0, 0.0]]), 0.0)


@dataclass(frozen=True)
class PITuning:
    """The tuned PI controller and the margins of its loop on the linearised plant."""

    controller: PIDController
    gain_margin_dB: float
    phase_margin_deg: float
    crossover_Hz: float


def _margins(loop: control.TransferFunction) -> tuple[float, float, float]:
    with warnings.catch_warnings():
        # python-control falls back to a frequency-response evaluation for this
        # high-order discrete loop and says so; the fallback is what we want.
        warnings.simplefilter("ignore")
        gm, pm, _, _, wgc, _ = control.stability_margins(loop)
    gm_dB = 20 * math.log10(gm) if np.isfinite(gm) and gm > 0 else math.inf
    return gm_dB, float(pm), float(wgc)


def tune_pi(rig: Rig, specimen: SpecimenModel, position_m: float, *, delay_samples: int = 0,
            gain_margin_dB: float = 6.0, phase_margin_deg: float = 45.0,
            integral_ratio: float = 0.2) -> PITuning:
    """Largest-gain PI meeting the margins on the discretised linearised plant.

    Raises
    ------
    ValueError
        If no proportional gain between 1 V/m and 1e6 V/m meets the margins.
    """
    T = 1.0 / rig.limits.sample_rate_Hz
    plant = control.c2d(control.ss2tf(linearised_plant(rig, specimen, position_m)), T, "zoh")
    z = control.tf([1, 0], [1], T)
    if delay_samples:
        plant = plant / z
    best: tuple[float, float, float, float, float] | None = None
    for kp in np.logspace(0, 6, 49):
        loop_p = kp * plant
        _, _, wgc = _margins(loop_p)
        if not np.isfinite(wgc) or wgc <= 0:
            continue
        ki = kp * integral_ratio * wgc
        pi = kp + ki * T * z / (z - 1)
        gm, pm, wc = _margins(pi * plant)
        closed = control.feedback(pi * plant, 1)
        stable = bool(np.all(np.abs(control.poles(closed)) < 1.0))
        if stable and gm >= gain_margin_dB and pm >= phase_margin_deg:
            best = (kp, ki, gm, pm, wc)
        elif best is not None:
            break  # margins only shrink with more gain from here
    if best is None:
        raise ValueError("no PI gains meet the margins on the linearised plant")
    kp, ki, gm, pm, wc = best
    return PITuning(PIDController(kp, ki, delay_samples=delay_samples), gm, pm,
                    wc / (2 * math.pi))


# --- the force baseline: PIDF with feed-forward and Delta-P damping ---------------------


@dataclass(frozen=True)
class PIDFForceStructure:
    """A discrete PIDF force loop's structure: derivative filter, Delta-P high-pass, delay."""

    derivative_filter_Hz: float
    dp_highpass_Hz: float
    delay_samples: int

    @property
    def n_gains(self) -> int:
        return 5

    @property
    def gain_names(self) -> tuple[str, ...]:
        return ("kp_V_per_N", "ki_V_per_N_s", "kd_V_s_per_N", "kff_V_s_per_N", "kdp_V_per_Pa")

    @property
    def state_names(self) -> tuple[str, ...]:
        return ("integral", "e_prev", "d_filtered", "u_last", "dp_prev", "dp_highpassed")

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return ()

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([1.0, 10.0, 1e3, 1.0, 1e6, 1e5])

    @property
    def n_ref(self) -> int:
        return 5

    def initial_state(self, y0: np.ndarray, yr0: np.ndarray) -> np.ndarray:
        """From the first measurement y0 = (position, load pressure, spool, force, ...)."""
        y0 = np.asarray(y0, dtype=float).ravel()
        return np.array([0.0, float(yr0[0] - y0[3]), 0.0, 0.0, float(y0[1]), 0.0])

    def step_function(self, rig: Rig, saturate: bool = True) -> ca.Function:
        return _pidf_step(self, rig, saturate)


def _filter_pole(corner_Hz: float, T: float) -> float:
    return math.exp(-2 * math.pi * corner_Hz * T)


@functools.lru_cache(maxsize=32)
def _pidf_step(st: PIDFForceStructure, rig: Rig, saturate: bool) -> ca.Function:
    """``controller_step(xc, y, v_true, yr, rho, C, p)``: the law tuned by :func:`tune_pidf`.

    ``e = F_r - F`` (N, y[3]); ``I_k = I_(k-1) + e_k T`` (frozen while saturated and
    pushing out); ``D_k = a_d D_(k-1) + (1 - a_d)(e_k - e_(k-1)) / T``; the high-passed
    load pressure ``h_k = a_h (h_(k-1) + dP_k - dP_(k-1))``;
    ``u = kp e + ki I + kd D + kff F_r' - kdp h``.
    """
    u_max = rig.limits.u_max_V if saturate else math.inf
    T = 1.0 / rig.limits.sample_rate_Hz
    xc = ca.SX.sym("xc", 6)
    y = ca.SX.sym("y", 4)
    v_true = ca.SX.sym("v_true")
    yr = ca.SX.sym("yr", 5)
    rho = ca.SX.sym("rho", 5)
    C = ca.SX.sym("C", 5)
    p = ca.SX.sym("p", 0)
    e = yr[0] - y[Y_FORCE]
    a_d = _filter_pole(st.derivative_filter_Hz, T)
    a_h = _filter_pole(st.dp_highpass_Hz, T)
    d = a_d * xc[2] + (1 - a_d) * (e - xc[1]) / T
    h = a_h * (xc[5] + y[Y_PRESSURE] - xc[4])
    g = rho * C
    integ_new = xc[0] + e * T
    u_cmd = g[0] * e + g[1] * integ_new + g[2] * d + g[3] * yr[1] - g[4] * h
    saturated = ca.fabs(u_cmd) >= u_max
    same_sign = e * u_cmd > 0
    integ = ca.if_else(ca.logic_and(saturated, same_sign), xc[0], integ_new)
    u_sat = ca.fmin(ca.fmax(u_cmd, -u_max), u_max) if saturate else u_cmd
    u_out = xc[3] if st.delay_samples else u_sat
    xc_next = ca.vertcat(integ, e, d, u_sat, y[Y_PRESSURE], h)
    return ca.Function("pidf_force_step", [xc, y, v_true, yr, rho, C, p],
                       [xc_next, u_cmd, u_out, v_true],
                       ["xc", "y", "v_true", "yr", "rho", "C", "p"],
                       ["xc_next", "u_cmd", "u", "v_hat"])


@dataclass(frozen=True)
class PIDFForceController:
    """The force loop a lab runs today: PIDF on the load-cell force, feed-forward of the
    reference's rate, and Delta-P damping (the high-passed load pressure fed back).

    Gains in SI: ``kp_V_per_N``, ``ki_V_per_N_s``, ``kd_V_s_per_N`` (derivative through a
    first-order filter at ``derivative_filter_Hz``), ``kff_V_s_per_N`` (times the force
    reference's rate, N/s), ``kdp_V_per_Pa`` (times the load pressure high-passed at
    ``dp_highpass_Hz``). The reference ``yr`` is in N (``yr[0]``) and N/s (``yr[1]``).
    The simulator runs it like :class:`backstep.controller.PIDController`.
    """

    kp_V_per_N: float
    ki_V_per_N_s: float = 0.0
    kd_V_s_per_N: float = 0.0
    kff_V_s_per_N: float = 0.0
    kdp_V_per_Pa: float = 0.0
    derivative_filter_Hz: float = 500.0
    dp_highpass_Hz: float = 10.0
    delay_samples: int = 0

    def __post_init__(self) -> None:
        for name in ("kp_V_per_N", "ki_V_per_N_s", "kd_V_s_per_N", "kff_V_s_per_N",
                     "kdp_V_per_Pa"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"PIDFForceController.{name} = {v!r}: expected a finite"
                                 f" number >= 0")
        for name in ("derivative_filter_Hz", "dp_highpass_Hz"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v > 0):
                raise ValueError(f"PIDFForceController.{name} = {v!r}: expected a positive"
                                 f" frequency in Hz")
        if self.delay_samples not in (0, 1):
            raise ValueError(f"PIDFForceController.delay_samples = {self.delay_samples!r}:"
                             f" expected 0 or 1")

    @property
    def structure(self) -> PIDFForceStructure:
        return PIDFForceStructure(float(self.derivative_filter_Hz), float(self.dp_highpass_Hz),
                                  self.delay_samples)

    @property
    def schedule(self) -> Schedule:
        return Schedule((1.0,) * 5)

    @property
    def mode(self) -> ControlMode:
        """Force control on the load cell (what the simulator's metrics judge)."""
        return ControlMode("force")

    def gain_vector(self) -> np.ndarray:
        return np.array([self.kp_V_per_N, self.ki_V_per_N_s, self.kd_V_s_per_N,
                         self.kff_V_s_per_N, self.kdp_V_per_Pa])

    def schedule_vector(self) -> np.ndarray:
        return np.r_[np.ones(5), 0.0, 0.0]

    def parameters(self, rig: Rig) -> np.ndarray:
        return np.zeros(0)


def linearised_force_plant(rig: Rig, specimen: SpecimenModel, force_N: float,
                           frame_stiffness_N_per_m: float | None = None) -> control.StateSpace:
    """Continuous ``StateSpace`` from u (V) to (load-cell force N, load pressure Pa).

    The design model (Eq. 5) at rest carrying ``force_N``, its specimen linearised there;
    with ``frame_stiffness_N_per_m`` (k_f) in series the spring the piston sees is
    ``1 / (1/phi' + 1/k_f)`` (massless junction), and the load cell reads that spring.
    """
    d = _deformation_at(specimen, force_N)
    k_s = float(specimen.evaluate(np.array([d]))[1][0])
    if not k_s > 0:
        raise ValueError(f"linearised_force_plant: the specimen's stiffness at {force_N:g} N is"
                         f" {k_s:g} N/m; a force loop needs a positive stiffness")
    k = k_s if frame_stiffness_N_per_m is None else 1.0 / (1.0 / k_s + 1.0 / frame_stiffness_N_per_m)
    x1 = d if frame_stiffness_N_per_m is None else d + force_N / frame_stiffness_N_per_m
    from backstep.specimen import LinearSpecimen

    spring = LinearSpecimen(valid_range_m=(x1 - 1.0, x1 + 1.0), coefficients_N=(force_N - k * x1, k))
    f = plant_function(spring)
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    xdot = f(x, u, rig.parameter_vector())[0]
    x0 = np.array(rest_state(rig, spring, x1))
    A = np.asarray(ca.Function("A", [x, u], [ca.jacobian(xdot, x)])(x0, 0.0))
    B = np.asarray(ca.Function("B", [x, u], [ca.jacobian(xdot, u)])(x0, 0.0))
    C = np.array([[k, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    return control.ss(A, B, C, np.zeros((2, 1)))


def _deformation_at(specimen: SpecimenModel, force_N: float) -> float:
    lo, hi = specimen.valid_range_m
    d = 0.5 * (lo + hi)
    for _ in range(60):
        phi, dphi, _ = specimen.evaluate(np.array([d]))
        if not dphi[0] > 0:
            raise ValueError(f"the specimen's stiffness at {d:g} m is {dphi[0]:g} N/m; a force"
                             f" loop needs a positive stiffness")
        step = (phi[0] - force_N) / dphi[0]
        d -= step
        if abs(step) <= 1e-14 * max(1.0, abs(d)) + 1e-18:
            return float(d)
    raise ValueError(f"no deformation of the specimen carries {force_N:g} N (Newton from the"
                     f" middle of its valid range {lo:g}..{hi:g} m did not converge)")


@dataclass(frozen=True)
class PIDFTuning:
    """The tuned PIDF force loop and its margins on the linearised, sampled plant.

    ``resonance_damping`` is the smallest damping ratio of the inner loop's (Delta-P
    damped) poles above 50 Hz, before and after the Delta-P term.
    """

    controller: PIDFForceController
    gain_margin_dB: float
    phase_margin_deg: float
    crossover_Hz: float
    resonance_damping: tuple[float, float]
    force_N: float
    stiffness_N_per_m: float


def _sampled_force_loop(rig: Rig, plant: control.StateSpace, delay_samples: int, kdp: float,
                        dp_highpass_Hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A, B, C) of the sampled plant with the Delta-P loop closed, from v to F: states
    (plant, [delayed u], high-pass), ``u = v - kdp h``."""
    T = 1.0 / rig.limits.sample_rate_Hz
    sd = control.c2d(plant, T, "zoh")
    Ad, Bd, Cd = np.asarray(sd.A), np.asarray(sd.B), np.asarray(sd.C)
    n = Ad.shape[0]
    if delay_samples:  # the command computed now is applied from the next sample
        Ad = np.block([[Ad, Bd], [np.zeros((1, n + 1))]])
        Bd = np.r_[np.zeros((n, 1)), np.ones((1, 1))]
        Cd = np.c_[Cd, np.zeros((2, 1))]
        n += 1
    a = _filter_pole(dp_highpass_Hz, T)
    # h_k = a (h_(k-1) + dP_k - dP_(k-1)): with q_k = h_k - a dP_k, q_(k+1) = a q_k + a(a - 1) dP_k
    # ... and h_k = q_k + a dP_k.
    cF, cP = Cd[0:1], Cd[1:2]
    A = np.block([[Ad - kdp * Bd @ (a * cP), -kdp * Bd], [a * (a - 1) * cP, np.array([[a]])]])
    B = np.r_[Bd, np.zeros((1, 1))]
    C = np.c_[cF, np.zeros((1, 1))]
    return A, B, C


def _min_damping(A: np.ndarray, T: float, above_Hz: float = 50.0) -> float:
    s = np.log(np.linalg.eigvals(A).astype(complex)) / T
    s = s[np.abs(s) > 2 * math.pi * above_Hz]
    return float(np.min(-s.real / np.abs(s))) if s.size else 1.0


@dataclass(frozen=True)
class _Loop:
    """A sampled SISO plant (A, B, C) and its frequency response on a fixed grid."""

    A: np.ndarray
    B: np.ndarray
    C: np.ndarray
    T: float
    z: np.ndarray
    response: np.ndarray

    @classmethod
    def of(cls, A: np.ndarray, B: np.ndarray, C: np.ndarray, T: float, points: int = 4000
           ) -> _Loop:
        w = 2 * math.pi * np.logspace(-1, math.log10(0.4999 / T), points)
        z = np.exp(1j * w * T)
        n = A.shape[0]
        M = z[:, None, None] * np.eye(n)[None] - A[None]
        resp = (C @ np.linalg.solve(M, np.broadcast_to(B, (points, n, 1))))[:, 0, 0]
        return cls(A, B, C, T, z, resp)


def _pidf_response(z: np.ndarray, T: float, kp: float, ki: float, kd: float, a_d: float
                   ) -> np.ndarray:
    return kp + ki * T * z / (z - 1) + kd * (1 - a_d) * (z - 1) / (T * (z - a_d))


def _grid_margins(L: np.ndarray, z: np.ndarray, T: float) -> tuple[float, float, float]:
    """(gain margin dB, phase margin deg, crossover rad/s) of a loop's response on a grid:
    the last gain crossover, and the smallest gain margin at a phase crossing above it."""
    w = np.angle(z) / T
    mag = np.abs(L)
    phase = np.unwrap(np.angle(L))
    down = np.nonzero((mag[:-1] >= 1) & (mag[1:] < 1))[0]
    if down.size == 0:
        return math.inf, math.nan, math.nan
    i = down[-1]
    f = (0 - math.log(mag[i])) / (math.log(mag[i + 1]) - math.log(mag[i]))
    wc = w[i] + f * (w[i + 1] - w[i])
    ph = phase[i] + f * (phase[i + 1] - phase[i])
    pm = (math.degrees(ph) + 360.0) % 360.0 - 180.0  # 180 + phase, in (-180, 180]
    # Phase crossings of -180 deg (mod 360) with |L| < 1: the gain margin.
    k = np.floor((phase + math.pi) / (2 * math.pi))
    cross = np.nonzero(k[1:] != k[:-1])[0]
    gms = [-20 * math.log10(mag[j]) for j in cross if mag[j] < 1]
    return (min(gms) if gms else math.inf), pm, wc


def _closed_loop_stable(loop: _Loop, kp: float, ki: float, kd: float, a_d: float) -> bool:
    """Eigenvalues of the PIDF + plant loop with unity feedback inside the unit circle
    (the plant's own integrator is closed by the loop)."""
    T = loop.T
    # PIDF states (I_(k-1), e_(k-1), D_(k-1)); u_k = kp e + ki (I + T e) + kd D_k with
    # D_k = a D + (1 - a)(e - e_prev) / T: u = Cc xc + Dc e.
    b = (1 - a_d) / T
    Ac = np.array([[1.0, 0, 0], [0, 0, 0], [0, -b, a_d]])
    Bc = np.array([[T], [1.0], [b]])
    Cc = np.array([[ki, -kd * b, kd * a_d]])
    Dc = kp + ki * T + kd * b
    A, B, C = loop.A, loop.B, loop.C
    # e = -y = -C x: x+ = A x + B (Cc xc - Dc C x), xc+ = Ac xc - Bc C x
    M = np.block([[A - Dc * B @ C, B @ Cc], [-Bc @ C, Ac]])
    return bool(np.max(np.abs(np.linalg.eigvals(M))) < 1.0)


def tune_pidf(rig: Rig, specimen: SpecimenModel, force_N: float, *,
              frame_stiffness_N_per_m: float | None = None, delay_samples: int = 0,
              gain_margin_dB: float = 6.0, phase_margin_deg: float = 45.0,
              integral_ratio: float = 0.2, dp_highpass_Hz: float = 10.0,
              derivative_filter_Hz: float = 500.0) -> PIDFTuning:
    """A PIDF force loop with feed-forward and Delta-P damping, by the book.

    On the design model linearised at rest carrying ``force_N`` (with the frame's
    stiffness in series if given), sampled with a zero-order hold (and the delay):

    1. the Delta-P gain that best damps the oil-column resonance (the largest smallest
       damping ratio of the poles above 50 Hz with the high-passed load pressure fed
       back; 41 gains from 0 to where the Delta-P loop alone goes unstable);
    2. on that inner loop, the PIDF of the largest crossover meeting ``gain_margin_dB``
       and ``phase_margin_deg`` with a stable closed loop: kp on a 1/3-octave grid, the
       derivative time from (0, 0.1, 0.2, 0.4) / crossover, the integral corner
       ``integral_ratio`` x the crossover (as :func:`tune_pi`);
    3. the feed-forward ``kff = 1 / G0`` with ``G0 = lim s P(s)``: the plant's
       integrating gain (N/s per V), so the reference's rate is commanded directly.

    Raises
    ------
    ValueError
        If no gains meet the margins, or the specimen's stiffness is not positive there.

    Examples
    --------
    >>> from backstep.rig import paper_rig
    >>> from backstep.specimen import paper_case
    >>> rig = paper_rig()
    >>> t = tune_pidf(rig, paper_case(1, rig), 450.0)
    >>> t.gain_margin_dB >= 6 and t.phase_margin_deg >= 45
    True
    """
    T = 1.0 / rig.limits.sample_rate_Hz
    plant = linearised_force_plant(rig, specimen, force_N, frame_stiffness_N_per_m)
    # 1. Delta-P damping.
    open_damping = _min_damping(_sampled_force_loop(rig, plant, delay_samples, 0.0,
                                                    dp_highpass_Hz)[0], T)
    scale = rig.limits.u_max_V / rig.supply_pressure_Pa  # 10 V per P_s: a unit gain
    best_kdp, best_zeta = 0.0, open_damping
    for kdp in scale * np.logspace(-3, 1, 41):
        A = _sampled_force_loop(rig, plant, delay_samples, kdp, dp_highpass_Hz)[0]
        zeta = _min_damping(A, T)
        if zeta <= 0:
            break
        if zeta > best_zeta:
            best_kdp, best_zeta = float(kdp), zeta
    loop = _Loop.of(*_sampled_force_loop(rig, plant, delay_samples, best_kdp, dp_highpass_Hz), T)
    # 3. The integrating gain from the continuous plant (the high-pass is 0 at DC).
    Ac, Bc, Cc = np.asarray(plant.A), np.asarray(plant.B), np.asarray(plant.C)[0:1]
    s0 = 1e-3
    G0 = float(np.real(s0 * (Cc @ np.linalg.solve(s0 * np.eye(Ac.shape[0]) - Ac, Bc))[0, 0]))
    # 2. PIDF.
    a_d = _filter_pole(derivative_filter_Hz, T)
    best: tuple[float, float, float, float, float, float] | None = None
    for kp in np.logspace(-8, 0, 97):
        _, _, wgc = _grid_margins(kp * loop.response, loop.z, T)
        if not np.isfinite(wgc) or wgc <= 0:
            continue
        ki = kp * integral_ratio * wgc
        for ratio in (0.0, 0.1, 0.2, 0.4):
            kd = kp * ratio / wgc
            L = _pidf_response(loop.z, T, kp, ki, kd, a_d) * loop.response
            gm, pm, wc = _grid_margins(L, loop.z, T)
            if gm >= gain_margin_dB and pm >= phase_margin_deg and (
                    best is None or wc > best[5]) and _closed_loop_stable(loop, kp, ki, kd, a_d):
                best = (kp, ki, kd, gm, pm, wc)
    if best is None:
        raise ValueError(f"no PIDF gains meet the margins ({gain_margin_dB:g} dB,"
                         f" {phase_margin_deg:g} deg) on the linearised force loop")
    kp, ki, kd, gm, pm, wc = best
    ctrl = PIDFForceController(kp, ki, kd, 1.0 / G0, best_kdp, derivative_filter_Hz,
                               dp_highpass_Hz, delay_samples)
    k = float(np.asarray(plant.C)[0, 0])
    return PIDFTuning(ctrl, gm, pm, wc / (2 * math.pi), (open_damping, best_zeta), float(force_N), k)
