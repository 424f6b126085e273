"""Gains C1..C4 and the reduction schedule by an NLP (CasADi nlpsol + IPOPT).

The problem, single shooting through the sampled-data closed loop of
:mod:`backstep.simulation` (the same step Function the simulator compiles):

* decision variables ``theta = (log(C_i / 1000), rho0_i, T_r / 10 ms)``, so every
  variable is O(1) for IPOPT; bounds keep C_i in [C_min, C_max] (C_max defaults to
  2 pi fs / 20, 1,571 1/s at 5 kHz: the usual rule for emulating a continuous-time design
  digitally is to sample 20 times faster than the loop; faster gains were seen to make
  the sampled loop slowly unstable beyond the NLP's horizon), rho0 in [0.05, 1] and T_r
  in [1, 100] ms;
* objective: the mean over scenarios of the squared tracking error, in displacement
  volts, over the steady-state window (the final 5 reference periods), plus a tenth
  of it over the transient. Squared error rather than the peak: it is smooth, and
  its minimiser also lowers the peak (the peak is reported and re-simulated). A
  ``peak`` objective (epigraph variable gamma with -gamma <= e_k <= gamma over the
  window) is available;
* constraints: |u(t_k)| <= u_max at every sample of every scenario, on the command
  *before* the saturation, so the limit holds with the saturation inactive;
* scenarios (robust tuning): plant parameter perturbations (beta_e, M, tau, b), a
  specimen-model mismatch, a one-sample computation delay and a fixed sensor-noise
  realisation, each a rollout of the same graph with other numbers. A gain set that
  only works without noise or delay does badly in those rollouts.

Gradients are exact (CasADi AD through the rollout); IPOPT uses a limited-memory
Hessian by default (``hessian="exact"`` is available).

Examples
--------
>>> from backstep.paper import paper_initial_state, paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> from backstep.controller import BacksteppingController
>>> ctrl = BacksteppingController(paper_case(1, rig))
>>> res = tune(rig, ctrl, paper_reference(rig), TuningOptions(duration_s=0.1),
...            initial_state=paper_initial_state(rig))
>>> res.status, res.objective < res.objective_start
('Solve_Succeeded', True)
>>> bool(max(abs(res.resimulation.u_cmd)) <= rig.limits.u_max_V)
True
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep.controller import BacksteppingController, Schedule
from backstep.models import design_plant, second_order_valve_plant
from backstep.reference import InfeasibleReference, Reference, check_feasibility
from backstep.rig import RIG_PARAMETERS, Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    SimulationResult,
    closed_loop_step_function,
    rollout_function,
    simulate,
)
from backstep.specimen import ScaledSpecimen, SpecimenModel

__all__ = ["Scenario", "TuningOptions", "TuningResult", "TuningFailed", "tune",
           "robust_scenarios", "TuningProblem", "build_problem"]

Objective = Literal["ise", "peak"]


class TuningFailed(RuntimeError):
    """IPOPT did not converge, or the optimum failed its re-simulation."""

    def __init__(self, message: str, status: str = "", stats: dict[str, Any] | None = None):
        super().__init__(message)
        self.status = status
        self.stats = stats or {}


@dataclass(frozen=True)
class Scenario:
    """One rollout of the robust problem: what the plant is, and what disturbs it.

    ``valve_damping_ratio`` set: the valve is second order (unmodelled dynamics), with
    that damping and the natural frequency that keeps the model's low-frequency lag,
    ``omega_n = 2 zeta / tau``.
    """

    name: str
    parameter_scale: dict[str, float] = field(default_factory=dict)
    specimen_scale: float = 1.0
    delay_samples: int = 0
    noise: bool = False
    valve_damping_ratio: float | None = None
    weight: float = 1.0

    def __post_init__(self) -> None:
        unknown = set(self.parameter_scale) - set(RIG_PARAMETERS)
        if unknown:
            raise ValueError(f"Scenario.parameter_scale: unknown {sorted(unknown)}")
        if self.delay_samples not in (0, 1):
            raise ValueError("Scenario.delay_samples must be 0 or 1")
        if self.valve_damping_ratio is not None and not 0 < self.valve_damping_ratio < 2:
            raise ValueError("Scenario.valve_damping_ratio must be in (0, 2)")
        if not (self.weight > 0 and self.specimen_scale > 0):
            raise ValueError("Scenario.weight and specimen_scale must be positive")


NOMINAL = (Scenario("nominal"),)


def robust_scenarios() -> tuple[Scenario, ...]:
    """The default robust set: nominal; a second-order valve (unmodelled dynamics,
    damping 0.7); a one-sample computation delay; sensor noise; softer oil with a
    heavier mass; a stiffer specimen than its model."""
    return (
        Scenario("nominal"),
        Scenario("second-order valve, zeta 0.7", valve_damping_ratio=0.7),
        Scenario("one-sample delay", delay_samples=1),
        Scenario("sensor noise", noise=True),
        Scenario("beta_e -20 %, M +15 %", {"bulk_modulus_Pa": 0.8, "mass_kg": 1.15}),
        Scenario("specimen +15 % stiffer", specimen_scale=1.15),
    )


@dataclass(frozen=True)
class TuningOptions:
    """Options of the tuning NLP (SI units)."""

    duration_s: float = 0.25
    scenarios: tuple[Scenario, ...] = NOMINAL
    objective: Objective = "ise"
    C_min: float = 50.0
    C_max: float | None = None
    C_start: tuple[float, ...] | None = None
    tune_schedule: bool = True
    schedule_start: Schedule = Schedule((0.3, 0.3, 0.3, 0.3), 0.02, "smoothstep", "all")
    max_iter: int = 200
    hessian: Literal["limited-memory", "exact"] = "limited-memory"
    tol: float = 1e-6
    acceptable_tol: float = 1e-3
    seed: int = 0
    u_margin: float = 0.98
    compile: Literal["none", "O0", "O1"] = "none"
    ipopt_options: dict[str, Any] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.duration_s > 0:
            raise ValueError("TuningOptions.duration_s must be positive")
        if not self.scenarios:
            raise ValueError("TuningOptions.scenarios must not be empty")
        if self.objective not in ("ise", "peak"):
            raise ValueError("TuningOptions.objective must be 'ise' or 'peak'")
        if self.hessian not in ("limited-memory", "exact"):
            raise ValueError("TuningOptions.hessian must be 'limited-memory' or 'exact'")
        if not 0 < self.u_margin <= 1:
            raise ValueError("TuningOptions.u_margin must be in (0, 1]")
        if self.compile not in ("none", "O0", "O1"):
            raise ValueError("TuningOptions.compile must be 'none', 'O0' or 'O1'")


@dataclass(frozen=True)
class TuningProblem:
    """The NLP's pieces, for inspection and tests (objective and gradient Functions)."""

    objective: ca.Function  # theta -> J
    constraints: ca.Function  # theta -> u (all samples, all scenarios)
    theta0: np.ndarray
    lbx: np.ndarray
    ubx: np.ndarray
    u_limit: float
    n_samples: int
    window: np.ndarray
    decode: Callable[[np.ndarray], tuple[np.ndarray, Schedule]]
    errors: ca.Function  # theta -> e (V), all samples, all scenarios


