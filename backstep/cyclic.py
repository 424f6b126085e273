"""Cyclic compensation: amplitude/phase/peak-valley correction and harmonic learning.

A reference pre-compensator between the test's periodic reference and the law. Once per
cycle it corrects the commanded waveform from what the transducer measured in the cycle
before; the law gets the corrected waveform *and its four derivatives*, consistent with
it (the corrections enter through a time map and gains whose derivatives are known).

Two methods, alone or together (:class:`CyclicOptions`):

* **amplitude/phase** (the light one, any waveform): the commanded waveform is
  ``m_r + m + g (r(t + tau) - m_r)``: amplitude gain ``g``, mean shift ``m`` and time
  advance ``tau`` corrected per cycle by ``gain`` times the measured amplitude ratio
  (of the fundamental, or of peak minus valley), mean error, and phase of the
  fundamental; bounded by ``max_amplitude_correction``, ``max_mean_fraction`` of the
  range and ``max_phase_deg``.
* **learning** (repetitive / iterative learning control for periodic references): a
  learned periodic term ``v(t) = c_0 + sum_h a_h cos(h w t) + b_h sin(h w t)`` is added to
  the reference, updated once per cycle from the cycle's error harmonics ``E``:
  ``c <- Q (c + L E)``, ``L = learning_gain * G^-1``. ``G`` is the lifted loop: the
  steady-state map from the learned coefficients to the measured output's coefficients,
  from the loop linearised (CasADi AD) along the design model's periodic orbit. ``Q`` is
  a zero-phase low-pass on the period: it keeps the harmonics up to ``cutoff_Hz`` (times
  ``forgetting``) and nothing above, so noise above the cut-off is never learned. A
  one-period sample memory through a zero-phase low-pass keeps exactly these harmonics:
  the memory is the 2H + 1 coefficients, not the period's samples.

**Stability condition** (checked when the compensator is built; ValueError if violated):
the iteration error ``c_j - c*`` evolves by ``M = Q (I - L G_true)``; it converges iff the
spectral radius ``rho(M) < 1``. Checked with ``G_true`` the design model's lifted loop
and the *margin loop*'s (gains x 1.25 and one more sample of delay, the project's
stability margin, :mod:`backstep.stability`): the learning must converge on a loop
stiffer and slower than designed. With both methods the learning leaves the mean and
the fundamental to the amplitude/phase loop.

A change is blended in linearly over the first ``blend_fraction`` of the cycle (no step
in the commanded waveform; its derivatives step by ``d(parameter)/(blend time)``).
Corrections start after ``start_cycles`` cycles (the start-up transient is not learned).
Aperiodic references: the compensator is off (:func:`cyclic_compensator` returns a
:class:`CyclicOff` saying why), so nothing can drift.

The per-sample arithmetic (the cycle boundaries in integer samples, correlation sums
for the harmonics, the blend) is what ``templates/cyclic.c.in`` runs; this module is its
mirror and the export checks the C against it.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from fractions import Fraction
from typing import Any, Literal

import casadi as ca
import numpy as np

from backstep.controller import BacksteppingController
from backstep.reference import Reference, SineReference
from backstep.rig import Rig

__all__ = ["CyclicOptions", "CyclicCompensator", "CyclicOff", "CyclicRun", "LearningStability",
           "cyclic_compensator", "lifted_loop", "wrap_samples", "cycle_starts",
           "LearningUnstable", "DEFAULT_GAINS"]

Method = Literal["amplitude_phase", "learning", "both"]
AmplitudeFrom = Literal["peak_valley", "fundamental"]


#: Per control mode, the default (amplitude/phase ``gain``, ``learning_gain``). A force loop
#: learns more slowly: each cycle's update takes the sensors' noise in with it (the learned
#: coefficients' spread goes as gamma / (2 - gamma) of the noise's), and in force control that
#: noise is the same size as the 0.2 % target. Measured on the Kalman-estimated force design,
#: both validation plants, 5 seeds (docs/cyclic.md): 0.5 / 0.5 left 0.21-0.22 % of range over
#: the final 5 cycles, 0.2 / 0.2 left 0.16-0.18 %, its 5-cycle mean within 0.2 % after at most
#: 12 cycles.
DEFAULT_GAINS: dict[str, tuple[float, float]] = {
    "displacement": (0.5, 0.5), "force": (0.2, 0.2), "force-pressure": (0.2, 0.2),
    "strain": (0.5, 0.5)}


class LearningUnstable(ValueError):
    """The learning's stability condition rho(Q (I - L G)) < 1 does not hold."""


