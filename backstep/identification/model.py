"""The models identified from a log, as named CasADi Functions (structure apart from values).

* ``physical``: the load-pressure validation plant's hydraulics and mechanics
  (:func:`backstep.validation.validation_plant`, variant ``load-pressure``) with the
  *measured* force as an input instead of a specimen model: states (x1 position m, x2
  velocity m/s, P_L Pa, x_v spool, x_v' 1/s), inputs u (V, held over each sample) and F (N,
  linear between samples)::

      M x2'   = A P_L - b x2 - F - F_c tanh(x2 / 1e-3)
      P_L'    = 4 beta_e / V_t (K'(1 + a/2 sgn z) z sqrt((P_s - sgn(z) P_L)/P_s) - A x2 - C_L P_L)
      x_v''   = w_n^2 (K u - x_v) - 2 zeta w_n x_v'          z = x_v + x_0

  with the validation plant's smoothing (sgn as tanh over 0.5 % of the stroke, the root
  linear within 1 % of P_s). Measured: x1, P_L, x_v. The null bias x_0 and the flow-gain
  asymmetry a are zero in the load-pressure plant and are part of every real servovalve
  (and of the two-chamber validation plant): without them a log of that plant could not
  be fitted at all (IPOPT failed after 122 iterations; with them the fit reaches the
  sensor noise). The asymmetry is written to the rig file (``valve.flow_gain_asymmetry``,
  used by the load-pressure validation plant); the null bias has no field there.
* ``hydraulic``: the same pressure and valve equations with the velocity as an input (the
  derivative of the filtered position): what is left without a load cell. Measured: P_L, x_v.

Both take the same parameter vector (:data:`PARAMETERS`, SI) and the total volume V_t as a
constant: beta_e and V_t enter only as beta_e/V_t and never separate.

Examples
--------
>>> m = physical_model()
>>> m.rhs.name(), m.state_names[2], m.output_names
('physical_model', 'pressure', ('position', 'pressure', 'spool'))
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import casadi as ca
import numpy as np

from backstep.plant import plant_rhs
from backstep.rig import RIG_PARAMETERS, Rig

__all__ = ["ParameterSpec", "PARAMETERS", "IDENTIFIED_NAMES", "IdentificationModel",
           "physical_model", "hydraulic_model", "design_model", "model_by_name",
           "interval_functions", "step_function", "decode_parameters", "parameter_start",
           "parameter_bounds", "spec_of", "rig_value", "rig_parameters"]

Scaling = Literal["log", "linear", "offset"]
ModelName = Literal["physical", "hydraulic", "design"]

#: tanh widths and the orifice's linear zone: the validation plant's (same structure).
FRICTION_VELOCITY_m_per_s = 1.0e-3
SPOOL_SIGN_WIDTH = 5.0e-3
ORIFICE_LINEAR_FRACTION = 0.01


@dataclass(frozen=True)
class ParameterSpec:
    """An identified parameter and its scaling in the NLP.

    ``log``: p = p_ref exp(theta), theta in [ln 0.2, ln 5] (a factor 5 either side of the
    start); ``linear``: p = p_ref theta, theta in [0, 20], for values that may be zero, with
    p_ref at least ``scale_si`` (a typical magnitude when the start is ~0); ``offset``:
    p = scale_si theta, theta in [-20, 20], for values either side of zero (their errors are
    judged against ``scale_si``). Names of :data:`backstep.rig.RIG_PARAMETERS` take their
    unit and meaning from it; the others (``in_rig`` False) have no field in a rig file.
    """

    name: str
    scaling: Scaling
    scale_si: float
    unit: str = ""
    meaning: str = ""

    def __post_init__(self) -> None:
        if self.name in RIG_PARAMETERS and not self.unit:
            object.__setattr__(self, "unit", RIG_PARAMETERS[self.name][2])
            object.__setattr__(self, "meaning", RIG_PARAMETERS[self.name][3])

    @property
    def in_rig(self) -> bool:
        return self.name in RIG_PARAMETERS


PARAMETERS: tuple[ParameterSpec, ...] = (
    ParameterSpec("mass_kg", "log", 1e-3),
    ParameterSpec("damping_N_s_per_m", "linear", 100.0),
    ParameterSpec("area_m2", "log", 1e-8),
    ParameterSpec("bulk_modulus_Pa", "log", 1e6),
    ParameterSpec("flow_gain_m3_per_s", "log", 1e-9),
    ParameterSpec("valve_gain_per_V", "log", 1e-6),
    ParameterSpec("valve_natural_frequency_Hz", "log", 1.0),
    ParameterSpec("valve_damping_ratio", "log", 1e-3),
    ParameterSpec("supply_pressure_Pa", "log", 1e4),
    ParameterSpec("leakage_m3_per_s_Pa", "linear", 1e-13),
    ParameterSpec("coulomb_friction_N", "linear", 1.0),
    ParameterSpec("spool_null_bias", "offset", 1e-3, "1",
                  "null bias: the opening the metering edges see at a zero spool reading"),
    ParameterSpec("flow_gain_asymmetry", "offset", 1e-2, "1",
                  "flow-gain asymmetry a: extending edges pass K'(1 + a/2), retracting K'(1 - a/2)"),
)
IDENTIFIED_NAMES: tuple[str, ...] = tuple(p.name for p in PARAMETERS)
N_PARAMETERS = len(PARAMETERS)
LOG_BOUNDS = (math.log(0.2), math.log(5.0))
LINEAR_BOUNDS = (0.0, 20.0)
OFFSET_BOUNDS = (-20.0, 20.0)


def spec_of(name: str) -> ParameterSpec:
    """The :class:`ParameterSpec` of an identified parameter."""
    for s in PARAMETERS:
        if s.name == name:
            return s
    raise ValueError(f"no identified parameter {name!r}; known: {', '.join(IDENTIFIED_NAMES)}")


def rig_value(rig: Rig, name: str) -> float | None:
    """The rig's value of an identified parameter (None where the rig has no such field)."""
    return rig.value(name) if name in RIG_PARAMETERS else None


