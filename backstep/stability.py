"""The stability margin of a sampled-data design, from its closed-loop transition matrix.

Along the steady-state orbit of the 5 kHz loop (plant, estimator, integral and command
history: the state z of one ``closed_loop_step``), a small deviation evolves as
``dz_(k+1) = J_k dz_k`` with ``J_k = d(step)/dz`` at sample k (CasADi AD). Over the
steady-state window (the final 5 reference periods, as the metrics use) the product
``Phi = J_(N-1) ... J_0`` is the window's transition matrix: for a periodic orbit its
eigenvalues are the loop's Floquet multipliers (to the window's length), and its
spectral radius ``r`` says how fast the slowest deviation dies out: the **decay rate**
``sigma = -ln(r) / (N T)`` (1/s). ``sigma > 0``: locally asymptotically stable along
the reference; ``sigma <= 0``: not. The product is formed in scaled coordinates (each
state over its typical magnitude) so that metres, pascals and volts stay comparable.

The **stability margin** of a design is that decay rate for the *margin loop*: every
gain times ``gain_scale`` (1.25) and ``extra_delay`` (1) more sample of computation
delay, started on the reference orbit (the design model's reference state at t = 0)
with its gains at full value (the reduction schedule shapes the start-up, not the
steady state the margin is about). A design that keeps ``sigma >= sigma_min`` there has at least 25 % gain margin
and one sample of phase (at the loop's crossover) in hand: the two things a test
engineer changes first (a stiffer specimen raises the loop gain; a slower DSP adds
delay). It is a local, trajectory-based margin: it holds along the reference it was
computed for.

Examples
--------
>>> from backstep.controller import BacksteppingController
>>> from backstep.paper import paper_reference
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> m = floquet_margin(rig, BacksteppingController(paper_case(1, rig)), paper_reference(rig))
>>> m.stable, m.decay_rate_per_s > 100
(True, True)
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from backstep.compile import map_columns
from backstep.controller import BacksteppingController, Controller, Schedule
from backstep.plant import PlantModel
from backstep.reference import Reference
from backstep.rig import Rig
from backstep.simulation import (
    SimulationDiverged,
    SimulationOptions,
    closed_loop_step_function,
    default_plant,
    noise_free_step,
    simulate,
    simulation_loop_spec,
    steady_state_window_s,
)

__all__ = ["StabilityMargin", "floquet_margin", "floquet_builds", "transition_spectrum",
           "loop_jacobian_function", "state_scale", "margin_controller", "GAIN_SCALE",
           "EXTRA_DELAY", "SIGMA_MIN_PER_S"]

#: The margin loop: gains times this ...
GAIN_SCALE = 1.25
#: ... and this many more samples of computation delay.
EXTRA_DELAY = 1
#: The decay rate the margin loop must keep (1/s): a deviation shrinks by e in 50 ms.
SIGMA_MIN_PER_S = 20.0


@dataclass(frozen=True)
class StabilityMargin:
    """Decay rate of deviations from the steady-state orbit (see the module docstring)."""

    decay_rate_per_s: float
    spectral_radius: float
    window_s: float
    gain_scale: float
    extra_delay_samples: int
    plant: str
    max_abs_u_V: float = math.nan
    saturated_fraction: float = 0.0
    diverged: bool = False
    note: str = ""

    @property
    def stable(self) -> bool:
        """Deviations decay, and the loop does not live on the valve limit."""
        return not self.diverged and self.decay_rate_per_s > 0 and self.saturated_fraction == 0

    def meets(self, sigma_min_per_s: float) -> bool:
        return self.stable and self.decay_rate_per_s >= sigma_min_per_s

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["stable"] = self.stable
        if not math.isfinite(d["decay_rate_per_s"]):
            d["decay_rate_per_s"] = None
        if not math.isfinite(d["spectral_radius"]):
            d["spectral_radius"] = None
        return d


def state_scale(plant: PlantModel, controller: Controller) -> np.ndarray:
    """Typical magnitudes of the closed loop's state (plant, then controller)."""
    return np.r_[plant.state_scale, controller.structure.state_scale]


