"""The design file: round trip, validation, hash."""

from __future__ import annotations

import json

import pytest

from backstep.controller import BacksteppingController, Schedule
from backstep.design import Design, design_from_dict, design_hash, load_design, save_design
from backstep.models import DesignModel
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference


@pytest.fixture
def design(rig, case1):
    ctrl = BacksteppingController(case1, PAPER_GAINS, PAPER_SCHEDULE, force_feedback=True,
                                  delay_samples=1)
    return Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))


def test_round_trip_through_a_file(design, tmp_path):
    save_design(design, tmp_path / "d.json")
    again = load_design(tmp_path / "d.json")
    assert again.gains == design.gains and again.schedule == design.schedule
    assert again.force_feedback and again.delay_samples == 1
    assert design_hash(again) == design_hash(design)
    assert again.rig.parameter_vector().tolist() == design.rig.parameter_vector().tolist()
    assert json.loads((tmp_path / "d.json").read_text())["schema"] == "backstep.design/2"


def test_every_structure_round_trips(rig, case1):
    for model in ("paper", "orifice", "orifice+leakage+friction"):
        for integral in (False, True):
            for estimator in ("observer", "spool", "kalman"):
                ctrl = BacksteppingController(case1, model=DesignModel.parse(model),
                                              integral=integral, estimator=estimator,
                                              schedule=Schedule((0.4,) * (4 + integral), 0.01))
                d = Design(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
                again = design_from_dict(json.loads(json.dumps(d.to_dict())))
                assert again.controller == ctrl
                assert again.to_dict()["controller"]["gains"] == d.to_dict()["controller"]["gains"]
                assert list(again.to_dict()["controller"]["gains"])[0] == ("C0" if integral
                                                                           else "C1")


def test_hash_changes_with_the_design(design):
    import dataclasses

    other = dataclasses.replace(design, controller=design.controller.with_gains(
        (900.0, 1000.0, 1000.0, 1001.0)))
    assert design_hash(other) != design_hash(design)
    # What is known of a design is not the design: re-verifying keeps the hash.
    assert design_hash(dataclasses.replace(design, verification={"p95": 1.0})) == \
        design_hash(design)


def test_load_names_file_and_field(design, tmp_path):
    d = design.to_dict()
    d["rig"]["fluid"]["bulk_modulus_Pa"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"bad.json: rig: fluid.bulk_modulus_Pa must be a"
                                         r" positive"):
        load_design(tmp_path / "bad.json")
    d = design.to_dict()
    d["rig"]["actuator"].pop("coulomb_friction_N")
    d["controller"]["design_model"] = "orifice+friction"
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"controller.design_model: .*coulomb_friction_N .* is"
                                         r" not given"):
        load_design(tmp_path / "bad.json")


V1_DESIGN = {
    "schema": "backstep.design/1",
    "plant": {"mass_kg": 5.0, "damping_N_s_per_m": 2500.0, "area_m2": 0.00036129,
              "total_volume_m3": 5e-05, "bulk_modulus_Pa": 1e9,
              "flow_gain_m3_per_s": 0.000845, "valve_time_constant_s": 0.00102,
              "valve_gain_per_V": 0.1, "supply_pressure_Pa": 2.07e7, "stroke_m": 0.0508},
    "sensors": {"displacement_V_per_m": 1000.0, "force_V_per_N": 0.00225},
    "specimen": {"kind": "linear", "coefficients_N": [-600.0, 7.0e5],
                 "valid_range_m": [0.0008, 0.0018]},
    "reference": {"kind": "sine", "frequency_Hz": 30.0, "low_m": 0.0008, "high_m": 0.0018},
    "sample_rate_Hz": 5000.0, "u_max_V": 10.0, "initial_state": [0.0008, 0.0, 0.0, 0.0],
    "force_feedback": False, "delay_samples": 1,
    "gains": {"C1": 900.0, "C2": 1000.0, "C3": 1000.0, "C4": 1000.0},
    "schedule": {"kind": "ramp", "rho0": [0.3, 0.3, 0.3, 0.3], "duration_s": 0.02,
                 "shape": "smoothstep", "applies_to": "all"},
    "simulation": {"duration_s": 0.3},
}


def test_version_1_files_still_load(tmp_path):
    (tmp_path / "v1.json").write_text(json.dumps(V1_DESIGN))
    d = load_design(tmp_path / "v1.json")
    assert d.controller.model.name == "paper" and not d.controller.integral
    assert d.gains == (900.0, 1000.0, 1000.0, 1000.0) and d.delay_samples == 1
    assert d.rig.actuator.mass_kg == 5.0 and d.rig.supply_pressure_Pa == 2.07e7
    assert d.rig.actuator.coulomb_friction_N is None  # a v1 file never said
    assert d.simulation_duration_s == 0.3
    bad = json.loads(json.dumps(V1_DESIGN))
    del bad["gains"]["C4"]
    (tmp_path / "v1.json").write_text(json.dumps(bad))
    with pytest.raises(ValueError, match="v1.json: gains.C4: missing"):
        load_design(tmp_path / "v1.json")


def test_predicted_metrics_keep_their_si_unit_and_a_wrong_one_is_refused(design):
    d = design.to_dict()
    d["predicted"] = {"steady_state_peak_error_V": 0.01, "output_unit": "m"}
    assert design_from_dict(d).predicted["output_unit"] == "m"  # what tune writes
    d["predicted"]["output_unit"] = "N"  # a displacement design's metrics are in m
    with pytest.raises(ValueError, match=r"predicted\.output_unit: expected 'm'"):
        design_from_dict(d)


def test_save_design_wants_a_design_and_a_file_name(design, tmp_path):
    with pytest.raises(TypeError, match="design: expected a backstep.design.Design, got dict"):
        save_design(design.to_dict(), tmp_path / "d.json")  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="path: expected a file name"):
        save_design(design, 3)  # type: ignore[arg-type]
    assert list(tmp_path.iterdir()) == []