def _unpack(p: ca.SX) -> dict[str, ca.SX]:
    return {name: p[i] for i, name in enumerate(IDENTIFIED_NAMES)}


def _hydraulics(PL: ca.SX, xv: ca.SX, vv: ca.SX, x2: ca.SX, u: ca.SX, q: dict[str, ca.SX],
                Vt: ca.SX) -> tuple[ca.SX, ca.SX]:
    """(P_L', x_v'') of the validation plant's pressure and valve equations, with a null
    bias and a flow-gain asymmetry (zero in the load-pressure plant; a real valve has both)."""
    Ps = q["supply_pressure_Pa"]
    wn = 2 * math.pi * q["valve_natural_frequency_Hz"]
    z = xv + q["spool_null_bias"]  # the opening the metering edges see
    sign = ca.tanh(z / SPOOL_SIGN_WIDTH)
    dp = Ps - sign * PL
    dp_abs = ca.sqrt(dp**2 + (ORIFICE_LINEAR_FRACTION * Ps) ** 2)
    gain = q["flow_gain_m3_per_s"] * (1 + 0.5 * q["flow_gain_asymmetry"] * sign)
    flow = gain * z * dp / ca.sqrt(dp_abs * Ps)
    PLdot = 4 * q["bulk_modulus_Pa"] / Vt * (flow - q["area_m2"] * x2
                                              - q["leakage_m3_per_s_Pa"] * PL)
    vvdot = wn**2 * (q["valve_gain_per_V"] * u - xv) - 2 * q["valve_damping_ratio"] * wn * vv
    return PLdot, vvdot


@dataclass(frozen=True, eq=False)
class IdentificationModel:
    """A model to fit: ``rhs`` (x, u, w, p, Vt) -> xdot, ``w`` the measured exogenous input.

    ``outputs`` are the indices of the measured states, named ``output_names`` (signals of
    the log); ``uses`` the parameters that enter. Built once per process (cached).
    """

    name: ModelName
    rhs: ca.Function
    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    outputs: tuple[int, ...]
    output_names: tuple[str, ...]
    exogenous: Literal["force", "velocity"]
    uses: tuple[str, ...]

    @property
    def n_states(self) -> int:
        return len(self.state_names)

    @property
    def n_outputs(self) -> int:
        return len(self.outputs)


