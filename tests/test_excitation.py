"""The excitation experiment: the multisine reference, limits, the experiment file, the CLI."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from backstep.cli import main
from backstep.excitation import (
    EXPERIMENT_SCHEMA,
    ExcitationOptions,
    Multisine,
    design_experiment,
    experiment_from_dict,
    is_experiment_file,
    load_experiment,
    low_crest_phases,
    run_experiment,
)
from backstep.identification import check_log
from backstep.reference import MultisineReference, reference_from_dict
from backstep.rig import paper_rig


@pytest.fixture(scope="module")
def experiment():
    return design_experiment(paper_rig(), ExcitationOptions(duration_s=0.5))


def test_multisine_derivatives_are_analytic():
    f, a, ph = (3.0, 17.0), (0.2e-3, 0.05e-3), (0.4, -1.0)
    ref = MultisineReference(1.3e-3, f, a, ph)
    t = np.linspace(0, 0.3, 41)
    expected = np.zeros((5, t.size))
    expected[0] = 1.3e-3
    for fi, ai, pi in zip(f, a, ph, strict=True):
        w = 2 * np.pi * fi
        arg = w * t + pi
        expected += np.vstack([ai * np.sin(arg), ai * w * np.cos(arg), -ai * w**2 * np.sin(arg),
                               -ai * w**3 * np.cos(arg), ai * w**4 * np.sin(arg)])
    np.testing.assert_allclose(ref.evaluate(t), expected, rtol=1e-11, atol=1e-14)
    assert ref.period_s == pytest.approx(1.0)
    assert MultisineReference(0.0, (0.5, 1.5), (1, 1), (0, 0)).period_s == pytest.approx(2.0)
    assert MultisineReference(0.0, (math.pi,), (1,), (0,)).period_s is None
    assert reference_from_dict(ref.to_dict()) == ref


@pytest.mark.parametrize(("kwargs", "words"), [
    ({"frequencies_Hz": (1.0, 2.0), "amplitudes_m": (1e-4,), "phases_rad": (0.0, 0.0)},
     "as many amplitudes"),
    ({"frequencies_Hz": (-1.0,), "amplitudes_m": (1e-4,), "phases_rad": (0.0,)}, "positive"),
    ({"frequencies_Hz": (1.0,), "amplitudes_m": (float("nan"),), "phases_rad": (0.0,)}, "finite"),
])
def test_multisine_validation(kwargs, words):
    with pytest.raises(ValueError, match=words):
        MultisineReference(1e-3, **kwargs)


def test_low_crest_phases_beat_typical_random_phases():
    f = np.arange(50.0, 401.0, 10.0)
    a = f / 50
    _, best = low_crest_phases(f, a, seed=0, draws=64)
    rng = np.random.default_rng(99)
    t = np.arange(0.0, 1.0, 1.0 / (20 * f.max()))
    typical = []
    for _ in range(20):
        y = Multisine(tuple(f), tuple(a), tuple(rng.uniform(0, 2 * np.pi, f.size))).evaluate(t)
        typical.append(np.max(np.abs(y)) / np.sqrt(np.mean(y**2)))
    assert best < np.median(typical)


def test_experiment_respects_the_limits_and_excites_what_identification_needs(experiment):
    rig = experiment.rig
    p = experiment.predicted
    assert p["max_abs_command_V"] <= 0.5 * rig.limits.u_max_V
    lo, hi = experiment.specimen.valid_range_m
    assert lo <= p["position_min_m"] and p["position_max_m"] <= hi
    assert p["max_abs_pressure_fraction"] >= 0.15  # the stroke binds first on this rig
    assert p["spool_min"] < -0.02 and p["spool_max"] > 0.02
    assert experiment.margins["gain_margin_dB"] >= 10 and experiment.margins["phase_margin_deg"] >= 60
    assert min(experiment.reference.frequencies_Hz) == 1 and max(experiment.reference.frequencies_Hz) == 40
    assert min(experiment.dither.frequencies_Hz) == 50 and max(experiment.dither.frequencies_Hz) == 400
    # The same experiment with noise passes every check of the log.
    assert check_log(run_experiment(experiment, plant="load-pressure", seed=3), rig).issues == ()


def test_experiment_file_round_trip(experiment, tmp_path):
    data = json.loads(json.dumps(experiment.to_dict()))
    back = experiment_from_dict(data)
    assert back.reference == experiment.reference and back.dither == experiment.dither
    assert back.controller == experiment.controller and back.rig == experiment.rig
    path = tmp_path / "exc.json"
    path.write_text(json.dumps(data))
    assert is_experiment_file(path) and load_experiment(path).duration_s == 0.5
    for key, value, words in (("schema", "x", "schema"), ("duration_s", -1, "duration_s"),
                              ("dither", {"frequencies_Hz": [1.0]}, "dither.amplitudes_V")):
        bad = dict(data, **{key: value})
        path.write_text(json.dumps(bad))
        with pytest.raises(ValueError, match=words):
            load_experiment(path)
    assert not is_experiment_file(tmp_path / "missing.json")


def test_the_model_plant_runs_the_same_experiment(experiment):
    log = run_experiment(experiment, plant="model", noise=False, duration_s=0.2)
    assert log.n_samples == 1000 and np.all(np.isfinite(log.pressure_Pa))
    again = run_experiment(experiment, plant="model", noise=False, duration_s=0.2)
    np.testing.assert_array_equal(log.position_m, again.position_m)


def test_options_are_validated():
    with pytest.raises(ValueError, match="duration_s"):
        ExcitationOptions(duration_s=1000)
    with pytest.raises(ValueError, match="max_command_fraction"):
        ExcitationOptions(max_command_fraction=1.5)


@pytest.mark.slow  # designs and simulates an experiment
def test_command_line_excite_errors(tmp_path, capsys):
    out = tmp_path / "exc.json"
    code = main(["--quiet", "excite", "-o", str(out), "--duration-s", "1000"])
    err = capsys.readouterr().err
    assert code == 2 and "--duration-s" in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
    code = main(["--quiet", "excite", "-o", str(tmp_path / "exc.txt")])
    assert code == 2 and ".json" in capsys.readouterr().err
    code = main(["--quiet", "excite", "-o", str(out), "--csv", str(tmp_path / "e.csv")])
    assert code == 0 and json.loads(out.read_text())["schema"] == EXPERIMENT_SCHEMA
    code = main(["--quiet", "simulate", str(out), "--log", str(out.with_suffix(".csv"))])
    assert code == 0
    code = main(["--quiet", "simulate", str(out)])
    assert code == 2 and "--log" in capsys.readouterr().err
