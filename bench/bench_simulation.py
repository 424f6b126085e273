"""1 s of the 5 kHz closed loop: our simulator against a plain C loop over the same
generated step, and against a plain solve_ivp loop.

Same model (Eq. 5, Case 1 specimen), same controller Function, same reference. The C
baseline is the closed-loop step the simulator compiles (CasADi codegen, gcc -O2) called
5,000 times from a C main() over preallocated arrays: the limit a Python-driven
simulator can approach. The solve_ivp baseline integrates each hold interval with scipy's
RK45 (rtol 1e-8) in a Python loop. Prints wall times, the agreement of the
trajectories, and the ratios.

    .venv/bin/python bench/bench_simulation.py
"""

from __future__ import annotations

import dataclasses
import platform
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

from backstep.models import design_plant
from backstep.paper import PAPER_GAINS, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.simulation import (
    BacksteppingController,
    SimulationOptions,
    closed_loop_step_function,
    controller_step_function,
    initial_controller_state,
    simulate,
)
from backstep.specimen import paper_case

C_MAIN = r"""
#include <stdio.h>
#include <string.h>
#include <time.h>
#include "loop.h"
#define N %(n)d
static double yr[5 * N], xs[%(nx)d * (N + 1)], u[N];
int main(void) {
  const double *arg[closed_loop_step_SZ_ARG];
  double *res[closed_loop_step_SZ_RES];
  casadi_int iw[closed_loop_step_SZ_IW + 1];
  double w[closed_loop_step_SZ_W + 1];
  double xc[%(nc)d], xc_next[%(nc)d], k, k_next, noise[4] = {0, 0, 0, 0}, du = 0, ucmd, v, y[4];
  static const double C[%(ng)d] = {%(C)s}, sched[%(ns)d] = {%(sched)s};
  static const double pc[%(np)d] = {%(pc)s}, pp[%(np)d] = {%(pp)s}, x0[%(nx)d] = {%(x0)s},
                      xc0[%(nc)d] = {%(xc0)s};
  FILE *f = fopen("yr.bin", "rb");
  size_t got = fread(yr, sizeof(double), 5 * N, f);
  struct timespec t0, t1;
  double best = 1e30;
  int rep, i;
  fclose(f);
  if (got != 5 * N) return 1;
  for (rep = 0; rep < 20; ++rep) {
    memcpy(xs, x0, sizeof x0);
    memcpy(xc, xc0, sizeof xc0);
    k = 0;
    clock_gettime(CLOCK_MONOTONIC, &t0);
    for (i = 0; i < N; ++i) {
      arg[0] = xs + %(nx)d * i; arg[1] = xc; arg[2] = &k; arg[3] = yr + 5 * i; arg[4] = noise;
      arg[5] = &du; arg[6] = C; arg[7] = sched; arg[8] = pc; arg[9] = pp;
      res[0] = xs + %(nx)d * (i + 1); res[1] = xc_next; res[2] = &k_next; res[3] = &ucmd;
      res[4] = u + i; res[5] = &v; res[6] = y;
      closed_loop_step(arg, res, iw, w, 0);
      memcpy(xc, xc_next, sizeof xc);
      k = k_next;
    }
    clock_gettime(CLOCK_MONOTONIC, &t1);
    if ((t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec) < best)
      best = (t1.tv_sec - t0.tv_sec) + 1e-9 * (t1.tv_nsec - t0.tv_nsec);
  }
  printf("%%.9e %%.17e\n", best, xs[%(nx)d * N - %(nx)d]);
  return 0;
}
"""


