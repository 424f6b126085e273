"""The validation plants: agreement with the design model where it should, and not elsewhere.

The first tests are the load-pressure variant's (its structure: P_L, 16 named parameters);
the rest check the two-chamber plant (v2), the default judge.
"""

from __future__ import annotations

import dataclasses

import casadi as ca
import control
import numpy as np
import pytest

from backstep.baseline import tune_pidf
from backstep.models import DesignModel, design_plant
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference
from backstep.reference import SineReference
from backstep.simulation import BacksteppingController, SimulationDiverged, SimulationOptions, simulate
from backstep.specimen import LinearSpecimen
from backstep.specimens import breaking_case1, specimen_set
from backstep.validation import (
    TWO_CHAMBER_PARAMETER_NAMES,
    VALIDATION_PARAMETER_NAMES,
    TwoChamberOptions,
    ValidationSpecimen,
    model_plant,
    rig_options,
    two_chamber_flows,
    validation_plant,
)


def test_first_order_valve_fits_true_valve_to_100_Hz(rig):
    wn = 2 * np.pi * rig.valve.true_natural_frequency_Hz
    z = rig.valve.true_damping_ratio
    true = control.tf([wn**2], [1, 2 * z * wn, wn**2])
    first = control.tf([1], [rig.valve.time_constant_s, 1])
    w = 2 * np.pi * np.array([10, 30, 100])
    mt, pt, _ = control.frequency_response(true, w)
    mf, pf, _ = control.frequency_response(first, w)
    assert np.max(np.abs(20 * np.log10(mt / mf))) < 1.5  # dB, "good to about 100 Hz"
    assert np.max(np.abs(np.degrees(pt - pf))) < 5.0
    w_hi = 2 * np.pi * 400
    assert abs(np.degrees(control.frequency_response(true, [w_hi])[1][0]
                          - control.frequency_response(first, [w_hi])[1][0])) > 30


def test_validation_plant_reduces_to_model_without_extras(rig, case1):
    vp = validation_plant(rig, ValidationSpecimen(case1, 0.0, 0.0, 1e-3), variant="load-pressure",
                          leakage_m3_per_s_Pa=0.0, coulomb_friction_N=0.0)
    mp = model_plant(rig, case1)
    x = np.array([1.2e-3, 0.05, 1.0e5, 0.01])
    xv = np.r_[x, 0.0, 0.0]
    p = vp.parameters.copy()
    p[VALIDATION_PARAMETER_NAMES.index("supply_pressure_Pa")] = 1e15  # no orifice drop
    fv = np.asarray(vp.rhs(xv, 0.1, p)[0]).ravel()
    fm = np.asarray(mp.rhs(x, 0.1, mp.parameters)[0]).ravel()
    # The orifice root is smoothed within 1 % of P_s: (1 + 1e-4)^(-1/4) - 1 = -2.5e-5.
    np.testing.assert_allclose(fv[:3], fm[:3], rtol=3e-5)


def test_orifice_flow_falls_with_load_and_reverses_past_supply(rig):
    vp = validation_plant(rig, variant="load-pressure", leakage_m3_per_s_Pa=0.0)
    p = vp.parameters
    Ps = rig.supply_pressure_Pa

    def pdot(PL: float, xv: float) -> float:
        return float(vp.rhs(np.array([1e-3, 0, PL, xv, 0, 0]), 0, p)[0][2])

    assert pdot(0.5 * Ps, 0.1) < pdot(0.0, 0.1)
    assert pdot(0.5 * Ps, 0.1) == pytest.approx(pdot(0.0, 0.1) * np.sqrt(0.5), rel=0.02)
    assert pdot(1.5 * Ps, 0.1) < 0  # flow back to supply
    x = ca.SX.sym("x", 6)
    J = ca.Function("J", [x], [ca.jacobian(vp.rhs(x, 0.0, p)[0], x)])
    assert np.all(np.isfinite(np.asarray(J(np.array([1e-3, 0, Ps, 0.0, 0, 0])))))


