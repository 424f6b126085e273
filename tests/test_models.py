"""Design models: names and parameters, the equations against a hand derivation, AD against
finite differences, Eq. 29 and V' for every model with and without integral action,
the input-gain report, the generated-C round trip."""

from __future__ import annotations

import dataclasses
import math
import re
import subprocess

import casadi as ca
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from backstep.law import error_matrix, hydraulic_law, input_gain_report, reference_state
from backstep.models import DesignModel, design_plant
from backstep.rig import paper_rig
from backstep.specimen import PolynomialSpecimen

RIG = paper_rig()
MODELS = ("paper", "orifice", "orifice+leakage", "orifice+friction", "orifice+leakage+friction")
SPEC = PolynomialSpecimen(valid_range_m=(0.5e-3, 2e-3), coefficients_N=(50.0, 2e5, 1e8))

# No subnormal numbers (no state of a rig; tests/test_law.py says what one did there).
def _real(lo: float, hi: float) -> st.SearchStrategy[float]:
    return st.floats(lo, hi, allow_subnormal=False)


x_st = st.tuples(_real(0.6e-3, 1.9e-3), _real(-0.3, 0.3), _real(-1.2e7, 1.2e7), _real(-0.6, 0.6))
yr_st = st.tuples(_real(0.8e-3, 1.8e-3), _real(-0.1, 0.1), _real(-300.0, 300.0),
                  _real(-5e4, 5e4), _real(-1e7, 1e7))
C_st = st.tuples(*[st.floats(50.0, 3000.0)] * 5)


def test_names_parameters_and_the_richest_model():
    for name in MODELS:
        assert DesignModel.parse(name).name == name
    m = DesignModel.parse("orifice+friction+leakage")  # any order
    assert m.name == "orifice+leakage+friction" and m.identifier == "orifice_leakage_friction"
    assert m.parameter_names[-3:] == ("supply_pressure_Pa", "leakage_m3_per_s_Pa",
                                      "coulomb_friction_N")
    assert m.parameter_units[-1] == "N"
    np.testing.assert_array_equal(m.parameters(RIG), RIG.values(m.parameter_names))
    for bad in ("", "magic", "orifice+turbulence", "orifice+leakage+leakage"):
        with pytest.raises(ValueError, match="design model"):
            DesignModel.parse(bad)
    with pytest.raises(ValueError, match="friction_velocity_m_per_s"):
        DesignModel(friction_velocity_m_per_s=0.0)
    no_friction = dataclasses.replace(RIG, actuator=dataclasses.replace(
        RIG.actuator, coulomb_friction_N=None))
    assert DesignModel.richest(no_friction).name == "orifice+leakage"
    assert not DesignModel.parse("orifice+friction").available(no_friction)


def _hand_rhs(x: np.ndarray, u: float, r: dict[str, float], phi: float, m: DesignModel
              ) -> np.ndarray:
    """The orifice model written out by hand from its docstring (test oracle)."""
    x1, x2, PL, xv = x
    Ps, eps, w, vc = r["Ps"], m.orifice_linear_fraction, m.spool_sign_width, m.friction_velocity_m_per_s
    sgn = xv / math.sqrt(xv**2 + w**2)
    d = Ps - sgn * PL
    Q = r["Kq"] * xv * d / math.sqrt(math.sqrt(d**2 + (eps * Ps) ** 2) * Ps)
    if m.leakage:
        Q -= r["CL"] * PL
    friction = r["Fc"] * x2 / math.sqrt(x2**2 + vc**2) if m.friction else 0.0
    return np.array([x2, (r["A"] * PL - r["b"] * x2 - phi - friction) / r["M"],
                     4 * r["beta"] / r["Vt"] * (Q - r["A"] * x2), (r["K"] * u - xv) / r["tau"]])


