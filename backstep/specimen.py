"""Specimen stiffness models phi(x1): force in N of the displacement x1 in m.

Each model is a frozen dataclass that builds a CasADi expression of x1; phi' and
phi'' come from AD (:meth:`SpecimenModel.function`). The paper's three fits (Eqs. 2-4)
are written in volts (load-cell V against displacement V) and converted through the
rig's calibrations by :func:`paper_case`.

What AD gives for the piecewise-linear model: between breakpoints phi' is the
segment's slope and phi'' is exactly 0; at a breakpoint ``b`` the value and both
derivatives are those of the segment on the left (segments are ``(b_i, b_(i+1)]``).
The jumps themselves (Case 2 is discontinuous at 1.0 V and 1.5 V) are invisible to
AD: no Dirac term appears in phi', which is one reason Case 2 tracks worse.

Examples
--------
>>> import numpy as np
>>> from backstep.rig import paper_rig
>>> m = paper_case(1, paper_rig())
>>> phi, dphi, ddphi = m.evaluate(np.array([1.3e-3]))
>>> round(float(phi[0]), 1), bool(dphi[0] > 0)
(226.7, True)
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, ClassVar, Literal

import casadi as ca
import numpy as np

from backstep.rig import Rig

__all__ = [
    "SpecimenModel",
    "PolynomialSpecimen",
    "LinearSpecimen",
    "PiecewiseLinearSpecimen",
    "BSplineSpecimen",
    "paper_case",
    "specimen_from_dict",
    "PAPER_CASES_V",
]

SpecimenKind = Literal["polynomial", "linear", "piecewise_linear", "bspline"]


def _finite_tuple(name: str, values: Sequence[float], owner: str) -> tuple[float, ...]:
    if isinstance(values, str | bytes) or any(isinstance(v, str | bytes | bool) for v in
                                              (values if isinstance(values, Sequence) else ())):
        raise ValueError(f"{owner}.{name} must be a list of numbers, got {values!r}")
    try:
        out = tuple(float(v) for v in values)
    except (TypeError, ValueError):
        raise ValueError(f"{owner}.{name} must be a list of numbers, got {values!r}") from None
    if not all(math.isfinite(v) for v in out):
        raise ValueError(f"{owner}.{name} must be finite, got {out}")
    return out


def _points(name: str, values: Any) -> np.ndarray:
    """Numbers as a flat float array; TypeError naming the argument otherwise."""
    if isinstance(values, str | bytes) or (isinstance(values, np.ndarray) and values.dtype.kind
                                           not in "biuf"):
        raise TypeError(f"{name}: expected numbers (displacements in m), got {values!r}")
    try:
        return np.atleast_1d(np.asarray(values, dtype=float)).ravel()
    except (TypeError, ValueError):
        raise TypeError(f"{name}: expected numbers (displacements in m), got {values!r}") from None


@dataclass(frozen=True)
class SpecimenModel:
    """Base class: a stiffness curve phi(x1) with a valid range."""

    valid_range_m: tuple[float, float]
    fit_statistics: dict[str, float] = field(default_factory=dict, compare=False, kw_only=True)
    kind: ClassVar[SpecimenKind]

    def __post_init__(self) -> None:
        lo, hi = _finite_tuple("valid_range_m", self.valid_range_m, type(self).__name__)
        if not lo < hi:
            raise ValueError(f"{type(self).__name__}.valid_range_m must be (low, high) with low < high")
        object.__setattr__(self, "valid_range_m", (lo, hi))

    def force_expr(self, x1: ca.SX | ca.MX) -> ca.SX | ca.MX:
        """phi(x1) in N as a CasADi expression."""
        raise NotImplementedError

    def function(self) -> ca.Function:
        """Named ``Function`` x1 -> (phi, dphi, ddphi), derivatives by AD (built once)."""
        return self._function

    @functools.cached_property
    def _function(self) -> ca.Function:
        x = ca.SX.sym("x1")
        phi = self.force_expr(x)
        d1 = ca.jacobian(phi, x)
        d2 = ca.jacobian(d1, x)
        return ca.Function(
            f"phi_{self.kind}", [x], [phi, d1, d2], ["x1"], ["phi", "dphi", "ddphi"]
        )

    def evaluate(self, x1: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """phi, phi', phi'' at the points ``x1`` (m), as numpy arrays (flattened)."""
        x1 = _points("x1", x1)
        if x1.size == 0:
            return x1.copy(), x1.copy(), x1.copy()
        # map(n), not a call with n columns: CasADi's column-wise call is quadratic in n
        # when an output is structurally zero (phi'' of a line: 1e4 points 0.9 s, 2e4 2.4 s).
        phi, d1, d2 = self.function().map(x1.size)(x1.reshape(1, -1))
        return (np.asarray(phi).ravel(), np.asarray(d1).ravel(), np.asarray(d2).ravel())

    def to_dict(self) -> dict[str, Any]:
        raise NotImplementedError

    def _common_dict(self) -> dict[str, Any]:
        return {"valid_range_m": list(self.valid_range_m), "fit_statistics": dict(self.fit_statistics)}