@functools.lru_cache(maxsize=1)
def physical_model() -> IdentificationModel:
    """The physical model (5 states; force measured). See the module docstring."""
    x = ca.SX.sym("x", 5)
    u = ca.SX.sym("u")
    F = ca.SX.sym("F")
    p = ca.SX.sym("p", N_PARAMETERS)
    Vt = ca.SX.sym("Vt")
    q = _unpack(p)
    x1, x2, PL, xv, vv = (x[i] for i in range(5))
    friction = q["coulomb_friction_N"] * ca.tanh(x2 / FRICTION_VELOCITY_m_per_s)
    acc = (q["area_m2"] * PL - q["damping_N_s_per_m"] * x2 - F - friction) / q["mass_kg"]
    PLdot, vvdot = _hydraulics(PL, xv, vv, x2, u, q, Vt)
    xdot = ca.vertcat(x2, acc, PLdot, vv, vvdot)
    rhs = ca.Function("physical_model", [x, u, F, p, Vt], [xdot], ["x", "u", "w", "p", "Vt"],
                      ["xdot"])
    return IdentificationModel("physical", rhs,
                               ("position", "velocity", "pressure", "spool", "spool_velocity"),
                               ("m", "m/s", "Pa", "1", "1/s"), (0, 2, 3),
                               ("position", "pressure", "spool"), "force", IDENTIFIED_NAMES)


@functools.lru_cache(maxsize=1)
def hydraulic_model() -> IdentificationModel:
    """Pressure and valve only, velocity as input (no load cell). See the module docstring."""
    x = ca.SX.sym("x", 3)
    u = ca.SX.sym("u")
    v = ca.SX.sym("v")
    p = ca.SX.sym("p", N_PARAMETERS)
    Vt = ca.SX.sym("Vt")
    PLdot, vvdot = _hydraulics(x[0], x[1], x[2], v, u, _unpack(p), Vt)
    rhs = ca.Function("hydraulic_model", [x, u, v, p, Vt], [ca.vertcat(PLdot, x[2], vvdot)],
                      ["x", "u", "w", "p", "Vt"], ["xdot"])
    uses = tuple(n for n in IDENTIFIED_NAMES
                 if n not in ("mass_kg", "damping_N_s_per_m", "coulomb_friction_N"))
    return IdentificationModel("hydraulic", rhs, ("pressure", "spool", "spool_velocity"),
                               ("Pa", "1", "1/s"), (0, 1), ("pressure", "spool"), "velocity", uses)


@functools.lru_cache(maxsize=1)
def design_model() -> IdentificationModel:
    """The 4th-order design model (Eq. 5) with the measured force in place of phi(x1).

    Its parameters are those of the physical model reduced as ``paper_rig()`` does: the
    valve's time constant tau = 2 zeta / w_n, no orifice, leakage or friction; the Eq. 5
    right-hand side itself comes from :func:`backstep.plant.plant_rhs`.
    """
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    F = ca.SX.sym("F")
    p = ca.SX.sym("p", N_PARAMETERS)
    Vt = ca.SX.sym("Vt")
    q = _unpack(p)
    tau = 2 * q["valve_damping_ratio"] / (2 * math.pi * q["valve_natural_frequency_Hz"])
    p8 = ca.vertcat(q["mass_kg"], q["damping_N_s_per_m"], q["area_m2"], Vt, q["bulk_modulus_Pa"],
                    q["flow_gain_m3_per_s"], tau, q["valve_gain_per_V"])
    xdot = plant_rhs(x, u, p8, lambda _x1: F)
    rhs = ca.Function("design_model", [x, u, F, p, Vt], [xdot], ["x", "u", "w", "p", "Vt"],
                      ["xdot"])
    uses = tuple(n for n in IDENTIFIED_NAMES if n not in (
        "supply_pressure_Pa", "leakage_m3_per_s_Pa", "coulomb_friction_N", "spool_null_bias",
        "flow_gain_asymmetry"))
    return IdentificationModel("design", rhs, ("position", "velocity", "pressure", "spool"),
                               ("m", "m/s", "Pa", "1"), (0, 2, 3),
                               ("position", "pressure", "spool"), "force", uses)


