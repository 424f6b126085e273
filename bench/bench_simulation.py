"""1 s of the 5 kHz closed loop: our simulator against a plain solve_ivp loop.

Same model (Eq. 5, Case 1 specimen), same controller Function, same reference; the
baseline integrates each hold interval with scipy's RK45 (rtol 1e-8) in a Python loop.
Prints wall times, the agreement of the two trajectories, and the speed ratio.

    .venv/bin/python bench/bench_simulation.py
"""

from __future__ import annotations

import dataclasses
import platform
import time

import numpy as np
from scipy.integrate import solve_ivp

from backstep.paper import PAPER_GAINS, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.simulation import (
    BacksteppingController,
    SimulationOptions,
    controller_step_function,
    initial_controller_state,
    simulate,
)
from backstep.specimen import paper_case


def baseline_solve_ivp(rig, ctrl, ref, duration_s: float) -> tuple[np.ndarray, np.ndarray]:
    M, b, A, Vt, beta, Kq, tau, K = rig.parameter_vector()
    coef = np.array(ctrl.specimen.coefficients_N[::-1])

    def rhs(_t: float, x: np.ndarray, u: float) -> np.ndarray:
        phi = np.polyval(coef, x[0])
        return np.array([x[1], (-b * x[1] + A * x[2] - phi) / M,
                         4 * beta / Vt * (-A * x[1] + Kq * x[3]), (-x[3] + K * u) / tau])

    fs = rig.limits.sample_rate_Hz
    n = int(round(duration_s * fs))
    t = np.arange(n) / fs
    yr = ref.evaluate(t)
    step = controller_step_function(ctrl, rig)
    x = np.array(paper_initial_state(rig))
    y = np.array([x[0], x[2], x[3], np.polyval(coef, x[0])])
    xc = initial_controller_state(ctrl, y, yr[:, 0])
    C, p = np.array(ctrl.gains), rig.parameter_vector()
    X = np.zeros((4, n))
    scale = np.array([1e-3, 0.1, 1e6, 0.1])
    for k in range(n):
        X[:, k] = x
        y = np.array([x[0], x[2], x[3], np.polyval(coef, x[0])])
        xc_next, _, u, _ = step(xc, y, x[1], yr[:, k], np.ones(4), C, p)
        sol = solve_ivp(rhs, (0.0, 1.0 / fs), x, args=(float(u),), rtol=1e-8, atol=1e-10 * scale)
        x = sol.y[:, -1]
        xc = np.asarray(xc_next).ravel()
    return t, X


def main() -> None:
    rig = paper_rig()
    ctrl = BacksteppingController(paper_case(1, rig), PAPER_GAINS)
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=1.0, initial_state=paper_initial_state(rig))

    t0 = time.perf_counter()
    ours = simulate(rig, ctrl, ref, options=opts)  # first call: builds, compiles or loads the cache
    first = time.perf_counter() - t0
    reps = 20
    t0 = time.perf_counter()
    for _ in range(reps):
        ours = simulate(rig, ctrl, ref, options=opts)
    warm = (time.perf_counter() - t0) / reps
    vm_opts = dataclasses.replace(opts, compiled=False)
    simulate(rig, ctrl, ref, options=vm_opts)
    t0 = time.perf_counter()
    for _ in range(5):
        simulate(rig, ctrl, ref, options=vm_opts)
    vm = (time.perf_counter() - t0) / 5

    t0 = time.perf_counter()
    _, X = baseline_solve_ivp(rig, ctrl, ref, 1.0)
    base = time.perf_counter() - t0

    dev = np.max(np.abs(ours.x[0] - X[0])) * rig.sensors.displacement_V_per_m
    peak = ours.metrics.steady_state_peak_error_V
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python "
          f"{platform.python_version()}")
    print("1 s of 5 kHz closed loop (5,000 samples, Case 1, paper gains, design model)")
    print(f"  backstep simulate, compiled (warm, mean of {reps}): {1e3 * warm:8.2f} ms")
    print(f"  backstep simulate, compiled (first call)        : {1e3 * first:8.2f} ms")
    print(f"  backstep simulate, CasADi VM (warm)             : {1e3 * vm:8.2f} ms")
    print(f"  solve_ivp RK45 loop (rtol 1e-8)                 : {1e3 * base:8.2f} ms")
    print(f"  max position difference: {dev:.2e} V (tracking error itself +-{peak:.3g} V;"
          f" tolerance 1e-4 V)")
    print(f"  speed ratio solve_ivp / backstep (warm): {base / warm:.0f}x   (target >= 200x)")
    print(f"  speed ratio solve_ivp / CasADi VM      : {base / vm:.0f}x")
    if dev > 1e-4:
        raise SystemExit("trajectories disagree beyond the stated tolerance")


if __name__ == "__main__":
    main()
