"""The exported controller: ns per call in C (float and double, -O2) against the same law
as a CasADi Function called from Python, and the operation count turned into a DSP budget.

    .venv/bin/python bench/bench_c.py
"""

from __future__ import annotations

import platform
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.export import export_c
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.specimen import paper_case

HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <time.h>
#include "bs_controller.h"
#include "golden_bs.h"
int main(void) {
  bs_state s; bs_real u, acc = 0; struct timespec a, b; unsigned long k, n = 2000000UL;
  const unsigned long m = sizeof(golden_u_full) / sizeof(golden_u_full[0]);
  bs_init(&s);
  clock_gettime(CLOCK_MONOTONIC, &a);
  for (k = 0; k < n; ++k) { bs_step_measured(&s, &golden_y[4 * (k % m)], &golden_yr[5 * (k % m)], &u); acc += u; }
  clock_gettime(CLOCK_MONOTONIC, &b);
  printf("%.3f %g\n", ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)n, (double)acc);
  return 0;
}
"""

# Cycle costs on a 150-200 MHz single-precision DSP with an FPU (TI C28x + FPU class):
# add/sub/mul ~1 (pipelined), compare/select ~2, divide ~5 (reciprocal + Newton),
# sqrt ~8, sin/cos/tanh ~40 (library), and a factor 2 for loads/stores and moves.
CYCLES = {"div": 5, "sqrt": 8, "transcendental": 40, "compare": 2, "other": 1}


def op_mix(f: ca.Function) -> dict[str, int]:
    mix = dict.fromkeys(CYCLES, 0)
    skip = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER}
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        if op in skip:
            continue
        if op == ca.OP_DIV:
            mix["div"] += 1
        elif op == ca.OP_SQRT:
            mix["sqrt"] += 1
        elif op in (ca.OP_SIN, ca.OP_COS, ca.OP_TANH, ca.OP_EXP, ca.OP_LOG, ca.OP_TAN):
            mix["transcendental"] += 1
        elif op in (ca.OP_LT, ca.OP_LE, ca.OP_EQ, ca.OP_NE, ca.OP_IF_ELSE_ZERO, ca.OP_FMIN,
                    ca.OP_FMAX, ca.OP_NOT, ca.OP_AND, ca.OP_OR):
            mix["compare"] += 1
        else:
            mix["other"] += 1
    return mix


def main() -> None:
    rig = paper_rig()
    design = Design(rig=rig, controller=BacksteppingController(paper_case(1, rig), PAPER_GAINS,
                                                               PAPER_SCHEDULE),
                    reference=paper_reference(rig), initial_state=paper_initial_state(rig))
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for precision in ("float64", "float32"):
            out = Path(tmp) / precision
            export_c(design, out, precision=precision, analyse=False)
            (out / "bench.c").write_text(HARNESS)
            subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(out / "bench"), str(out / "bench.c"),
                            str(out / "bs_controller.c"), str(out / "bs_casadi.c"), "-lm"],
                           check=True)
            ns = [float(subprocess.run([str(out / "bench")], capture_output=True,
                                       text=True).stdout.split()[0]) for _ in range(3)]
            results[precision] = min(ns)
    ctrl = design.controller
    law = ctrl.law.function
    x = np.array([1.3e-3, 0.05, 1e6, 0.02])
    yr = paper_reference(rig).evaluate(np.array([0.01]))[:, 0]
    C = np.array(PAPER_GAINS)
    p = rig.parameter_vector()
    n = 20000
    t0 = time.perf_counter()
    for _ in range(n):
        law(x, yr, C, p)
    py_ns = (time.perf_counter() - t0) / n * 1e9
    from backstep.export import _functions

    funcs = _functions(design, "bs")
    mix = op_mix(funcs["measured"])
    cycles = 2 * sum(CYCLES[k] * v for k, v in mix.items())
    print(f"machine: {platform.machine()} {platform.processor() or ''}, gcc -O2, Python "
          f"{platform.python_version()}")
    print("bs_step_measured (estimator + law + guard + saturation), mean of 2e6 calls:")
    print(f"  C double : {results['float64']:7.1f} ns/call")
    print(f"  C float  : {results['float32']:7.1f} ns/call")
    print(f"  CasADi law Function from Python (law only, numpy in): {py_ns:8.0f} ns/call")
    print(f"  ratio Python / C double: {py_ns / results['float64']:.0f}x")
    print(f"operation mix of the measured step: {mix} ({sum(mix.values())} operations)")
    for mhz in (150, 200):
        budget = mhz * 1e6 / rig.limits.sample_rate_Hz
        print(f"  {mhz} MHz single-precision DSP: ~{cycles} cycles (model: {CYCLES}, x2 for"
              f" loads/stores) of {budget:.0f} per 200 us period = {100 * cycles / budget:.1f} %")


if __name__ == "__main__":
    main()