def _num(name: str, v: Any, lo: float, hi: float, *, lo_open: bool = True) -> None:
    ok = not isinstance(v, bool) and isinstance(v, int | float) and math.isfinite(v)
    if ok:
        ok = (v > lo if lo_open else v >= lo) and v <= hi
    if not ok:
        raise ValueError(f"CyclicOptions.{name}: expected a number in {'(' if lo_open else '['}"
                         f"{lo:g}, {hi:g}], got {v!r}")


@dataclass(frozen=True)
class CyclicOptions:
    """What the cyclic pre-compensator does (see the module docstring).

    Parameters
    ----------
    method : {"amplitude_phase", "learning", "both"}
    amplitude_from : {"peak_valley", "fundamental"}
        The amplitude ratio and mean error of amplitude/phase: from the cycle's raw
        peak and valley samples of the measured output, or its fundamental and mean.
    gain : float or None
        Amplitude/phase correction per cycle, fraction of the measured error (0, 1].
        None: the controlled mode's default (:data:`DEFAULT_GAINS`: 0.5, force 0.2).
    learning_gain : float or None
        The learning gain gamma of ``L = gamma G^-1`` (0, 1]. None: the controlled
        mode's default (:data:`DEFAULT_GAINS`: 0.5, force 0.2).
    cutoff_Hz : float
        The Q-filter's cut-off: harmonics of the period up to it are learned.
    forgetting : float
        Q's gain below the cut-off (1: none; < 1 forgets, more robust, a small residual).
    blend_fraction : float
        Fraction of the cycle over which a change is blended in (0, 1].
    start_cycles : int
        Cycles before the first correction (the start-up transient).
    max_amplitude_correction, max_mean_fraction, max_phase_deg : float
        Bounds on |g - 1|, |m| / range and |tau| as a phase (degrees of the period).
    max_learned_fraction : float
        Bound on each learned coefficient, fraction of the reference's range.
    """

    method: Method = "amplitude_phase"
    amplitude_from: AmplitudeFrom = "fundamental"
    gain: float | None = None
    learning_gain: float | None = None
    cutoff_Hz: float = 300.0
    forgetting: float = 1.0
    blend_fraction: float = 0.25
    start_cycles: int = 1
    max_amplitude_correction: float = 0.25
    max_mean_fraction: float = 0.25
    max_phase_deg: float = 30.0
    max_learned_fraction: float = 0.25

    def __post_init__(self) -> None:
        if self.method not in ("amplitude_phase", "learning", "both"):
            raise ValueError(f"CyclicOptions.method: expected 'amplitude_phase', 'learning' or"
                             f" 'both', got {self.method!r}")
        if self.amplitude_from not in ("peak_valley", "fundamental"):
            raise ValueError(f"CyclicOptions.amplitude_from: expected 'peak_valley' or"
                             f" 'fundamental', got {self.amplitude_from!r}")
        for name in ("gain", "learning_gain"):
            if getattr(self, name) is not None:
                _num(name, getattr(self, name), 0.0, 1.0)
        _num("cutoff_Hz", self.cutoff_Hz, 0.0, 1e5)
        _num("forgetting", self.forgetting, 0.0, 1.0)
        _num("blend_fraction", self.blend_fraction, 0.0, 1.0)
        _num("max_amplitude_correction", self.max_amplitude_correction, 0.0, 0.9)
        _num("max_mean_fraction", self.max_mean_fraction, 0.0, 1.0)
        _num("max_phase_deg", self.max_phase_deg, 0.0, 90.0)
        _num("max_learned_fraction", self.max_learned_fraction, 0.0, 1.0)
        if isinstance(self.start_cycles, bool) or not isinstance(self.start_cycles, int) \
                or not 0 <= self.start_cycles <= 1000:
            raise ValueError(f"CyclicOptions.start_cycles: expected an integer in 0..1000, got"
                             f" {self.start_cycles!r}")

    @property
    def amplitude_phase(self) -> bool:
        return self.method in ("amplitude_phase", "both")

    def resolved(self, mode_name: str) -> CyclicOptions:
        """The options with ``gain`` and ``learning_gain`` set: the given ones, else the
        defaults of the controlled mode ``mode_name`` (``ControlMode.name``)."""
        if mode_name not in DEFAULT_GAINS:
            raise ValueError(f"CyclicOptions.resolved: expected a mode of"
                             f" {', '.join(DEFAULT_GAINS)}, got {mode_name!r}")
        gain, learning_gain = DEFAULT_GAINS[mode_name]
        return dataclasses.replace(
            self, gain=gain if self.gain is None else self.gain,
            learning_gain=learning_gain if self.learning_gain is None else self.learning_gain)

    @property
    def gains(self) -> tuple[float, float]:
        """(gain, learning_gain) of resolved options (:meth:`resolved`)."""
        if self.gain is None or self.learning_gain is None:
            raise ValueError("CyclicOptions: gain and learning_gain must be resolved against"
                             " the controlled mode first (CyclicOptions.resolved)")
        return self.gain, self.learning_gain

    @property
    def learning(self) -> bool:
        return self.method in ("learning", "both")