@dataclass(frozen=True)
class PolynomialSpecimen(SpecimenModel):
    """phi(x1) = sum_k c_k x1^k, coefficients in ascending powers (N/m^k)."""

    coefficients_N: tuple[float, ...] = ()
    kind: ClassVar[SpecimenKind] = "polynomial"

    def __post_init__(self) -> None:
        super().__post_init__()
        c = _finite_tuple("coefficients_N", self.coefficients_N, type(self).__name__)
        if len(c) == 0:
            raise ValueError(f"{type(self).__name__}.coefficients_N must not be empty")
        object.__setattr__(self, "coefficients_N", c)

    def force_expr(self, x1: ca.SX | ca.MX) -> ca.SX | ca.MX:
        # Horner form: fewer operations and better conditioning in the exported C.
        acc = self.coefficients_N[-1] + 0 * x1
        for c in reversed(self.coefficients_N[:-1]):
            acc = acc * x1 + c
        return acc

    def to_dict(self) -> dict[str, Any]:
        return {"kind": self.kind, "coefficients_N": list(self.coefficients_N), **self._common_dict()}


@dataclass(frozen=True)
class LinearSpecimen(PolynomialSpecimen):
    """phi(x1) = c0 + c1 x1 (the paper's Case 3 form)."""

    kind: ClassVar[SpecimenKind] = "linear"

    def __post_init__(self) -> None:
        super().__post_init__()
        if len(self.coefficients_N) != 2:
            raise ValueError("LinearSpecimen.coefficients_N must be [c0, c1]")


@dataclass(frozen=True)
class PiecewiseLinearSpecimen(SpecimenModel):
    """Lines on (b_i, b_(i+1)]; the end segments extend beyond the breakpoints.

    The lines need not meet (the paper's Case 2 does not).
    """

    breakpoints_m: tuple[float, ...] = ()
    slopes_N_per_m: tuple[float, ...] = ()
    intercepts_N: tuple[float, ...] = ()
    kind: ClassVar[SpecimenKind] = "piecewise_linear"

    def __post_init__(self) -> None:
        super().__post_init__()
        name = type(self).__name__
        b = _finite_tuple("breakpoints_m", self.breakpoints_m, name)
        s = _finite_tuple("slopes_N_per_m", self.slopes_N_per_m, name)
        c = _finite_tuple("intercepts_N", self.intercepts_N, name)
        if len(b) < 2 or any(b1 <= b0 for b0, b1 in zip(b, b[1:], strict=False)):
            raise ValueError(f"{name}.breakpoints_m must be >= 2 strictly increasing values")
        if len(s) != len(b) - 1 or len(c) != len(b) - 1:
            raise ValueError(
                f"{name}: {len(b)} breakpoints need {len(b) - 1} slopes and intercepts,"
                f" got {len(s)} and {len(c)}"
            )
        object.__setattr__(self, "breakpoints_m", b)
        object.__setattr__(self, "slopes_N_per_m", s)
        object.__setattr__(self, "intercepts_N", c)

    def force_expr(self, x1: ca.SX | ca.MX) -> ca.SX | ca.MX:
        segs = [c + s * x1 for s, c in zip(self.slopes_N_per_m, self.intercepts_N, strict=True)]
        out = segs[-1]
        # Walk from the right: x1 <= b_(i+1) selects segment i (segments are (b_i, b_(i+1)]).
        for i in range(len(segs) - 2, -1, -1):
            out = ca.if_else(x1 <= self.breakpoints_m[i + 1], segs[i], out, True)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "breakpoints_m": list(self.breakpoints_m),
            "slopes_N_per_m": list(self.slopes_N_per_m),
            "intercepts_N": list(self.intercepts_N),
            **self._common_dict(),
        }