def test_orifice_step_matches_a_hand_derivation():
    m = DesignModel.parse("orifice+leakage+friction")
    f = m.plant_function(SPEC)
    a, v, fl = RIG.actuator, RIG.valve, RIG.fluid
    r = {"M": a.mass_kg, "b": a.damping_N_s_per_m, "A": a.area_m2, "Vt": a.total_volume_m3,
         "beta": fl.bulk_modulus_Pa, "Kq": v.flow_gain_m3_per_s, "tau": v.time_constant_s,
         "K": v.amplifier_gain_per_V, "Ps": fl.supply_pressure_Pa,
         "CL": a.leakage_m3_per_s_Pa, "Fc": a.coulomb_friction_N}
    rng = np.random.default_rng(0)
    for _ in range(200):
        x = np.array([rng.uniform(0.6e-3, 1.9e-3), rng.uniform(-0.3, 0.3),
                      rng.uniform(-0.95, 0.95) * r["Ps"], rng.uniform(-1, 1)])
        u = rng.uniform(-10, 10)
        phi = float(SPEC.evaluate(np.array([x[0]]))[0][0])
        got = np.asarray(f(x, u, m.parameters(RIG))).ravel()
        np.testing.assert_allclose(got, _hand_rhs(x, u, r, phi, m), rtol=1e-12, atol=1e-12)
    # Away from the smoothing the orifice is the square-root law, flow reverses beyond P_s.
    fac = ca.Function("o", [], [m.orifice_factor(ca.DM(0.5), ca.DM(0.5 * r["Ps"]), ca.DM(r["Ps"]))])
    assert float(fac()["o0"]) == pytest.approx(math.sqrt(0.5), rel=1e-3)


@pytest.mark.parametrize("name", MODELS)
def test_ad_derivatives_match_finite_differences(name):
    m = DesignModel.parse(name)
    f = m.plant_function(SPEC)
    x = ca.SX.sym("x", 4)
    u = ca.SX.sym("u")
    p = m.parameters(RIG)
    J = ca.Function("J", [x, u], [ca.jacobian(f(x, u, p), ca.vertcat(x, u))])
    scale = np.array([1e-3, 0.1, 1e6, 0.1, 1.0])
    rng = np.random.default_rng(1)
    for _ in range(20):
        z = np.array([1.2e-3, 0.05, 3e6, 0.02, 0.5]) + scale * 0.3 * rng.standard_normal(5)
        Jad = np.asarray(J(z[:4], z[4]))
        for j in range(5):
            h = 1e-6 * scale[j]
            e = np.zeros(5)
            e[j] = h
            fp = np.asarray(f(z[:4] + e[:4], z[4] + e[4], p)).ravel()
            fm = np.asarray(f(z[:4] - e[:4], z[4] - e[4], p)).ravel()
            np.testing.assert_allclose(Jad[:, j], (fp - fm) / (2 * h), rtol=1e-5,
                                       atol=1e-7 * np.abs(Jad).max())


_LAWS = {(name, integral, ff): hydraulic_law(SPEC, model=DesignModel.parse(name), integral=integral,
                                             force_feedback=ff)
         for name in MODELS for integral in (False, True) for ff in (False, True)}
_CHECKS: dict[tuple[str, bool, bool], ca.Function] = {}


def _check(name: str, integral: bool, ff: bool) -> ca.Function:
    """(x, yr, C) -> (zdot, Az, size): zdot by the chain rule along the model's own plant
    (the load cell reading the model's force), and the size of the terms it sums."""
    key = (name, integral, ff)
    if key not in _CHECKS:
        law = _LAWS[key]
        m = DesignModel.parse(name)
        plant = m.plant_function(SPEC)
        n = law.n
        xs = ca.SX.sym("x", n)
        ys = ca.SX.sym("yr", 5)
        Cs = ca.SX.sym("C", n)
        xp = xs[1:] if integral else xs
        extra = [SPEC.force_expr(xp[0])] if ff else []
        out = law.function(xs, ys, Cs, m.parameters(RIG), *extra)
        u, z = out[0], out[1]
        fp = plant(xp, u, m.parameters(RIG))
        f = ca.vertcat(xp[0] - ys[0], fp) if integral else fp
        zdot = ca.jtimes(z, xs, f) + ca.jtimes(z, ys[:4], ys[1:])
        K = RIG.valve.amplifier_gain_per_V / RIG.valve.time_constant_s
        f_size = ca.vertcat(ca.fabs(f[:-1]), ca.fabs(xp[3] / RIG.valve.time_constant_s)
                            + ca.fabs(K * u))
        size = (ca.mtimes(ca.fabs(ca.jacobian(z, xs)), f_size)
                + ca.mtimes(ca.fabs(ca.jacobian(z, ys[:4])), ca.fabs(ys[1:])))
        Az = ca.mtimes(ca.diag(-Cs) + ca.DM(error_matrix(np.zeros(n))), z)
        _CHECKS[key] = ca.Function("check", [xs, ys, Cs], [zdot, Az, size, z])
    return _CHECKS[key]


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(x=x_st, yr=yr_st, C=C_st, name=st.sampled_from(MODELS), integral=st.booleans(),
       ff=st.booleans(), xi=_real(-1e-5, 1e-5))
