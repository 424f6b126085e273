"""From a log to an identified rig: check, cheap start, multiple shooting, errors, held-out fit.

:func:`identify` runs the whole chain on an :class:`~backstep.identification.log.ExperimentLog`
and returns an :class:`IdentificationResult`; :meth:`IdentificationResult.rig` turns it into a
:class:`~backstep.rig.Rig` with every identified value, its standard error and a note for
every parameter saying where it came from or why it could not be identified.

What is identifiable from which log (see ``docs/identification.md``):

* position, pressure, spool, force and command: M, b, A, beta_e (for the rig's V_t), K', K,
  the valve's natural frequency and damping, P_s, C_L and F_c;
* without the force (no load cell): only the hydraulic side, and only as ratios to the
  area (K'/A, C_L/A, beta_e A / V_t); M, b and F_c not at all;
* without the spool signal: the valve's scale K and K' only as the product K K';
* a log without the dither band, velocity reversals or a sizeable load pressure with the
  spool moving both ways: not the valve dynamics, F_c or P_s respectively.

Examples
--------
>>> from backstep.excitation import ExcitationOptions, design_experiment, run_experiment
>>> from backstep.rig import paper_rig
>>> rig = paper_rig()
>>> truth = rig.with_parameters(bulk_modulus_Pa=0.8e9, flow_gain_m3_per_s=9.0e-4)
>>> exp = design_experiment(rig, ExcitationOptions(duration_s=0.5))
>>> log = run_experiment(exp, rig=truth, plant="load-pressure")
>>> res = identify(log, rig)
>>> abs(res.value("bulk_modulus_Pa") / 0.8e9 - 1) < 0.03
True
>>> res.rig(rig).standard_errors["flow_gain_m3_per_s"] < 1e-5
True
"""

from __future__ import annotations

import dataclasses
import functools
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep.errors import SolverFailed
from backstep.identification.equation_error import (
    EquationErrorEstimate,
    equation_error,
    simulated_valve,
    smoothed,
)
from backstep.identification.log import ExperimentLog, LogCheck, LogDefect, check_log
from backstep.identification.model import (
    IDENTIFIED_NAMES,
    N_PARAMETERS,
    PARAMETERS,
    IdentificationModel,
    ModelName,
    design_model,
    hydraulic_model,
    model_by_name,
    parameter_start,
    physical_model,
    rig_value,
    spec_of,
    step_function,
)
from backstep.identification.shooting import (
    ShootingData,
    ShootingFit,
    relative_errors,
    shooting_problem,
    solve,
    start_cost,
)
from backstep.plant import measurement_quantisation, sensor_noise_sigma
from backstep.rig import Rig

__all__ = ["IdentificationOptions", "ParameterEstimate", "SignalFit", "HeldOut",
           "IdentificationResult", "identify", "noise_levels", "EFFECTIVE_PARAMETERS",
           "residual_colour", "structure_inflation"]

Status = Literal["identified", "fixed", "not identified"]
_SIGNALS = ("position", "pressure", "spool")
#: Corner of the filter that gives the velocity input of the hydraulic model (no load
#: cell): above the dither band; 400, 700, 1000 and 1500 Hz gave the same values within
#: 0.1 %, 700 Hz the lowest cost.
VELOCITY_CORNER_Hz = 700.0
#: Equation-error starts beyond this factor of the rig's value are not trusted.
PLAUSIBLE_FACTOR = 3.0
_UNITS = {"position": "m", "pressure": "Pa", "spool": "1"}
#: Parameters that are effective values of the identified model rather than physical
#: constants: on a rig whose structure the model does not share (two chambers, four
#: metering edges with a null opening and tank pressure, Stribeck friction) they absorb
#: what it lacks (measured on the two-chamber plant: P_s +18..+21 %, C_L x2.7..x3.6, F_c
#: +9..+17 %, while M..zeta stay within 1 %). Their stated sigma is inflated by the
#: structure-mismatch diagnostics (:func:`structure_inflation`).
EFFECTIVE_PARAMETERS = ("supply_pressure_Pa", "leakage_m3_per_s_Pa", "coulomb_friction_N",
                        "spool_null_bias", "flow_gain_asymmetry")
#: Lags (s) over which residual colour is summed.
WHITENESS_LAG_s = 0.02
#: The window-to-window spread uses windows at least this long (a log's minimum), solved to
#: this IPOPT tolerance.
MIN_SPREAD_WINDOW_s = 0.25
WINDOW_TOLERANCE = 1e-5


