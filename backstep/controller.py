"""Controllers: one object per design, carrying its structure, sizes and names.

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

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Literal, Protocol

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.signal

from backstep.law import BacksteppingLaw, hydraulic_law, scheduled_control
from backstep.models import DesignModel
from backstep.rig import Rig
from backstep.specimen import SpecimenModel

__all__ = [
    "Schedule",
    "BacksteppingController",
    "ControllerStructure",
    "PIDController",
    "PIDStructure",
    "Controller",
    "EstimatorKind",
    "PAPER_GAINS",
    "DEFAULT_C0",
    "MAX_DELAY_SAMPLES",
    "velocity_observer",
    "KalmanOptions",
    "KalmanForce",
    "KalmanFilter",
    "kalman_filter",
    "kalman_model",
    "kalman_budget",
    "schedule_expression",
    "schedule_parameters",
]

Shape = Literal["linear", "smoothstep"]
AppliesTo = Literal["all", "feedback"]
EstimatorKind = Literal["observer", "spool", "kalman", "true"]
ESTIMATORS: tuple[str, ...] = ("observer", "spool", "kalman", "true")

#: The paper's hand-picked gains C1..C4 (Section 4), 1/s.
PAPER_GAINS = (900.0, 1000.0, 1000.0, 1000.0)
#: Default integral gain C0, 1/s (a starting point: tune it robustly, never keep it fixed).
DEFAULT_C0 = 300.0
#: The longest computation delay a controller models (samples).
MAX_DELAY_SAMPLES = 2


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


KalmanForce = Literal["law", "load-cell", "specimen"]
KalmanDisturbance = Literal["none", "force", "flow"]
KalmanPosition = Literal["estimate", "measured"]


@dataclass(frozen=True)
class KalmanOptions:
    """How the ``"kalman"`` estimator is built; the defaults are the measured choice.

    Parameters
    ----------
    force : {"law", "load-cell", "specimen"}
        The specimen's force in x2': the load-cell reading as a known input (held over the
        period as the mean of the last two readings), or the specimen model phi(x1).
        ``"law"``: the same as the law, i.e. the load cell with force feedback, the
        specimen model without. Measured (``bench/bench_estimators.py``): a filter whose
        force model differs from the law's tracks worse on the validation plants although
        its velocity estimate may be better; with a purely elastic specimen the two agree.
    disturbance : {"none", "force", "flow"}
        An extra random-walk state: an unmodelled force on the piston ``d_F`` (N) in x2',
        or an unmodelled flow ``d_Q`` (m^3/s) into the load-pressure chamber in x3'.
    law_position : {"estimate", "measured"}
        What the law uses as x1: the filter's estimate or the laser reading.
    process_noise_scale : float
        Multiplies every standard deviation of the modelling-error budget (a study knob:
        1 is the budget of :func:`kalman_filter`).

    The comparison behind the defaults is ``bench/bench_estimators.py``.
    """

    force: KalmanForce = "law"
    disturbance: KalmanDisturbance = "none"
    law_position: KalmanPosition = "estimate"
    process_noise_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.force not in ("law", "load-cell", "specimen"):
            raise ValueError(f"KalmanOptions.force: expected 'law', 'load-cell' or 'specimen',"
                             f" got {self.force!r}")
        if self.disturbance not in ("none", "force", "flow"):
            raise ValueError(f"KalmanOptions.disturbance: expected 'none', 'force' or 'flow', got"
                             f" {self.disturbance!r}")
        if self.law_position not in ("estimate", "measured"):
            raise ValueError(f"KalmanOptions.law_position: expected 'estimate' or 'measured',"
                             f" got {self.law_position!r}")
        s = self.process_noise_scale
        if isinstance(s, bool) or not isinstance(s, int | float) or not (math.isfinite(s)
                                                                         and s > 0):
            raise ValueError(f"KalmanOptions.process_noise_scale must be a positive number, got"
                             f" {s!r}")

    def resolved(self, force_feedback: bool) -> KalmanOptions:
        """``force="law"`` made explicit for a law with or without force feedback."""
        if self.force != "law":
            return self
        return dataclasses.replace(self, force="load-cell" if force_feedback else "specimen")

    @property
    def load_cell(self) -> bool:
        """The load-cell force is the filter's input (the options must be resolved)."""
        if self.force == "law":
            raise ValueError("KalmanOptions.force = 'law' must be resolved against the law"
                             " (KalmanOptions.resolved)")
        return self.force == "load-cell"


#: The modelling errors of the Kalman filter's budget (Q), named with their units.
KALMAN_ERROR_NAMES = ("force_N", "flow_m3_per_s", "spool")
#: Measurements the Kalman filter corrects with, as design-model state indices.
KALMAN_MEASURED_STATES = (0, 2, 3)


