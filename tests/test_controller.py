"""The controller object: sizes and names from the structure, validation, the spool
estimate, the Kalman filter, integral action with anti-windup, the delay FIFO, the
full-state step."""

from __future__ import annotations

import dataclasses

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
import scipy.signal

from backstep.controller import (
    DEFAULT_C0,
    MEASUREMENT_NAMES,
    PAPER_GAINS,
    Y_FORCE,
    Y_POSITION,
    BacksteppingController,
    KalmanOptions,
    PIDController,
    Schedule,
    kalman_filter,
    kalman_model,
)
from backstep.models import DesignModel, design_plant
from backstep.paper import paper_initial_state, paper_reference
from backstep.simulation import SimulationDiverged, SimulationOptions, simulate
from backstep.validation import ValidationSpecimen, validation_plant

RICHEST = DesignModel.parse("orifice+leakage+friction")
#: Typical magnitudes of the Kalman filter's states (x1 m, x2 m/s, x3 Pa, x4, dQ m^3/s).
KALMAN_SCALE = np.array([1e-3, 0.1, 1e6, 0.1, 1e-6])


def test_sizes_and_names_come_from_the_structure(rig, case1):
    c = BacksteppingController(case1, integral=True, estimator="spool", delay_samples=2,
                               model=DesignModel.parse("orifice+friction"))
    st = c.structure
    assert c.gains == (DEFAULT_C0, *PAPER_GAINS) and st.gain_names[0] == "C0"
    assert st.state_names == ("x1_hat", "x2_hat", "P_prev", "F_prev", "x4_hat", "xi",
                              "u_hist1", "u_hist2", "u_applied")
    assert st.parameter_names[-2:] == ("supply_pressure_Pa", "coulomb_friction_N")
    assert c.law.n == 5
    # The step is built from the structure (its sizes are the structure's) and only once:
    # the same Function for an equal structure, whatever the gains.
    step = st.step_function(rig)
    assert step.name_in() == ["xc", "y", "v_true", "yr", "rho", "C", "p"]
    assert step.size1_in("xc") == len(st.state_names) == step.size1_out("xc_next")
    assert step.size1_in("C") == st.n_gains and step.size1_in("rho") == st.n_gains
    assert step.size1_in("p") == len(st.parameter_names)
    assert c.with_gains((2.0,) * 5).structure.step_function(rig) is step
    assert c.schedule.rho0 == (1.0,) * 5  # an inactive schedule follows the gain count
    assert c.with_gains((1.0,) * 5).structure == st  # re-tuning does not rebuild anything
    assert hash(st) == hash(dataclasses.replace(c, gains=(2.0,) * 5).structure)


@pytest.mark.parametrize(("kwargs", "match"), [
    ({"gains": (1.0, 2.0)}, "gains: expected 4 positive numbers C1, C2, C3, C4"),
    ({"gains": (1.0,) * 4, "integral": True}, "expected 5 positive numbers C0"),
    ({"schedule": Schedule((0.2, 0.5), 0.01)}, "schedule.rho0: expected 4 entries"),
    ({"estimator": "luenberger"}, "estimator: expected one of"),
    ({"delay_samples": 3}, "delay_samples must be an integer 0..2"),
    ({"spool_gain": 2.0}, "spool_gain must be in"),
    ({"observer_bandwidth_Hz": -1.0}, "observer_bandwidth_Hz"),
])
def test_bad_values_name_the_field(case1, kwargs, match):
    with pytest.raises(ValueError, match=match):
        BacksteppingController(case1, **kwargs)


def test_bad_types_are_type_errors(case1):
    with pytest.raises(TypeError, match="specimen: expected a SpecimenModel"):
        BacksteppingController("case1")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="integral: expected True or False"):
        BacksteppingController(case1, integral=1)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="PIDController.kp_V_per_m"):
        PIDController(kp_V_per_m=-1.0)


