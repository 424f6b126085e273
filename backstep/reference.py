"""Reference profiles with four continuous derivatives, and the feasibility check.

Analytic references (sine, swept sine) are CasADi expressions of t whose derivatives
come from AD. Profiles with corners (ramp-and-hold, triangle, trapezoid, a user's
sampled profile) go through a 5th-order critically damped prefilter
``Y(s)/R(s) = w^5/(s + w)^5``: its state *is* (y, y', y'', y''', y'''') in controllable
form, so the derivatives are exact, bounded, and y'''' is continuous for any bounded
profile; a critically damped filter never overshoots a step (a quintic interpolating
spline through a trapezoid's corners would ring). The price is a lag of 5/w, which a
test engineer sees as part of the profile generator: the error is measured against
the filtered reference, the one the controller is asked to track.

Examples
--------
>>> import numpy as np
>>> ref = SineReference(frequency_Hz=30.0, low_m=0.8e-3, high_m=1.8e-3)
>>> yr = ref.evaluate(np.array([0.0]))
>>> round(float(yr[0, 0]) * 1e3, 3), round(float(yr[1, 0]), 4)    # mid, amp*w
(1.3, 0.0942)
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import casadi as ca
import numpy as np

__all__ = [
    "Reference",
    "SineReference",
    "SweptSineReference",
    "MultisineReference",
    "FilteredProfile",
    "ramp_hold",
    "triangle",
    "trapezoid",
    "profile_from_csv",
    "reference_from_dict",
    "FeasibilityReport",
    "check_feasibility",
    "InfeasibleReference",
]

N_DERIVATIVES = 4
#: A bound on the corners of a generated profile (triangle, trapezoid).
MAX_CYCLES = 100_000


class InfeasibleReference(ValueError):
    """The pure feedforward along the reference exceeds the input limit."""


def _is_number(v: Any) -> bool:
    return not isinstance(v, bool) and isinstance(v, int | float | np.integer | np.floating)


def _check_positive(owner: str, **values: float) -> None:
    for name, v in values.items():
        if not _is_number(v):
            raise TypeError(f"{owner}.{name} must be a positive finite number, got {v!r}")
        if not (math.isfinite(v) and v > 0):
            raise ValueError(f"{owner}.{name} must be a positive finite number, got {v!r}")


def _check_finite(owner: str, **values: float) -> None:
    for name, v in values.items():
        if not _is_number(v):
            raise TypeError(f"{owner}.{name} must be a finite number, got {v!r}")
        if not math.isfinite(v):
            raise ValueError(f"{owner}.{name} must be a finite number, got {v!r}")


def _check_levels(owner: str, low: float, high: float) -> None:
    for name, v in (("low", low), ("high", high)):
        if not _is_number(v):
            raise TypeError(f"{owner}: {name} must be a finite number in m, got {v!r}")
    if not (math.isfinite(low) and math.isfinite(high)):
        raise ValueError(f"{owner}: low and high must be finite")
    if not low < high:
        raise ValueError(f"{owner}: low ({low}) must be below high ({high})")


def _check_cycles(owner: str, cycles: Any) -> None:
    if isinstance(cycles, bool) or not isinstance(cycles, int | np.integer):
        raise TypeError(f"{owner}.cycles must be a positive integer, got {cycles!r}")
    if not 1 <= cycles <= MAX_CYCLES:
        raise ValueError(f"{owner}.cycles must be 1..{MAX_CYCLES}, got {cycles}")


def _times(t: Any) -> np.ndarray:
    if isinstance(t, str | bytes) or (isinstance(t, np.ndarray) and t.dtype.kind not in "biuf"):
        raise TypeError(f"t: expected times in s (numbers), got {t!r:.60}")
    try:
        return np.atleast_1d(np.asarray(t, dtype=float)).ravel()
    except (TypeError, ValueError):
        raise TypeError(f"t: expected times in s (numbers), got {t!r:.60}") from None


class Reference:
    """Base: ``evaluate(t)`` returns an array (5, N) of y_r and its 4 derivatives (SI).

    The values are in the SI unit of the controlled output: metres for displacement
    control, newtons for force control, m/m for strain control
    (:class:`backstep.modes.ControlMode`). The ``_m`` field names are displacement's,
    kept so that design files of every version read the same;
    :func:`backstep.modes.to_si` converts a test engineer's kN, µε or % to SI.
    """

    kind: str = "reference"

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    @property
    def period_s(self) -> float | None:
        """The period for periodic references (metrics use the final 5 periods)."""
        return None

    @property
    def span_m(self) -> float:
        raise NotImplementedError

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError


class _AnalyticReference(Reference):
    def expression(self, t: ca.SX) -> ca.SX:
        raise NotImplementedError

    def function(self) -> ca.Function:
        """``Function`` t -> yr (5), derivatives by AD (built once)."""
        return self._function

    @functools.cached_property
    def _function(self) -> ca.Function:
        t = ca.SX.sym("t")
        y = [self.expression(t)]
        for _ in range(N_DERIVATIVES):
            y.append(ca.jacobian(y[-1], t))
        return ca.Function(f"reference_{self.kind}", [t], [ca.vertcat(*y)], ["t"], ["yr"])

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        t = _times(t)
        from backstep.compile import map_columns

        return np.ascontiguousarray(map_columns(self.function(), t.reshape(1, -1))[0])


@dataclass(frozen=True)
class SineReference(_AnalyticReference):
    """y_r(t) = mid + amp sin(2 pi f t + phase), between ``low_m`` and ``high_m``."""

    frequency_Hz: float
    low_m: float
    high_m: float
    phase_rad: float = 0.0
    kind: str = "sine"

    def __post_init__(self) -> None:
        _check_positive("reference", frequency_Hz=self.frequency_Hz)
        _check_levels("reference", self.low_m, self.high_m)
        _check_finite("reference", phase_rad=self.phase_rad)

    def expression(self, t: ca.SX) -> ca.SX:
        mid = 0.5 * (self.low_m + self.high_m)
        amp = 0.5 * (self.high_m - self.low_m)
        return mid + amp * ca.sin(2 * math.pi * self.frequency_Hz * t + self.phase_rad)

    @property
    def period_s(self) -> float:
        return 1.0 / self.frequency_Hz

    @property
    def span_m(self) -> float:
        return self.high_m - self.low_m

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "sine",
            "frequency_Hz": self.frequency_Hz,
            "low_m": self.low_m,
            "high_m": self.high_m,
            "phase_rad": self.phase_rad,
        }


@dataclass(frozen=True)
class SweptSineReference(_AnalyticReference):
    """Linear chirp from ``f0_Hz`` to ``f1_Hz`` over ``sweep_s``, then held at f1."""

    f0_Hz: float
    f1_Hz: float
    sweep_s: float
    low_m: float
    high_m: float
    kind: str = "swept_sine"

    def __post_init__(self) -> None:
        _check_positive("reference", f0_Hz=self.f0_Hz, f1_Hz=self.f1_Hz, sweep_s=self.sweep_s)
        _check_levels("reference", self.low_m, self.high_m)

    def expression(self, t: ca.SX) -> ca.SX:
        mid = 0.5 * (self.low_m + self.high_m)
        amp = 0.5 * (self.high_m - self.low_m)
        k = (self.f1_Hz - self.f0_Hz) / self.sweep_s
        # Beyond the sweep the phase continues at f1. Both parts are analytic; at the
        # junction the phase is C1 (its second derivative jumps from 2 pi k to 0), so
        # y_r'' and the feedforward jump there: keep sweeps longer than the test.
        T = self.sweep_s
        sweep = 2 * math.pi * (self.f0_Hz * t + 0.5 * k * t**2)
        held = 2 * math.pi * (self.f0_Hz * T + 0.5 * k * T**2 + self.f1_Hz * (t - T))
        return mid + amp * ca.sin(ca.if_else(t <= T, sweep, held))

    @property
    def span_m(self) -> float:
        return self.high_m - self.low_m

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "swept_sine",
            "f0_Hz": self.f0_Hz,
            "f1_Hz": self.f1_Hz,
            "sweep_s": self.sweep_s,
            "low_m": self.low_m,
            "high_m": self.high_m,
        }


ProfileKind = Literal["ramp_hold", "triangle", "trapezoid", "profile"]  # FilteredProfile.kind


@dataclass(frozen=True)
class FilteredProfile(Reference):
    """A piecewise-linear profile through a 5th-order critically damped prefilter.

    ``times_s`` and ``values_m`` are the corners; the profile is held at its last value.
    ``smoothing_Hz`` is the prefilter's corner w/(2 pi).
    """

    times_s: tuple[float, ...]
    values_m: tuple[float, ...]
    smoothing_Hz: float = 100.0
    period: float | None = None
    kind: str = "profile"

    def __post_init__(self) -> None:
        _check_positive("reference", smoothing_Hz=self.smoothing_Hz)
        if self.period is not None:
            _check_positive("reference", period_s=self.period)
        if self.kind not in ("ramp_hold", "triangle", "trapezoid", "profile"):
            raise ValueError(f"reference.kind must be ramp_hold, triangle, trapezoid or profile,"
                             f" got {self.kind!r}")
        try:
            if any(isinstance(v, str | bytes | bool) for v in (*self.times_s, *self.values_m)):
                raise TypeError
            t = np.asarray(self.times_s, dtype=float)
            v = np.asarray(self.values_m, dtype=float)
        except (TypeError, ValueError):
            raise TypeError("reference: profile times_s and values_m must be sequences of"
                            " numbers") from None
        if t.ndim != 1 or v.ndim != 1 or t.size < 2 or t.size != v.size:
            raise ValueError("reference: a profile needs >= 2 (time, value) pairs of equal count")
        if not (np.all(np.isfinite(t)) and np.all(np.isfinite(v))):
            raise ValueError("reference: profile times and values must be finite")
        if np.any(np.diff(t) <= 0) or t[0] != 0.0:
            raise ValueError("reference: profile times must start at 0 and increase strictly")
        object.__setattr__(self, "times_s", tuple(float(x) for x in t))
        object.__setattr__(self, "values_m", tuple(float(x) for x in v))

    def _filter_matrices(self) -> tuple[np.ndarray, np.ndarray]:
        w = 2 * math.pi * self.smoothing_Hz
        n = N_DERIVATIVES + 1
        A = np.diag(np.ones(n - 1), 1)
        # Last row: y^(5) = -sum_k binom(5, k) w^(5-k) y^(k) + w^5 r
        A[-1, :] = [-math.comb(n, k) * w ** (n - k) for k in range(n)]
        B = np.zeros(n)
        B[-1] = w**n
        return A, B

    def raw(self, t: np.ndarray) -> np.ndarray:
        """The unfiltered piecewise-linear profile."""
        return np.interp(t, self.times_s, self.values_m)

    def evaluate(self, t: np.ndarray) -> np.ndarray:
        import scipy.linalg  # here, not at import: the CLI's start-up (issue 21)

        t = _times(t)
        if not np.all(np.isfinite(t)):
            raise ValueError("reference: evaluation times must be finite")
        if t.size and (t[0] < 0 or np.any(np.diff(t) < 0)):
            raise ValueError("reference: evaluation times must be >= 0 and non-decreasing")
        # Exact propagation for an input linear between grid points (the profile's
        # corners are added to the grid): one matrix exponential of the augmented
        # system [x; r; r'] per distinct interval length.
        corners = np.asarray(self.times_s)
        grid = np.union1d(np.r_[0.0, t], corners[corners < (t[-1] if t.size else 0.0)])
        A, B = self._filter_matrices()
        n = A.shape[0]
        aug = np.zeros((n + 2, n + 2))
        aug[:n, :n] = A
        aug[:n, n] = B
        aug[n, n + 1] = 1.0
        cache: dict[float, np.ndarray] = {}
        r = self.raw(grid)
        x = np.zeros(n)
        x[0] = self.values_m[0]
        states = np.empty((n, grid.size))
        states[:, 0] = x
        for k in range(1, grid.size):
            dt = grid[k] - grid[k - 1]
            key = round(dt, 15)
            if key not in cache:
                cache[key] = scipy.linalg.expm(aug * dt)
            slope = (r[k] - r[k - 1]) / dt
            x = (cache[key] @ np.r_[x, r[k - 1], slope])[:n]
            states[:, k] = x
        return states[:, np.searchsorted(grid, t)]

    @property
    def period_s(self) -> float | None:
        return self.period

    @property
    def span_m(self) -> float:
        return float(max(self.values_m) - min(self.values_m))

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "times_s": list(self.times_s),
            "values_m": list(self.values_m),
            "smoothing_Hz": self.smoothing_Hz,
            "period_s": self.period,
        }


def ramp_hold(start_m: float, target_m: float, ramp_s: float, hold_s: float,
              smoothing_Hz: float = 100.0) -> FilteredProfile:
    """Ramp from ``start_m`` to ``target_m`` in ``ramp_s``, then hold for ``hold_s``."""
    _check_positive("reference", ramp_s=ramp_s, hold_s=hold_s)
    _check_finite("reference", start_m=start_m, target_m=target_m)
    return FilteredProfile((0.0, ramp_s, ramp_s + hold_s), (start_m, target_m, target_m),
                           smoothing_Hz, None, "ramp_hold")


def triangle(low_m: float, high_m: float, frequency_Hz: float, cycles: int,
             smoothing_Hz: float = 200.0) -> FilteredProfile:
    """Triangle wave between two levels, starting at the midpoint going up."""
    _check_levels("reference", low_m, high_m)
    _check_positive("reference", frequency_Hz=frequency_Hz)
    _check_cycles("reference", cycles)
    T = 1.0 / frequency_Hz
    mid = 0.5 * (low_m + high_m)
    times, values = [0.0], [mid]
    for c in range(cycles):
        times += [c * T + T / 4, c * T + 3 * T / 4]
        values += [high_m, low_m]
    times.append(cycles * T)
    values.append(mid)
    return FilteredProfile(tuple(times), tuple(values), smoothing_Hz, T, "triangle")


def trapezoid(low_m: float, high_m: float, frequency_Hz: float, cycles: int,
              rise_fraction: float = 0.1, smoothing_Hz: float = 200.0) -> FilteredProfile:
    """Block loading: dwell at low, rise, dwell at high, fall (rise = fraction of period)."""
    _check_levels("reference", low_m, high_m)
    _check_positive("reference", frequency_Hz=frequency_Hz, rise_fraction=rise_fraction)
    _check_cycles("reference", cycles)
    if not 0 < rise_fraction < 0.5:
        raise ValueError("reference.rise_fraction must be in (0, 0.5)")
    T = 1.0 / frequency_Hz
    r = rise_fraction * T
    dwell = 0.5 * T - r
    times, values = [0.0], [low_m]
    for c in range(cycles):
        t0 = c * T
        times += [t0 + dwell / 2, t0 + dwell / 2 + r, t0 + dwell * 1.5 + r, t0 + 1.5 * dwell + 2 * r]
        values += [low_m, high_m, high_m, low_m]
    times.append(cycles * T)
    values.append(low_m)
    return FilteredProfile(tuple(times), tuple(values), smoothing_Hz, T, "trapezoid")


#: The profile CSV's value column per control mode: name, aliases, units (to SI).
PROFILE_COLUMNS: dict[str, tuple[str, tuple[str, ...], dict[str, float]]] = {
    "displacement": ("displacement", (), {"m": 1.0, "mm": 1e-3}),
    "force": ("force", ("load",), {"N": 1.0, "kN": 1e3}),
    "strain": ("strain", (), {"ue": 1e-6, "pct": 1e-2, "m/m": 1.0}),
}


def profile_from_csv(path: str | Path, smoothing_Hz: float = 100.0,
                     displacement_V_per_m: float | None = None, *,
                     quantity: str = "displacement", volts_to_si: float | None = None
                     ) -> FilteredProfile:
    """A user's sampled profile: a CSV with time (s or ms) and the controlled quantity.

    Read by :func:`backstep.tables.read_table` (headers ``time_s`` or ``Time (ms)``,
    ``displacement_mm`` or ``Displacement [V]``; ``,``/``;``/tab; decimal commas;
    comments). Volts need ``displacement_V_per_m``, the rig's sensor calibration.
    ``quantity`` ``force`` reads ``force_N``/``force_kN`` (or ``load_...``), ``strain``
    reads ``strain_ue``/``strain_pct``/``Strain (m/m)``; their volts need ``volts_to_si``
    (SI per volt of the load cell or the extensometer).

    Examples
    --------
    >>> import tempfile, pathlib
    >>> p = pathlib.Path(tempfile.mkdtemp()) / "p.csv"
    >>> _ = p.write_text("Time (ms);Displacement (mm)\\n0;0,8\\n100;1,8\\n")
    >>> profile = profile_from_csv(p)
    >>> profile.times_s, [round(v, 9) for v in profile.values_m]
    ((0.0, 0.1), [0.0008, 0.0018])
    """
    from backstep.tables import ColumnSpec, read_table

    _check_positive("profile_from_csv", smoothing_Hz=smoothing_Hz)
    if quantity not in PROFILE_COLUMNS:
        raise ValueError(f"profile_from_csv.quantity: expected one of"
                         f" {', '.join(PROFILE_COLUMNS)}, got {quantity!r}")
    if displacement_V_per_m is not None:
        _check_positive("profile_from_csv", displacement_V_per_m=displacement_V_per_m)
    if volts_to_si is not None:
        _check_positive("profile_from_csv", volts_to_si=volts_to_si)
    volts = volts_to_si if quantity != "displacement" else (
        None if displacement_V_per_m is None else 1.0 / displacement_V_per_m)
    name, aliases, units = PROFILE_COLUMNS[quantity]
    table = read_table(path, (ColumnSpec("time", {"s": 1.0, "ms": 1e-3}),
                              ColumnSpec(name, units, volts_to_si=volts, aliases=aliases)))
    if table.rows < 2:
        raise ValueError(f"{table.path}: expected at least 2 data rows, got {table.rows}")
    try:
        return FilteredProfile(tuple(table.data["time"].tolist()),
                               tuple(table.data[name].tolist()), smoothing_Hz)
    except ValueError as exc:
        raise ValueError(f"{table.path}: {exc}") from None


def reference_from_dict(data: dict[str, Any]) -> Reference:
    """Rebuild a reference from its ``to_dict`` form (design file). Raises ValueError."""
    if not isinstance(data, dict):
        raise ValueError(f"reference: expected an object with a 'kind' field, got"
                         f" {type(data).__name__}")
    kind = data.get("kind")
    try:
        if kind == "sine":
            return SineReference(float(data["frequency_Hz"]), float(data["low_m"]),
                                 float(data["high_m"]), float(data.get("phase_rad", 0.0)))
        if kind == "swept_sine":
            return SweptSineReference(float(data["f0_Hz"]), float(data["f1_Hz"]),
                                      float(data["sweep_s"]), float(data["low_m"]),
                                      float(data["high_m"]))
        if kind == "multisine":
            return MultisineReference.from_dict(data)
        if kind in ("ramp_hold", "triangle", "trapezoid", "profile"):
            return FilteredProfile(tuple(data["times_s"]), tuple(data["values_m"]),
                                   float(data.get("smoothing_Hz", 100.0)), data.get("period_s"),
                                   kind)
    except KeyError as exc:
        raise ValueError(f"reference.{exc.args[0]} is missing") from None
    except (TypeError, ValueError) as exc:
        msg = str(exc)  # the profile's own checks already start with "reference:"
        raise ValueError(msg if msg.startswith("reference") else f"reference: {msg}") from None
    raise ValueError(
        f"reference.kind must be sine, swept_sine, multisine, ramp_hold, triangle, trapezoid or profile,"
        f" got {kind!r}"
    )


@dataclass(frozen=True)
class FeasibilityReport:
    """The pure feedforward (the plant model inverted along the reference)."""

    feasible: bool
    max_abs_u_V: float
    u_max_V: float
    worst_time_s: float
    max_abs_spool: float
    max_abs_pressure_Pa: float
    supply_pressure_Pa: float
    position_range_m: tuple[float, float] = (0.0, 0.0)
    stroke_m: float | None = None
    max_abs_output: float = 0.0
    sensor_full_scale: float | None = None

    @property
    def message(self) -> str:
        verdict = "feasible" if self.feasible else "NOT feasible"
        stroke = "" if self.stroke_m is None else (
            f", position {1e3 * self.position_range_m[0]:.4g}..{1e3 * self.position_range_m[1]:.4g}"
            f" mm (stroke +-{1e3 * self.stroke_m:.4g} mm)")
        if self.sensor_full_scale is not None:
            stroke += (f", |reference| up to {self.max_abs_output:.4g} (its sensor's full scale"
                       f" +-{self.sensor_full_scale:.4g})")
        return (
            f"reference {verdict}: the feedforward alone needs |u| up to {self.max_abs_u_V:.3g} V"
            f" (limit {self.u_max_V:.3g} V, worst at t = {self.worst_time_s:.4g} s), spool up to"
            f" {self.max_abs_spool:.3g} of full opening (valve flow), |pressure| up to"
            f" {self.max_abs_pressure_Pa / 1e6:.3g} MPa (supply {self.supply_pressure_Pa / 1e6:.3g} MPa:"
            f" force capacity P_s A){stroke}"
        )

    def to_dict(self) -> dict[str, Any]:
        return {k: getattr(self, k) for k in self.__dataclass_fields__} | {"message": self.message}


def check_feasibility(law: Any, reference: Reference, p: np.ndarray, t: np.ndarray,
                      u_max_V: float, supply_pressure_Pa: float,
                      yr: np.ndarray | None = None, stroke_m: float | None = None,
                      sensor_full_scale: float | None = None) -> FeasibilityReport:
    """Feedforward along the reference against the limits.

    The limits: the input, the valve's full opening (flow), the load pressure below the
    supply (the force capacity P_s A) and, given ``stroke_m``, the position within the
    stroke (|x1| <= stroke, the plant's envelope). The reference is in the law's output
    (m, N or m/m: :class:`backstep.modes.ControlMode`); its rows beyond the law's
    relative degree are not used. Given ``sensor_full_scale``, the reference's magnitude
    must be within it (what the controlled output's sensor can measure: the
    extensometer's range in strain control).

    The reference state is where every error coordinate vanishes; where z_i is affine
    in x_i (Eq. 5) it is found exactly by one Newton step per state on the law's own
    ``z``, elsewhere (the orifice models) by Newton steps to convergence.
    The feedforward input is the law at that state (independent of the gains).
    ``yr`` may pass ``reference.evaluate(t)`` when the caller has it already.
    """
    from backstep.law import reference_state

    yr = (reference.evaluate(t) if yr is None else yr)[:law.n_ref]
    x_ref, u_ref = reference_state(law, yr, p)
    x_ref = x_ref[int(law.integral):]  # the plant's states (the integral state is 0 there)
    k = int(np.argmax(np.abs(u_ref)))
    max_u = float(np.abs(u_ref[k]))
    max_spool = float(np.max(np.abs(x_ref[3])))
    max_p = float(np.max(np.abs(x_ref[2])))
    positions = (float(np.min(x_ref[0])), float(np.max(x_ref[0])))
    max_out = float(np.max(np.abs(yr[0])))
    feasible = max_u <= u_max_V and max_spool <= 1.0 and max_p < supply_pressure_Pa \
        and (stroke_m is None or max(abs(positions[0]), abs(positions[1])) <= stroke_m) \
        and (sensor_full_scale is None or max_out <= sensor_full_scale)
    return FeasibilityReport(feasible, max_u, u_max_V, float(t[k]), max_spool, max_p,
                             supply_pressure_Pa, positions, stroke_m, max_out, sensor_full_scale)


@dataclass(frozen=True)
class MultisineReference(_AnalyticReference):
    """y_r(t) = mid + sum_i a_i sin(2 pi f_i t + phase_i): an identification experiment.

    The tones ``frequencies_Hz`` with amplitudes ``amplitudes_m`` and phases ``phases_rad``
    (equal lengths); derivatives by AD as for :class:`SineReference`. When every tone is a
    multiple of a common fundamental (to 1 mHz) the profile is periodic with its period.

    Examples
    --------
    >>> ref = MultisineReference(1.3e-3, (1.0, 3.0), (0.2e-3, 0.1e-3), (0.0, 0.5))
    >>> ref.period_s, round(ref.high_m * 1e3, 3)
    (1.0, 1.6)
    >>> reference_from_dict(ref.to_dict()) == ref
    True
    """

    mid_m: float
    frequencies_Hz: tuple[float, ...]
    amplitudes_m: tuple[float, ...]
    phases_rad: tuple[float, ...]
    kind: str = "multisine"

    def __post_init__(self) -> None:
        if not (isinstance(self.mid_m, int | float) and math.isfinite(self.mid_m)):
            raise ValueError(f"reference.mid_m must be a finite number, got {self.mid_m!r}")
        tones = {}
        for name in ("frequencies_Hz", "amplitudes_m", "phases_rad"):
            try:
                values = tuple(float(v) for v in getattr(self, name))
            except (TypeError, ValueError):
                raise ValueError(f"reference.{name} must be a list of numbers") from None
            if not all(math.isfinite(v) for v in values):
                raise ValueError(f"reference.{name} must be finite, got {values}")
            tones[name] = values
            object.__setattr__(self, name, values)
        n = len(tones["frequencies_Hz"])
        if n == 0 or any(len(v) != n for v in tones.values()):
            raise ValueError("reference: a multisine needs >= 1 tone and as many amplitudes and"
                             f" phases as frequencies, got {[len(v) for v in tones.values()]}")
        if any(f <= 0 for f in self.frequencies_Hz):
            raise ValueError(f"reference.frequencies_Hz must be positive, got {self.frequencies_Hz}")

    def expression(self, t: ca.SX) -> ca.SX:
        y = self.mid_m
        for f, a, ph in zip(self.frequencies_Hz, self.amplitudes_m, self.phases_rad, strict=True):
            y = y + a * ca.sin(2 * math.pi * f * t + ph)
        return y

    @property
    def period_s(self) -> float | None:
        milli = [f * 1000.0 for f in self.frequencies_Hz]
        if any(abs(m - round(m)) > 1e-6 for m in milli):
            return None
        return 1000.0 / math.gcd(*(int(round(m)) for m in milli))

    @property
    def low_m(self) -> float:
        """The lowest the profile can reach (mid minus the sum of the amplitudes)."""
        return self.mid_m - sum(abs(a) for a in self.amplitudes_m)

    @property
    def high_m(self) -> float:
        """The highest the profile can reach (mid plus the sum of the amplitudes)."""
        return self.mid_m + sum(abs(a) for a in self.amplitudes_m)

    @property
    def span_m(self) -> float:
        return self.high_m - self.low_m

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": "multisine",
            "mid_m": self.mid_m,
            "frequencies_Hz": list(self.frequencies_Hz),
            "amplitudes_m": list(self.amplitudes_m),
            "phases_rad": list(self.phases_rad),
        }

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MultisineReference:
        """From :meth:`to_dict` output; KeyError/ValueError for missing or bad fields."""
        for key in ("frequencies_Hz", "amplitudes_m", "phases_rad"):
            if not isinstance(data[key], list | tuple):
                raise ValueError(f"reference.{key} must be a list of numbers")
        return cls(float(data["mid_m"]), tuple(data["frequencies_Hz"]),
                   tuple(data["amplitudes_m"]), tuple(data["phases_rad"]))