@dataclass(frozen=True, eq=False)
class KalmanFilter:
    """A steady-state Kalman filter on the design model (what :func:`kalman_filter` gives).

    The filter's state is ``state_names`` (x1 m, x2 m/s, x3 Pa, x4 -, and the disturbance
    if any); it measures ``C x`` = (position m, load pressure Pa, spool -). Each period it
    predicts through the nonlinear design model with the command applied over the last
    period and corrects with the constant gain ``L``: ``x = x_pred + L (y - C x_pred)``.

    ``Ad``, ``Bd`` (per V) and ``Gd`` (per unit of each modelling error of
    :data:`KALMAN_ERROR_NAMES`, held over the period) are the ZOH-exact discretisation of
    the design model linearised at ``operating_point`` (with ``u_op`` V and ``force_op``
    N); ``Q = Gd diag(sigma^2) Gd^T`` (plus the disturbance's random walk), ``R`` the
    measurement covariance, ``P`` the prior (predicted) covariance solving the DARE, and
    ``budget`` the 1-sigma errors behind ``Q`` and ``R`` with their reasons. ``options``
    are the filter's, resolved (``force`` is ``"load-cell"`` or ``"specimen"``).
    """

    options: KalmanOptions
    state_names: tuple[str, ...]
    operating_point: np.ndarray
    u_op: float
    force_op: float
    Ad: np.ndarray
    Bd: np.ndarray
    Gd: np.ndarray
    C: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    P: np.ndarray
    L: np.ndarray
    budget: dict[str, tuple[float, str]]

    @property
    def estimator_matrix(self) -> np.ndarray:
        """``(I - L C) Ad``: the estimation error's one-period map (stable: |eig| < 1)."""
        n = self.Ad.shape[0]
        return (np.eye(n) - self.L @ self.C) @ self.Ad

    @property
    def eigenvalues(self) -> np.ndarray:
        """Eigenvalues of :attr:`estimator_matrix`."""
        return np.linalg.eigvals(self.estimator_matrix)


def _kalman_state_names(options: KalmanOptions) -> tuple[str, ...]:
    extra = {"none": (), "force": ("dF_hat",), "flow": ("dQ_hat",)}[options.disturbance]
    return ("x1_hat", "x2_hat", "x3_hat", "x4_hat", *extra)


@functools.lru_cache(maxsize=64)
def kalman_model(model: DesignModel, specimen: SpecimenModel, options: KalmanOptions
                 ) -> ca.Function:
    """``kalman_model(x, u, p, w) -> xdot``: the filter's continuous-time model.

    ``options`` must be resolved (:meth:`KalmanOptions.resolved`).

    ``x`` the filter state (:class:`KalmanFilter`), ``u`` = (valve command V, load-cell
    force N; unused with ``force="specimen"``), ``p`` the design
    model's parameters (by name), ``w`` the modelling errors of
    :data:`KALMAN_ERROR_NAMES`: a force on the piston (N), a flow into the load-pressure
    chamber (m^3/s), an error of the spool's target position (-). The disturbance state,
    if any, is constant (a random walk in discrete time).
    """
    names = _kalman_state_names(options)
    x = ca.SX.sym("x", len(names))
    u = ca.SX.sym("u", 2)
    p = ca.SX.sym("p", len(model.parameter_names))
    w = ca.SX.sym("w", len(KALMAN_ERROR_NAMES))
    par = {n: p[i] for i, n in enumerate(model.parameter_names)}
    d_force = x[4] if options.disturbance == "force" else 0
    d_flow = x[4] if options.disturbance == "flow" else 0

    def phi(x1: ca.SX) -> ca.SX:
        base = u[1] if options.load_cell else specimen.force_expr(x1)
        return base + w[0] + d_force

    xdot = model.rhs(x[:4], u[0], p, phi)
    stiffness = 4.0 * par["bulk_modulus_Pa"] / par["total_volume_m3"]
    xdot[2] = xdot[2] + stiffness * (w[1] + d_flow)
    xdot[3] = xdot[3] + w[2] / par["valve_time_constant_s"]
    if options.disturbance != "none":
        xdot = ca.vertcat(xdot, 0)
    return ca.Function(f"kalman_model_{model.identifier}", [x, u, p, w], [xdot],
                       ["x", "u", "p", "w"], ["xdot"])


