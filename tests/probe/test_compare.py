"""`scr-ft compare`: paired differences where the evaluation matches, against a hand computation."""

from __future__ import annotations

import json

import pytest

from scr_ft.probe.compare import compare
from tests.conftest import cli

EVAL = {"suite": "franka-kitchen", "tasks": ["knob_on", "light_on"], "cameras": ["left"], "eval_episodes": 20,
        "horizon": 120, "scene_shift": 0.05, "demos_per_task": 20, "image_size": 64, "seeds": [0, 1, 2]}


def _results(path, successes: dict[str, dict[int, tuple[float, float]]], **config):
    """results.json with per (encoder, seed) the best success of the two tasks."""
    runs = [{"encoder": enc, "task": task, "camera": "left", "seed": seed, "best_success": value, "best_epoch": 100,
             "history": []}
            for enc, seeds in successes.items() for seed, pair in seeds.items()
            for task, value in zip(EVAL["tasks"], pair)]
    path.mkdir(parents=True, exist_ok=True)
    doc = {"config": {**EVAL, **config}, "encoders": [{"name": e} for e in successes], "runs": runs}
    (path / "results.json").write_text(json.dumps(doc))
    return path / "results.json"


def test_paired_difference_and_se_match_a_hand_computation(tmp_path):
    base = _results(tmp_path / "base", {"base": {0: (0.5, 0.3), 1: (0.2, 0.2), 2: (0.6, 0.4)}})
    tuned = _results(tmp_path / "ft", {"fine-tuned": {0: (0.6, 0.4), 1: (0.4, 0.2), 2: (0.6, 0.6)}})
    other = _results(tmp_path / "other", {"other": {0: (0.7, 0.7), 1: (0.5, 0.5), 2: (0.6, 0.6)}}, eval_episodes=10)
    doc = compare([base, tuned, other])
    rows = {r["label"]: r for r in doc["entries"]}
    # per seed (mean of two tasks): base 0.4, 0.2, 0.5; fine-tuned 0.5, 0.3, 0.6 -> d = 0.1, 0.1, 0.1 + (0, 0, 0.0)
    # hand: d = (0.1, 0.1, 0.1) -> mean 0.1, s.e. 0
    d = rows["fine-tuned"]["vs_baseline"]
    assert d["paired"] and d["diff"] == pytest.approx(0.1) and d["se"] == pytest.approx(0.0, abs=1e-12)
    # another evaluation (10 episodes): unpaired, s.e. = sqrt(se_a^2 + se_b^2)
    o = rows["other"]["vs_baseline"]
    assert not o["paired"] and "eval_episodes" in o["why_unpaired"]
    # other per seed 0.7, 0.5, 0.6: mean 0.6, sd 0.1, se 0.1/sqrt(3); base 0.4, 0.2, 0.5: sd 0.152753, se /sqrt(3)
    assert o["diff"] == pytest.approx(0.6 - 11 / 30)
    assert o["se"] == pytest.approx(((0.1 ** 2 + 0.15275252 ** 2) / 3) ** 0.5, rel=1e-6)
    assert rows["base"]["se"] == pytest.approx(0.15275252 / 3 ** 0.5, rel=1e-6)


def test_paired_se_is_the_sd_of_the_per_seed_differences(tmp_path):
    one = _results(tmp_path / "a", {"base": {0: (0.2, 0.2), 1: (0.5, 0.5), 2: (0.8, 0.8)},
                                    "fine-tuned": {0: (0.3, 0.3), 1: (0.5, 0.5), 2: (1.0, 1.0)}})
    d = compare([one], baseline="base")["entries"][1]["vs_baseline"]
    # d = 0.1, 0.0, 0.2: mean 0.1, sd 0.1, s.e. 0.1 / sqrt(3); unpaired it would be ~0.19
    assert d["paired"] and d["seeds"] == [0, 1, 2]
    assert d["diff"] == pytest.approx(0.1) and d["se"] == pytest.approx(0.1 / 3 ** 0.5)


def test_compare_command_writes_table_and_chart(tmp_path, capsys):
    a = _results(tmp_path / "a", {"base": {0: (0.2, 0.2), 1: (0.5, 0.5)}})
    _results(tmp_path / "b", {"base": {0: (0.4, 0.2), 1: (0.5, 0.7)}})  # given as its folder
    assert cli(["compare", str(a), str(tmp_path / "b"), "--out", str(tmp_path / "c")]) == 0
    out = capsys.readouterr().out
    assert "| a/base |" in out and "| b/base |" in out and "+10.0" in out
    assert (tmp_path / "c" / "compare.png").stat().st_size > 0
    assert json.loads((tmp_path / "c" / "compare.json").read_text())["baseline"] == "a/base"
    assert cli(["compare", str(a), "--baseline", "nope"]) == 2
    assert "--baseline 'nope'" in capsys.readouterr().err
    (tmp_path / "bad.json").write_text("{}")
    assert cli(["compare", str(tmp_path / "bad.json")]) == 2
    assert "bad.json" in capsys.readouterr().err