def wrap_samples(reference: Reference, sample_rate_Hz: float) -> int:
    """Samples after which a sine repeats exactly on the sample grid (0: it does not, or
    the reference is no sine). The C keeps its time within this wrap (float32 time)."""
    if not isinstance(reference, SineReference):
        return 0
    frac = Fraction(reference.frequency_Hz).limit_denominator(10**6) / Fraction(
        sample_rate_Hz).limit_denominator(10**6)
    if abs(float(frac) - reference.frequency_Hz / sample_rate_Hz) > 1e-15:
        return 0
    return frac.denominator if frac.denominator <= 10**7 else 0


def cycle_starts(n_samples: int, period_samples: float, wrap: int) -> np.ndarray:
    """First sample of every cycle that starts before ``n_samples``: ``ceil(j N)``, in
    integer arithmetic when the reference wraps (``wrap`` samples hold ``m`` cycles)."""
    if wrap > 0:
        m = int(round(wrap / period_samples))
        j = np.arange(int(math.ceil(n_samples / period_samples)) + 1)
        k = (j // m) * wrap + ((j % m) * wrap + m - 1) // m
    else:
        j = np.arange(int(math.ceil(n_samples / period_samples)) + 1)
        k = np.ceil(j * period_samples - 1e-9).astype(int)
    return k[k < n_samples]


@dataclass(frozen=True)
class LearningStability:
    """The learning's stability condition, rho(Q (I - L G)) < 1, as checked."""

    spectral_radius_model: float
    spectral_radius_margin: float
    harmonics: tuple[int, ...]
    condition_number: float
    margin_loop: str = "gains x 1.25, one more sample of delay"
    #: Other plants checked (``check_plants``): name -> (nominal, margin loop) radius.
    checked_plants: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def stable(self) -> bool:
        radii = [self.spectral_radius_model, self.spectral_radius_margin]
        radii += [r for pair in self.checked_plants.values() for r in pair]
        return max(radii) < 1.0

    def to_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self)
        d["stable"] = self.stable
        return d


@dataclass(frozen=True)
class CyclicOff:
    """No compensation: why (an aperiodic reference)."""

    reason: str

    def runner(self) -> None:
        return None

    def to_dict(self) -> dict[str, Any]:
        return {"active": False, "reason": self.reason}


