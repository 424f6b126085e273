"""Backstepping law for strict-feedback chains, derived by recursive AD (Eqs. 6-28).

For a chain ``x_i' = f_i(x_1..x_(i+1))``, ``x_n' = f_n(x) + g_n(x) u`` (affine in u;
affine in x_(i+1) is *not* needed: the paper's Eq. 5 is, the orifice design model is
not) the error coordinates are built recursively::

    z_1     = x_1 - y_r
    z_(i+1) = dz_i/dt + z_(i-1) + C_i z_i          (i = 1 .. n-1)
    u       : dz_n/dt = -z_(n-1) - C_n z_n          (affine in u)

where ``dz_i/dt = (dz_i/dx) f(x) + (dz_i/dy) y'`` is computed by CasADi's AD along the
plant and the reference derivatives ``yr = (y_r, y_r', ..., y_r^(n))``. By construction
the closed loop obeys Eq. 29, ``z' = A(C) z`` with ``-C`` on the diagonal, ``+1`` above
and ``-1`` below. The paper's stabilising functions are ``alpha_i = gamma_i x_(i+1) -
z_(i+1)`` with ``gamma_i = dz_(i+1)/dx_(i+1)`` (1, a3, a3 a5 for the 4th-order plant).
The recursion only needs ``gamma_i != 0`` along the operating envelope; where the chain
is not affine gamma_i depends on the state, and :func:`backstep.models.input_gain_report`
checks it. Integral action extends the chain at its front by ``xi' = x_1 - y_r``
(``integral=True``): Eq. 29 then holds for n + 1 error coordinates starting at
``z_0 = xi``. Nothing here assumes n = 4.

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

import dataclasses
import functools
from dataclasses import dataclass, field
from typing import Literal

import casadi as ca
import numpy as np

from backstep.models import STATE_SCALE, DesignModel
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
    "ReferenceStateNotConverged",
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

    ``function`` has inputs ``x`` (the chain's n states: with integral action the
    integral state first, then the plant's), ``yr`` (y_r and its derivatives, ``n_ref``
    entries), ``C`` (n gains), ``p`` (plant parameters), plus ``w``, the frozen measured
    signals (the load-cell force for force feedback). Outputs: ``u`` (V), ``z`` (n),
    ``alpha`` (n-1: ``gamma_i x_(i+1) - z_(i+1)``, the paper's stabilising functions where
    the chain is affine), ``u_ff`` (the part linear in yr, Eq. 31) and ``u_fb = u - u_ff``.
    ``error_rates`` has the same inputs and outputs ``zdot`` (by the chain rule along the
    plant with u applied) and ``Az`` (Eq. 29's right-hand side). ``input_gains`` gives
    ``gamma_i = dz_(i+1)/dx_(i+1)`` (i < n) and ``dz_n'/du``: where one is near zero the
    law divides by it (see :func:`backstep.models.input_gain_report`).
    """

    n: int
    n_p: int
    n_w: int
    function: ca.Function
    error_rates: ca.Function
    input_gains: ca.Function
    integral: bool = False
    force_feedback: bool = False
    force_model: SpecimenModel | None = field(default=None, compare=False)
    state_scale: tuple[float, ...] = field(default=(), compare=False)

    @property
    def n_ref(self) -> int:
        """Entries of yr: y_r .. y_r^(relative degree)."""
        return self.function.size1_in(1)

    @property
    def n_plant(self) -> int:
        """Plant states (n without the integral state)."""
        return self.n - int(self.integral)

    def control(self, x, yr, C, p, w=None) -> float:  # type: ignore[no-untyped-def]
        """u in V at one point (numpy in, float out)."""
        args = [x, yr, C, p] + ([w] if self.n_w else [])
        return float(self.function(*args)[0])

    def feedforward_coefficients(self, C: np.ndarray, p: np.ndarray) -> np.ndarray:
        """beta of Eq. 31: the coefficients of y_r .. y_r^(n_ref - 1) in u, scaled so the last is 1.

        Without integral action they equal the characteristic polynomial of Eq. 29
        (ascending powers; the paper's Eq. 31 omits the scale ``1/(a3 a5 a7)`` that this
        removes). With it, they are that polynomial's coefficients beta_1 .. beta_n of
        the (n)-state error matrix: beta_0 multiplies the integral of y_r, which the
        integral state absorbs.
        """
        yr = ca.SX.sym("yr", self.n_ref)
        extra = [np.zeros(self.n_w)] if self.n_w else []
        u_ff = self.function(np.zeros(self.n), yr, C, p, *extra)[3]
        grad = np.asarray(ca.evalf(ca.jacobian(u_ff, yr))).ravel()
        return grad / grad[-1]  # the y_r^(n) coefficient is 1/g: normalise it to 1

    @functools.cached_property
    def reference_state_function(self) -> ca.Function:
        """(yr, p) -> (x_ref, u_ref, step); see :func:`reference_state_function`."""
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
    integral: bool = False,
    state_scale: tuple[float, ...] = (),
) -> BacksteppingLaw:
    """Derive the backstepping law of a strict-feedback plant by recursive AD.

    Parameters
    ----------
    rhs
        Plant ``Function`` with inputs ``(x[n], u[1], p[np])`` and optionally a fourth
        ``w[nw]``: signals measured and treated as constants by the derivation (their
        time derivative is taken as 0). Output 0 is ``xdot``. ``xdot[i]`` may depend on
        x_1 .. x_(i+1) in any (smooth) way, and on u only in the last row, affinely.
    name
        Name of the resulting law Function.
    frozen_to_state
        ``{k: j}``: after the derivation, frozen signal ``w[k]`` is replaced by the plant
        state ``x[j]`` and is no longer an input (the force-feedback variant uses it to
        evaluate the model's phi' and phi'' at x1 while phi itself is the measured force).
    integral
        Extend the chain at its front by ``xi' = x_1 - y_r`` (integral action): n + 1
        states (xi first) and gains, the same Eq. 29 structure, one more order of y_r's
        derivatives absorbed (yr keeps n + 1 entries).
    state_scale
        Typical magnitudes of the plant states (Newton tolerances of the reference state).

    Raises
    ------
    ValueError
        If the plant is not of strict-feedback form (checked structurally by AD).
    """
    n_plant = rhs.size1_in(0)
    n_p = rhs.size1_in(2)
    n_w = rhs.size1_in(3) if rhs.n_in() > 3 else 0
    xp = ca.SX.sym("x", n_plant)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", n_p)
    w = ca.SX.sym("w", n_w)
    n_ref = n_plant + 1
    yr = ca.SX.sym("yr", n_ref)
    fp = rhs(*([xp, u, p] + ([w] if n_w else [])))
    _check_strict_feedback(fp, xp, u)
    if integral:
        xi = ca.SX.sym("xi")
        x = ca.vertcat(xi, xp)
        f = ca.vertcat(xp[0] - yr[0], fp)
        z: list[ca.SX] = [xi]
    else:
        x, f = xp, fp
        z = [xp[0] - yr[0]]
    n = x.numel()
    C = ca.SX.sym("C", n)
    alpha: list[ca.SX] = []
    gammas: list[ca.SX] = []
    u_law = ca.SX(0)
    for i in range(n):
        # dz_i/dt along the plant and the reference (yr[k]' = yr[k+1]).
        zdot = ca.jtimes(z[i], x, f) + ca.jtimes(z[i], yr[:-1], yr[1:])
        target = -C[i] * z[i] - (z[i - 1] if i > 0 else 0)  # Eq. 29, row i
        if i < n - 1:
            z_next = zdot - target
            gamma = ca.jacobian(z_next, x[i + 1])
            gammas.append(gamma)
            alpha.append(gamma * x[i + 1] - z_next)
            z.append(z_next)
        else:
            b = ca.jacobian(zdot, u)
            if ca.depends_on(b, u):
                raise ValueError("plant is not affine in u")
            gammas.append(b)
            u_law = (target - ca.substitute(zdot, u, 0)) / b
    u_ff = ca.jtimes(u_law, yr, yr)  # u is affine in yr: this is its yr part exactly
    u_fb = ca.substitute(u_law, yr, ca.DM.zeros(n_ref))
    z_vec = ca.vertcat(*z)
    alpha_vec = ca.vertcat(*alpha) if alpha else ca.SX(0, 1)
    gamma_vec = ca.vertcat(*gammas)

    # Closed-loop error rates along the plant with u applied, for verification (Eq. 29).
    # z_n depends on y_r .. y_r^(n_ref - 2) only, so the last entry's derivative never enters.
    f_cl = ca.substitute(f, u, u_law)
    zdot_cl = ca.jtimes(z_vec, x, f_cl) + ca.jtimes(z_vec, yr[:-1], yr[1:])
    Az = ca.mtimes(_error_matrix_sx(C), z_vec)

    outs = [u_law, z_vec, alpha_vec, u_ff, u_fb]
    rates = [zdot_cl, Az]
    gains_out = [gamma_vec]
    if frozen_to_state:
        replaced = ca.vertcat(*[w[k] for k in frozen_to_state])
        by = ca.vertcat(*[xp[j] for j in frozen_to_state.values()])
        outs = [ca.substitute(e, replaced, by) for e in outs]
        rates = [ca.substitute(e, replaced, by) for e in rates]
        gains_out = [ca.substitute(e, replaced, by) for e in gains_out]
        w = ca.vertcat(*[w[k] for k in range(n_w) if k not in frozen_to_state])
        n_w = w.numel()
    ins = [x, yr, C, p] + ([w] if n_w else [])
    in_names = ["x", "yr", "C", "p"] + (["w"] if n_w else [])
    law_f = ca.Function(
        name, ins, [ca.cse(o) for o in outs], in_names, ["u", "z", "alpha", "u_ff", "u_fb"]
    )
    rates_f = ca.Function(f"{name}_error_rates", ins, rates, in_names, ["zdot", "Az"])
    gains_f = ca.Function(f"{name}_input_gains", ins, gains_out, in_names, ["gamma"])
    scale = ((1.0,) if integral else ()) + tuple(state_scale or (1.0,) * n_plant)
    return BacksteppingLaw(n=n, n_p=n_p, n_w=n_w, function=law_f, error_rates=rates_f,
                           input_gains=gains_f, integral=integral, state_scale=scale)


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
            if not ca.depends_on(f[i], x[i + 1]):
                raise ValueError(f"plant is not strict-feedback: xdot[{i}] does not depend on x[{i + 1}]")
    if not ca.depends_on(f[n - 1], u):
        raise ValueError(f"plant is not strict-feedback: xdot[{n - 1}] does not depend on u")


