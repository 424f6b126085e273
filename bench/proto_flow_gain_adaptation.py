"""PROTOTYPE: does an on-line flow-gain estimate remove the K' sensitivity? (evidence only)

``bench_design_models.py`` finds the best structure (orifice+leakage+friction, integral
action, spool estimate) losing most of its gain when the controller's K' is 5 % off: the
law cancels the piston flow A x2 with K' x4 f(x4, P_L) in the load-pressure equation, so a
K' error is a pressure-rate disturbance of 5 % of (4 beta_e / V_t) A x2 (~1.4e8 Pa/s at the
test's peak velocity), which four gains of ~1000 reject only to ~0.01-0.03 V. This script
measures a fix *outside the library* (a subclass of the controller structure, built from
its private helpers; not an API): K' is believed as K'(1 + theta) and theta follows the
normalised gradient of the one-period load-pressure prediction error of the design model,

    theta+ = theta + gamma r e / (r^2 + eps^2),  e = (P_k - P_(k-1)) - T x3'(x_mid; theta),
    r = d(T x3')/d theta,  x_mid = the mean of the last two estimates (position, velocity,
    measured P_L, spool),

with gamma = 0.005 per sample and theta within +-0.3. ``observer friction`` also puts the
design model's Coulomb term into the velocity observer's measured acceleration (without
it the velocity estimate, and so theta, is biased by ~1.6 %). Judged like the benchmark:
the paper's test, Case 1, noise and quantisation, 3 seeds (the own-model rows: no noise).

    .venv/bin/python bench/proto_flow_gain_adaptation.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import dataclasses
import datetime
import functools
import os
import platform
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np

from backstep.controller.backstepping import (
    BacksteppingController,
    ControllerStructure,
    _law_and_history,
    _step_symbols,
    velocity_observer,
)
from backstep.models import DesignModel, design_plant
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.rig import Rig, paper_rig
from backstep.simulation import SimulationDiverged, SimulationOptions, simulate
from backstep.specimen import paper_case
from backstep.validation import ValidationSpecimen, validation_plant


@dataclass(frozen=True)
class FlowAdaptiveStructure(ControllerStructure):
    """The spool-estimate structure with a flow-gain correction theta in its state."""

    flow_adaptation_gain: float = 0.005
    observer_friction: bool = False
    theta_limit: float = 0.3

    @property
    def state_names(self) -> tuple[str, ...]:
        names = ControllerStructure.state_names.fget(self)  # type: ignore[attr-defined]
        return (*names[:-1], "theta_K", names[-1])

    def initial_state_function(self) -> ca.Function:
        return _init(self)

    def step_function(self, rig: Rig, saturate: bool = True) -> ca.Function:
        return _step(self, rig, saturate)


@functools.lru_cache(maxsize=16)
def _init(st: FlowAdaptiveStructure) -> ca.Function:
    y = ca.SX.sym("y", 4)
    yr = ca.SX.sym("yr", st.n_ref)
    init = {"x1_hat": y[0], "x2_hat": ca.SX(0), "P_prev": y[1], "F_prev": y[3],
            "x4_hat": y[2], "xi": ca.SX(0), "theta_K": ca.SX(0), "u_applied": ca.SX(0)}
    init.update({f"u_hist{i + 1}": ca.SX(0) for i in range(st.delay_samples)})
    return ca.Function("controller_init", [y, yr], [ca.vertcat(*[init[n] for n in st.state_names])],
                       ["y", "yr"], ["xc"])


@functools.lru_cache(maxsize=16)
def _step(st: FlowAdaptiveStructure, rig: Rig, saturate: bool) -> ca.Function:
    if st.estimator != "spool":
        raise ValueError("the prototype extends the spool-estimate structure only")
    T = 1.0 / rig.limits.sample_rate_Hz
    names = st.state_names
    ix = {n: i for i, n in enumerate(names)}
    xc, yr, rho, C, p = _step_symbols(st)
    y = ca.SX.sym("y", 4)
    v_true = ca.SX.sym("v_true")
    pn = st.parameter_names
    par = {n: p[i] for i, n in enumerate(pn)}
    # The library's velocity observer and spool estimate (controller._backstepping_step).
    Ad, Bd, L = velocity_observer(rig, st.observer_bandwidth_Hz)
    M, A = rig.actuator.mass_kg, rig.actuator.area_m2
    acc = 0.5 * ((A * xc[ix["P_prev"]] - xc[ix["F_prev"]]) + (A * y[1] - y[3])) / M
    if st.observer_friction and st.model.friction:
        acc = acc - par["coulomb_friction_N"] * ca.tanh(
            xc[ix["x2_hat"]] / st.model.friction_velocity_m_per_s) / M
    pred = ca.mtimes(ca.DM(Ad), xc[:2]) + ca.DM(Bd) * acc
    est = pred + ca.DM(L) * (y[0] - pred[0])
    a = ca.exp(-T / par["valve_time_constant_s"])
    x4_pred = a * xc[ix["x4_hat"]] + (1 - a) * par["valve_gain_per_V"] * xc[ix["u_applied"]]
    spool = x4_pred + st.spool_gain * (y[2] - x4_pred)
    nxt: dict[str, Any] = {"x1_hat": est[0], "x2_hat": est[1], "P_prev": y[1], "F_prev": y[3],
                           "x4_hat": spool}
    theta = xc[ix["theta_K"]]
    th = ca.SX.sym("th")

    def believed(t: Any) -> Any:
        return ca.vertcat(*[p[i] * (1 + t) if n == "flow_gain_m3_per_s" else p[i]
                            for i, n in enumerate(pn)])

    x_mid = ca.vertcat(0.5 * (xc[ix["x1_hat"]] + est[0]), 0.5 * (xc[ix["x2_hat"]] + est[1]),
                       0.5 * (xc[ix["P_prev"]] + y[1]), 0.5 * (xc[ix["x4_hat"]] + x4_pred))
    dP = T * st.model.rhs(x_mid, 0, believed(th), st.specimen.force_expr)[2]
    e = (y[1] - xc[ix["P_prev"]]) - ca.substitute(dP, th, theta)
    r = ca.substitute(ca.jacobian(dP, th), th, theta)
    # eps: the regressor at 2 % spool opening, a fifth of it (no update near the null).
    eps = 0.2 * T * 4 * par["bulk_modulus_Pa"] / par["total_volume_m3"] \
        * par["flow_gain_m3_per_s"] * 0.02
    theta_next = theta + st.flow_adaptation_gain * r * e / (r**2 + eps**2)
    nxt["theta_K"] = ca.fmin(ca.fmax(theta_next, -st.theta_limit), st.theta_limit)
    x_plant = ca.vertcat(y[0], est[1], y[1], spool)
    u_cmd, u_out = _law_and_history(st, rig, saturate, xc, x_plant, y[3], yr, rho, C,
                                    believed(theta), nxt)
    return ca.Function("controller_step", [xc, y, v_true, yr, rho, C, p],
                       [ca.vertcat(*[nxt[n] for n in names]), u_cmd, u_out, est[1]],
                       ["xc", "y", "v_true", "yr", "rho", "C", "p"],
                       ["xc_next", "u_cmd", "u", "v_hat"])


@dataclass(frozen=True)
class FlowAdaptiveController(BacksteppingController):
    flow_adaptation_gain: float = 0.005
    observer_friction: bool = False

    @property
    def structure(self) -> FlowAdaptiveStructure:  # type: ignore[override]
        base = super().structure
        return FlowAdaptiveStructure(
            **{f.name: getattr(base, f.name) for f in dataclasses.fields(base)},
            flow_adaptation_gain=self.flow_adaptation_gain,
            observer_friction=self.observer_friction)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    rig = paper_rig()
    c1 = paper_case(1, rig)
    ref, x0 = paper_reference(rig), paper_initial_state(rig)
    model = DesignModel.parse("orifice+leakage+friction")
    kw: dict[str, Any] = dict(specimen=c1, schedule=PAPER_SCHEDULE, model=model, integral=True,
                              estimator="spool")
    designs = {
        "best structure": BacksteppingController(**kw),
        "+ flow-gain adaptation": FlowAdaptiveController(**kw),
        "+ flow-gain adaptation, observer friction": FlowAdaptiveController(
            **kw, observer_friction=True),
    }
    spec = ValidationSpecimen(backbone=c1)
    plants = {"own design model (no noise)": design_plant(rig, c1, model),
              "two-chamber": validation_plant(rig, spec),
              "load-pressure": validation_plant(rig, spec, variant="load-pressure")}
    paper_law = BacksteppingController(c1, PAPER_GAINS, PAPER_SCHEDULE)
    print(f"{datetime.date.today()}, {platform.machine()} {platform.system()} {platform.release()},"
          f" {os.cpu_count()} CPUs, CasADi {ca.__version__}; Case 1, 30 Hz 0.8-1.8 V, 0.5 s,"
          f" paper's gains (C0 = 300), seeds 0..{args.seeds - 1}")
    print("\n| design | plant | K' in the controller | peak [V] | ratio to the paper's law"
          " | K' believed at the end / true |")
    print("|---|---|---|---|---|---|")
    for pname, plant in plants.items():
        noisy = not pname.startswith("own")
        seeds = range(args.seeds if noisy else 1)

        def run(ctrl: BacksteppingController, crig: Rig, seed: int, noisy: bool = noisy,
                plant: Any = plant) -> Any:
            return simulate(crig, ctrl, ref, plant=plant, options=SimulationOptions(
                duration_s=0.5, noise=noisy, quantise=noisy, seed=seed, initial_state=x0))

        base = np.mean([run(paper_law, rig, s).metrics.steady_state_peak_error_V for s in seeds])
        for dname, ctrl in designs.items():
            for factor in (1.0, 1.05, 0.95):
                crig = rig.with_parameters(flow_gain_m3_per_s=factor * rig.valve.flow_gain_m3_per_s)
                peaks, believed = [], []
                for s in seeds:
                    try:
                        res = run(ctrl, crig, s)
                    except SimulationDiverged:
                        peaks.append(np.inf)
                        continue
                    peaks.append(res.metrics.steady_state_peak_error_V)
                    if isinstance(ctrl, FlowAdaptiveController):
                        k = ctrl.structure.state_names.index("theta_K")
                        believed.append(factor * (1 + res.controller_state[k, -1000:].mean()))
                b = f"{np.mean(believed):.4f}" if believed else f"{factor:.2f} (fixed)"
                print(f"| {dname} | {pname} | {100 * (factor - 1):+.0f} % | ±{np.mean(peaks):.4f} |"
                      f" {base / np.mean(peaks):.2f}× | {b} |")


if __name__ == "__main__":
    main()