def test_closed_loop_obeys_eq29_and_lyapunov_for_every_model(x, yr, C, name, integral, ff, xi):
    n = 4 + int(integral)
    xs = np.r_[xi, x] if integral else np.array(x)
    Cn = np.asarray(C[:n])
    zdot, Az, size, z = (np.asarray(v).ravel() for v in _check(name, integral, ff)(xs, yr, Cn))
    scale = size + np.abs(error_matrix(Cn)) @ np.abs(z) + 1e-300
    assert np.max(np.abs(zdot - Az) / scale) <= 1e-11
    # Eq. 30: V' = z . zdot = -sum C z^2, to the same rounding.
    assert float(z @ zdot) == pytest.approx(-float(np.sum(Cn * z**2)),
                                            abs=1e-11 * float(np.abs(z) @ scale) + 1e-300)


def law_p(name: str) -> np.ndarray:
    return DesignModel.parse(name).parameters(RIG)


@pytest.mark.parametrize("name", ["orifice+leakage+friction", "paper"])
def test_integral_feedforward_is_the_characteristic_polynomial(name):
    law = _LAWS[(name, True, False)]
    C = np.array([300.0, 900.0, 1000.0, 1100.0, 1200.0])
    beta = law.feedforward_coefficients(C, law_p(name))
    charpoly = np.poly(error_matrix(C))[::-1]  # ascending, 6 coefficients
    np.testing.assert_allclose(beta, charpoly[1:] / charpoly[-1], rtol=1e-9)


def test_reference_state_iterates_to_convergence_for_the_orifice():
    law = _LAWS[("orifice+leakage+friction", True, False)]
    p = law_p("orifice+leakage+friction")
    t = np.linspace(0, 0.05, 200)
    w = 2 * np.pi * 30
    yr = np.vstack([1.3e-3 + 5e-4 * np.sin(w * t), 5e-4 * w * np.cos(w * t),
                    -5e-4 * w**2 * np.sin(w * t), -5e-4 * w**3 * np.cos(w * t),
                    5e-4 * w**4 * np.sin(w * t)])
    xr, u = reference_state(law, yr, p)
    z = np.asarray(law.function.map(200)(xr, yr, np.ones((5, 1)), p)[1])
    assert np.max(np.abs(z), axis=1) @ np.array([1.0, 1e3, 10.0, 1e-5, 1e-8]) < 1e-6
    # Not affine in the spool: the affine estimate alone would leave z4 far from zero.
    assert np.max(np.abs(xr[4])) > 0.01


def test_input_gain_report_finds_the_envelope_edge():
    law = _LAWS[("orifice+leakage+friction", False, False)]
    report = input_gain_report(law, RIG, law_p("orifice+leakage+friction"), pressure_fraction=0.9)
    assert report.ok and "keeps its input" in report.message
    # As the load pressure nears the supply, the valve opening against it loses its gain.
    edge = input_gain_report(law, RIG, law_p("orifice+leakage+friction"),
                             pressure_fraction=0.999, threshold=0.2)
    assert not edge.ok and "singular" in edge.message and "pressure" in edge.message
    paper = input_gain_report(_LAWS[("paper", False, False)], RIG, law_p("paper"))
    assert min(paper.ratio) == pytest.approx(1.0)


def test_design_plant_is_the_model_and_its_c_round_trip(tmp_path):
    m = DesignModel.parse("orifice+leakage+friction")
    plant = design_plant(RIG, SPEC, m)
    assert plant.parameter_names == m.parameter_names and plant.n_states == 4
    assert design_plant(RIG, SPEC, m) is plant  # cached: compiled rollouts are reused
    f = m.plant_function(SPEC)
    src = tmp_path / "model.c"
    cg = ca.CodeGenerator(src.name, {"with_header": False})
    cg.add(f)
    cg.generate(str(tmp_path) + "/")
    so = tmp_path / "model.so"
    subprocess.run(["gcc", "-O2", "-shared", "-fPIC", str(src), "-o", str(so), "-lm"], check=True)
    ext = ca.external(f.name(), str(so))
    x = np.array([1.1e-3, 0.02, 5e6, 0.1])
    np.testing.assert_allclose(np.asarray(ext(x, 1.0, m.parameters(RIG))),
                               np.asarray(f(x, 1.0, m.parameters(RIG))), rtol=1e-14)