def test_cyclic_test_shows_hysteresis(rig, case1):
    spec = ValidationSpecimen(case1)
    x, f = spec.cyclic_test(0.8e-3, 1.8e-3, 5.0, cycles=2)
    mid = np.argmin(np.abs(x[: x.size // 4] - 1.3e-3))
    mid_down = x.size // 4 + np.argmin(np.abs(x[x.size // 4: x.size // 2] - 1.3e-3))
    # Loading above unloading (an energy loss): 2 (c v + k_m tau_m v) at speed v.
    v = 2 * (1.8e-3 - 0.8e-3) * 5.0
    loop = 2 * (spec.damping_N_s_per_m + spec.maxwell_stiffness_N_per_m
                * spec.maxwell_time_constant_s) * v
    assert f[mid] - f[mid_down] == pytest.approx(loop, rel=0.05)


def test_initial_state_and_names(rig):
    vp = validation_plant(rig, variant="load-pressure")
    x = vp.initial_state(np.array([1.0, 2.0, 3.0, 4.0]))
    np.testing.assert_array_equal(x, [1, 2, 3, 4, 0, 0])
    assert len(VALIDATION_PARAMETER_NAMES) == vp.parameters.size == 16


# --- the two-chamber plant (v2) ---------------------------------------------------------


def _value(plant, name):  # type: ignore[no-untyped-def]
    return float(plant.parameters[plant.parameter_names.index(name)])


def _reduced(rig, valve, supply_factor=1e3):  # type: ignore[no-untyped-def]
    """v2 with asymmetry, bias, tank pressure, friction and leakage off, a static specimen,
    equal chambers with mid-stroke at the test's centre, at supply_factor x P_s."""
    opts = TwoChamberOptions(chamber_A_volume_share=0.5, mid_stroke_position_m=1.3e-3,
                             tank_pressure_Pa=0.0, flow_gain_asymmetry=0.0, spool_null_bias=0.0,
                             breakaway_to_coulomb_ratio=1.0,
                             supply_pressure_Pa=supply_factor * rig.supply_pressure_Pa, valve=valve)
    return opts


@pytest.fixture(scope="module")
def v2(rig):
    return validation_plant(rig)


def test_v2_is_cached_and_keeps_the_load_pressure_variant(rig, v2):
    assert validation_plant(rig) is v2
    assert validation_plant(rig, options=TwoChamberOptions()) is v2
    assert v2.name == "validation_two_chamber" and v2.n_states == 7
    assert v2.parameter_names == TWO_CHAMBER_PARAMETER_NAMES
    assert v2.parameter_names[:8] == VALIDATION_PARAMETER_NAMES[:8]  # p[:8] is the design vector
    np.testing.assert_array_equal(v2.parameters[:8], rig.parameter_vector())
    lp = validation_plant(rig, variant="load-pressure")
    assert lp.name == "validation_load_pressure" and lp.parameter_names == VALIDATION_PARAMETER_NAMES
    with pytest.raises(ValueError, match="variant"):
        validation_plant(rig, variant="two chamber")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="two-chamber"):
        validation_plant(rig, variant="load-pressure", options=TwoChamberOptions())
    for bad, field in [({"chamber_A_volume_share": 1.0}, "chamber_A_volume_share"),
                       ({"spool_null_bias": float("nan")}, "spool_null_bias"),
                       ({"null_opening": 0.0}, "null_opening"),
                       ({"valve": "third-order"}, "valve"),
                       ({"supply_pressure_Pa": -1.0}, "supply_pressure_Pa")]:
        with pytest.raises(ValueError, match=f"TwoChamberOptions.{field}"):
            TwoChamberOptions(**bad)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="tank_pressure_Pa"):
        validation_plant(rig, options=TwoChamberOptions(tank_pressure_Pa=2 * rig.supply_pressure_Pa))


def test_v2_envelope_is_the_nearer_end_stop(rig, v2, case1):
    # Mid-stroke at -10 mm: the piston travels -35.4..+15.4 mm; the model has no end stops.
    mid = _value(v2, "mid_stroke_position_m")
    assert v2.divergence_bounds[0] == pytest.approx(0.5 * rig.actuator.stroke_m - abs(mid))
    assert v2.divergence_bounds[2] == v2.divergence_bounds[3] == 10 * rig.supply_pressure_Pa
    ctrl = BacksteppingController(case1, PAPER_GAINS)
    beyond = (v2.divergence_bounds[0] + 1e-4, 0.0, 0.0, 0.0)
    with pytest.raises(SimulationDiverged, match=r"diverged at t = 0 s \(position=0.0155"):
        simulate(rig, ctrl, paper_reference(rig), plant=v2,
                 options=SimulationOptions(duration_s=0.01, initial_state=beyond,
                                           check_feasibility=False))
    with pytest.raises(ValueError, match="outside the stroke"):
        validation_plant(rig, options=TwoChamberOptions(mid_stroke_position_m=-0.03))
    with pytest.raises(ValueError, match="more than the supply can hold"):
        v2.rest_state(-20e-3)  # the Case 1 polynomial far outside its range: -3.3e7 N


def test_v2_stiffness_matches_the_design_model_at_mid_stroke(rig, v2):
    # beta A^2 (1/V_A + 1/V_B) at mid-stroke = 4 beta A^2 / V_t, although the chambers differ.
    x = v2.rest_state(1.3e-3)
    x[0] = _value(v2, "mid_stroke_position_m")
    vol = two_chamber_flows(v2)(x=x, p=v2.parameters)
    va, vb = float(vol["volume_A"]), float(vol["volume_B"])
    assert va / (va + vb) == pytest.approx(0.45, rel=1e-12)
    A, Vt = rig.actuator.area_m2, rig.actuator.total_volume_m3
    assert A**2 * (1 / va + 1 / vb) == pytest.approx(4 * A**2 / Vt, rel=1e-12)
    # ... and off mid-stroke the volumes move with the piston.
    x[0] += 1e-3
    moved = two_chamber_flows(v2)(x=x, p=v2.parameters)
    assert float(moved["volume_A"]) - va == pytest.approx(A * 1e-3, rel=1e-9)
    assert float(moved["volume_B"]) - vb == pytest.approx(-A * 1e-3, rel=1e-9)


def test_v2_edge_flows_match_the_orifice_equation(rig, v2):
    # An independent numpy oracle of one edge at large openings and drops, where the
    # smoothing (null opening 3 %, laminar drop 0.2 MPa) is negligible.
    f = two_chamber_flows(v2)
    Ps, PT = rig.supply_pressure_Pa, _value(v2, "tank_pressure_Pa")
    bias, asym = _value(v2, "spool_null_bias"), _value(v2, "flow_gain_asymmetry")
    k = rig.valve.flow_gain_m3_per_s * np.sqrt(2 / Ps)
    x = v2.rest_state(1.3e-3)
    x[2], x[3], x[4] = 8e6, 5e6, 0.4
    out = f(x=x, p=v2.parameters)
    z = 0.4 + bias
    assert float(out["supply_to_A"]) == pytest.approx(k * (1 + asym / 2) * z * np.sqrt(Ps - 8e6), rel=2e-3)
    assert float(out["B_to_tank"]) == pytest.approx(k * (1 + asym / 2) * z * np.sqrt(5e6 - PT), rel=2e-3)
    # A closed edge passes the clearance leakage of a null opening d: ~ d^2 / (4 z).
    d = _value(v2, "null_opening")
    assert float(out["A_to_tank"]) == pytest.approx(k * (1 - asym / 2) * d**2 / (4 * z) * np.sqrt(8e6 - PT),
                                                    rel=2e-3)
    x[4] = -0.4
    out = f(x=x, p=v2.parameters)
    assert float(out["supply_to_B"]) == pytest.approx(k * (1 - asym / 2) * (0.4 - bias) * np.sqrt(Ps - 5e6),
                                                      rel=2e-3)
    assert float(out["A_to_B"]) == pytest.approx(rig.actuator.leakage_m3_per_s_Pa * 3e6, rel=1e-12)


def test_v2_reduces_to_the_design_model(rig, case1):
    """Closed loop, the paper's law (Case 1, paper gains and schedule), from rest at 0.8 V.

    With a first-order valve, what remains is the orifice at finite supply (each edge's flow
    is off linear by ~dP/(2 P_s'), ~5e-5 at 1,000 x P_s, times the 0.86 mm start-up error:
    ~5e-8 m) and the position-dependent volumes (stiffness off by (2 A dx/V_t)^2 < 6e-5
    within +-0.5 mm of mid-stroke). Tolerance 2e-7 m on x1 over the whole run (0.2 mV, 5 %
    of the 4 mV tracking error), and the orifice part must fall ~1/P_s. With the
    second-order valve the difference to the design model is the valve's (3e-5 m): v2 then
    matches the load-pressure plant reduced the same way (the same valve) to 2e-7 m.
    """
    spec = ValidationSpecimen(case1, 0.0, 0.0, 1e-3)
    ctrl = BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE)
    opts = SimulationOptions(duration_s=0.3, initial_state=paper_initial_state(rig))
    ref = paper_reference(rig)

    def x1(plant):  # type: ignore[no-untyped-def]
        return simulate(rig, ctrl, ref, plant=plant, options=opts).x[0]

    def v2(valve, factor=1e3):  # type: ignore[no-untyped-def]
        return validation_plant(rig, spec, leakage_m3_per_s_Pa=0.0, coulomb_friction_N=0.0,
                                options=_reduced(rig, valve, factor))

    model = x1(model_plant(rig, case1))
    first = np.max(np.abs(x1(v2("first-order")) - model))
    assert first < 2e-7
    coarse = np.max(np.abs(x1(v2("first-order", 1e2)) - model))
    assert coarse > 5 * first  # the orifice effect shrinks with 1/P_s
    lp = validation_plant(rig, spec, variant="load-pressure", leakage_m3_per_s_Pa=0.0,
                          coulomb_friction_N=0.0)
    p = lp.parameters.copy()
    p[VALIDATION_PARAMETER_NAMES.index("supply_pressure_Pa")] = 1e15
    lp_x1 = x1(dataclasses.replace(lp, parameters=p))
    second = x1(v2("second-order"))
    assert np.max(np.abs(second - lp_x1)) < 2e-7
    valve_effect = np.max(np.abs(lp_x1 - model))
    assert valve_effect > 50 * 2e-7  # the comparison above can tell the valves apart
    assert np.max(np.abs(second - model)) == pytest.approx(valve_effect, rel=0.02)


