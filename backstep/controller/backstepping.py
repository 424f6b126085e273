"""The backstepping controller: its structure (what the graphs are built from) and values."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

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
    EstimatorKind,
    backstepping_gain_names,
    positive_number,
)
from backstep.controller.estimators import (
    KALMAN_ERROR_NAMES,
    KalmanOptions,
    _kalman_state_names,
    kalman_filter,
    kalman_model,
    velocity_observer,
)
from backstep.controller.schedule import Schedule, schedule_parameters
from backstep.fields import boolean, number, section
from backstep.law import BacksteppingLaw, hydraulic_law, scheduled_control
from backstep.models import DesignModel
from backstep.modes import ControlMode
from backstep.rig import Rig
from backstep.specimen import SpecimenModel

__all__ = ["ControllerStructure", "BacksteppingController", "parse_gains", "parse_schedule",
           "mode_gain_names", "measured_output", "Y_STRAIN", "MEASUREMENT_NAMES_WITH_STRAIN"]

#: The measured strain's index in y (after MEASUREMENT_NAMES): a strain design reads it.
Y_STRAIN = len(MEASUREMENT_NAMES)
#: The measurement vector of a design that reads the extensometer.
MEASUREMENT_NAMES_WITH_STRAIN = (*MEASUREMENT_NAMES, "strain")


def mode_gain_names(integral: bool, mode: ControlMode, quasi_static: bool = False
                    ) -> tuple[str, ...]:
    """The gains of a mode's law: C0 (integral) then C1..C_r, r the output's relative degree
    (``quasi_static``: the design model's ``+quasistatic`` chain, r = 2)."""
    drop = mode.chain_drop(quasi_static)
    if drop == 0:
        return backstepping_gain_names(integral)
    r = 4 - drop
    return (("C0",) if integral else ()) + tuple(f"C{i + 1}" for i in range(r))


def measured_output(mode: ControlMode, y: ca.SX, x_plant: ca.SX, area: ca.SX) -> ca.SX:
    """The controlled output's measured value: one place for each mode's channel."""
    if mode.kind == "displacement":
        return x_plant[0]  # the position the law uses (measured or estimated)
    if mode.kind == "force":
        return area * x_plant[2] if mode.force_sensor == "pressure" else y[Y_FORCE]
    return y[Y_STRAIN]


#: The design model's smoothing options a design file may set.
_MODEL_OPTIONS = ("friction_velocity_m_per_s", "orifice_linear_fraction", "spool_sign_width")


def parse_gains(g: dict[str, Any], names: tuple[str, ...], where: str) -> tuple[float, ...]:
    """Gains by name (1/s) in ``names``' order; a ValueError names ``where`` and the gain."""
    unknown = set(g) - set(names)
    if unknown:
        raise ValueError(f"{where}.{sorted(unknown)[0]}: unknown gain; this controller has"
                         f" {', '.join(names)}")
    out = []
    for k in names:
        if k not in g:
            raise ValueError(f"{where}.{k}: missing")
        v = number(f"{where}.{k}", g[k], positive=True)
        if v > MAX_GAIN_PER_S:
            raise ValueError(f"{where}.{k}: expected a gain up to {MAX_GAIN_PER_S:g} 1/s (far"
                             f" beyond what a 5 kHz loop can use), got {v:g}")
        out.append(v)
    return tuple(out)


def parse_schedule(d: dict[str, Any], n: int, where: str) -> Schedule:
    """A schedule from its dict form, sized for ``n`` gains."""
    try:
        s = Schedule.from_dict(d)
    except (ValueError, TypeError) as exc:
        raise ValueError(f"{where}: {exc}") from None
    if s.active and len(s.rho0) != n:
        raise ValueError(f"{where}.rho0: expected {n} entries (one per gain), got {len(s.rho0)}")
    return s.resized(n)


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
    mode: ControlMode = ControlMode()
    position_from_load_cell: bool = False

    @functools.cached_property
    def law(self) -> BacksteppingLaw:
        return hydraulic_law(self.specimen, force_feedback=self.force_feedback, model=self.model,
                             integral=self.integral, mode=self.mode)

    @property
    def n_gains(self) -> int:
        return len(self.gain_names)

    @property
    def gain_names(self) -> tuple[str, ...]:
        return mode_gain_names(self.integral, self.mode, self.model.quasi_static)

    @property
    def n_ref(self) -> int:
        """Entries of yr: the output's reference and its derivatives up to the relative degree."""
        return 5 - self.mode.chain_drop(self.model.quasi_static)

    @property
    def parameter_names(self) -> tuple[str, ...]:
        """The design model's parameters, then the mode's (the strain's gauge length)."""
        return self.model.parameter_names + self.mode.parameter_names

    @property
    def n_measured(self) -> int:
        """Entries of y the step reads: 4, or 5 for strain (y[4], the extensometer)."""
        return self.mode.n_measured

    @property
    def measurement_names(self) -> tuple[str, ...]:
        return MEASUREMENT_NAMES_WITH_STRAIN[:self.n_measured]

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
        """From the first measurement y0 = (position, pressure, spool, force[, strain])."""
        y0 = np.asarray(y0, dtype=float).ravel()
        if y0.shape != (self.n_measured,):
            raise ValueError(f"y0: expected {self.n_measured} measurements"
                             f" ({', '.join(self.measurement_names)}), got {y0.shape}")
        return np.asarray(self.initial_state_function()(y0, np.asarray(yr0, float))).ravel()

    def initial_state_function(self) -> ca.Function:
        """``controller_init(y, yr) -> xc``: the state before the first sample, from the
        first measurement (the C export generates it too)."""
        return _backstepping_init(self)

    def step_function(self, rig: Rig, saturate: bool = True) -> ca.Function:
        """``controller_step(xc, y, v_true, yr, rho, C, p) -> (xc_next, u_cmd, u, v_hat)``.

        ``y`` is the measured (position, pressure, spool, force[, strain]:
        :attr:`n_measured` entries), ``u_cmd`` the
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


def _sensed(st: ControllerStructure, y: ca.SX, p: ca.SX) -> ca.SX:
    """What the estimator reads: y, or with ``position_from_load_cell`` the position the
    load-cell force implies through the design model (x1 = delta + F/k_f, phi(delta) = F by
    Newton): on a stiff specimen the load cell resolves the motion far finer than the
    position transducer (a 2.2 N load-cell step is 0.05 um on 43 MN/m; the 12-bit position
    ADC's is 2.4 um)."""
    if not st.position_from_load_cell:
        return y
    model, spec = st.model, st.specimen
    pm = p[:len(model.parameter_names)]
    d_sym = ca.SX.sym("d")
    phi = ca.Function("phi", [d_sym], [spec.force_expr(d_sym), ca.jacobian(spec.force_expr(d_sym),
                                                                             d_sym)])
    F = y[Y_FORCE]
    d = ca.SX(0.5 * sum(spec.valid_range_m))
    for _ in range(4):
        f, df = phi(d)
        d = d - (f - F) / df
    x1 = d + F / pm[model.parameter_names.index("frame_stiffness_N_per_m")] if model.frame else d
    return ca.vertcat(x1, y[1:])


@functools.lru_cache(maxsize=128)
def _backstepping_init(st: ControllerStructure) -> ca.Function:
    y = ca.SX.sym("y", st.n_measured)
    yr = ca.SX.sym("yr", st.n_ref)
    init = {"x1_hat": y[Y_POSITION], "x2_hat": ca.SX(0), "P_prev": y[Y_PRESSURE], "F_prev": y[Y_FORCE],
            "x3_hat": y[Y_PRESSURE], "x4_hat": y[Y_SPOOL], "dF_hat": ca.SX(0), "dQ_hat": ca.SX(0),
            "xi": ca.SX(0), "u_applied": ca.SX(0)}
    init.update({f"u_hist{i + 1}": ca.SX(0) for i in range(st.delay_samples)})
    return ca.Function("controller_init", [y, yr], [ca.vertcat(*[init[n] for n in st.state_names])],
                       ["y", "yr"], ["xc"])


def _law_and_history(st: ControllerStructure, rig: Rig, saturate: bool, xc: ca.SX,
                     x_plant: ca.SX, y: ca.SX, yr: ca.SX, rho: ca.SX, C: ca.SX, p: ca.SX,
                     nxt: dict[str, ca.SX]) -> tuple[ca.SX, ca.SX]:
    """The law on the estimated plant state, the integral (with anti-windup) and the
    command history; fills ``nxt`` and returns (u_cmd, u applied this period). ``y`` is
    what the sensors read (the law takes the load-cell force and the strain from it)."""
    law = st.law
    u_max = rig.limits.u_max_V
    T = 1.0 / rig.limits.sample_rate_Hz
    ix = {n: i for i, n in enumerate(st.state_names)}
    # The law's own coordinates (with the frame: the specimen's deformation first).
    x_law = law.to_law_state(x_plant, p) if law.to_law_state is not None else x_plant
    x_ctrl = ca.vertcat(xc[ix["xi"]], x_law) if st.integral else x_law
    channels = {"force": y[Y_FORCE], "strain": y[Y_STRAIN] if y.numel() > Y_STRAIN else None}
    w = ca.vertcat(*[channels[n] for n in law.w_names]) if law.n_w else None
    u_cmd = scheduled_control(law, x_ctrl, yr, C, rho, p, w, st.schedule_variant)
    u_sat = ca.fmin(ca.fmax(u_cmd, -u_max), u_max) if saturate else u_cmd
    d = st.delay_samples
    # Computation delay: a FIFO of the last d saturated commands; the oldest is applied.
    u_out = xc[ix[f"u_hist{d}"]] if d else u_sat
    if st.integral:
        area = p[st.parameter_names.index("area_m2")]
        e = measured_output(st.mode, y, x_plant, area) - yr[0]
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
    n_model = len(st.model.parameter_names)  # the mode's parameters (gauge length) follow
    ps = ca.SX.sym("p", n_model)
    dae = {"x": xs, "u": us, "p": ps, "ode": f(xs, us, ps, ca.DM.zeros(len(KALMAN_ERROR_NAMES)))}
    # One RK4 step of the design model: |lambda T| < 0.3 on the paper rig (the oil column
    # at 230 Hz), a local error below 1e-5 of the state's change.
    predict = ca.integrator("kalman_prediction", "rk", dae, 0.0, 1.0 / rig.limits.sample_rate_Hz,
                            {"simplify": True, "number_of_finite_elements": 1})
    x_prev = ca.vertcat(*[xc[ix[n]] for n in names])
    force = 0.5 * (xc[ix["F_prev"]] + y[Y_FORCE]) if options.load_cell else ca.SX(0)
    x_pred = predict(x0=x_prev, u=ca.vertcat(xc[ix["u_applied"]], force), p=p[:n_model])["xf"]
    meas = ca.vertcat(y[Y_POSITION], y[Y_PRESSURE], y[Y_SPOOL])
    innovation = meas - ca.mtimes(ca.DM(kf.C), x_pred)
    x_est = x_pred + ca.mtimes(ca.DM(kf.L), innovation)
    nxt.update({n: x_est[i] for i, n in enumerate(names)})
    if options.load_cell:
        nxt["F_prev"] = y[Y_FORCE]
    x1 = x_est[0] if options.law_position == "estimate" else y[Y_POSITION]
    return ca.vertcat(x1, x_est[1], x_est[2], x_est[3]), x_est[1]


@functools.lru_cache(maxsize=128)
def _backstepping_step(st: ControllerStructure, rig: Rig, saturate: bool) -> ca.Function:
    T = 1.0 / rig.limits.sample_rate_Hz
    names = st.state_names
    ix = {n: i for i, n in enumerate(names)}
    xc, yr, rho, C, p = _step_symbols(st)
    y_in = ca.SX.sym("y", st.n_measured)
    y = _sensed(st, y_in, p)
    v_true = ca.SX.sym("v_true")
    par = {n: p[i] for i, n in enumerate(st.parameter_names)}
    nxt: dict[str, ca.SX] = {}
    if st.estimator == "kalman":
        x_plant, v = _kalman_correction(st, rig, xc, y, p, ix, nxt)
    else:
        # Velocity: kinematic observer on the measured acceleration (trapezoidal hold).
        Ad, Bd, L = velocity_observer(rig, st.observer_bandwidth_Hz)
        M, A = rig.actuator.mass_kg, rig.actuator.area_m2
        acc = 0.5 * ((A * xc[ix["P_prev"]] - xc[ix["F_prev"]]) + (A * y[Y_PRESSURE] - y[Y_FORCE])) / M
        pred = ca.mtimes(ca.DM(Ad), xc[:2]) + ca.DM(Bd) * acc
        est = pred + ca.DM(L) * (y[Y_POSITION] - pred[0])
        v = v_true if st.estimator == "true" else est[1]
        spool = y[Y_SPOOL]
        nxt.update({"x1_hat": est[0], "x2_hat": est[1], "P_prev": y[Y_PRESSURE], "F_prev": y[Y_FORCE]})
        if st.estimator == "spool":
            # First-order valve over the last period, driven by what was applied (ZOH-exact).
            a = ca.exp(-T / par["valve_time_constant_s"])
            x4_pred = a * xc[ix["x4_hat"]] + (1 - a) * par["valve_gain_per_V"] \
                * xc[ix["u_applied"]]
            spool = x4_pred + st.spool_gain * (y[Y_SPOOL] - x4_pred)
            nxt["x4_hat"] = spool
        x_plant = ca.vertcat(y[Y_POSITION], v, y[Y_PRESSURE], spool)
    u_cmd, u_out = _law_and_history(st, rig, saturate, xc, x_plant, y, yr, rho, C, p, nxt)
    xc_next = ca.vertcat(*[nxt[n] for n in names])
    return ca.Function(
        "controller_step",
        [xc, y_in, v_true, yr, rho, C, p],
        [xc_next, u_cmd, u_out, v],
        ["xc", "y", "v_true", "yr", "rho", "C", "p"],
        ["xc_next", "u_cmd", "u", "v_hat"],
    )


@functools.lru_cache(maxsize=128)
def _full_state_step(st: ControllerStructure, rig: Rig, saturate: bool) -> ca.Function:
    xc, yr, rho, C, p = _step_symbols(st)
    x = ca.SX.sym("x", 4)
    # The design model's sensors stand in for the load cell and the extensometer.
    n_model = len(st.model.parameter_names)
    force = st.model.piston_force(st.specimen, p[:n_model])(x[0])
    y = [x[0], x[2], x[3], force]
    if st.n_measured > Y_STRAIN:
        gauge = p[st.parameter_names.index("extensometer_gauge_length_m")]
        y.append(st.model.specimen_deformation(x[0], p[:n_model], st.specimen) / gauge)
    nxt: dict[str, ca.SX] = {"x1_hat": x[0], "x2_hat": x[1], "P_prev": x[2], "F_prev": force,
                             "x3_hat": x[2], "x4_hat": x[3], "dF_hat": ca.SX(0),
                             "dQ_hat": ca.SX(0)}
    u_cmd, u_out = _law_and_history(st, rig, saturate, xc, x, ca.vertcat(*y), yr, rho, C, p,
                                    nxt)
    xc_next = ca.vertcat(*[nxt[n] for n in st.state_names])
    return ca.Function("controller_full_state_step", [xc, x, yr, rho, C, p],
                       [xc_next, u_cmd, u_out], ["xc", "x", "yr", "rho", "C", "p"],
                       ["xc_next", "u_cmd", "u"])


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
    kalman: KalmanOptions = KalmanOptions()
    mode: ControlMode = ControlMode()
    position_from_load_cell: bool = False

    def __post_init__(self) -> None:
        if not isinstance(self.specimen, SpecimenModel):
            raise TypeError(f"specimen: expected a SpecimenModel (backstep.specimen), got"
                            f" {type(self.specimen).__name__}")
        if not isinstance(self.model, DesignModel):
            raise TypeError(f"model: expected a DesignModel, got {type(self.model).__name__}")
        if not isinstance(self.kalman, KalmanOptions):
            raise TypeError(f"kalman: expected KalmanOptions, got {type(self.kalman).__name__}")
        if not isinstance(self.schedule, Schedule):
            raise TypeError(f"schedule: expected a Schedule, got {type(self.schedule).__name__}")
        if not isinstance(self.mode, ControlMode):
            raise TypeError(f"mode: expected a ControlMode, got {type(self.mode).__name__}")
        for name in ("force_feedback", "integral", "anti_windup", "position_from_load_cell"):
            if not isinstance(getattr(self, name), bool):
                raise TypeError(f"{name}: expected True or False, got {getattr(self, name)!r}")
        names = mode_gain_names(self.integral, self.mode, self.model.quasi_static)
        n = len(names)
        gains = self.gains
        if gains is None:
            gains = ((DEFAULT_C0,) if self.integral else ()) + PAPER_GAINS[:n - self.integral]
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
        positive_number("controller", "observer_bandwidth_Hz", self.observer_bandwidth_Hz)
        if not 0 < positive_number("controller", "spool_gain", self.spool_gain) <= 1:
            raise ValueError(f"controller.spool_gain must be in (0, 1], got {self.spool_gain}")

    @property
    def structure(self) -> ControllerStructure:
        return ControllerStructure(self.specimen, self.model, self.integral, self.force_feedback,
                                   self.estimator, float(self.observer_bandwidth_Hz),
                                   float(self.spool_gain), self.schedule.applies_to,
                                   self.delay_samples, self.anti_windup, self.kalman, self.mode,
                                   self.position_from_load_cell)

    @property
    def law(self) -> BacksteppingLaw:
        return self.structure.law

    def gain_vector(self) -> np.ndarray:
        return np.asarray(self.gains, dtype=float)

    def schedule_vector(self) -> np.ndarray:
        return schedule_parameters(self.schedule, self.structure.n_gains)

    def parameters(self, rig: Rig) -> np.ndarray:
        """The plant parameters the controller believes: its design model's and its mode's
        (:attr:`ControllerStructure.parameter_names`), from the rig."""
        return rig.values(self.structure.parameter_names)

    def to_dict(self) -> dict[str, Any]:
        """The controller as the design file and the export manifest hold it (SI, 1/s).

        The Kalman options appear only where they differ from the defaults (so a design
        file written before they could be set reads and hashes the same).
        """
        m = self.model
        d: dict[str, Any] = {
            "design_model": m.name,
            "design_model_options": {k: getattr(m, k) for k in _MODEL_OPTIONS
                                     + (("null_opening",) if m.null_flow else ())},
            "integral": self.integral,
            "force_feedback": self.force_feedback,
            "estimator": self.estimator,
            "observer_bandwidth_Hz": self.observer_bandwidth_Hz,
            "spool_gain": self.spool_gain,
            "anti_windup": self.anti_windup,
            "delay_samples": self.delay_samples,
            "gains": dict(zip(self.structure.gain_names, self.gain_vector().tolist(), strict=True)),
            "schedule": self.schedule.to_dict(),
            "parameter_names": list(self.structure.parameter_names),
        }
        if self.kalman != KalmanOptions():
            d["kalman"] = self.kalman.to_dict()
        if self.mode != ControlMode():
            # Only beside displacement control: earlier design files read and hash the same.
            d["mode"] = self.mode.name
        if self.position_from_load_cell:
            d["position_from_load_cell"] = True
        return d

    @classmethod
    def from_dict(cls, c: dict[str, Any], specimen: SpecimenModel,
                  where: str = "controller") -> BacksteppingController:
        """The inverse of :meth:`to_dict`; a ValueError names ``where.field``."""
        if not isinstance(c, dict):
            raise ValueError(f"{where}: expected an object")
        try:
            model = DesignModel.parse(str(c.get("design_model", "paper")))
        except ValueError as exc:
            raise ValueError(f"{where}.design_model: {exc}") from None
        opts = c.get("design_model_options", {})
        if not isinstance(opts, dict):
            raise ValueError(f"{where}.design_model_options: expected an object")
        for k, v in opts.items():
            if k not in _MODEL_OPTIONS + (("null_opening",) if model.null_flow else ()):
                raise ValueError(f"{where}.design_model_options.{k}: unknown; allowed:"
                                 f" {', '.join(_MODEL_OPTIONS)}")
            value: Any = number(f"{where}.design_model_options.{k}", v, positive=True)
            model = dataclasses.replace(model, **{k: value})
        integral = boolean(f"{where}.integral", c.get("integral", False))
        estimator = c.get("estimator", "observer")
        if estimator not in ESTIMATORS:
            raise ValueError(f"{where}.estimator: expected one of {', '.join(ESTIMATORS)}, got"
                             f" {estimator!r}")
        delay = c.get("delay_samples", 0)
        if delay not in range(MAX_DELAY_SAMPLES + 1) or isinstance(delay, bool):
            raise ValueError(f"{where}.delay_samples: expected an integer"
                             f" 0..{MAX_DELAY_SAMPLES}, got {delay!r}")
        try:
            mode = ControlMode.parse(str(c.get("mode", "displacement")))
        except ValueError as exc:
            raise ValueError(f"{where}.mode: {exc}") from None
        names = mode_gain_names(integral, mode, model.quasi_static)
        gains = parse_gains(section(c, "gains", f"{where}."), names, f"{where}.gains")
        schedule = parse_schedule(section(c, "schedule", f"{where}."), len(names),
                                  f"{where}.schedule")
        spool_gain = number(f"{where}.spool_gain", c.get("spool_gain", 0.02), positive=True)
        if spool_gain > 1:
            raise ValueError(f"{where}.spool_gain: expected a value in (0, 1], got {spool_gain}")
        kalman = KalmanOptions.from_dict(c["kalman"], f"{where}.kalman") if "kalman" in c \
            else KalmanOptions()
        return cls(
            specimen, gains, schedule,
            force_feedback=boolean(f"{where}.force_feedback", c.get("force_feedback", False)),
            estimator=estimator,
            observer_bandwidth_Hz=number(f"{where}.observer_bandwidth_Hz",
                                         c.get("observer_bandwidth_Hz", 200.0), positive=True),
            delay_samples=int(delay), model=model, integral=integral, spool_gain=spool_gain,
            anti_windup=boolean(f"{where}.anti_windup", c.get("anti_windup", True)),
            kalman=kalman, mode=mode,
            position_from_load_cell=boolean(f"{where}.position_from_load_cell",
                                            c.get("position_from_load_cell", False)))

    def describe(self) -> str:
        """One line: mode, model, integral, force feedback, estimator."""
        parts = [] if self.mode == ControlMode() else [self.mode.describe()]
        parts.append(f"design model {self.model.name}")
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