@dataclass(frozen=True)
class BSplineSpecimen(SpecimenModel):
    """A B-spline in scipy's ``BSpline(t, c, k)`` convention (extrapolating).

    Evaluated in CasADi as its piecewise-polynomial form (one polynomial per knot
    interval, in local coordinates) so that phi, phi' and phi'' are exact and the
    end polynomials extrapolate, unlike ``casadi.interpolant('bspline')`` which is 0
    outside its grid.
    """

    knots_m: tuple[float, ...] = ()
    coefficients_N: tuple[float, ...] = ()
    degree: int = 3
    kind: ClassVar[SpecimenKind] = "bspline"

    def __post_init__(self) -> None:
        super().__post_init__()
        name = type(self).__name__
        t = _finite_tuple("knots_m", self.knots_m, name)
        c = _finite_tuple("coefficients_N", self.coefficients_N, name)
        k = self.degree
        if not isinstance(k, int) or k < 1:
            raise ValueError(f"{name}.degree must be an integer >= 1, got {k!r}")
        if len(t) != len(c) + k + 1:
            raise ValueError(
                f"{name}: {len(c)} coefficients of degree {k} need {len(c) + k + 1} knots, got {len(t)}"
            )
        if any(b < a for a, b in zip(t, t[1:], strict=False)):
            raise ValueError(f"{name}.knots_m must be non-decreasing")
        object.__setattr__(self, "knots_m", t)
        object.__setattr__(self, "coefficients_N", c)

    def _ppoly(self) -> tuple[np.ndarray, np.ndarray]:
        from scipy.interpolate import BSpline, PPoly

        spl = BSpline(np.array(self.knots_m), np.array(self.coefficients_N), self.degree)
        pp = PPoly.from_spline(spl)
        # Keep only the non-degenerate intervals of the base interval.
        k = self.degree
        lo, hi = self.knots_m[k], self.knots_m[-k - 1]
        keep = [i for i in range(len(pp.x) - 1) if pp.x[i + 1] > pp.x[i] and lo <= pp.x[i] < hi]
        edges = np.array([pp.x[i] for i in keep] + [hi])
        return edges, pp.c[:, keep]

    def force_expr(self, x1: ca.SX | ca.MX) -> ca.SX | ca.MX:
        edges, coef = self._ppoly()

        def piece(j: int) -> ca.SX | ca.MX:
            dx = x1 - edges[j]
            acc = coef[0, j] + 0 * x1
            for c in coef[1:, j]:
                acc = acc * dx + c
            return acc

        n = coef.shape[1]
        out = piece(n - 1)
        for j in range(n - 2, -1, -1):
            out = ca.if_else(x1 < edges[j + 1], piece(j), out, True)
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "knots_m": list(self.knots_m),
            "coefficients_N": list(self.coefficients_N),
            "degree": self.degree,
            **self._common_dict(),
        }


def least_loaded_position(spec: SpecimenModel, points: int = 401) -> float:
    """The position within ``spec.valid_range_m`` where |phi| is smallest (m), on a grid of
    ``points``: where a stiffer or softer specimen should agree with its model for force and
    strain control (the unloaded point of a tension-compression coupon, the slack end of a
    compression-only fit), so that the test's force levels stay where the fit puts them."""
    lo, hi = spec.valid_range_m
    x = ca.SX.sym("x")
    phi = ca.Function("phi", [x], [spec.force_expr(x)])
    grid = np.linspace(lo, hi, points)
    f = np.abs(np.asarray(phi.map(points)(grid.reshape(1, -1))).ravel())
    return float(grid[int(np.argmin(f))])


@dataclass(frozen=True)
class ScaledSpecimen(SpecimenModel):
    """phi_s(x) = phi(pivot) + scale (phi(x) - phi(pivot)): a stiffer or softer specimen.

    Used for robustness scenarios (the true specimen differs from its fitted model); it
    is not a design-file specimen kind.
    """

    base: SpecimenModel | None = None
    scale: float = 1.0
    pivot_m: float = 0.0
    kind: ClassVar[SpecimenKind] = "scaled"  # type: ignore[assignment]

    def __post_init__(self) -> None:
        super().__post_init__()
        if not isinstance(self.base, SpecimenModel):
            raise TypeError(f"ScaledSpecimen.base: expected a SpecimenModel, got {self.base!r}")
        for name in ("scale", "pivot_m"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"ScaledSpecimen.{name}: expected a finite number, got {v!r}")
        if not self.scale > 0:
            raise ValueError(f"ScaledSpecimen.scale: expected a positive number, got {self.scale!r}")

    def force_expr(self, x1: ca.SX | ca.MX) -> ca.SX | ca.MX:
        assert self.base is not None
        pivot = self.base.force_expr(ca.DM(self.pivot_m))
        return pivot + self.scale * (self.base.force_expr(x1) - pivot)

    def to_dict(self) -> dict[str, Any]:
        raise ValueError("a scaled specimen is a robustness scenario, not a design-file model")


