"""Plants: Eq. 5 as a named CasADi Function, and what every plant the simulator runs is.

:class:`PlantModel` is the one interface the simulator, the tuning NLP, verification and
the station read (right-hand side, transducers, noise and ADC steps, rest state); the
design models build theirs in :func:`backstep.models.design_plant`, the validation plants
in :mod:`backstep.validation`. :func:`sensor_noise_sigma` and
:func:`measurement_quantisation` turn a rig's transducers into the simulator's noise and
ADC steps.

States ``x = (x1 position m, x2 velocity m/s, x3 differential pressure Pa,
x4 spool position -)``, input ``u`` in V, parameters ``p`` in the order of
:data:`backstep.rig.PARAMETER_NAMES`.

Examples
--------
>>> import numpy as np
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> f = plant_function(paper_case(1, rig))
>>> out = f(x=[1.3e-3, 0, 0, 0], u=0, p=rig.parameter_vector())
>>> float(out["xdot"][1]) < 0     # the specimen pushes back
True
"""

from __future__ import annotations

import functools
import re
from collections.abc import Callable
from dataclasses import dataclass, field

import casadi as ca
import numpy as np

from backstep.rig import Rig, coefficients, parameter_symbol
from backstep.specimen import SpecimenModel

__all__ = ["plant_rhs", "plant_function", "PlantModel", "sensor_noise_sigma",
           "measurement_quantisation", "STATE_NAMES", "STATE_UNITS"]

STATE_NAMES = ("position", "velocity", "pressure", "spool")
STATE_UNITS = ("m", "m/s", "Pa", "1")


def plant_rhs(
    x: ca.SX | ca.MX,
    u: ca.SX | ca.MX,
    p: ca.SX | ca.MX,
    phi: Callable[[ca.SX | ca.MX], ca.SX | ca.MX],
) -> ca.SX | ca.MX:
    """Right-hand side of Eq. 5 with the specimen force ``phi(x1)`` (N)."""
    a = coefficients(p)
    return ca.vertcat(
        x[1],
        -a["a1"] * x[1] - a["a2"] * phi(x[0]) + a["a3"] * x[2],
        -a["a4"] * x[1] + a["a5"] * x[3],
        -a["a6"] * x[3] + a["a7"] * u,
    )


def plant_function(specimen: SpecimenModel, name: str = "hydraulic_plant") -> ca.Function:
    """``Function`` (x, u, p) -> (xdot, force) for the given specimen model."""
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    p = parameter_symbol()
    xdot = plant_rhs(x, u, p, specimen.force_expr)
    return ca.Function(
        name, [x, u, p], [xdot, specimen.force_expr(x[0])], ["x", "u", "p"], ["xdot", "force"]
    )


