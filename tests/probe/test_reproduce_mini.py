"""`scr-ft reproduce --mini` end to end at a toy size: the gate stops an instrument that learnt nothing,
and a run that goes on writes the seven arms and the paired differences."""

from __future__ import annotations

import json

import numpy as np
import pytest

from scr_ft.commands.reproduce import LABELS, GateFailed, MiniConfig, reproduce_mini, verdict


@pytest.mark.slow
def test_reproduce_mini_gates_then_probes_base_finetuned_and_control(tmp_path, monkeypatch):
    out = tmp_path / "mini"
    toy = {"broad_images": 24, "image_size": 64, "base_steps": 2, "finetune_steps": 1, "batch_size": 4,
           "validation_rows": 4, "train_tasks": ("light_on",), "train_demos_per_task": 1,
           # seed chunks of one, stopped by the s.e. rule (3-step episodes never succeed: s.e. 0) at the second
           "seeds": 3, "seed_chunk": 1, "target_se": 0.04, "reference_seeds": 1,
           "probe_overrides": {"demos_per_task": 2, "epochs": 2, "eval_every": 2, "eval_episodes": 1,
                               "parallel_envs": 1, "horizon": 3, "video_episodes": 0}}
    # 2 steps from random init learn nothing: the gate stops before any probing, and says by how much
    with pytest.raises(GateFailed, match="floor"):
        reproduce_mini(out, MiniConfig(**toy, gate="enforce"), progress=False)
    gate = json.loads((out / "gate.json").read_text())
    assert not gate["passed"] and gate["arms"]["base"]["ratio"] > 0.9 and not (out / "probe").exists()
    # the same runs (kept), gate reported only: every arm is probed on the same episodes
    doc = reproduce_mini(out, MiniConfig(**toy, gate="report", resume=True), progress=False)
    assert list(doc["summary"]) == list(LABELS) and doc["gate"]["arms"] == gate["arms"]
    runs = json.loads((out / "probe" / "results.json").read_text())["runs"]

    assert [q["seeds"] for q in doc["sequence"]] == [1, 2]  # the rule reads from the second chunk, then stops
    assert doc["episodes"]["base"] == 2 and doc["episodes"]["random"] == 1 and not doc["resumed"]

    def per_seed(label):
        seeds = (0, 1) if label in ("base", "fine-tuned", "control") else (0,)
        assert sorted({r["seed"] for r in runs if r["encoder"] == label}) == list(seeds)
        return np.array([np.mean([r["best_success"] for r in runs if r["encoder"] == label and r["seed"] == s])
                         for s in seeds])

    for label, v in doc["summary"].items():
        assert v["mean"] == pytest.approx(per_seed(label).mean())
    for a, b in (("fine-tuned", "base"), ("control", "base")):
        d = per_seed(a) - per_seed(b)
        got = doc["paired"][f"{a}-{b}"]
        assert got["paired"] and got["mean"] == pytest.approx(d.mean())
        assert got["se"] == pytest.approx(d.std(ddof=1) / 2 ** 0.5)
    assert json.loads((out / "results.json").read_text())["paired"] == doc["paired"]
    # a rerun with --resume keeps every finished probe unit (3 arms x 2 chunks + 4 references), and
    # loads no encoder for them
    from scr_ft.probe.features import FeatureEncoder

    monkeypatch.setattr(FeatureEncoder, "__init__", lambda *a, **k: pytest.fail("an encoder was loaded"))
    again = reproduce_mini(out, MiniConfig(**toy, gate="report", resume=True), progress=False)
    monkeypatch.undo()
    assert again["resumed"]["units"] == 10 and again["summary"] == doc["summary"]
    assert "resumed: 10 probe units" in (out / "results.md").read_text()
    for name in ("results.png", "loss_base.png", "loss_fine-tuned.png", "loss_control.png"):
        assert (out / name).read_bytes()[:4] == b"\x89PNG"
    assert "| fine-tuned-base |" in (out / "results.md").read_text()
    assert doc["verdict"] == verdict(doc["paired"]["fine-tuned-base"]) and doc["verdict"] in (out / "results.md").read_text()
    # the fine-tuning frames hold neither the probe's task nor its camera; broad captions are templated
    from scr_ft.manifest import Manifest

    robot = {r["caption"] for r in Manifest(out / "manifests" / "robot").rows(["caption"])}
    assert robot == {"Robot hand turn on the light switch"}
    demos = json.loads((out / "train_demos" / "demos.json").read_text())["config"]
    assert "left" not in demos["cameras"] and "knob_on" not in demos["tasks"]
    broad = {r["caption"] for r in Manifest(out / "manifests" / "broad").rows(["caption"])}
    assert len(broad) > 3 and not any("Robot" in c for c in broad)
    # the control's broad images are others than the base's
    base_ids = {r["clip_id"] for r in Manifest(out / "manifests" / "broad").rows(["clip_id"])}
    more_ids = {r["clip_id"] for r in Manifest(out / "manifests" / "broad_more").rows(["clip_id"])}
    assert base_ids and more_ids and not base_ids & more_ids


