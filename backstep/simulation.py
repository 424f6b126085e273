"""Sampled-data closed-loop simulation: 5 kHz ZOH, saturation, delay, noise, estimator.

One control period is one SX ``Function`` (``closed_loop_step``): measure (raw
transducers with noise, each rounded to its ADC step), run the controller's own step
(estimator, law with its reduction schedule, saturation, delay: built by the
controller's :attr:`structure`), hold, and integrate the plant over the period with
CasADi's fixed-step ``rk`` integrator (RK4, ``substeps`` steps). The step's generated
C is looped over a chunk of samples in C (:func:`backstep.compile.compiled_loop`,
compiled once, writing the preallocated result arrays in place: 2.8x a bare C loop over
the same step, ``bench/bench_simulation.py``); without a compiler, ``mapaccum`` runs it
in CasADi's virtual machine. The same closed loop with cvodes per sample interval
(:func:`simulate_cvodes`) is the accuracy reference the tests hold it against.

Examples
--------
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> from backstep.reference import SineReference
>>> rig = paper_rig()
>>> ctrl = BacksteppingController(paper_case(1, rig), gains=(900, 1000, 1000, 1000),
...                               schedule=Schedule((0.1,) * 4, 0.02))
>>> ref = SineReference(30.0, 0.8e-3, 1.8e-3)
>>> res = simulate(rig, ctrl, ref, options=SimulationOptions(duration_s=0.3))
>>> res.metrics.steady_state_peak_error_V < 0.01   # the model plant: near-perfect
True
"""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from backstep.compile import BufferedFunction, CompiledLoop, compiled_loop
from backstep.controller import (
    BacksteppingController,
    Controller,
    PIDController,
    Schedule,
    Structure,
    schedule_expression,
    schedule_parameters,
    velocity_observer,
)
from backstep.errors import RunFailed
from backstep.models import design_plant
from backstep.modes import ControlMode
from backstep.reference import InfeasibleReference, Reference, check_feasibility
from backstep.rig import Rig
from backstep.specimen import SpecimenModel
from backstep.validation import (
    PlantModel,
    measurement_quantisation,
    sensor_noise_sigma,
)

__all__ = [
    "noise_free_step",
    "simulation_loop_spec",
    "Schedule",
    "BacksteppingController",
    "PIDController",
    "SimulationOptions",
    "Metrics",
    "SimulationResult",
    "SimulationDiverged",
    "IntegratorFailure",
    "simulate",
    "simulate_cvodes",
    "controller_step_function",
    "closed_loop_step_function",
    "rollout_function",
    "steady_state_window_s",
    "schedule_expression",
    "schedule_parameters",
    "velocity_observer",
    "measurement_quantisation",
    "sensor_noise_sigma",
    "rest_state",
    "plant_rest_state",
    "compute_metrics",
    "default_plant",
    "MAX_SIMULATION_BYTES",
    "measured_output_channel",
]

#: Work bound: a run whose arrays would exceed this is refused before it starts.
MAX_SIMULATION_BYTES = 2 * 1024**3


class SimulationDiverged(RunFailed):
    """The closed loop left the physical envelope (or produced NaN/Inf)."""


class IntegratorFailure(RunFailed):
    """An integrator reported failure."""


def rest_state(rig: Rig, specimen: SpecimenModel, position_m: float
               ) -> tuple[float, float, float, float]:
    """At rest at ``position_m``, the pressure holding the specimen's force (design model)."""
    force = float(specimen.evaluate(np.array([position_m]))[0][0])
    return (float(position_m), 0.0, force / rig.actuator.area_m2, 0.0)


def plant_rest_state(plant: PlantModel, position_m: float) -> np.ndarray:
    """The plant at rest at ``position_m``, its pressure holding its own specimen force."""
    return plant.rest_state(position_m)


def controller_step_function(controller: Controller, rig: Rig, saturate: bool = True
                             ) -> ca.Function:
    """The controller's one-period step (see :meth:`ControllerStructure.step_function`)."""
    return controller.structure.step_function(rig, saturate)


def initial_controller_state(controller: Controller, y0: np.ndarray, yr0: np.ndarray
                             ) -> np.ndarray:
    """The controller's internal state before its first sample."""
    return controller.structure.initial_state(y0, yr0)


def default_plant(rig: Rig, controller: Controller) -> PlantModel:
    """The design model a backstepping controller was derived for (its own prediction)."""
    if not isinstance(controller, BacksteppingController):
        raise ValueError("plant: a PID controller needs an explicit plant")
    return design_plant(rig, controller.specimen, controller.model,
                        extensometer=controller.mode.n_measured > 4)


def controlled_mode(controller: Any) -> ControlMode:
    """The output a controller tracks: its ``mode`` (a ControlMode), else displacement."""
    mode = getattr(controller, "mode", None)
    return mode if isinstance(mode, ControlMode) else ControlMode()


def measured_output_channel(mode: ControlMode) -> int:
    """The row of the measured signals that reads the controlled output as the test judges
    it: the position, the load cell (both force variants) or the extensometer."""
    return {"displacement": 0, "force": 3, "strain": 4}[mode.kind]