def test_a_uniform_schedule_resizes_a_mixed_one_does_not():
    assert Schedule((0.3,) * 4, 0.02).resized(5).rho0 == (0.3,) * 5
    with pytest.raises(ValueError, match="5 gains"):
        Schedule((0.3, 0.4, 0.3, 0.3), 0.02).resized(5)
    assert Schedule((0.3,) * 4, 0.02).describe().startswith("rho0 0.3 -> 1 over 20 ms")


def test_the_spool_estimate_removes_most_of_the_lvdt_noise(rig, case1):
    opts = SimulationOptions(duration_s=0.3, noise=True, initial_state=paper_initial_state(rig))
    ref = paper_reference(rig)
    res = simulate(rig, BacksteppingController(case1, estimator="spool"), ref, options=opts)
    names = BacksteppingController(case1, estimator="spool").structure.state_names
    assert res.controller_state is not None
    late = np.nonzero(res.t > 0.05)[0][:-1]
    # The controller state before sample k+1 holds the estimate made at sample k.
    est = res.controller_state[names.index("x4_hat"), late + 1]
    raw = res.measured[2, late]  # type: ignore[index]
    true = res.x[3, late]
    # Gain 0.02: the LVDT noise passes with sqrt(0.02/1.98) = 0.1 of its size.
    assert np.std(est - true) < 0.2 * np.std(raw - true)


def test_integral_action_removes_a_static_offset(rig, case1):
    # A constant error in the valve (a null bias of 0.1 % of full opening, as a command
    # offset): without integral action it leaves an offset, with it the offset goes.
    ref = paper_reference(rig)
    x0 = paper_initial_state(rig)
    n = 2500
    bias = np.full(n, 0.001 / rig.valve.amplifier_gain_per_V)
    offsets = {}
    for integral in (False, True):
        ctrl = BacksteppingController(case1, integral=integral)
        res = simulate(rig, ctrl, ref, options=SimulationOptions(duration_s=0.5, initial_state=x0),
                       input_offset=bias)
        offsets[integral] = abs(res.metrics.static_offset_V)
    assert offsets[False] > 0.005 and offsets[True] < 0.05 * offsets[False]


def test_anti_windup_holds_the_integral_while_saturated(rig, case1):
    tight = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, u_max_V=0.6))
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=0.3, initial_state=(0.5e-3, 0.0, 0.0, 0.0),
                             check_feasibility=False)
    runs = {}
    for aw in (True, False):
        ctrl = BacksteppingController(case1, integral=True, anti_windup=aw, gains=(1000.0,) * 5)
        res = simulate(tight, ctrl, ref, options=opts)
        xi = res.controller_state[ctrl.structure.state_names.index("xi")]  # type: ignore[index]
        runs[aw] = (res, xi)
    res, xi = runs[True]
    saturated = np.nonzero(np.abs(res.u_cmd[:-1]) > 0.6)[0]
    held = saturated[xi[saturated + 1] == xi[saturated]]
    assert saturated.size > 10 and held.size > 0.5 * saturated.size
    free = runs[False]
    free_sat = np.nonzero(np.abs(free[0].u_cmd[:-1]) > 0.6)[0]
    assert np.all(free[1][free_sat + 1] != free[1][free_sat])  # without it xi integrates on
    assert np.max(np.abs(free[1])) > 1.5 * np.max(np.abs(xi))


@pytest.mark.parametrize("d", [1, 2])
def test_the_delay_fifo_applies_the_command_d_samples_late(rig, case1, d):
    ref = paper_reference(rig)
    opts = SimulationOptions(duration_s=0.02, initial_state=paper_initial_state(rig))
    res = simulate(rig, BacksteppingController(case1, delay_samples=d), ref, options=opts)
    sat = np.clip(res.u_cmd, -rig.limits.u_max_V, rig.limits.u_max_V)
    np.testing.assert_array_equal(res.u_applied[:d], 0.0)
    np.testing.assert_allclose(res.u_applied[d:], sat[:-d], rtol=1e-12)