def c_loop(rig, ctrl, ref, duration_s: float) -> tuple[float, float]:  # type: ignore[no-untyped-def]
    """Best-of-20 wall time of a C main() looping the generated step; final position."""
    plant = design_plant(rig, ctrl.specimen, ctrl.model)
    step = closed_loop_step_function(plant, ctrl, rig)
    fs = rig.limits.sample_rate_Hz
    n = int(round(duration_s * fs))
    yr = ref.evaluate(np.arange(n) / fs)
    x0 = plant.initial_state(np.array(paper_initial_state(rig)))
    y0 = np.asarray(plant.rhs(x0, 0, plant.parameters)[1]).ravel()
    xc0 = ctrl.structure.initial_state(y0, yr[:, 0])

    def lst(v) -> str:  # type: ignore[no-untyped-def]
        return ", ".join(f"{float(a):.17e}" for a in np.ravel(v))

    with tempfile.TemporaryDirectory() as tmp:
        cg = ca.CodeGenerator("loop.c", {"with_header": True})
        cg.add(step)
        cg.generate(tmp + "/")
        (Path(tmp) / "main.c").write_text(C_MAIN % {
            "n": n, "nx": plant.n_states, "nc": xc0.size, "ng": ctrl.structure.n_gains,
            "ns": ctrl.schedule_vector().size, "np": plant.parameters.size,
            "C": lst(ctrl.gain_vector()), "sched": lst(ctrl.schedule_vector()),
            "pc": lst(ctrl.parameters(rig)), "pp": lst(plant.parameters), "x0": lst(x0),
            "xc0": lst(xc0)})
        np.asfortranarray(yr).T.tofile(Path(tmp) / "yr.bin")
        subprocess.run(["gcc", "-O2", "-o", "loop", "main.c", "loop.c", "-lm"], cwd=tmp,
                       check=True)
        out = subprocess.run(["./loop"], cwd=tmp, capture_output=True, text=True,
                             check=True).stdout.split()
    return float(out[0]), float(out[1])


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
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        ours = simulate(rig, ctrl, ref, options=opts)
        times.append(time.perf_counter() - t0)
    warm, warm_median = min(times), float(np.median(times))
    vm_opts = dataclasses.replace(opts, compiled=False)
    simulate(rig, ctrl, ref, options=vm_opts)
    t0 = time.perf_counter()
    for _ in range(5):
        simulate(rig, ctrl, ref, options=vm_opts)
    vm = (time.perf_counter() - t0) / 5

    t0 = time.perf_counter()
    _, X = baseline_solve_ivp(rig, ctrl, ref, 1.0)
    base = time.perf_counter() - t0
    c_time, c_x_end = c_loop(rig, ctrl, ref, 1.0)

    dev = np.max(np.abs(ours.x[0] - X[0])) * rig.sensors.displacement_V_per_m
    peak = ours.metrics.steady_state_peak_error_V
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, Python "
          f"{platform.python_version()}")
    print("1 s of 5 kHz closed loop (5,000 samples, Case 1, paper gains, design model)")
    print(f"  backstep simulate, compiled (warm, best of {reps}): {1e3 * warm:8.2f} ms"
          f" (median {1e3 * warm_median:.2f} ms)")
    print(f"  backstep simulate, compiled (first call)        : {1e3 * first:8.2f} ms")
    print(f"  backstep simulate, CasADi VM (warm)             : {1e3 * vm:8.2f} ms")
    print(f"  C main() looping the same generated step (-O2)  : {1e3 * c_time:8.2f} ms"
          f" (best of 20)")
    print(f"  solve_ivp RK45 loop (rtol 1e-8)                 : {1e3 * base:8.2f} ms")
    print(f"  max position difference: {dev:.2e} V (tracking error itself +-{peak:.3g} V;"
          f" tolerance 1e-4 V)")
    print(f"  backstep / C loop (warm): {warm / c_time:.2f}x   (target <= 3x); final positions"
          f" agree to {abs(c_x_end - ours.x[0, -1]) * rig.sensors.displacement_V_per_m:.1e} V")
    print(f"  speed ratio solve_ivp / backstep (warm): {base / warm:.0f}x   (target >= 1000x)")
    print(f"  speed ratio solve_ivp / CasADi VM      : {base / vm:.0f}x")
    if dev > 1e-4:
        raise SystemExit("trajectories disagree beyond the stated tolerance")


if __name__ == "__main__":
    main()