def test_fine_tuning_data_may_not_hold_the_probes_task_or_camera(tmp_path):
    with pytest.raises(ValueError, match="knob_on"):
        reproduce_mini(tmp_path, MiniConfig(train_tasks=("knob_on",)), progress=False)


@pytest.mark.parametrize(("mean", "se", "reading"), [(0.05, 0.02, "fine-tuning helps"), (-0.05, 0.02, "fine-tuning hurts"),
                                                   (0.039, 0.02, "no difference detected"),
                                                   (-0.108, 0.070, "no difference detected"),
                                                   (0.0, 0.0, "no difference detected")])
def test_the_pre_registered_rule_reads_two_paired_standard_errors(mean, se, reading):
    assert verdict({"mean": mean, "se": se}) == reading


def test_seed_settings_are_checked_by_name(tmp_path):
    with pytest.raises(ValueError, match="seed_chunk") as err:
        reproduce_mini(tmp_path, MiniConfig(seed_chunk=0, target_se=-1.0), progress=False)
    assert "target_se" in str(err.value) and not any(tmp_path.iterdir())


def test_every_stage_config_comes_from_the_one_mini_config(tmp_path):
    """The recipes, the fine-tuning demos, training and the probe read their settings from MiniConfig:
    the demos are rendered at the side the robot manifest stores (no upsampling), training takes the
    manifest's side, and the demos move with the probe's kitchen."""
    cfg = MiniConfig.quick(image_size=96)
    probe = cfg.probe_config(tmp_path)
    demos = cfg.demo_config(probe)
    assert {cfg.recipe(name).image_size for name in ("broad", "broad_more", "robot")} == {96}
    assert demos.image_size == 96 != probe.image_size and demos.scene_shift == probe.scene_shift > 0
    assert demos.cameras == cfg.train_cameras and demos.per_task == cfg.train_demos_per_task
    assert probe.encoder_resolution == 96
    train = cfg.train_config(tmp_path, "base", tmp_path / "tiny_model", "broad", 5, 1e-3)
    assert train.resolution is None and train.data == str(tmp_path / "manifests" / "broad")


def test_quick_leaves_rows_to_train_on_and_held_out_rows_are_checked():
    quick = MiniConfig.quick()
    robot_rows = len(quick.train_tasks) * quick.train_demos_per_task * len(quick.train_cameras) * 4
    assert 0 < quick.validation_rows < robot_rows  # `--quick` exited 2 when it held all 16 robot rows out
    assert quick.problems() == []
    bad = MiniConfig.quick(validation_rows=robot_rows)
    assert any(p.startswith("validation_rows:") and "robot manifest's 16 rows" in p for p in bad.problems())


@pytest.mark.slow  # the documented command itself (README / docs/miniature.md): minutes
def test_documented_reproduce_mini_quick_runs(tmp_path, capsys):
    from tests.conftest import cli

    out = tmp_path / "mini"
    assert cli(["reproduce", "--mini", out, "--quick"]) == 0, capsys.readouterr().err[-2000:]
    doc = json.loads((out / "results.json").read_text())
    assert list(doc["summary"]) == list(LABELS) and "fine-tuned-base" in doc["paired"]