def test_full_state_step_is_the_law_on_the_true_state(rig, case1):
    c = BacksteppingController(case1, model=DesignModel.parse("orifice+leakage"), integral=True,
                               estimator="spool")
    st = c.structure
    full = st.full_state_step_function(rig)
    x = np.array([1.2e-3, 0.05, 2e6, 0.05])
    yr = paper_reference(rig).evaluate(np.array([0.003]))[:, 0]
    xc = st.initial_state(np.array([x[0], x[2], x[3], 200.0]), yr)
    xc[st.state_names.index("xi")] = 2e-6
    _, u_cmd, _ = full(xc, x, yr, np.ones(5), c.gain_vector(), c.parameters(rig))
    u_law = c.law.control(np.r_[2e-6, x], yr, c.gain_vector(), c.parameters(rig))
    assert float(u_cmd) == pytest.approx(u_law, rel=1e-12)


def test_every_structure_tracks_on_the_validation_plant(rig, case1):
    # A smoke test that can fail: every model, integral on/off, every estimator stays
    # stable and track within 0.1 V on the two-chamber plant with the paper's gains.
    vp = validation_plant(rig, ValidationSpecimen(backbone=case1))
    ref = paper_reference(rig)
    for model in ("paper", "orifice", "orifice+leakage+friction"):
        for integral in (False, True):
            for est in ("observer", "spool", "kalman"):
                c = BacksteppingController(case1, model=DesignModel.parse(model),
                                           integral=integral, estimator=est)
                res = simulate(rig, c, ref, plant=vp, options=SimulationOptions(
                    duration_s=0.3, noise=True, quantise=True,
                    initial_state=paper_initial_state(rig)))
                assert res.metrics.steady_state_peak_error_V < 0.1, (model, integral, est)


# ---------------------------------------------------------------------------- Kalman filter
def test_the_kalman_state_follows_the_law_s_force_model(case1):
    c = BacksteppingController(case1, model=RICHEST, integral=True, estimator="kalman")
    st = c.structure
    assert st.state_names == ("x1_hat", "x2_hat", "x3_hat", "x4_hat", "xi", "u_applied")
    assert st.kalman_options.force == "specimen"
    ff = dataclasses.replace(c, force_feedback=True).structure
    assert ff.kalman_options.force == "load-cell"  # the load cell is an input: its last reading
    assert ff.state_names == ("x1_hat", "x2_hat", "x3_hat", "x4_hat", "F_prev", "xi", "u_applied")
    np.testing.assert_array_equal(ff.state_scale, [1e-3, 0.1, 1e6, 0.1, 100.0, 1e-5, 1.0])
    with pytest.raises(ValueError, match="KalmanOptions.disturbance"):
        KalmanOptions(disturbance="acceleration")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="must be resolved"):
        kalman_model(RICHEST, case1, KalmanOptions())


@pytest.mark.parametrize("options", [KalmanOptions(force="specimen"),
                                     KalmanOptions(force="load-cell", disturbance="flow")])