def model_by_name(name: ModelName) -> IdentificationModel:
    """One of the three models by name."""
    models = {"physical": physical_model, "hydraulic": hydraulic_model, "design": design_model}
    if name not in models:
        raise ValueError(f"model must be one of {sorted(models)}, got {name!r}")
    return models[name]()


def decode_parameters(theta: ca.SX | np.ndarray, p_ref: ca.SX | np.ndarray) -> ca.SX | np.ndarray:
    """Physical parameters (SI) from the scaled NLP variables ``theta`` (see ParameterSpec)."""
    numeric = isinstance(theta, np.ndarray)
    exp = np.exp if numeric else ca.exp
    parts = [p_ref[i] * (exp(theta[i]) if s.scaling == "log" else theta[i])
             for i, s in enumerate(PARAMETERS)]
    return np.array(parts, dtype=float) if numeric else ca.vertcat(*parts)


def parameter_bounds() -> tuple[np.ndarray, np.ndarray]:
    """(lower, upper) bounds of theta (see ParameterSpec)."""
    bounds = {"log": LOG_BOUNDS, "linear": LINEAR_BOUNDS, "offset": OFFSET_BOUNDS}
    lb = np.array([bounds[s.scaling][0] for s in PARAMETERS])
    ub = np.array([bounds[s.scaling][1] for s in PARAMETERS])
    return lb, ub


def parameter_start(values: dict[str, float], typical: dict[str, float | None] | None = None
                    ) -> tuple[np.ndarray, np.ndarray]:
    """(p_ref, theta0) for start values in SI: log parameters start at theta = 0, linear
    ones at start / p_ref with p_ref = max(start, typical value, scale) (the bound
    theta <= 20 then allows 20 times the larger of the start and e.g. the rig's value),
    offsets at start / scale."""
    typical = typical or {}
    p_ref = np.empty(N_PARAMETERS)
    theta0 = np.empty(N_PARAMETERS)
    for i, s in enumerate(PARAMETERS):
        v = float(values[s.name])
        if s.scaling == "log":
            if not v > 0:
                raise ValueError(f"start value of {s.name} must be positive, got {v:g}")
            p_ref[i], theta0[i] = v, 0.0
        elif s.scaling == "linear":
            p_ref[i] = max(abs(v), abs(typical.get(s.name) or 0.0), s.scale_si)
            theta0[i] = max(v, 0.0) / p_ref[i]
        else:
            p_ref[i] = s.scale_si
            theta0[i] = v / s.scale_si
    return p_ref, theta0


def step_function(model: IdentificationModel, h: float, substeps: int = 1) -> ca.Function:
    """``Function`` (x, u, w0, w1, p, Vt) -> x after one sample of ``h`` s (RK4).

    u is held; w goes linearly from w0 to w1 over the sample (a measured, continuous input).
    """
    return _step_function(model.name, float(h), int(substeps))


@functools.lru_cache(maxsize=16)
def _step_function(name: ModelName, h: float, substeps: int) -> ca.Function:
    model = model_by_name(name)
    f = model.rhs
    x = ca.SX.sym("x", model.n_states)
    u = ca.SX.sym("u")
    w0 = ca.SX.sym("w0")
    w1 = ca.SX.sym("w1")
    p = ca.SX.sym("p", N_PARAMETERS)
    Vt = ca.SX.sym("Vt")
    dt = h / substeps
    xk = x
    for j in range(substeps):
        a, mid, b = (w0 + (w1 - w0) * (j + s) / substeps for s in (0.0, 0.5, 1.0))
        k1 = f(xk, u, a, p, Vt)
        k2 = f(xk + dt / 2 * k1, u, mid, p, Vt)
        k3 = f(xk + dt / 2 * k2, u, mid, p, Vt)
        k4 = f(xk + dt * k3, u, b, p, Vt)
        xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function(f"{name}_step", [x, u, w0, w1, p, Vt], [xk],
                       ["x", "u", "w0", "w1", "p", "Vt"], ["x_next"])


