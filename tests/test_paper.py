"""The main job: the paper's comparison, its table and figures."""

from __future__ import annotations

import json

import pytest

from backstep.paper import PAPER_RESULTS_V, reproduce


@pytest.mark.slow
def test_reproduce_writes_table_and_figures(tmp_path):
    summary = reproduce(tmp_path, duration_s=0.3)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"results.md", "results.json", "fig2_case1_fit.png", "fig5_error.png",
            "fig8_error.png", "fig_schedule.png"} <= names
    data = json.loads((tmp_path / "results.json").read_text())
    rows = {r["case"]: r for r in data["results"]}
    assert set(PAPER_RESULTS_V) <= set(rows)
    # The qualitative claims that must hold on the validation plant:
    c1, c3 = rows["Case 1"]["ours_validation_V"], rows["Case 3"]["ours_validation_V"]
    assert c1 < c3  # the linear model is worst
    pi = next(r for r in data["results"] if r["case"].startswith("PI"))
    assert pi["ours_validation_V"] > 2 * c1  # backstepping beats the PI loop
    # On the design model the specimen-model ordering of the paper holds exactly.
    m = [rows[k]["ours_model_V"] for k in ("Case 1", "Case 2", "Case 3")]
    assert m[0] < m[1] < m[2]
    assert "| Case 1 |" in (tmp_path / "results.md").read_text()
    assert summary["wall_time_s"] > 0