def test_the_kalman_gain_is_the_dare_s_and_optimal(rig, case1, options):
    kf = kalman_filter(rig, RICHEST, case1, options)
    A, C, Q, R, P, L = kf.Ad, kf.C, kf.Q, kf.R, kf.P, kf.L
    n = A.shape[0]
    Si = np.diag(1 / KALMAN_SCALE[:n])
    S_P = np.max(np.abs(Si @ P @ Si))
    # P solves the filter's DARE (relative to its size, in scaled coordinates) ...
    innov = C @ P @ C.T + R
    resid = A @ P @ A.T - A @ P @ C.T @ np.linalg.solve(innov, C @ P @ A.T) + Q - P
    assert np.max(np.abs(Si @ resid @ Si)) < 1e-9 * S_P
    # ... L is its current-estimator gain, and the error map (I - L C) A is stable.
    np.testing.assert_allclose(L, P @ C.T @ np.linalg.inv(innov), rtol=1e-8, atol=0)
    assert np.max(np.abs(kf.eigenvalues)) < 0.95
    # Optimal: the prior error covariance with L (a Lyapunov equation) is P, and any other
    # gain leaves a covariance larger in every direction (P' - P positive semidefinite).
    def prior_covariance(gain: np.ndarray) -> np.ndarray:  # scaled coordinates
        F = Si @ A @ (np.eye(n) - gain @ C) @ np.linalg.inv(Si)
        W = Si @ (A @ gain @ R @ gain.T @ A.T + Q) @ Si
        return scipy.linalg.solve_discrete_lyapunov(F, W)

    assert np.max(np.abs(prior_covariance(L) - Si @ P @ Si)) < 1e-8 * S_P
    rng = np.random.default_rng(1)
    for _ in range(5):
        other = L * (1 + 0.2 * rng.standard_normal(L.shape))
        worse = prior_covariance(other) - Si @ P @ Si
        eig = np.linalg.eigvalsh(0.5 * (worse + worse.T))
        assert eig.min() > -1e-9 * S_P and eig.max() > 1e-4 * S_P


def test_the_kalman_model_is_linearised_at_rest_and_discretised_zoh_exactly(rig, case1):
    kf = kalman_filter(rig, RICHEST, case1)
    f = kalman_model(RICHEST, case1, kf.options)
    p = RICHEST.parameters(rig)
    x0, u0 = kf.operating_point, np.array([kf.u_op, kf.force_op])
    scale = KALMAN_SCALE[:4]

    def rate(x: np.ndarray, u: np.ndarray, w: np.ndarray) -> np.ndarray:
        return np.asarray(f(x, u, p, w)).ravel()

    w0 = np.zeros(3)
    # At rest: every rate is zero (relative to the rate a unit state change would give).
    assert np.all(np.abs(rate(x0, u0, w0)) < 1e-9 * scale / 1e-3)
    # Central differences as the oracle for the AD Jacobians; cont2discrete for the ZOH.
    def fd(g, z0: np.ndarray, h: np.ndarray) -> np.ndarray:  # type: ignore[no-untyped-def]
        cols = [(g(z0 + e) - g(z0 - e)) / (2 * e.sum()) for e in np.diag(h)]
        return np.column_stack(cols)

    Ac = fd(lambda x: rate(x, u0, w0), x0, 1e-6 * scale)
    Bc = fd(lambda u: rate(x0, np.array([u[0], u0[1]]), w0), np.array([kf.u_op]), np.array([1e-6]))
    Gc = fd(lambda w: rate(x0, u0, w), w0, np.array([1e-3, 1e-9, 1e-6]))
    T = 1 / rig.limits.sample_rate_Hz
    Ad, BGd, *_ = scipy.signal.cont2discrete((Ac, np.c_[Bc, Gc], np.eye(4), 0), T, "zoh")
    Si, Sd = np.diag(1 / scale), np.diag(scale)
    np.testing.assert_allclose(Si @ kf.Ad @ Sd, Si @ Ad @ Sd, atol=1e-6)
    np.testing.assert_allclose(Si @ kf.Bd, Si @ BGd[:, 0], rtol=1e-5, atol=1e-8)
    np.testing.assert_allclose(Si @ kf.Gd, Si @ BGd[:, 1:], rtol=1e-5, atol=1e-10)