def kalman_budget(rig: Rig, model: DesignModel, specimen: SpecimenModel,
                  options: KalmanOptions) -> dict[str, tuple[float, str]]:
    """The 1-sigma modelling errors (Q) and measurement errors (R), with their reasons.

    Modelling errors, each held over one period (ZOH, like the command):

    * ``force_N``: the friction the design model has wrong or lacks (the rig's Coulomb
      friction F_c, or 0.1 % of its force capacity A P_s where the rig does not give it:
      a real seal's breakaway is ~2 F_c and its transition far narrower than the law's
      smoothing), and what stands for the specimen: the load cell's noise and ADC step
      with the load cell as input, else the specimen model's error (10 % of its force at
      the operating point: the rate dependence and hysteresis a static fit lacks).
    * ``flow_m3_per_s``: 0.1 % of K' for the valve's null bias (a trim's residue), 0.2 %
      of K' for a 5 % flow-gain error at a ~4 % opening (the 30 Hz test), and 5 % of the
      leakage at the operating pressure; without the orifice model in the design model,
      the orifice's flow loss at the operating pressure (the flow gain's error) at a 4 %
      opening.
    * ``spool``: 0.1 % of full opening: the second-order valve against the design model's
      first-order lag (their responses differ by ~1.5 % at 30 Hz on a ~4 % opening).

    Measurement errors: each transducer's noise and its ADC step (variance q^2/12), from
    the rig (:func:`backstep.validation.sensor_noise_sigma`,
    :func:`~backstep.validation.measurement_quantisation`).

    All standard deviations of the modelling errors are multiplied by
    ``options.process_noise_scale``.
    """
    from backstep.validation import measurement_quantisation, sensor_noise_sigma

    noise, quantum = sensor_noise_sigma(rig), measurement_quantisation(rig)
    meas = np.sqrt(noise**2 + quantum**2 / 12.0)
    Kq = rig.valve.flow_gain_m3_per_s
    Ps = rig.supply_pressure_Pa
    fc = rig.value("coulomb_friction_N")
    friction = float(fc) if fc is not None else 1e-3 * rig.actuator.area_m2 * Ps
    x_op = 0.5 * sum(specimen.valid_range_m)
    f_op = float(specimen.evaluate(np.array([x_op]))[0][0])
    if options.load_cell:
        stand_in, why = float(meas[3]), "load-cell noise and ADC step"
    else:
        stand_in, why = 0.1 * abs(f_op), "10 % of the specimen model's force at the operating point"
    s = options.process_noise_scale
    cl = rig.value("leakage_m3_per_s_Pa") or 0.0
    p_op = f_op / rig.actuator.area_m2
    flows = [1e-3 * Kq, 0.05 * 0.04 * Kq, 0.05 * cl * abs(p_op)]
    if model.flow == "linear":
        flows.append(0.04 * Kq * (1 - math.sqrt(max(1 - abs(p_op) / Ps, 0.0))))
    return {
        "force_N": (s * math.hypot(friction, stand_in),
                    f"Coulomb friction {friction:.3g} N (+) {why} {stand_in:.3g} N"),
        "flow_m3_per_s": (s * math.sqrt(sum(q**2 for q in flows)),
                          "null bias 0.1 % K', flow gain 5 % at 4 % opening, leakage 5 %"
                          + (", orifice loss at the operating pressure" if model.flow == "linear"
                             else "")),
        "spool": (s * 1e-3, "second- against first-order valve: 0.1 % of full opening"),
        "position_m": (float(meas[0]), "laser noise (+) ADC step / sqrt(12)"),
        "pressure_Pa": (float(meas[1]), "transducer noise (+) ADC step / sqrt(12)"),
        "spool_measured": (float(meas[2]), "LVDT noise (+) ADC step / sqrt(12)"),
        "disturbance_force_N": (s * friction / math.sqrt(50.0),
                                "random walk: F_c in 50 samples (10 ms at 5 kHz)"),
        "disturbance_flow_m3_per_s": (s * 1e-3 * Kq / math.sqrt(50.0),
                                      "random walk: 0.1 % K' in 50 samples"),
    }


def kalman_filter(rig: Rig, model: DesignModel, specimen: SpecimenModel,
                  options: KalmanOptions | None = None, *, force_feedback: bool = False
                  ) -> KalmanFilter:
    """The steady-state Kalman filter of a design model on a rig.

    The design model (:meth:`DesignModel.rhs` with the filter's inputs,
    :func:`kalman_model`) is linearised by AD at rest at the middle of the specimen
    model's valid range (x2 = 0, the pressure holding the specimen's force there, the
    spool and command where the flow balances the leakage: a Newton rootfinder; the
    smoothed friction's slope there, F_c/v_c, is in the linearisation),
    discretised ZOH-exactly at the rig's sample rate (``scipy.linalg.expm`` of the
    augmented matrix, the modelling errors held like the command), and the prior
    covariance solved from the discrete algebraic Riccati equation
    (``scipy.linalg.solve_discrete_are``, in scaled coordinates). ``Q`` and ``R`` come
    from :func:`kalman_budget`. The numbers are the rig's (baked into the filter's gain);
    the prediction in the controller step reads the same parameters by name from ``p``.
    ``force_feedback`` (the law's) resolves ``options.force = "law"``.

    Examples
    --------
    >>> from backstep.rig import paper_rig
    >>> from backstep.specimen import paper_case
    >>> rig = paper_rig()
    >>> kf = kalman_filter(rig, DesignModel.parse("orifice"), paper_case(1, rig))
    >>> kf.L.shape, bool(np.all(np.abs(kf.eigenvalues) < 1))
    ((4, 3), True)
    """
    return _kalman_filter(rig, model, specimen,
                          (options or KalmanOptions()).resolved(force_feedback))


