"""The LeRobot policy `scr` (plugins/lerobot_policy_scr) end to end in lerobot's own environment.

The probe's scripted demos become a LeRobot v3.0 dataset (`scr-ft probe-demos --format lerobot`),
`lerobot-train --policy.type=scr --policy.encoder=<tiny export>` trains 3 steps on CPU offline and saves, the
checkpoint reloads (`SCRPolicy.from_pretrained`, as `--policy.path` loads it, and `lerobot-train
--policy.path=CKPT` itself for a step at learning rate 0) with the same actions, errors name the
wrong export or camera, and `scr-ft probe --policy CHECKPOINT` evaluates it in the kitchen on the probe's
episodes, beside `scr-ft probe EXPORT` on the same demos (`scr-ft compare`). These are the
commands of docs/integrations.md's LeRobot section. Skipped without the lerobot env
(SCR_FT_LEROBOT_PYTHON, as tests/sources/test_lerobot_source.py), or without the probe's simulator.
"""

from __future__ import annotations

import json
import os
import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LEROBOT_PYTHON = Path(os.environ.get("SCR_FT_LEROBOT_PYTHON", REPO / ".venv-lerobot" / "bin" / "python"))


def _in_lerobot_env(*args: str, timeout: int = 1200) -> subprocess.CompletedProcess:
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "PYTHONPATH": str(REPO)}
    env.pop("VIRTUAL_ENV", None)
    return subprocess.run([str(LEROBOT_PYTHON), *args], env=env, cwd=REPO, capture_output=True, text=True,
                          timeout=timeout, check=False)


def _plugin_installed() -> bool:
    if not LEROBOT_PYTHON.exists():
        return False
    proc = _in_lerobot_env("-c", "import importlib.metadata as m; m.distribution('lerobot_policy_scr')", timeout=120)
    return proc.returncode == 0


@pytest.mark.slow  # lerobot-train and a closed-loop evaluation in lerobot's environment, in subprocesses
@pytest.mark.skipif(not LEROBOT_PYTHON.exists(),
                    reason=f"no lerobot environment at {LEROBOT_PYTHON}: bash scripts/setup_lerobot_env.sh (CI builds it)")
def test_lerobot_trains_saves_reloads_and_evaluates_the_scr_policy(exported, tmp_path):
    from scr_ft.probe.envs.kitchen import sim_available

    if sim_available() is not None:
        pytest.skip(f"needs the probe's simulator: {sim_available()}")
    if not _plugin_installed():
        pytest.fail(f"{LEROBOT_PYTHON}: lerobot_policy_scr is not installed there; bash scripts/setup_lerobot_env.sh "
                    "installs plugins/lerobot_policy_scr")
    demos, dataset = tmp_path / "demos", tmp_path / "lerobot_demos"
    proc = _in_lerobot_env("-m", "scr_ft.cli", *["probe-demos", "--tasks", "light_on", "--cameras", "left",
                                                 "--demos-per-task", "3", "--image-size", "128", "--format", "lerobot",
                                                 "--out", str(dataset), "--demos-dir", str(demos),
                                                 "--repo-id", "scr-ft/light_on", "--quiet"])
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-4000:]
    info = json.loads((dataset / "meta" / "info.json").read_text())
    assert info["codebase_version"] == "v3.0" and info["total_episodes"] == 3
    assert "observation.images.left" in info["features"] and info["features"]["observation.state"]["shape"] == [24]

    out = tmp_path / "roundtrip"
    out.mkdir()
    proc = _in_lerobot_env("tests/lerobot_env/scr_policy_roundtrip.py", str(out), str(exported), str(dataset),
                           "scr-ft/light_on")
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-6000:]
    facts = json.loads((out / "facts.json").read_text())
    assert facts["train_rc"] == 0, facts.get("train_tail")
    assert len(facts["train_log"]) == 3 and "step:3 " in facts["train_log"][-1]  # three logged steps
    ckpt = Path(facts["checkpoint"])
    assert {"config.json", "model.safetensors", "policy_preprocessor.json", "policy_postprocessor.json",
            "train_config.json"} <= set(facts["checkpoint_files"])
    cfg = facts["config"]
    assert cfg["type"] == "scr" and cfg["encoder"] == str(exported) and len(cfg["encoder_fingerprint"]) == 16
    assert list(cfg["input_features"]) == ["observation.images.left", "observation.state"]
    # the checkpoint holds the heads and the MLP; the frozen SD parts come from the export
    assert facts["saved_keys"] and all(k.startswith(("backbone.", "mlp.")) for k in facts["saved_keys"])
    assert not any(part in k for k in facts["saved_keys"] for part in ("unet", "vae", "text_encoder"))
    assert facts["reload_weights_equal_saved"] and facts["reload_same_actions"]
    assert facts["action_shape"] == [4, 1, 9]
    assert facts["path_train_rc"] == 0, facts.get("path_train_tail")  # lerobot-train --policy.path=CKPT
    assert facts["path_train_same_weights"] and facts["path_train_same_actions"]
    again = facts["path_train_config"]
    assert again["type"] == "scr" and again["encoder"] == str(exported)
    assert again["encoder_fingerprint"] == cfg["encoder_fingerprint"] and again["optimizer_lr"] == 0
    assert facts["frozen_unchanged"] and facts["trainable_params"] > 0
    assert facts["cache_misses_hits"] == [8, 8] and facts["cache_max_rel_err"] < 1e-2  # float16 maps
    assert facts["trained_vs_initial_max_diff"] > 0 and facts["original_vs_reloaded_max_diff"] == 0.0
    assert str(exported) in facts["wrong_export_error"] and "fingerprint" in facts["wrong_export_error"]
    assert "observation.images.left" in facts["missing_camera_error"]
    assert f"policy.encoder={tmp_path / 'roundtrip' / 'no_such_export'}" in facts["bad_export_error"]

    # closed loop: the LeRobot policy on the probe's episodes, then the probe's own BC on the same export and demos
    policy_out, probe_out = tmp_path / "probe_policy", tmp_path / "probe_bc"
    settings = ["tasks=[light_on]", "cameras=[left]", "image_size=128", "eval_episodes=2", "horizon=12",
                "video_episodes=0", "parallel_envs=2", "env_workers=0"]
    proc = _in_lerobot_env("-m", "scr_ft.cli", *["probe", "--policy", str(ckpt), "--quick", "--out", str(policy_out)],
                           *settings)
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-6000:]
    assert "| lerobot-scr |" in proc.stdout and "light_on left: success" in proc.stdout
    doc = json.loads((policy_out / "results.json").read_text())
    assert doc["config"]["eval_episodes"] == 2 and doc["config"]["horizon"] == 12
    assert doc["encoders"][0]["encoder"] == str(exported) and doc["encoders"][0]["kind"] == "lerobot:scr"
    [run] = doc["runs"]
    assert run["task"] == "light_on" and run["camera"] == "left" and run["best_success"] in (0.0, 0.5, 1.0)
    assert (policy_out / "results.md").read_text().count("| lerobot-scr |") == 1

    from tests.conftest import cli

    assert cli(["probe", str(exported), "--quick", "--out", str(probe_out), "--demos-dir", str(demos),
                "epochs=2", "eval_every=2", "seeds=[0]", "demos_per_task=3", *settings]) == 0
    assert cli(["compare", str(probe_out), str(policy_out), "--out", str(tmp_path / "compare")]) == 0
    rows = json.loads((tmp_path / "compare" / "compare.json").read_text())
    labels = json.dumps(rows)
    assert "lerobot-scr" in labels and '"scr"' in labels
