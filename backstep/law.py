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

from backstep.models import STATE_SCALE, DesignModel, stiffness_check
from backstep.modes import ControlMode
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
    "zero_dynamics_function",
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

    ``function`` has inputs ``x`` (``n_state`` entries: with integral action the
    integral state first, then the plant's), ``yr`` (y_r and its derivatives, ``n_ref``
    entries), ``C`` (n gains), ``p`` (plant parameters), plus ``w``, the frozen measured
    signals named by ``w_names`` (the load-cell force for force feedback or force
    control, the extensometer strain for strain control). Outputs: ``u`` (V), ``z`` (n),
    ``alpha`` (n-1: ``gamma_i x_(i+1) - z_(i+1)``, the paper's stabilising functions where
    the chain is affine), ``u_ff`` (the part linear in yr, Eq. 31) and ``u_fb = u - u_ff``.
    ``error_rates`` has the same inputs and outputs ``zdot`` (by the chain rule along the
    plant with u applied) and ``Az`` (Eq. 29's right-hand side). ``input_gains`` gives
    ``gamma_i = dz_(i+1)/dx_(chain i+1)`` (i < n) and ``dz_n'/du``: where one is near zero
    the law divides by it (see :func:`backstep.models.input_gain_report`).

    The output ``y = h(x)`` starts the chain at plant state ``chain_start`` (0-based: the
    highest state h depends on): n = (4 - chain_start) + integral error coordinates, the
    relative degree plus the integral. The plant states before it are the zero dynamics
    (:func:`zero_dynamics_function`; ``internal_rates`` gives their rates).
    ``sensors`` maps (x_plant, p) to the model's value of each measured signal in w;
    ``reference_guess`` (plant states, SI) starts the reference state's Newton iterations
    (the middle of the specimen's valid range for x1 when the output is a force or strain).
    ``to_law_state`` (x_plant, p) maps the plant's (x1, x2, x3, x4) to the law's plant
    states and ``to_plant_state`` back: with the frame's compliance the law's first state
    is the specimen's deformation delta (:meth:`backstep.models.DesignModel.law_plant`);
    ``x`` of ``function`` is then (xi, delta, x2, x3, x4). None: the identity.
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
    n_state: int = 0
    chain_start: int = 0
    w_names: tuple[str, ...] = ()
    mode: ControlMode = ControlMode()
    zero_dynamics: ca.Function | None = field(default=None, compare=False)
    internal_rates: ca.Function | None = field(default=None, compare=False)
    sensors: ca.Function | None = field(default=None, compare=False)
    reference_guess: tuple[float, ...] = field(default=(), compare=False)
    to_law_state: ca.Function | None = field(default=None, compare=False)
    to_plant_state: ca.Function | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if not self.n_state:
            object.__setattr__(self, "n_state", self.n)

    @property
    def n_ref(self) -> int:
        """Entries of yr: y_r .. y_r^(relative degree)."""
        return self.function.size1_in(1)

    @property
    def n_plant(self) -> int:
        """Plant states (n_state without the integral state)."""
        return self.n_state - int(self.integral)

    @property
    def relative_degree(self) -> int:
        """Derivatives of y until u appears (plant states from the chain's start)."""
        return self.n_plant - self.chain_start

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
        integral state absorbs. (For an output other than x1: at x = 0.)
        """
        yr = ca.SX.sym("yr", self.n_ref)
        extra = [np.zeros(self.n_w)] if self.n_w else []
        u_ff = self.function(np.zeros(self.n_state), yr, C, p, *extra)[3]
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
    output: ca.Function | None = None,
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
        Extend the chain at its front by ``xi' = y - y_r`` (integral action): one more
        state (xi first) and gain, the same Eq. 29 structure, one more order of y_r's
        derivatives absorbed (yr keeps r + 1 entries).
    state_scale
        Typical magnitudes of the plant states (Newton tolerances of the reference state).
    output
        The controlled output ``y = h(x)``, a ``Function`` with the inputs of ``rhs``
        (default ``x1``): ``z1 = h(x) - y_r``. The chain starts at the highest state h
        depends on (found on the AD graph), so the relative degree r is the number of
        states from there to the end (checked: u appears in the r-th derivative of y and
        not before); the states before it are zero dynamics.

    Raises
    ------
    ValueError
        If the plant is not of strict-feedback form, or the output depends on no state or
        on u (checked structurally by AD).
    """
    n_plant = rhs.size1_in(0)
    n_p = rhs.size1_in(2)
    n_w = rhs.size1_in(3) if rhs.n_in() > 3 else 0
    xp = ca.SX.sym("x", n_plant)
    u = ca.SX.sym("u")
    p = ca.SX.sym("p", n_p)
    w = ca.SX.sym("w", n_w)
    args = [xp, u, p] + ([w] if n_w else [])
    fp = rhs(*args)
    _check_strict_feedback(fp, xp, u)
    h = xp[0] if output is None else output(*args)
    if ca.depends_on(h, u):
        raise ValueError("output: y = h(x) must not depend on u")
    depends = [k for k in range(n_plant) if ca.depends_on(h, xp[k])]
    if not depends:
        raise ValueError("output: y = h(x) depends on no plant state")
    j = max(depends)  # the chain starts here; x_1 .. x_j are zero dynamics
    r = n_plant - j
    n_ref = r + 1
    yr = ca.SX.sym("yr", n_ref)
    if integral:
        xi = ca.SX.sym("xi")
        x = ca.vertcat(xi, xp)
        f = ca.vertcat(h - yr[0], fp)
        z: list[ca.SX] = [xi]
        chain = [0] + [1 + j + k for k in range(r)]
    else:
        x, f = xp, fp
        z = [h - yr[0]]
        chain = [j + k for k in range(r)]
    n = len(chain)
    C = ca.SX.sym("C", n)
    alpha: list[ca.SX] = []
    gammas: list[ca.SX] = []
    u_law = ca.SX(0)
    for i in range(n):
        # dz_i/dt along the plant and the reference (yr[k]' = yr[k+1]).
        zdot = ca.jtimes(z[i], x, f) + ca.jtimes(z[i], yr[:-1], yr[1:])
        target = -C[i] * z[i] - (z[i - 1] if i > 0 else 0)  # Eq. 29, row i
        if i < n - 1:
            if ca.depends_on(zdot, u):
                raise ValueError(f"output: u appears in a derivative of y before the end of"
                                 f" the chain (relative degree below {r})")
            z_next = zdot - target
            nxt = x[chain[i + 1]]
            gamma = ca.jacobian(z_next, nxt)
            gammas.append(gamma)
            alpha.append(gamma * nxt - z_next)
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
    internal = fp[:j]  # the zero-dynamics states' rates (u-free: strict feedback)

    outs = [u_law, z_vec, alpha_vec, u_ff, u_fb]
    rates = [zdot_cl, Az]
    gains_out = [gamma_vec]
    if frozen_to_state:
        replaced = ca.vertcat(*[w[k] for k in frozen_to_state])
        by = ca.vertcat(*[xp[jj] for jj in frozen_to_state.values()])
        outs = [ca.substitute(e, replaced, by) for e in outs]
        rates = [ca.substitute(e, replaced, by) for e in rates]
        gains_out = [ca.substitute(e, replaced, by) for e in gains_out]
        internal = ca.substitute(internal, replaced, by)
        w = ca.vertcat(*[w[k] for k in range(n_w) if k not in frozen_to_state])
        n_w = w.numel()
    ins = [x, yr, C, p] + ([w] if n_w else [])
    in_names = ["x", "yr", "C", "p"] + (["w"] if n_w else [])
    law_f = ca.Function(
        name, ins, [ca.cse(o) for o in outs], in_names, ["u", "z", "alpha", "u_ff", "u_fb"]
    )
    rates_f = ca.Function(f"{name}_error_rates", ins, rates, in_names, ["zdot", "Az"])
    gains_f = ca.Function(f"{name}_input_gains", ins, gains_out, in_names, ["gamma"])
    internal_f = ca.Function(f"{name}_internal", [x, p] + ([w] if n_w else []),
                             [internal], ["x", "p"] + (["w"] if n_w else []), ["xdot_zero"])
    scale = ((1.0,) if integral else ()) + tuple(state_scale or (1.0,) * n_plant)
    return BacksteppingLaw(n=n, n_p=n_p, n_w=n_w, function=law_f, error_rates=rates_f,
                           input_gains=gains_f, integral=integral, state_scale=scale,
                           n_state=x.numel(), chain_start=j, internal_rates=internal_f)


def zero_dynamics_function(law: BacksteppingLaw, *, newton_steps: int = 12) -> ca.Function:
    """``Function`` (x_zero, yr, p) -> (xdot_zero, jacobian): the zero dynamics on z1 = 0.

    The chain's first state is solved from ``h(x) = y_r`` (Newton from 0; one step when
    h is affine in it) as a function of the zero-dynamics states; their rates there and
    the Jacobian by AD (the chain rule through the solve included). For force from the
    chamber pressures this is ``M x1'' = F_r - b x1' - phi(x1)``, whose Jacobian
    ``[[0, 1], [-phi'/M, -b/M]]`` is Hurwitz for phi' > 0 (and b >= 0, phi' > 0 gives
    real parts -b/2M < 0 or, at b = 0, a lossless oscillator). The model's values stand
    in for the measured signals (:attr:`BacksteppingLaw.sensors`).
    """
    j = law.chain_start
    if j == 0:
        raise ValueError("the law has no zero dynamics: its output's chain starts at x1")
    assert law.internal_rates is not None
    pos = int(law.integral)
    xz = ca.SX.sym("x_zero", j)
    yr = ca.SX.sym("yr", law.n_ref)
    p = ca.SX.sym("p", law.n_p)
    t = ca.SX.sym("x_chain")
    x = ca.vertcat(*([ca.SX(0)] * pos), xz, t, ca.SX.zeros(law.n_plant - j - 1))
    extra = [law.sensors(x[pos:], p)] if law.n_w and law.sensors is not None else []
    # z1 (the output's error) is z[0] without integral action, z[1] (at xi = 0) with it.
    z1 = law.function(x, yr, ca.DM.ones(law.n), p, *extra)[1][pos]
    dz = ca.jacobian(z1, t)
    zfun = ca.Function("z1", [t, xz, yr, p], [z1, dz])
    val = ca.SX(0)
    for _ in range(newton_steps if ca.depends_on(dz, t) else 1):
        zk, dk = zfun(val, xz, yr, p)
        val = val - zk / dk
    xs = ca.substitute(x, t, val)
    extra_s = [ca.substitute(e, t, val) for e in extra]
    rate = law.internal_rates(xs, p, *extra_s)
    return ca.Function("zero_dynamics", [xz, yr, p], [rate, ca.jacobian(rate, xz)],
                       ["x_zero", "yr", "p"], ["xdot_zero", "jacobian"])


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
                  model: DesignModel | None = None, integral: bool = False,
                  mode: ControlMode | None = None) -> BacksteppingLaw:
    """The backstepping law for a design model (default the paper's Eq. 5) and specimen.

    With ``force_feedback`` the specimen force phi(x1) in the law is replaced by the
    measured load-cell force ``w = F`` (N), while phi' and phi'' stay those of the model
    (paper Section 4): inputs become ``x, yr, C, p, w``. ``integral`` adds the integral
    state in front of the chain (:func:`derive_backstepping`). ``mode`` chooses the
    controlled output (:class:`backstep.modes.ControlMode`; default displacement): for
    load-cell force and strain the value of the output comes from the sensor (in w,
    named by ``law.w_names``) and its derivatives from the model. Parameters ``p`` are
    the model's (:attr:`backstep.models.DesignModel.parameter_names`) then the mode's.

    Raises
    ------
    ValueError
        For force control of a specimen whose stiffness phi'(x1) is zero or negative
        somewhere in its valid range: the load-cell law divides by it, and the
        pressure variant's zero dynamics are unstable there.
    """
    mode = mode or ControlMode()
    if not isinstance(mode, ControlMode):
        raise TypeError(f"mode: expected a ControlMode, got {type(mode).__name__}")
    if mode.kind == "force":
        check = stiffness_check(specimen)
        reason = ("the law divides by it" if mode.force_sensor == "load_cell" else
                  "the zero dynamics M x1'' + b x1' + phi(x1) = F_r are unstable there")
        if not check.ok:
            lo, hi = specimen.valid_range_m
            raise ValueError(
                f"force control needs a positive specimen stiffness: phi'(x1) ="
                f" {check.min_stiffness_N_per_m:.4g} N/m at x1 = {1e3 * check.at_position_m:.4g}"
                f" mm, inside the specimen's valid range {1e3 * lo:.4g}..{1e3 * hi:.4g} mm"
                f" ({reason}); use displacement or strain control for this specimen")
    return _hydraulic_law(specimen, force_feedback, model or DesignModel(), integral, mode)


@functools.lru_cache(maxsize=64)
def _hydraulic_law(specimen: SpecimenModel, force_feedback: bool, model: DesignModel,
                   integral: bool, mode: ControlMode) -> BacksteppingLaw:
    scale = tuple(float(v) for v in STATE_SCALE)
    lp = model.law_plant(specimen, mode, force_feedback=force_feedback)
    law = derive_backstepping(lp.rhs, name="backstepping_law",
                              frozen_to_state=lp.frozen_to_state or None, integral=integral,
                              state_scale=scale,
                              output=None if mode.kind == "displacement" and not model.frame
                              else lp.output)  # with the frame, x1 = delta + phi/k_f
    sensors = lp.sensors  # the model's value of each measured signal, in the law's state
    guess = (0.5 * sum(specimen.valid_range_m), 0.0, 0.0, 0.0) if mode.kind != "displacement" \
        else ()
    law = dataclasses.replace(law, force_feedback=force_feedback,
                              force_model=specimen if lp.w_names else None,
                              w_names=lp.w_names, mode=mode, sensors=sensors,
                              reference_guess=guess, to_law_state=lp.to_law_state,
                              to_plant_state=lp.to_plant_state)
    if law.chain_start:
        law = dataclasses.replace(law, zero_dynamics=zero_dynamics_function(law))
    return law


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

    State by state along the chain, z_i = 0 is solved for its state (z_i depends on the
    chain's states up to its own). Where the chain is affine in that state one Newton step
    is exact; where it is not (the orifice flow in x4, the frame's compliance in x1)
    ``newton_steps`` steps from the affine estimate; ``step`` is each state's last Newton
    correction, so the caller can check convergence (:func:`reference_state`). There the
    gains drop out: ``u_ref`` is the pure feedforward (plant inversion). Zero-dynamics
    states (an output whose chain starts after x1) take their equilibrium with the
    chain's first state, solved jointly by Newton: quasi-static, exact for a reference at
    rest. The measured signals in w take the design model's values (:attr:`BacksteppingLaw.sensors`;
    ``force_model`` is kept for callers of the earlier signature and not needed).
    """
    n = law.n_state
    x = ca.SX.sym("x", n)
    yr = ca.SX.sym("yr", law.n_ref)
    p = ca.SX.sym("p", law.n_p)
    C = ca.DM.ones(law.n)
    pos = int(law.integral)
    if law.n_w:
        if law.sensors is not None:
            extra = [law.sensors(x[pos:], p)]
        elif force_model is not None:
            extra = [force_model.force_expr(x[pos])]
        else:
            raise ValueError("a law with measured signals needs their model for its reference"
                             " state")
    else:
        extra = []
    z = law.function(x, yr, C, p, *extra)[1]
    xr = ca.SX.zeros(n)
    steps = ca.SX.zeros(n)
    j = law.chain_start
    guess = tuple(law.reference_guess) or (0.0,) * law.n_plant
    # Which state each z_i is solved for: xi, then the chain from x_(j+1).
    order = ([0] if law.integral else []) + [pos + j + k for k in range(law.n_plant - j)]
    if j and law.internal_rates is not None:
        # Zero dynamics and the chain's first state together: xdot_zero = 0 and z1 = 0.
        k1 = order.index(pos + j)
        idx = list(range(pos, pos + j + 1))
        v = ca.SX.sym("v", j + 1)
        xv = ca.vertcat(*([xr[0]] if pos else []), v, ca.SX.zeros(n - pos - j - 1))
        extra_v = [ca.substitute(e, x, xv) for e in extra]
        rate = law.internal_rates(xv, p, *extra_v)
        eq = ca.vertcat(rate, ca.substitute(z[k1], x, xv))
        efun = ca.Function("zero_eq", [v, yr, p], [eq, ca.jacobian(eq, v)])
        vk = ca.DM([guess[m - pos] for m in idx])
        step = ca.SX.zeros(j + 1)
        for _ in range(newton_steps):
            e, J = efun(vk, yr, p)
            step = ca.solve(J, e)
            vk = vk - step
        for m, i in enumerate(idx):
            xr[i] = vk[m]
            steps[i] = step[m]
        solved = set(idx)
    else:
        solved = set()
    for k, i in enumerate(order):
        if i in solved:
            continue
        rest = [m for m in range(n) if m not in solved and m != i]
        zi = z[k]
        known = sorted(solved)
        if known:
            zi = ca.substitute(zi, ca.vertcat(*[x[m] for m in known]),
                               ca.vertcat(*[xr[m] for m in known]))
        if rest:
            zi = ca.substitute(zi, ca.vertcat(*[x[m] for m in rest]), ca.DM.zeros(len(rest)))
        dzi = ca.jacobian(zi, x[i])
        zfun = ca.Function("zi", [x[i], yr, p], [zi, dzi])
        g = guess[i - pos] if i >= pos else 0.0
        z0, d0 = zfun(g, yr, p)
        xi = g - z0 / d0
        affine = not ca.depends_on(dzi, x[i])
        step = ca.SX(0)
        for _ in range(0 if affine else newton_steps):
            zk, dk = zfun(xi, yr, p)
            step = zk / dk
            xi = xi - step
        xr[i] = xi
        steps[i] = step
        solved.add(i)
    u = law.function(xr, yr, C, p, *[ca.substitute(e, x, xr) for e in extra])[0]
    if law.to_plant_state is not None:
        # x_ref in the plant's coordinates (the piston position, not the deformation).
        xr = ca.vertcat(xr[:pos], law.to_plant_state(xr[pos:], p))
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

    yr = np.asarray(yr, dtype=float)[:law.n_ref]  # rows beyond the relative degree unused
    xr, u, step = map_columns(law.reference_state_function, yr, p)
    scale = np.asarray(law.state_scale or (1.0,) * law.n)[:, None]
    bad = ~np.isfinite(step) | ~np.isfinite(xr) | (step > rtol * scale)
    if bad.any():
        i, k = (int(v[0]) for v in np.nonzero(bad))
        hint = "the design model's chain loses its input along this reference (e.g. load" \
            " pressure near the supply)"
        if law.mode.kind != "displacement" and i == int(law.integral) + law.chain_start:
            hint = (f"the design model's {law.mode.name} output never reaches"
                    f" {float(yr[0, k]):.4g} {law.mode.si_unit} near there (a specimen model"
                    f" that cannot carry it, or one outside its valid range)")
        raise ReferenceStateNotConverged(
            f"the reference state did not converge at sample {k} (state {i}: last Newton"
            f" step {step[i, k]:.3g}, state {xr[i, k]:.4g}): {hint}")
    return xr, u.ravel()