@functools.lru_cache(maxsize=64)
def _kalman_filter(rig: Rig, model: DesignModel, specimen: SpecimenModel,
                   options: KalmanOptions) -> KalmanFilter:
    f = kalman_model(model, specimen, options)
    names = _kalman_state_names(options)
    n = len(names)
    p = model.parameters(rig)
    T = 1.0 / rig.limits.sample_rate_Hz
    x1 = 0.5 * sum(specimen.valid_range_m)
    force = float(specimen.evaluate(np.array([x1]))[0][0])
    # At rest: x2' = 0 and x3' = 0 with x2 = 0 and the command holding the spool (x4' = 0).
    z = ca.SX.sym("z", 2)  # (x3 / P_s, x4)
    Ps = rig.supply_pressure_Pa
    xz = ca.vertcat(x1, 0, z[0] * Ps, z[1], *([0] * (n - 4)))
    rates = f(xz, ca.vertcat(z[1] / rig.valve.amplifier_gain_per_V, force), p, ca.DM.zeros(3))
    scale = ca.DM([rig.actuator.area_m2 * Ps / rig.actuator.mass_kg,
                   4 * rig.fluid.bulk_modulus_Pa / rig.actuator.total_volume_m3
                   * rig.valve.flow_gain_m3_per_s])
    residual = ca.Function("kalman_rest_residual", [z], [rates[1:3] / scale])
    solve = ca.rootfinder("kalman_rest", "newton", residual,
                          {"abstol": 1e-14, "max_iter": 50, "error_on_fail": False})
    z0 = np.asarray(solve(ca.DM([force / (rig.actuator.area_m2 * Ps), 0.0]))).ravel()
    x_op = np.r_[x1, 0.0, z0[0] * Ps, z0[1], np.zeros(n - 4)]
    u_op = float(z0[1] / rig.valve.amplifier_gain_per_V)
    if not (np.isfinite(z0).all() and float(ca.mmax(ca.fabs(residual(z0)))) < 1e-9):
        raise ValueError(f"kalman_filter: no rest state of the {model.name} model at x1 ="
                         f" {x1:g} m (the specimen's {force:.4g} N)")
    xs, us, ws = ca.SX.sym("x", n), ca.SX.sym("u", 2), ca.SX.sym("w", 3)
    xdot = f(xs, us, p, ws)
    jac = ca.Function("kalman_jacobians", [xs, us, ws],
                      [ca.jacobian(xdot, xs), ca.jacobian(xdot, us[0]), ca.jacobian(xdot, ws)])
    Ac, Bc, Gc = (np.asarray(m, dtype=float) for m in jac(x_op, [u_op, force], np.zeros(3)))
    m = 1 + Gc.shape[1]
    aug = scipy.linalg.expm(np.block([[Ac, Bc, Gc], [np.zeros((m, n + m))]]) * T)
    Ad, Bd, Gd = aug[:n, :n], aug[:n, n:n + 1], aug[:n, n + 1:]
    budget = kalman_budget(rig, model, specimen, options)
    sig_w = np.array([budget[k][0] for k in KALMAN_ERROR_NAMES])
    Q = Gd @ np.diag(sig_w**2) @ Gd.T
    if options.disturbance != "none":
        key = "disturbance_force_N" if options.disturbance == "force" else \
            "disturbance_flow_m3_per_s"
        Q[4, 4] += budget[key][0] ** 2
    C = np.zeros((3, n))
    C[np.arange(3), KALMAN_MEASURED_STATES] = 1.0
    R = np.diag([budget[k][0] ** 2 for k in ("position_m", "pressure_Pa", "spool_measured")])
    # The DARE in scaled coordinates (states ~1e-3 m next to ~1e6 Pa): x = S xs, y = D ys.
    typical = {"x1_hat": 1e-3, "x2_hat": 0.1, "x3_hat": 1e6, "x4_hat": 0.1, "dF_hat": 10.0,
               "dQ_hat": 1e-6}
    S = np.diag([typical[k] for k in names])
    D = C @ S @ C.T
    Si, Di = np.linalg.inv(S), np.linalg.inv(D)
    A_s, C_s = Si @ Ad @ S, Di @ C @ S
    Q_s, R_s = Si @ Q @ Si.T, Di @ R @ Di.T
    P_s = scipy.linalg.solve_discrete_are(A_s.T, C_s.T, Q_s, R_s)
    L_s = np.linalg.solve(C_s @ P_s @ C_s.T + R_s, C_s @ P_s).T
    P = S @ P_s @ S.T
    L = S @ L_s @ Di
    return KalmanFilter(options, names, x_op, u_op, force, Ad, Bd.ravel(), Gd, C, Q, R, P, L,
                        budget)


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


