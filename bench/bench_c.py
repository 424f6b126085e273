"""The exported controller for every structure (design model x integral x estimator
{observer, spool, kalman}):
ns per ``bs_step_measured`` in C (float and double, gcc -O2) against the same step as a
CasADi Function called from Python (ratio), the Cortex-M4 code size of the float32
export, and the operation count turned into a DSP budget.

    .venv/bin/python bench/bench_c.py [--models paper,orifice] [--repeat 300] [--callgrind]

``--callgrind`` adds the instructions per ``bs_step_measured`` (double), counted by
valgrind's callgrind inside that call only (``--toggle-collect``) over one round of the
golden trajectory: a count the machine's load does not change, beside the wall time.
"""

from __future__ import annotations

import argparse
import platform
import shutil
import subprocess
import tempfile
import time
from pathlib import Path

import casadi as ca
import numpy as np

from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.export import export_c, exported_functions
from backstep.models import DesignModel
from backstep.paper import PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.specimen import paper_case

MODELS = ("paper", "orifice", "orifice+leakage", "orifice+friction", "orifice+leakage+friction")

# The golden trajectory (start-up with the schedule, then steady state) replayed from
# bs_init, REPLAYS times a round; the best of `repeat` rounds (the machine is shared: a
# round of ~1 ms is often not preempted, where one of 10 ms under load rarely is).
REPLAYS = 10
HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "bs_controller.h"
#include "golden_bs.h"
int main(int argc, char **argv) {
  static bs_state s; bs_real u, acc = 0; struct timespec a, b; unsigned long k, j, r, rounds = 30UL, n = REPLAYSUL;
  double best = 1e30, ns; int faults = 0;
  if (argc > 1) { rounds = (unsigned long)atol(argv[1]); }
  for (r = 0; r < rounds; ++r) {
    clock_gettime(CLOCK_MONOTONIC, &a);
    for (k = 0; k < n; ++k) {
      bs_init(&s);
      for (j = 0; j < GOLDEN_N; ++j) {
        faults += bs_step_measured(&s, &golden_y[BS_N_MEASURED * j], &golden_yr[5 * j], &u) != BS_OK;
        acc += u;
      }
    }
    clock_gettime(CLOCK_MONOTONIC, &b);
    ns = ((double)(b.tv_sec - a.tv_sec) * 1e9 + (double)(b.tv_nsec - a.tv_nsec)) / (double)(n * GOLDEN_N);
    if (ns < best) { best = ns; }
  }
  printf("%.3f %d %g\n", best, faults, (double)acc);
  return 0;
}
""".replace("REPLAYS", str(REPLAYS))

CORTEX_M4 = ["-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-Wdouble-promotion",
             "-Wfloat-conversion", "-mcpu=cortex-m4", "-mfpu=fpv4-sp-d16", "-mfloat-abi=hard",
             "-mthumb"]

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


def _design(model: str, integral: bool, estimator: str) -> Design:
    rig = paper_rig()
    ctrl = BacksteppingController(paper_case(1, rig), schedule=PAPER_SCHEDULE,
                                  model=DesignModel.parse(model), integral=integral,
                                  estimator=estimator)  # type: ignore[arg-type]
    return Design(rig=rig, controller=ctrl, reference=paper_reference(rig),
                  initial_state=paper_initial_state(rig))


def c_ns_per_call(folder: Path, repeat: int) -> float:
    (folder / "bench.c").write_text(HARNESS)
    subprocess.run(["gcc", "-std=c99", "-O2", "-o", str(folder / "bench"), str(folder / "bench.c"),
                    str(folder / "bs_controller.c"), str(folder / "bs_casadi.c"), "-lm"],
                   check=True)
    out = subprocess.run([str(folder / "bench"), str(repeat)], capture_output=True, text=True,
                         check=True).stdout.split()
    if int(out[1]) != 0:
        raise RuntimeError(f"{folder}: {out[1]} faults while timing")
    return float(out[0])


def instructions_per_call(folder: Path) -> float | None:
    """Instructions executed inside ``bs_step_measured`` per call (callgrind), or None
    without valgrind. Run after :func:`c_ns_per_call` (its binary)."""
    valgrind = shutil.which("valgrind")
    if valgrind is None:
        return None
    out = folder / "callgrind.out"
    subprocess.run([valgrind, "--tool=callgrind", f"--callgrind-out-file={out}",
                    "--toggle-collect=bs_step_measured", str(folder / "bench"), "1"],
                   capture_output=True, check=True)
    total = next(int(line.split()[1]) for line in out.read_text().splitlines()
                 if line.startswith("totals:"))
    golden_n = next(int(line.split()[2].rstrip("UL")) for line in
                    (folder / "golden_bs.h").read_text().splitlines()
                    if line.startswith("#define GOLDEN_N"))
    return total / (REPLAYS * golden_n)


def arm_text_bytes(folder: Path) -> int | None:
    gcc = shutil.which("arm-none-eabi-gcc")
    if gcc is None:
        return None
    objs = []
    for src in ("bs_controller.c", "bs_casadi.c"):
        obj = folder / (src[:-2] + ".arm.o")
        subprocess.run([gcc, *CORTEX_M4, "-c", str(folder / src), "-o", str(obj)], check=True)
        objs.append(str(obj))
    size = subprocess.run(["arm-none-eabi-size", *objs], capture_output=True, text=True,
                          check=True).stdout.splitlines()[1:]
    return sum(int(line.split()[0]) for line in size)


def python_ns_per_call(design: Design, n: int = 2000) -> float:
    """The exported measured step as a CasADi Function called from Python, numpy in."""
    f = exported_functions(design)["measured"]
    c = design.controller
    xc = c.structure.initial_state(np.array([1.3e-3, 1e6, 0.01, 200.0]), np.zeros(5))
    y = np.array([1.3e-3, 1e6, 0.01, 200.0])
    yr = design.reference.evaluate(np.array([0.01]))[:, 0]
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            f(xc, y, yr, 0.001)
        best = min(best, (time.perf_counter() - t0) / n * 1e9)
    return float(best)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--models", default=",".join(MODELS))
    ap.add_argument("--repeat", type=int, default=300, help="timing rounds (best is kept)")
    ap.add_argument("--callgrind", action="store_true",
                    help="also count instructions per call with valgrind (double)")
    ap.add_argument("--integral", choices=("both", "on", "off"), default="both")
    ap.add_argument("--estimators", default="observer,spool,kalman")
    args = ap.parse_args()
    rig = paper_rig()
    print(f"machine: {platform.machine()} {platform.processor() or ''}, gcc -O2, Python "
          f"{platform.python_version()}")
    print("bs_step_measured (estimator + law + integral/anti-windup + saturation + delay +"
          " guard), best of the rounds; Python = the same step as a CasADi Function from Python")
    header = (f"{'design model':26s} {'int':>3s} {'estimator':9s} {'C float':>8s} {'C double':>8s}"
              f" {'Python':>8s} {'Py/C':>6s} {'M4 code':>8s} {'ops':>4s} {'DSP cycles':>10s}"
              + (f" {'Ir/call':>8s}" if args.callgrind else ""))
    print(header)
    print("-" * len(header))
    worst = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for model in args.models.split(","):
            for integral in {"both": (False, True), "on": (True,), "off": (False,)}[args.integral]:
                for estimator in args.estimators.split(","):
                    design = _design(model, integral, estimator)
                    ns = {}
                    arm, ir = None, None
                    for precision in ("float32", "float64"):
                        out = Path(tmp) / f"{model}_{integral}_{estimator}_{precision}"
                        export_c(design, out, precision=precision, analyse=False)
                        ns[precision] = c_ns_per_call(out, args.repeat)
                        if precision == "float32":
                            arm = arm_text_bytes(out)
                        elif args.callgrind:
                            ir = instructions_per_call(out)
                    worst = max(worst, *ns.values())
                    py_ns = python_ns_per_call(design)
                    mix = op_mix(exported_functions(design)["measured"])
                    cycles = 2 * sum(CYCLES[k] * v for k, v in mix.items())
                    arm_s = f"{arm / 1024:6.1f}kB" if arm is not None else "     n/a"
                    print(f"{model:26s} {int(integral):3d} {estimator:9s} {ns['float32']:6.1f}ns"
                          f" {ns['float64']:6.1f}ns {py_ns / 1e3:6.1f}us"
                          f" {py_ns / ns['float64']:5.0f}x {arm_s} {sum(mix.values()):4d}"
                          f" {cycles:10d}" + ("" if not args.callgrind else
                                               f" {ir:8.0f}" if ir is not None else "      n/a"),
                          flush=True)
    budget = {mhz: mhz * 1e6 / rig.limits.sample_rate_Hz for mhz in (150, 200)}
    print(f"worst C time per call: {worst:.1f} ns (target <= 80 ns)")
    print(f"DSP budget per 200 us period: {budget[150]:.0f} cycles at 150 MHz, {budget[200]:.0f}"
          f" at 200 MHz (cycle model {CYCLES}, x2 for loads/stores); M4 code: text of"
          " bs_controller.o + bs_casadi.o, arm-none-eabi-gcc -O2")


if __name__ == "__main__":
    main()