@dataclass(frozen=True, eq=False)
class PlantModel:
    """A plant to simulate: ``rhs`` (x, u, p) -> (xdot, y, velocity).

    ``y`` is what the controller is given, noise-free: (position m, differential pressure
    Pa, spool position, load-cell force N). ``velocity`` is the true x2 (for ideal
    full-state feedback). ``state_scale`` gives typical magnitudes for the integrators.

    The transducers themselves: ``sensors`` (x, p) -> s gives the raw readings named
    ``sensor_names`` (e.g. two chamber pressures where the rig measures them apart);
    the simulator adds noise of 1 sigma ``sensor_noise`` to each, rounds each to its ADC
    step ``sensor_quantum`` (0: none), and forms ``y = sensor_matrix @ s``. Without them
    the raw readings are ``y`` itself.

    ``rest`` (position m) -> x is the plant at rest holding its own specimen force there;
    ``from_design_state`` maps a design-model state (x1..x4) to the plant's state.
    """

    name: str
    rhs: ca.Function
    parameters: np.ndarray
    state_names: tuple[str, ...]
    state_scale: np.ndarray
    divergence_bounds: np.ndarray = field(repr=False, default_factory=lambda: np.array([]))
    parameter_names: tuple[str, ...] = ()
    sensors: ca.Function | None = field(default=None, repr=False)
    sensor_names: tuple[str, ...] = ("position", "pressure", "spool", "force")
    sensor_matrix: np.ndarray = field(default_factory=lambda: np.eye(4), repr=False)
    sensor_noise: np.ndarray = field(default_factory=lambda: np.zeros(4), repr=False)
    sensor_quantum: np.ndarray = field(default_factory=lambda: np.zeros(4), repr=False)
    rest: Callable[[float], np.ndarray] | None = field(default=None, repr=False)
    from_design_state: Callable[[np.ndarray], np.ndarray] | None = field(default=None, repr=False)
    load_train: ca.Function | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        n_raw = len(self.sensor_names)
        if self.sensor_matrix.shape not in ((4, n_raw), (5, n_raw)):
            raise ValueError(f"PlantModel {self.name}: sensor_matrix must be 4 x {n_raw} or"
                             f" 5 x {n_raw} (with the extensometer)")
        for name in ("sensor_noise", "sensor_quantum"):
            if np.shape(getattr(self, name)) != (n_raw,):
                raise ValueError(f"PlantModel {self.name}: {name} must have {n_raw} entries")
        if self.parameter_names and len(self.parameter_names) != self.parameters.size:
            raise ValueError(f"PlantModel {self.name}: {len(self.parameter_names)} parameter"
                             f" names for {self.parameters.size} parameters")

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_parameters(self) -> int:
        """Entries of ``p``, the rhs's third input (``parameters``, named ``parameter_names``)."""
        return int(self.parameters.size)

    @property
    def n_sensors(self) -> int:
        return len(self.sensor_names)

    @property
    def n_measured(self) -> int:
        """Entries of ``y``: 4 (position m, load pressure Pa, spool, force N), 5 with the
        extensometer's strain (m/m) at ``y[4]``."""
        return int(self.sensor_matrix.shape[0])

    @property
    def identifier(self) -> str:
        """The name as a CasADi/C identifier (for the Functions built from the plant)."""
        return re.sub(r"_+", "_", re.sub(r"[^A-Za-z0-9]", "_", self.name)).strip("_") or "plant"

    def sensor_function(self) -> ca.Function:
        """(x, p) -> raw transducer readings (``y`` itself when the plant gives none)."""
        if self.sensors is not None:
            return self.sensors
        return self._y_as_sensors

    @functools.cached_property
    def _y_as_sensors(self) -> ca.Function:
        x = ca.SX.sym("x", self.n_states)
        p = ca.SX.sym("p", self.n_parameters)
        return ca.Function(f"{self.identifier}_sensors", [x, p], [self.rhs(x, 0, p)[1]], ["x", "p"],
                           ["s"])

    def initial_state(self, x0: np.ndarray) -> np.ndarray:
        """Plant state from the design-model state (x1..x4); extra states start at 0."""
        x0 = np.asarray(x0, dtype=float)
        if x0.shape != (4,) or not np.isfinite(x0).all():
            raise ValueError(f"initial state: expected 4 finite numbers (x1..x4, SI), got {x0}")
        if self.from_design_state is not None:
            return np.asarray(self.from_design_state(x0), dtype=float)
        out = np.zeros(self.n_states)
        out[:4] = x0
        return out

    def rest_state(self, position_m: float) -> np.ndarray:
        """At rest at ``position_m``, holding the plant's own specimen force."""
        if self.rest is not None:
            return np.asarray(self.rest(position_m), dtype=float)
        x = self.initial_state(np.array([position_m, 0.0, 0.0, 0.0]))
        force = float(self.rhs(x, 0, self.parameters)[1][3])
        area = float(self.parameters[2])
        x[2] = force / area
        return x


def sensor_noise_sigma(rig: Rig) -> np.ndarray:
    """1-sigma noise of (position m, pressure Pa, spool, force N) from the rig's sensors."""
    s = rig.sensors
    return np.array([s.displacement_noise_m, s.pressure_noise_Pa, s.spool_noise,
                     s.force_noise_N])


def measurement_quantisation(rig: Rig) -> np.ndarray:
    """ADC steps in SI for (position, pressure, spool, force).

    Position and force through their calibrations; the pressure transducer is taken as
    10 V at the supply pressure and the LVDT as 10 V at full spool opening.
    """
    q = rig.sensors.adc_step_V
    return np.array([
        q / rig.sensors.displacement_V_per_m,
        q * rig.supply_pressure_Pa / 10.0,
        q / 10.0,
        q / rig.sensors.force_V_per_N,
    ])