@dataclass(frozen=True)
class ControllerStructure:
    """A backstepping design's structure: what its Functions are built from (no values)."""

    specimen: SpecimenModel
    model: DesignModel
    integral: bool
    force_feedback: bool
    estimator: EstimatorKind
    observer_bandwidth_Hz: float
    spool_gain: float
    schedule_variant: AppliesTo
    delay_samples: int
    anti_windup: bool
    kalman: KalmanOptions = KalmanOptions()

    @functools.cached_property
    def law(self) -> BacksteppingLaw:
        return hydraulic_law(self.specimen, force_feedback=self.force_feedback, model=self.model,
                             integral=self.integral)

    @property
    def n_gains(self) -> int:
        return 4 + int(self.integral)

    @property
    def gain_names(self) -> tuple[str, ...]:
        return (("C0",) if self.integral else ()) + ("C1", "C2", "C3", "C4")

    @property
    def n_ref(self) -> int:
        return 5

    @property
    def parameter_names(self) -> tuple[str, ...]:
        return self.model.parameter_names

    @property
    def kalman_options(self) -> KalmanOptions:
        """The Kalman filter's options resolved against the law (its force model)."""
        return self.kalman.resolved(self.force_feedback)

    @property
    def state_names(self) -> tuple[str, ...]:
        """The controller's internal state (estimator, integral, command history)."""
        if self.estimator == "kalman":
            names = list(_kalman_state_names(self.kalman))
            if self.kalman_options.load_cell:
                names.append("F_prev")
        else:
            names = ["x1_hat", "x2_hat", "P_prev", "F_prev"]
        if self.estimator == "spool":
            names.append("x4_hat")
        if self.integral:
            names.append("xi")
        names += [f"u_hist{i + 1}" for i in range(self.delay_samples)]
        return (*names, "u_applied")

    @property
    def state_scale(self) -> np.ndarray:
        """Typical magnitudes of the controller's states (SI; volts for commands)."""
        typical = {"x1_hat": 1e-3, "x2_hat": 0.1, "P_prev": 1e6, "F_prev": 100.0,
                   "x3_hat": 1e6, "x4_hat": 0.1, "dF_hat": 10.0, "dQ_hat": 1e-6, "xi": 1e-5,
                   "u_applied": 1.0}
        return np.array([typical.get(n, 1.0) for n in self.state_names])

    def initial_state(self, y0: np.ndarray, yr0: np.ndarray) -> np.ndarray:
        """From the first measurement y0 = (position, pressure, spool, force)."""
        y0 = np.asarray(y0, dtype=float).ravel()
        if y0.shape != (4,):
            raise ValueError(f"y0: expected 4 measurements, got {y0.shape}")
        return np.asarray(self.initial_state_function()(y0, np.asarray(yr0, float))).ravel()

    def initial_state_function(self) -> ca.Function:
        """``controller_init(y, yr) -> xc``: the state before the first sample, from the
        first measurement (the C export generates it too)."""
        return _backstepping_init(self)

    def step_function(self, rig: Rig, saturate: bool = True) -> ca.Function:
        """``controller_step(xc, y, v_true, yr, rho, C, p) -> (xc_next, u_cmd, u, v_hat)``.

        ``y`` is the measured (position, pressure, spool, force), ``u_cmd`` the
        unsaturated command, ``u`` the command applied over the coming period
        (saturated, and ``delay_samples`` samples old). ``saturate=False``
        leaves the limit (and the anti-windup) out, for the tuning NLP, which constrains
        the command instead, so that its rollout stays smooth.
        """
        return _backstepping_step(self, rig, saturate)

    def full_state_step_function(self, rig: Rig, saturate: bool = True) -> ca.Function:
        """``controller_full_state_step(xc, x, yr, rho, C, p) -> (xc_next, u_cmd, u)``.

        The same law, integral action and command history from the full plant state x
        (position, velocity, load pressure, spool) instead of the estimator; with force
        feedback the specimen model's force stands in for the load cell.
        """
        return _full_state_step(self, rig, saturate)


