"""Fitting: recovery of known curves, continuity, unsorted cyclic data, the selection report."""

from __future__ import annotations

import numpy as np
import pytest

from backstep.fitting import (
    compare_models,
    fit_specimen,
    load_specimen_csv,
    report_table,
    specimen_file,
)
from backstep.rig import paper_rig
from backstep.validation import ValidationSpecimen


def test_polynomial_recovers_the_paper_curve_and_its_derivatives(case1):
    x = np.linspace(0.8e-3, 1.8e-3, 150)
    res = fit_specimen(x, case1.evaluate(x)[0], "poly", degree=4)
    xs = np.linspace(0.85e-3, 1.75e-3, 20)
    for a, b in zip(res.model.evaluate(xs), case1.evaluate(xs), strict=True):
        np.testing.assert_allclose(a, b, rtol=1e-6, atol=1e-6 * np.abs(b).max())
    assert res.report.rms_residual_N < 1e-6 and res.report.parameters == 5


def test_pwl_is_continuous_with_optimised_breakpoints():
    rng = np.random.default_rng(1)
    x = rng.uniform(0, 3e-3, 300)
    true_breaks = (1e-3, 2.2e-3)
    f = np.where(x < 1e-3, 1e5 * x, np.where(x < 2.2e-3, 100 + 5e5 * (x - 1e-3),
                                               700 + 1e6 * (x - 2.2e-3)))
    res = fit_specimen(x, f + rng.normal(0, 0.5, x.size), "pwl", segments=3)
    m = res.model
    b = np.asarray(m.breakpoints_m)
    np.testing.assert_allclose(b[1:-1], true_breaks, atol=2e-5)
    for i in range(1, len(b) - 1):  # continuous at every interior breakpoint
        left = m.slopes_N_per_m[i - 1] * b[i] + m.intercepts_N[i - 1]
        right = m.slopes_N_per_m[i] * b[i] + m.intercepts_N[i]
        assert left == pytest.approx(right, rel=1e-9)


def test_spline_on_cyclic_hysteresis_data_goes_through_the_mean(case1):
    spec = ValidationSpecimen(case1, 800.0, 1.5e5, 0.02)
    x, f = spec.cyclic_test(0.8e-3, 1.8e-3, 2.0, cycles=3)
    order = np.random.default_rng(0).permutation(x.size)  # unsorted input
    res = fit_specimen(x[order], f[order], "spline", segments=4)
    mid = np.linspace(0.9e-3, 1.7e-3, 9)
    # Loading and unloading straddle the backbone: the fit lies between the branches.
    np.testing.assert_allclose(res.model.evaluate(mid)[0], case1.evaluate(mid)[0],
                               rtol=0.05, atol=5.0)
    d2 = res.model.evaluate(np.linspace(0.8e-3, 1.8e-3, 400))[2]
    assert np.max(np.abs(np.diff(d2))) < 0.05 * np.ptp(d2)  # phi'' is smooth (C3)


def test_selection_report_ranks_derivatives(case1):
    x = np.linspace(0.8e-3, 1.8e-3, 200)
    f = case1.evaluate(x)[0]
    rows = {r.report.model: r.report for r in compare_models(x, f)}
    assert set(rows) == {"poly", "linear", "pwl", "spline"}
    assert rows["poly"].ddphi_rms_error_rel < rows["pwl"].ddphi_rms_error_rel
    assert rows["linear"].dphi_rms_error_rel > rows["poly"].dphi_rms_error_rel
    assert "phi-2prime err" in report_table(list(compare_models(x, f)), "poly")


def test_too_few_points_and_units(rig, tmp_path):
    with pytest.raises(ValueError, match="needs at least"):
        fit_specimen(np.array([1e-3, 2e-3]), np.array([1.0, 2.0]), "poly", degree=4)
    p = tmp_path / "d.csv"
    p.write_text("force_kN,displacement_V\n0.1,0.8\n0.2,1.0\n0.3,1.2\n")
    data = load_specimen_csv(p, rig)  # column order free, volts through the calibration
    np.testing.assert_allclose(data.displacement_m, [0.8e-3, 1.0e-3, 1.2e-3])
    np.testing.assert_allclose(data.force_N, [100.0, 200.0, 300.0])