def output_full_scale(rig: Rig, mode: Any) -> float | None:
    """What the controlled output's sensor can measure (its SI unit), where the rig states
    it: the extensometer's range in strain control; None otherwise (the position within the
    stroke and the force within P_s A are checked from the plant)."""
    if getattr(mode, "kind", "displacement") == "strain":
        return rig.sensors.extensometer_range_m_per_m
    return None


def rest_position(controller: Any, yr0: np.ndarray, pc: np.ndarray) -> float:
    """Where a run starts at rest: the position at which the design model's output equals
    the reference's first value (y_r itself in displacement control)."""
    yr0 = np.asarray(yr0, dtype=float).ravel()
    if controlled_mode(controller).kind == "displacement" or not isinstance(
            controller, BacksteppingController):
        return float(yr0[0])
    from backstep.law import reference_state

    law = controller.law
    xr, _ = reference_state(law, yr0[:law.n_ref, None], pc)
    return float(xr[int(law.integral), 0])


def mode_validation_plant(rig: Rig, controller: Any, specimen: SpecimenModel,
                          variant: str = "two-chamber") -> PlantModel:
    """The validation plant a design is judged on, for the design's mode: the two-chamber
    plant with the rig's frame compliance for force and strain control (and the
    extensometer at y[4] for strain); displacement designs as before (rigid frame)."""
    from backstep.validation import TwoChamberOptions, ValidationSpecimen, validation_plant

    mode = controlled_mode(controller)
    spec = ValidationSpecimen(backbone=specimen)
    if mode.kind == "displacement":
        return validation_plant(rig, spec, variant=variant)  # type: ignore[arg-type]
    if variant != "two-chamber":
        raise ValueError(f"plant: {mode.name} control is judged on the two-chamber plant"
                         f" with the frame's compliance (--plant validation), not {variant}")
    opts = TwoChamberOptions(frame_stiffness_N_per_m=rig.value("frame_stiffness_N_per_m"),
                             extensometer=mode.kind == "strain")
    return validation_plant(rig, spec, options=opts)


def volts_per_output_unit(rig: Rig, mode: ControlMode) -> float:
    """The mode's sensor calibration: V per m, per N (load cell) or per m/m (extensometer).

    Both force variants are judged on the load cell: the specimen force is what the test
    controls, whichever signal the law tracks.
    """
    if mode.kind == "force":
        return rig.sensors.force_V_per_N
    if mode.kind == "strain":
        r = rig.sensors.extensometer_range_m_per_m
        if r is None:
            raise ValueError("strain control: the rig has no extensometer (sensors."
                             "extensometer_range_m_per_m)")
        return 10.0 / r
    return rig.sensors.displacement_V_per_m


def output_trajectory(plant: PlantModel, mode: ControlMode, x: np.ndarray,
                      parameters: np.ndarray) -> np.ndarray:
    """The controlled output along a plant trajectory, noise-free (SI): position, the
    specimen force (load cell, both force variants) or the extensometer strain."""
    if mode.kind == "displacement":
        return np.asarray(x[0], float)
    channel = 3 if mode.kind == "force" else 4
    if mode.kind == "strain" and plant.n_measured <= 4:
        raise ValueError(f"plant {plant.name}: strain control needs a plant with the"
                         f" extensometer (y[4])")
    y = plant.rhs.map(x.shape[1])(x, np.zeros((1, x.shape[1])), np.tile(
        np.asarray(parameters, float)[:, None], (1, x.shape[1])))[1]
    return np.asarray(y)[channel].ravel()


def _plant_integrator(plant: PlantModel, T: float, substeps: int) -> ca.Function:
    x = ca.SX.sym("x", plant.n_states)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", plant.n_parameters)
    dae = {"x": x, "u": u, "p": p, "ode": plant.rhs(x, u, p)[0]}
    return ca.integrator(f"{plant.identifier}_rk4", "rk", dae, 0.0, T,
                         {"simplify": True, "number_of_finite_elements": substeps})


def _measure(plant: PlantModel, xp: ca.SX, pp: ca.SX, noise: ca.SX | None, quantise: bool
             ) -> ca.SX:
    """What the controller reads: raw transducers + noise, each rounded to its ADC step,
    combined into (position, pressure difference, spool, force)."""
    s = plant.sensor_function()(xp, pp)
    if noise is not None:
        s = s + noise
    if quantise:
        q = plant.sensor_quantum
        steps = [ca.floor(s[i] / q[i] + 0.5) * q[i] if q[i] > 0 else s[i]
                 for i in range(plant.n_sensors)]
        s = ca.vertcat(*steps)
    return ca.mtimes(ca.DM(plant.sensor_matrix), s)


