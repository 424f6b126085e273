"""Start-up of the command line: ``--help``, ``--version`` and errors found while reading
the arguments and the files, each in a fresh process (issue 21: target <= 0.5 s).

Ours: ``python -m backstep.cli ...`` as a user types it, wall time and CPU time (user +
system of the child), median and best of ``--repeat`` runs. Baseline in the same run:
``python -c pass`` (the interpreter alone) and ``python -c "import numpy"``; the ratio
column is ours / ``python -c pass``. ``--baseline-tree DIR`` adds the same calls with
another checkout first on ``PYTHONPATH`` (the code before this work, say), side by side.
Wall times on a shared machine vary with the load; the CPU times are the steadier figure.

    .venv/bin/python bench/bench_startup.py [--repeat 7] [--baseline-tree /path/to/old]
"""

from __future__ import annotations

import argparse
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

#: Target of issue 21 for every call below, wall time in s.
TARGET_S = 0.5

#: (label, arguments after ``python``); run in a folder holding the files they name.
CALLS: list[tuple[str, list[str]]] = [
    ("python -c pass (baseline)", ["-c", "pass"]),
    ("python -c 'import numpy'", ["-c", "import numpy"]),
    ("backstep --help", ["-m", "backstep.cli", "--help"]),
    ("backstep --version", ["-m", "backstep.cli", "--version"]),
    ("backstep tune --help", ["-m", "backstep.cli", "tune", "--help"]),
    ("usage error: fit without -o", ["-m", "backstep.cli", "fit", "d.csv"]),
    ("fit missing.csv", ["-m", "backstep.cli", "fit", "missing.csv", "-o", "s.json"]),
    ("fit d.csv -o s.txt (bad suffix)", ["-m", "backstep.cli", "fit", "d.csv", "-o", "s.txt"]),
    ("fit bad.csv (text cell)", ["-m", "backstep.cli", "fit", "bad.csv", "-o", "s.json"]),
    ("law --rig bad.toml", ["-m", "backstep.cli", "law", "--rig", "bad.toml"]),
    ("simulate empty.json (no schema)", ["-m", "backstep.cli", "simulate", "empty.json"]),
    ("verify missing.json", ["-m", "backstep.cli", "verify", "missing.json"]),
    ("export-c missing.json", ["-m", "backstep.cli", "export-c", "missing.json", "-o", "dsp"]),
    ("tune --specimen missing.json", ["-m", "backstep.cli", "tune", "--specimen", "missing.json",
                                      "-o", "t.json"]),
    ("tune --freq-hz 1e6 (beyond fs/20)", ["-m", "backstep.cli", "tune", "--specimen", "s.json",
                                           "--freq-hz", "1e6", "-o", "t.json"]),
    ("identify missing.csv --rig bad.toml", ["-m", "backstep.cli", "identify", "missing.csv",
                                             "--rig", "bad.toml", "-o", "r.toml"]),
    ("excite --rig bad.toml", ["-m", "backstep.cli", "excite", "--rig", "bad.toml", "-o",
                               "e.json"]),
    ("reproduce-paper --duration-s 0.1", ["-m", "backstep.cli", "reproduce-paper", "-o", "r",
                                          "--duration-s", "0.1"]),
]

FILES = {
    "d.csv": "displacement_mm,force_N\n1,2\n2,3\n3,5\n4,8\n5,12\n6,17\n",
    "bad.csv": "displacement_mm,force_N\n1,2\n2,n/a\n",
    "bad.toml": "name = 'x'\n",
    "empty.json": "{}\n",
    "s.json": '{"schema": "backstep.specimen/1", "specimen": {"kind": "linear", "coefficients_N":'
              ' [10.0, 300000.0], "valid_range_m": [0.0008, 0.0018]}}\n',
}


def run_once(args: list[str], cwd: Path, env: dict[str, str]) -> tuple[float, float, int]:
    """(wall s, child CPU s, exit status) of one fresh process."""
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, *args], cwd=cwd, env=env, capture_output=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return wall, cpu, proc.returncode


def measure(args: list[str], cwd: Path, env: dict[str, str], repeat: int
            ) -> tuple[float, float, float, int]:
    """(median wall, best wall, median CPU, exit status), interleaving nothing else."""
    runs = [run_once(args, cwd, env) for _ in range(repeat)]
    walls, cpus = [r[0] for r in runs], [r[1] for r in runs]
    return statistics.median(walls), min(walls), statistics.median(cpus), runs[-1][2]


def environment(tree: Path | None) -> dict[str, str]:
    env = dict(os.environ)
    if tree is not None:
        env["PYTHONPATH"] = str(tree) + (os.pathsep + env["PYTHONPATH"]
                                         if env.get("PYTHONPATH") else "")
    return env


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=7, help="fresh processes per call")
    parser.add_argument("--baseline-tree", type=Path, default=None,
                        help="another checkout, timed side by side (first on PYTHONPATH)")
    args = parser.parse_args()
    ours_tree = Path(__file__).resolve().parents[1]
    print(f"machine: {platform.machine()}, {os.cpu_count()} CPUs, load average"
          f" {' '.join(f'{v:.2f}' for v in os.getloadavg())}, Python {platform.python_version()};"
          f" {args.repeat} fresh processes per call; target <= {TARGET_S} s")
    envs = {"ours": environment(ours_tree)}
    if args.baseline_tree is not None:
        envs["baseline tree"] = environment(args.baseline_tree.resolve())
    head = (f"{'call':<38} {'exit':>4}  {'wall median':>11} {'best':>6} {'CPU':>6}"
            f" {'wall/pass':>9} {'CPU/pass':>8}")
    if "baseline tree" in envs:
        head += f"  | {'before: wall':>12} {'CPU':>6}  {'before/ours CPU':>15}"
    print(head)
    worst = worst_cpu = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        cwd = Path(tmp)
        for name, text in FILES.items():
            (cwd / name).write_text(text)
        base_cpu = base_wall = float("nan")
        for label, call in CALLS:
            med, best, cpu, code = measure(call, cwd, envs["ours"], args.repeat)
            if label.endswith("(baseline)"):
                base_cpu, base_wall = cpu, med
            elif "backstep" in " ".join(call):
                worst, worst_cpu = max(worst, med), max(worst_cpu, cpu)
            line = (f"{label:<38} {code:>4}  {med:>9.3f} s {best:>6.3f} {cpu:>6.3f}"
                    f" {med / base_wall:>9.1f} {cpu / base_cpu:>8.1f}")
            if "baseline tree" in envs and call[:1] == ["-m"]:
                bmed, _, bcpu, _ = measure(call, cwd, envs["baseline tree"], args.repeat)
                line += f"  | {bmed:>10.3f} s {bcpu:>6.3f}  {bcpu / max(cpu, 1e-9):>14.1f}x"
            print(line, flush=True)
    print(f"slowest backstep call: median {worst:.3f} s wall, {worst_cpu:.3f} s CPU"
          f" (wall {'meets' if worst <= TARGET_S else 'misses'} the {TARGET_S} s target at this"
          f" load; CPU {'meets' if worst_cpu <= TARGET_S else 'misses'} it)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
