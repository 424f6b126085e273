"""Backstepping law for strict-feedback chains, derived by recursive AD (Eqs. 6-28).

For a chain ``x_i' = f_i(x_1..x_i) + g_i(x_1..x_i) x_(i+1)``, ``x_n' = f_n(x) + g_n(x) u``
the error coordinates are built recursively::

    z_1     = x_1 - y_r
    z_(i+1) = dz_i/dt + z_(i-1) + C_i z_i          (i = 1 .. n-1)
    u       : dz_n/dt = -z_(n-1) - C_n z_n          (affine in u)

where ``dz_i/dt = (dz_i/dx) f(x) + (dz_i/dy) y'`` is computed by CasADi's AD along the
plant and the reference derivatives ``yr = (y_r, y_r', ..., y_r^(n))``. By construction
the closed loop obeys Eq. 29, ``z' = A(C) z`` with ``-C`` on the diagonal, ``+1`` above
and ``-1`` below. The paper's stabilising functions are ``alpha_i = gamma_i x_(i+1) -
z_(i+1)`` with ``gamma_i = dz_(i+1)/dx_(i+1)`` (1, a3, a3 a5 for the 4th-order plant).
Nothing here assumes n = 4.

Examples
--------
>>> import numpy as np
>>> from backstep.rig import paper_rig
>>> from backstep.specimen import paper_case
>>> rig = paper_rig()
>>> law = hydraulic_law(paper_case(1, rig))
>>> law.n, law.function.name()
(4, 'backstepping_law')
>>> C = np.array([900.0, 1000, 1000, 1000])
>>> beta = law.feedforward_coefficients(C, rig.parameter_vector())
>>> bool(np.allclose(beta, np.poly(error_matrix(C))[::-1]))
True
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from backstep.plant import plant_rhs
from backstep.rig import parameter_symbol
from backstep.specimen import SpecimenModel

__all__ = [
    "BacksteppingLaw",
    "derive_backstepping",
    "hydraulic_law",
    "error_matrix",
    "operation_count",
    "scheduled_control",
    "reference_state",
    "reference_state_function",
]

ScheduleVariant = Literal["all", "feedback"]


def error_matrix(C: np.ndarray) -> np.ndarray:
    """The closed-loop error matrix of Eq. 29 for gains ``C`` (any length n)."""
    C = np.asarray(C, dtype=float).ravel()
    n = C.size
    A = np.diag(-C) + np.diag(np.ones(n - 1), 1) - np.diag(np.ones(n - 1), -1)
    return A


def operation_count(f: ca.Function) -> int:
    """Arithmetic operations of an SX Function (inputs, outputs, constants excluded)."""
    skip = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST, ca.OP_PARAMETER}
    return sum(1 for k in range(f.n_instructions()) if f.instruction_id(k) not in skip)


@dataclass(frozen=True)
class BacksteppingLaw:
    """A derived law: the named Function and what it was derived for.

    ``function`` has inputs ``x, yr, C, p`` (plus ``w``, the frozen measured signals,
    e.g. the load-cell force for force feedback) and outputs ``u`` (V), ``z`` (n),
    ``alpha`` (n-1), ``u_ff`` (the part linear in yr, Eq. 31) and ``u_fb = u - u_ff``.
    ``error_rates`` has the same inputs and outputs ``zdot`` (by the chain rule along the
    plant with u applied) and ``Az`` (Eq. 29's right-hand side).
    """

    n: int
    n_p: int
    n_w: int
    function: ca.Function
    error_rates: ca.Function
    force_feedback: bool = False
    force_model: SpecimenModel | None = field(default=None, compare=False)

    def control(self, x, yr, C, p, w=None) -> float:  # type: ignore[no-untyped-def]
        """u in V at one point (numpy in, float out)."""
        args = [x, yr, C, p] + ([w] if self.n_w else [])
        return float(self.function(*args)[0])

    def feedforward_coefficients(self, C: np.ndarray, p: np.ndarray) -> np.ndarray:
        """beta_1..beta_(n+1) of Eq. 31: g-scaled coefficients of y_r .. y_r^(n) in u.

        They equal the characteristic polynomial of Eq. 29 (ascending powers). The
        paper's Eq. 31 omits the scale ``1/(a3 a5 a7)`` that this removes.
        """
        yr = ca.SX.sym("yr", self.n + 1)
        extra = [np.zeros(self.n_w)] if self.n_w else []
        u_ff = self.function(np.zeros(self.n), yr, C, p, *extra)[3]
        grad = np.asarray(ca.evalf(ca.jacobian(u_ff, yr))).ravel()
        return grad / grad[-1]  # the y_r^(n) coefficient is 1/g: normalise it to 1

    @functools.cached_property
    def reference_state_function(self) -> ca.Function:
        """(yr, p) -> (x_ref, u_ref); see :func:`reference_state_function`."""
        return reference_state_function(self, self.force_model)

    @property
    def operations(self) -> int:
        """Operation count of the law's ``u`` alone (after CSE)."""
        u_only = self.function.slice("u_only", list(range(self.function.n_in())), [0])
        return operation_count(u_only)


def derive_backstepping(
    rhs: ca.Function,
    *,
    name: str = "backstepping_law",
    frozen_to_state: dict[int, int] | None = None,
) -> BacksteppingLaw:
    """Derive the backstepping law of a strict-feedback plant by recursive AD.

    Parameters
    ----------
    rhs
        Plant ``Function`` with inputs ``(x[n], u[1], p[np])`` and optionally a fourth
        ``w[nw]``: signals measured and treated as constants by the derivation (their
        time derivative is taken as 0). Output 0 is ``xdot``.
    name
        Name of the resulting law Function.
    frozen_to_state
        ``{k: j}``: after the derivation, frozen signal ``w[k]`` is replaced by the state
        ``x[j]`` and is no longer an input (the force-feedback variant uses it to evaluate
        the model's phi' and phi'' at x1 while phi itself is the measured force).

    Raises
    ------
    ValueError
        If the plant is not of strict-feedback form (checked structurally by AD).
    """
    n = rhs.size1_in(0)
    n_p = rhs.size1_in(2)
    n_w = rhs.size1_in(3) if rhs.n_in() > 3 else 0
    x = ca.SX.sym("x", n)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", n_p)
    w = ca.SX.sym("w", n_w)
    yr = ca.SX.sym("yr", n + 1)
    C = ca.SX.sym("C", n)
    f = rhs(*([x, u, p] + ([w] if n_w else [])))
    _check_strict_feedback(f, x, u)

    z: list[ca.SX] = [x[0] - yr[0]]
    alpha: list[ca.SX] = []
    u_law = ca.SX(0)
    for i in range(n):
        zdot = ca.jtimes(z[i], x, f) + ca.jtimes(z[i], yr[:n], yr[1:])
        target = -C[i] * z[i] - (z[i - 1] if i > 0 else 0)  # Eq. 29, row i
        if i < n - 1:
            z_next = zdot - target
            gamma = ca.jacobian(z_next, x[i + 1])
            alpha.append(gamma * x[i + 1] - z_next)
            z.append(z_next)
        else:
            b = ca.jacobian(zdot, u)
            if ca.depends_on(b, u):
                raise ValueError("plant is not affine in u")
            u_law = (target - ca.substitute(zdot, u, 0)) / b
    u_ff = ca.jtimes(u_law, yr, yr)  # u is affine in yr: this is its yr part exactly
    u_fb = ca.substitute(u_law, yr, ca.DM.zeros(n + 1))
    z_vec = ca.vertcat(*z)
    alpha_vec = ca.vertcat(*alpha) if alpha else ca.SX(0, 1)

    # Closed-loop error rates along the plant with u applied, for verification (Eq. 29).
    # z_n depends on y_r .. y_r^(n-1) only, so y_r^(n+1) never enters.
    f_cl = ca.substitute(f, u, u_law)
    zdot_cl = ca.jtimes(z_vec, x, f_cl) + ca.jtimes(z_vec, yr[:n], yr[1:])
    Az = ca.mtimes(_error_matrix_sx(C), z_vec)

    outs = [u_law, z_vec, alpha_vec, u_ff, u_fb]
    rates = [zdot_cl, Az]
    if frozen_to_state:
        replaced = ca.vertcat(*[w[k] for k in frozen_to_state])
        by = ca.vertcat(*[x[j] for j in frozen_to_state.values()])
        outs = [ca.substitute(e, replaced, by) for e in outs]
        rates = [ca.substitute(e, replaced, by) for e in rates]
        w = ca.vertcat(*[w[k] for k in range(n_w) if k not in frozen_to_state])
        n_w = w.numel()
    ins = [x, yr, C, p] + ([w] if n_w else [])
    in_names = ["x", "yr", "C", "p"] + (["w"] if n_w else [])
    law_f = ca.Function(
        name, ins, [ca.cse(o) for o in outs], in_names, ["u", "z", "alpha", "u_ff", "u_fb"]
    )
    rates_f = ca.Function(f"{name}_error_rates", ins, rates, in_names, ["zdot", "Az"])
    return BacksteppingLaw(n=n, n_p=n_p, n_w=n_w, function=law_f, error_rates=rates_f)


def _error_matrix_sx(C: ca.SX) -> ca.SX:
    # Eq. 29 with symbolic gains: the off-diagonal part from error_matrix at C = 0.
    return ca.diag(-C) + ca.DM(error_matrix(np.zeros(C.numel())))


def _check_strict_feedback(f: ca.SX, x: ca.SX, u: ca.SX) -> None:
    n = x.numel()
    for i in range(n):
        for j in range(i + 2, n):
            if ca.depends_on(f[i], x[j]):
                raise ValueError(
                    f"plant is not strict-feedback: xdot[{i}] depends on x[{j}]"
                )
        if i < n - 1:
            if ca.depends_on(f[i], u):
                raise ValueError(f"plant is not strict-feedback: xdot[{i}] depends on u")
            gi = ca.jacobian(f[i], x[i + 1])
            if ca.depends_on(gi, x[i + 1]):
                raise ValueError(f"plant is not affine in x[{i + 1}] at xdot[{i}]")
            if gi.is_zero():
                raise ValueError(f"plant is not strict-feedback: xdot[{i}] does not depend on x[{i + 1}]")
    if not ca.depends_on(f[n - 1], u):
        raise ValueError(f"plant is not strict-feedback: xdot[{n - 1}] does not depend on u")


def hydraulic_law(specimen: SpecimenModel, *, force_feedback: bool = False) -> BacksteppingLaw:
    """The paper's law for the 4th-order plant of Eq. 5 with the given specimen model.

    With ``force_feedback`` the specimen force phi(x1) in the law is replaced by the
    measured load-cell force ``w = F`` (N), while phi' and phi'' stay those of the model
    (paper Section 4): inputs become ``x, yr, C, p, w``.
    """
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    p = parameter_symbol()
    if not force_feedback:
        rhs = ca.Function("plant", [x, u, p], [plant_rhs(x, u, p, specimen.force_expr)])
        return derive_backstepping(rhs)
    # phi_eff(x1) = F + phi(x1) - phi(s): value F, derivatives of the model in x1.
    # s is frozen during the derivation and set to x1 afterwards.
    w = ca.SX.sym("w", 2)  # (F, s)

    def phi_eff(x1: ca.SX) -> ca.SX:
        return w[0] + specimen.force_expr(x1) - specimen.force_expr(w[1])

    rhs = ca.Function("plant_ff", [x, u, p, w], [plant_rhs(x, u, p, phi_eff)])
    law = derive_backstepping(rhs, frozen_to_state={1: 0})
    return BacksteppingLaw(
        n=law.n,
        n_p=law.n_p,
        n_w=law.n_w,
        function=law.function,
        error_rates=law.error_rates,
        force_feedback=True,
        force_model=specimen,
    )


def scheduled_control(
    law: BacksteppingLaw,
    x: ca.SX | ca.MX,
    yr: ca.SX | ca.MX,
    C: ca.SX | ca.MX,
    rho: ca.SX | ca.MX,
    p: ca.SX | ca.MX,
    w: ca.SX | ca.MX | None = None,
    variant: ScheduleVariant = "all",
) -> ca.SX | ca.MX:
    """The law with the transient gain reduction rho (element-wise on C).

    ``all``: u(x, yr; rho C). ``feedback`` (the paper's literal scheme): the Eq. 31
    feedforward with the full gains plus the feedback part with rho C.
    """
    extra = [w] if law.n_w else []
    if variant == "all":
        return law.function(x, yr, rho * C, p, *extra)[0]
    if variant == "feedback":
        u_ff = law.function(x, yr, C, p, *extra)[3]
        u_fb = law.function(x, yr, rho * C, p, *extra)[4]
        return u_ff + u_fb
    raise ValueError(f"variant must be 'all' or 'feedback', got {variant!r}")


def reference_state_function(law: BacksteppingLaw, force_model: SpecimenModel | None = None
                             ) -> ca.Function:
    """``Function`` (yr, p) -> (x_ref, u_ref): the state where z = 0, and u there.

    z_i is affine in x_i, so x_i follows exactly from one Newton step on the law's own
    ``z`` (state by state). There the gains drop out: ``u_ref`` is the pure feedforward
    (plant inversion). For force feedback, ``force_model`` supplies the load-cell force
    phi(x1) along the reference.
    """
    n = law.n
    x = ca.SX.sym("x", n)
    yr = ca.SX.sym("yr", n + 1)
    p = ca.SX.sym("p", law.n_p)
    C = ca.DM.ones(n)
    if law.n_w:
        if force_model is None:
            raise ValueError("a force-feedback law needs force_model for its reference state")
        extra = [force_model.force_expr(x[0])]
    else:
        extra = []
    z = law.function(x, yr, C, p, *extra)[1]
    xr = ca.SX.zeros(n)
    for i in range(n):
        zi = ca.substitute(z[i], x[:i], xr[:i]) if i else z[i]
        zi0 = ca.substitute(zi, x[i], 0)
        xr[i] = -zi0 / ca.jacobian(zi, x[i])
        xr[i] = ca.substitute(xr[i], x[i:], ca.DM.zeros(n - i))
    u = law.function(xr, yr, C, p, *[ca.substitute(e, x, xr) for e in extra])[0]
    return ca.Function("reference_state", [yr, p], [xr, u], ["yr", "p"], ["x_ref", "u_ref"])


def reference_state(law: BacksteppingLaw, yr: np.ndarray, p: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray]:
    """Reference states (n, N) and feedforward inputs (N,) along ``yr`` (n+1, N)."""
    from backstep.compile import compiled_map

    xr, u = compiled_map(law.reference_state_function, yr.shape[1])(yr, p)
    return np.asarray(xr), np.asarray(u).ravel()