def noise_free_step(step: ca.Function) -> tuple[dict[str, ca.SX], list[ca.SX]]:
    """Symbols for a closed-loop step's inputs, by its own input names, and its outputs
    called without noise or an added command (``noise = 0``, ``du = 0``): what the
    Jacobians of the loop (stability margin, lifted learning loop) are taken of."""
    sym = {n: ca.SX.sym(n, step.size1_in(n)) for n in step.name_in() if n not in ("noise", "du")}
    args = {**sym, "noise": ca.DM.zeros(step.size1_in("noise")), "du": 0}
    out = step.call(args)
    return sym, [out[n] for n in step.name_out()]


def closed_loop_step_function(plant: PlantModel, controller: Controller | Structure, rig: Rig,
                              substeps: int = 2, quantise: bool = False,
                              saturate: bool = True) -> ca.Function:
    """One period: ``closed_loop_step(xp, xc, k, yr, noise, du, C, sched, pc, pp)``.

    ``k`` is the sample counter (t = k/fs for the schedule), ``noise`` the raw sensors'
    noise this sample, ``du`` (V) is added to the controller's command before the valve
    (an excitation or dither; the sum is saturated again), ``sched`` the schedule
    parameters (:func:`schedule_parameters`), ``pc`` the plant parameters the controller
    believes, ``pp`` the plant's own. Outputs ``(xp_next, xc_next, k_next, u_cmd, u,
    v_hat, y)`` with ``y`` the measurement the controller was given at the start of
    the period. ``controller`` may be a controller or its structure (the step depends
    on the structure only; values are inputs).
    """
    st = controller.structure if hasattr(controller, "structure") else controller
    fs = rig.limits.sample_rate_Hz
    ctrl = st.step_function(rig, saturate)
    integ = _plant_integrator(plant, 1.0 / fs, substeps)
    xp = ca.SX.sym("xp", plant.n_states)
    xc = ca.SX.sym("xc", ctrl.size1_in("xc"))
    k = ca.SX.sym("k")
    yr = ca.SX.sym("yr", ctrl.size1_in("yr"))
    nz = ca.SX.sym("noise", plant.n_sensors)
    du = ca.SX.sym("du")
    C = ca.SX.sym("C", ctrl.size1_in("C"))
    sched = ca.SX.sym("sched", ctrl.size1_in("rho") + 2)
    pc = ca.SX.sym("pc", ctrl.size1_in("p"))
    pp = ca.SX.sym("pp", plant.n_parameters)
    v_true = plant.rhs(xp, 0, pp)[2]
    y = _measure(plant, xp, pp, nz, quantise)
    rho = schedule_expression(k / fs, sched)
    # A controller reads the first entries of y it was built for (4, or 5 with strain).
    y_ctrl = y[:ctrl.size1_in("y")]
    xc_next, u_cmd, u, v_hat = ctrl(xc, y_ctrl, v_true, yr, rho, C, pc)
    u = u + du
    if saturate:
        u_max = rig.limits.u_max_V
        u = ca.fmin(ca.fmax(u, -u_max), u_max)
    xp_next = integ(x0=xp, u=u, p=pp)["xf"]
    return ca.Function(
        "closed_loop_step",
        [xp, xc, k, yr, nz, du, C, sched, pc, pp],
        [xp_next, xc_next, k + 1, u_cmd, u, v_hat, y],
        ["xp", "xc", "k", "yr", "noise", "du", "C", "sched", "pc", "pp"],
        ["xp_next", "xc_next", "k_next", "u_cmd", "u", "v_hat", "y"],
    )


_N_STATE_INPUTS = 3  # xp, xc, k
_N_SEQUENCES = 3  # yr, noise, du


def rollout_function(step: ca.Function, n: int, name: str = "closed_loop_rollout"
                     ) -> ca.Function:
    """``step`` unrolled over ``n`` samples with ``mapaccum``.

    Inputs: initial (xp, xc, k), per-sample matrices (yr, noise, du: n columns), and
    the constant inputs (C, sched, pc, pp) as single columns, repeated inside the graph
    (not copied in from Python). Outputs as the step's, with n columns.
    """
    acc = step.mapaccum(f"{name}_acc", n, _N_STATE_INPUTS)
    first_const = _N_STATE_INPUTS + _N_SEQUENCES
    ins = [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(_N_STATE_INPUTS)]
    ins += [ca.MX.sym(step.name_in(i), step.size1_in(i), n)
            for i in range(_N_STATE_INPUTS, first_const)]
    ins += [ca.MX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(first_const, step.n_in())]
    args = ins[:first_const] + [ca.repmat(v, 1, n) for v in ins[first_const:]]
    return ca.Function(name, ins, acc(*args), step.name_in(), step.name_out())