@functools.lru_cache(maxsize=128)
def _backstepping_init(st: ControllerStructure) -> ca.Function:
    y = ca.SX.sym("y", 4)
    yr = ca.SX.sym("yr", st.n_ref)
    init = {"x1_hat": y[0], "x2_hat": ca.SX(0), "P_prev": y[1], "F_prev": y[3],
            "x3_hat": y[1], "x4_hat": y[2], "dF_hat": ca.SX(0), "dQ_hat": ca.SX(0),
            "xi": ca.SX(0), "u_applied": ca.SX(0)}
    init.update({f"u_hist{i + 1}": ca.SX(0) for i in range(st.delay_samples)})
    return ca.Function("controller_init", [y, yr], [ca.vertcat(*[init[n] for n in st.state_names])],
                       ["y", "yr"], ["xc"])


def _law_and_history(st: ControllerStructure, rig: Rig, saturate: bool, xc: ca.SX,
                     x_plant: ca.SX, force: ca.SX, yr: ca.SX, rho: ca.SX, C: ca.SX, p: ca.SX,
                     nxt: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    """The law on the estimated plant state, the integral (with anti-windup) and the
    command history; fills ``nxt`` and returns (u_cmd, u applied this period)."""
    law = st.law
    u_max = rig.limits.u_max_V
    T = 1.0 / rig.limits.sample_rate_Hz
    ix = {n: i for i, n in enumerate(st.state_names)}
    x_ctrl = ca.vertcat(xc[ix["xi"]], x_plant) if st.integral else x_plant
    u_cmd = scheduled_control(law, x_ctrl, yr, C, rho, p, force if law.n_w else None,
                              st.schedule_variant)
    u_sat = ca.fmin(ca.fmax(u_cmd, -u_max), u_max) if saturate else u_cmd
    d = st.delay_samples
    # Computation delay: a FIFO of the last d saturated commands; the oldest is applied.
    u_out = xc[ix[f"u_hist{d}"]] if d else u_sat
    if st.integral:
        e = x_plant[0] - yr[0]
        xi_next = xc[ix["xi"]] + T * e
        if saturate and st.anti_windup:
            # Conditional integration: hold xi while saturated and integrating would push
            # the command further into the limit.
            du_dxi = ca.jacobian(u_cmd, x_ctrl[0])
            winding = ca.logic_and(ca.fabs(u_cmd) > u_max, du_dxi * e * u_cmd > 0)
            xi_next = ca.if_else(winding, xc[ix["xi"]], xi_next)
        nxt["xi"] = xi_next
    for i in range(d):
        nxt[f"u_hist{i + 1}"] = u_sat if i == 0 else xc[ix[f"u_hist{i}"]]
    nxt["u_applied"] = u_out
    return u_cmd, u_out


def _step_symbols(st: ControllerStructure) -> tuple[ca.SX, ca.SX, ca.SX, ca.SX, ca.SX]:
    return (ca.SX.sym("xc", len(st.state_names)), ca.SX.sym("yr", st.n_ref),
            ca.SX.sym("rho", st.n_gains), ca.SX.sym("C", st.n_gains),
            ca.SX.sym("p", len(st.parameter_names)))


def _kalman_correction(st: ControllerStructure, rig: Rig, xc: ca.SX, y: ca.SX, p: ca.SX,
                       ix: dict[str, int], nxt: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    """The Kalman filter's period: predict through the design model with the command
    applied over the last period (and the load-cell force held at the mean of the last
    two readings), correct with the DARE gain; fills ``nxt``, returns (the state the law
    sees, the velocity estimate)."""
    options = st.kalman_options
    kf = kalman_filter(rig, st.model, st.specimen, options)
    names = kf.state_names
    f = kalman_model(st.model, st.specimen, options)
    xs = ca.SX.sym("x", len(names))
    us = ca.SX.sym("u", 2)
    ps = ca.SX.sym("p", p.numel())
    dae = {"x": xs, "u": us, "p": ps, "ode": f(xs, us, ps, ca.DM.zeros(len(KALMAN_ERROR_NAMES)))}
    # One RK4 step of the design model: |lambda T| < 0.3 on the paper rig (the oil column
    # at 230 Hz), a local error below 1e-5 of the state's change.
    predict = ca.integrator("kalman_prediction", "rk", dae, 0.0, 1.0 / rig.limits.sample_rate_Hz,
                            {"simplify": True, "number_of_finite_elements": 1})
    x_prev = ca.vertcat(*[xc[ix[n]] for n in names])
    force = 0.5 * (xc[ix["F_prev"]] + y[3]) if options.load_cell else ca.SX(0)
    x_pred = predict(x0=x_prev, u=ca.vertcat(xc[ix["u_applied"]], force), p=p)["xf"]
    meas = ca.vertcat(*[y[i] for i in (0, 1, 2)])  # position, load pressure, spool
    innovation = meas - ca.mtimes(ca.DM(kf.C), x_pred)
    x_est = x_pred + ca.mtimes(ca.DM(kf.L), innovation)
    nxt.update({n: x_est[i] for i, n in enumerate(names)})
    if options.load_cell:
        nxt["F_prev"] = y[3]
    x1 = x_est[0] if options.law_position == "estimate" else y[0]
    return ca.vertcat(x1, x_est[1], x_est[2], x_est[3]), x_est[1]


@functools.lru_cache(maxsize=128)
def _backstepping_step(st: ControllerStructure, rig: Rig, saturate: bool) -> ca.Function:
    T = 1.0 / rig.limits.sample_rate_Hz
    names = st.state_names
    ix = {n: i for i, n in enumerate(names)}
    xc, yr, rho, C, p = _step_symbols(st)
    y = ca.SX.sym("y", 4)
    v_true = ca.SX.sym("v_true")
    par = {n: p[i] for i, n in enumerate(st.parameter_names)}
    nxt: dict[str, ca.SX] = {}
    if st.estimator == "kalman":
        x_plant, v = _kalman_correction(st, rig, xc, y, p, ix, nxt)
    else:
        # Velocity: kinematic observer on the measured acceleration (trapezoidal hold).
        Ad, Bd, L = velocity_observer(rig, st.observer_bandwidth_Hz)
        M, A = rig.actuator.mass_kg, rig.actuator.area_m2
        acc = 0.5 * ((A * xc[ix["P_prev"]] - xc[ix["F_prev"]]) + (A * y[1] - y[3])) / M
        pred = ca.mtimes(ca.DM(Ad), xc[:2]) + ca.DM(Bd) * acc
        est = pred + ca.DM(L) * (y[0] - pred[0])
        v = v_true if st.estimator == "true" else est[1]
        spool = y[2]
        nxt.update({"x1_hat": est[0], "x2_hat": est[1], "P_prev": y[1], "F_prev": y[3]})
        if st.estimator == "spool":
            # First-order valve over the last period, driven by what was applied (ZOH-exact).
            a = ca.exp(-T / par["valve_time_constant_s"])
            x4_pred = a * xc[ix["x4_hat"]] + (1 - a) * par["valve_gain_per_V"] \
                * xc[ix["u_applied"]]
            spool = x4_pred + st.spool_gain * (y[2] - x4_pred)
            nxt["x4_hat"] = spool
        x_plant = ca.vertcat(y[0], v, y[1], spool)
    u_cmd, u_out = _law_and_history(st, rig, saturate, xc, x_plant, y[3], yr, rho, C, p, nxt)
    xc_next = ca.vertcat(*[nxt[n] for n in names])
    return ca.Function(
        "controller_step",
        [xc, y, v_true, yr, rho, C, p],
        [xc_next, u_cmd, u_out, v],
        ["xc", "y", "v_true", "yr", "rho", "C", "p"],
        ["xc_next", "u_cmd", "u", "v_hat"],
    )


@functools.lru_cache(maxsize=128)
def _full_state_step(st: ControllerStructure, rig: Rig, saturate: bool) -> ca.Function:
    xc, yr, rho, C, p = _step_symbols(st)
    x = ca.SX.sym("x", 4)
    force = st.specimen.force_expr(x[0])
    nxt: dict[str, ca.SX] = {"x1_hat": x[0], "x2_hat": x[1], "P_prev": x[2], "F_prev": force,
                             "x3_hat": x[2], "x4_hat": x[3], "dF_hat": ca.SX(0),
                             "dQ_hat": ca.SX(0)}
    u_cmd, u_out = _law_and_history(st, rig, saturate, xc, x, force, yr, rho, C, p, nxt)
    xc_next = ca.vertcat(*[nxt[n] for n in st.state_names])
    return ca.Function("controller_full_state_step", [xc, x, yr, rho, C, p],
                       [xc_next, u_cmd, u_out], ["xc", "x", "yr", "rho", "C", "p"],
                       ["xc_next", "u_cmd", "u"])


def _positive_number(owner: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float | np.floating) \
            or not math.isfinite(value) or value <= 0:
        raise ValueError(f"{owner}.{name} must be a positive finite number, got {value!r}")
    return float(value)


@dataclass(frozen=True)
class BacksteppingController:
    """A backstepping design: structure (model, law, estimator) and values (gains, schedule).

    ``gains`` default to the paper's (900, 1000, 1000, 1000), preceded by C0 =
    :data:`DEFAULT_C0` with ``integral``. ``model`` defaults to the paper's Eq. 5. See
    the module docstring for ``estimator``; ``delay_samples`` is 0 to
    :data:`MAX_DELAY_SAMPLES` samples of computation delay.
    """

    specimen: SpecimenModel
    gains: tuple[float, ...] | None = None
    schedule: Schedule = Schedule()
    force_feedback: bool = False
    estimator: EstimatorKind = "observer"
    observer_bandwidth_Hz: float = 200.0
    delay_samples: int = 0
    model: DesignModel = DesignModel()
    integral: bool = False
    spool_gain: float = 0.02
    anti_windup: bool = True

    def __post_init__(self) -> None:
        if not isinstance(self.specimen, SpecimenModel):
            raise TypeError(f"specimen: expected a SpecimenModel (backstep.specimen), got"
                            f" {type(self.specimen).__name__}")
        if not isinstance(self.model, DesignModel):
            raise TypeError(f"model: expected a DesignModel, got {type(self.model).__name__}")
        if not isinstance(self.schedule, Schedule):
            raise TypeError(f"schedule: expected a Schedule, got {type(self.schedule).__name__}")
        for name in ("force_feedback", "integral", "anti_windup"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        n = 4 + int(self.integral)
        names = (("C0",) if self.integral else ()) + ("C1", "C2", "C3", "C4")
        gains = self.gains
        if gains is None:
            gains = ((DEFAULT_C0,) if self.integral else ()) + PAPER_GAINS
        try:
            g = tuple(float(c) for c in gains)
        except (TypeError, ValueError):
            raise ValueError(f"gains: expected {n} numbers {', '.join(names)}, got {gains!r}"
                             ) from None
        if len(g) != n or not all(math.isfinite(c) and c > 0 for c in g):
            raise ValueError(f"gains: expected {n} positive numbers {', '.join(names)} (1/s),"
                             f" got {gains}")
        object.__setattr__(self, "gains", g)
        if len(self.schedule.rho0) != n:
            try:
                object.__setattr__(self, "schedule", self.schedule.resized(n))
            except ValueError:
                raise ValueError(f"schedule.rho0: expected {n} entries (one per gain"
                                 f" {', '.join(names)}), got {len(self.schedule.rho0)}") from None
        if self.estimator not in ESTIMATORS:
            raise ValueError(f"estimator: expected one of {', '.join(ESTIMATORS)}, got"
                             f" {self.estimator!r}")
        if self.delay_samples not in range(MAX_DELAY_SAMPLES + 1) or isinstance(
                self.delay_samples, bool):
            raise ValueError(f"delay_samples must be an integer 0..{MAX_DELAY_SAMPLES}, got"
                             f" {self.delay_samples!r}")
        _positive_number("controller", "observer_bandwidth_Hz", self.observer_bandwidth_Hz)
        if not 0 < _positive_number("controller", "spool_gain", self.spool_gain) <= 1:
            raise ValueError(f"controller.spool_gain must be in (0, 1], got {self.spool_gain}")

    @property
    def structure(self) -> ControllerStructure:
        return ControllerStructure(self.specimen, self.model, self.integral, self.force_feedback,
                                   self.estimator, float(self.observer_bandwidth_Hz),
                                   float(self.spool_gain), self.schedule.applies_to,
                                   self.delay_samples, self.anti_windup)

    @property
    def law(self) -> BacksteppingLaw:
        return self.structure.law

    def gain_vector(self) -> np.ndarray:
        return np.asarray(self.gains, dtype=float)

    def schedule_vector(self) -> np.ndarray:
        return schedule_parameters(self.schedule, self.structure.n_gains)

    def parameters(self, rig: Rig) -> np.ndarray:
        """The plant parameters the controller believes: its design model's, from the rig."""
        return self.model.parameters(rig)

    def describe(self) -> str:
        """One line: model, integral, force feedback, estimator."""
        parts = [f"design model {self.model.name}"]
        parts.append("integral action" if self.integral else "no integral action")
        if self.force_feedback:
            parts.append("force feedback")
        parts.append(f"estimator {self.estimator}")
        if self.delay_samples:
            parts.append(f"{self.delay_samples}-sample delay")
        return ", ".join(parts)

    def with_gains(self, gains: tuple[float, ...] | np.ndarray, schedule: Schedule | None = None
                   ) -> BacksteppingController:
        """The same structure with other values."""
        return dataclasses.replace(self, gains=tuple(float(g) for g in gains),
                                   schedule=self.schedule if schedule is None else schedule)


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
    e = yr[0] - y[0]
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
        _positive_number("PIDController", "derivative_filter_Hz", self.derivative_filter_Hz)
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