@dataclass(frozen=True, eq=False)
class IntervalFunctions:
    """Per-interval pieces of the multiple-shooting NLP (each an SX Function).

    Inputs of every piece: ``z = (theta, x_scaled)`` (the interval's decision variables),
    ``u`` (m), ``w`` (m + 1), ``y`` (n_y m, sample-major), ``wt`` (n_y: 1/sigma, 0 for a
    signal not fitted), ``p_ref``, ``x_scale``, ``Vt``. Outputs: ``value`` (cost, x_end
    scaled), ``gradient`` (d cost/dz), ``jacobian`` (d x_end/dz, dense), ``gauss_newton``
    (J_r' J_r of the weighted residuals, dense), ``predict`` (the predicted outputs, SI).
    """

    value: ca.Function
    gradient: ca.Function
    jacobian: ca.Function
    gauss_newton: ca.Function
    predict: ca.Function
    n_z: int
    samples: int


def interval_functions(model: IdentificationModel, samples: int, h: float) -> IntervalFunctions:
    """The pieces for intervals of ``samples`` samples of ``h`` s (cached per structure)."""
    return _interval_functions(model.name, int(samples), float(h))


@functools.lru_cache(maxsize=16)
def _interval_functions(name: ModelName, m: int, h: float) -> IntervalFunctions:
    model = model_by_name(name)
    nx, ny = model.n_states, model.n_outputs
    step = step_function(model, h)
    theta = ca.SX.sym("theta", N_PARAMETERS)
    xs = ca.SX.sym("xs", nx)
    u = ca.SX.sym("u", m)
    w = ca.SX.sym("w", m + 1)
    y = ca.SX.sym("y", ny * m)
    wt = ca.SX.sym("wt", ny)
    p_ref = ca.SX.sym("p_ref", N_PARAMETERS)
    x_scale = ca.SX.sym("x_scale", nx)
    Vt = ca.SX.sym("Vt")
    p = decode_parameters(theta, p_ref)
    x = xs * x_scale
    predicted = []
    for k in range(m):
        predicted.append(ca.vertcat(*[x[i] for i in model.outputs]))
        x = step(x, u[k], w[k], w[k + 1], p, Vt)
    yhat = ca.vertcat(*predicted)
    r = (yhat - y) * ca.repmat(wt, m, 1)
    cost = 0.5 * ca.sumsqr(r)
    x_end = x / x_scale
    z = ca.vertcat(theta, xs)
    ins = [z, u, w, y, wt, p_ref, x_scale, Vt]
    names = ["z", "u", "w", "y", "wt", "p_ref", "x_scale", "Vt"]
    Jr = ca.jacobian(r, z)

    def fn(label: str, outs: list[ca.SX], out_names: list[str]) -> ca.Function:
        return ca.Function(f"{name}_{label}_{m}", ins, outs, names, out_names)

    return IntervalFunctions(
        value=fn("value", [cost, x_end], ["cost", "x_end"]),
        gradient=fn("gradient", [ca.densify(ca.gradient(cost, z))], ["grad"]),
        jacobian=fn("jacobian", [ca.densify(ca.jacobian(x_end, z))], ["jac"]),
        gauss_newton=fn("gauss_newton", [ca.densify(ca.mtimes(Jr.T, Jr))], ["gn"]),
        predict=fn("predict", [yhat], ["yhat"]),
        n_z=N_PARAMETERS + nx,
        samples=m,
    )


def rig_parameters(rig: Rig) -> dict[str, float | None]:
    """The identified parameters as the rig gives them (None where unknown or no field)."""
    return {name: rig_value(rig, name) for name in IDENTIFIED_NAMES}
