"""Sampled-data closed-loop simulation: 5 kHz ZOH, saturation, delay, noise, estimator.

One control period is one SX ``Function`` (``closed_loop_step``): measure (with noise
and quantisation), estimate the velocity, evaluate the law with its reduction schedule,
saturate, optionally delay by one sample, hold, and integrate the plant over the period
with CasADi's fixed-step ``rk`` integrator (RK4, ``substeps`` steps). ``mapaccum`` unrolls
it over a chunk of samples, compiled once to C (:mod:`backstep.compile`); the same
closed loop with cvodes per sample interval (:func:`simulate_cvodes`) is the accuracy
reference the tests hold it against.

Examples
--------
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> from backstep.reference import SineReference
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig), gains=(900, 1000, 1000, 1000),
...                               schedule=Schedule((0.1,) * 4, 0.02))
>>> ref = SineReference(30.0, 0.8e-3, 1.8e-3)
>>> res = simulate(rig, ctrl, ref, options=SimulationOptions(duration_s=0.3))
>>> res.metrics.steady_state_peak_error_V < 0.01   # the model plant: near-perfect
True
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.signal

from backstep.compile import compiled
from backstep.law import BacksteppingLaw, hydraulic_law, scheduled_control
from backstep.reference import InfeasibleReference, Reference, check_feasibility
from backstep.rig import Rig
from backstep.specimen import SpecimenModel
from backstep.validation import (
    PlantModel,
    measurement_quantisation,
    model_plant,
    sensor_noise_sigma,
)

__all__ = [
    "Schedule",
    "BacksteppingController",
    "PIDController",
    "SimulationOptions",
    "Metrics",
    "SimulationResult",
    "SimulationDiverged",
    "IntegratorFailure",
    "simulate",
    "simulate_cvodes",
    "controller_step_function",
    "closed_loop_step_function",
    "rollout_function",
    "schedule_expression",
    "schedule_parameters",
    "velocity_observer",
    "measurement_quantisation",
    "sensor_noise_sigma",
    "rest_state",
    "plant_rest_state",
    "compute_metrics",
]

Shape = Literal["linear", "smoothstep"]
AppliesTo = Literal["all", "feedback"]


class SimulationDiverged(RuntimeError):
    """The closed loop left the physical envelope (or produced NaN/Inf)."""


class IntegratorFailure(RuntimeError):
    """An integrator reported failure."""


@dataclass(frozen=True)
class Schedule:
    """Transient gain reduction (paper Section 4): rho_i(t) from rho0_i to 1 at T_r.

    ``rho_i(t) = rho0_i + (1 - rho0_i) s(min(t/T_r, 1))`` with ``s(tau) = tau`` or
    ``3 tau^2 - 2 tau^3``. ``applies_to="feedback"`` is the paper's literal scheme
    (reduced gains in the feedback part only), ``"all"`` evaluates the law with rho C.
    """

    rho0: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    duration_s: float = 0.0
    shape: Shape = "smoothstep"
    applies_to: AppliesTo = "all"

    def __post_init__(self) -> None:
        rho0 = tuple(float(r) for r in self.rho0)
        if not all(math.isfinite(r) and 0 < r <= 1 for r in rho0):
            raise ValueError(f"schedule.rho0 must be in (0, 1], got {rho0}")
        object.__setattr__(self, "rho0", rho0)
        if not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ValueError(f"schedule.duration_s must be >= 0, got {self.duration_s}")
        if self.shape not in ("linear", "smoothstep"):
            raise ValueError(f"schedule.shape must be 'linear' or 'smoothstep', got {self.shape!r}")
        if self.applies_to not in ("all", "feedback"):
            raise ValueError(
                f"schedule.applies_to must be 'all' or 'feedback', got {self.applies_to!r}"
            )

    @property
    def active(self) -> bool:
        return self.duration_s > 0 and any(r < 1 for r in self.rho0)

    def factors(self, t: np.ndarray) -> np.ndarray:
        """rho (n, N) at the times ``t``."""
        t = np.asarray(t, dtype=float)
        rho0 = np.asarray(self.rho0)[:, None]
        if not self.active:
            return np.ones((rho0.shape[0], t.size))
        tau = np.clip(t / self.duration_s, 0.0, 1.0)[None, :]
        s = tau if self.shape == "linear" else 3 * tau**2 - 2 * tau**3
        return rho0 + (1 - rho0) * s

    def to_dict(self) -> dict[str, Any]:
        if not self.active:
            return {"kind": "none"}
        return {"kind": "ramp", "rho0": list(self.rho0), "duration_s": self.duration_s,
                "shape": self.shape, "applies_to": self.applies_to}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Schedule:
        kind = data.get("kind") if isinstance(data, dict) else None
        if kind == "none":
            return cls()
        if kind != "ramp":
            raise ValueError(f"schedule.kind must be 'ramp' or 'none', got {kind!r}")
        try:
            return cls(tuple(data["rho0"]), float(data["duration_s"]),
                       data.get("shape", "smoothstep"), data.get("applies_to", "all"))
        except KeyError as exc:
            raise ValueError(f"schedule.{exc.args[0]} is missing") from None


Velocity = Literal["observer", "true"]


@dataclass(frozen=True)
class BacksteppingController:
    """The paper's law with its gains, schedule and what it measures.

    ``velocity="observer"``: x2 from :func:`velocity_observer` (the rig has no velocity
    sensor); ``"true"``: ideal full-state feedback. ``force_feedback``: phi(x1) replaced
    by the load-cell force. ``delay_samples``: 0 or 1 sample of computation delay.
    """

    specimen: SpecimenModel
    gains: tuple[float, ...] = (900.0, 1000.0, 1000.0, 1000.0)
    schedule: Schedule = Schedule()
    force_feedback: bool = False
    velocity: Velocity = "observer"
    observer_bandwidth_Hz: float = 200.0
    delay_samples: int = 0

    def __post_init__(self) -> None:
        gains = tuple(float(c) for c in self.gains)
        if len(gains) != 4 or not all(math.isfinite(c) and c > 0 for c in gains):
            raise ValueError(f"gains must be four positive numbers C1..C4, got {self.gains}")
        object.__setattr__(self, "gains", gains)
        if self.velocity not in ("observer", "true"):
            raise ValueError(f"velocity must be 'observer' or 'true', got {self.velocity!r}")
        if self.delay_samples not in (0, 1):
            raise ValueError(f"delay_samples must be 0 or 1, got {self.delay_samples!r}")
        if not self.observer_bandwidth_Hz > 0:
            raise ValueError("observer_bandwidth_Hz must be positive")

    @property
    def law(self) -> BacksteppingLaw:
        return _law(self.specimen, self.force_feedback)


@dataclass(frozen=True)
class PIDController:
    """The industry baseline: discrete PI(D) on the position error, anti-windup."""

    kp_V_per_m: float
    ki_V_per_m_s: float = 0.0
    kd_V_s_per_m: float = 0.0
    derivative_filter_Hz: float = 500.0
    delay_samples: int = 0

    def __post_init__(self) -> None:
        for name in ("kp_V_per_m", "ki_V_per_m_s", "kd_V_s_per_m"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0):
                raise ValueError(f"PIDController.{name} must be >= 0, got {v}")
        if self.delay_samples not in (0, 1):
            raise ValueError("delay_samples must be 0 or 1")


Controller = BacksteppingController | PIDController


@functools.lru_cache(maxsize=64)
def _law(specimen: SpecimenModel, force_feedback: bool) -> BacksteppingLaw:
    return hydraulic_law(specimen, force_feedback=force_feedback)


def velocity_observer(rig: Rig, bandwidth_Hz: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Discrete current-estimator matrices (Ad, Bd, L) for (x1, x2).

    Kinematic model driven by the *measured* acceleration ``(A P - F)/M``: the rig
    measures pressure and load-cell force, so the acceleration is known up to friction
    and the observer's only job is to remove drift from position. That needs far less
    bandwidth than differentiating the laser signal (a filtered differentiator of the
    same noise would need its corner near the loop's bandwidth, ~160 Hz at C ~ 1000,
    and then lags 1 ms at 30 Hz). Poles at ``exp(-w T)`` and ``exp(-1.5 w T)``,
    ``w = 2 pi bandwidth``; ZOH-exact discretisation at the sample rate.
    """
    T = 1.0 / rig.limits.sample_rate_Hz
    M, b = rig.actuator.mass_kg, rig.actuator.damping_N_s_per_m
    Ao = np.array([[0.0, 1.0], [0.0, -b / M]])
    Bo = np.array([[0.0], [1.0]])
    aug = scipy.linalg.expm(np.block([[Ao, Bo], [np.zeros((1, 3))]]) * T)
    Ad, Bd = aug[:2, :2], aug[:2, 2:]
    w = 2 * math.pi * bandwidth_Hz
    poles = np.exp(-np.array([1.0, 1.5]) * w * T)
    Cm = np.array([[1.0, 0.0]])
    L = scipy.signal.place_poles(Ad.T, (Cm @ Ad).T, poles).gain_matrix.T
    return Ad, Bd.ravel(), L.ravel()