@dataclass(frozen=True)
class TuningResult:
    """An optimised design, re-simulated. Never built from a failed solve."""

    gains: tuple[float, ...]
    schedule: Schedule
    objective: float
    objective_start: float
    u_margin_V: dict[str, float]
    status: str
    iterations: int
    wall_time_s: float
    resimulation: SimulationResult
    scenarios: tuple[str, ...]
    stats: dict[str, Any] = field(repr=False, default_factory=dict)
    gain_names: tuple[str, ...] = ("C1", "C2", "C3", "C4")

    def to_dict(self) -> dict[str, Any]:
        return {
            "gains": dict(zip(self.gain_names, self.gains, strict=True)),
            "schedule": self.schedule.to_dict(),
            "objective": self.objective,
            "objective_start": self.objective_start,
            "u_margin_V": self.u_margin_V,
            "ipopt_status": self.status,
            "iterations": self.iterations,
            "wall_time_s": self.wall_time_s,
            "scenarios": list(self.scenarios),
            "resimulated": self.resimulation.metrics.to_dict(),
        }


def _scaled_specimen(spec: SpecimenModel, scale: float) -> SpecimenModel:
    if scale == 1.0:
        return spec
    return ScaledSpecimen(valid_range_m=spec.valid_range_m, base=spec, scale=scale,
                          pivot_m=0.5 * sum(spec.valid_range_m))


