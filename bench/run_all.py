"""Run every benchmark in bench/ in turn and print each one's ratio against its baseline.

    .venv/bin/python bench/run_all.py
"""

from __future__ import annotations

import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).parent
# bench_design_models.py (35 min) and bench_estimators.py (tunes 6 structures) are run
# on their own; their tables are in bench/README.md.
SCRIPTS = ["bench_simulation.py", "bench_tuning.py", "bench_c.py", "bench_fit.py",
           "bench_identify.py", "bench_verify.py", "ablation_validation.py",
           "bench_startup.py"]


def main() -> int:
    print(f"# backstep benchmarks on {platform.node() or 'this machine'}: {platform.machine()},"
          f" {platform.system()} {platform.release()}, Python {platform.python_version()}")
    try:
        import os

        print(f"# {os.cpu_count()} CPUs")
    except Exception:  # pragma: no cover - informational only
        pass
    status = 0
    for name in SCRIPTS:
        print(f"\n## {name}\n", flush=True)
        t0 = time.perf_counter()
        proc = subprocess.run([sys.executable, str(HERE / name)], capture_output=True, text=True)
        print(f"({time.perf_counter() - t0:.0f} s)")
        print(proc.stdout.rstrip())
        if proc.returncode != 0:
            print(proc.stderr.rstrip()[-2000:])
            status = 1
    return status


if __name__ == "__main__":
    sys.exit(main())