@pytest.mark.parametrize("bias, leakage", [(None, None), (0.01, 2e-12), (-0.005, 0.0)])
def test_v2_rest_state_is_an_equilibrium_at_any_position(rig, case1, bias, leakage):
    """At rest (with the command that holds the spool there) every state rate vanishes,
    the chamber pressures hold the specimen, and each chamber's valve flow is its leakage."""
    opts = TwoChamberOptions() if bias is None else TwoChamberOptions(spool_null_bias=bias)
    spring = LinearSpecimen(valid_range_m=(-0.05, 0.05), coefficients_N=(100.0, 5.0e4))
    mid, half = opts.mid_stroke_position_m, 0.5 * rig.actuator.stroke_m
    cases = [(ValidationSpecimen(case1), np.linspace(*case1.valid_range_m, 5)),
             (ValidationSpecimen(spring), np.linspace(mid - 0.98 * half, mid + 0.98 * half, 7))]
    for spec, positions in cases:
        plant = validation_plant(rig, spec, leakage_m3_per_s_Pa=leakage, options=opts)
        f = two_chamber_flows(plant)
        A, Kq = rig.actuator.area_m2, rig.valve.flow_gain_m3_per_s
        beta, Vt = rig.fluid.bulk_modulus_Pa, rig.actuator.total_volume_m3
        CL = _value(plant, "leakage_m3_per_s_Pa")
        b = _value(plant, "spool_null_bias")
        for x1 in positions:
            x = plant.rest_state(x1)
            u = x[4] / rig.valve.amplifier_gain_per_V
            xdot = np.asarray(plant.rhs(x, u, plant.parameters)[0]).ravel()
            force = float(spec.backbone.evaluate(np.array([x1]))[0][0])
            assert x[0] == x1 and x[1] == 0.0
            assert A * (x[2] - x[3]) == pytest.approx(force, rel=1e-9, abs=1e-9)
            # Rates against their scales: full-opening pressure rate, full-pressure acceleration.
            assert np.all(np.abs(xdot[2:4]) < 1e-9 * 4 * beta * Kq / Vt)
            assert abs(xdot[1]) < 1e-9 * A * rig.supply_pressure_Pa / rig.actuator.mass_kg
            assert np.all(xdot[[0, 4, 6]] == 0.0)
            assert abs(xdot[5]) < 1e-12 * (2 * np.pi * rig.valve.true_natural_frequency_Hz) ** 2
            q = {k: float(v) for k, v in f(x=x, p=plant.parameters).items()}
            assert q["supply_to_A"] - q["A_to_tank"] == pytest.approx(CL * (x[2] - x[3]), abs=1e-12 * Kq)
            assert q["supply_to_B"] - q["B_to_tank"] == pytest.approx(-CL * (x[2] - x[3]), abs=1e-12 * Kq)
            # Holding a load, the spool opens towards the loaded chamber to make up what that
            # chamber loses through its null clearance and across the piston.
            if abs(x[2] - x[3]) > 2e6:
                assert (x[4] + b) * (x[2] - x[3]) > 0
            if b != 0.0:
                naive = x.copy()
                naive[4] = 0.0  # a centred spool is not at rest with a null bias
                assert np.max(np.abs(np.asarray(plant.rhs(naive, 0.0, plant.parameters)[0])[2:4])) \
                    > 1e3 * 1e-9 * 4 * beta * Kq / Vt


