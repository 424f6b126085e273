"""PROTOTYPE: a design model with the valve's null opening, for the rubber-pad gap (evidence only).

``ablation_validation.py --experiment rubber`` and ``bench_design_models.py --rubber``
find the best structure (orifice+leakage+friction, integral action, spool estimate)
within 1.1x of its prediction on the load-pressure plant but ~6x off on the two-chamber
plant for the README's rubber pad (20 Hz, 0.8-2.2 mm, ~10 MPa: half the supply). Switching
the two-chamber plant's valve null opening from 3 % to 0.3 % takes most of that away
(printed below): at half-supply load the spool works within a few % of null, where a
critical-centre spool with radial clearance blends its metering edges, and the design
model's orifice switches from sqrt(P_s - P_L) to sqrt(P_s + P_L) at x4 = 0 (over 0.5 %).

This script measures a design model (a subclass of ``DesignModel`` here, *not* the
library's) whose load flow is that of a symmetric critical-centre 4-way valve with null
opening d, each edge opening as a(z) = (z + sqrt(z^2 + d^2))/2:

    Q = K' (a(x4) r(P_s - P_L) - a(-x4) r(P_s + P_L)) - C_L P_L,   r(dp) ~ sqrt(dp / P_s)

(the same root smoothing as ``DesignModel.orifice_factor``; Q -> the orifice formula for
|x4| >> d). d is a property of the valve to identify (blocked-port pressure gain
2 P_s / d); it is run at the two-chamber plant's 3 % and 33 % either side of it.

    .venv/bin/python bench/proto_null_opening_model.py [--seeds 3]
"""

from __future__ import annotations

import argparse
import datetime
import os
import platform
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
from ablation_validation import Experiment, paper_experiment, rubber_experiment

from backstep.models import DesignModel
from backstep.paper import PAPER_SCHEDULE
from backstep.rig import paper_rig
from backstep.simulation import BacksteppingController, SimulationDiverged, SimulationOptions, simulate
from backstep.validation import TwoChamberOptions, ValidationSpecimen, validation_plant


@dataclass(frozen=True)
class NullOpeningModel(DesignModel):
    """orifice(+leakage)(+friction) with a critical-centre valve's null opening."""

    null_opening: float = 0.03

    def rhs(self, x: Any, u: Any, p: Any, phi: Any) -> Any:
        par = {n: p[i] for i, n in enumerate(self.parameter_names)}
        M, b, A = par["mass_kg"], par["damping_N_s_per_m"], par["area_m2"]
        Vt, beta, Kq = par["total_volume_m3"], par["bulk_modulus_Pa"], par["flow_gain_m3_per_s"]
        tau, K, Ps = par["valve_time_constant_s"], par["valve_gain_per_V"], par["supply_pressure_Pa"]
        x1, x2, x3, x4 = x[0], x[1], x[2], x[3]
        force = b * x2 + phi(x1)
        if self.friction:
            force = force + par["coulomb_friction_N"] * ca.tanh(x2 / self.friction_velocity_m_per_s)
        eps = self.orifice_linear_fraction * Ps

        def root(dp: Any) -> Any:  # sign(dp) sqrt(|dp| / P_s), linear within eps of zero
            return dp / ca.sqrt(ca.sqrt(dp**2 + eps**2) * Ps)

        d = self.null_opening
        a_ext = 0.5 * (x4 + ca.sqrt(x4**2 + d**2))
        a_ret = 0.5 * (-x4 + ca.sqrt(x4**2 + d**2))
        Q = Kq * (a_ext * root(Ps - x3) - a_ret * root(Ps + x3))
        if self.leakage:
            Q = Q - par["leakage_m3_per_s_Pa"] * x3
        return ca.vertcat(x2, (A * x3 - force) / M, 4.0 * beta / Vt * (Q - A * x2),
                          (K * u - x4) / tau)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--seeds", type=int, default=3)
    args = ap.parse_args()
    rig = paper_rig()
    print(f"{datetime.date.today()}, {platform.machine()} {platform.system()} {platform.release()},"
          f" {os.cpu_count()} CPUs, CasADi {ca.__version__}; the paper's gains (C0 = 300), integral"
          f" action, spool estimate; noise and quantisation, seeds 0..{args.seeds - 1}, 0.5 s")
    models: list[tuple[str, DesignModel]] = [
        ("orifice+leakage+friction (library)", DesignModel.parse("orifice+leakage+friction"))]
    models += [(f"+ null opening {100 * d:g} %", NullOpeningModel("orifice", True, True,
                                                                     null_opening=d))
               for d in (0.02, 0.03, 0.04)]
    plants = {"two-chamber": {}, "two-chamber, null opening 0.3 %": {"null_opening": 0.003},
              "load-pressure": None}
    print("\n| test | design model | prediction [V] | " + " | ".join(
        f"{p} [V] (× prediction)" for p in plants) + " |")
    print("|---|---|---|" + "---|" * len(plants))
    experiments: list[Experiment] = [rubber_experiment(rig), paper_experiment(rig)]
    for exp in experiments:
        spec = ValidationSpecimen(exp.specimen)
        judges = {name: validation_plant(rig, spec, variant="load-pressure") if kw is None
                  else validation_plant(rig, spec, options=TwoChamberOptions(**kw))
                  for name, kw in plants.items()}
        for label, model in models:
            ctrl = BacksteppingController(exp.specimen, None, PAPER_SCHEDULE, model=model,
                                          integral=True, estimator="spool")
            pred = simulate(rig, ctrl, exp.reference, options=SimulationOptions(
                duration_s=0.5, initial_state=exp.initial_state)).metrics.steady_state_peak_error_V
            cells = []
            for plant in judges.values():
                peaks = []
                for seed in range(args.seeds):
                    try:
                        peaks.append(simulate(rig, ctrl, exp.reference, plant=plant,
                                              options=SimulationOptions(
                                                  duration_s=0.5, noise=True, quantise=True,
                                                  seed=seed, initial_state=exp.initial_state)
                                              ).metrics.steady_state_peak_error_V)
                    except SimulationDiverged:
                        peaks.append(np.inf)
                cells.append(f"±{np.mean(peaks):.4f} ({np.mean(peaks) / pred:.1f}×)")
            print(f"| {exp.name} | {label} | ±{pred:.4f} | " + " | ".join(cells) + " |", flush=True)


if __name__ == "__main__":
    main()