def test_frame_part_of_the_design_model(rig, case1):
    from backstep.modes import ControlMode

    m = DesignModel.parse("orifice+leakage+friction+frame")
    assert m.frame and m.name == "orifice+leakage+friction+frame"
    assert m.parameter_names[-1] == "frame_stiffness_N_per_m"
    assert m.parameters(rig)[-1] == 50e6
    assert not DesignModel.richest(rig).frame  # displacement keeps the paper's rigid frame
    assert DesignModel.richest(rig, ControlMode("force")).frame
    assert DesignModel.richest(rig, ControlMode("strain")).frame
    with pytest.raises(ValueError, match="allowed: null, leakage, friction, frame, quasistatic"):
        DesignModel.parse("paper+frames")
    with pytest.raises(ValueError, match="frame_newton_steps must be an integer 1..20"):
        DesignModel(frame=True, frame_newton_steps=0)
    # The rigid model's piston force is phi itself; with the frame it is softer.
    import casadi as ca

    x = ca.SX.sym("x")
    for model, ratio in [(DesignModel(), 1.0), (DesignModel(frame=True), None)]:
        p = model.parameters(rig)
        f = ca.Function("f", [x], [ca.jacobian(model.piston_force(case1, ca.DM(p))(x), x)])
        k_piston = float(f(1.3e-3))
        k_spec = float(case1.evaluate(np.array([1.3e-3]))[1][0])
        if ratio:
            assert k_piston == pytest.approx(k_spec)
        else:
            assert k_piston < k_spec


@pytest.mark.parametrize("frame", [False, True])
def test_a_scaled_specimen_plant_is_the_plant_at_scale_one(rig, case1, frame):
    """design_plant(scaled_specimen=True): at s = 1 every output and its state Jacobian
    equal the plain plant's to the bit (any pivot force); at s = 1.15 the specimen's
    stiffness is 1.15 times its own and the force at the pivot unchanged."""
    m = DesignModel.parse("orifice+leakage+friction" + ("+frame" if frame else ""))
    plain = design_plant(rig, case1, m)
    scaled = design_plant(rig, case1, m, scaled_specimen=True)
    assert scaled.parameter_names[-2:] == ("specimen_stiffness_scale", "specimen_pivot_force_N")
    assert scaled.parameters[-2:].tolist() == [1.0, 0.0]
    x = ca.SX.sym("x", 4)
    xv = [1.3e-3, 0.05, 2.0e6, 1e-4]

    def outs(plant, pp):  # type: ignore[no-untyped-def]
        xdot, y, _ = plant.rhs(x, 0.3, pp)
        f = ca.Function("f", [x], [xdot, y, ca.jacobian(ca.vertcat(xdot, y), x)])
        return [np.asarray(v) for v in f(xv)]

    ref = outs(plain, plain.parameters)
    for pivot_force in (0.0, 412.5):
        got = outs(scaled, np.r_[plain.parameters, 1.0, pivot_force])
        for a, b in zip(ref, got, strict=True):
            assert np.array_equal(a, b)
    x1 = ca.SX.sym("x1")
    pivot = 1.0e-3
    F_p = float(case1.force_expr(ca.DM(pivot)))
    rigid = DesignModel.parse("orifice")
    sp = design_plant(rig, case1, rigid, scaled_specimen=True)
    pp = np.r_[sp.parameters[:-2], 1.15, F_p]
    y3 = sp.rhs(ca.vertcat(x1, 0, 0, 0), 0, pp)[1][3]
    f = ca.Function("f", [x1], [y3, ca.jacobian(y3, x1)])
    for xv1 in (pivot, 1.4e-3):
        F, k = (float(v) for v in f(xv1))
        assert k == pytest.approx(1.15 * float(case1.evaluate(np.array([xv1]))[1][0]), rel=1e-12)
    assert float(f(pivot)[0]) == pytest.approx(F_p, rel=1e-14)


