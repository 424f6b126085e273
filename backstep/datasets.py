"""Example specimen data sets, made here (deterministic seeds), for the CLI workflow.

* ``case1_volts.csv``: the paper's Case 1 curve (Eq. 2) sampled in volts (load cell V
  against displacement V), with 2 mV of noise - what the paper fitted.
* ``rubber_mm_N.csv``: a stiffer, strongly progressive rubber pad in mm and N, 120
  points in random order with repeats.
* ``cyclic_hysteresis.csv``: three loading/unloading cycles of the viscoelastic
  validation specimen at 2 Hz (loading above unloading), in mm and kN with 1 N noise.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from backstep.rig import paper_rig
from backstep.specimen import PAPER_CASES_V, PolynomialSpecimen, paper_case
from backstep.validation import ValidationSpecimen

__all__ = ["write_examples"]


def _write(path: Path, header: tuple[str, str], rows: np.ndarray) -> None:
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(header)
        for a, b in rows:
            w.writerow([f"{a:.6g}", f"{b:.6g}"])


def write_examples(folder: str | Path) -> dict[str, str]:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(2002)
    rig = paper_rig()
    xv = np.linspace(0.8, 1.8, 101)
    fv = np.polyval(PAPER_CASES_V[1]["coefficients_V"][::-1], xv) + rng.normal(0, 2e-3, xv.size)
    _write(folder / "case1_volts.csv", ("displacement_V", "force_V"), np.c_[xv, fv])

    pad = PolynomialSpecimen(valid_range_m=(0.5e-3, 2.5e-3),
                             coefficients_N=(20.0, 4.0e5, 3.0e8, 6.0e10))
    xm = np.round(rng.uniform(0.5e-3, 2.5e-3, 100), 5)
    xm = np.r_[xm, xm[:20]]  # repeats
    fm = pad.evaluate(xm)[0] + rng.normal(0, 3.0, xm.size)
    _write(folder / "rubber_mm_N.csv", ("displacement_mm", "force_N"), np.c_[xm * 1e3, fm])

    spec = ValidationSpecimen(paper_case(1, rig), damping_N_s_per_m=800.0,
                              maxwell_stiffness_N_per_m=1.5e5, maxwell_time_constant_s=0.02)
    xc, fc = spec.cyclic_test(0.8e-3, 1.8e-3, 2.0, cycles=3, samples_per_cycle=200)
    fc = fc + rng.normal(0, 1.0, fc.size)
    _write(folder / "cyclic_hysteresis.csv", ("displacement_mm", "force_kN"),
           np.c_[xc * 1e3, fc * 1e-3])
    return {
        "case1_volts.csv": "the paper's Case 1 curve (Eq. 2) in volts, 101 points, 2 mV noise",
        "rubber_mm_N.csv": "a progressive rubber pad in mm and N, 120 unsorted points with repeats",
        "cyclic_hysteresis.csv": "3 cycles of a viscoelastic specimen at 2 Hz in mm and kN (hysteresis)",
    }