@dataclass(frozen=True)
class IdentificationOptions:
    """How to identify.

    ``interval_s``: multiple-shooting interval (2 ms); ``holdout_fraction``: the final part
    of the log kept out of the fit and used to judge it; ``max_fit_s``: at most this much
    log is fitted (bounds the NLP: 5 states per interval); ``max_iter``/``max_wall_s``:
    IPOPT's bounds; ``tolerance``: IPOPT's tol; ``max_relative_error``: a parameter whose
    standard error exceeds this fraction of its value is reported as not identified;
    ``prediction_window_s``: the held-out part is simulated in windows of this length, each
    from the state the fit estimates there; ``partial``: a log lacking some excitation
    (see :func:`~backstep.identification.log.check_log`) keeps the rig's values for the
    parameters it cannot show instead of being refused; ``spread_windows``: the fitted part
    is also fitted in this many windows, and the window-to-window spread of the effective
    parameters (:data:`EFFECTIVE_PARAMETERS`) beyond their own standard errors inflates
    their stated 1-sigma, as does residual colour (0: neither).
    """

    interval_s: float = 2.0e-3
    holdout_fraction: float = 0.2
    max_fit_s: float = 4.0
    max_iter: int = 100
    max_wall_s: float = 120.0
    tolerance: float = 1e-8
    max_relative_error: float = 0.1
    prediction_window_s: float = 0.02
    partial: bool = False
    spread_windows: int = 4

    def __post_init__(self) -> None:
        checks = {
            "interval_s": 0 < self.interval_s <= 0.05,
            "holdout_fraction": 0 < self.holdout_fraction < 0.5,
            "max_fit_s": 0.1 <= self.max_fit_s <= 20.0,
            "max_iter": isinstance(self.max_iter, int) and 1 <= self.max_iter <= 10_000,
            "max_wall_s": 0 < self.max_wall_s <= 3600,
            "tolerance": 0 < self.tolerance < 1,
            "max_relative_error": 0 < self.max_relative_error <= 1,
            "prediction_window_s": 0 < self.prediction_window_s <= 1.0,
            "spread_windows": isinstance(self.spread_windows, int)
            and not isinstance(self.spread_windows, bool)
            and (self.spread_windows == 0 or 2 <= self.spread_windows <= 16),
        }
        allowed = {"interval_s": "(0, 0.05] s", "holdout_fraction": "(0, 0.5)",
                   "max_fit_s": "[0.1, 20] s", "max_iter": "an integer in [1, 10000]",
                   "max_wall_s": "(0, 3600] s", "tolerance": "(0, 1)",
                   "max_relative_error": "(0, 1]", "prediction_window_s": "(0, 1] s",
                   "spread_windows": "0 (off) or an integer in [2, 16]"}
        for name, ok in checks.items():
            value = getattr(self, name)
            if not ok or (isinstance(value, float) and not math.isfinite(value)):
                raise ValueError(f"IdentificationOptions.{name} must be in {allowed[name]},"
                                 f" got {value!r}")


@dataclass(frozen=True)
class ParameterEstimate:
    """One parameter: its value (SI, None if unknown), 1-sigma standard error, and why.

    ``status``: ``identified`` (from the log), ``fixed`` (the rig's value, by the log's
    structure, e.g. the area without a load cell) or ``not identified`` (the rig's value
    kept; ``reason`` says what the experiment lacked).
    """

    name: str
    value: float | None
    standard_error: float | None
    start: float | None
    rig_value: float | None
    status: Status
    reason: str = ""
    #: The fit's own 1-sigma (white-noise statistics) before the structure-mismatch
    #: inflation; ``standard_error`` = ``fit_standard_error`` x ``inflation``.
    fit_standard_error: float | None = None
    inflation: float = 1.0

    @property
    def effective(self) -> bool:
        """A lumped value that absorbs what the model's structure lacks (see
        :data:`EFFECTIVE_PARAMETERS`): its sigma includes the mismatch inflation."""
        return self.name in EFFECTIVE_PARAMETERS

    @property
    def unit(self) -> str:
        return spec_of(self.name).unit

    @property
    def relative_error(self) -> float | None:
        """Standard error over the value (over the scale for an offset: null bias, asymmetry)."""
        spec = spec_of(self.name)
        if self.standard_error is None or self.value is None:
            return None
        if spec.scaling == "offset":
            return self.standard_error / spec.scale_si
        return self.standard_error / abs(self.value) if self.value else None

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "unit": self.unit, "value": self.value,
                "standard_error": self.standard_error, "start": self.start,
                "rig_value": self.rig_value, "status": self.status, "reason": self.reason,
                "fit_standard_error": self.fit_standard_error, "inflation": self.inflation,
                "effective": self.effective}


@dataclass(frozen=True)
class SignalFit:
    """How well a model reproduces one measured signal.

    ``rms_residual`` (SI), ``noise`` (the 1-sigma the fit weights it by), and ``fit_percent``
    = 100 (1 - |y - y_hat| / |y - mean y|) (100 is perfect).
    """

    signal: str
    unit: str
    rms_residual: float
    noise: float
    fit_percent: float

    def to_dict(self) -> dict[str, Any]:
        return dataclasses.asdict(self)


def _signal_fit(signal: str, y: np.ndarray, yhat: np.ndarray, noise: float) -> SignalFit:
    r = y - yhat
    spread = float(np.linalg.norm(y - y.mean()))
    fit = 100.0 * (1 - float(np.linalg.norm(r)) / spread) if spread > 0 else math.nan
    return SignalFit(signal, _UNITS[signal], float(np.sqrt(np.mean(r**2))), float(noise), fit)