def _basis_index(harmonics: tuple[int, ...], with_mean: bool) -> list[tuple[int, int]]:
    """(harmonic, 0 cos / 1 sin) of each learned coefficient; (0, 0) is the mean."""
    idx = [(0, 0)] if with_mean else []
    for h in harmonics:
        idx += [(h, 0), (h, 1)]
    return idx


def _basis_derivatives(idx: list[tuple[int, int]], w: float, t: np.ndarray) -> np.ndarray:
    """(n_coef, 5, N): each basis function and its 4 derivatives at times t."""
    out = np.zeros((len(idx), 5, t.size))
    for q, (h, kind) in enumerate(idx):
        if h == 0:
            out[q, 0] = 1.0
            continue
        x = h * w * t - (0.5 * math.pi if kind == 1 else 0.0)  # sin(x) = cos(x - pi/2)
        for d in range(5):
            out[q, d] = (h * w) ** d * np.cos(x + 0.5 * math.pi * d)
    return out


def _raw_sums(idx: list[tuple[int, int]], w: float, t: np.ndarray, e: np.ndarray) -> np.ndarray:
    """sum e, sum e cos(h w t), sum e sin(h w t) for each learned coefficient."""
    out = np.zeros(len(idx))
    for q, (h, kind) in enumerate(idx):
        out[q] = np.sum(e) if h == 0 else np.sum(e * (np.cos(h * w * t) if kind == 0
                                                      else np.sin(h * w * t)))
    return out


def _weights(idx: list[tuple[int, int]] | tuple[tuple[int, int], ...], n: int) -> np.ndarray:
    """Sums to coefficients: 1/n for the mean, 2/n for a harmonic."""
    return np.array([1.0 / n if h == 0 else 2.0 / n for h, _ in idx])


def _correlate(idx: list[tuple[int, int]], w: float, t: np.ndarray, e: np.ndarray) -> np.ndarray:
    """The cycle's coefficients by correlation: mean, 2/n sum e cos, 2/n sum e sin."""
    return _raw_sums(idx, w, t, e) * _weights(idx, t.size)


def lifted_loop(rig: Rig, controller: BacksteppingController, reference: Reference,
                idx: list[tuple[int, int]], *, periods: int = 6, settle_s: float = 0.3,
                plant: Any = None) -> np.ndarray:
    """The lifted loop G: learned coefficients -> the measured output's coefficients
    (one cycle, correlation estimate), in steady state along the periodic orbit.

    The loop (noise off, saturation off) is simulated for ``settle_s`` plus ``periods``
    periods; its Jacobians ``dz+/dz`` and ``dz+/dyr`` (AD) along the last ``periods``
    periods propagate each basis function (with its derivatives, as the law gets it)
    from rest; the last cycle's response is the column. ``plant`` None: the design model.
    """
    from backstep.simulation import (
        SimulationOptions,
        closed_loop_step_function,
        controlled_mode,
        default_plant,
        measured_output_channel,
        noise_free_step,
        simulate,
    )

    plant = plant or default_plant(rig, controller)
    P = reference.period_s
    assert P is not None
    fs = rig.limits.sample_rate_Hz
    w = 2 * math.pi / P
    dur = settle_s + periods * P
    res = simulate(rig, controller, reference, plant=plant,
                   options=SimulationOptions(duration_s=dur, check_feasibility=False))
    n0 = int(round(settle_s * fs))
    sel = np.arange(n0, res.t.size)
    step = closed_loop_step_function(plant, controller.structure, rig, saturate=False)
    sym, out = noise_free_step(step)
    z = ca.vertcat(sym["xp"], sym["xc"])
    zn = ca.vertcat(out[0], out[1])
    yr = sym["yr"]
    # the controlled output as the compensator measures it (position, load cell, strain)
    y_out = out[step.index_out("y")][measured_output_channel(controlled_mode(controller))]
    jf = ca.Function("lifted_jacobians", list(sym.values()),
                     [ca.densify(ca.jacobian(zn, z)), ca.densify(ca.jacobian(zn, yr)),
                      ca.densify(ca.jacobian(y_out, z))])
    assert res.controller_state is not None
    m = sel.size
    Jz, Jr, Jy = jf.map(m)(res.x[:, sel], res.controller_state[:, sel],
                           sel.astype(float)[None, :], res.reference[:, sel],
                           controller.gain_vector(), controller.schedule_vector(),
                           controller.parameters(rig), plant.parameters)
    nz = z.numel()
    Jz = np.asarray(Jz).reshape(nz, m, nz).transpose(1, 0, 2)
    Jr = np.asarray(Jr).reshape(nz, m, 5).transpose(1, 0, 2)
    Jy = np.asarray(Jy).reshape(1, m, nz).transpose(1, 0, 2)[:, 0, :]  # (m, nz)
    t = res.t[sel]
    basis = _basis_derivatives(idx, w, t)  # (q, 5, m)
    dz = np.zeros((nz, len(idx)))
    dy = np.zeros((m, len(idx)))
    for j in range(m):
        dy[j] = Jy[j] @ dz  # the output the compensator measures at sample j
        dz = Jz[j] @ dz + Jr[j] @ basis[:, :, j].T
    last = t >= t[-1] + 1 / fs - P - 1e-12
    return np.column_stack([_correlate(idx, w, t[last], dy[last, q]) for q in range(len(idx))])