@dataclass(frozen=True)
class SimulationOptions:
    """How to simulate. Noise (1 sigma, from the plant's transducers) and quantisation
    are off by default; ``seed`` makes noisy runs reproducible. ``initial_state`` is a
    design-model state (x1..x4, SI) mapped to the plant's; by default the plant starts
    at rest at the reference's first value, holding its own specimen force."""

    duration_s: float = 0.5
    substeps: int = 2
    noise: bool = False
    quantise: bool = False
    seed: int = 0
    initial_state: tuple[float, ...] | None = None
    compiled: bool = True
    check_feasibility: bool = True
    chunk: int = 1000

    def __post_init__(self) -> None:
        d = self.duration_s
        if isinstance(d, bool) or not isinstance(d, int | float) or not (math.isfinite(d)
                                                                         and d > 0):
            raise ValueError(f"duration_s must be a positive number of seconds, got {d!r}")
        if not (isinstance(self.substeps, int) and 1 <= self.substeps <= 100):
            raise ValueError(f"substeps must be an integer in 1..100, got {self.substeps!r}")
        if not (isinstance(self.chunk, int) and 1 <= self.chunk <= 100_000):
            raise ValueError(f"chunk must be an integer in 1..100000, got {self.chunk!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool) or self.seed < 0:
            raise ValueError(f"seed must be a non-negative integer, got {self.seed!r}")
        if self.initial_state is not None:
            try:
                x0 = tuple(float(v) for v in self.initial_state)
            except (TypeError, ValueError):
                raise ValueError(f"initial_state must hold 4 numbers x1..x4 (SI), got"
                                 f" {self.initial_state!r}") from None
            if len(x0) != 4 or not all(math.isfinite(v) for v in x0):
                raise ValueError(f"initial_state must hold 4 finite numbers x1..x4 (SI), got"
                                 f" {self.initial_state!r}")
            object.__setattr__(self, "initial_state", x0)


@dataclass(frozen=True)
class Metrics:
    """Tracking metrics; errors in the controlled output's sensor volts (displacement
    sensor volts as the paper reads them; load-cell volts in force control, extensometer
    volts in strain control) and in the output's SI unit ``output_unit`` (m, N or m/m):
    ``steady_state_peak_error_output``, ``rms_error_output`` and the peak as a fraction
    of the reference's range ``peak_error_fraction_of_range``.

    Over the steady-state window (the final 5 reference periods, or the final 20 % if
    aperiodic): the peak and RMS error and the static offset (mean error). The settling
    time is when the error last left the band max(2 x peak, 1 % of the span); 0 means it
    never did (the transient stayed inside the steady-state band).
    """

    steady_state_peak_error_V: float
    rms_error_V: float
    max_abs_u_V: float
    saturated_fraction: float
    settling_time_s: float
    window_s: float
    static_offset_V: float = 0.0
    transient_peak_error_V: float = 0.0
    output_unit: str = "m"
    steady_state_peak_error_output: float = 0.0
    rms_error_output: float = 0.0
    peak_error_fraction_of_range: float = 0.0

    def to_dict(self) -> dict[str, float]:
        """The numbers (the design file's ``predicted``); the unit is :attr:`output_unit`."""
        return {k: v for k, v in dataclasses.asdict(self).items() if k != "output_unit"}


@dataclass(frozen=True)
class SimulationResult:
    """A closed-loop run; arrays are indexed (signal, time).

    ``measured`` holds the signals the controller saw (position, pressure, spool,
    force[, strain]): with noise and quantisation as configured. ``error_m`` is the
    controlled output's error in its SI unit (``metrics.output_unit``: m in displacement
    control, N in force control (the specimen force), m/m in strain control; the name is
    displacement's, kept for the saved files).
    """

    t: np.ndarray
    x: np.ndarray
    u_cmd: np.ndarray
    u_applied: np.ndarray
    reference: np.ndarray
    error_m: np.ndarray
    schedule: np.ndarray
    velocity_estimate: np.ndarray
    measured: np.ndarray | None
    metrics: Metrics
    plant: str
    displacement_V_per_m: float
    state_names: tuple[str, ...] = field(default=())
    controller_state: np.ndarray | None = field(default=None, repr=False)
    #: With a cyclic pre-compensator: the reference the law was given (5, N), and the
    #: compensator's per-cycle record (``reference`` and ``error_m`` stay the test's).
    commanded_reference: np.ndarray | None = field(default=None, repr=False)
    cyclic: dict[str, Any] | None = field(default=None, repr=False)

    @property
    def error_V(self) -> np.ndarray:
        return self.error_m * self.displacement_V_per_m

    def to_dict(self) -> dict[str, Any]:
        return {"plant": self.plant, "samples": int(self.t.size),
                "duration_s": float(self.t[-1] + (self.t[1] - self.t[0])),
                "metrics": self.metrics.to_dict()}

    def save(self, path: str | Path) -> None:
        """Arrays to ``.npz`` (no pickles), with metrics as JSON inside."""
        arrays: dict[str, np.ndarray] = {
            "t": self.t, "x": self.x, "u_cmd": self.u_cmd, "u_applied": self.u_applied,
            "reference": self.reference, "error_m": self.error_m, "schedule": self.schedule,
            "velocity_estimate": self.velocity_estimate,
            "info": np.array(json.dumps(self.to_dict())),
        }
        if self.measured is not None:
            arrays["measured"] = self.measured
        np.savez_compressed(path, **arrays)  # type: ignore[arg-type]


def steady_state_window_s(reference: Reference, duration_s: float) -> float:
    """The steady-state window the metrics, the margin and the tuning use: the final 5
    reference periods, or the final 20 % of the run if they do not fit in 80 % of it
    (or the reference is aperiodic)."""
    period = reference.period_s
    return 5 * period if period and 5 * period <= 0.8 * duration_s else 0.2 * duration_s


def compute_metrics(t: np.ndarray, error_m: np.ndarray, u_cmd: np.ndarray, reference: Reference,
                    rig: Rig, mode: ControlMode | None = None) -> Metrics:
    """Metrics over :func:`steady_state_window_s` (final 5 periods, or final 20 %).

    ``error_m`` is the controlled output's error in its SI unit (m unless ``mode`` says).
    """
    mode = mode or ControlMode()
    T = t[1] - t[0]
    duration = t[-1] + T
    window = steady_state_window_s(reference, duration)
    sel = t >= duration - window - 1e-12
    volts = volts_per_output_unit(rig, mode)
    e_V = error_m * volts
    peak = float(np.max(np.abs(e_V[sel])))
    rms = float(np.sqrt(np.mean(e_V[sel] ** 2)))
    band = max(2 * peak, 0.01 * reference.span_m * volts)
    outside = np.nonzero(np.abs(e_V) > band)[0]
    settling = float(t[outside[-1]] + T) if outside.size else 0.0
    u_max = rig.limits.u_max_V
    return Metrics(
        steady_state_peak_error_V=peak,
        rms_error_V=rms,
        max_abs_u_V=float(np.max(np.abs(u_cmd))),
        saturated_fraction=float(np.mean(np.abs(u_cmd) > u_max)),
        settling_time_s=settling,
        window_s=float(window),
        static_offset_V=float(np.mean(e_V[sel])),
        transient_peak_error_V=float(np.max(np.abs(e_V[~sel]))) if (~sel).any() else peak,
        output_unit=mode.si_unit,
        steady_state_peak_error_output=peak / volts,
        rms_error_output=rms / volts,
        peak_error_fraction_of_range=peak / volts / reference.span_m if reference.span_m > 0
        else 0.0,
    )


#: Samples per call of the compiled loop (1 s at 5 kHz): a diverged run is stopped and
#: reported after at most this many samples.
LOOP_CHUNK = 5000


@functools.lru_cache(maxsize=64)
def _rollout(plant: PlantModel, structure: Any, rig: Rig, substeps: int, quantise: bool,
             chunk: int, use_compiled: bool
             ) -> tuple[ca.Function, CompiledLoop | None, BufferedFunction | None]:
    """The closed-loop step and how to run it: the step looped in compiled C, or (no
    compiler, or ``compiled`` off) its ``mapaccum`` rollout of ``chunk`` samples in
    CasADi's virtual machine."""
    step = _loop_step(plant, structure, rig, substeps, quantise)
    loop = compiled_loop(step, _N_STATE_INPUTS, _N_SEQUENCES) if use_compiled else None
    if loop is not None:
        return step, loop, None
    return step, None, BufferedFunction(rollout_function(step, chunk))


def simulation_loop_spec(rig: Rig, controller: Controller, plant: PlantModel,
                         options: SimulationOptions | None = None
                         ) -> tuple[ca.Function, int, int]:
    """What :func:`simulate` loops in C for these arguments, as ``(step, n_carry,
    n_sequences)``: for :func:`backstep.compile.compile_many` to build it beside others
    (default flags) before the run needs it."""
    options = options or SimulationOptions()
    structure: Any = controller.structure
    return (_loop_step(plant, structure, rig, options.substeps, options.quantise),
            _N_STATE_INPUTS, _N_SEQUENCES)


@functools.lru_cache(maxsize=64)
def _loop_step(plant: PlantModel, structure: Any, rig: Rig, substeps: int, quantise: bool
               ) -> ca.Function:
    """The step the compiled loop runs (one object per arguments: the compiled loop is
    found by it without hashing its graph again)."""
    return closed_loop_step_function(plant, structure, rig, substeps, quantise)


def _check_envelope(plant: PlantModel, xp: np.ndarray, t: np.ndarray) -> None:
    """Raise SimulationDiverged at the first column of ``xp`` (time ``t``) that is
    non-finite or outside the plant's divergence bounds."""
    bounds = plant.divergence_bounds
    if bounds.size:
        ok = bool((np.abs(xp) <= bounds[:, None]).all())  # NaN compares False: caught
    else:
        ok = bool(np.isfinite(xp).all())
    if ok:
        return
    bad = ~np.isfinite(xp).all(axis=0)
    if bounds.size:
        with np.errstate(invalid="ignore"):
            bad |= (np.abs(xp) > bounds[:, None]).any(axis=0)
    if bad.any():
        k = int(np.argmax(bad))
        col = xp[:, k]
        detail = ", ".join(f"{n}={v:.3g}" for n, v in zip(plant.state_names, col, strict=True))
        raise SimulationDiverged(
            f"closed loop diverged at t = {t[k]:.4g} s ({detail}); limits"
            f" {dict(zip(plant.state_names, plant.divergence_bounds.tolist(), strict=True))}"
        )


@dataclass(frozen=True)
class _Prepared:
    plant: PlantModel
    t: np.ndarray
    yr: np.ndarray
    noise: np.ndarray
    xp0: np.ndarray
    pc: np.ndarray


def _prepare(rig: Rig, controller: Controller, reference: Reference, plant: PlantModel | None,
             options: SimulationOptions) -> _Prepared:
    if not isinstance(rig, Rig):
        raise TypeError(f"rig: expected a Rig (backstep.rig), got {type(rig).__name__}")
    if not isinstance(controller, BacksteppingController | PIDController) and not all(
            hasattr(controller, a) for a in ("structure", "gain_vector", "schedule_vector",
                                             "parameters", "schedule")):
        raise TypeError(f"controller: expected a BacksteppingController, a PIDController or"
                        f" another Controller (backstep.controller), got"
                        f" {type(controller).__name__}")
    if not isinstance(reference, Reference):
        raise TypeError(f"reference: expected a Reference (backstep.reference), got"
                        f" {type(reference).__name__}")
    if plant is None:
        plant = default_plant(rig, controller)
    elif not isinstance(plant, PlantModel):
        raise TypeError(f"plant: expected a PlantModel, got {type(plant).__name__}")
    fs = rig.limits.sample_rate_Hz
    n = int(round(options.duration_s * fs))
    if n < 2:
        raise ValueError(f"duration_s = {options.duration_s:g} s is {n} sample(s) at {fs:g} Hz;"
                         f" expected at least 2 samples")
    per_sample = 8 * (2 * plant.n_states + 2 * len(controller.structure.state_names)
                      + 2 * plant.n_sensors + 16)
    if n * per_sample > MAX_SIMULATION_BYTES:
        raise ValueError(
            f"duration_s = {options.duration_s:g} s is {n:,} samples, about"
            f" {n * per_sample / 1024**3:.3g} GiB of results; expected at most"
            f" {MAX_SIMULATION_BYTES / 1024**3:g} GiB ({MAX_SIMULATION_BYTES // per_sample:,} samples):"
            f" simulate shorter runs")
    t = np.arange(n) / fs
    # The output's reference and its derivatives up to the law's relative degree.
    yr = reference.evaluate(t)[:controller.structure.n_ref]
    pc = controller.parameters(rig)
    if options.check_feasibility and isinstance(controller, BacksteppingController):
        # A periodic reference repeats: one period (plus a sample) decides feasibility.
        period = reference.period_s
        m = n if period is None else min(n, int(math.ceil(period * fs)) + 1)
        report = check_feasibility(controller.law, reference, pc, t[:m],
                                   rig.limits.u_max_V, rig.supply_pressure_Pa, yr=yr[:, :m],
                                   stroke_m=rig.actuator.stroke_m,
                                   sensor_full_scale=output_full_scale(rig, controller.mode))
        if not report.feasible:
            raise InfeasibleReference(report.message)
    if options.noise:
        noise = plant.sensor_noise[:, None] * np.random.default_rng(options.seed).standard_normal(
            (plant.n_sensors, n))
    else:
        noise = np.zeros((plant.n_sensors, n))
    if options.initial_state is None:
        xp0 = plant.rest_state(rest_position(controller, yr[:, 0], pc))
    else:
        xp0 = plant.initial_state(np.asarray(options.initial_state))
    return _Prepared(plant, t, yr, noise, xp0, pc)


def simulate(rig: Rig, controller: Controller, reference: Reference,
             plant: PlantModel | None = None, options: SimulationOptions | None = None,
             progress: Callable[[float], None] | None = None,
             input_offset: np.ndarray | None = None,
             plant_parameters: np.ndarray | None = None,
             cyclic: Any = None) -> SimulationResult:
    """Simulate the sampled-data closed loop with the fixed-step (RK4) integrator.

    ``plant`` defaults to the controller's own design model (its prediction).
    ``plant_parameters`` replaces the plant's parameter values for this run (a
    Monte-Carlo draw: the compiled rollout is reused; the plant's structure is not).
    ``input_offset`` (V, one value per sample) is added to the controller's command
    before the valve: an excitation or dither for identification experiments.
    ``cyclic`` (a :class:`backstep.cyclic.CyclicCompensator`, or its ``CyclicOff``)
    corrects the reference the law gets once per cycle from the measured output (the
    run is cut at the cycle boundaries; needs the compiled loop); the errors and
    metrics stay against ``reference``.

    Raises
    ------
    InfeasibleReference
        If the pure feedforward along the reference exceeds the limits (unless
        ``options.check_feasibility`` is off).
    SimulationDiverged
        If a state leaves the plant's envelope or becomes NaN/Inf.
    """
    options = options or SimulationOptions()
    if not isinstance(options, SimulationOptions):
        raise TypeError(f"options: expected SimulationOptions, got {type(options).__name__}")
    prep = _prepare(rig, controller, reference, plant, options)
    plant, t, yr = prep.plant, prep.t, prep.yr
    pp = np.asarray(plant.parameters if plant_parameters is None else plant_parameters, float)
    if pp.shape != plant.parameters.shape or not np.isfinite(pp).all():
        raise ValueError(f"plant_parameters: expected {plant.parameters.size} finite values"
                         f" ({', '.join(plant.parameter_names) or 'the plant order'}), got"
                         f" shape {pp.shape}")
    n = t.size
    chunk = min(options.chunk, n)
    structure: Any = controller.structure
    step, loop, call = _rollout(plant, structure, rig, options.substeps, options.quantise, chunk,
                                options.compiled)
    if loop is not None:
        # The compiled loop has no per-chunk graph: only the envelope check and the
        # progress report run between its calls (every LOOP_CHUNK samples at least).
        chunk = min(max(chunk, LOOP_CHUNK), n)
    du = np.zeros(n)
    if input_offset is not None:
        du = np.asarray(input_offset, dtype=float).ravel()
        if du.shape != (n,) or not np.isfinite(du).all():
            raise ValueError(f"input_offset: expected {n} finite values (one per sample), got"
                             f" shape {du.shape}")
    pad = 0 if loop is not None else (-n) % chunk  # the VM rollout runs whole chunks
    total = n + pad
    # Inputs and outputs as Fortran-ordered arrays: a chunk's columns are contiguous, so
    # the compiled loop reads and writes them in place.
    yr_p = np.asfortranarray(np.pad(yr, ((0, 0), (0, pad)), mode="edge") if pad else yr)
    run = cyclic.runner() if cyclic is not None else None
    out_row = measured_output_channel(controlled_mode(controller))
    starts = list(range(0, n if loop is not None else total, chunk))
    if run is not None:
        if loop is None:
            raise ValueError("cyclic: the per-cycle compensation needs the compiled loop"
                             " (a C compiler; options.compiled on)")
        yr_p = np.array(yr, order="F", copy=True)  # the commanded reference, per cycle
        starts = sorted(set(starts) | {int(b) for b in run.bounds(n)})
    noise_p = np.asfortranarray(np.pad(prep.noise, ((0, 0), (0, pad))) if pad else prep.noise)
    du_p = np.asfortranarray(np.pad(du, (0, pad)).reshape(1, -1) if pad else du.reshape(1, -1))
    consts = [np.asarray(controller.gain_vector(), float), np.asarray(controller.schedule_vector(),
                                                                     float),
              np.asarray(prep.pc, float), pp]
    nx, nxc = plant.n_states, step.size1_in("xc")
    X_next = np.zeros((nx, total), order="F")
    XC = np.zeros((nxc, total), order="F")
    K = np.zeros((1, total), order="F")
    U_cmd = np.zeros((1, total), order="F")
    U = np.zeros((1, total), order="F")
    V = np.zeros((1, total), order="F")
    Y = np.zeros((plant.n_measured, total), order="F")
    y0 = plant.sensor_matrix @ (np.asarray(plant.sensor_function()(prep.xp0, pp)
                                           ).ravel() + prep.noise[:, 0])
    xp = np.asarray(prep.xp0, float).copy()
    n_read = structure.step_function(rig).size1_in("y")  # the controller's own y (cached)
    xc0 = np.asarray(structure.initial_state(y0[:n_read], yr[:, 0]), float).ravel()
    xc = xc0.copy()
    if xc.size != nxc:
        raise ValueError(f"controller state: expected {nxc} entries, got {xc.size}")
    k = np.zeros(1)
    _check_envelope(plant, xp.reshape(-1, 1), t)
    for i_seg, k0 in enumerate(starts):
        # The compiled loop runs exactly the samples left; the VM rollout a whole chunk.
        m = min(chunk, n - k0) if loop is not None else chunk
        if run is not None:
            m = (starts[i_seg + 1] if i_seg + 1 < len(starts) else n) - k0
            yr_p[:, k0:k0 + m] = run.command(k0, k0 + m)
        sl = slice(k0, k0 + m)
        k[0] = float(k0)
        args = [xp, xc, k, yr_p[:, sl], noise_p[:, sl], du_p[:, sl], *consts]
        outs = [X_next[:, sl], XC[:, sl], K[:, sl], U_cmd[:, sl], U[:, sl], V[:, sl], Y[:, sl]]
        if loop is not None:
            loop(args, outs, m)
        else:
            assert call is not None
            call(args, outs)
        # X_next[:, j] is the state at sample j + 1; only the states inside the run count.
        _check_envelope(plant, X_next[:, k0:min(k0 + m, n - 1)], t[k0 + 1:])
        xp = X_next[:, k0 + m - 1].copy()
        xc = XC[:, k0 + m - 1].copy()
        if run is not None:
            run.observe(k0, k0 + m, Y[out_row, sl], yr[0, sl])  # the controlled output
        if progress is not None:
            progress(min(1.0, (k0 + m) / n))
    x = np.hstack([prep.xp0.reshape(-1, 1), X_next[:, : n - 1]])
    u_cmd, u, v_hat = U_cmd[0, :n].copy(), U[0, :n].copy(), V[0, :n].copy()
    for arr, name in ((u_cmd, "commanded input"), (v_hat, "velocity estimate")):
        if not np.isfinite(arr).all():
            kk = int(np.argmax(~np.isfinite(arr)))
            raise SimulationDiverged(f"{name} became non-finite at t = {t[kk]:.4g} s")
    rho = controller.schedule.factors(t)
    mode = controlled_mode(controller)
    error = output_trajectory(plant, mode, x, pp) - yr[0]
    return SimulationResult(
        t=t, x=x, u_cmd=u_cmd, u_applied=u, reference=yr, error_m=error, schedule=rho,
        velocity_estimate=v_hat, measured=np.ascontiguousarray(Y[:, :n]),
        metrics=compute_metrics(t, error, u_cmd, reference, rig, mode),
        plant=plant.name, displacement_V_per_m=rig.sensors.displacement_V_per_m,
        state_names=plant.state_names,
        controller_state=np.hstack([xc0.reshape(-1, 1), XC[:, : n - 1]]),
        commanded_reference=None if run is None else np.ascontiguousarray(yr_p[:, :n]),
        cyclic=None if cyclic is None else {**cyclic.to_dict(),
                                            **({} if run is None else run.record())},
    )


def simulate_cvodes(rig: Rig, controller: Controller, reference: Reference,
                    plant: PlantModel | None = None, options: SimulationOptions | None = None,
                    *, abstol: float = 1e-10, reltol: float = 1e-10,
                    max_num_steps: int = 100000) -> SimulationResult:
    """The same closed loop with cvodes over each hold interval (accuracy reference).

    States are scaled by the plant's ``state_scale`` inside the integrator; the
    tolerances apply to the scaled states. Slow (a Python loop): for tests and checks.
    """
    options = options or SimulationOptions()
    prep = _prepare(rig, controller, reference, plant, options)
    plant, t, yr, noise = prep.plant, prep.t, prep.yr, prep.noise
    rho = controller.schedule.factors(t)
    T = 1.0 / rig.limits.sample_rate_Hz
    xs = ca.SX.sym("xs", plant.n_states)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", plant.n_parameters)
    scale = ca.DM(plant.state_scale)
    ode = plant.rhs(xs * scale, u, p)[0] / scale
    integ = ca.integrator("cvodes_hold", "cvodes", {"x": xs, "u": u, "p": p, "ode": ode}, 0.0, T,
                          {"abstol": abstol, "reltol": reltol, "max_num_steps": max_num_steps})
    structure = controller.structure
    ctrl = structure.step_function(rig)
    nz = ca.SX.sym("noise", plant.n_sensors)
    meas = ca.Function("meas", [xs, p, nz],
                       [_measure(plant, xs, p, nz, options.quantise), plant.rhs(xs, 0, p)[2]])
    C = controller.gain_vector()
    pc = prep.pc
    n = t.size
    X = np.zeros((plant.n_states, n))
    U = np.zeros((3, n))
    Y = np.zeros((plant.n_measured, n))
    n_read = ctrl.size1_in("y")
    xp = prep.xp0.copy()
    xc = None
    for k in range(n):
        X[:, k] = xp
        y_m, v_true = meas(xp, plant.parameters, noise[:, k])
        y = np.asarray(y_m).ravel()
        if xc is None:
            xc = structure.initial_state(y[:n_read], yr[:, 0])
        xc_next, u_cmd, u_k, v_hat = ctrl(xc, y[:n_read], v_true, yr[:, k], rho[:, k], C, pc)
        try:
            xf = integ(x0=xp / plant.state_scale, u=u_k, p=plant.parameters)["xf"]
        except RuntimeError as exc:
            raise IntegratorFailure(f"cvodes failed at t = {t[k]:.4g} s: {exc}") from None
        # cvodes raises on failure (even with error_on_fail off); a status, where the
        # plugin reports one, and a finite result are checked as well.
        stats = integ.stats()
        xp = np.asarray(xf).ravel() * plant.state_scale
        if not stats.get("success", True) or not np.isfinite(xp).all():
            raise IntegratorFailure(f"cvodes failed at t = {t[k]:.4g} s: "
                                    f"{stats.get('return_status', 'non-finite state')}")
        xc = np.asarray(xc_next).ravel()
        U[:, k] = [float(u_cmd), float(u_k), float(v_hat)]
        Y[:, k] = y
    _check_envelope(plant, X, t)
    mode = controlled_mode(controller)
    error = output_trajectory(plant, mode, X, plant.parameters) - yr[0]
    return SimulationResult(
        t=t, x=X, u_cmd=U[0], u_applied=U[1], reference=yr, error_m=error, schedule=rho,
        velocity_estimate=U[2], measured=Y,
        metrics=compute_metrics(t, error, U[0], reference, rig, mode),
        plant=plant.name, displacement_V_per_m=rig.sensors.displacement_V_per_m,
        state_names=plant.state_names,
    )
