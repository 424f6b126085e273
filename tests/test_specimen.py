"""Specimen models: values against the paper's volts, AD derivatives against differences."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
from scipy.interpolate import BSpline, make_interp_spline

from backstep.specimen import (
    PAPER_CASES_V,
    BSplineSpecimen,
    LinearSpecimen,
    PiecewiseLinearSpecimen,
    PolynomialSpecimen,
    ScaledSpecimen,
    paper_case,
    specimen_from_dict,
)


def _volts(case: int, xv: np.ndarray) -> np.ndarray:
    spec = PAPER_CASES_V[case]
    if case in (1, 3):
        return np.polyval(spec["coefficients_V"][::-1], xv)
    b = spec["breakpoints_V"]
    out = np.empty_like(xv)
    for i, x in enumerate(xv):
        seg = 0 if x <= b[1] else (1 if x <= b[2] else 2)
        out[i] = spec["slopes"][seg] * x + spec["intercepts_V"][seg]
    return out


@pytest.mark.parametrize("case", [1, 2, 3])
def test_paper_cases_match_printed_equations_in_volts(rig, case):
    m = paper_case(case, rig)
    xv = np.linspace(0.8, 1.8, 41)
    phi, _, _ = m.evaluate(xv / rig.sensors.displacement_V_per_m)
    np.testing.assert_allclose(phi * rig.sensors.force_V_per_N, _volts(case, xv), rtol=1e-12,
                               atol=1e-12)
    assert m.valid_range_m == pytest.approx((0.8e-3, 1.8e-3))


def _spline_model() -> BSplineSpecimen:
    x = np.linspace(0.5e-3, 2e-3, 12)
    spl = make_interp_spline(x, 1e5 * x + 3e8 * x**2 + np.sin(3e3 * x) * 20, k=5)
    return BSplineSpecimen(valid_range_m=(x[0], x[-1]), knots_m=tuple(spl.t),
                           coefficients_N=tuple(spl.c), degree=5)


MODELS = {
    "poly": PolynomialSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(10.0, 2e5, -3e7, 4e10)),
    "linear": LinearSpecimen(valid_range_m=(0, 2e-3), coefficients_N=(10.0, 7e5)),
    "pwl": PiecewiseLinearSpecimen(valid_range_m=(0, 2e-3), breakpoints_m=(0, 1e-3, 1.5e-3, 2e-3),
                                   slopes_N_per_m=(1e5, 7e5, 1.4e6),
                                   intercepts_N=(80.0, -520.0, -1570.0)),
    "bspline": _spline_model(),
}


@pytest.mark.parametrize("name", list(MODELS))
def test_ad_derivatives_match_finite_differences(name):
    m = MODELS[name]
    lo, hi = m.valid_range_m
    # Points away from breakpoints / knots (derivatives are one-sided there).
    xs = np.linspace(lo, hi, 23)[1:-1] + 1.234e-6
    _, d1, d2 = m.evaluate(xs)
    h = 1e-8
    phi_p, d1_p, _ = m.evaluate(xs + h)
    phi_m, d1_m, _ = m.evaluate(xs - h)
    np.testing.assert_allclose(d1, (phi_p - phi_m) / (2 * h), rtol=1e-5, atol=1e-6 * np.abs(d1).max())
    np.testing.assert_allclose(d2, (d1_p - d1_m) / (2 * h), rtol=1e-4,
                               atol=1e-5 * max(np.abs(d2).max(), 1.0))


def test_bspline_matches_scipy_inside_and_extrapolates():
    m = _spline_model()
    spl = BSpline(np.array(m.knots_m), np.array(m.coefficients_N), m.degree)
    xs = np.linspace(0.3e-3, 2.2e-3, 57)  # also outside the data range
    phi, d1, d2 = m.evaluate(xs)
    np.testing.assert_allclose(phi, spl(xs), rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(d1, spl.derivative(1)(xs), rtol=1e-7, atol=1e-3)
    np.testing.assert_allclose(d2, spl.derivative(2)(xs), rtol=1e-6, atol=1.0)


def test_piecewise_linear_ad_at_and_between_breaks(rig):
    m = paper_case(2, rig)
    b = m.breakpoints_m
    f = m.function()
    # Between: slope of the segment, phi'' = 0.
    for i in range(3):
        mid = 0.5 * (b[i] + b[i + 1])
        _, d1, d2 = f(mid)
        assert float(d1) == pytest.approx(m.slopes_N_per_m[i])
        assert float(d2) == 0.0
    # At a break: the left segment (segments are (b_i, b_(i+1)]) - value and slope.
    phi, d1, _ = f(b[1])
    assert float(phi) == pytest.approx(m.intercepts_N[0] + m.slopes_N_per_m[0] * b[1])
    assert float(d1) == pytest.approx(m.slopes_N_per_m[0])
    # Case 2 is discontinuous as printed: a jump of ~24 N at 1.0 V.
    jump = float(f(b[1] + 1e-12)[0]) - float(phi)
    assert abs(jump) > 20.0
    # End segments extend beyond the range.
    assert float(f(b[-1] + 1e-3)[1]) == pytest.approx(m.slopes_N_per_m[-1])
    assert float(f(b[0] - 1e-3)[1]) == pytest.approx(m.slopes_N_per_m[0])


@pytest.mark.parametrize("name", list(MODELS))
def test_dict_round_trip(name):
    m = MODELS[name]
    again = specimen_from_dict(m.to_dict())
    xs = np.linspace(0, 2e-3, 9)
    np.testing.assert_allclose(again.evaluate(xs)[0], m.evaluate(xs)[0], rtol=1e-15)


@pytest.mark.parametrize(
    ("data", "match"),
    [
        ({"kind": "cubic"}, "kind"),
        ({"kind": "polynomial", "coefficients_N": [1]}, "valid_range_m"),
        ({"kind": "polynomial", "coefficients_N": [], "valid_range_m": [0, 1]}, "empty"),
        ({"kind": "polynomial", "coefficients_N": ["a"], "valid_range_m": [0, 1]}, "numbers"),
        ({"kind": "linear", "coefficients_N": [1, 2, 3], "valid_range_m": [0, 1]}, "c0, c1"),
        ({"kind": "piecewise_linear", "breakpoints_m": [0, 1], "slopes_N_per_m": [1, 2],
          "intercepts_N": [0], "valid_range_m": [0, 1]}, "slopes"),
        ({"kind": "bspline", "knots_m": [0, 1], "coefficients_N": [1], "degree": 3,
          "valid_range_m": [0, 1]}, "knots"),
        ({"kind": "polynomial", "coefficients_N": [1], "valid_range_m": [1, 0]}, "low < high"),
    ],
)
def test_invalid_specimens_raise(data, match):
    with pytest.raises(ValueError, match=match):
        specimen_from_dict(data)


def test_generated_c_of_specimen_function(tmp_path):
    import subprocess

    f = MODELS["pwl"].function()
    cg = ca.CodeGenerator("phi.c")
    cg.add(f)
    cg.generate(str(tmp_path) + "/")
    so = tmp_path / "phi.so"
    subprocess.run(["gcc", "-O1", "-shared", "-fPIC", str(tmp_path / "phi.c"), "-o", str(so)],
                   check=True)
    ext = ca.external(f.name(), str(so))
    for x in np.linspace(-1e-3, 3e-3, 17):
        for a, b in zip(ext(x), f(x), strict=True):
            assert float(a) == pytest.approx(float(b), rel=1e-14, abs=1e-14)


def test_evaluate_is_linear_in_the_points_and_exact_for_structural_zeros():
    # phi'' of a line is structurally zero: CasADi's column-wise call was quadratic in n there.
    line = LinearSpecimen(valid_range_m=(0.0, 2e-3), coefficients_N=(10.0, 3e5))
    x = np.linspace(0.0, 2e-3, 50_000)
    phi, d1, d2 = line.evaluate(x)
    np.testing.assert_array_equal(phi, 10.0 + 3e5 * x)
    assert np.all(d1 == 3e5) and np.all(d2 == 0.0) and phi.shape == (50_000,)
    empty = line.evaluate(np.array([]))
    assert all(a.shape == (0,) for a in empty)
    np.testing.assert_array_equal(line.evaluate([[1e-3], [2e-3]])[0], [310.0, 610.0])


@pytest.mark.parametrize(("call", "error", "needle"), [
    (lambda rig, m: m.evaluate("1e-3"), TypeError, "x1: expected numbers"),
    (lambda rig, m: m.evaluate(["a", "b"]), TypeError, "x1: expected numbers"),
    (lambda rig, m: paper_case(True, rig), ValueError, "case must be 1, 2 or 3"),
    (lambda rig, m: paper_case(4, rig), ValueError, "case must be 1, 2 or 3"),
    (lambda rig, m: paper_case(1, None), TypeError, "rig: expected a backstep.rig.Rig"),
    (lambda rig, m: paper_case(1, "paper"), TypeError, "rig: expected a backstep.rig.Rig"),
    (lambda rig, m: PolynomialSpecimen(valid_range_m=(0, 1), coefficients_N="123"), ValueError,
     "coefficients_N must be a list of numbers"),
    (lambda rig, m: PolynomialSpecimen(valid_range_m=(0, 1), coefficients_N=(1.0, True)),
     ValueError, "coefficients_N must be a list of numbers"),
    (lambda rig, m: PolynomialSpecimen(valid_range_m="01", coefficients_N=(1.0,)), ValueError,
     "valid_range_m must be a list of numbers"),
    (lambda rig, m: PolynomialSpecimen(valid_range_m=(0, float("nan")), coefficients_N=(1.0,)),
     ValueError, "valid_range_m must be finite"),
    (lambda rig, m: ScaledSpecimen(valid_range_m=(0, 1), base="case1", scale=1.1), TypeError,
     "ScaledSpecimen.base: expected a SpecimenModel"),
    (lambda rig, m: ScaledSpecimen(valid_range_m=(0, 1), base=m, scale=float("nan")), ValueError,
     "ScaledSpecimen.scale"),
    (lambda rig, m: ScaledSpecimen(valid_range_m=(0, 1), base=m, scale=-1.0), ValueError,
     "ScaledSpecimen.scale: expected a positive"),
    (lambda rig, m: specimen_from_dict("polynomial"), ValueError, "expected an object with a 'kind'"),
    (lambda rig, m: specimen_from_dict({"kind": ["polynomial"]}), ValueError, "specimen.kind"),
    (lambda rig, m: specimen_from_dict({"kind": "polynomial", "valid_range_m": 1.0}), ValueError,
     "specimen.valid_range_m: expected a list of numbers"),
    (lambda rig, m: specimen_from_dict({"kind": "polynomial", "valid_range_m": [0, 1],
                                        "coefficients_N": {"c0": 1}}), ValueError,
     "specimen.coefficients_N: expected a list"),
    (lambda rig, m: specimen_from_dict({"kind": "polynomial", "valid_range_m": [0, 1],
                                        "coefficients_N": [1], "fit_statistics": 3}), ValueError,
     "specimen.fit_statistics"),
])
def test_misuse_names_the_argument(rig, case1, call, error, needle):
    with pytest.raises(error, match=needle):
        call(rig, case1)


def test_the_least_loaded_position_is_where_the_force_is_smallest(rig):  # type: ignore[no-untyped-def]
    from backstep.specimen import LinearSpecimen, least_loaded_position

    # Case 1's fit is slack at its low end; a tension-compression coupon is unloaded at 0.
    assert least_loaded_position(paper_case(1, rig)) == paper_case(1, rig).valid_range_m[0]
    coupon = LinearSpecimen(valid_range_m=(-8e-5, 8e-5), coefficients_N=(0.0, 4.9e7))
    assert least_loaded_position(coupon) == pytest.approx(0.0, abs=1e-9)
    tension = LinearSpecimen(valid_range_m=(1e-5, 5e-5), coefficients_N=(-300.0, 3e7))
    assert least_loaded_position(tension) == pytest.approx(1e-5, abs=1e-9)
