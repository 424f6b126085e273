"""The transient gain reduction schedule (paper Section 4) and its symbolic form."""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

__all__ = ["Schedule", "Shape", "AppliesTo", "schedule_expression", "schedule_parameters"]

Shape = Literal["linear", "smoothstep"]
AppliesTo = Literal["all", "feedback"]


@dataclass(frozen=True)
class Schedule:
    """Transient gain reduction (paper Section 4): rho_i(t) from rho0_i to 1 at T_r.

    ``rho_i(t) = rho0_i + (1 - rho0_i) s(min(t/T_r, 1))`` with ``s(tau) = tau`` or
    ``3 tau^2 - 2 tau^3``. ``applies_to="feedback"`` is the paper's literal scheme
    (reduced gains in the feedback part only), ``"all"`` evaluates the law with rho C.
    ``rho0`` has one entry per gain of the controller it is used with.
    """

    rho0: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0)
    duration_s: float = 0.0
    shape: Shape = "smoothstep"
    applies_to: AppliesTo = "all"

    def __post_init__(self) -> None:
        try:
            rho0 = tuple(float(r) for r in self.rho0)
        except (TypeError, ValueError):
            raise ValueError(f"schedule.rho0 must be a list of numbers, got {self.rho0!r}") from None
        if not rho0 or not all(math.isfinite(r) and 0 < r <= 1 for r in rho0):
            raise ValueError(f"schedule.rho0 must be numbers in (0, 1], got {rho0}")
        object.__setattr__(self, "rho0", rho0)
        if isinstance(self.duration_s, bool) or not isinstance(self.duration_s, int | float) \
                or not (math.isfinite(self.duration_s) and self.duration_s >= 0):
            raise ValueError(f"schedule.duration_s must be >= 0, got {self.duration_s!r}")
        if self.shape not in ("linear", "smoothstep"):
            raise ValueError(f"schedule.shape must be 'linear' or 'smoothstep', got {self.shape!r}")
        if self.applies_to not in ("all", "feedback"):
            raise ValueError(
                f"schedule.applies_to must be 'all' or 'feedback', got {self.applies_to!r}"
            )

    @property
    def active(self) -> bool:
        return self.duration_s > 0 and any(r < 1 for r in self.rho0)

    def resized(self, n: int) -> Schedule:
        """The same schedule for ``n`` gains (an inactive one, or one with equal rho0)."""
        if len(self.rho0) == n:
            return self
        if not self.active:
            return dataclasses.replace(self, rho0=(1.0,) * n)
        if len(set(self.rho0)) == 1:
            return dataclasses.replace(self, rho0=(self.rho0[0],) * n)
        raise ValueError(f"schedule.rho0 has {len(self.rho0)} entries, the controller has {n}"
                         " gains")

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

    def describe(self) -> str:
        """One line for people: ``none`` or ``rho0 0.3 -> 1 over 20 ms (smoothstep, all)``."""
        if not self.active:
            return "none (full gains from t = 0)"
        r = self.rho0
        rho = f"{r[0]:.3g}" if len(set(r)) == 1 else "(" + ", ".join(f"{v:.3g}" for v in r) + ")"
        return (f"rho0 {rho} -> 1 over {1e3 * self.duration_s:.3g} ms ({self.shape},"
                f" applies to {self.applies_to})")

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> Schedule:
        kind = data.get("kind") if isinstance(data, dict) else None
        if kind == "none":
            return cls()
        if kind != "ramp":
            raise ValueError(f"schedule.kind must be 'ramp' or 'none', got {kind!r}")
        try:
            rho0 = data["rho0"]
            if not isinstance(rho0, list | tuple):
                raise ValueError(f"schedule.rho0 must be a list of numbers, got {rho0!r}")
            return cls(tuple(rho0), data["duration_s"], data.get("shape", "smoothstep"),
                       data.get("applies_to", "all"))
        except KeyError as exc:
            raise ValueError(f"schedule.{exc.args[0]} is missing") from None


def schedule_expression(t: ca.SX | ca.MX, sched: ca.SX | ca.MX) -> ca.SX | ca.MX:
    """rho(t) as an expression of ``sched = (rho0_1..rho0_n, T_r, smooth)`` (Section 4).

    The same formula as :meth:`Schedule.factors`, for use inside rollouts and NLPs where
    rho0 and T_r may be decision variables. ``smooth`` is 1 for smoothstep, 0 for linear.
    """
    if not isinstance(sched, ca.SX | ca.MX | ca.DM):
        sched = ca.DM(np.asarray(sched, dtype=float))
    n = sched.numel() - 2
    tau = ca.fmin(t / ca.fmax(sched[n], 1e-12), 1.0)
    s = ca.if_else(sched[n + 1] > 0.5, 3 * tau**2 - 2 * tau**3, tau)
    return sched[:n] + (1 - sched[:n]) * s


def schedule_parameters(schedule: Schedule, n: int | None = None) -> np.ndarray:
    """``sched`` vector of :func:`schedule_expression` for a :class:`Schedule` (n gains)."""
    schedule = schedule.resized(n) if n is not None else schedule
    m = len(schedule.rho0)
    if not schedule.active:
        return np.r_[np.ones(m), 0.0, 0.0]
    return np.r_[schedule.rho0, schedule.duration_s, float(schedule.shape == "smoothstep")]
