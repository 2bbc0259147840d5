"""Export round trip on the tiny model: train 2 steps -> export -> diffusers and SCREncoder load it."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from safetensors import safe_open
from safetensors.torch import load_file, save_file

from scr_ft.export import CHECKSUM_FILE, ExportError, export_checkpoint, verify_checksums
from tests.conftest import cli


def sha(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def unet_weights(folder: Path) -> dict[str, torch.Tensor]:
    return load_file(str(folder / "diffusion_pytorch_model.safetensors"))


def test_round_trip_pipeline_loads_and_denoises(exported, trained_run, tiny_model):
    from diffusers import StableDiffusionPipeline, UNet2DConditionModel

    for part in ("model_index.json", "unet/config.json", "unet/diffusion_pytorch_model.safetensors", "vae",
                 "text_encoder", "tokenizer", "scheduler", "scr_encoder.json", "README.md", CHECKSUM_FILE):
        assert (exported / part).exists(), part
    def generate(pipe) -> np.ndarray:
        return pipe("Robot hand open the microwave", num_inference_steps=1, height=64, width=64,
                    output_type="np", generator=torch.Generator().manual_seed(0)).images

    image = generate(StableDiffusionPipeline.from_pretrained(exported))  # unchanged: no arguments needed
    assert image.shape == (1, 64, 64, 3)
    # the same image as the base pipeline with the checkpoint's U-Net put in by hand; not the base's image
    trained = UNet2DConditionModel.from_pretrained(trained_run / "checkpoint-2", subfolder="unet")
    np.testing.assert_array_equal(image, generate(StableDiffusionPipeline.from_pretrained(tiny_model, unet=trained)))
    assert np.abs(image - generate(StableDiffusionPipeline.from_pretrained(tiny_model))).max() > 1e-3
    # the U-Net is the newest checkpoint's raw U-Net (not the EMA, not the base)
    got = unet_weights(exported / "unet")
    ckpt = unet_weights(trained_run / "checkpoint-2" / "unet")
    base = unet_weights(tiny_model / "unet")
    assert got.keys() == ckpt.keys() and all(torch.equal(got[k], ckpt[k]) for k in got)
    assert not all(torch.equal(got[k], base[k]) for k in got)


def test_frozen_parts_are_byte_copies(exported, tiny_model):
    base_files = [p.relative_to(tiny_model) for p in tiny_model.rglob("*") if p.is_file()
                  and p.relative_to(tiny_model).parts[0] != "unet"]
    assert len(base_files) >= 7
    for rel in base_files:
        assert sha(exported / rel) == sha(tiny_model / rel), rel


def test_dtype_flag_casts_only_the_unet(tmp_path, trained_run, tiny_model):
    out = tmp_path / "fp16"
    res = export_checkpoint(trained_run, out, dtype="fp16", ema=True, checkpoint=1)
    assert res.step == 1 and res.unet_source == "unet_ema"
    # the reload check's output drift: fp16 rounding (2^-11 relative) of outputs of order 1, not 0 and not more
    assert 1e-5 < res.max_abs_diff_vs_fp32 < 4e-3, res.max_abs_diff_vs_fp32  # measured 1.1e-3; bf16 gives 5.7e-3
    with safe_open(str(out / "unet" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        assert {f.get_slice(k).get_dtype() for k in f.keys()} == {"F16"}  # noqa: SIM118
    ema = unet_weights(trained_run / "checkpoint-1" / "unet_ema")
    got = unet_weights(out / "unet")
    assert all(torch.equal(got[k], ema[k].half()) for k in got)
    for rel in ("vae/diffusion_pytorch_model.safetensors", "text_encoder/model.safetensors"):
        assert sha(out / rel) == sha(tiny_model / rel)  # frozen parts keep their fp32 bytes
    assert verify_checksums(out) == []


def test_scr_encoder_json_and_encoder_from_export(exported):
    from scr_ft.encoder import SCREncoder, block_channels

    doc = json.loads((exported / "scr_encoder.json").read_text())
    assert doc["default_preset"] == "franka_kitchen" and doc["config"]["timestep"] == 0
    assert doc["presets"]["metaworld"]["timestep"] == 200 and doc["presets"]["ovmm"]["attention"]
    assert doc["config"]["layers"] == ["down_1", "down_2", "down_3", "mid"]
    enc = SCREncoder.from_pretrained(exported, verify=True, device="cpu")
    ch = block_channels(json.loads((exported / "unet" / "config.json").read_text()))
    frames = torch.rand(2, 3, 64, 80)
    assert enc(frames).shape == (2, ch["down_1"] + ch["down_2"] + ch["down_3"] + ch["mid"], 8, 8)
    assert SCREncoder.from_pretrained(exported, preset="metaworld", device="cpu").config.timestep == 200


def test_model_card(exported):
    text = (exported / "README.md").read_text()
    assert text.startswith("---\n")
    front = yaml.safe_load(text.split("---\n")[1])
    # the tiny random base is a local folder that records no hub id: the card claims no base model
    assert "base_model" not in front and "base_model_relation" not in front
    assert front["library_name"] == "diffusers"
    assert front["datasets"] == ["bridge_v2"] and front["license"] and "robotics" in front["tags"]
    assert "{{" not in text
    assert "| bridge_v2 | 4 | 16 | 100.0 % |" in text  # rows per source from manifest.json
    assert "| `learning_rate` | `0.001` |" in text and "checkpoint-2 (step 2)" in text
    assert "![training loss](loss.png)" in text and (exported / "loss.png").stat().st_size > 1000
    assert "[B, 256, 8, 8]" in text and "No probe results yet" in text
    # no folder of the training machine: the base model and run paths are cut to their names
    assert "/tmp" not in text and str(Path.home()) not in text, [ln for ln in text.splitlines() if "/tmp" in ln]
    assert "`base_model_files` | `<local>/" in text
    assert f'SCREncoder.from_pretrained("{exported.name}"' in text  # the folder, loadable beside it


def test_probe_results_reach_the_card(tmp_path, trained_run):
    probe = tmp_path / "probe.json"
    probe.write_text(json.dumps({"results": [{"task": "microwave", "success_rate": 0.4}]}))
    export_checkpoint(trained_run, tmp_path / "out", probe_results=probe, name="scr-ft-probe", preset="metaworld")
    text = (tmp_path / "out" / "README.md").read_text()
    assert "# scr-ft-probe" in text and 'from_pretrained("out"' in text  # title from --name, load path from the folder
    doc = json.loads((tmp_path / "out" / "scr_encoder.json").read_text())
    assert doc["default_preset"] == "metaworld" and doc["config"]["timestep"] == 200
    with pytest.raises(ExportError, match="--preset 'kitchen'"):
        export_checkpoint(trained_run, tmp_path / "out2", preset="kitchen")
    assert "| task | success_rate |" in text and "| microwave | 0.4 |" in text and "# scr-ft-probe" in text


def test_tampered_file_fails_verification_naming_it(tmp_path, exported, capsys):
    from scr_ft.encoder import SCREncoder

    copy = tmp_path / "copy"
    shutil.copytree(exported, copy)
    assert cli(["export", "--verify", str(copy)]) == 0
    weights = copy / "vae" / "diffusion_pytorch_model.safetensors"
    data = bytearray(weights.read_bytes())
    data[-1] ^= 0xFF
    weights.write_bytes(bytes(data))
    (copy / "unet" / "extra.txt").write_text("x")
    problems = verify_checksums(copy)
    assert any(p.startswith("vae/diffusion_pytorch_model.safetensors: sha256 differs") for p in problems)
    assert any(p.startswith("unet/extra.txt: not listed") for p in problems)
    capsys.readouterr()
    assert cli(["export", "--verify", str(copy)]) == 2
    assert "vae/diffusion_pytorch_model.safetensors: sha256 differs" in capsys.readouterr().err
    with pytest.raises(ValueError, match="vae/diffusion_pytorch_model.safetensors"):
        SCREncoder.from_pretrained(copy, verify=True)
    (copy / "scheduler" / "scheduler_config.json").unlink()
    assert "scheduler/scheduler_config.json: missing" in verify_checksums(copy)


def test_failed_reload_check_keeps_what_the_user_had(tmp_path, trained_run, monkeypatch):
    import scr_ft.encoder.config as enc_config

    out = tmp_path / "existing"
    out.mkdir()
    (out / "mine.txt").write_text("keep me")
    real = enc_config.write_encoder_file

    def corrupt_then_write(folder, preset, trained_with=None):  # after the U-Net was saved: damage one tensor
        path = Path(folder) / "unet" / "diffusion_pytorch_model.safetensors"
        state = load_file(str(path))
        state["conv_in.bias"] = state["conv_in.bias"] + 1
        save_file(state, str(path), metadata={"format": "pt"})
        return real(folder, preset, trained_with)

    monkeypatch.setattr(enc_config, "write_encoder_file", corrupt_then_write)
    with pytest.raises(ExportError, match=r"1 tensor\(s\) differ \(e.g. \['conv_in.bias'\]\)"):
        export_checkpoint(trained_run, out, overwrite=True)
    assert [p.name for p in out.iterdir()] == ["mine.txt"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["existing"]  # no temporary folder left


def test_cli_export_errors_and_overwrite(tmp_path, trained_run, capsys):
    out = tmp_path / "cli_out"
    assert cli(["export", str(trained_run), "--out", str(out), "--checkpoint", "1"]) == 0
    assert "step 1" in capsys.readouterr().out
    before = sha(out / "unet" / "diffusion_pytorch_model.safetensors")
    assert cli(["export", str(trained_run), "--out", str(out)]) == 2
    assert "exists" in capsys.readouterr().err
    assert cli(["export", str(trained_run), "--out", str(out), "--overwrite"]) == 0
    assert sha(out / "unet" / "diffusion_pytorch_model.safetensors") != before  # now step 2
    assert cli(["export", str(trained_run), "--out", str(tmp_path / "x"), "--checkpoint", "99"]) == 2
    err = capsys.readouterr().err
    assert "--checkpoint 99: not in" in err and "(has 1, 2)" in err
    assert cli(["export", str(trained_run / "checkpoint-1"), "--out", str(tmp_path / "y")]) == 0
    assert not (tmp_path / "x").exists()


def test_attention_cli_writes_overlay(tmp_path, exported, capsys):
    import cv2
    import numpy as np

    frame = tmp_path / "frame.jpg"
    yy, xx = np.mgrid[0:120, 0:160]
    cv2.imwrite(str(frame), np.stack([xx % 255, yy * 2, (xx + yy) % 255], -1).astype(np.uint8))
    out = tmp_path / "attn.png"
    rc = cli(["attention", str(exported), str(frame), "--prompt", "Robot hand open the microwave",
              "--out", str(out), "--device", "cpu"])
    assert rc == 0 and "5 word map(s)" in capsys.readouterr().out
    img = cv2.imread(str(out))
    assert img.shape == (64, 6 * 64, 3)  # the image + one overlay per word, at the export's trained 64 px
    assert not np.array_equal(img[:, 64:128], img[:, 128:192])
    assert cli(["attention", str(exported), str(frame), "--prompt", "open it", "--word", "kettle",
                "--out", str(out), "--device", "cpu"]) == 2


def _front(folder: Path) -> dict:
    text = (folder / "README.md").read_text()
    assert text.startswith("---\n")
    return yaml.safe_load(text.split("---\n")[1])


def test_card_base_model_is_what_the_user_said_and_values_cannot_add_keys(trained_run, tmp_path):
    out = tmp_path / "named"
    export_checkpoint(trained_run, out, base_model_id="our-lab/sd15-mirror", license="mit\nbase_model: evil")
    front = _front(out)
    assert front["base_model"] == "our-lab/sd15-mirror" and front["base_model_relation"] == "finetune"
    # a value holding a newline stays one value (the front matter is written by a YAML emitter)
    assert front["license"] == "mit\nbase_model: evil" or front["license"][0] == "mit\nbase_model: evil"
    assert list(front) == ["base_model", "base_model_relation", "library_name", "pipeline_tag", "license",
                           "datasets", "tags"]


def test_base_model_recorded_by_the_folder(tmp_path):
    from scr_ft.export.export import recorded_base_id

    snap = tmp_path / "hub" / "models--runwayml--stable-diffusion-v1-5" / "snapshots" / "abc123"
    snap.mkdir(parents=True)
    assert recorded_base_id(str(snap), snap) == "runwayml/stable-diffusion-v1-5"
    plain = tmp_path / "plain"
    plain.mkdir()
    (plain / "model_index.json").write_text(json.dumps({"_class_name": "StableDiffusionPipeline"}))
    assert recorded_base_id(str(plain), plain) is None  # nothing recorded: no guess
    (plain / "model_index.json").write_text(json.dumps({"_name_or_path": "org/base-model"}))
    assert recorded_base_id(str(plain), plain) == "org/base-model"
    assert recorded_base_id("org/hub-id", plain) == "org/hub-id"


def _run_with_data(trained_run: Path, tmp_path: Path, data: str) -> Path:
    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    doc = json.loads((run / "run.json").read_text())
    doc["config"]["data"] = data
    (run / "run.json").write_text(json.dumps(doc))
    return run


def test_export_refuses_a_manifest_whose_licence_counts_disagree(trained_run, tmp_path):
    manifest = tmp_path / "manifest"
    shutil.copytree(json.loads((trained_run / "run.json").read_text())["config"]["data"], manifest)
    summary = json.loads((manifest / "manifest.json").read_text())
    summary["licenses"] = {"CC-BY-4.0": summary["total_rows"]}  # the shards say otherwise
    (manifest / "manifest.json").write_text(json.dumps(summary))
    with pytest.raises(ExportError, match="licence counts disagree.*CC-BY-4.0"):
        export_checkpoint(_run_with_data(trained_run, tmp_path, str(manifest)), tmp_path / "out")
    assert not (tmp_path / "out").exists()


def test_export_says_so_when_the_data_summary_cannot_be_read(trained_run, tmp_path):
    from tests.remote_servers import free_port

    out = tmp_path / "out"
    export_checkpoint(_run_with_data(trained_run, tmp_path, f"http://127.0.0.1:{free_port()}/m"), out)
    text = (out / "README.md").read_text()
    assert "could not be read at export time" in text and "licences of the training data are unknown" in text