def test_the_kalman_filter_converges_from_a_wrong_start(rig, case1):
    # On its own design model without noise: the filter starts at rest (x2_hat = 0) while
    # the plant moves at 50 mm/s; the error decays at least as fast as the estimator's
    # slowest eigenvalue says, down to a floor of 1 um/s (the plant's two RK4 substeps
    # against the filter's one: measured 0.9 um/s, 2e-5 of the start).
    c = BacksteppingController(case1, model=RICHEST, integral=True, estimator="kalman")
    x0 = paper_initial_state(rig)
    res = simulate(rig, c, paper_reference(rig), options=SimulationOptions(
        duration_s=0.05, initial_state=(x0[0], 0.05, x0[2], 0.01)))
    names = c.structure.state_names
    xc = res.controller_state
    assert xc is not None
    err = np.abs(xc[names.index("x2_hat"), 1:] - res.x[1, :-1])
    assert err[0] > 0.04
    slowest = float(np.max(np.abs(kalman_filter(rig, RICHEST, case1).eigenvalues)))
    assert slowest < 0.9
    k = np.arange(err.size)
    assert np.all(err[10:] <= 2 * slowest ** k[10:] * err[0] + 1e-6)
    x3_err = np.abs(xc[names.index("x3_hat"), 1:] - res.x[2, :-1])
    assert np.max(x3_err[50:]) < 1.0  # Pa, against ~6e5 Pa of load pressure


def _estimate_errors(ctrl: BacksteppingController, res, two_chamber: bool
                     ) -> dict[str, float]:  # type: ignore[no-untyped-def]
    names = ctrl.structure.state_names
    k = np.nonzero(res.t > 0.1)[0][:-1]
    p_true = res.x[2, k] - res.x[3, k] if two_chamber else res.x[2, k]
    s_true = res.x[4 if two_chamber else 3, k]

    def rms(e: np.ndarray) -> float:
        return float(np.sqrt(np.mean(e**2)))

    out = {"velocity": rms(res.velocity_estimate[k] - res.x[1, k]),
           "pressure_raw": rms(res.measured[1, k] - p_true),
           "spool_raw": rms(res.measured[2, k] - s_true)}
    if "x3_hat" in names:
        out["pressure"] = rms(res.controller_state[names.index("x3_hat"), k + 1] - p_true)
        out["spool"] = rms(res.controller_state[names.index("x4_hat"), k + 1] - s_true)
    return out


def test_kalman_estimates_beat_the_raw_signals_under_noise(rig, case1):
    # The two-chamber plant, noise and quantisation on (its differential pressure has
    # twice the variance the filter assumes). Measured (bench/bench_estimators.py, 5 seeds):
    # pressure 0.8 of the raw error, spool 0.22; with the load cell as the filter's input
    # the velocity error is 0.59 of the observer's.
    vp = validation_plant(rig, ValidationSpecimen(backbone=case1))
    opts = SimulationOptions(duration_s=0.3, noise=True, quantise=True, seed=3,
                             initial_state=paper_initial_state(rig))
    ref = paper_reference(rig)
    errors = {}
    for est, ff in (("observer", True), ("kalman", False), ("kalman", True)):
        c = BacksteppingController(case1, model=RICHEST, integral=True, estimator=est,
                                   force_feedback=ff)
        errors[est, ff] = _estimate_errors(c, simulate(rig, c, ref, plant=vp, options=opts), True)
    for ff in (False, True):
        e = errors["kalman", ff]
        assert e["pressure"] < 0.9 * e["pressure_raw"], (ff, e)
        assert e["spool"] < 0.3 * e["spool_raw"], (ff, e)
    assert errors["kalman", True]["velocity"] < 0.75 * errors["observer", True]["velocity"]


def test_kalman_tracks_better_than_the_observer_on_the_validation_plant(rig, case1):
    # Measured (bench/bench_estimators.py, 5 seeds, paper gains): the paper law 0.028 V
    # against 0.047 V, the richest model with integral action 0.0084 V against 0.018 V.
    vp = validation_plant(rig, ValidationSpecimen(backbone=case1))
    opts = SimulationOptions(duration_s=0.4, noise=True, quantise=True, seed=1,
                             initial_state=paper_initial_state(rig))
    for model, integral in ((DesignModel(), False), (RICHEST, True)):
        peak = {}
        for est in ("observer", "kalman"):
            c = BacksteppingController(case1, model=model, integral=integral, estimator=est)
            peak[est] = simulate(rig, c, paper_reference(rig), plant=vp,
                                 options=opts).metrics.steady_state_peak_error_V
        assert peak["kalman"] < 0.75 * peak["observer"], (model.name, peak)


