"""The industry baseline: a discrete PI(D) position loop with anti-windup."""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import casadi as ca
import numpy as np

from backstep.controller.base import Y_POSITION, positive_number
from backstep.controller.schedule import Schedule
from backstep.rig import Rig

__all__ = ["PIDStructure", "PIDController"]


@dataclass(frozen=True)
class PIDStructure:
    """A discrete PI(D) loop's structure: derivative filter, delay."""

    derivative_filter_Hz: float
    delay_samples: int

    @property
    def n_gains(self) -> int:
        return 3

    @property
    def gain_names(self) -> tuple[str, ...]:
        return ("kp_V_per_m", "ki_V_per_m_s", "kd_V_s_per_m")

    @property
    def state_names(self) -> tuple[str, ...]:
        return ("integral", "e_prev", "d_filtered", "u_last")

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return ()

    @property
    def state_scale(self) -> np.ndarray:
        return np.array([1e-5, 1e-4, 0.1, 1.0])

    @property
    def n_ref(self) -> int:
        return 5

    def initial_state(self, y0: np.ndarray, yr0: np.ndarray) -> np.ndarray:
        return np.array([0.0, float(yr0[0] - y0[0]), 0.0, 0.0])

    def step_function(self, rig: Rig, saturate: bool = True) -> ca.Function:
        return _pid_step(self, rig, saturate)


@functools.lru_cache(maxsize=32)
def _pid_step(st: PIDStructure, rig: Rig, saturate: bool) -> ca.Function:
    u_max = rig.limits.u_max_V if saturate else math.inf
    T = 1.0 / rig.limits.sample_rate_Hz
    xc = ca.SX.sym("xc", 4)
    y = ca.SX.sym("y", 4)
    v_true = ca.SX.sym("v_true")
    yr = ca.SX.sym("yr", 5)
    rho = ca.SX.sym("rho", 3)
    C = ca.SX.sym("C", 3)
    p = ca.SX.sym("p", 0)
    e = yr[0] - y[Y_POSITION]
    a_f = math.exp(-2 * math.pi * st.derivative_filter_Hz * T)
    d = a_f * xc[2] + (1 - a_f) * (e - xc[1]) / T
    g = rho * C
    u_cmd = g[0] * e + g[1] * xc[0] + g[2] * d
    # Conditional integration: freeze the integrator while saturated and pushing out.
    saturated = ca.fabs(u_cmd) >= u_max
    same_sign = e * u_cmd > 0
    integ = ca.if_else(ca.logic_and(saturated, same_sign), xc[0], xc[0] + e * T)
    u_sat = ca.fmin(ca.fmax(u_cmd, -u_max), u_max) if saturate else u_cmd
    u_out = xc[3] if st.delay_samples else u_sat
    xc_next = ca.vertcat(integ, e, d, u_sat)
    return ca.Function("controller_step", [xc, y, v_true, yr, rho, C, p],
                       [xc_next, u_cmd, u_out, d],
                       ["xc", "y", "v_true", "yr", "rho", "C", "p"],
                       ["xc_next", "u_cmd", "u", "v_hat"])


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
            if isinstance(v, bool) or not isinstance(v, int | float) or not (
                    math.isfinite(v) and v >= 0):
                raise ValueError(f"PIDController.{name} must be >= 0, got {v!r}")
        positive_number("PIDController", "derivative_filter_Hz", self.derivative_filter_Hz)
        if self.delay_samples not in (0, 1):
            raise ValueError("delay_samples must be 0 or 1")

    @property
    def structure(self) -> PIDStructure:
        return PIDStructure(float(self.derivative_filter_Hz), self.delay_samples)

    @property
    def schedule(self) -> Schedule:
        return Schedule((1.0, 1.0, 1.0))

    def gain_vector(self) -> np.ndarray:
        return np.array([self.kp_V_per_m, self.ki_V_per_m_s, self.kd_V_s_per_m])

    def schedule_vector(self) -> np.ndarray:
        return np.array([1.0, 1.0, 1.0, 0.0, 0.0])

    def parameters(self, rig: Rig) -> np.ndarray:
        return np.zeros(0)
