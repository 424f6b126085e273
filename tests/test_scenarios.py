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
