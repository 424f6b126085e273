"""Robustness scenarios: validation, the default set, scenarios from identified errors."""

from __future__ import annotations

import dataclasses

import pytest

from backstep.models import DesignModel
from tuning.scenarios import Scenario, identified_scenarios, robust_scenarios


def test_scenarios_are_validated():
    with pytest.raises(ValueError, match="unknown"):
        Scenario("x", {"mass": 2.0})
    with pytest.raises(ValueError, match="positive factor"):
        Scenario("x", {"mass_kg": -1.0})
    with pytest.raises(ValueError, match="delay_samples"):
        Scenario("x", delay_samples=2)
    with pytest.raises(ValueError, match="valve_damping_ratio"):
        Scenario("x", valve_damping_ratio=3.0)
    with pytest.raises(ValueError, match="specimen_pivot: expected one of middle, least-loaded"):
        Scenario("x", specimen_scale=0.9, specimen_pivot="low")  # type: ignore[arg-type]


def test_default_set_and_the_orifice_models_flow_path(rig):
    paper = [s.name for s in robust_scenarios(rig, DesignModel())]
    orifice = [s.name for s in robust_scenarios(rig, DesignModel.parse("orifice+leakage"))]
    assert paper[:4] == ["nominal", "second-order valve, zeta 0.7", "one-sample delay",
                         "sensor noise"]
    assert len(orifice) == len(paper) + 1 and any("P_s -30 %" in n for n in orifice)
    bias = next(s for s in robust_scenarios(rig) if s.input_bias_V)
    assert bias.input_bias_V == pytest.approx(0.002 / rig.valve.amplifier_gain_per_V)


def test_identified_standard_errors_replace_the_fixed_percentages(rig):
    identified = dataclasses.replace(rig, standard_errors={"mass_kg": 0.1, "bulk_modulus_Pa": 5e7})
    sc = robust_scenarios(identified, DesignModel())
    names = [s.name for s in sc]
    assert not any("beta_e -20" in n for n in names)
    pair = identified_scenarios(identified, DesignModel().parameter_names)
    assert len(pair) == 2
    up, down = (p.parameter_scale for p in pair)
    # Two sigma each way, mirrored: mass 5 kg +- 0.2 kg, beta_e 1 GPa +- 0.1 GPa.
    assert {round(up["mass_kg"], 6), round(down["mass_kg"], 6)} == {1.04, 0.96}
    assert up["bulk_modulus_Pa"] + down["bulk_modulus_Pa"] == pytest.approx(2.0)


def test_force_and_strain_scale_the_specimen_about_its_least_loaded_end(rig):
    """Displacement control keeps its one specimen scenario about the fit's middle; force and
    strain control scale both ways about the fit's least-loaded end, so the scenario plant's
    force agrees with the model there (and not at the middle), with the scaled stiffness."""
    import casadi as ca

    from backstep.controller import BacksteppingController
    from backstep.modes import ControlMode
    from backstep.specimen import paper_case
    from tuning.problem import scenario_plant

    disp = [s for s in robust_scenarios(rig, DesignModel()) if s.specimen_scale != 1.0]
    assert [(s.specimen_scale, s.specimen_pivot) for s in disp] == [(1.15, "middle")]
    case1 = paper_case(1, rig)
    lo, hi = case1.valid_range_m
    x = ca.SX.sym("x")
    phi = ca.Function("phi", [x], [case1.force_expr(x), ca.jacobian(case1.force_expr(x), x)])
    for kind in ("force", "strain"):
        mode = ControlMode(kind)  # type: ignore[arg-type]
        model = DesignModel.parse("orifice+null")
        spec_sc = [s for s in robust_scenarios(rig, model, mode) if s.specimen_scale != 1.0]
        assert [(s.specimen_scale, s.specimen_pivot) for s in spec_sc] == [
            (1.15, "least-loaded"), (0.9, "least-loaded")]
    ctrl = BacksteppingController(case1, mode=ControlMode("force"), model=DesignModel.parse("orifice"))
    for sc in (Scenario("soft", specimen_scale=0.9, specimen_pivot="least-loaded"),
               Scenario("soft about the middle", specimen_scale=0.9)):
        plant = scenario_plant(rig, ctrl, sc)
        pivot = lo if sc.specimen_pivot == "least-loaded" else 0.5 * (lo + hi)
        other = 0.5 * (lo + hi) if sc.specimen_pivot == "least-loaded" else lo
        xs = ca.SX.sym("xs", plant.rhs.size1_in(0))
        f_lc = plant.rhs(xs, 0.0, plant.parameters)[1][3]  # the load cell: the specimen's force
        phi_s = ca.Function("phi_s", [xs], [f_lc, ca.jacobian(f_lc, xs)[0]])
        for xv in (pivot, other, hi):
            state = [xv] + [0.0] * (plant.rhs.size1_in(0) - 1)
            (_, k), (_, ks) = phi(xv), phi_s(state)
            assert float(ks) == pytest.approx(0.9 * float(k), rel=1e-9)
        at = [[v] + [0.0] * (plant.rhs.size1_in(0) - 1) for v in (pivot, other)]
        assert float(phi_s(at[0])[0]) == pytest.approx(float(phi(pivot)[0]), rel=1e-12)
        assert abs(float(phi_s(at[1])[0]) - float(phi(other)[0])) > 5.0  # N: not the pivot