# The paper's fits, load-cell volts as a function of displacement volts.
PAPER_CASES_V: dict[int, dict[str, Any]] = {
    1: {"kind": "polynomial", "coefficients_V": [0.1876, 0.7805, -2.4435, 2.0256, -0.3548]},
    2: {
        "kind": "piecewise_linear",
        "breakpoints_V": [0.8, 1.0, 1.5, 1.8],
        "slopes": [0.0, 1.5688, 3.076],
        "intercepts_V": [0.182, -1.4413, -3.7366],
    },
    3: {"kind": "linear", "coefficients_V": [-1.3440, 1.5892]},
}


def paper_case(case: int, rig: Rig) -> SpecimenModel:
    """The paper's Case 1 (Eq. 2), 2 (Eq. 3, as printed) or 3 (Eq. 4), in SI.

    With displacement sensitivity ``s_d`` (V/m) and load-cell sensitivity ``s_f``
    (V/N), phi(x1) = f_V(s_d x1) / s_f.
    """
    if isinstance(case, bool) or case not in PAPER_CASES_V:
        raise ValueError(f"case must be 1, 2 or 3, got {case!r}")
    if not isinstance(rig, Rig):
        raise TypeError(f"rig: expected a backstep.rig.Rig, got {rig!r}")
    sd = rig.sensors.displacement_V_per_m
    sf = rig.sensors.force_V_per_N
    spec = PAPER_CASES_V[case]
    valid = (0.8 / sd, 1.8 / sd)
    if spec["kind"] in ("polynomial", "linear"):
        coef = [c * sd**k / sf for k, c in enumerate(spec["coefficients_V"])]
        cls = PolynomialSpecimen if spec["kind"] == "polynomial" else LinearSpecimen
        return cls(valid_range_m=valid, coefficients_N=tuple(coef))
    return PiecewiseLinearSpecimen(
        valid_range_m=valid,
        breakpoints_m=tuple(b / sd for b in spec["breakpoints_V"]),
        slopes_N_per_m=tuple(s * sd / sf for s in spec["slopes"]),
        intercepts_N=tuple(c / sf for c in spec["intercepts_V"]),
    )


def specimen_from_dict(data: dict[str, Any]) -> SpecimenModel:
    """Rebuild a model from its :meth:`~SpecimenModel.to_dict` form (design file)."""
    if not isinstance(data, dict) or "kind" not in data:
        raise ValueError(f"specimen: expected an object with a 'kind' field, got {data!r:.60}")
    kinds: dict[str, type[SpecimenModel]] = {
        "polynomial": PolynomialSpecimen,
        "linear": LinearSpecimen,
        "piecewise_linear": PiecewiseLinearSpecimen,
        "bspline": BSplineSpecimen,
    }
    kind = data["kind"]
    if not isinstance(kind, str) or kind not in kinds:
        raise ValueError(f"specimen.kind must be one of {sorted(kinds)}, got {kind!r}")
    fields = {k: v for k, v in data.items() if k != "kind"}
    if "valid_range_m" not in fields:
        raise ValueError("specimen.valid_range_m is missing")
    for key in ("valid_range_m", "coefficients_N", "breakpoints_m", "slopes_N_per_m",
                "intercepts_N", "knots_m"):
        if key in fields:
            if not isinstance(fields[key], list | tuple):
                raise ValueError(f"specimen.{key}: expected a list of numbers, got {fields[key]!r}")
            fields[key] = tuple(fields[key])
    fields.setdefault("fit_statistics", {})
    if not isinstance(fields["fit_statistics"], dict):
        raise ValueError(f"specimen.fit_statistics: expected an object, got {fields['fit_statistics']!r}")
    try:
        return kinds[kind](**fields)
    except TypeError as exc:
        raise ValueError(f"specimen ({kind}): {exc}") from None
