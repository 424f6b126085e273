"""The cheap estimate: equation error with one common zero-phase filter, three small least squares.

Every signal goes through the same zero-phase filter (a 4th-order Butterworth low-pass at
400 Hz run forwards and backwards, ``scipy.signal.sosfiltfilt``: above the valve and the oil
column, below most of the noise), derivatives are central differences of the filtered
signals, and the held command enters at its mid-sample value (a ZOH signal seen through a
symmetric filter). The model's three equations are then linear in (groups of) parameters:

1. valve: ``x_v'' = (w_n^2 K) u - w_n^2 x_v - (2 zeta w_n) x_v'``;
2. pressure, for a given P_s: ``P_L' = c K' g(x_v, P_L; P_s) - c A x2 - c C_L P_L`` with
   ``c = 4 beta_e / V_t`` and g the smoothed orifice term; P_s by a bounded scalar search;
3. mechanics: ``F = A P_L - b x2 - F_c tanh(x2 / v_c) - M x2'``.

The filter commutes with the linear terms; on the nonlinear ones (g, tanh) it does not, one
reason this is only the start for multiple shooting. Without a spool signal (1) is skipped
(the rig's valve, simulated from u, stands in for x_v); without a load cell (3) is skipped
(M, b, F_c and A from the rig).

Examples
--------
>>> import numpy as np
>>> t = np.arange(500) / 5000.0
>>> x = np.sin(2 * np.pi * 20 * t)
>>> v = smoothed(x, 2e-4, 1)
>>> bool(abs(v[250] - 2 * np.pi * 20 * np.cos(2 * np.pi * 20 * t[250])) < 1e-3 * 2 * np.pi * 20)
True
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.optimize
import scipy.signal

from backstep.identification.log import ExperimentLog
from backstep.identification.model import (
    IDENTIFIED_NAMES,
    ORIFICE_LINEAR_FRACTION,
    SPOOL_SIGN_WIDTH,
    FRICTION_VELOCITY_m_per_s,
    rig_value,
)
from backstep.rig import Rig

__all__ = ["smoothed", "held", "EquationErrorEstimate", "equation_error", "simulated_valve",
           "implied_supply_pressure"]

#: The common filter: Butterworth order and corner.
FILTER_ORDER = 4
FILTER_CORNER_Hz = 400.0
#: Samples dropped at each end (the filter's and the differences' end effects), in seconds.
END_TRIM_s = 0.01


def smoothed(x: np.ndarray, T: float, deriv: int = 0, corner_Hz: float = FILTER_CORNER_Hz
             ) -> np.ndarray:
    """The common zero-phase filter of ``x`` (sampled every ``T`` s), or its ``deriv``-th
    derivative by central differences (SI/s^deriv); ``corner_Hz`` for another corner."""
    x = np.asarray(x, dtype=float)
    fs = 1.0 / T
    corner = min(corner_Hz, 0.4 * fs)
    sos = scipy.signal.butter(FILTER_ORDER, corner, fs=fs, output="sos")
    if x.size < 3 * (2 * sos.shape[0] + 1):
        raise ValueError(f"a signal of {x.size} samples is too short for the filter")
    y = scipy.signal.sosfiltfilt(sos, x)
    for _ in range(deriv):
        y = np.gradient(y, T)
    return y


def held(u: np.ndarray) -> np.ndarray:
    """A sample-and-hold signal at its mid-sample values (what a symmetric filter sees)."""
    u = np.asarray(u, dtype=float)
    return np.r_[u[0], 0.5 * (u[1:] + u[:-1])]


def simulated_valve(u: np.ndarray, T: float, gain_per_V: float, natural_frequency_Hz: float,
                    damping_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """(x_v, x_v') of the second-order valve driven by the held command (ZOH-exact)."""
    wn = 2 * math.pi * natural_frequency_Hz
    A = np.array([[0.0, 1.0], [-wn**2, -2 * damping_ratio * wn]])
    B = np.array([[0.0], [wn**2 * gain_per_V]])
    sysd = scipy.signal.cont2discrete((A, B, np.eye(2), np.zeros((2, 1))), T, "zoh")
    _, y, _ = scipy.signal.dlsim(sysd[:4] + (T,), u.reshape(-1, 1))
    return y[:, 0], y[:, 1]


@dataclass(frozen=True)
class EquationErrorEstimate:
    """Start values (SI, every identified parameter) and what the data gave of them.

    ``from_data`` names the parameters the least squares estimated; the rest are the rig's.
    ``residual_rms`` is per equation in SI of its left-hand side.
    """

    parameters: dict[str, float]
    from_data: tuple[str, ...]
    residual_rms: dict[str, float]
    wall_time_s: float
    notes: dict[str, str] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        return {"parameters": dict(self.parameters), "from_data": list(self.from_data),
                "residual_rms": dict(self.residual_rms), "wall_time_s": self.wall_time_s,
                "notes": dict(self.notes)}


def _orifice(xv: np.ndarray, PL: np.ndarray, Ps: float) -> np.ndarray:
    dp = Ps - np.tanh(xv / SPOOL_SIGN_WIDTH) * PL
    return xv * dp / np.sqrt(np.sqrt(dp**2 + (ORIFICE_LINEAR_FRACTION * Ps) ** 2) * Ps)


def _lstsq(A: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, float]:
    # Columns normalised so that the solve is well-conditioned whatever their units.
    scale = np.linalg.norm(A, axis=0)
    scale[scale == 0] = 1.0
    sol, *_ = np.linalg.lstsq(A / scale, b, rcond=None)
    theta = sol / scale
    return theta, float(np.sqrt(np.mean((A @ theta - b) ** 2)))


def _pressure_signals(log: ExperimentLog, rig: Rig, start: dict[str, float], spool: bool
                      ) -> tuple[np.ndarray, ...]:
    """(x2, P_L, P_L', x_v) filtered and trimmed; x_v simulated from u without a spool signal."""
    T = log.sample_period_s
    k_trim = max(2, int(round(END_TRIM_s / T)))
    trim = slice(k_trim, log.n_samples - k_trim)
    x2 = smoothed(log.position_m, T, 1)[trim]
    PL = smoothed(log.pressure_Pa, T)[trim]
    PLd = smoothed(log.pressure_Pa, T, 1)[trim]
    if spool and log.spool is not None:
        xv = smoothed(log.spool, T)[trim]
    else:
        xv_sim, _ = simulated_valve(log.command_V, T, start["valve_gain_per_V"],
                                    start["valve_natural_frequency_Hz"],
                                    start["valve_damping_ratio"])
        xv = smoothed(xv_sim, T)[trim]
    return x2, PL, PLd, xv


def _supply_search(x2: np.ndarray, PL: np.ndarray, PLd: np.ndarray, xv: np.ndarray, Ps0: float,
                   bounds: tuple[float, float]) -> tuple[float, np.ndarray, float]:
    """P_s by a bounded scalar search on the pressure equation; (P_s, (cK', cA, cC_L), rms)."""
    def pressure_fit(Ps: float) -> tuple[np.ndarray, float]:
        return _lstsq(np.column_stack([_orifice(xv, PL, Ps), -x2, -PL]), PLd)

    lo, hi = (math.log(Ps0 * f) for f in bounds)
    best = scipy.optimize.minimize_scalar(lambda s: pressure_fit(math.exp(s))[1], bounds=(lo, hi),
                                          method="bounded", options={"xatol": 1e-4})
    Ps = math.exp(float(best.x))
    theta, rms = pressure_fit(Ps)
    return Ps, theta, rms


def implied_supply_pressure(log: ExperimentLog, rig: Rig,
                            bounds: tuple[float, float] = (0.3, 3.0)) -> float | None:
    """The supply pressure the log implies: the equation-error search of the pressure equation.

    Judges an experiment by the rig it ran on rather than by the rig file (a rig whose P_s
    is 30 % off the preset). Biased high by 0-20 % on the load-pressure plant (the filter
    does not commute with the orifice term; measured on 12 logs of 2 s) and up to +60 % on
    the two-chamber plant, so a rule judged against it errs on the strict side. None when
    the log is too short or the pressure equation gives non-physical coefficients.

    Examples
    --------
    >>> from backstep.excitation import ExcitationOptions, design_experiment, run_experiment
    >>> from backstep.rig import paper_rig
    >>> rig = paper_rig()
    >>> low = rig.with_parameters(supply_pressure_Pa=0.7 * rig.supply_pressure_Pa)
    >>> log = run_experiment(design_experiment(rig, ExcitationOptions(duration_s=0.5)),
    ...                      rig=low, plant="load-pressure")
    >>> 0.6 < implied_supply_pressure(log, rig) / rig.supply_pressure_Pa < 0.9
    True
    """
    T = log.sample_period_s
    k_trim = max(2, int(round(END_TRIM_s / T)))
    if log.n_samples <= 4 * k_trim or log.n_samples < 60:
        return None
    start = {n: rig_value(rig, n) or 0.0 for n in IDENTIFIED_NAMES}
    try:
        x2, PL, PLd, xv = _pressure_signals(log, rig, start, spool=True)
    except ValueError:
        return None
    Ps, (cK, cA, _), _ = _supply_search(x2, PL, PLd, xv, rig.supply_pressure_Pa, bounds)
    return Ps if cK > 0 and cA > 0 else None


def equation_error(log: ExperimentLog, rig: Rig, *, spool: bool = True, force: bool = True,
                   supply_pressure_bounds: tuple[float, float] = (0.3, 3.0)
                   ) -> EquationErrorEstimate:
    """The cheap estimate of every parameter the log allows (start for multiple shooting).

    ``spool``/``force`` False skip the valve and the mechanics (as without those signals).
    P_s is searched within ``supply_pressure_bounds`` times the rig's. Estimates that come
    out non-physical (non-positive where a value must be positive, a valve damping outside
    (0.05, 5)) are replaced by the rig's value and said so in ``notes``.
    """
    t0 = time.perf_counter()
    T = log.sample_period_s
    k_trim = max(2, int(round(END_TRIM_s / T)))
    if log.n_samples <= 4 * k_trim:
        raise ValueError(f"log of {log.n_samples} samples: too short for the equation-error estimate")
    trim = slice(k_trim, log.n_samples - k_trim)
    start: dict[str, float] = {}
    for name in IDENTIFIED_NAMES:  # offsets (null bias, asymmetry) start at zero
        value = rig_value(rig, name)
        start[name] = 0.0 if value is None else value
    notes: dict[str, str] = {}
    from_data: list[str] = []
    rms: dict[str, float] = {}
    u = smoothed(held(log.command_V), T)[trim]
    if spool and log.spool is not None:
        xv = smoothed(log.spool, T)[trim]
        vv = smoothed(log.spool, T, 1)[trim]
        av = smoothed(log.spool, T, 2)[trim]
        (a, b, c), rms["valve"] = _lstsq(np.column_stack([u, -xv, -vv]), av)
        if a > 0 and b > 0 and 0.05 < c / (2 * math.sqrt(b)) < 5:
            wn = math.sqrt(b)
            start.update(valve_gain_per_V=a / b, valve_natural_frequency_Hz=wn / (2 * math.pi),
                         valve_damping_ratio=c / (2 * wn))
            from_data += ["valve_gain_per_V", "valve_natural_frequency_Hz", "valve_damping_ratio"]
        else:
            notes["valve"] = "the valve equation gave non-physical values; the rig's are used"
    x2, PL, PLd, xv = _pressure_signals(log, rig, start, spool)
    Ps, (cK, cA, cL), rms["pressure"] = _supply_search(x2, PL, PLd, xv, rig.supply_pressure_Pa,
                                                       supply_pressure_bounds)
    if force and log.force_N is not None:
        acc = smoothed(log.position_m, T, 2)[trim]
        F = smoothed(log.force_N, T)[trim]
        (A, b, Fc, M), rms["mechanics"] = _lstsq(
            np.column_stack([PL, -x2, -np.tanh(x2 / FRICTION_VELOCITY_m_per_s), -acc]), F)
        if A > 0 and M > 0:
            start.update(area_m2=A, mass_kg=M, damping_N_s_per_m=max(b, 0.0),
                         coulomb_friction_N=max(Fc, 0.0))
            from_data += ["area_m2", "mass_kg", "damping_N_s_per_m", "coulomb_friction_N"]
        else:
            notes["mechanics"] = "the force balance gave non-physical values; the rig's are used"
    c = cA / start["area_m2"]
    if c > 0 and cK > 0:
        Vt = rig.actuator.total_volume_m3
        start.update(bulk_modulus_Pa=c * Vt / 4, flow_gain_m3_per_s=cK / c,
                     leakage_m3_per_s_Pa=max(cL / c, 0.0), supply_pressure_Pa=Ps)
        from_data += ["bulk_modulus_Pa", "flow_gain_m3_per_s", "leakage_m3_per_s_Pa",
                      "supply_pressure_Pa"]
    else:
        notes["pressure"] = "the pressure equation gave non-physical values; the rig's are used"
    return EquationErrorEstimate(start, tuple(from_data), rms, time.perf_counter() - t0, notes)