def test_v2_oil_mass_balance_over_a_run(rig, v2, case1):
    """Each chamber's oil, V e^(P/beta) (density at constant bulk modulus), changes by the
    integral of its valve flow less the leakage, weighted by e^(P/beta), along a closed-loop
    run (the applied commands replayed through cvodes with the balance as quadratures).

    Tolerance 1e-7 of the oil a 1 mm stroke moves (cvodes at 1e-11 on scaled states). The
    same balance with the volumes taken fixed (V_t/2, what the design model assumes) misses
    by the swept volume, >1e4 x the tolerance: the check sees a wrong volume or flow.
    """
    ctrl = BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE)
    res = simulate(rig, ctrl, paper_reference(rig), plant=v2,
                   options=SimulationOptions(duration_s=0.12, initial_state=paper_initial_state(rig)))
    n = v2.n_states
    xs, u, p = ca.SX.sym("xs", n), ca.SX.sym("u"), ca.SX.sym("p", v2.parameters.size)
    scale = ca.DM(v2.state_scale)
    x = xs * scale
    q = two_chamber_flows(v2)(x=x, p=p)
    beta = p[v2.parameter_names.index("bulk_modulus_Pa")]
    unit = rig.actuator.area_m2 * 1e-3  # the oil of a 1 mm stroke
    quad = ca.vertcat(ca.exp(x[2] / beta) * (q["supply_to_A"] - q["A_to_tank"] - q["A_to_B"]),
                      ca.exp(x[3] / beta) * (q["supply_to_B"] - q["B_to_tank"] + q["A_to_B"])) / unit
    dae = {"x": xs, "u": u, "p": p, "ode": v2.rhs(x, u, p)[0] / scale, "quad": quad}
    T = 1 / rig.limits.sample_rate_Hz
    integ = ca.integrator("balance", "cvodes", dae, 0.0, T,
                          {"abstol": 1e-11, "reltol": 1e-11, "quad_err_con": True})
    xk, total = res.x[:, 0] / v2.state_scale, np.zeros(2)
    start = xk * v2.state_scale
    replay = np.zeros(res.t.size)
    for k in range(res.t.size):
        out = integ(x0=xk, u=res.u_applied[k], p=v2.parameters)
        xk = np.asarray(out["xf"]).ravel()
        total += np.asarray(out["qf"]).ravel()
        replay[k] = xk[0] * v2.state_scale[0]
    end = xk * v2.state_scale
    # The open-loop replay stays on the RK4 run it replays (7.5e-10 m measured).
    assert np.max(np.abs(replay[:-1] - res.x[0, 1:])) < 1e-8

    def oil(state, fixed=False):  # type: ignore[no-untyped-def]
        vol = two_chamber_flows(v2)(x=state, p=v2.parameters)
        va, vb = (0.5 * rig.actuator.total_volume_m3,) * 2 if fixed else \
            (float(vol["volume_A"]), float(vol["volume_B"]))
        beta_e = rig.fluid.bulk_modulus_Pa
        return np.array([va * np.exp(state[2] / beta_e), vb * np.exp(state[3] / beta_e)]) / unit

    stored = oil(end) - oil(start)
    assert np.max(np.abs(stored)) > 0.1  # the run moved oil (> 0.1 mm of stroke)
    np.testing.assert_allclose(total, stored, rtol=0, atol=1e-7)
    wrong = oil(end, fixed=True) - oil(start, fixed=True)
    assert np.max(np.abs(total - wrong)) > 1e4 * 1e-7