def hydraulic_law(specimen: SpecimenModel, *, force_feedback: bool = False,
                  model: DesignModel | None = None, integral: bool = False) -> BacksteppingLaw:
    """The backstepping law for a design model (default the paper's Eq. 5) and specimen.

    With ``force_feedback`` the specimen force phi(x1) in the law is replaced by the
    measured load-cell force ``w = F`` (N), while phi' and phi'' stay those of the model
    (paper Section 4): inputs become ``x, yr, C, p, w``. ``integral`` adds the integral
    state in front of the chain (:func:`derive_backstepping`). Parameters ``p`` are the
    model's (:attr:`backstep.models.DesignModel.parameter_names`).
    """
    return _hydraulic_law(specimen, force_feedback, model or DesignModel(), integral)


@functools.lru_cache(maxsize=64)
def _hydraulic_law(specimen: SpecimenModel, force_feedback: bool, model: DesignModel,
                   integral: bool) -> BacksteppingLaw:
    scale = tuple(float(v) for v in STATE_SCALE)
    rhs = model.plant_function(specimen, force_feedback=force_feedback)
    name = "backstepping_law"
    if not force_feedback:
        return derive_backstepping(rhs, name=name, integral=integral, state_scale=scale)
    # phi_eff(x1) = F + phi(x1) - phi(s): value F, derivatives of the model in x1.
    # s (w[1]) is frozen during the derivation and set to x1 afterwards.
    law = derive_backstepping(rhs, name=name, frozen_to_state={1: 0}, integral=integral,
                              state_scale=scale)
    return dataclasses.replace(law, force_feedback=True, force_model=specimen)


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