# ------------------------------------------- stiff specimens: the quasi-static chain, the null
def test_mechanical_mode_picks_the_quasi_static_chain_for_stiff_specimens(rig, case1):
    from backstep.models import QUASI_STATIC_SAMPLE_RATIO, mechanical_mode
    from backstep.modes import ControlMode
    from backstep.specimens import specimen_set

    s = specimen_set(rig)
    picks = {n: mechanical_mode(rig, s[n].design) for n in
             ("elastomer_pad", "paper_case1", "aluminium_coupon", "steel_bar")}
    assert {n: m.quasi_static for n, m in picks.items()} == {
        "elastomer_pad": False, "paper_case1": False, "aluminium_coupon": True, "steel_bar": True}
    kh = 4 * rig.value("bulk_modulus_Pa") * rig.value("area_m2") ** 2 / rig.value("total_volume_m3")
    bar = picks["steel_bar"]
    k_s = s["steel_bar"].stiffness_N_per_m * 50e6 / (s["steel_bar"].stiffness_N_per_m + 50e6)
    assert bar.series_stiffness_N_per_m == pytest.approx(k_s, rel=1e-9)
    assert bar.oil_stiffness_N_per_m == pytest.approx(kh)
    assert bar.zero_Hz == pytest.approx(math.sqrt(k_s / 5.0) / (2 * math.pi))
    assert bar.mode_Hz == pytest.approx(math.sqrt((k_s + kh) / 5.0) / (2 * math.pi))
    assert bar.zero_Hz >= 5000 / QUASI_STATIC_SAMPLE_RATIO > picks["paper_case1"].zero_Hz
    assert "quasi-static chain" in bar.describe() and "full chain" in picks["paper_case1"].describe()
    # The mode's default takes it (and the valve's null opening) for force and strain only.
    force, strain = ControlMode("force"), ControlMode("strain")
    bar_model = DesignModel.richest(rig, force, s["steel_bar"].design)
    assert bar_model.name == "orifice+null+leakage+friction+frame+quasistatic"
    assert DesignModel.richest(rig, strain, s["aluminium_coupon"].design).quasi_static
    assert DesignModel.richest(rig, force, case1).name == "orifice+null+leakage+friction+frame"
    assert DesignModel.richest(rig, None, s["steel_bar"].design) == DesignModel.richest(rig)
    assert not DesignModel.richest(rig).null_flow
    # A slower sample rate moves the coupon's 355 Hz antiresonance within f_s / 25.
    slow = dataclasses.replace(rig, limits=dataclasses.replace(rig.limits, sample_rate_Hz=1e4))
    assert not mechanical_mode(slow, s["aluminium_coupon"].design).quasi_static


def test_null_opening_flow_is_the_orifice_far_from_null_and_smooth_at_it(rig):
    m = DesignModel.parse("orifice+null")
    sharp = DesignModel.parse("orifice")
    assert m.name == "orifice+null" and DesignModel.parse(m.name) == m
    x4, PL = ca.SX.sym("x4"), ca.SX.sym("PL")
    Ps = rig.supply_pressure_Pa
    q = m.null_flow_factor(x4, PL, Ps)
    f = ca.Function("q", [x4, PL], [q, ca.jacobian(q, x4), ca.jacobian(q, PL)])
    g = ca.Function("o", [x4, PL], [x4 * sharp.orifice_factor(x4, PL, Ps)])
    for PLv in (-0.8 * Ps, 0.0, 0.5 * Ps, 0.8 * Ps):
        for x4v in (-0.9, -0.6, 0.6, 0.9):  # |x4| >> d = 3 %: the orifice's flow
            assert float(f(x4v, PLv)[0]) == pytest.approx(float(g(x4v, PLv)), rel=3e-3)
        # At null both edges pass flow: the gain is the mean of the two edges' roots.
        gain = float(f(0.0, PLv)[1])
        mean = 0.5 * (math.sqrt(1 - PLv / Ps) + math.sqrt(1 + PLv / Ps))
        assert gain == pytest.approx(mean, rel=1e-3)
        for x4v in (0.0, 0.004, -0.02):  # AD against central differences
            h = 1e-6
            fd = (float(f(x4v + h, PLv)[0]) - float(f(x4v - h, PLv)[0])) / (2 * h)
            assert float(f(x4v, PLv)[1]) == pytest.approx(fd, rel=1e-6)
            hp = 10.0
            fdp = (float(f(x4v, PLv + hp)[0]) - float(f(x4v, PLv - hp)[0])) / (2 * hp)
            assert float(f(x4v, PLv)[2]) == pytest.approx(fdp, rel=1e-5, abs=1e-15)
    with pytest.raises(ValueError, match="orifice\\+null"):
        DesignModel.parse("paper+null")
    with pytest.raises(ValueError, match="null_opening must be a positive number"):
        DesignModel("orifice", null_flow=True, null_opening=0.0)
    with pytest.raises(TypeError, match="quasi_static must be True or False"):
        DesignModel(quasi_static=1)  # type: ignore[arg-type]