def test_v2_derivatives_are_finite_at_the_critical_points_and_along_a_run(rig, v2, case1):
    """The square roots at zero drop (P_A = P_s, P_B = P_T, ...), the closed edges (x_v at
    the hydraulic null), zero velocity (friction) and zero spool velocity: the Jacobian of
    rhs is finite, equals central differences there (the smoothing is what it says), and
    the Hessian of the rates is finite too."""
    Ps, PT = rig.supply_pressure_Pa, _value(v2, "tank_pressure_Pa")
    b = _value(v2, "spool_null_bias")
    xs, us = ca.SX.sym("x", v2.n_states), ca.SX.sym("u")
    xu = ca.vertcat(xs, us)
    rates = v2.rhs(xs, us, v2.parameters)[0]
    J = ca.Function("J", [xu], [ca.jacobian(rates, xu)])
    H = ca.Function("H", [xu], [ca.hessian(ca.sum1(rates / ca.DM(v2.state_scale)), xu)[0]])
    base = v2.rest_state(1.3e-3)
    points = []
    for PA, PB in [(Ps, PT), (PT, Ps), (Ps, Ps), (PT, PT), (0.5 * Ps, 0.5 * Ps)]:
        for xv in (0.0, -b, 0.3, -0.3):
            x = base.copy()
            x[[2, 3, 4]] = PA, PB, xv
            points.append(np.r_[x, 0.0])
    scale = np.r_[v2.state_scale, 1.0]
    for pt in points:
        Jn = np.asarray(J(pt))
        assert np.isfinite(Jn).all() and np.isfinite(np.asarray(H(pt))).all(), pt
        for j in (2, 3, 4, 1):  # pressures, spool, velocity: the smoothed inputs
            h = 1e-5 * scale[j]
            e = np.zeros_like(pt)
            e[j] = h
            fd = (np.asarray(v2.rhs(pt[:-1] + e[:-1], 0.0, v2.parameters)[0])
                  - np.asarray(v2.rhs(pt[:-1] - e[:-1], 0.0, v2.parameters)[0])).ravel() / (2 * h)
            np.testing.assert_allclose(Jn[:, j], fd, rtol=1e-4, atol=1e-6 * np.abs(Jn[:, j]).max())
    ctrl = BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE)
    res = simulate(rig, ctrl, paper_reference(rig), plant=v2,
                   options=SimulationOptions(duration_s=0.1, noise=True, quantise=True,
                                             initial_state=paper_initial_state(rig)))
    along = np.asarray(J.map(res.t.size)(np.vstack([res.x, res.u_applied])))
    assert np.isfinite(along).all()


def test_v2_pressure_difference_comes_from_two_transducers(rig, v2, case1):
    """ΔP's noise is the difference of two independent transducer noises (variance the sum),
    and each chamber reading is rounded to its own ADC step before the difference."""
    ctrl = BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE)
    ref, x0 = paper_reference(rig), paper_initial_state(rig)
    noise = v2.sensor_noise.copy()
    noise[1:3] = 2.0e4, 5.0e4  # different transducers, so that the sum can be told apart
    plant = dataclasses.replace(v2, sensor_noise=noise)
    o = SimulationOptions(duration_s=0.5, noise=True, quantise=False, seed=3, initial_state=x0)
    res = simulate(rig, ctrl, ref, plant=plant, options=o)
    e = res.measured[1] - (res.x[2] - res.x[3])
    draws = np.random.default_rng(3).standard_normal((5, res.t.size))  # the simulator's draws
    np.testing.assert_allclose(e, noise[1] * draws[1] - noise[2] * draws[2], rtol=0, atol=1e-6)
    # Variance: 2.9e9 Pa^2 = 2e4^2 + 5e4^2; its estimate from 2,500 samples has a 2.8 %
    # standard error, so 10 % is 3.5 sigma (and either transducer alone is off by > 14 %).
    assert np.var(e) == pytest.approx(noise[1] ** 2 + noise[2] ** 2, rel=0.10)
    assert np.std(res.measured[0] - res.x[0]) == pytest.approx(noise[0], rel=0.10)
    q = v2.sensor_quantum
    assert q[1] == q[2] == pytest.approx(rig.supply_pressure_Pa * rig.sensors.adc_step_V / 10)
    res_q = simulate(rig, ctrl, ref, plant=v2, options=dataclasses.replace(o, noise=False, quantise=True))
    PA, PB = res_q.x[2], res_q.x[3]
    per_transducer = q[1] * np.floor(PA / q[1] + 0.5) - q[2] * np.floor(PB / q[2] + 0.5)
    np.testing.assert_allclose(res_q.measured[1], per_transducer, rtol=0, atol=1e-6)
    # ... which is not the rounding of the difference itself on a good share of samples.
    of_difference = q[1] * np.floor((PA - PB) / q[1] + 0.5)
    assert np.mean(np.abs(res_q.measured[1] - of_difference) > 0.5 * q[1]) > 0.2


# --- the specimen set, frame compliance, load cell, extensometer, fracture (issue 18/19) ---



@pytest.fixture(scope="module")
def specimens(rig):  # type: ignore[no-untyped-def]
    return specimen_set(rig)


def _train(plant, x):  # type: ignore[no-untyped-def]
    out = plant.load_train(x, plant.parameters)
    return {n: float(out[i]) for i, n in enumerate(plant.load_train.name_out())}


def test_extras_off_are_the_plant_as_before(rig, v2, case1):
    # Every new effect is off by default: the same structure (7 states, 5 raw sensors,
    # 4 measured) and the same rates as the specimen's own force law gives.
    assert v2.n_states == 7 and v2.n_sensors == 5 and v2.n_measured == 4
    assert v2.parameter_names[-4:] == ("frame_stiffness_N_per_m", "load_cell_natural_frequency_Hz",
                                       "load_cell_damping_ratio", "extensometer_gauge_length_m")
    x = v2.rest_state(1.3e-3)
    train = _train(v2, x)
    assert train["force"] == float(case1.evaluate(np.array([1.3e-3]))[0][0])
    assert train["deformation"] == 1.3e-3
    with pytest.raises(ValueError, match="TwoChamberOptions.frame_stiffness_N_per_m"):
        TwoChamberOptions(frame_stiffness_N_per_m=0.0)
    with pytest.raises(ValueError, match="TwoChamberOptions.extensometer"):
        TwoChamberOptions(extensometer=1)  # type: ignore[arg-type]
    no_ext = dataclasses.replace(rig, sensors=dataclasses.replace(
        rig.sensors, extensometer_gauge_length_m=None, extensometer_range_m_per_m=None))
    with pytest.raises(ValueError, match="has no extensometer"):
        validation_plant(no_ext, options=TwoChamberOptions(extensometer=True))