def test_lab_dialects_load_the_same_data(rig, tmp_path):
    plain = tmp_path / "plain.csv"
    plain.write_text("displacement_mm,force_N\n0.8,100\n1.25,300.5\n1.7,600\n")
    lab = tmp_path / "lab.csv"
    lab.write_bytes("# Prüfstand 2\nWeg;Displacement (mm);Force [N]\n1;0,8;100\n2;1,25;300,5\n"
                    "3;1,7;600\n".encode("latin-1"))
    a, b = load_specimen_csv(plain, rig), load_specimen_csv(lab, rig)
    np.testing.assert_array_equal(a.displacement_m, b.displacement_m)
    np.testing.assert_array_equal(a.force_N, b.force_N)
    said = "\n".join(b.assumptions)
    assert "Latin-1" in said and "decimal comma" in said and "ignored column(s): 'Weg'" in said


def test_pwl_search_on_bins_finds_the_breakpoints_of_long_data():
    rng = np.random.default_rng(3)
    x = rng.uniform(0, 3e-3, 60_000)  # more distinct points than PWL_SEARCH_BINS
    f = np.where(x < 1e-3, 1e5 * x, np.where(x < 2.2e-3, 100 + 5e5 * (x - 1e-3),
                                               700 + 1e6 * (x - 2.2e-3)))
    res = fit_specimen(x, f + rng.normal(0, 0.5, x.size), "pwl", segments=3)
    np.testing.assert_allclose(np.asarray(res.model.breakpoints_m)[1:-1], (1e-3, 2.2e-3),
                               atol=3e-6)
    assert res.report.rms_residual_N < 0.6  # the final fit uses every point


def test_compare_models_reports_progress_and_skips_what_the_data_cannot_support(case1):
    x = np.linspace(0.8e-3, 1.8e-3, 6)
    lines = []
    rows = compare_models(x, case1.evaluate(x)[0], progress=lines.append)
    assert [r.report.model for r in rows] == ["poly", "linear", "pwl"]  # spline needs 9
    assert lines == ["  fitting poly (1/4)", "  fitting linear (2/4)", "  fitting pwl (3/4)"]


X = np.linspace(1e-3, 2e-3, 20)
MISUSES = [  # (call, exception, message)
    (lambda: fit_specimen(X, np.r_[X[:-1], np.nan], "poly"), ValueError,
     "f: expected finite numbers, got nan at index 19"),
    (lambda: fit_specimen(np.r_[np.inf, X[1:]], X, "poly"), ValueError,
     "x: expected finite numbers, got inf at index 0"),
    (lambda: fit_specimen(X, X[:-1], "poly"), ValueError,
     "x and f: expected arrays of equal length, got 20 and 19"),
    (lambda: fit_specimen([], [], "linear"), ValueError, "x and f: expected data"),
    (lambda: fit_specimen("1,2,3", X, "poly"), TypeError, "x: expected an array of numbers"),
    (lambda: fit_specimen(X, ["a"] * 20, "poly"), TypeError, "f: expected an array of numbers"),
    (lambda: fit_specimen(X, None, "poly"), TypeError, "f: expected an array of numbers"),
    (lambda: fit_specimen(np.c_[X, X], np.c_[X, X], "poly"), ValueError,
     "x: expected a 1-D array, got shape \\(20, 2\\)"),
    (lambda: fit_specimen(1e-3, 1.0, "poly"), ValueError, "x: expected a 1-D array"),
    (lambda: fit_specimen(X, X, "cubic"), ValueError, "model: expected one of poly, linear, pwl, spline"),
    (lambda: fit_specimen(X, X, 3), ValueError, "model: expected one of"),
    (lambda: fit_specimen(X, X, "poly", degree=4.5), TypeError, "degree: expected an integer"),
    (lambda: fit_specimen(X, X, "poly", degree=True), TypeError, "degree: expected an integer"),
    (lambda: fit_specimen(X, X, "poly", degree=13), ValueError, "degree: expected 0..12, got 13"),
    (lambda: fit_specimen(X, X, "pwl", segments=0), ValueError, "segments: expected 1..50, got 0"),
    (lambda: fit_specimen(X, X, "pwl", optimise_breakpoints="yes"), TypeError, "optimise_breakpoints"),
    (lambda: compare_models(X, X[:3]), ValueError, "x and f: expected arrays of equal length"),
    (lambda: compare_models(X, X, segments=99), ValueError, "segments: expected 1..50"),
    (lambda: report_table(compare_models(X, X)[0]), TypeError, "results: expected a list of FitResult"),
    (lambda: specimen_file("case1", "x.csv"), TypeError, "model: expected a SpecimenModel"),
    (lambda: load_specimen_csv("x.csv", None), TypeError, "rig: expected a backstep.rig.Rig"),
    (lambda: load_specimen_csv(None, paper_rig()), TypeError, "path: expected a file name"),
]


@pytest.mark.parametrize(("call", "error", "needle"), MISUSES)
def test_misuse_names_the_argument(call, error, needle):
    with pytest.raises(error, match=needle):
        call()