def test_quasi_static_design_round_trips_through_the_design_file(rig):
    from backstep.controller import BacksteppingController
    from backstep.modes import ControlMode
    from backstep.specimens import steel_bar

    bar = steel_bar().design
    model = dataclasses.replace(DesignModel.richest(rig, ControlMode("force"), bar),
                                null_opening=0.02)
    c = BacksteppingController(bar, mode=ControlMode("force"), integral=True,
                               estimator="spool", model=model)
    assert c.structure.gain_names == ("C0", "C1", "C2") and c.structure.n_ref == 3
    d = c.to_dict()
    assert d["design_model"] == "orifice+null+leakage+friction+frame+quasistatic"
    assert d["design_model_options"]["null_opening"] == 0.02
    back = BacksteppingController.from_dict(d, bar)
    assert back.model == model and back.gains == c.gains
    # A model without +null keeps the design file's options as they were.
    assert "null_opening" not in BacksteppingController(bar).to_dict()["design_model_options"]
    with pytest.raises(ValueError, match="null_opening"):
        BacksteppingController.from_dict({**BacksteppingController(bar).to_dict(),
                                          "design_model_options": {"null_opening": 0.02}}, bar)


@pytest.mark.codegen
@pytest.mark.parametrize("mode", ["force", "strain"])
def test_stiff_specimen_export_passes_make_check(rig, tmp_path, mode):
    from backstep.controller import BacksteppingController
    from backstep.design import Design
    from backstep.export import export_c
    from backstep.modes import ControlMode
    from backstep.reference import SineReference
    from backstep.simulation import rest_position
    from backstep.specimens import aluminium_coupon, steel_bar

    m = ControlMode(mode)  # type: ignore[arg-type]
    if mode == "force":
        spec, ref, unit = steel_bar().design, SineReference(10.0, 747.0, 6723.0), "kN"
    else:
        spec, ref, unit = aluminium_coupon().design, SineReference(10.0, -1e-3, 1e-3), "ue"
    model = DesignModel.richest(rig, m, spec)
    assert model.quasi_static
    ctrl = BacksteppingController(spec, mode=m, integral=True, estimator="spool", model=model)
    x1 = rest_position(ctrl, ref.evaluate(np.array([0.0]))[:, 0], ctrl.parameters(rig))
    plant = design_plant(rig, spec, model, extensometer=m.n_measured > 4)
    x0 = tuple(float(v) for v in plant.rest_state(x1))
    d = Design(rig=rig, controller=ctrl, reference=ref, initial_state=x0, display_unit=unit)
    folder = tmp_path / "c"
    export_c(d, folder, precision="float64", analyse=False)
    proc = subprocess.run(["make", "-C", str(folder), "check"], capture_output=True, text=True)
    out = proc.stdout + proc.stderr
    # The round trip: C against Python along 1000 samples, full-state and measured paths.
    found = re.search(r"full-state ([\d.e+-]+), measured ([\d.e+-]+) \(tolerance ([\d.e+-]+),"
                      r" ([\d.e+-]+)\); (\d+) failure", out)
    assert found, out
    full, measured, tol_full, tol_measured, failures = found.groups()
    assert float(full) <= float(tol_full) and float(measured) <= float(tol_measured), out
    # The quasi-static law does not read the position: an absurd but finite one would
    # pass the law and corrupt the velocity observer; the wrapper's transducer range check
    # rejects it as an input fault (0 V), and the next sample runs. No failure allowed.
    assert int(failures) == 0, out
    assert "fail-safe" not in out, out
    header = (folder / "bs_controller.h").read_text()
    assert f"#define BS_N_MEASURED {m.n_measured}\n" in header
    assert "quasistatic" in (folder / "manifest.json").read_text()
    # float32: no double anywhere in the generated code (the Cortex-M4's single-precision FPU).
    f32 = tmp_path / "c32"
    export_c(d, f32, precision="float32", analyse=False)
    for name in ("bs_casadi.c", "bs_controller.c", "bs_controller.h"):
        assert "double" not in (f32 / name).read_text(), name