def test_each_specimen_force_law(rig, specimens):
    """The truth's static force against each design model and the stated stiffnesses."""
    pad, c1, al, steel = (specimens[n] for n in ("elastomer_pad", "paper_case1", "aluminium_coupon",
                                                 "steel_bar"))
    # The pad: 0.50 MN/m at small strain, progressive (+48 % tangent stiffness at 11 mm).
    _, k_small, _ = pad.design.evaluate(np.array([0.0]))
    _, k_11, _ = pad.design.evaluate(np.array([11e-3]))
    assert k_small[0] == pytest.approx(0.496e6, rel=5e-3)
    assert k_11[0] / k_small[0] == pytest.approx(1.44, rel=0.02)
    # Case 1 is the paper's Eq. 2 (226.7 N at 1.3 mm, as in backstep.specimen).
    assert float(c1.design.evaluate(np.array([1.3e-3]))[0][0]) == pytest.approx(226.7, abs=0.05)
    # Aluminium: E A / L of the two sections in series, by hand.
    E = 68.9e9
    k_al = 1 / (0.032 / (E * np.pi * 6.25e-3**2 / 4) + 0.040 / (E * np.pi * 12e-3**2 / 4))
    assert al.stiffness_N_per_m == pytest.approx(k_al, rel=1e-12)
    assert al.stiffness_N_per_m == pytest.approx(49.3e6, rel=1e-3)
    # The steel bar: 200 GPa x 113 mm^2 / 75 mm.
    assert steel.stiffness_N_per_m == pytest.approx(200e9 * np.pi * 0.006**2 / 0.075, rel=1e-12)
    # On a rigid frame the plant's load train carries the truth's static force.
    for e in (pad, c1, al):
        plant = validation_plant(rig, e.truth)
        for d in np.linspace(*e.range_m, 4)[1:]:
            x = plant.rest_state(d)
            assert _train(plant, x)["force"] == pytest.approx(
                float(e.design.evaluate(np.array([d]))[0][0]), rel=1e-12)
    # The steel bar beyond its clearance follows the fitted (loaded) branch, but for the
    # smoothing's tail k e^2 / 4 (1 / (d - h) - 1 / (d + h)) (0.19 N at 3 um, 1e-3 N at 22 um).
    plant = validation_plant(rig, steel.truth)
    k, h, e = steel.stiffness_N_per_m, 0.5 * steel.truth.clearance_m, steel.truth.clearance_smoothing_m
    for d in (3e-6, 10e-6, 22e-6):
        f_true = _train(plant, plant.rest_state(d))["force"]
        tail = k * e**2 / 4 * (1 / (d - h) - 1 / (d + h))
        fitted = float(steel.design.evaluate(np.array([d]))[0][0])
        assert f_true - fitted == pytest.approx(tail, rel=5e-3)  # next term: (e / (d - h))^2


def test_backlash_is_a_smoothed_dead_zone(rig, specimens):
    steel = specimens["steel_bar"].truth
    k = steel.backbone.coefficients_N[1]
    h, e = 0.5 * steel.clearance_m, steel.clearance_smoothing_m
    d = ca.SX.sym("d")
    f = steel.intact_force_expr(d)
    F = ca.Function("F", [d], [f, ca.jacobian(f, d), ca.hessian(f, d)[0]])
    # Inside the clearance the bar carries (almost) nothing; outside it, k (|d| - h).
    assert abs(float(F(0.0)[0])) < 1e-12
    assert abs(float(F(0.5 * h)[0])) < k * e**2 / h  # the smoothing's tail, e^2 / (4 h) per side
    for dd in (3 * h, -3 * h, 20e-6):
        assert float(F(dd)[0]) == pytest.approx(k * (dd - np.sign(dd) * h), rel=1e-3)
    # Smooth: the stiffness rises from 0 to k over a few smoothing widths, with finite
    # curvature (k / e at most) everywhere, and AD agrees with central differences.
    grid = np.linspace(-4 * h, 4 * h, 801)
    vals = np.array([[float(v) for v in F(g)] for g in grid])
    assert np.all(np.isfinite(vals))
    assert np.all(np.diff(vals[:, 0]) > 0) or np.all(np.diff(vals[:, 0]) >= -1e-18)
    assert vals[:, 1].min() >= 0 and vals[:, 1].max() <= k * (1 + 1e-12)
    assert np.max(np.abs(vals[:, 2])) <= k / e
    step = 1e-10
    for g in (h, -h, 0.0, 1.05 * h):
        fd = (float(F(g + step)[0]) - float(F(g - step)[0])) / (2 * step)
        assert float(F(g)[1]) == pytest.approx(fd, rel=1e-5, abs=1e-6 * k)