def reference_state_function(law: BacksteppingLaw, force_model: SpecimenModel | None = None,
                             *, newton_steps: int = 12) -> ca.Function:
    """``Function`` (yr, p) -> (x_ref, u_ref, step): the state where z = 0, and u there.

    State by state, z_i = 0 is solved for x_i (z_i depends on x_1..x_i only). Where the
    chain is affine in x_i one Newton step is exact; where it is not (the orifice flow
    in x4) ``newton_steps`` steps from the affine estimate; ``step`` is each state's last
    Newton correction, so the caller can check convergence (:func:`reference_state`).
    There the gains drop out: ``u_ref`` is the pure feedforward (plant inversion). For
    force feedback, ``force_model`` supplies the load-cell force phi(x1) along the
    reference.
    """
    n = law.n
    x = ca.SX.sym("x", n)
    yr = ca.SX.sym("yr", law.n_ref)
    p = ca.SX.sym("p", law.n_p)
    C = ca.DM.ones(n)
    pos = int(law.integral)
    if law.n_w:
        if force_model is None:
            raise ValueError("a force-feedback law needs force_model for its reference state")
        extra = [force_model.force_expr(x[pos])]
    else:
        extra = []
    z = law.function(x, yr, C, p, *extra)[1]
    xr = ca.SX.zeros(n)
    steps = ca.SX.zeros(n)
    for i in range(n):
        zi = ca.substitute(z[i], x[:i], xr[:i]) if i else z[i]
        zi = ca.substitute(zi, x[i + 1:], ca.DM.zeros(n - i - 1)) if i < n - 1 else zi
        dzi = ca.jacobian(zi, x[i])
        zfun = ca.Function("zi", [x[i], yr, p], [zi, dzi])
        z0, d0 = zfun(0, yr, p)
        xi = -z0 / d0
        affine = not ca.depends_on(dzi, x[i])
        step = ca.SX(0)
        for _ in range(0 if affine else newton_steps):
            zk, dk = zfun(xi, yr, p)
            step = zk / dk
            xi = xi - step
        xr[i] = xi
        steps[i] = step
    u = law.function(xr, yr, C, p, *[ca.substitute(e, x, xr) for e in extra])[0]
    return ca.Function("reference_state", [yr, p], [xr, u, ca.fabs(steps)], ["yr", "p"],
                       ["x_ref", "u_ref", "step"])


class ReferenceStateNotConverged(ValueError):
    """The Newton iteration for the reference state did not converge (law singular there)."""


def reference_state(law: BacksteppingLaw, yr: np.ndarray, p: np.ndarray, *,
                    rtol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Reference states (n, N) and feedforward inputs (N,) along ``yr`` (n_ref, N).

    Raises
    ------
    ReferenceStateNotConverged
        If a state's last Newton correction exceeds ``rtol`` times its typical magnitude
        (or is not finite): the chain is close to singular along the reference.
    """
    from backstep.compile import map_columns

    xr, u, step = map_columns(law.reference_state_function, yr, p)
    scale = np.asarray(law.state_scale or (1.0,) * law.n)[:, None]
    bad = ~np.isfinite(step) | ~np.isfinite(xr) | (step > rtol * scale)
    if bad.any():
        i, k = (int(v[0]) for v in np.nonzero(bad))
        raise ReferenceStateNotConverged(
            f"the reference state did not converge at sample {k} (state {i}: last Newton"
            f" step {step[i, k]:.3g}, state {xr[i, k]:.4g}): the design model's chain loses its"
            f" input along this reference (e.g. load pressure near the supply)")
    return xr, u.ravel()
