"""Monte-Carlo verification on every core: ``verify`` with N worker processes against
one (``--jobs 1``, the baseline), in the same run.

The paper's design (Case 1, paper gains and schedule) on the two-chamber validation
plant, 0.5 s per draw with noise and quantisation, the default parameter and specimen
uncertainty. The runs alternate (1, N, 1, N, ...) so that a change in the machine's load
hits both; the best of each is compared. The reports must be identical (the wall time
aside), which the script checks. Prints the wall times, the time per draw, the speed-up
and its ratio to N, and the load average (the machine may be shared). It also prints the
CPU time of each run (this process and its workers). On a loaded machine the wall-time
speed-up is capped by the cores the others leave; what the pool reaches on N idle cores is
estimated from CPU times, which the load does not stretch: the makespan is this process's
own CPU time (set-up, the first draw of each specimen level, the statistics) plus the
busiest worker's (the sum of its batches' CPU times, recorded by each worker), so the
estimate keeps the serial part and the idle tail of the least busy worker.

    .venv/bin/python bench/bench_verify.py [--samples 400] [--repeats 2] [--jobs N]
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from backstep import verification
from backstep.controller import BacksteppingController
from backstep.design import Design
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.rig import paper_rig
from backstep.specimen import paper_case
from backstep.verification import VerificationOptions, available_cores, verify

_LOG = Path(tempfile.mkdtemp(prefix="bench_verify_"))
_batch = verification._worker_batch


def _timed_batch(job):  # type: ignore[no-untyped-def]
    """A worker's batch, its CPU time appended to the worker's own log file."""
    t = time.process_time()
    out = _batch(job)
    with open(_LOG / f"{os.getpid()}.txt", "a") as fh:
        fh.write(f"{time.process_time() - t}\n")
    return out


verification._worker_batch = _timed_batch  # forked workers inherit it


def _busiest_worker_s() -> float:
    """The largest CPU time summed over one worker's batches (then the logs are cleared)."""
    busy = [sum(float(v) for v in f.read_text().split()) for f in _LOG.glob("*.txt")]
    for f in _LOG.glob("*.txt"):
        f.unlink()
    return max(busy, default=0.0)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=400)
    ap.add_argument("--repeats", type=int, default=2)
    ap.add_argument("--jobs", type=int, default=available_cores())
    args = ap.parse_args()
    rig = paper_rig()
    design = Design(rig, BacksteppingController(paper_case(1, rig), PAPER_GAINS, PAPER_SCHEDULE),
                    paper_reference(rig), paper_initial_state(rig), simulation_duration_s=0.5)
    base = VerificationOptions(samples=args.samples, plant="validation", seed=0)
    verify(design, VerificationOptions(samples=3, plant="validation", jobs=1))  # compile cache
    times: dict[int, list[float]] = {1: [], args.jobs: []}
    cpu: dict[int, list[float]] = {1: [], args.jobs: []}
    makespan: dict[int, list[float]] = {1: [], args.jobs: []}
    reports: dict[int, dict] = {}
    for _ in range(args.repeats):
        for jobs in (1, args.jobs):
            c0 = os.times()
            res = verify(design, VerificationOptions(**{**base.__dict__, "jobs": jobs}))
            c1 = os.times()
            times[jobs].append(res.wall_time_s)
            cpu[jobs].append(sum(c1[:4]) - sum(c0[:4]))  # user + system, self + children
            makespan[jobs].append(sum(c1[:2]) - sum(c0[:2]) + _busiest_worker_s())
            d = res.to_dict()
            del d["wall_time_s"], d["jobs"]
            if jobs in reports and reports[jobs] != d:
                print("the same seed gave two reports", file=sys.stderr)
                return 1
            reports[jobs] = d
    same = reports[1] == reports[args.jobs]
    t1, tn = min(times[1]), min(times[args.jobs])
    speedup = t1 / tn
    print(f"# {platform.node()}: {available_cores()} core(s) available, load average"
          f" {', '.join(f'{v:.2f}' for v in os.getloadavg())} (1, 5, 15 min)")
    print(f"# {args.samples} draws of 0.5 s on the validation plant, best of {args.repeats}")
    c1, cn = min(cpu[1]), min(cpu[args.jobs])
    print("| jobs | wall time s | ms per draw | speed-up | speed-up / jobs | CPU s |")
    print("|---:|---:|---:|---:|---:|---:|")
    print(f"| 1 (baseline) | {t1:.2f} | {1e3 * t1 / args.samples:.2f} | 1.00 | 1.00 | {c1:.2f} |")
    print(f"| {args.jobs} | {tn:.2f} | {1e3 * tn / args.samples:.2f} | {speedup:.2f} |"
          f" {speedup / args.jobs:.2f} | {cn:.2f} |")
    m1, mn = min(makespan[1]), min(makespan[args.jobs])
    idle = m1 / mn
    print(f"on {args.jobs} idle cores, from CPU times: makespan {m1:.2f} s (jobs 1) against"
          f" {mn:.2f} s (this process + the busiest worker): speed-up {idle:.2f},"
          f" {idle / args.jobs:.2f} x {args.jobs}")
    print(f"all runs: jobs 1 {', '.join(f'{t:.2f}' for t in times[1])} s; jobs {args.jobs}"
          f" {', '.join(f'{t:.2f}' for t in times[args.jobs])} s")
    print(f"reports identical for jobs 1 and {args.jobs}: {same}; median peak error"
          f" {reports[1]['p50_peak_error_V']:.4g} V, 95 % {reports[1]['p95_peak_error_V']:.4g} V,"
          f" P(unstable) <= {reports[1]['unstable_upper_bound']:.3g} at 95 %")
    print(f"target: speed-up >= 0.8 x {args.jobs} = {0.8 * args.jobs:.2f}: wall time"
          f" {'met' if speedup >= 0.8 * args.jobs else 'not met'}, idle-core estimate"
          f" {'met' if idle >= 0.8 * args.jobs else 'not met'}")
    return 0 if same and np.isfinite(speedup) else 1


if __name__ == "__main__":
    import shutil

    try:
        code = main()
    finally:
        shutil.rmtree(_LOG, ignore_errors=True)
    sys.exit(code)