@dataclass(frozen=True)
class CyclicCompensator:
    """The pre-compensator for one design and periodic reference (structure and values).

    Build with :func:`cyclic_compensator`; :meth:`runner` gives the per-run state.
    """

    options: CyclicOptions
    reference: Reference
    sample_rate_Hz: float
    period_s: float
    wrap: int
    mean_m: float
    range_m: float
    learn_index: tuple[tuple[int, int], ...]
    learning_matrix: np.ndarray = field(repr=False)
    q: np.ndarray = field(repr=False)
    stability: LearningStability | None = None

    @property
    def period_samples(self) -> float:
        return self.period_s * self.sample_rate_Hz

    @property
    def blend_samples(self) -> int:
        return max(1, int(round(self.options.blend_fraction * self.period_samples)))

    @property
    def n_coefficients(self) -> int:
        return len(self.learn_index)

    @property
    def memory_bytes_float32(self) -> int:
        """The learning's memory proper: its coefficients and the previous cycle's, float32
        (the C state adds per-harmonic caches: ``state_reals`` in the export manifest)."""
        return 4 * 2 * self.n_coefficients

    def runner(self) -> CyclicRun:
        return CyclicRun(self)

    def to_dict(self) -> dict[str, Any]:
        return {"active": True, "options": dataclasses.asdict(self.options),
                "period_s": self.period_s, "wrap_samples": self.wrap,
                "blend_samples": self.blend_samples,
                "learned": [list(i) for i in self.learn_index],
                "memory_bytes_float32": self.memory_bytes_float32,
                "stability": None if self.stability is None else self.stability.to_dict()}


def _reference_levels(reference: Reference, fs: float) -> tuple[float, float]:
    """Mean ((max + min) / 2) and range of one period of the reference, after start-up."""
    P = reference.period_s
    assert P is not None
    t = 10 * P + np.arange(int(math.ceil(P * fs * 4))) / (4 * fs)
    r = reference.evaluate(t)[0]
    return 0.5 * (r.max() + r.min()), float(r.max() - r.min())


