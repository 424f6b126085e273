"""``backstep fit`` on 1e4, 1e5 and 1e6 rows: linear in the row count.

Ours: what the command does between reading the file and writing the specimen file
(``load_specimen_csv`` of every dialect the reader accepts, then the four-model
selection report, pwl with its breakpoint search, and the chosen model), in process.
Baseline, linear by construction and on the same file: ``numpy.loadtxt`` and one
``numpy.polyfit`` of degree 4. The ratio ours/baseline staying flat from 1e4 to 1e6
rows is the claim; its value says what the report and the CSV dialects cost on top.

Also side by side, the quadratic part found in the old code: CasADi's column-wise
call of the stiffness Function on n points (what ``SpecimenModel.evaluate`` did), now
``Function.map(n)``. With a structurally zero output (phi'' of a line) the call was
quadratic: ``fit`` took 2.8 s at 1e4 rows, 78 s at 1e5 and did not finish at 1e6.

    .venv/bin/python bench/bench_fit.py
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from backstep.fitting import compare_models, load_specimen_csv
from backstep.rig import paper_rig
from backstep.specimen import LinearSpecimen


def cyclic_data(n: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """Three loading cycles of a progressive specimen with hysteresis and 1 N noise (mm, N)."""
    rng = np.random.default_rng(seed)
    t = np.linspace(0.0, 3.0, n)
    x = 1.3 + 0.5 * np.sin(2 * np.pi * t)
    f = 20 + 400 * x + 300 * x**2 + 60 * x**3 + 30 * np.cos(2 * np.pi * t) + rng.normal(0, 1, n)
    return x, f


def timed(fn, repeat: int = 1) -> float:  # type: ignore[no-untyped-def]
    best = float("inf")
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    print(f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, {os.cpu_count()} CPUs,"
          f" Python {platform.python_version()}, numpy {np.__version__}")
    rig = paper_rig()
    print("rows       ours: read + 4-model report   baseline: loadtxt + polyfit   ratio   ours per row")
    with tempfile.TemporaryDirectory() as tmp:
        for n in (10_000, 100_000, 1_000_000):
            x, f = cyclic_data(n)
            path = Path(tmp) / f"data_{n}.csv"
            np.savetxt(path, np.c_[x, f], delimiter=",", header="displacement_mm,force_N",
                       comments="", fmt="%.6g")
            repeat = 3 if n <= 100_000 else 1

            def ours(path: Path = path) -> None:
                data = load_specimen_csv(path, rig)
                results = compare_models(data.displacement_m, data.force_N)
                assert {r.report.model for r in results} == {"poly", "linear", "pwl", "spline"}

            def baseline(path: Path = path) -> None:
                d = np.loadtxt(path, delimiter=",", skiprows=1)
                np.polyfit(d[:, 0] * 1e-3, d[:, 1], 4)

            t_ours, t_base = timed(ours, repeat), timed(baseline, repeat)
            print(f"{n:>9,}  {t_ours:27.3f} s  {t_base:26.3f} s  {t_ours / t_base:6.1f}x"
                  f"  {1e6 * t_ours / n:8.2f} us")

    print("\nthe quadratic part, side by side (phi, phi', phi'' of a line at n points):")
    model = LinearSpecimen(valid_range_m=(0.0, 2e-3), coefficients_N=(10.0, 3e5))
    fn = model.function()
    print("    n   old: Function(x) column-wise   new: evaluate (map(n))   ratio")
    for n in (5_000, 10_000, 20_000):
        x = np.linspace(0.0, 2e-3, n).reshape(1, -1)
        t_old = timed(lambda x=x: fn(x))
        t_new = timed(lambda x=x: model.evaluate(x), 3)
        old, new = np.asarray(fn(x)[0]).ravel(), model.evaluate(x)[0]
        assert np.array_equal(old, new)
        print(f"{n:>6,}  {t_old:28.3f} s  {t_new:22.4f} s  {t_old / t_new:6.0f}x")


if __name__ == "__main__":
    main()
