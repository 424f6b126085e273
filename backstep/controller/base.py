"""What every controller shares: option literals, default gains, the gain names, the protocols."""

from __future__ import annotations

import math
from typing import Any, Literal, Protocol

import casadi as ca
import numpy as np

from backstep.controller.schedule import AppliesTo, Schedule, Shape
from backstep.rig import Rig

__all__ = ["AppliesTo", "Shape", "EstimatorKind", "ESTIMATORS", "PAPER_GAINS", "DEFAULT_C0",
           "MAX_DELAY_SAMPLES", "MAX_GAIN_PER_S", "MEASUREMENT_NAMES", "backstepping_gain_names",
           "positive_number", "Structure", "Controller"]

EstimatorKind = Literal["observer", "spool", "kalman", "true"]
ESTIMATORS: tuple[str, ...] = ("observer", "spool", "kalman", "true")

#: The paper's hand-picked gains C1..C4 (Section 4), 1/s.
PAPER_GAINS = (900.0, 1000.0, 1000.0, 1000.0)
#: Default integral gain C0, 1/s (a starting point: tune it robustly, never keep it fixed).
DEFAULT_C0 = 300.0
#: The longest computation delay a controller models (samples).
MAX_DELAY_SAMPLES = 2
#: The largest gain a design file may hold (1/s): 2 pi fs / 10 is ~3,100 at 5 kHz.
MAX_GAIN_PER_S = 1e6

#: The measurement vector ``y`` every controller step reads, in order (SI; the spool is
#: normalised). Index it with the ``Y_*`` constants below, never with bare numbers.
MEASUREMENT_NAMES = ("position_m", "load_pressure_Pa", "spool", "force_N")
Y_POSITION, Y_PRESSURE, Y_SPOOL, Y_FORCE = range(len(MEASUREMENT_NAMES))


def backstepping_gain_names(integral: bool) -> tuple[str, ...]:
    """The gains of a backstepping law, in order: ``C0`` (integral action) first, then C1..C4."""
    return (("C0",) if integral else ()) + ("C1", "C2", "C3", "C4")


def positive_number(owner: str, name: str, value: Any) -> float:
    """``value`` as a float, or a ValueError naming ``owner.name`` unless positive and finite."""
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) \
            or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{owner}.{name} must be a positive finite number, got {value!r}")
    return float(value)


class Structure(Protocol):
    """What the simulator and the NLP read from a controller's structure."""

    @property
    def n_gains(self) -> int: ...

    @property
    def gain_names(self) -> tuple[str, ...]: ...

    @property
    def state_names(self) -> tuple[str, ...]: ...

    @property
    def parameter_names(self) -> tuple[str, ...]: ...

    @property
    def n_ref(self) -> int: ...

    @property
    def delay_samples(self) -> int: ...

    @property
    def state_scale(self) -> np.ndarray: ...

    def step_function(self, rig: Rig, saturate: bool = True) -> ca.Function: ...

    def initial_state(self, y0: np.ndarray, yr0: np.ndarray) -> np.ndarray: ...


class Controller(Protocol):
    """A controller design: a structure and its values."""

    @property
    def structure(self) -> Structure: ...

    @property
    def delay_samples(self) -> int: ...

    def gain_vector(self) -> np.ndarray: ...

    def schedule_vector(self) -> np.ndarray: ...

    def parameters(self, rig: Rig) -> np.ndarray: ...

    @property
    def schedule(self) -> Schedule: ...