def test_frame_compliance_static_equilibrium(rig, specimens):
    """With k_f in series: k_f (x1 - d) = F_s(d) at rest, the springs in series for a
    linear specimen, every rate zero at the rest state, the strain from d."""
    kf = rig.actuator.frame_stiffness_N_per_m
    opts = rig_options(rig)
    al = specimens["aluminium_coupon"]
    plant = validation_plant(rig, al.truth, options=opts)
    assert plant.n_measured == 5 and plant.sensor_names[-1] == "strain"
    k = al.stiffness_N_per_m
    series = k * kf / (k + kf)
    for x1 in (-60e-6, 20e-6, 120e-6):
        x = plant.rest_state(x1)
        t = _train(plant, x)
        assert t["force"] == pytest.approx(series * x1, rel=1e-9)
        assert t["deformation"] == pytest.approx(x1 * kf / (k + kf), rel=1e-9)
        assert abs(t["junction_residual"]) < 1e-9 * abs(t["force"])
        u = x[plant.state_names.index("spool")] / rig.valve.amplifier_gain_per_V
        xdot, y, _ = (np.asarray(v).ravel() for v in plant.rhs(x, u, plant.parameters))
        assert np.max(np.abs(xdot / plant.state_scale)) < 1e-6
        assert y[3] == pytest.approx(t["force"], rel=1e-12)  # the load cell at rest reads F
        strain = al.truth.gauge_deformation_share * t["deformation"] / rig.sensors.extensometer_gauge_length_m
        assert y[4] == pytest.approx(strain, rel=1e-12)
    # A nonlinear specimen (the pad): the Newton junction converges (residual < 1e-9 of F).
    pad = specimens["elastomer_pad"]
    plant = validation_plant(rig, pad.truth, options=opts)
    for x1 in (2e-3, 8e-3, 12e-3):
        t = _train(plant, plant.rest_state(x1))
        assert abs(t["junction_residual"]) < 1e-9 * t["force"]
        assert t["force"] == pytest.approx(float(pad.design.evaluate(np.array([t["deformation"]]))[0][0]),
                                           rel=1e-9)
        assert x1 - t["deformation"] == pytest.approx(t["force"] / kf, rel=1e-9)
    # The noise and ADC step of the extensometer are the rig's.
    assert plant.sensor_noise[-1] == rig.sensors.strain_noise_m_per_m
    assert plant.sensor_quantum[-1] == rig.sensors.strain_quantum_m_per_m
    # The coupon's gauge model: strain = d_g / L_g with the rest of the coupon in the frame.
    gauge, kf_eff = al.gauge_model(kf)
    s = al.truth.gauge_deformation_share
    F = 1000.0
    d = F / k
    assert float(gauge.evaluate(np.array([s * d]))[0][0]) == pytest.approx(F, rel=1e-12)
    assert s * d + F / kf_eff == pytest.approx(d + F / kf, rel=1e-12)


def test_load_cell_dynamics_lag_the_force(rig, specimens):
    """The load cell reading is a 2 kHz, 0.7-damped low-pass of the load-train force."""
    plant = validation_plant(rig, specimens["paper_case1"].truth, options=rig_options(rig))
    names = plant.state_names
    x = ca.SX.sym("x", plant.n_states)
    jac = ca.Function("J", [x], [ca.jacobian(plant.rhs(x, 0.0, plant.parameters)[0], x)])
    J = np.asarray(jac(plant.rest_state(1.3e-3)))
    i, j = names.index("load_cell_force"), names.index("load_cell_rate")
    block = J[np.ix_([i, j], [i, j])]
    wn = 2 * np.pi * 2000.0
    np.testing.assert_allclose(block, [[0, 1], [-wn**2, -2 * 0.7 * wn]], rtol=1e-12)


def _run(rig, plant, duration=0.2):  # type: ignore[no-untyped-def]
    ctrl = BacksteppingController(LinearSpecimen(valid_range_m=(0.8e-3, 1.8e-3),
                                                 coefficients_N=(-640.0, 8.0e5)),
                                  PAPER_GAINS, PAPER_SCHEDULE)
    ref = SineReference(30.0, 0.8e-3, 1.8e-3)
    return simulate(rig, ctrl, ref, plant=plant,
                    options=SimulationOptions(duration_s=duration, check_feasibility=False))


def test_breaking_specimen_fractures_at_its_force(rig, specimens):
    """Up to the fracture force the run is the intact specimen's sample for sample; then
    the damage runs to 1 within a millisecond and the force falls to the residual friction."""
    whole = validation_plant(rig, specimens["paper_case1"].truth)
    broken = validation_plant(rig, specimens["breaking_case1"].truth)
    assert broken.state_names[-2:] == ("damage", "fatigue")
    a, b = _run(rig, whole), _run(rig, broken)
    force = np.asarray(whole.rhs.map(a.t.size)(a.x, 0.0, whole.parameters)[1])[3]
    first = int(np.argmax(force >= 780.0))
    assert 0 < first < a.t.size - 100
    np.testing.assert_array_equal(b.x[:7, : first + 1], a.x[:, : first + 1])
    D = b.x[broken.state_names.index("damage")]
    assert D[first] == 0.0 and D[first + 10] > 0.999  # 2 ms after the crossing
    assert np.all(np.diff(D) >= 0)  # a crack does not heal
    f_b = np.asarray(broken.rhs.map(b.t.size)(b.x, 0.0, broken.parameters)[1])[3]
    assert np.max(np.abs(f_b[first + 20:])) <= 5.0 + 1e-6 * 800  # the residual friction


def test_breaking_specimen_counts_its_fatigue_cycles(rig, specimens):
    """The fatigue state is Miner's count of the intact force's path: sum |dF| / (2 R N)."""
    R, N = 700.0, 4.0
    entry = breaking_case1(rig, fracture_force_N=None, fracture_cycles=N, fracture_force_range_N=R)
    plant = validation_plant(rig, entry.truth)
    res = _run(rig, plant, duration=0.3)
    train = plant.load_train.map(res.t.size)(res.x, plant.parameters)
    intact = np.asarray(train[3]).ravel()
    fat = res.x[plant.state_names.index("fatigue")]
    D = res.x[plant.state_names.index("damage")]
    k = int(np.argmax(fat >= 1.0))
    assert k > 0 and D[k - 1] < 1e-9 and D[-1] > 0.999
    count = np.cumsum(np.r_[0.0, np.abs(np.diff(intact))]) / (2 * R * N)
    # RK4 substeps vs the sampled path: agreement to 1 % of a cycle's count.
    assert np.max(np.abs(fat[:k] - count[:k])) < 0.01 / N
    # About N cycles of 30 Hz at the 700 N range the paper's sine imposes (+- one cycle).
    assert abs(res.t[k] * 30.0 - N * R / np.ptp(intact[: k])) < 1.0


