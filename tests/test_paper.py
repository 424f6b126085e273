"""The main job: the paper's comparison, its table and figures, and "beyond the paper"."""

from __future__ import annotations

import json

import pytest

from backstep.paper import (
    BEST_STRUCTURE,
    BEYOND_STEPS,
    PAPER_PLANTS,
    PAPER_RESULTS_V,
    beyond_the_paper,
    reproduce,
)
from backstep.validation import ValidationSpecimen, validation_plant


@pytest.mark.slow
def test_reproduce_writes_table_and_figures(tmp_path):
    summary = reproduce(tmp_path, duration_s=0.3, beyond_seeds=3)
    names = {p.name for p in tmp_path.iterdir()}
    assert {"results.md", "results.json", "fig2_case1_fit.png", "fig5_error.png",
            "fig8_error.png", "fig_schedule.png", "fig_beyond.png"} <= names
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

    beyond = data["beyond"]
    assert beyond["seeds"] == [0, 1, 2] and not beyond["tuned_row"]
    assert set(beyond["plants"]) == set(PAPER_PLANTS)
    for key, rows in beyond["plants"].items():
        assert [r["design"] for r in rows] == [s.label for s in BEYOND_STEPS], key
        assert all(r["peak_V"] is not None and r["saturated_fraction"] == 0 for r in rows), key
        paper_law = rows[0]
        assert paper_law["ratio"] == 1.0
        # The paper's law leaves a static offset (bias, asymmetry, orifice, leakage,
        # friction: ~0.013 V on both plants); integral action removes it.
        assert abs(paper_law["static_offset_V"]) > 5e-3, key
        for r, step in zip(rows, BEYOND_STEPS, strict=True):
            if step.integral:
                assert abs(r["static_offset_V"]) < 0.1 * abs(paper_law["static_offset_V"]), key
        # The full structure beats the paper's law with the paper's gains: measured 4.9x
        # (v2) and 6.6x (load-pressure) over 5 seeds at 0.5 s.
        assert rows[-1]["ratio"] > 3, key
        # The spool estimate pays on top of integral action (the LVDT's noise: ~2x).
        assert rows[-1]["peak_V"] < 0.8 * rows[-2]["peak_V"], key
    # On v2 the richer model without integral action buys nothing: the v2 offsets (null
    # bias, asymmetry) are not in any design model (ratio ~1.0, the 0.81x).
    v2 = beyond["plants"]["validation_two_chamber"]
    assert v2[2]["ratio"] < 1.5 < v2[3]["ratio"]
    assert "## Beyond the paper" in md
    assert "### Beyond the paper, on the two-chamber plant (v2), the default judge" in md
    assert "### Beyond the paper, on the load-pressure plant" in md


@pytest.mark.slow
def test_beyond_the_paper_reports_a_failed_tune(rig, case1):
    calls = []

    def failing_tuner(rig_, controller, reference, x0):
        calls.append(controller.describe())
        raise RuntimeError("IPOPT did not converge: Maximum_Iterations_Exceeded after 200 iterations")

    plant = validation_plant(rig, ValidationSpecimen(backbone=case1))
    out = beyond_the_paper(rig, {"v2": plant}, seeds=1, duration_s=0.3, tuner=failing_tuner)
    assert calls == [BEST_STRUCTURE.controller(case1).describe()]
    rows = out["plants"]["v2"]
    assert out["tuned_row"] and len(rows) == len(BEYOND_STEPS) + 1
    assert rows[-1]["peak_V"] is None and rows[-1]["ratio"] is None
    assert rows[-1]["note"].startswith("tune failed")
    assert "Maximum_Iterations_Exceeded" in rows[-1]["note"]
    assert rows[-2]["ratio"] > 3  # the rows before it are measured as without a tuner


def test_cli_beyond_tuned_passes_the_robust_tuner(monkeypatch, tmp_path, case1):
    import tuning
    from backstep.cli import main
    from backstep.paper import paper_initial_state, paper_reference
    from backstep.rig import paper_rig
    from tuning.commands.reproduce_paper import robust_tuner

    seen = {}

    def fake_reproduce(folder, **kwargs):  # type: ignore[no-untyped-def]
        seen.update(kwargs)
        (folder / "results.md").write_text("table\n")
        return {"wall_time_s": 0.0}

    monkeypatch.setattr("backstep.paper.reproduce", fake_reproduce)
    assert main(["--quiet", "reproduce-paper", "-o", str(tmp_path / "a"), "--beyond-seeds", "2",
                 "--no-beyond-tuned"]) == 0
    assert seen["beyond_seeds"] == 2 and seen["tuner"] is None  # off when asked
    assert main(["--quiet", "reproduce-paper", "-o", str(tmp_path / "b")]) == 0
    assert seen["beyond_seeds"] == 5 and callable(seen["tuner"])  # on by default

    class Result:
        gains = (300.0, 1100.0, 1100.0, 1100.0, 1100.0)
        schedule = BEST_STRUCTURE.controller(case1).schedule

    def fake_tune(rig, controller, reference, options, *, initial_state):  # type: ignore[no-untyped-def]
        seen["options"] = options
        seen["initial_state"] = initial_state
        return Result()

    monkeypatch.setattr(tuning, "tune", fake_tune)
    rig = paper_rig()
    ctrl = BEST_STRUCTURE.controller(case1)
    tuned = robust_tuner()(rig, ctrl, paper_reference(rig), paper_initial_state(rig))
    # The robust default with the stability margin (scenarios=None: the model's robust set).
    assert seen["options"] == tuning.TuningOptions() and seen["options"].margin.enabled
    assert seen["initial_state"] == paper_initial_state(rig)
    assert tuned.gains == Result.gains and tuned.structure == ctrl.structure


@pytest.mark.slow
def test_force_control_tables_pidf_against_backstepping(rig):
    from backstep.paper import _force_markdown, force_control

    calls = []

    def failing_tuner(rig_, ctrl, ref, x0):  # type: ignore[no-untyped-def]
        calls.append((ctrl.mode.name, ref.frequency_Hz))
        raise RuntimeError("no starting point: (a stand-in)")

    out = force_control(rig, seeds=1, tuner=failing_tuner)
    assert calls == [("force", 30.0)] + [("force", 10.0)] * 3
    # The mode's default model per specimen: the quasi-static chain for the stiff ones.
    assert ["+quasistatic" in r["design"] for r in out["sweep"][1::3]] == [False, True, True]
    assert [r["specimen"] for r in out["sweep"]][::3] == ["elastomer_pad", "aluminium_coupon",
                                                         "steel_bar"]
    for rows in (out["case1"], out["sweep"]):
        for k in range(0, len(rows), 3):
            pidf, default, tuned = rows[k:k + 3]
            assert pidf["design"].startswith("PIDF") and pidf["ratio_to_pidf"] == 1.0
            assert pidf["peak_pct"] is not None and pidf["peak_pct"] > 0
            assert tuned["peak_pct"] is None and "tune failed" in tuned["note"]
    # Case 1: the load-cell law beats the PIDF even untuned (first wave: 1.5 % vs 15 %).
    assert out["case1"][1]["ratio_to_pidf"] > 3
    md = "\n".join(_force_markdown(out))
    assert "## Beyond the paper: force control" in md and md.count("tune failed") == 4