def _scenario_plant(rig: Rig, controller: BacksteppingController, sc: Scenario) -> Any:
    model = controller.model
    names = model.parameter_names
    pp = controller.parameters(rig).copy()
    for name, factor in sc.parameter_scale.items():
        if name in names:
            pp[names.index(name)] *= factor
    spec_sc = _scaled_specimen(controller.specimen, sc.specimen_scale)
    if sc.valve_damping_ratio is None:
        return design_plant(rig, spec_sc, model, pp)
    return second_order_valve_plant(rig, spec_sc, model, pp, sc.valve_damping_ratio)


def build_problem(rig: Rig, controller: BacksteppingController, reference: Reference,
                  options: TuningOptions, *,
                  initial_state: tuple[float, ...] | None = None) -> TuningProblem:
    """Assemble the single-shooting NLP (no solve) for the controller's structure."""
    if not isinstance(controller, BacksteppingController):
        raise TypeError(f"controller: expected a BacksteppingController, got"
                        f" {type(controller).__name__}")
    st = controller.structure
    ng = st.n_gains
    fs = rig.limits.sample_rate_Hz
    n = int(round(options.duration_s * fs))
    t = np.arange(n) / fs
    yr = reference.evaluate(t)
    period = reference.period_s
    window = t >= (t[-1] + 1 / fs - (5 * period if period and 5 * period < 0.8 * t[-1]
                                     else 0.3 * t[-1])) - 1e-12
    C_max = options.C_max or 2 * math.pi * fs / 20
    C_start = np.asarray(options.C_start if options.C_start is not None else controller.gains,
                         dtype=float)
    if C_start.size != ng:
        raise ValueError(f"TuningOptions.C_start: expected {ng} gains ({', '.join(st.gain_names)}),"
                         f" got {C_start.size}")
    schedule_start = options.schedule_start.resized(ng)
    th = ca.MX.sym("theta", 2 * ng + 1)
    C = 1000.0 * ca.exp(th[:ng])
    sched = ca.vertcat(th[ng:2 * ng], th[2 * ng] * 0.01, 1.0)
    if not options.tune_schedule:
        sched = ca.DM(np.r_[schedule_start.rho0, schedule_start.duration_s,
                            float(schedule_start.shape == "smoothstep")]) \
            if schedule_start.active else ca.DM(np.r_[np.ones(ng), 0.0, 0.0])
    sd = rig.sensors.displacement_V_per_m
    pc = controller.parameters(rig)
    weights = np.where(window, 1.0, 0.1) / max(window.sum(), 1)
    rng = np.random.default_rng(options.seed)
    J: Any = 0
    us: list[Any] = []
    es: list[Any] = []
    total_w = sum(sc.weight for sc in options.scenarios)
    for sc in options.scenarios:
        plant = _scenario_plant(rig, controller, sc)
        ctrl = dataclasses.replace(controller, delay_samples=sc.delay_samples)
        step = closed_loop_step_function(plant, ctrl, rig, substeps=2, saturate=False)
        roll = rollout_function(step, n, f"tuning_rollout_{len(us)}")
        ppl = plant.parameters
        if initial_state is None:
            x0 = plant.rest_state(float(yr[0, 0]))
        else:
            x0 = plant.initial_state(np.asarray(initial_state, dtype=float))
        y0 = np.asarray(plant.rhs(x0, 0, ppl)[1]).ravel()
        xc0 = ctrl.structure.initial_state(y0, yr[:, 0])
        noise = (plant.sensor_noise[:, None] * rng.standard_normal((plant.n_sensors, n))
                 if sc.noise else np.zeros((plant.n_sensors, n)))
        out = roll(x0, xc0, 0.0, yr, noise, np.zeros((1, n)), C, sched, pc, ppl)
        xs = out[0]
        x1 = ca.horzcat(x0[0], xs[0, :-1])
        e = (x1 - yr[0:1, :]) * sd
        es.append(e.T)
        us.append(out[3].T)
        J = J + sc.weight / total_w * ca.dot(ca.DM(weights), (e**2).T)
    theta0 = np.r_[np.log(C_start / 1000.0),
                   schedule_start.rho0 if schedule_start.active else [1.0] * ng,
                   max(schedule_start.duration_s, 0.001) / 0.01]
    lbx = np.r_[[math.log(options.C_min / 1000.0)] * ng, [0.05] * ng, 0.1]
    ubx = np.r_[[math.log(C_max / 1000.0)] * ng, [1.0] * ng, 10.0]
    if not options.tune_schedule:
        lbx[ng:] = ubx[ng:] = theta0[ng:]
    theta0 = np.clip(theta0, lbx, ubx)

    def decode(theta: np.ndarray) -> tuple[np.ndarray, Schedule]:
        theta = np.asarray(theta, dtype=float).ravel()
        gains = 1000.0 * np.exp(theta[:ng])
        if not options.tune_schedule:
            return gains, schedule_start
        rho0 = tuple(float(min(1.0, max(r, 0.05))) for r in theta[ng:2 * ng])
        return gains, Schedule(rho0, float(theta[2 * ng] * 0.01), "smoothstep", "all")

    return TuningProblem(
        objective=ca.Function("tuning_objective", [th], [J], ["theta"], ["J"]),
        constraints=ca.Function("tuning_u", [th], [ca.vertcat(*us)], ["theta"], ["u"]),
        errors=ca.Function("tuning_errors", [th], [ca.vertcat(*es)], ["theta"], ["e"]),
        theta0=theta0, lbx=lbx, ubx=ubx, u_limit=options.u_margin * rig.limits.u_max_V,
        n_samples=n, window=window, decode=decode,
    )