def cyclic_compensator(rig: Rig, controller: BacksteppingController, reference: Reference,
                       options: CyclicOptions | None = None, *,
                       check_plants: tuple[Any, ...] = ()) -> CyclicCompensator | CyclicOff:
    """The pre-compensator of ``controller`` for ``reference``; its learning checked.

    The learning matrix comes from the design model's lifted loop; the stability
    condition is checked on it, on its margin loop and (``check_plants``: plant models,
    e.g. the validation plants) on each plant's loop and margin loop as well. The design
    model alone cannot see a valve that rolls off faster than it models: keep
    ``cutoff_Hz`` below the valve's bandwidth (docs/cyclic.md measures where it breaks).

    Raises
    ------
    LearningUnstable
        The learning's stability condition fails on the design model or the margin loop
        (naming the spectral radius and what to lower).
    ValueError
        ``both`` with no harmonic above the fundamental below ``cutoff_Hz``.

    Examples
    --------
    >>> from backstep.paper import BEST_STRUCTURE, paper_reference
    >>> from backstep.rig import paper_rig
    >>> from backstep.specimen import paper_case
    >>> rig = paper_rig()
    >>> ctrl = BEST_STRUCTURE.controller(paper_case(1, rig))
    >>> comp = cyclic_compensator(rig, ctrl, paper_reference(rig),
    ...                           CyclicOptions(method="amplitude_phase"))
    >>> round(comp.period_samples, 2), comp.blend_samples, comp.wrap   # 30 Hz at 5 kHz
    (166.67, 42, 500)
    >>> from backstep.reference import ramp_hold
    >>> cyclic_compensator(rig, ctrl, ramp_hold(1.0e-3, 1.5e-3, 0.1, 0.2)).reason
    'the ramp_hold reference has no period: cyclic compensation off'
    """
    from backstep.simulation import controlled_mode
    from backstep.stability import margin_controller

    options = options or CyclicOptions()
    if not isinstance(options, CyclicOptions):
        raise TypeError(f"options: expected CyclicOptions, got {type(options).__name__}")
    options = options.resolved(controlled_mode(controller).name)
    learning_gain = options.gains[1]
    P = reference.period_s
    if P is None:
        return CyclicOff(f"the {reference.kind} reference has no period: cyclic compensation"
                         f" off")
    fs = rig.limits.sample_rate_Hz
    f = 1.0 / P
    mean, rng = _reference_levels(reference, fs)
    H = int(math.floor(min(options.cutoff_Hz, 0.2 * fs) / f + 1e-9))
    harmonics = tuple(range(2 if options.method == "both" else 1, H + 1))
    idx: list[tuple[int, int]] = []
    L = np.zeros((0, 0))
    q = np.zeros(0)
    stability = None
    if options.learning:
        if not harmonics and options.method == "both":
            raise ValueError(f"CyclicOptions.cutoff_Hz: {options.cutoff_Hz:g} Hz keeps no harmonic"
                             f" above the fundamental ({f:g} Hz) for the learning; raise it")
        if not harmonics:
            raise ValueError(f"CyclicOptions.cutoff_Hz: {options.cutoff_Hz:g} Hz is below the"
                             f" reference's fundamental ({f:g} Hz): nothing to learn")
        idx = _basis_index(harmonics, with_mean=options.method == "learning")
        G = lifted_loop(rig, controller, reference, idx)
        Gm = lifted_loop(rig, margin_controller(controller), reference, idx)
        L = learning_gain * np.linalg.inv(G)
        q = np.full(len(idx), options.forgetting)
        eye = np.eye(len(idx))
        def radius(g: np.ndarray) -> float:
            return float(np.max(np.abs(np.linalg.eigvals(q[:, None] * (eye - L @ g)))))

        rho = [radius(G), radius(Gm)]
        checked = {}
        for plant in check_plants:
            checked[plant.name] = (
                radius(lifted_loop(rig, controller, reference, idx, plant=plant)),
                radius(lifted_loop(rig, margin_controller(controller), reference, idx,
                                   plant=plant)))
        stability = LearningStability(rho[0], rho[1], harmonics, float(np.linalg.cond(G)),
                                      checked_plants=checked)
        if not stability.stable:
            worst = {"design model": rho[0],
                     "margin loop (gains x 1.25, one more delay)": rho[1],
                     **{f"{k}": max(v) for k, v in checked.items()}}
            which = max(worst, key=lambda k: worst[k])
            rho = [worst[which]]
            raise LearningUnstable(
                f"learning: the stability condition rho(Q (I - L G)) < 1 fails on the {which}"
                f"{' plant' if which in checked else ''}:"
                f" rho = {max(rho):.3g} with harmonics {harmonics[0]}..{harmonics[-1]} (cut-off"
                f" {options.cutoff_Hz:g} Hz) and learning_gain {learning_gain:g}; lower"
                f" cutoff_Hz or learning_gain")
    return CyclicCompensator(options, reference, fs, float(P), wrap_samples(reference, fs),
                             float(mean), rng, tuple(idx), L, q, stability)