@dataclass(frozen=True, eq=False)
class HeldOut:
    """The held-out part: measured outputs and each model's prediction, (signal, time).

    ``cost_per_residual``: the multiple-shooting cost there with the parameters frozen (1 for
    a model that explains the data to the sensor noise); ``fits``: model -> per-signal fit of
    the ``window_s`` simulations.
    """

    t: np.ndarray
    signals: tuple[str, ...]
    measured: np.ndarray
    predicted: dict[str, np.ndarray]
    fits: dict[str, tuple[SignalFit, ...]]
    cost_per_residual: float
    window_s: float

    def to_dict(self) -> dict[str, Any]:
        return {"samples": int(self.t.size), "window_s": self.window_s,
                "cost_per_residual": self.cost_per_residual,
                "fits": {k: [f.to_dict() for f in v] for k, v in self.fits.items()}}


@dataclass(frozen=True, eq=False)
class IdentificationResult:
    """Everything :func:`identify` found; :meth:`rig` writes it into a Rig."""

    parameters: tuple[ParameterEstimate, ...]
    model: ModelName
    total_volume_m3: float
    check: LogCheck
    start: EquationErrorEstimate
    fit: ShootingFit
    cost_per_residual: float
    residuals: tuple[SignalFit, ...]
    held_out: HeldOut
    timings_s: dict[str, float]
    samples_fitted: int
    source: str
    notes: dict[str, str] = field(default_factory=dict)
    #: A separate log scored with the identified parameters (``identify(..., holdout=)``).
    holdout: HeldOut | None = None
    holdout_source: str = ""

    def estimate(self, name: str) -> ParameterEstimate:
        for p in self.parameters:
            if p.name == name:
                return p
        raise ValueError(f"no identified parameter {name!r}; known: {', '.join(IDENTIFIED_NAMES)}")

    def value(self, name: str) -> float:
        """The value of parameter ``name`` (SI); ValueError if unknown."""
        v = self.estimate(name).value
        if v is None:
            raise ValueError(f"{name} is not known from this log or the rig")
        return v

    @property
    def identified(self) -> tuple[str, ...]:
        return tuple(p.name for p in self.parameters if p.status == "identified")

    def rig(self, base: Rig) -> Rig:
        """``base`` with the identified values, their standard errors and notes.

        The first-order valve time constant of the design model is reduced from the
        identified valve as ``paper_rig()`` does: tau = 2 zeta / w_n. Parameters not
        identified keep ``base``'s value (or stay unknown) and say so in ``notes``.
        """
        changes: dict[str, float] = {}
        errors: dict[str, float] = {}
        notes = dict(base.notes)
        for p in self.parameters:
            in_rig = spec_of(p.name).in_rig
            if p.status == "identified" and p.value is not None:
                if in_rig:
                    changes[p.name] = p.value
                    if p.standard_error is not None:
                        errors[p.name] = p.standard_error
                notes[p.name] = (f"identified from {self.source or 'a log'}: {p.value:.6g}"
                                 f" +- {p.standard_error or 0:.3g} {p.unit} (1 sigma),"
                                 f" multiple shooting from {p.start:.6g}"
                                 + (f"; an effective value of the identified model (its fit"
                                    f" sigma x{p.inflation:.3g} for the structure mismatch)"
                                    if p.effective else "")
                                 + ("" if in_rig else f"; {spec_of(p.name).meaning}; no field"
                                                      f" of the rig file holds it"))
            else:
                notes[p.name] = f"{p.status}: {p.reason}"
        zeta = self.estimate("valve_damping_ratio")
        fn = self.estimate("valve_natural_frequency_Hz")
        if zeta.value is not None and fn.value is not None:
            tau = zeta.value / (math.pi * fn.value)  # 2 zeta / w_n
            changes["valve_time_constant_s"] = tau
            grad = np.zeros(N_PARAMETERS)
            grad[IDENTIFIED_NAMES.index("valve_damping_ratio")] = 1 / (math.pi * fn.value)
            grad[IDENTIFIED_NAMES.index("valve_natural_frequency_Hz")] = \
                -zeta.value / (math.pi * fn.value**2)
            if "identified" in (zeta.status, fn.status):
                errors["valve_time_constant_s"] = math.sqrt(max(float(
                    grad @ self.fit.covariance @ grad), 0.0))
            notes["valve_time_constant_s"] = (f"reduced for the design model: 2 zeta / w_n of"
                                              f" the second-order valve = {tau:.4g} s")
        notes["total_volume_m3"] = (f"not identified: beta_e and V_t enter only as beta_e/V_t;"
                                    f" V_t = {self.total_volume_m3:.4g} m^3 is the input rig's and"
                                    f" beta_e is identified for it")
        notes.update({f"identification_{k}": v for k, v in self.notes.items()})
        rig = base.with_parameters(**changes)
        notes["hydraulic_natural_frequency"] = (
            f"follows from the identified values: sqrt(4 beta A^2/(V_t M)) ="
            f" {rig.hydraulic_natural_frequency_Hz:.4g} Hz")
        return dataclasses.replace(rig, name=f"{base.name}-identified", notes=notes,
                                   standard_errors=errors)

    def to_dict(self) -> dict[str, Any]:
        return {
            "source": self.source, "model": self.model, "total_volume_m3": self.total_volume_m3,
            "parameters": [p.to_dict() for p in self.parameters],
            "cost_per_residual": self.cost_per_residual,
            "residuals": [r.to_dict() for r in self.residuals],
            "held_out": self.held_out.to_dict(), "check": self.check.to_dict(),
            "equation_error": self.start.to_dict(), "shooting": self.fit.to_dict(),
            "timings_s": dict(self.timings_s), "samples_fitted": self.samples_fitted,
            "notes": dict(self.notes),
            "holdout": None if self.holdout is None else {"source": self.holdout_source,
                                                          **self.holdout.to_dict()},
        }