def test_kalman_does_not_read_the_true_velocity(rig, case1):
    for ff in (False, True):
        c = BacksteppingController(case1, model=RICHEST, integral=True, estimator="kalman",
                                   force_feedback=ff)
        for saturate in (True, False):
            step = c.structure.step_function(rig, saturate)
            ins = [ca.SX.sym(step.name_in(i), step.sparsity_in(i)) for i in range(step.n_in())]
            assert not ca.depends_on(ca.vertcat(*step(*ins)), ins[step.index_in("v_true")])
    # A plant whose velocity output is NaN: the Kalman run is the same to the bit; the
    # ideal-velocity controller, which does read it, breaks.
    plant = design_plant(rig, case1, RICHEST)
    x, u, p = ca.SX.sym("x", 4), ca.SX.sym("u"), ca.SX.sym("p", plant.rhs.size1_in(2))
    xdot, y, _ = plant.rhs(x, u, p)
    poisoned = dataclasses.replace(plant, rhs=ca.Function(
        "poisoned", [x, u, p], [xdot, y, ca.SX(np.nan)], ["x", "u", "p"],
        ["xdot", "y", "velocity"]))
    opts = SimulationOptions(duration_s=0.05, noise=True, initial_state=paper_initial_state(rig))
    ref = paper_reference(rig)
    c = BacksteppingController(case1, model=RICHEST, integral=True, estimator="kalman")
    clean = simulate(rig, c, ref, plant=plant, options=opts)
    again = simulate(rig, c, ref, plant=poisoned, options=opts)
    np.testing.assert_array_equal(again.u_applied, clean.u_applied)
    with pytest.raises(SimulationDiverged):
        simulate(rig, dataclasses.replace(c, estimator="true"), ref, plant=poisoned,
                 options=opts)


def test_the_kalman_step_is_smooth_for_the_tuning_nlp(rig, case1):
    # The NLP differentiates the unsaturated step by AD: its Jacobian against central
    # differences at a point of a simulated run (every input the step reads).
    c = BacksteppingController(case1, model=RICHEST, integral=True, estimator="kalman")
    res = simulate(rig, c, paper_reference(rig), options=SimulationOptions(
        duration_s=0.02, initial_state=paper_initial_state(rig)))
    assert res.controller_state is not None and res.measured is not None
    k = 60
    step = c.structure.step_function(rig, saturate=False)
    args = [res.controller_state[:, k], res.measured[:, k], 0.0, res.reference[:, k],
            np.ones(5), c.gain_vector(), c.parameters(rig)]
    scales = [c.structure.state_scale, np.array([1e-3, 1e6, 0.1, 100.0]), c.gain_vector()]
    out_scale = np.r_[c.structure.state_scale, 1.0]  # xc_next, u_cmd (V)
    ins = [ca.SX.sym(step.name_in(j), step.sparsity_in(j)) for j in range(step.n_in())]
    out = ca.vertcat(*[step(*ins)[j] for j in (0, 1)])
    value = ca.Function("step_value", ins, [out])
    for i, scale in zip((0, 1, 5), scales, strict=True):
        jac = ca.Function("step_jacobian", ins, [ca.jacobian(out, ins[i])])
        J = np.asarray(jac(*args))
        for j, h in enumerate(1e-6 * scale):
            plus, minus = list(args), list(args)
            plus[i] = np.array(args[i], float).copy()
            minus[i] = np.array(args[i], float).copy()
            plus[i][j] += h
            minus[i][j] -= h
            col = (np.asarray(value(*plus)) - np.asarray(value(*minus))).ravel() / (2 * h)
            # In scaled units (output scale over input scale) the entries are O(1)..O(1e3).
            np.testing.assert_allclose(col * scale[j] / out_scale, J[:, j] * scale[j] / out_scale,
                                       rtol=1e-5, atol=1e-6, err_msg=f"input {i}, entry {j}")


