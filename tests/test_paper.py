"""The main job: the paper's comparison, its table and figures."""

from __future__ import annotations

import json

import pytest

from backstep.paper import PAPER_PLANTS, PAPER_RESULTS_V, reproduce


@pytest.mark.slow
def test_reproduce_writes_table_and_figures(tmp_path):
    summary = reproduce(tmp_path, duration_s=0.3)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"results.md", "results.json", "fig2_case1_fit.png", "fig5_error.png",
            "fig8_error.png", "fig_schedule.png"} <= names
    data = json.loads((tmp_path / "results.json").read_text())
    assert set(data["plants"]) == set(PAPER_PLANTS) and data["judge"] == "validation_two_chamber"
    assert data["results"] == data["plants"]["validation_two_chamber"]["results"]
    for key, plant in data["plants"].items():
        rows = {r["case"]: r for r in plant["results"]}
        assert set(PAPER_RESULTS_V) <= set(rows), key
        # The qualitative claims that must hold on each validation plant:
        c1, c3 = rows["Case 1"]["ours_validation_V"], rows["Case 3"]["ours_validation_V"]
        assert c1 < c3, key  # the linear model is worst
        pi = next(r for r in plant["results"] if r["case"].startswith("PI"))
        assert pi["ours_validation_V"] > 2 * c1, key  # backstepping beats the PI loop
        # On the design model the specimen-model ordering of the paper holds exactly.
        m = [rows[k]["ours_model_V"] for k in ("Case 1", "Case 2", "Case 3")]
        assert m[0] < m[1] < m[2]
    md = (tmp_path / "results.md").read_text()
    assert md.count("| Case 1 |") == 2
    assert "### On the two-chamber plant (v2), the default judge" in md
    assert "### On the load-pressure plant" in md
    assert summary["wall_time_s"] > 0