@functools.lru_cache(maxsize=64)
def loop_jacobian_function(plant: PlantModel, structure: Any, rig: Rig, saturate: bool = True
                           ) -> ca.Function:
    """``loop_jacobian(xp, xc, k, yr, C, sched, pc, pp) -> J``: d(step)/d(xp, xc)."""
    step = closed_loop_step_function(plant, structure, rig, saturate=saturate)
    sym, out = noise_free_step(step)
    z = ca.vertcat(sym["xp"], sym["xc"])
    J = ca.densify(ca.jacobian(ca.vertcat(out[0], out[1]), z))
    return ca.Function("loop_jacobian", list(sym.values()), [J], list(sym), ["J"])


def transition_spectrum(jacobians: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """Eigenvalues of the product of the (nz, nz, N) Jacobians, in scaled coordinates.

    The product is renormalised as it grows or shrinks; the eigenvalues returned are of
    the true product (their moduli may be far below 1e-300 only if the loop is that
    stable: then they underflow to 0, which is stable too).
    """
    nz, _, n = jacobians.shape
    D = np.asarray(scale, dtype=float)
    # D^-1 J_k D for every k at once, as C-contiguous (nz, nz) blocks: the same products and
    # the same layout per block as one at a time, so the same bits, at half the time.
    blocks = np.ascontiguousarray(
        (jacobians * (D[None, :] / D[:, None])[:, :, None]).transpose(2, 0, 1))
    P = np.eye(nz)
    magnitude = np.empty_like(P)
    log_scale = 0.0
    for k in range(n):
        P = blocks[k] @ P
        s = float(np.abs(P, out=magnitude).max())
        if not math.isfinite(s):
            return np.full(nz, np.inf)
        if s > 0:
            P /= s
            log_scale += math.log(s)
    ev = np.linalg.eigvals(P)
    if log_scale >= 700:  # beyond float range: infinite moduli (complex * inf gives NaN)
        return np.where(ev == 0, 0.0, np.inf).astype(complex)
    with np.errstate(under="ignore"):
        return ev * math.exp(log_scale)


def margin_controller(controller: BacksteppingController, gain_scale: float = GAIN_SCALE,
                      extra_delay: int = EXTRA_DELAY) -> BacksteppingController:
    """The margin loop's controller: every gain scaled, more computation delay."""
    return dataclasses.replace(controller.with_gains(np.asarray(controller.gains) * gain_scale),
                               delay_samples=controller.delay_samples + extra_delay)


def _margin_loop(rig: Rig, controller: BacksteppingController, plant: PlantModel | None,
                 gain_scale: float, extra_delay: int
                 ) -> tuple[BacksteppingController, PlantModel]:
    """The loop :func:`floquet_margin` runs (and :func:`floquet_builds` compiles): the
    controller with its gains scaled and delay added, on ``plant`` or the default one."""
    ctrl = margin_controller(controller, gain_scale, extra_delay) \
        if (gain_scale != 1.0 or extra_delay) else controller
    return ctrl, plant or default_plant(rig, ctrl)


def _window_samples(t: np.ndarray, fs: float, window_s: float) -> np.ndarray:
    """The indices of the samples of ``t`` in the final ``window_s`` of the run."""
    return np.nonzero(t >= t[-1] + 1 / fs - window_s - 1e-12)[0]


def floquet_builds(rig: Rig, controller: BacksteppingController, reference: Reference,
                   plant: PlantModel | None = None, *, gain_scale: float = 1.0,
                   extra_delay: int = 0, duration_s: float = 0.5
                   ) -> tuple[list[tuple[ca.Function, int, int]], list[tuple[ca.Function, int]]]:
    """What :func:`floquet_margin` compiles for the same arguments: its run's C loop and the
    window's Jacobian map, as ``(loops, maps)`` for :func:`backstep.compile.compile_many`
    (default flags), so that a batch can build them beside others."""
    ctrl, plant = _margin_loop(rig, controller, plant, gain_scale, extra_delay)
    fs = rig.limits.sample_rate_Hz
    t = np.arange(int(round(duration_s * fs))) / fs
    if t.size < 2:
        return [], []
    # The window as the run's metrics cut it.
    n = _window_samples(t, fs, steady_state_window_s(reference, t[-1] + (t[1] - t[0]))).size
    loop = simulation_loop_spec(rig, ctrl, plant, SimulationOptions(duration_s=duration_s))
    return [loop], [(loop_jacobian_function(plant, ctrl.structure, rig, False), n)]


def floquet_margin(rig: Rig, controller: BacksteppingController, reference: Reference,
                   plant: PlantModel | None = None, *, gain_scale: float = 1.0,
                   extra_delay: int = 0, duration_s: float = 0.5,
                   initial_state: tuple[float, ...] | None = None,
                   compiled: bool = True) -> StabilityMargin:
    """Decay rate of the loop along ``reference`` (with scaled gains and extra delay).

    ``initial_state`` None: the margin loop's definition (start on the orbit, no
    reduction schedule); a state (x1..x4): start there with the design's schedule.
    Simulates the loop (noise off) for ``duration_s``, forms the transition matrix of
    the final 5 reference periods (or the final 20 % of an aperiodic reference) and
    returns its decay rate. The Jacobians are those of the unsaturated loop (the valve
    limit would cut the feedback it linearises); a loop that saturates in the window is
    reported so (``saturated_fraction``, not ``stable``), one that diverges as such.
    ``compiled=False`` evaluates in CasADi's VM (for one-off checks: no gcc run).
    """
    if not isinstance(controller, BacksteppingController):
        raise TypeError("controller: expected a BacksteppingController")
    ctrl, plant = _margin_loop(rig, controller, plant, gain_scale, extra_delay)
    if initial_state is None:
        from backstep.law import reference_state

        ctrl = ctrl.with_gains(ctrl.gain_vector(), Schedule())
        yr0 = reference.evaluate(np.array([0.0]))
        xr, _ = reference_state(ctrl.law, yr0, ctrl.parameters(rig))
        initial_state = tuple(float(v) for v in xr[int(ctrl.integral):, 0])
    opts = SimulationOptions(duration_s=duration_s, initial_state=initial_state,
                             check_feasibility=False, compiled=compiled)
    try:
        res = simulate(rig, ctrl, reference, plant=plant, options=opts)
    except SimulationDiverged as exc:
        return StabilityMargin(-math.inf, math.inf, 0.0, gain_scale, extra_delay, plant.name,
                               diverged=True, note=str(exc))
    fs = rig.limits.sample_rate_Hz
    sel = _window_samples(res.t, fs, res.metrics.window_s)
    n = sel.size
    assert res.controller_state is not None
    jac = loop_jacobian_function(plant, ctrl.structure, rig, False)
    k = sel.astype(float).reshape(1, -1)
    args = (res.x[:, sel], res.controller_state[:, sel], k, res.reference[:, sel],
            ctrl.gain_vector(), ctrl.schedule_vector(), ctrl.parameters(rig), plant.parameters)
    J = map_columns(jac, *args)[0] if compiled else np.asarray(jac.map(n)(*args))
    nz = res.x.shape[0] + res.controller_state.shape[0]
    jacobians = np.asarray(J).reshape(nz, n, nz).transpose(0, 2, 1)
    ev = transition_spectrum(jacobians, state_scale(plant, ctrl))
    r = float(np.max(np.abs(ev)))
    sigma = -math.log(r) / (n / fs) if r > 0 else math.inf
    if not math.isfinite(r):
        sigma = -math.inf
    u_w = res.u_cmd[sel]
    return StabilityMargin(sigma, r, n / fs, gain_scale, extra_delay, plant.name,
                           max_abs_u_V=float(np.max(np.abs(u_w))),
                           saturated_fraction=float(np.mean(np.abs(u_w) > rig.limits.u_max_V)))