class CyclicRun:
    """The pre-compensator's state over one run (mirrors ``bs_cyclic`` in the C).

    Per segment of samples (never across a cycle boundary): :meth:`command` gives the
    commanded reference (5, n) for samples ``k0..k1-1``; :meth:`observe` takes what was
    measured there. At the end of each cycle the corrections are updated.
    """

    def __init__(self, comp: CyclicCompensator) -> None:
        self.c = comp
        o = comp.options
        self._gain = o.gains[0]
        self.g = self.g0 = 1.0
        self.m = self.m0 = 0.0
        self.tau = self.tau0 = 0.0
        nq = comp.n_coefficients
        self.coef = np.zeros(nq)
        self.coef0 = np.zeros(nq)
        self._w = 2 * math.pi / comp.period_s
        self._sums = np.zeros(nq)
        self._r1 = np.zeros(3)  # reference mean, cos, sin sums
        self._e1 = np.zeros(3)  # error mean, cos, sin sums
        self._peaks = [-math.inf, math.inf, -math.inf, math.inf]  # ymax, ymin, rmax, rmin
        self._n = 0
        self._cycle = 0
        self._start = 0
        self._next = -1
        self._limits = (o.max_amplitude_correction, o.max_mean_fraction * comp.range_m,
                        math.radians(o.max_phase_deg) / self._w,
                        o.max_learned_fraction * comp.range_m)
        self.history: list[tuple[float, float, float, float]] = []

    def bounds(self, n_samples: int) -> np.ndarray:
        """First sample of each cycle within ``n_samples`` samples."""
        return cycle_starts(n_samples, self.c.period_samples, self.c.wrap)

    def _times(self, k: np.ndarray) -> np.ndarray:
        kk = k % self.c.wrap if self.c.wrap > 0 else k
        return kk / self.c.sample_rate_Hz

    def _cycle_of(self, k0: int) -> None:
        if self._next < 0:
            b = self.bounds(k0 + int(math.ceil(self.c.period_samples)) + 2)
            self._start = int(b[b <= k0][-1])
            self._next = int(b[b > k0][0]) if np.any(b > k0) else self._start + int(
                math.ceil(self.c.period_samples))

    def command(self, k0: int, k1: int) -> np.ndarray:
        """The commanded reference and its derivatives (5, k1 - k0) for samples k0..k1-1."""
        self._cycle_of(k0)
        k = np.arange(k0, k1)
        i = k - self._start
        nb = self.c.blend_samples
        fs = self.c.sample_rate_Hz
        s = np.minimum(i / nb, 1.0)
        ds = np.where(i < nb, fs / nb, 0.0)
        dtau = self.tau - self.tau0
        tau = self.tau0 + s * dtau
        a = 1.0 + ds * dtau
        t = self._times(k)
        tc = t + tau
        if tc[0] < 0:
            tc = tc + self.c.period_s  # periodic: the same waveform
        R = self.c.reference.evaluate(tc)
        mr = self.c.mean_m
        WA = np.empty((5, k.size))
        WB = np.empty((5, k.size))
        for W, g, m in ((WA, self.g0, self.m0), (WB, self.g, self.m)):
            W[0] = mr + m + g * (R[0] - mr)
            for d in range(1, 5):
                W[d] = g * a ** d * R[d]
        if self.c.n_coefficients:
            basis = _basis_derivatives(list(self.c.learn_index), self._w, t)  # (q, 5, n)
            WA += np.einsum("q,qdn->dn", self.coef0, basis)
            WB += np.einsum("q,qdn->dn", self.coef, basis)
        F = (1 - s) * WA + s * WB
        F[1:] += np.arange(1, 5)[:, None] * ds * (WB[:-1] - WA[:-1])
        return F

    def observe(self, k0: int, k1: int, y: np.ndarray, r: np.ndarray) -> None:
        """The measured controlled output ``y`` and the nominal reference ``r`` (SI) at
        samples k0..k1-1; at a cycle's last sample the corrections are updated."""
        self._cycle_of(k0)
        if k1 > self._next:
            raise ValueError(f"cyclic: samples {k0}..{k1 - 1} cross the cycle boundary at"
                             f" {self._next}")
        k = np.arange(k0, k1)
        t = self._times(k)
        e = r - y
        w = self._w
        cs, sn = np.cos(w * t), np.sin(w * t)
        self._r1 += [np.sum(r), np.sum(r * cs), np.sum(r * sn)]
        self._e1 += [np.sum(e), np.sum(e * cs), np.sum(e * sn)]
        if self.c.n_coefficients:
            self._sums += _raw_sums(list(self.c.learn_index), w, t, e)
        p = self._peaks
        self._peaks = [max(p[0], float(y.max())), min(p[1], float(y.min())),
                       max(p[2], float(r.max())), min(p[3], float(r.min()))]
        self._n += k.size
        if k1 == self._next:
            self._end_of_cycle()

    def _end_of_cycle(self) -> None:
        o = self.c.options
        n = self._n
        self.g0, self.m0, self.tau0 = self.g, self.m, self.tau
        self.coef0 = self.coef.copy()
        if self._cycle >= o.start_cycles:
            gmax, mmax, tmax, cmax = self._limits
            if o.amplitude_phase:
                R1 = complex(2 * self._r1[1] / n, -2 * self._r1[2] / n)
                E1 = complex(2 * self._e1[1] / n, -2 * self._e1[2] / n)
                Y1 = R1 - E1
                ymax, ymin, rmax, rmin = self._peaks
                if o.amplitude_from == "peak_valley" and ymax > ymin:
                    ratio = (rmax - rmin) / (ymax - ymin)
                    e_mean = 0.5 * (rmax + rmin) - 0.5 * (ymax + ymin)
                else:
                    ratio = abs(R1) / abs(Y1) if abs(Y1) > 0 else 1.0
                    e_mean = self._e1[0] / n
                phase = math.atan2((Y1 * R1.conjugate()).imag, (Y1 * R1.conjugate()).real)
                self.g = min(max(self.g * (1.0 + self._gain * (ratio - 1.0)), 1.0 - gmax), 1.0 + gmax)
                self.m = min(max(self.m + self._gain * e_mean, -mmax), mmax)
                self.tau = min(max(self.tau - self._gain * phase / self._w, -tmax), tmax)
            if self.c.n_coefficients:
                E = self._sums * _weights(self.c.learn_index, n)
                self.coef = np.clip(self.c.q * (self.coef + self.c.learning_matrix @ E),
                                    -cmax, cmax)
        self.history.append((self.g, self.m, self.tau, float(np.linalg.norm(self.coef))))
        self._cycle += 1
        self._n = 0
        self._sums[:] = 0.0
        self._r1[:] = 0.0
        self._e1[:] = 0.0
        self._peaks = [-math.inf, math.inf, -math.inf, math.inf]
        self._start = self._next
        b = self.bounds(self._start + 2 * int(math.ceil(self.c.period_samples)) + 2)
        self._next = int(b[b > self._start][0])

    def record(self) -> dict[str, Any]:
        """Per cycle: amplitude gain, mean shift (m), time advance (s), |learned| (m)."""
        h = np.array(self.history).reshape(-1, 4)
        return {"amplitude_gain": h[:, 0].tolist(), "mean_shift_m": h[:, 1].tolist(),
                "time_advance_s": h[:, 2].tolist(), "learned_norm_m": h[:, 3].tolist()}