def rest_state(rig: Rig, specimen: SpecimenModel, position_m: float
               ) -> tuple[float, float, float, float]:
    """At rest at ``position_m``, the pressure holding the specimen's force (design model)."""
    force = float(specimen.evaluate(np.array([position_m]))[0][0])
    return (float(position_m), 0.0, force / rig.actuator.area_m2, 0.0)


def controller_state_size(controller: Controller) -> int:
    return 5 if isinstance(controller, BacksteppingController) else 4


def controller_step_function(controller: Controller, rig: Rig, saturate: bool = True
                             ) -> ca.Function:
    """``Function`` controller_step(xc, y, v_true, yr, rho, C, p) -> (xc_next, u_cmd, u, v_hat).

    ``y`` is the measured (position, pressure, spool, force), ``u_cmd`` the unsaturated
    command, ``u`` the command applied over the coming period (saturated, and one sample
    old with ``delay_samples=1``). Backstepping state ``xc = (x1_hat, x2_hat, P_prev,
    F_prev, u_prev)``. ``saturate=False`` leaves the limit out (for the tuning NLP, which
    constrains the command instead, so that its rollout stays smooth).
    """
    u_max = rig.limits.u_max_V if saturate else math.inf
    T = 1.0 / rig.limits.sample_rate_Hz
    nc = controller_state_size(controller)
    xc = ca.SX.sym("xc", nc)
    y = ca.SX.sym("y", 4)
    v_true = ca.SX.sym("v_true")
    yr = ca.SX.sym("yr", 5)
    rho = ca.SX.sym("rho", 4)
    C = ca.SX.sym("C", 4)
    p = ca.SX.sym("p", 8)
    if isinstance(controller, BacksteppingController):
        Ad, Bd, L = velocity_observer(rig, controller.observer_bandwidth_Hz)
        M, A = rig.actuator.mass_kg, rig.actuator.area_m2
        acc = 0.5 * ((A * xc[2] - xc[3]) + (A * y[1] - y[3])) / M  # trapezoidal hold
        pred = ca.mtimes(ca.DM(Ad), xc[:2]) + ca.DM(Bd) * acc
        est = pred + ca.DM(L) * (y[0] - pred[0])
        v = est[1] if controller.velocity == "observer" else v_true
        x_ctrl = ca.vertcat(y[0], v, y[1], y[2])
        law = controller.law
        u_cmd = scheduled_control(
            law, x_ctrl, yr, C, rho, p, y[3] if law.n_w else None,
            controller.schedule.applies_to,
        )
        u_sat = ca.fmin(ca.fmax(u_cmd, -u_max), u_max) if saturate else u_cmd
        u_out = xc[4] if controller.delay_samples else u_sat
        xc_next = ca.vertcat(est, y[1], y[3], u_sat)
        v_hat = est[1]
    else:
        e = yr[0] - y[0]
        a_f = math.exp(-2 * math.pi * controller.derivative_filter_Hz * T)
        d = a_f * xc[2] + (1 - a_f) * (e - xc[1]) / T
        u_unclamped = (controller.kp_V_per_m * e + controller.ki_V_per_m_s * xc[0]
                       + controller.kd_V_s_per_m * d)
        # Conditional integration: freeze the integrator while saturated and pushing out.
        saturated = ca.fabs(u_unclamped) >= u_max
        same_sign = e * u_unclamped > 0
        integ = ca.if_else(ca.logic_and(saturated, same_sign), xc[0], xc[0] + e * T)
        u_cmd = u_unclamped
        u_sat = ca.fmin(ca.fmax(u_cmd, -u_max), u_max)
        u_out = xc[3] if controller.delay_samples else u_sat
        xc_next = ca.vertcat(integ, e, d, u_sat)
        v_hat = d
    return ca.Function(
        "controller_step",
        [xc, y, v_true, yr, rho, C, p],
        [xc_next, u_cmd, u_out, v_hat],
        ["xc", "y", "v_true", "yr", "rho", "C", "p"],
        ["xc_next", "u_cmd", "u", "v_hat"],
    )