def tune(rig: Rig, controller: BacksteppingController, reference: Reference,
         options: TuningOptions | None = None, *,
         initial_state: tuple[float, ...] | None = None,
         progress: Callable[[str], None] | None = None) -> TuningResult:
    """Tune gains and schedule; re-simulate the optimum with :func:`backstep.simulation.simulate`.

    ``controller`` fixes the structure (design model, integral action, estimator, force
    feedback) and the starting gains.

    Raises
    ------
    InfeasibleReference
        If the pure feedforward along the reference already violates the limit.
    TuningFailed
        If IPOPT does not converge, or the re-simulation violates the limit.
    """
    options = options or TuningOptions()
    say = progress or (lambda _m: None)
    t_start = time.perf_counter()
    fs = rig.limits.sample_rate_Hz
    st = controller.structure
    ng = st.n_gains
    t_chk = np.arange(int(round(options.duration_s * fs))) / fs
    report = check_feasibility(controller.law, reference, controller.parameters(rig), t_chk,
                               options.u_margin * rig.limits.u_max_V, rig.supply_pressure_Pa)
    if not report.feasible:
        raise InfeasibleReference(report.message)
    say(f"building the NLP: {len(options.scenarios)} scenario(s),"
        f" {int(round(options.duration_s * fs))} samples each")
    prob = build_problem(rig, controller, reference, options, initial_state=initial_state)
    th = ca.MX.sym("theta", 2 * ng + 1)
    J0 = float(prob.objective(prob.theta0))
    # Scaling: objective relative to the starting design, inputs relative to the limit,
    # so that IPOPT sees O(1) numbers (the raw objective is ~1e-3 V^2).
    g = prob.constraints(th) / rig.limits.u_max_V
    objective = prob.objective(th) / J0
    x = th
    lim = prob.u_limit / rig.limits.u_max_V
    n_u = g.shape[0]
    lbg = -lim * np.ones(g.shape[0])
    ubg = lim * np.ones(g.shape[0])
    if options.objective == "peak":
        gamma = ca.MX.sym("gamma")
        e = prob.errors(th)
        win = np.tile(prob.window, len(options.scenarios))
        e_w = e[np.nonzero(win)[0].tolist()] / math.sqrt(J0)
        g = ca.vertcat(g, e_w - gamma, e_w + gamma)
        lbg = np.r_[lbg, -np.inf * np.ones(e_w.shape[0]), np.zeros(e_w.shape[0])]
        ubg = np.r_[ubg, np.zeros(e_w.shape[0]), np.inf * np.ones(e_w.shape[0])]
        objective = gamma**2 + 1e-3 * objective
        x = ca.vertcat(th, gamma)
    ipopt = {
        "max_iter": options.max_iter,
        "tol": options.tol,
        # The schedule moves only the transient, so the objective is flat in some
        # directions: accept a point whose optimality error stalls near 1e-3.
        "acceptable_tol": options.acceptable_tol,
        "acceptable_iter": 5,
        "hessian_approximation": options.hessian,
        "print_level": 0,
        "sb": "yes",
        **options.ipopt_options,
    }
    # No jit: compiling this graph took ~40 s here against ~5 s of solving in the VM.
    # Trial steps into unstable gains give NaN rollouts; IPOPT backtracks from them, so
    # CasADi's per-evaluation warnings are noise here.
    nlp_opts: dict[str, Any] = {"ipopt": ipopt, "print_time": False, "show_eval_warnings": False}
    if progress is not None and not options.ipopt_options.get("print_level"):
        ipopt["print_level"] = 0
        printer = _IterationPrinter(x.shape[0], g.shape[0], say, n_u=n_u)
        nlp_opts["iteration_callback"] = printer
    solver = ca.nlpsol("tuning", "ipopt", {"x": x, "f": objective, "g": g}, nlp_opts)
    if options.compile != "none":
        solver = _compiled_solver(solver, nlp_opts, options.compile, say)
    x0 = prob.theta0
    lbx, ubx = prob.lbx, prob.ubx
    if options.objective == "peak":
        e0 = np.asarray(prob.errors(prob.theta0)).ravel() / math.sqrt(J0)
        x0 = np.r_[x0, np.max(np.abs(e0)) + 1e-6]
        lbx, ubx = np.r_[lbx, 0.0], np.r_[ubx, np.inf]
    say("solving with IPOPT")
    sol = solver(x0=x0, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
    stats = solver.stats()
    status = str(stats.get("return_status", "unknown"))
    if not stats.get("success", False):
        raise TuningFailed(f"IPOPT did not converge: {status} after {stats.get('iter_count')}"
                           f" iterations", status, _plain(stats))
    theta = np.asarray(sol["x"]).ravel()[:2 * ng + 1]
    gains, schedule = prob.decode(theta)
    u_all = np.asarray(prob.constraints(theta)).ravel().reshape(len(options.scenarios), -1)
    margins = {sc.name: float(rig.limits.u_max_V - np.max(np.abs(u_all[i])))
               for i, sc in enumerate(options.scenarios)}
    say("re-simulating the optimum with the simulator")
    ctrl = controller.with_gains(gains, schedule)
    res = simulate(rig, ctrl, reference, options=SimulationOptions(
        duration_s=options.duration_s, initial_state=initial_state))
    if np.max(np.abs(res.u_cmd)) > rig.limits.u_max_V:
        raise TuningFailed(f"re-simulation violates the limit: max |u| = "
                           f"{np.max(np.abs(res.u_cmd)):.4g} V > {rig.limits.u_max_V:g} V",
                           status, _plain(stats))
    # Beyond the horizon: a slowly growing mode does not show within it. Four horizons
    # must keep the limit and not grow the steady-state error.
    try:
        long = simulate(rig, ctrl, reference, options=SimulationOptions(
            duration_s=4 * options.duration_s, initial_state=initial_state))
    except SimulationDiverged as exc:
        raise TuningFailed(f"the optimum diverges beyond the NLP horizon: {exc}", status,
                           _plain(stats)) from None
    if (np.max(np.abs(long.u_cmd)) > rig.limits.u_max_V
            or long.metrics.steady_state_peak_error_V > 2 * res.metrics.steady_state_peak_error_V
            + 1e-6):
        raise TuningFailed(
            f"the optimum is not stable beyond the NLP horizon: over {4 * options.duration_s:g} s"
            f" max |u| = {np.max(np.abs(long.u_cmd)):.4g} V, steady-state peak"
            f" {long.metrics.steady_state_peak_error_V:.3g} V (within the horizon"
            f" {res.metrics.steady_state_peak_error_V:.3g} V); lower C_max or tune robustly",
            status, _plain(stats))
    return TuningResult(
        gains=tuple(float(g) for g in gains),  # type: ignore[arg-type]
        schedule=schedule,
        objective=float(prob.objective(theta)),
        objective_start=J0,
        u_margin_V=margins,
        status=status,
        iterations=int(stats.get("iter_count", -1)),
        wall_time_s=time.perf_counter() - t_start,
        resimulation=res,
        scenarios=tuple(sc.name for sc in options.scenarios),
        stats=_plain(stats),
        gain_names=st.gain_names,
    )
def _compiled_solver(solver: ca.Function, nlp_opts: dict[str, Any], level: str,
                     say: Callable[[str], None]) -> ca.Function:
    """The same NLP with its functions as compiled C, cached by the generated source.

    Measured on the paper rig (6 scenarios): the generated C is 7 MB; gcc -O0 takes ~10 s
    and solves in ~4 s, -O1 ~45 s and ~2 s, against ~8.5 s in the VM. Worth it when the
    same problem is solved again (the library is reused from the cache).
    """
    import contextlib
    import tempfile
    from pathlib import Path

    from backstep.compile import shared_library

    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "tuning_nlp.c"
        with contextlib.chdir(tmp):  # generate_dependencies writes to the working folder
            solver.generate_dependencies(src.name)
        say(f"compiling the NLP with gcc -{level} (cached once built)")
        so = shared_library(src, "tuning_nlp", (f"-{level}",))
    if so is None:
        return solver
    return ca.nlpsol("tuning", "ipopt", str(so), nlp_opts)


class _IterationPrinter(ca.Callback):
    """IPOPT iteration callback: one progress line per iteration."""

    def __init__(self, nx: int, ng: int, say: Callable[[str], None], n_u: int):
        ca.Callback.__init__(self)
        self.nx, self.ng, self.say, self.k, self.n_u = nx, ng, say, 0, n_u
        self.construct("tuning_progress", {})

    def get_n_in(self) -> int:
        return ca.nlpsol_n_out()

    def get_n_out(self) -> int:
        return 1

    def get_name_in(self, i: int) -> str:
        return ca.nlpsol_out(i)

    def get_name_out(self, i: int) -> str:
        return "ret"

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        name = ca.nlpsol_out(i)
        if name == "f":
            return ca.Sparsity.scalar()
        if name in ("x", "lam_x"):
            return ca.Sparsity.dense(self.nx)
        if name in ("g", "lam_g"):
            return ca.Sparsity.dense(self.ng)
        return ca.Sparsity(0, 0)

    def eval(self, arg: list[Any]) -> list[Any]:
        names = [ca.nlpsol_out(i) for i in range(ca.nlpsol_n_out())]
        f = float(arg[names.index("f")])
        g = np.asarray(arg[names.index("g")]).ravel()
        self.say(f"  IPOPT iteration {self.k:3d}: objective {f:.4g} (relative to the start),"
                 f" max |u|/u_max {np.max(np.abs(g[: self.n_u])) if g.size else 0:.3f}")
        self.k += 1
        return [0]


def _plain(stats: dict[str, Any]) -> dict[str, Any]:
    out = {}
    for k, v in stats.items():
        if isinstance(v, bool | int | float | str):
            out[k] = v
    return out
