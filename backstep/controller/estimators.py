"""State estimators the backstepping controller can run: observer, spool model, Kalman filter."""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep.models import DesignModel
from backstep.plant import measurement_quantisation, sensor_noise_sigma
from backstep.rig import Rig
from backstep.specimen import SpecimenModel

__all__ = ["velocity_observer", "KalmanOptions", "KalmanForce", "KalmanFilter", "kalman_filter",
           "kalman_model", "kalman_budget", "KALMAN_ERROR_NAMES", "KALMAN_MEASURED_STATES"]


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
    import scipy.linalg  # here, not at import: the CLI's start-up (issue 21)
    import scipy.signal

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

    def to_dict(self) -> dict[str, Any]:
        """The options as a design file holds them."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: Any, where: str = "kalman") -> KalmanOptions:
        """Options from :meth:`to_dict`'s form; a ValueError names ``where`` and the field."""
        if not isinstance(data, dict):
            raise ValueError(f"{where}: expected an object with fields"
                             f" {', '.join(f.name for f in dataclasses.fields(cls))}")
        names = {f.name for f in dataclasses.fields(cls)}
        for k in data:
            if k not in names:
                raise ValueError(f"{where}.{k}: unknown; allowed: {', '.join(sorted(names))}")
        try:
            return cls(**data)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None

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

    piston_force = model.piston_force(specimen, p)  # with the frame in series if modelled

    def phi(x1: ca.SX) -> ca.SX:
        base = u[1] if options.load_cell else piston_force(x1)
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
    import scipy.linalg  # here, not at import: the CLI's start-up (issue 21)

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
