"""Controllers: one object per design, carrying its structure, sizes and names.

The package: :mod:`~backstep.controller.schedule` (the transient gain reduction),
:mod:`~backstep.controller.estimators` (observer, spool model, Kalman filter),
:mod:`~backstep.controller.backstepping` (the structure, its step Functions and
:class:`BacksteppingController`), :mod:`~backstep.controller.pid` (the PI(D) baseline) and
:mod:`~backstep.controller.base` (gain names, defaults, the protocols). Every name is
importable from ``backstep.controller``.

A :class:`BacksteppingController` is a design: a design model (:mod:`backstep.models`),
the specimen model, integral action or not, force feedback or not, a state estimator,
the delay it must live with, and the values (gains, reduction schedule). Its
:attr:`~BacksteppingController.structure` is everything the symbolic graphs depend on
(hashable, values excluded), built once and read by the simulator, the tuning NLP, the
design file and the C export: the law, the gain names (``C0`` with integral action,
``C1..C4``), the controller's internal state and its names, the plant parameters it
believes (names from :data:`backstep.rig.RIG_PARAMETERS`), and the one-period
controller step Function. Re-tuning changes values only; nothing is rebuilt.

Estimators (``estimator=``), all driven by what the rig measures (position, load
pressure, spool, load-cell force) and the command it applied:

* ``"observer"``: velocity from a kinematic observer driven by the measured
  acceleration (A P - F)/M (:func:`velocity_observer`); pressure and spool as measured.
* ``"spool"``: as ``observer``, and the spool position from a first-order valve model
  driven by the applied command and corrected by the LVDT with gain ``spool_gain``
  (~0.02): the LVDT's noise enters u at ~20 V per full stroke, the model does not.
* ``"kalman"``: a steady-state Kalman filter on the controller's own design model
  (:func:`kalman_filter`): position, velocity, load pressure and spool predicted through
  the design model over each period with the command applied over it, and corrected by
  position, pressure and spool with the constant gain of the discrete algebraic Riccati
  equation (the model linearised at rest, discretised ZOH-exactly). The law uses all four
  estimates. :class:`KalmanOptions` documents the choices (the load-cell force as an
  input or the specimen model, a disturbance state, the position the law uses).
* ``"true"``: the plant's true velocity (ideal; for studies), the rest as measured.

Integral action (``integral=True``) adds the state xi = integral of (x1 - y_r), with
anti-windup: xi is frozen while the command is saturated and integrating would drive it
further into the limit.

Examples
--------
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> from backstep.models import DesignModel
>>> rig = paper_rig()
>>> c = BacksteppingController(paper_case(1, rig), model=DesignModel.parse("orifice"),
...                            integral=True, estimator="spool")
>>> c.structure.gain_names, c.gains[0]
(('C0', 'C1', 'C2', 'C3', 'C4'), 300.0)
>>> c.structure.state_names
('x1_hat', 'x2_hat', 'P_prev', 'F_prev', 'x4_hat', 'xi', 'u_applied')
>>> c.structure.step_function(rig).name()
'controller_step'
"""


from __future__ import annotations

from backstep.controller.backstepping import BacksteppingController, ControllerStructure
from backstep.controller.base import (
    DEFAULT_C0,
    ESTIMATORS,
    MAX_DELAY_SAMPLES,
    MAX_GAIN_PER_S,
    MEASUREMENT_NAMES,
    PAPER_GAINS,
    Y_FORCE,
    Y_POSITION,
    Y_PRESSURE,
    Y_SPOOL,
    AppliesTo,
    Controller,
    EstimatorKind,
    Shape,
    Structure,
    backstepping_gain_names,
)
from backstep.controller.estimators import (
    KALMAN_ERROR_NAMES,
    KALMAN_MEASURED_STATES,
    KalmanFilter,
    KalmanForce,
    KalmanOptions,
    kalman_budget,
    kalman_filter,
    kalman_model,
    velocity_observer,
)
from backstep.controller.pid import PIDController, PIDStructure
from backstep.controller.schedule import Schedule, schedule_expression, schedule_parameters

__all__ = [
    "Schedule",
    "BacksteppingController",
    "ControllerStructure",
    "PIDController",
    "PIDStructure",
    "Controller",
    "Structure",
    "EstimatorKind",
    "AppliesTo",
    "Shape",
    "ESTIMATORS",
    "PAPER_GAINS",
    "DEFAULT_C0",
    "MAX_DELAY_SAMPLES",
    "MAX_GAIN_PER_S",
    "MEASUREMENT_NAMES",
    "Y_POSITION",
    "Y_PRESSURE",
    "Y_SPOOL",
    "Y_FORCE",
    "backstepping_gain_names",
    "velocity_observer",
    "KalmanOptions",
    "KalmanForce",
    "KalmanFilter",
    "KALMAN_ERROR_NAMES",
    "KALMAN_MEASURED_STATES",
    "kalman_filter",
    "kalman_model",
    "kalman_budget",
    "schedule_expression",
    "schedule_parameters",
]