def test_the_controller_round_trips_through_its_dict_with_kalman_options(case1):
    c = BacksteppingController(case1, integral=True, estimator="kalman",
                               model=DesignModel.parse("orifice+friction"),
                               kalman=KalmanOptions(disturbance="flow", process_noise_scale=0.5))
    d = c.to_dict()
    assert d["kalman"]["disturbance"] == "flow" and list(d["gains"]) == list(c.structure.gain_names)
    back = BacksteppingController.from_dict(d, case1)
    assert back == c and back.structure == c.structure
    assert "dQ_hat" in back.structure.state_names  # the options reach the structure
    # Default options are not written: files from before they could be set read the same.
    assert "kalman" not in dataclasses.replace(c, kalman=KalmanOptions()).to_dict()


@pytest.mark.parametrize(("patch", "match"), [
    ({"kalman": {"disturbance": "heat"}}, r"ctl\.kalman: KalmanOptions\.disturbance"),
    ({"kalman": {"colour": 1}}, r"ctl\.kalman\.colour: unknown"),
    ({"kalman": 3}, r"ctl\.kalman: expected an object"),
    ({"gains": {"C1": 1.0}}, r"ctl\.gains\.C2: missing"),
    ({"integral": "yes"}, r"ctl\.integral: expected true or false"),
])
def test_from_dict_names_the_field_it_refuses(case1, patch, match):
    d = {**BacksteppingController(case1).to_dict(), **patch}
    with pytest.raises(ValueError, match=match):
        BacksteppingController.from_dict(d, case1, "ctl")


def test_the_step_reads_the_measurement_by_its_named_layout(rig, case1):
    st = BacksteppingController(case1, estimator="spool").structure
    f = st.step_function(rig)
    assert f.size1_in("y") == len(MEASUREMENT_NAMES)
    assert MEASUREMENT_NAMES[Y_FORCE] == "force_N" and MEASUREMENT_NAMES[Y_POSITION] == "position_m"
    with pytest.raises(ValueError, match="position_m, load_pressure_Pa, spool, force_N"):
        st.initial_state(np.zeros(3), np.zeros(5))


def test_mode_structure_and_position_from_the_load_cell(rig):
    import casadi as ca

    from backstep.models import DesignModel
    from backstep.modes import ControlMode
    from backstep.specimen import LinearSpecimen

    bar = LinearSpecimen(valid_range_m=(2e-6, 2.5e-5), coefficients_N=(-300.0, 3e8))
    for mode, names, n_y in [("force", ("C0", "C1", "C2", "C3", "C4"), 4),
                             ("force-pressure", ("C0", "C1", "C2"), 4),
                             ("strain", ("C0", "C1", "C2", "C3", "C4"), 5)]:
        m = ControlMode.parse(mode)
        c = BacksteppingController(bar, model=DesignModel.parse("paper+frame"), integral=True,
                                   mode=m)
        st = c.structure
        assert st.gain_names == names and st.n_measured == n_y
        assert st.step_function(rig).size1_in(1) == n_y
        assert BacksteppingController.from_dict(c.to_dict(), bar) == c
        with pytest.raises(ValueError, match="y0: expected"):
            st.initial_state(np.zeros(n_y + 1), np.zeros(st.n_ref))
    # The estimator reads the position the load cell implies: the command no longer
    # depends on the position transducer, only on the load cell.
    c = BacksteppingController(bar, model=DesignModel.parse("paper+frame"), integral=True,
                               mode=ControlMode("force"), position_from_load_cell=True)
    f = c.structure.step_function(rig)
    ins = [ca.SX.sym(f.name_in(i), f.sparsity_in(i)) for i in range(f.n_in())]
    u = f(*ins)[1]
    y = ins[1]
    assert not ca.depends_on(u, y[0]) and ca.depends_on(u, y[3])
    assert c.to_dict()["position_from_load_cell"] is True
    assert BacksteppingController.from_dict(c.to_dict(), bar) == c
