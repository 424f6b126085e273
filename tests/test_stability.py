"""The stability margin: the transition matrix of a known LTI loop, unstable and saturating
margin loops reported as such."""

from __future__ import annotations

import math

import numpy as np
import pytest

from backstep.controller import BacksteppingController, Schedule
from backstep.law import reference_state
from backstep.models import design_plant
from backstep.paper import paper_reference
from backstep.reference import SineReference
from backstep.specimen import LinearSpecimen
from backstep.stability import (
    floquet_builds,
    floquet_margin,
    loop_jacobian_function,
    state_scale,
    transition_spectrum,
)


@pytest.fixture(scope="module")
def linear(rig):  # type: ignore[no-untyped-def]
    return LinearSpecimen(valid_range_m=(0.5e-3, 2e-3), coefficients_N=(-600.0, 7.0e5))


def test_an_lti_loop_decays_at_its_one_step_rate(rig, linear):  # type: ignore[no-untyped-def]
    # Paper model, linear specimen, observer, no saturation in steady state: the sampled
    # loop is time-invariant, so the window's product is J^N and its decay rate is
    # -fs ln rho(J) of the one-step Jacobian.
    ctrl = BacksteppingController(linear)
    ref = SineReference(30.0, 0.9e-3, 1.5e-3)
    m = floquet_margin(rig, ctrl, ref, duration_s=0.4)
    plant = design_plant(rig, linear, ctrl.model)
    jac = loop_jacobian_function(plant, ctrl.structure, rig, False)
    xr, _ = reference_state(ctrl.law, ref.evaluate(np.array([0.0])), ctrl.parameters(rig))
    xc = ctrl.structure.initial_state(np.array([xr[0, 0], xr[2, 0], xr[3, 0], 0.0]),
                                      np.zeros(5))
    J = np.asarray(jac(xr[:, 0], xc, 0.0, ref.evaluate(np.array([0.0]))[:, 0],
                       ctrl.gain_vector(), ctrl.schedule_vector(), ctrl.parameters(rig),
                       plant.parameters))
    one_step = -rig.limits.sample_rate_Hz * math.log(np.max(np.abs(np.linalg.eigvals(J))))
    assert m.stable
    assert m.decay_rate_per_s == pytest.approx(one_step, rel=1e-6)
    ev = transition_spectrum(np.repeat(J[:, :, None], 7, axis=2), state_scale(plant, ctrl))
    expected = np.sort(np.abs(np.linalg.eigvals(J)) ** 7)
    # Eigenvalues of a product are accurate relative to its largest one.
    np.testing.assert_allclose(np.sort(np.abs(ev)), expected, rtol=1e-9,
                               atol=1e-12 * expected[-1])


def test_the_spectrum_of_a_time_varying_product_survives_its_growth():
    # Jacobians that differ per sample, in badly scaled coordinates, whose product grows
    # far beyond float range unrenormalised (1.8^2000 ~ 1e510): the eigenvalues come out
    # as those of the plain product in scaled coordinates, scaled back by its growth.
    rng = np.random.default_rng(3)
    nz, n = 6, 2000
    D = np.geomspace(1e-4, 1e5, nz)
    J = (np.eye(nz)[:, :, None] * 1.8 + 0.3 * rng.standard_normal((nz, nz, n))) \
        * (D[:, None] / D[None, :])[:, :, None]  # D J~ D^-1: J~ is what the function sees
    ev = transition_spectrum(J, D)
    assert np.max(np.abs(ev)) == np.inf  # the true product's growth is beyond float range
    P = np.eye(nz)
    for k in range(60):  # a short product, plainly: the same eigenvalues
        P = (J[:, :, k] * (D[None, :] / D[:, None])) @ P
    short = transition_spectrum(J[:, :, :60], D)
    np.testing.assert_allclose(np.sort(np.abs(short)), np.sort(np.abs(np.linalg.eigvals(P))),
                               rtol=1e-9)
    assert np.all(np.isinf(transition_spectrum(np.full((2, 2, 3), np.nan), np.ones(2))))


def test_an_unstable_margin_loop_is_reported(rig, case1):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(case1)
    ok = floquet_margin(rig, ctrl, paper_reference(rig), gain_scale=1.25, extra_delay=1)
    bad = floquet_margin(rig, ctrl, paper_reference(rig), gain_scale=2.0, extra_delay=1)
    assert ok.stable and ok.meets(20.0)
    assert not bad.stable and not bad.meets(20.0)
    d = bad.to_dict()
    assert d["stable"] is False and d["gain_scale"] == 2.0


def test_a_loop_on_the_valve_limit_is_not_stable(rig, case1):  # type: ignore[no-untyped-def]
    import dataclasses

    tight = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=0.3))
    m = floquet_margin(tight, BacksteppingController(case1, schedule=Schedule()),
                       paper_reference(tight))
    assert m.saturated_fraction > 0 and not m.stable


@pytest.mark.codegen
def test_floquet_builds_are_what_the_margin_compiles(rig, case1, tmp_path, monkeypatch,
                                                    gcc_builds):  # type: ignore[no-untyped-def]
    """Built ahead by compile_many (a fresh cache), the margin's run and Jacobians need no
    further gcc run: floquet_builds names exactly what floquet_margin compiles (else the
    tuner's batch would build for nothing and the check compile again, serially)."""
    import backstep.compile as bc

    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    for memo in ("_LOADED", "_LOOPS", "_BUFFERED"):
        monkeypatch.setattr(bc, memo, {})
    ctrl = BacksteppingController(case1)
    ref = paper_reference(rig)
    loops, maps = floquet_builds(rig, ctrl, ref, gain_scale=1.25, extra_delay=1, duration_s=0.3)
    assert len(loops) == 1 and len(maps) == 1
    bc.compile_many((), maps=maps, loops=loops)
    ref.evaluate(np.arange(3) / rig.limits.sample_rate_Hz)  # the reference's own maps
    built = gcc_builds
    built.clear()
    m = floquet_margin(rig, ctrl, ref, gain_scale=1.25, extra_delay=1, duration_s=0.3)
    assert m.stable
    assert not [b for b in built if "loop" in b]  # the run's loop and the Jacobians' map