def noise_levels(rig: Rig, log: ExperimentLog) -> tuple[np.ndarray, list[str]]:
    """1-sigma noise of (position m, pressure Pa, spool) the fit weights by.

    The rig's sensor noise with its ADC step (uniform: q/sqrt(12)); where the rig gives
    neither, estimated from the log's content above the common filter's corner (white noise
    assumed), and said so.
    """
    sigma = np.hypot(sensor_noise_sigma(rig)[:3], measurement_quantisation(rig)[:3] / math.sqrt(12))
    notes = []
    T = log.sample_period_s
    signals = (log.position_m, log.pressure_Pa, log.spool)
    for i, (name, x) in enumerate(zip(_SIGNALS, signals, strict=True)):
        if sigma[i] > 0 or x is None:
            continue
        hp = x - smoothed(x, T)
        sigma[i] = max(float(np.std(hp)) / math.sqrt(0.84), 1e-12 * max(float(np.ptp(x)), 1.0))
        notes.append(f"{name}: the rig gives no noise level; {sigma[i]:.3g} SI estimated from the"
                     f" log above 400 Hz")
    return sigma, notes


def _initial_states(model: IdentificationModel, log: ExperimentLog, p: dict[str, float]
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Per-sample state estimates (n_x, n) from filtered signals, and the exogenous input."""
    T = log.sample_period_s
    if log.spool is not None:
        xv, vv = smoothed(log.spool, T), smoothed(log.spool, T, 1)
    else:
        xv, vv = simulated_valve(log.command_V, T, p["valve_gain_per_V"],
                                 p["valve_natural_frequency_Hz"], p["valve_damping_ratio"])
    PL = smoothed(log.pressure_Pa, T)
    v = smoothed(log.position_m, T, 1, VELOCITY_CORNER_Hz)
    if model.name == "hydraulic":
        return np.vstack([PL, xv, vv]), v
    assert log.force_N is not None
    return np.vstack([log.position_m, v, PL, xv, vv]), log.force_N


_STATE_FLOOR = {"position": 1e-4, "velocity": 1e-3, "pressure": 1e5, "spool": 1e-3,
                "spool_velocity": 1.0}


def _outputs(log: ExperimentLog, model: IdentificationModel) -> np.ndarray:
    rows = {"position": log.position_m, "pressure": log.pressure_Pa,
            "spool": log.spool if log.spool is not None else np.zeros(log.n_samples)}
    return np.vstack([rows[s] for s in model.output_names])


def _prepare(model: IdentificationModel, log: ExperimentLog, m: int, values: dict[str, float],
             p_ref: np.ndarray, sigma: np.ndarray, Vt: float, x_scale: np.ndarray | None = None
             ) -> tuple[ShootingData, np.ndarray, np.ndarray]:
    states, exo = _initial_states(model, log, values)
    if x_scale is None:
        x_scale = np.array([max(float(np.std(states[i])), _STATE_FLOOR[s])
                            for i, s in enumerate(model.state_names)])
    weights = np.array([1.0 / sigma[_SIGNALS.index(s)] for s in model.output_names])
    if log.spool is None:
        weights[list(model.output_names).index("spool")] = 0.0
    data = ShootingData.build(m, log.command_V, exo, _outputs(log, model), weights, p_ref,
                              x_scale, Vt)
    N = data.U.shape[1]
    x0 = states[:, :N * m:m] / x_scale[:, None]
    return data, x0, x_scale


@functools.lru_cache(maxsize=8)
def _prediction_function(name: ModelName, h: float, window: int, count: int) -> ca.Function:
    """``count`` simulations of ``window`` samples each: (x0 (n_x, count), u, w0, w1 (window,
    count), p, Vt) -> states at the samples (n_x, window * count)."""
    step = step_function(model_by_name(name), h)
    acc = step.mapaccum(f"{name}_window", window, 1)
    x0 = ca.MX.sym("x0", step.size1_in("x"))
    u = ca.MX.sym("u", 1, window)
    w0 = ca.MX.sym("w0", 1, window)
    w1 = ca.MX.sym("w1", 1, window)
    p = ca.MX.sym("p", N_PARAMETERS)
    Vt = ca.MX.sym("Vt")
    xs = acc(x0, u, w0, w1, p, Vt)
    traj = ca.horzcat(x0, xs[:, :-1])
    one = ca.Function(f"{name}_predict_window", [x0, u, w0, w1, p, Vt], [traj])
    return one.map(f"{name}_predict_{window}x{count}", "serial", count, [4, 5], [])


def _predict(model: IdentificationModel, log: ExperimentLog, x_start: np.ndarray, window: int,
             p: np.ndarray, Vt: float) -> np.ndarray:
    """Outputs (n_y, count * window) of simulations from ``x_start`` (n_x, count)."""
    count = x_start.shape[1]
    exo = log.force_N if model.exogenous == "force" else smoothed(log.position_m,
                                                                  log.sample_period_s, 1)
    assert exo is not None
    n = count * window
    u = log.command_V[:n].reshape(count, window).T
    w = exo[: n + 1]
    w0 = w[:n].reshape(count, window).T
    w1 = w[1:n + 1].reshape(count, window).T
    f = _prediction_function(model.name, log.sample_period_s, window, count)
    u_, w0_, w1_ = (a.T.reshape(1, -1) for a in (u, w0, w1))
    traj = np.asarray(f(x_start, u_, w0_, w1_, p, Vt))
    return traj[list(model.outputs), :]


def _held_out(model: IdentificationModel, log: ExperimentLog, m: int, p: np.ndarray,
              p_ref: np.ndarray, sigma: np.ndarray, Vt: float, x_scale: np.ndarray,
              options: IdentificationOptions) -> HeldOut:
    values = dict(zip(IDENTIFIED_NAMES, p.tolist(), strict=True))
    data, x0, _ = _prepare(model, log, m, values, p_ref, sigma, Vt, x_scale)
    N = data.U.shape[1]
    problem = shooting_problem(model, m, log.sample_period_s, N, max_iter=options.max_iter,
                               max_wall_s=options.max_wall_s, tol=options.tolerance)
    theta = np.array([math.log(p[i] / p_ref[i]) if s.scaling == "log" else p[i] / p_ref[i]
                      for i, s in enumerate(PARAMETERS)])
    frozen = solve(problem, data, theta, x0, np.ones(N_PARAMETERS, bool))
    window = max(m, int(round(options.prediction_window_s / log.sample_period_s)) // m * m)
    count = (N * m) // window
    starts = frozen.states[:, :: window // m][:, :count]
    n = count * window
    rows = [i for i, s in enumerate(model.output_names) if not (s == "spool" and log.spool is None)]
    signals = tuple(model.output_names[i] for i in rows)
    measured = _outputs(log, model)[rows, :n]
    predicted: dict[str, np.ndarray] = {
        model.name: _predict(model, log, starts, window, p, Vt)[rows]}
    if model.name == "physical":
        predicted["design"] = _predict(design_model(), log, starts[:4], window, p, Vt)[rows]
    fits: dict[str, tuple[SignalFit, ...]] = {
        name: tuple(_signal_fit(s, measured[i], yhat[i], sigma[_SIGNALS.index(s)])
                    for i, s in enumerate(signals))
        for name, yhat in predicted.items()}
    return HeldOut(log.time_s[:n], signals, measured, predicted, fits,
                   2 * frozen.cost / max(frozen.n_residuals, 1),
                   round(window * log.sample_period_s, 9))


def residual_colour(residuals: np.ndarray, max_lag: int) -> float:
    """How many samples one independent residual is worth: 1 + 2 sum (1 - k/L) rho_k.

    ``residuals`` (n_y, n), each row normalised by its own variance; the mean over the rows
    of the Bartlett-weighted autocorrelation sum up to ``max_lag`` (L), at least 1. White
    residuals give ~1; residuals a structure mismatch leaves behind are coloured (>> 1).

    >>> rng = np.random.default_rng(0)
    >>> bool(residual_colour(rng.standard_normal((2, 20000)), 50) < 1.2)   # white
    True
    >>> e = rng.standard_normal(20000)
    >>> bool(residual_colour(np.convolve(e, np.ones(10))[None, :20000], 50) > 5)   # coloured
    True
    """
    out = []
    for r in np.atleast_2d(residuals):
        r = r - r.mean()
        var = float(r @ r)
        if var <= 0 or r.size <= max_lag + 1:
            continue
        spectrum = np.fft.rfft(r, 2 * r.size)  # zero-padded: the linear autocorrelation
        rho = np.fft.irfft(spectrum * np.conj(spectrum))[1:max_lag + 1] / var
        out.append(1 + 2 * float(np.sum((1 - np.arange(1, max_lag + 1) / max_lag) * rho)))
    return max(1.0, float(np.mean(out))) if out else 1.0


def structure_inflation(window_values: np.ndarray, window_sigmas: np.ndarray, colour: float
                        ) -> np.ndarray:
    """Per parameter, the factor its fit sigma is inflated by: max(Birge ratio, sqrt(colour)).

    ``window_values``/``window_sigmas`` (K, n_p): the estimates of K windows and their own
    standard errors. The Birge ratio sqrt(sum_j (v_j - mean)^2 / s_j^2 / (K - 1)) is ~1 when
    the windows agree within their errors (the model explains every window alike) and grows
    when the value depends on what the window excited (an effective value); ``colour``
    (:func:`residual_colour`) counts how few independent residuals there really are.
    """
    v = np.asarray(window_values, float)
    sd = np.asarray(window_sigmas, float)
    base = math.sqrt(max(colour, 1.0))
    if v.shape[0] < 2:
        return np.full(v.shape[1], base)
    with np.errstate(divide="ignore", invalid="ignore"):
        chi2 = np.sum(((v - v.mean(axis=0)) / sd) ** 2, axis=0) / (v.shape[0] - 1)
    birge = np.sqrt(np.where(np.isfinite(chi2), np.maximum(chi2, 1.0), 1.0))
    return np.maximum(birge, base)


def _window_spread(model: IdentificationModel, log: ExperimentLog, m: int, windows: int,
                   theta: np.ndarray, values: dict[str, float], p_ref: np.ndarray,
                   sigma: np.ndarray, Vt: float, x_scale: np.ndarray, fixed: np.ndarray,
                   options: IdentificationOptions) -> tuple[np.ndarray, np.ndarray]:
    """Estimates and standard errors (K, n_p) of the same fit in ``windows`` equal windows,
    each warm-started from the whole fit; windows whose solve fails are left out."""
    n = (log.n_samples - 1) // windows  # n + 1 samples each: every window the same NLP
    vals, sds = [], []
    problem = None
    for j in range(windows):
        seg = log.segment(j * n, (j + 1) * n + 1)
        data, x0, _ = _prepare(model, seg, m, values, p_ref, sigma, Vt, x_scale)
        if problem is None:
            # The spread needs the windows' values to a fraction of their own sigma, not
            # to the whole fit's tolerance.
            problem = shooting_problem(model, m, log.sample_period_s, data.U.shape[1],
                                       max_iter=options.max_iter, max_wall_s=options.max_wall_s,
                                       tol=max(options.tolerance, WINDOW_TOLERANCE))
        try:
            fit = solve(problem, data, theta, x0, fixed)
        except SolverFailed:
            continue
        vals.append(fit.parameters)
        sds.append(np.sqrt(np.maximum(np.diag(fit.covariance), 0.0)))
    return np.array(vals).reshape(-1, N_PARAMETERS), np.array(sds).reshape(-1, N_PARAMETERS)


def identify(log: ExperimentLog, rig: Rig, options: IdentificationOptions | None = None,
             progress: Callable[[str], None] | None = None, *,
             holdout: ExperimentLog | None = None) -> IdentificationResult:
    """Identify the rig's physical parameters from a log (see the module docstring).

    ``rig`` gives the start where the log gives nothing, the sensors' noise and
    calibrations, u_max and the V_t that beta_e is identified for. ``holdout``: a separate
    log of the same rig (same signals), scored with the identified parameters as the
    held-out end of ``log`` is (at most ``options.max_fit_s`` of it); its defects are
    refused before any fit work, its lack of excitation does not matter.

    Raises
    ------
    TypeError
        If ``log``, ``rig`` or ``options`` is not of its type.
    LogDefect
        If :func:`~backstep.identification.log.check_log` finds a defect (or a lack of
        excitation, unless ``options.partial``).
    SolverFailed
        If multiple shooting does not converge or ends on a bound.
    """
    if not isinstance(log, ExperimentLog):
        raise TypeError(f"identify: log must be an ExperimentLog (see read_log), got"
                        f" {type(log).__name__}")
    if not isinstance(rig, Rig):
        raise TypeError(f"identify: rig must be a backstep.rig.Rig (see backstep.io.load_rig),"
                        f" got {type(rig).__name__}")
    if options is not None and not isinstance(options, IdentificationOptions):
        raise TypeError(f"identify: options must be IdentificationOptions or None, got"
                        f" {type(options).__name__}")
    options = options or IdentificationOptions()
    say = progress or (lambda _msg: None)
    timings: dict[str, float] = {}
    t0 = time.perf_counter()
    check = check_log(log, rig)
    timings["check"] = time.perf_counter() - t0
    source = log.source or "the log"
    if check.defects:
        raise LogDefect(source, check.defects)
    if check.lacks and not options.partial:
        raise LogDefect(source, check.lacks)
    if holdout is not None:
        if not isinstance(holdout, ExperimentLog):
            raise TypeError(f"identify: holdout must be an ExperimentLog or None, got"
                            f" {type(holdout).__name__}")
        h_source = holdout.source or "the holdout log"
        h_check = check_log(holdout, rig)
        if h_check.defects:
            raise LogDefect(h_source, h_check.defects)
        for name, present in (("force", log.force_N is not None),
                              ("spool", log.spool is not None)):
            if present and getattr(holdout, "force_N" if name == "force" else "spool") is None:
                raise ValueError(f"{h_source}: no {name} column, which {source} has: the held-out"
                                 f" log must have the signals the fit used (or drop them from"
                                 f" both)")
    lacking = {name: issue for issue in check.lacks for name in issue.parameters}
    fs = log.sample_rate_Hz
    T = log.sample_period_s
    m = max(1, int(round(options.interval_s * fs)))
    n = log.n_samples
    n_hold = max(int(round(options.holdout_fraction * n)), 4 * m + 1)
    n_fit = min(n - n_hold, int(round(options.max_fit_s * fs)) + 1)
    fit_log = log.segment(0, n_fit)
    hold_log = log.segment(n - n_hold, n)
    has_force = log.force_N is not None
    has_spool = log.spool is not None
    model = physical_model() if has_force else hydraulic_model()
    say(f"equation-error start on {n_fit / fs:.3g} s of log")
    t1 = time.perf_counter()
    start = equation_error(fit_log, rig, spool=has_spool, force=has_force)
    timings["equation_error"] = time.perf_counter() - t1
    values = dict(start.parameters)
    notes: dict[str, str] = {}
    implausible = []
    for name in start.from_data:
        given = rig_value(rig, name)
        if given and not (1 / PLAUSIBLE_FACTOR <= values[name] / given <= PLAUSIBLE_FACTOR):
            implausible.append(name)
            values[name] = given
    if implausible:
        notes["start"] = (f"equation error gave {', '.join(implausible)} beyond a factor"
                          f" {PLAUSIBLE_FACTOR:g} of the rig's; the rig's values start the fit")
    reasons: dict[str, tuple[Status, str]] = {}
    for name, issue in lacking.items():
        reasons[name] = ("not identified", f"the experiment lacked it: {issue.message}")
    if not has_force:
        for name in ("mass_kg", "damping_N_s_per_m", "coulomb_friction_N"):
            reasons[name] = ("not identified", "needs the load cell: the log has no force column")
        reasons["area_m2"] = ("fixed", "the input rig's: without the load cell only ratios to"
                                       " the area are identifiable (K'/A, C_L/A, beta_e A/V_t);"
                                       " K', C_L and beta_e are identified for this area")
    if not has_spool:
        reasons["valve_gain_per_V"] = ("fixed", "the input rig's: without the spool signal only"
                                                " the product K K' is identifiable; K' is"
                                                " identified for this K")
    for name in reasons:
        given = rig_value(rig, name)
        values[name] = given if given is not None else values[name]
    typical = {n: rig_value(rig, n) for n in IDENTIFIED_NAMES}
    rig_values = {n: (v if v is not None else values[n]) for n, v in typical.items()}
    sigma, noise_notes = noise_levels(rig, log)
    Vt = rig.actuator.total_volume_m3
    t2 = time.perf_counter()
    # Two candidate starts, the equation-error estimate and the rig's own values: the one
    # the multiple-shooting cost prefers (one evaluation each) starts the fit.
    candidates = []
    for label, cand in (("equation error", values),
                        ("rig", {n: (values[n] if n in reasons else rig_values[n])
                                 for n in IDENTIFIED_NAMES})):
        p_ref, theta0 = parameter_start(cand, typical)
        data, x0, x_scale = _prepare(model, fit_log, m, cand, p_ref, sigma, Vt)
        problem = shooting_problem(model, m, T, data.U.shape[1], max_iter=options.max_iter,
                                   max_wall_s=options.max_wall_s, tol=options.tolerance)
        candidates.append((start_cost(problem, data, theta0, x0), label, cand, p_ref, theta0,
                           data, x0, x_scale))
    cost0, start_label, values, p_ref, theta0, data, x0, x_scale = min(candidates,
                                                                       key=lambda c: c[0])
    N = data.U.shape[1]
    notes["start_choice"] = (f"multiple shooting started from the {start_label} values (cost"
                             f" {candidates[0][0]:.4g} from equation error, {candidates[1][0]:.4g}"
                             f" from the rig)")
    timings["build"] = time.perf_counter() - t2
    fixed = np.array([name in reasons for name in IDENTIFIED_NAMES])
    say(f"multiple shooting: {model.name} model, {N} intervals of {1e3 * m * T:.3g} ms,"
        f" {int((~fixed).sum())} free parameters, from the {start_label} values")
    t3 = time.perf_counter()
    fit = solve(problem, data, theta0, x0, fixed)
    timings["solve"] = time.perf_counter() - t3
    rel = relative_errors(fit)
    outputs = _outputs(fit_log, model)[:, :fit.predicted.shape[1]]
    fitted_rows = [j for j, s in enumerate(model.output_names) if not (s == "spool" and not has_spool)]
    residual = (outputs - fit.predicted)[fitted_rows]
    colour = residual_colour(residual, max(1, int(round(WHITENESS_LAG_s * fs))))
    inflation = np.ones(N_PARAMETERS)
    windows = min(options.spread_windows, int(n_fit / fs / MIN_SPREAD_WINDOW_s))
    if windows >= 2:
        say(f"window-to-window spread: {windows} windows of {n_fit / fs / windows:.3g} s")
        t5 = time.perf_counter()
        theta_fit = np.array([math.log(fit.parameters[i] / p_ref[i]) if s.scaling == "log"
                              else fit.parameters[i] / p_ref[i] for i, s in enumerate(PARAMETERS)])
        win_values, win_sigmas = _window_spread(model, fit_log, m, windows,
                                                theta_fit, values, p_ref, sigma, Vt, x_scale,
                                                fixed, options)
        factors = structure_inflation(win_values, win_sigmas, colour)
        for i, name in enumerate(IDENTIFIED_NAMES):
            if name in EFFECTIVE_PARAMETERS:
                inflation[i] = float(factors[i])
        timings["spread"] = time.perf_counter() - t5
        notes["structure"] = (
            f"effective values ({', '.join(EFFECTIVE_PARAMETERS)}): their fit sigma inflated by"
            f" the window-to-window spread ({win_values.shape[0]} of {windows} windows of"
            f" {n_fit / fs / windows:.3g} s fitted) and the residual colour (one independent"
            f" residual per {colour:.3g} samples): x" + ", x".join(
                f"{inflation[IDENTIFIED_NAMES.index(n)]:.3g} {n}" for n in EFFECTIVE_PARAMETERS))
    else:
        for i, name in enumerate(IDENTIFIED_NAMES):
            if name in EFFECTIVE_PARAMETERS:
                inflation[i] = math.sqrt(colour)
        notes["structure"] = (
            f"effective values ({', '.join(EFFECTIVE_PARAMETERS)}): their fit sigma inflated by"
            f" the residual colour only (one independent residual per {colour:.3g} samples:"
            f" x{math.sqrt(colour):.3g}); " + ("no window spread (spread_windows 0)"
                                              if not options.spread_windows else
                                              f"the fitted part is shorter than two windows of"
                                              f" {MIN_SPREAD_WINDOW_s:g} s"))
    estimates = []
    for i, spec in enumerate(PARAMETERS):
        name = spec.name
        given = rig_value(rig, name)
        fit_se = float(math.sqrt(max(fit.covariance[i, i], 0.0)))
        se = fit_se * float(inflation[i])
        if name in reasons:
            status, why = reasons[name]
            estimates.append(ParameterEstimate(name, given, None, values[name], given, status,
                                               why))
        elif rel[i] * inflation[i] > options.max_relative_error:
            of = "of the value" if spec.scaling != "offset" else f"of its scale {spec.scale_si:g}"
            kept = "the input rig's value is kept" if spec.in_rig else "left out"
            estimates.append(ParameterEstimate(
                name, given, None, values[name], given, "not identified",
                f"standard error +-{100 * rel[i] * inflation[i]:.3g} % {of} from this log (limit"
                f" {100 * options.max_relative_error:g} %); {kept}"))
        else:
            estimates.append(ParameterEstimate(name, float(fit.parameters[i]), se, values[name],
                                               given, "identified",
                                               fit_standard_error=fit_se,
                                               inflation=float(inflation[i])))
    residuals = tuple(_signal_fit(s, outputs[j], fit.predicted[j], sigma[_SIGNALS.index(s)])
                      for j, s in enumerate(model.output_names)
                      if not (s == "spool" and not has_spool))
    say(f"held-out part: {n_hold / fs:.3g} s")
    t4 = time.perf_counter()
    held = _held_out(model, hold_log, m, fit.parameters, p_ref, sigma, Vt, x_scale, options)
    timings["held_out"] = time.perf_counter() - t4
    held_extra = None
    if holdout is not None:
        say(f"separate held-out log: {min(holdout.duration_s, options.max_fit_s):.3g} s")
        t5 = time.perf_counter()
        h = holdout if log.force_N is not None or holdout.force_N is None \
            else holdout.without("force")
        if log.spool is None and h.spool is not None:
            h = h.without("spool")
        h = h.segment(0, min(h.n_samples, int(round(options.max_fit_s * fs)) + 1))
        held_extra = _held_out(model, h, m, fit.parameters, p_ref, sigma, Vt, x_scale, options)
        timings["holdout"] = time.perf_counter() - t5
    timings["total"] = time.perf_counter() - t0
    notes.update({f"noise_{i}": note for i, note in enumerate(noise_notes)})
    if not has_force:
        q = dict(zip(IDENTIFIED_NAMES, fit.parameters.tolist(), strict=True))
        A = q["area_m2"]
        notes["ratios"] = (f"without a load cell these are what the log determines:"
                           f" K'/A = {q['flow_gain_m3_per_s'] / A:.5g} m/s,"
                           f" C_L/A = {q['leakage_m3_per_s_Pa'] / A:.4g} m/(s Pa),"
                           f" 4 beta_e A/V_t = {4 * q['bulk_modulus_Pa'] * A / Vt:.5g} N/m^3")
        notes["design_model"] = "no held-out fit of the design model: it needs the force"
    return IdentificationResult(
        parameters=tuple(estimates), model=model.name, total_volume_m3=Vt, check=check,
        start=start, fit=fit, cost_per_residual=2 * fit.cost / max(fit.n_residuals, 1),
        residuals=residuals, held_out=held, timings_s=timings, samples_fitted=N * m,
        source=log.source, notes=notes, holdout=held_extra,
        holdout_source="" if holdout is None else holdout.source)