def test_extensometer_reaches_the_simulator_as_y4(rig, specimens):
    """A plant with the extensometer gives 5 measured entries; a 4-entry controller runs on
    it unchanged, and y[4] is the strain with the rig's noise and 16-bit ADC step."""
    al = specimens["aluminium_coupon"]
    plant = validation_plant(rig, al.truth, options=rig_options(rig))
    ctrl = BacksteppingController(LinearSpecimen(valid_range_m=(-1e-4, 1e-4), coefficients_N=(0.0, 2.5e7)),
                                  integral=True, estimator="spool")
    ref = SineReference(10.0, -20e-6, 20e-6)
    o = SimulationOptions(duration_s=0.05, noise=True, quantise=False, seed=4, check_feasibility=False,
                          initial_state=(0.0, 0.0, 0.0, 0.0))
    res = simulate(rig, ctrl, ref, plant=plant, options=o)
    assert res.measured.shape == (5, res.t.size)
    strain = np.asarray(plant.rhs.map(res.t.size)(res.x, 0.0, plant.parameters)[1])[4]
    e = res.measured[4] - strain
    draws = np.random.default_rng(4).standard_normal((plant.n_sensors, res.t.size))
    np.testing.assert_allclose(e, rig.sensors.strain_noise_m_per_m * draws[5], rtol=0, atol=1e-15)
    res_q = simulate(rig, ctrl, ref, plant=plant, options=dataclasses.replace(o, noise=False, quantise=True))
    q = rig.sensors.strain_quantum_m_per_m
    np.testing.assert_allclose(res_q.measured[4] / q, np.round(res_q.measured[4] / q), atol=1e-6)
    # The same controller on the plant without the extensometer: the same first 4 entries.
    plain = validation_plant(rig, al.truth, options=rig_options(rig, extensometer=False))
    res_p = simulate(rig, ctrl, ref, plant=plain, options=o)
    np.testing.assert_array_equal(res_p.x, res.x)
    np.testing.assert_array_equal(res_p.measured, res.measured[:4])


def test_breaking_specimen_in_force_control_runs_away(rig):
    """The PIDF force loop at 100-800 N on the breaking Case 1: after the fracture the load
    cell reads the residual friction, the loop drives the piston away (what a failure
    detector must stop, issue 19) and the run leaves the envelope at an end stop."""
    entry = breaking_case1(rig)
    plant = validation_plant(rig, entry.truth)
    ctrl = tune_pidf(rig, entry.design, 450.0).controller
    ref = SineReference(30.0, 100.0, 800.0)
    x0 = (entry.deformation_at(450.0), 0.0, 450.0 / rig.actuator.area_m2, 0.0)
    with pytest.raises(SimulationDiverged, match="position") as info:
        simulate(rig, ctrl, ref, plant=plant, options=SimulationOptions(duration_s=1.0, initial_state=x0))
    t_stop = float(str(info.value).split("t = ")[1].split(" s")[0])
    res = simulate(rig, ctrl, ref, plant=plant, options=SimulationOptions(duration_s=0.9 * t_stop,
                                                                           initial_state=x0))
    D = res.x[plant.state_names.index("damage")]
    k = int(np.argmax(D > 0.5))
    assert 0 < k and D[-1] > 0.999
    force = np.asarray(plant.load_train.map(res.t.size)(res.x, plant.parameters)[0]).ravel()
    assert np.max(force[:k]) == pytest.approx(780.0, abs=15.0)  # broke at its force
    assert np.max(np.abs(force[k + 20:])) <= 5.0 + 1e-3  # then only the residual friction
    assert res.x[0, -1] - res.x[0, k] > 3e-3  # the piston ran away (mm within a fraction of a s)


def test_frame_compliance_agrees_with_rigid_and_with_the_design_model(rig, specimens):
    """A very stiff frame is the rigid plant in closed loop; the truth's junction and the
    design model's ``+frame`` compliance (its own Newton steps) give the same static force."""
    c1 = specimens["paper_case1"]
    ctrl = BacksteppingController(c1.design, PAPER_GAINS, PAPER_SCHEDULE)
    opts = SimulationOptions(duration_s=0.1, initial_state=paper_initial_state(rig))
    rigid = simulate(rig, ctrl, paper_reference(rig), plant=validation_plant(rig, c1.truth), options=opts)
    stiff = simulate(rig, ctrl, paper_reference(rig), options=opts,
                     plant=validation_plant(rig, c1.truth, options=TwoChamberOptions(
                         frame_stiffness_N_per_m=1e14)))
    # x1 - d = F / k_f = 1e-11 m here; the runs differ by that order, not by the 4 mV error.
    assert np.max(np.abs(stiff.x[0] - rigid.x[0])) < 1e-9
    pad = specimens["elastomer_pad"]
    kf = rig.actuator.frame_stiffness_N_per_m
    truth = validation_plant(rig, pad.truth, options=TwoChamberOptions(frame_stiffness_N_per_m=kf))
    design = design_plant(rig, pad.design, DesignModel(frame=True))
    for x1 in (1e-3, 5e-3, 11e-3):
        f_truth = _train(truth, truth.rest_state(x1))["force"]
        y = np.asarray(design.rhs(np.array([x1, 0.0, 0.0, 0.0]), 0.0, design.parameters)[1]).ravel()
        assert y[3] == pytest.approx(f_truth, rel=1e-9)
