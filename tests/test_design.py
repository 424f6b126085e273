"""The design file: round trip, validation, hash."""

from __future__ import annotations

import json

import pytest

from backstep.design import Design, design_hash, load_design, save_design
from backstep.paper import PAPER_GAINS, PAPER_SCHEDULE, paper_initial_state, paper_reference


@pytest.fixture
def design(rig, case1):
    return Design(rig, case1, paper_reference(rig), PAPER_GAINS, PAPER_SCHEDULE,
                  paper_initial_state(rig), force_feedback=True, delay_samples=1)


def test_round_trip_through_a_file(design, tmp_path):
    save_design(design, tmp_path / "d.json")
    again = load_design(tmp_path / "d.json")
    assert again.gains == design.gains and again.schedule == design.schedule
    assert again.force_feedback and again.delay_samples == 1
    assert design_hash(again) == design_hash(design)
    assert again.rig.parameter_vector().tolist() == design.rig.parameter_vector().tolist()
    assert json.loads((tmp_path / "d.json").read_text())["schema"] == "backstep.design/1"


def test_hash_changes_with_the_design(design):
    import dataclasses

    other = dataclasses.replace(design, gains=(900.0, 1000.0, 1000.0, 1001.0))
    assert design_hash(other) != design_hash(design)


def test_load_names_file_and_field(design, tmp_path):
    d = design.to_dict()
    d["plant"]["bulk_modulus_Pa"] = -1.0
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ValueError, match=r"bad.json: plant.bulk_modulus_Pa: expected a positive"):
        load_design(tmp_path / "bad.json")
