"""Run inside the lerobot environment by tests/policy/test_lerobot_policy.py:

    python tests/lerobot_env/scr_policy_roundtrip.py OUT EXPORT LEROBOT_DATASET REPO_ID

1. `lerobot-train --policy.type=scr --policy.encoder=EXPORT` for 3 steps on CPU, offline: the
   checkpoint it saves, its config (encoder, fingerprint) and its weights (heads + MLP, no SD part).
2. The checkpoint loaded twice, as `SCRPolicy.from_pretrained` and as `--policy.path` loads it
   (PreTrainedConfig.from_pretrained -> make_policy): both equal the saved tensors, same actions;
   then `lerobot-train --policy.path=CKPT --policy.optimizer_lr=0` for a step: its checkpoint holds
   the same tensors and gives the same actions.
3. A policy trained here by hand for 2 steps (the original), saved and reloaded: the same actions;
   its feature cache encodes the batch's frames at the first step and serves them at the second.
4. Errors: another export's fingerprint, an export folder that does not exist, a batch without the
   policy's camera.
Writes OUT/facts.json for the calling test.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

os.environ["HF_HUB_OFFLINE"] = "1"  # nothing may come from the hub

import torch
from lerobot.configs.policies import PreTrainedConfig
from lerobot.datasets.lerobot_dataset import LeRobotDataset
from lerobot.policies.factory import make_policy, make_pre_post_processors
from lerobot_policy_scr.configuration_scr import SCRConfig
from lerobot_policy_scr.modeling_scr import SCRPolicy
from safetensors.torch import load_file


def batch_of(dataset, pre, n: int = 4) -> dict:
    items = [dataset[i] for i in range(n)]
    batch = {k: torch.stack([it[k] for it in items]) for k in items[0] if isinstance(items[0][k], torch.Tensor)}
    return pre(batch)


def main(out: str, export: str, root: str, repo_id: str) -> None:
    out_dir = Path(out)
    facts: dict = {}
    bin_dir = Path(sys.executable).parent
    train_out = out_dir / "train"
    # --dataset.video_backend=pyav: lerobot's default decoder, torchcodec, needs the system's FFmpeg libraries
    # (libavutil.so.56-60); PyAV's wheel brings its own
    cmd = [str(bin_dir / "lerobot-train"), "--policy.type=scr", f"--policy.encoder={export}", "--policy.device=cpu",
           "--policy.push_to_hub=false", f"--dataset.root={root}", f"--dataset.repo_id={repo_id}",
           "--dataset.video_backend=pyav", "--steps=3",
           "--batch_size=2", "--num_workers=0", "--save_freq=3", "--log_freq=1", "--eval_freq=0",
           "--wandb.enable=false", f"--output_dir={train_out}"]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
    facts["train_seconds"] = time.perf_counter() - t0
    facts["train_rc"] = proc.returncode
    facts["train_log"] = [line for line in (proc.stdout + proc.stderr).splitlines() if "step:" in line][-5:]
    if proc.returncode != 0:
        facts["train_tail"] = (proc.stdout + proc.stderr)[-4000:]
        (out_dir / "facts.json").write_text(json.dumps(facts, indent=1))
        return
    ckpt = train_out / "checkpoints" / "last" / "pretrained_model"
    facts["checkpoint"] = str(ckpt)
    facts["checkpoint_files"] = sorted(p.name for p in ckpt.iterdir())
    facts["config"] = json.loads((ckpt / "config.json").read_text())
    saved = load_file(str(ckpt / "model.safetensors"))
    facts["saved_keys"] = sorted(saved)

    dataset = LeRobotDataset(repo_id, root=root, video_backend="pyav")  # as the lerobot-train above
    # as SCRPolicy.from_pretrained
    direct = SCRPolicy.from_pretrained(str(ckpt))
    # as `--policy.path=CKPT` does: the saved config, then make_policy with pretrained_path set
    cfg = PreTrainedConfig.from_pretrained(str(ckpt))
    cfg.pretrained_path = ckpt
    via_path = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, pretrained_path=str(ckpt))
    batch = batch_of(dataset, pre)
    a1, a2 = post(direct.predict_action_chunk(batch)), post(via_path.predict_action_chunk(batch))
    facts["reload_same_actions"] = bool(torch.equal(a1, a2))
    facts["reload_weights_equal_saved"] = all(torch.equal(direct.state_dict()[k], v) for k, v in saved.items()) \
        and all(torch.equal(via_path.state_dict()[k], v) for k, v in saved.items())
    facts["action_shape"] = list(a1.shape)

    # `lerobot-train --policy.path=CKPT` itself: one more step at learning rate 0 (a --policy.* override of the
    # saved config), so the checkpoint it saves must hold the same weights and give the same actions
    again_out = out_dir / "train_again"
    proc = subprocess.run([str(bin_dir / "lerobot-train"), f"--policy.path={ckpt}", "--policy.optimizer_lr=0",
                           *[a for a in cmd[1:] if not a.startswith(("--policy.", "--output_dir", "--steps",
                                                                      "--save_freq"))],
                           "--policy.push_to_hub=false", "--steps=1", "--save_freq=1", f"--output_dir={again_out}"],
                          capture_output=True, text=True, check=False)
    facts["path_train_rc"] = proc.returncode
    if proc.returncode != 0:
        facts["path_train_tail"] = (proc.stdout + proc.stderr)[-4000:]
    else:
        again = again_out / "checkpoints" / "last" / "pretrained_model"
        resaved = load_file(str(again / "model.safetensors"))
        facts["path_train_same_weights"] = sorted(resaved) == sorted(saved) and \
            all(torch.equal(resaved[k], v) for k, v in saved.items())
        facts["path_train_config"] = json.loads((again / "config.json").read_text())
        facts["path_train_same_actions"] = bool(torch.equal(post(SCRPolicy.from_pretrained(str(again))
                                                                 .predict_action_chunk(batch)), a1))

    # the original: trained here, saved, reloaded
    cfg = SCRConfig(encoder=export, device="cpu", feature_cache=str(out_dir / "feature_cache"))
    policy = make_policy(cfg, ds_meta=dataset.meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=dataset.meta.stats)
    train_batch = batch_of(dataset, pre, 8)
    train_batch["action"] = train_batch["action"].unsqueeze(1)  # as the chunked dataset gives it
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    frozen_before = {k: v.clone() for k, v in policy.backbone.named_parameters() if not v.requires_grad}
    initial = policy.predict_action_chunk(batch_of(dataset, pre))
    policy.train()
    for _ in range(2):
        loss, _ = policy.forward(train_batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
    # the feature cache: the first step encoded the 8 frames, the second read them back
    facts["cache_misses_hits"] = [policy.cache.misses, policy.cache.hits]
    with torch.no_grad():
        fresh = policy.backbone.features(policy.camera_images(train_batch))
    cached = torch.from_numpy(policy.cache.maps[train_batch["index"].numpy()].astype("float32"))
    facts["cache_max_rel_err"] = float((cached - fresh).abs().max() / fresh.abs().max())
    facts["frozen_unchanged"] = all(torch.equal(v, dict(policy.backbone.named_parameters())[k])
                                    for k, v in frozen_before.items()) and len(frozen_before) > 0
    facts["trainable_params"] = sum(p.numel() for p in policy.get_optim_params())
    batch = batch_of(dataset, pre)
    original = policy.predict_action_chunk(batch)
    saved_dir = out_dir / "saved"
    policy.save_pretrained(saved_dir)
    reloaded = SCRPolicy.from_pretrained(str(saved_dir))
    facts["original_vs_reloaded_max_diff"] = float((reloaded.predict_action_chunk(batch) - original).abs().max())
    facts["trained_vs_initial_max_diff"] = float((original - initial).abs().max())  # the check above can fail

    # errors that name what is wrong
    doc = json.loads((saved_dir / "config.json").read_text())
    doc["encoder_fingerprint"] = "0123456789abcdef"
    (saved_dir / "config.json").write_text(json.dumps(doc))
    try:
        SCRPolicy.from_pretrained(str(saved_dir))
        facts["wrong_export_error"] = None
    except ValueError as e:
        facts["wrong_export_error"] = str(e)
    try:
        make_policy(SCRConfig(encoder=str(out_dir / "no_such_export"), device="cpu"), ds_meta=dataset.meta)
        facts["bad_export_error"] = None
    except ValueError as e:
        facts["bad_export_error"] = str(e)
    try:
        reloaded.predict_action_chunk({k: v for k, v in batch.items() if not k.startswith("observation.images")})
        facts["missing_camera_error"] = None
    except KeyError as e:
        facts["missing_camera_error"] = str(e)
    (out_dir / "facts.json").write_text(json.dumps(facts, indent=1))


if __name__ == "__main__":
    main(*sys.argv[1:5])