def initial_controller_state(controller: Controller, y0: np.ndarray, yr0: np.ndarray,
                             u0: float = 0.0) -> np.ndarray:
    if isinstance(controller, BacksteppingController):
        return np.array([y0[0], 0.0, y0[1], y0[3], u0])
    return np.array([0.0, yr0[0] - y0[0], 0.0, u0])


def _plant_integrator(plant: PlantModel, T: float, substeps: int) -> ca.Function:
    x = ca.SX.sym("x", plant.n_states)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", plant.rhs.size1_in(2))
    dae = {"x": x, "u": u, "p": p, "ode": plant.rhs(x, u, p)[0]}
    return ca.integrator(f"{plant.name}_rk4", "rk", dae, 0.0, T,
                         {"simplify": True, "number_of_finite_elements": substeps})


def schedule_expression(t: ca.SX | ca.MX, sched: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """rho(t) as an expression of ``sched = (rho0_1..rho0_4, T_r, smooth)`` (Section 4).

    The same formula as :meth:`Schedule.factors`, for use inside rollouts and NLPs where
    rho0 and T_r may be decision variables. ``smooth`` is 1 for smoothstep, 0 for linear.
    """
    tau = ca.fmin(t / ca.fmax(sched[4], 1e-12), 1.0)
    s = ca.if_else(sched[5] > 0.5, 3 * tau**2 - 2 * tau**3, tau)
    return sched[:4] + (1 - sched[:4]) * s


def schedule_parameters(schedule: Schedule) -> np.ndarray:
    """``sched`` vector of :func:`schedule_expression` for a :class:`Schedule`."""
    if not schedule.active:
        return np.array([1.0, 1.0, 1.0, 1.0, 0.0, 0.0])
    return np.r_[schedule.rho0, schedule.duration_s, float(schedule.shape == "smoothstep")]


def closed_loop_step_function(plant: PlantModel, controller: Controller, rig: Rig,
                              substeps: int = 2, quantise: bool = False,
                              noise: bool = True, saturate: bool = True,
                              offset: bool = False) -> ca.Function:
    """One period: ``closed_loop_step(xp, xc, k, yr, [noise], [du], C, sched, pc, pp)``.

    ``du`` (with ``offset``) is added to the controller's command before the valve (an
    excitation or dither signal, V); the sum is saturated again.

    ``k`` is the sample counter (t = k/fs for the schedule), ``sched`` the schedule
    parameters (:func:`schedule_parameters`), ``pc`` the plant parameters the controller
    believes, ``pp`` the plant's own. Outputs ``(xp_next, xc_next, k_next, u_cmd, u,
    v_hat[, y])`` with ``y`` the measurement taken at the start of the period (noise
    added, optionally quantised), output only when noise or quantisation is on.
    """
    fs = rig.limits.sample_rate_Hz
    ctrl = controller_step_function(controller, rig, saturate)
    integ = _plant_integrator(plant, 1.0 / fs, substeps)
    xp = ca.SX.sym("xp", plant.n_states)
    xc = ca.SX.sym("xc", ctrl.size1_in(0))
    k = ca.SX.sym("k")
    yr = ca.SX.sym("yr", 5)
    nz = ca.SX.sym("noise", plant.n_sensors)
    C = ca.SX.sym("C", 4)
    sched = ca.SX.sym("sched", 6)
    pc = ca.SX.sym("pc", 8)
    pp = ca.SX.sym("pp", plant.rhs.size1_in(2))
    v_true = plant.rhs(xp, 0, pp)[2]
    y = _measure(plant, xp, pp, nz if noise else None, quantise)
    rho = schedule_expression(k / fs, sched)
    xc_next, u_cmd, u, v_hat = ctrl(xc, y, v_true, yr, rho, C, pc)
    du = ca.SX.sym("du")
    if offset:
        u_max = rig.limits.u_max_V
        u = u + du
        if saturate:
            u = ca.fmin(ca.fmax(u, -u_max), u_max)
    xp_next = integ(x0=xp, u=u, p=pp)["xf"]
    ins = [xp, xc, k, yr] + ([nz] if noise else []) + ([du] if offset else []) + [C, sched, pc, pp]
    names = (["xp", "xc", "k", "yr"] + (["noise"] if noise else []) + (["du"] if offset else [])
             + ["C", "sched", "pc", "pp"])
    outs = [xp_next, xc_next, k + 1, u_cmd, u, v_hat]
    out_names = ["xp_next", "xc_next", "k_next", "u_cmd", "u", "v_hat"]
    if noise or quantise:
        outs.append(y)
        out_names.append("y")
    return ca.Function("closed_loop_step", ins, outs, names, out_names)


def _measure(plant: PlantModel, xp: ca.SX, pp: ca.SX, noise: ca.SX | None, quantise: bool
             ) -> ca.SX:
    """What the controller reads: raw transducers + noise, each rounded to its ADC step,
    combined into (position, pressure difference, spool, force)."""
    s = plant.sensor_function()(xp, pp)
    if noise is not None:
        s = s + noise
    if quantise:
        q = plant.sensor_quantum
        steps = [ca.floor(s[i] / q[i] + 0.5) * q[i] if q[i] > 0 else s[i]
                 for i in range(plant.n_sensors)]
        s = ca.vertcat(*steps)
    return ca.mtimes(ca.DM(plant.sensor_matrix), s)


def rollout_function(step: ca.Function, n: int, name: str = "closed_loop_rollout"
                     ) -> ca.Function:
    """``step`` unrolled over ``n`` samples with ``mapaccum``.

    Inputs: initial (xp, xc, k), per-sample matrices (yr and noise, n columns), and
    the constant inputs (C, sched, pc, pp) as single columns, repeated inside the graph
    (not copied in from Python). Outputs as the step's, with n columns.
    """
    acc = step.mapaccum(f"{name}_acc", n, 3)
    n_seq = step.n_in() - 7  # yr [, noise] [, du]
    ins = [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(3)]
    ins += [ca.MX.sym(step.name_in(i), step.size1_in(i), n) for i in range(3, 3 + n_seq)]
    ins += [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(3 + n_seq, step.n_in())]
    args = ins[: 3 + n_seq] + [ca.repmat(v, 1, n) for v in ins[3 + n_seq:]]
    return ca.Function(name, ins, acc(*args), step.name_in(), step.name_out())


@dataclass(frozen=True)
class SimulationOptions:
    """How to simulate. Noise (1 sigma, from the rig's sensors) and quantisation are off
    by default; ``seed`` makes noisy runs reproducible."""

    duration_s: float = 0.5
    substeps: int = 2
    noise: bool = False
    quantise: bool = False
    seed: int = 0
    initial_state: tuple[float, ...] | None = None
    compiled: bool = True
    check_feasibility: bool = True
    chunk: int = 1000

    def __post_init__(self) -> None:
        if not (math.isfinite(self.duration_s) and self.duration_s > 0):
            raise ValueError(f"duration_s must be positive, got {self.duration_s}")
        if not (isinstance(self.substeps, int) and self.substeps >= 1):
            raise ValueError(f"substeps must be an integer >= 1, got {self.substeps}")
        if self.initial_state is not None and len(self.initial_state) != 4:
            raise ValueError("initial_state must hold x1..x4")


@dataclass(frozen=True)
class Metrics:
    """Tracking metrics; errors in displacement-sensor volts, as the paper reads them."""

    steady_state_peak_error_V: float
    rms_error_V: float
    max_abs_u_V: float
    saturated_fraction: float
    settling_time_s: float
    window_s: float

    def to_dict(self) -> dict[str, float]:
        return dataclasses.asdict(self)


@dataclass(frozen=True)
class SimulationResult:
    """A closed-loop run; arrays are indexed (signal, time).

    ``measured`` holds the signals the controller saw (position, pressure, spool,
    force) when noise or quantisation was on, else None (they equal the plant's).
    """

    t: np.ndarray
    x: np.ndarray
    u_cmd: np.ndarray
    u_applied: np.ndarray
    reference: np.ndarray
    error_m: np.ndarray
    schedule: np.ndarray
    velocity_estimate: np.ndarray
    measured: np.ndarray | None
    metrics: Metrics
    plant: str
    displacement_V_per_m: float
    state_names: tuple[str, ...] = field(default=())

    @property
    def error_V(self) -> np.ndarray:
        return self.error_m * self.displacement_V_per_m

    def to_dict(self) -> dict[str, Any]:
        return {"plant": self.plant, "samples": int(self.t.size),
                "duration_s": float(self.t[-1] + (self.t[1] - self.t[0])),
                "metrics": self.metrics.to_dict()}

    def save(self, path: str | Path) -> None:
        """Arrays to ``.npz`` (no pickles), with metrics as JSON inside."""
        arrays: dict[str, np.ndarray] = {
            "t": self.t, "x": self.x, "u_cmd": self.u_cmd, "u_applied": self.u_applied,
            "reference": self.reference, "error_m": self.error_m, "schedule": self.schedule,
            "velocity_estimate": self.velocity_estimate,
            "info": np.array(json.dumps(self.to_dict())),
        }
        if self.measured is not None:
            arrays["measured"] = self.measured
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


def compute_metrics(t: np.ndarray, error_m: np.ndarray, u_cmd: np.ndarray, reference: Reference,
                    rig: Rig) -> Metrics:
    """Metrics over the final 5 reference periods (or the final 20 % if aperiodic)."""
    T = t[1] - t[0]
    duration = t[-1] + T
    period = reference.period_s
    window = 5 * period if period and 5 * period <= 0.8 * duration else 0.2 * duration
    sel = t >= duration - window - 1e-12
    e_V = error_m * rig.sensors.displacement_V_per_m
    peak = float(np.max(np.abs(e_V[sel])))
    rms = float(np.sqrt(np.mean(e_V[sel] ** 2)))
    band = max(2 * peak, 0.01 * reference.span_m * rig.sensors.displacement_V_per_m)
    outside = np.nonzero(np.abs(e_V) > band)[0]
    settling = float(t[outside[-1]] + T) if outside.size else 0.0
    u_max = rig.limits.u_max_V
    return Metrics(
        steady_state_peak_error_V=peak,
        rms_error_V=rms,
        max_abs_u_V=float(np.max(np.abs(u_cmd))),
        saturated_fraction=float(np.mean(np.abs(u_cmd) > u_max)),
        settling_time_s=settling,
        window_s=float(window),
    )


@functools.lru_cache(maxsize=32)
def _rollout(plant: PlantModel, controller: Controller, rig: Rig, substeps: int, quantise: bool,
             noise: bool, chunk: int, use_compiled: bool, offset: bool = False) -> ca.Function:
    step = closed_loop_step_function(plant, controller, rig, substeps, quantise, noise,
                                     offset=offset)
    roll = rollout_function(step, chunk)
    return compiled(roll) if use_compiled else roll


def plant_rest_state(plant: PlantModel, position_m: float) -> np.ndarray:
    """The plant at rest at ``position_m``, its pressure holding its own specimen force."""
    return plant.rest_state(position_m)


def _prepare(rig: Rig, controller: Controller, reference: Reference, plant: PlantModel | None,
             options: SimulationOptions) -> tuple[PlantModel, np.ndarray, np.ndarray, np.ndarray,
                                                  np.ndarray]:
    if plant is None:
        if not isinstance(controller, BacksteppingController):
            raise ValueError("a PID controller needs an explicit plant")
        plant = model_plant(rig, controller.specimen)
    fs = rig.limits.sample_rate_Hz
    n = int(round(options.duration_s * fs))
    t = np.arange(n) / fs
    yr = reference.evaluate(t)
    if options.check_feasibility and isinstance(controller, BacksteppingController):
        # A periodic reference repeats: one period (plus a sample) decides feasibility.
        period = reference.period_s
        m = n if period is None else min(n, int(math.ceil(period * fs)) + 1)
        report = check_feasibility(controller.law, reference, rig.parameter_vector(), t[:m],
                                   rig.limits.u_max_V, rig.supply_pressure_Pa, yr=yr[:, :m])
        if not report.feasible:
            raise InfeasibleReference(report.message)
    if options.noise:
        noise = plant.sensor_noise[:, None] * np.random.default_rng(options.seed).standard_normal(
            (plant.n_sensors, n))
    else:
        noise = np.zeros((plant.n_sensors, n))
    if options.initial_state is None:
        xp0 = plant_rest_state(plant, yr[0, 0])
    else:
        xp0 = plant.initial_state(np.asarray(options.initial_state))
    return plant, t, yr, noise, xp0


def _schedule(controller: Controller) -> Schedule:
    return controller.schedule if isinstance(controller, BacksteppingController) else Schedule()


def _gains(controller: Controller) -> np.ndarray:
    if isinstance(controller, BacksteppingController):
        return np.asarray(controller.gains)
    return np.ones(4)


def _check_envelope(plant: PlantModel, xp: np.ndarray, t: np.ndarray) -> None:
    bad = ~np.isfinite(xp).all(axis=0)
    if plant.divergence_bounds.size:
        bad |= (np.abs(xp) > plant.divergence_bounds[:, None]).any(axis=0)
    if bad.any():
        k = int(np.argmax(bad))
        col = xp[:, k]
        detail = ", ".join(f"{n}={v:.3g}" for n, v in zip(plant.state_names, col, strict=True))
        raise SimulationDiverged(
            f"closed loop diverged at t = {t[k]:.4g} s ({detail}); limits"
            f" {dict(zip(plant.state_names, plant.divergence_bounds.tolist(), strict=True))}"
        )


def simulate(rig: Rig, controller: Controller, reference: Reference,
             plant: PlantModel | None = None, options: SimulationOptions | None = None,
             progress: Callable[[float], None] | None = None,
             input_offset: np.ndarray | None = None) -> SimulationResult:
    """Simulate the sampled-data closed loop with the fixed-step (RK4) integrator.

    ``input_offset`` (V, one value per sample) is added to the controller's command
    before the valve: an excitation or dither for identification experiments.

    Raises
    ------
    InfeasibleReference
        If the pure feedforward along the reference exceeds the limits (unless
        ``options.check_feasibility`` is off).
    SimulationDiverged
        If a state leaves the plant's envelope or becomes NaN/Inf.
    """
    options = options or SimulationOptions()
    plant, t, yr, noise, xp0 = _prepare(rig, controller, reference, plant, options)
    n = t.size
    chunk = min(options.chunk, n)
    measured = options.noise or options.quantise
    offset = input_offset is not None
    if offset:
        input_offset = np.asarray(input_offset, dtype=float).ravel()
        if input_offset.shape != (n,) or not np.isfinite(input_offset).all():
            raise ValueError(f"input_offset: expected {n} finite values (one per sample), got"
                             f" shape {input_offset.shape}")
    roll = _rollout(plant, controller, rig, options.substeps, options.quantise, options.noise,
                    chunk, options.compiled, offset)
    const = [_gains(controller), schedule_parameters(_schedule(controller)),
             rig.parameter_vector(), plant.parameters]
    y0 = plant.sensor_matrix @ (np.asarray(plant.sensor_function()(xp0, plant.parameters)).ravel()
                                + noise[:, 0])
    xc = initial_controller_state(controller, y0, yr[:, 0])
    xp = xp0
    pad = (-n) % chunk
    yr_p = np.pad(yr, ((0, 0), (0, pad)), mode="edge")
    noise_p = np.pad(noise, ((0, 0), (0, pad)))
    du_p = np.pad(input_offset, (0, pad)).reshape(1, -1) if input_offset is not None else None
    parts: dict[str, list[np.ndarray]] = {"x": [], "u_cmd": [], "u": [], "v_hat": [], "y": []}
    for k0 in range(0, n + pad, chunk):
        sl = slice(k0, k0 + chunk)
        seq = ([yr_p[:, sl]] + ([noise_p[:, sl]] if options.noise else [])
               + ([du_p[:, sl]] if du_p is not None else []))
        res = roll(xp, xc, float(k0), *seq, *const)
        xs = np.asarray(res[0])
        xp_traj = np.hstack([np.asarray(xp).reshape(-1, 1), xs[:, :-1]])
        _check_envelope(plant, xp_traj, (k0 + np.arange(chunk)) / rig.limits.sample_rate_Hz)
        parts["x"].append(xp_traj)
        parts["u_cmd"].append(np.asarray(res[3]))
        parts["u"].append(np.asarray(res[4]))
        parts["v_hat"].append(np.asarray(res[5]))
        if measured:
            parts["y"].append(np.asarray(res[6]))
        xp, xc = xs[:, -1], np.asarray(res[1])[:, -1]
        if progress is not None:
            progress(min(1.0, (k0 + chunk) / n))
    x = np.hstack(parts["x"])[:, :n]
    u_cmd = np.hstack(parts["u_cmd"]).ravel()[:n]
    u = np.hstack(parts["u"]).ravel()[:n]
    v_hat = np.hstack(parts["v_hat"]).ravel()[:n]
    y = np.hstack(parts["y"])[:, :n] if measured else None
    rho = _schedule(controller).factors(t)
    for arr, name in ((u_cmd, "commanded input"), (v_hat, "velocity estimate")):
        if not np.isfinite(arr).all():
            k = int(np.argmax(~np.isfinite(arr)))
            raise SimulationDiverged(f"{name} became non-finite at t = {t[k]:.4g} s")
    error = x[0] - yr[0]
    return SimulationResult(
        t=t, x=x, u_cmd=u_cmd, u_applied=u, reference=yr, error_m=error, schedule=rho,
        velocity_estimate=v_hat, measured=y,
        metrics=compute_metrics(t, error, u_cmd, reference, rig),
        plant=plant.name, displacement_V_per_m=rig.sensors.displacement_V_per_m,
        state_names=plant.state_names,
    )


def simulate_cvodes(rig: Rig, controller: Controller, reference: Reference,
                    plant: PlantModel | None = None, options: SimulationOptions | None = None,
                    *, abstol: float = 1e-10, reltol: float = 1e-10,
                    max_num_steps: int = 100000) -> SimulationResult:
    """The same closed loop with cvodes over each hold interval (accuracy reference).

    States are scaled by the plant's ``state_scale`` inside the integrator; the
    tolerances apply to the scaled states. Slow (a Python loop): for tests and checks.
    """
    options = options or SimulationOptions()
    plant, t, yr, noise, xp0 = _prepare(rig, controller, reference, plant, options)
    rho = _schedule(controller).factors(t)
    T = 1.0 / rig.limits.sample_rate_Hz
    xs = ca.SX.sym("xs", plant.n_states)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", plant.rhs.size1_in(2))
    scale = ca.DM(plant.state_scale)
    ode = plant.rhs(xs * scale, u, p)[0] / scale
    integ = ca.integrator("cvodes_hold", "cvodes", {"x": xs, "u": u, "p": p, "ode": ode}, 0.0, T,
                          {"abstol": abstol, "reltol": reltol, "max_num_steps": max_num_steps})
    ctrl = controller_step_function(controller, rig)
    nz = ca.SX.sym("noise", plant.n_sensors)
    meas = ca.Function("meas", [xs, p, nz],
                       [_measure(plant, xs, p, nz, options.quantise), plant.rhs(xs, 0, p)[2]])
    C = _gains(controller)
    pc = rig.parameter_vector()
    n = t.size
    X = np.zeros((plant.n_states, n))
    U = np.zeros((3, n))
    Y = np.zeros((4, n))
    xp = xp0.copy()
    xc = None
    for k in range(n):
        X[:, k] = xp
        y_m, v_true = meas(xp, plant.parameters, noise[:, k])
        y = np.asarray(y_m).ravel()
        if xc is None:
            xc = initial_controller_state(controller, y, yr[:, 0])
        xc_next, u_cmd, u_k, v_hat = ctrl(xc, y, v_true, yr[:, k], rho[:, k], C, pc)
        try:
            xf = integ(x0=xp / plant.state_scale, u=u_k, p=plant.parameters)["xf"]
        except RuntimeError as exc:
            raise IntegratorFailure(f"cvodes failed at t = {t[k]:.4g} s: {exc}") from None
        # cvodes raises on failure (even with error_on_fail off); a status, where the
        # plugin reports one, and a finite result are checked as well.
        stats = integ.stats()
        xp = np.asarray(xf).ravel() * plant.state_scale
        if not stats.get("success", True) or not np.isfinite(xp).all():
            raise IntegratorFailure(f"cvodes failed at t = {t[k]:.4g} s: "
                                    f"{stats.get('return_status', 'non-finite state')}")
        xc = np.asarray(xc_next).ravel()
        U[:, k] = [float(u_cmd), float(u_k), float(v_hat)]
        Y[:, k] = y
    _check_envelope(plant, X, t)
    error = X[0] - yr[0]
    return SimulationResult(
        t=t, x=X, u_cmd=U[0], u_applied=U[1], reference=yr, error_m=error, schedule=rho,
        velocity_estimate=U[2], measured=Y,
        metrics=compute_metrics(t, error, U[0], reference, rig),
        plant=plant.name, displacement_V_per_m=rig.sensors.displacement_V_per_m,
        state_names=plant.state_names,
    )
