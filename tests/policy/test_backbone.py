"""SCRBackbone's contract: shapes per preset and camera count, input forms, the same features as SCREncoder,
dtype/device moves, frozen encoder vs trainable head, state_dict round trip, errors that name what is wrong."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

from scr_ft.encoder import SCREncoder
from scr_ft.encoder.head import compression_head
from scr_ft.policy import SCRBackbone, make_backbone

ROOT = Path(__file__).resolve().parents[2]


def _chw(frames_uint8: np.ndarray) -> torch.Tensor:
    """uint8 [..., H, W, 3] -> float [..., 3, H, W] in [0, 1]."""
    t = torch.from_numpy(frames_uint8).float() / 255.0
    return t.movedim(-1, -3).contiguous()


@pytest.mark.parametrize("preset, dim", [("franka_kitchen", 2048), ("metaworld", 3072),
                                         ("referring_expressions", 8192)])
def test_output_shapes_per_preset_and_camera_count(exported, frames, preset, dim):
    one = SCRBackbone(exported, preset, device="cpu")
    enc = one.encoder
    c, s = enc.out_channels, enc.config.spatial_size
    assert enc.config.resolution == 64  # the export's presets encode at its trained side
    assert one.output_shape == (dim,) and one.head_dim == dim
    assert one(frames[:, 0]).shape == (2, dim)
    three = SCRBackbone(enc, cameras=3)
    assert three.output_shape == (3 * dim,)
    out = three(frames)
    assert out.shape == (2, 3 * dim) and torch.isfinite(out).all()
    maps = three.features(frames)
    assert maps.shape == (2, 3, c, s, s)
    # head="none": the frozen maps, cameras on channels
    raw1, raw3 = SCRBackbone(enc, head="none"), SCRBackbone(enc, cameras=3, head="none")
    assert raw1.output_shape == (c, s, s) and raw1(frames[:, 0]).shape == (2, c, s, s)
    assert raw3.output_shape == (3 * c, s, s)
    assert torch.equal(raw3(frames), maps.flatten(1, 2))
    assert list(raw3.state_dict()) == []


def test_compression_dim_is_fitted_and_head_norms(enc64, frames):
    b = SCRBackbone(enc64, cameras=2, compression_dim=100, head_norm="batch")
    assert b.head_dim == 64 and b.output_shape == (128,)  # 100 -> a multiple of the 8 x 8 grid
    assert [type(m) for m in b.heads[0]] == [nn.Conv2d, nn.BatchNorm2d, nn.ReLU, nn.Flatten]
    shared = SCRBackbone(enc64, cameras=2, shared_head=True)
    assert len(shared.heads) == 1 and shared(frames[:, :2]).shape == (2, 2 * 2048)
    assert len(SCRBackbone(enc64, cameras=2).heads) == 2


def test_the_head_is_the_probes_compression_layer(enc64):
    from scr_ft.probe.bc import _compression_for

    torch.manual_seed(5)
    probe, dim = _compression_for(enc64.output_shape, 2048)
    torch.manual_seed(5)
    b = SCRBackbone(enc64)
    assert dim == b.head_dim
    assert [type(m) for m in probe] == [type(m) for m in b.heads[0]]
    ref = probe.state_dict()
    assert all(torch.equal(v, ref[k]) for k, v in b.heads[0].state_dict().items())
    torch.manual_seed(5)
    assert torch.equal(compression_head(enc64.output_shape, 2048)[0][0].weight, b.heads[0][0].weight)


def test_same_features_as_screncoder_for_every_input_form(enc64, frames):
    b = SCRBackbone(enc64, cameras=["left", "right", "top"])
    want = torch.stack([enc64(frames[:, i]) for i in range(3)], dim=1)
    stacked = b.features(frames)
    assert stacked.shape == want.shape and not stacked.requires_grad
    torch.testing.assert_close(stacked, want, rtol=1e-5, atol=1e-5)
    as_list = b.features([frames[:, i] for i in range(3)])
    as_dict = b.features({"top": frames[:, 2], "left": frames[:, 0], "right": frames[:, 1]})  # matched by name
    assert torch.equal(as_list, stacked) and torch.equal(as_dict, stacked)
    # cameras differ, and each camera's row is its own image's
    assert not torch.allclose(stacked[:, 0], stacked[:, 1])


def test_uint8_hwc_and_float_chw_give_the_same_features(enc64, frames):
    b = SCRBackbone(enc64, cameras=3)
    hwc = b.features(frames)
    chw = b.features(_chw(frames))
    assert torch.equal(hwc, chw)
    assert torch.equal(b.features(np.ascontiguousarray(frames[:, 1])[:, None].repeat(3, axis=1))[:, 0], hwc[:, 1])


def test_any_resolution_is_resized_like_the_encoder(enc64, frames):
    b = SCRBackbone(enc64)
    for h, w in [(64, 64), (31, 90), (200, 150)]:
        x = torch.nn.functional.interpolate(_chw(frames[:, 0]), size=(h, w), mode="bilinear", align_corners=False)
        got = b.features(x)[:, 0]
        assert got.shape == (2, *enc64.output_shape)
        torch.testing.assert_close(got, enc64(x), rtol=1e-5, atol=1e-5)


def test_frozen_encoder_gets_no_gradient_and_the_head_does(enc64, frames):
    b = SCRBackbone(enc64, cameras=3)
    b.train()
    assert b.training and all(m.training for m in b.heads.modules())
    assert not any(m.training for m in b.encoder.modules())  # dropout of the frozen parts stays off
    assert not any(p.requires_grad for p in b.encoder.parameters())
    opt = torch.optim.SGD([p for p in b.parameters() if p.requires_grad], lr=0.1)
    assert sum(p.numel() for g in opt.param_groups for p in g["params"]) == sum(
        p.numel() for p in b.heads.parameters())
    b(frames).square().mean().backward()
    assert all(p.grad is None for p in b.encoder.parameters())
    grads = [p.grad for p in b.heads.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    before = [p.detach().clone() for p in b.heads.parameters()]
    frozen = b.encoder.unet.conv_in.weight.detach().clone()
    opt.step()
    assert any(not torch.equal(p, q) for p, q in zip(b.heads.parameters(), before, strict=True))
    assert torch.equal(b.encoder.unet.conv_in.weight, frozen)
    b.eval()
    assert not b.heads.training


def test_state_dict_holds_the_head_and_round_trips_through_spec(exported, frames, tmp_path):
    from safetensors.torch import load_file, save_file

    torch.manual_seed(1)
    b = SCRBackbone(exported, "metaworld", cameras=2, head_norm="batch", device="cpu")
    b.eval()
    sd = b.state_dict()
    assert sorted({k.split(".")[0] for k in sd}) == ["heads"]  # no frozen SD weights in a checkpoint
    save_file({k: v.contiguous() for k, v in sd.items()}, tmp_path / "head.safetensors")
    assert b.spec["path_or_hub_id"] == str(exported) and b.spec["preset"] == "metaworld"
    assert b.spec["timestep"] == 200 and b.spec["cameras"] == 2
    torch.manual_seed(2)
    again = SCRBackbone(**b.spec)
    again.eval()
    want = b(frames[:, :2])
    assert not torch.allclose(again(frames[:, :2]), want)  # a fresh head differs ...
    again.load_state_dict(load_file(tmp_path / "head.safetensors"))
    assert torch.equal(again(frames[:, :2]), want)  # ... the loaded one gives the same outputs


def test_dtype_and_device_moves(tiny_model, frames):
    b = SCRBackbone(tiny_model, cameras=2, device="cpu", resolution=64)
    b.eval()
    ref = b(frames[:, :2])
    assert ref.dtype == torch.float32 and b.heads[0][0].weight.dtype == torch.float32
    b.to(torch.float64)
    assert b.encoder.dtype == torch.float64 and b.heads[0][0].weight.dtype == torch.float64
    out = b(frames[:, :2])
    assert out.dtype == torch.float64
    torch.testing.assert_close(out.float(), ref, rtol=1e-3, atol=1e-3)
    b.to(torch.float32)
    torch.testing.assert_close(b(frames[:, :2]), ref, rtol=1e-5, atol=1e-5)
    if torch.cuda.is_available():
        b.to("cuda")
        assert b.device.type == "cuda" and b.heads[0][0].weight.device.type == "cuda"
        torch.testing.assert_close(b(frames[:, :2]).cpu(), ref, rtol=1e-3, atol=1e-3)
        b.to("cpu")
    assert b.device.type == "cpu"


def test_make_backbone_gives_a_flat_vector(enc64, tiny_model, frames):
    b = make_backbone(str(tiny_model), "franka_kitchen", device="cpu", resolution=64)
    assert isinstance(b, SCRBackbone) and b.head_kind == "compression"
    assert b(_chw(frames[:, 0])).shape == (2, 2048)


def test_errors_name_the_camera_shape_or_export(enc64, frames, tmp_path):
    b = SCRBackbone(enc64, cameras=["left", "right"])
    with pytest.raises(ValueError, match=r"3 cameras on dim 1, the backbone has 2"):
        b(frames)
    with pytest.raises(ValueError, match=r"is one camera, the backbone has 2"):
        b(frames[:, 0])
    with pytest.raises(ValueError, match=r"3 cameras given as a list, the backbone has 2"):
        b([frames[:, 0]] * 3)
    with pytest.raises(ValueError, match=r"missing \['right'\], unexpected \['wrist'\]"):
        b({"left": frames[:, 0], "wrist": frames[:, 1]})
    with pytest.raises(ValueError, match=r"camera right: images: uint8 input must be \[B,H,W,3\].*\(2, 48, 72, 4\)"):
        b({"left": frames[:, 0], "right": np.concatenate([frames[:, 1], frames[:, 1, ..., :1]], -1)})
    with pytest.raises(ValueError, match=r"camera right: batch of 1 images, the first camera has 2"):
        b({"left": frames[:, 0], "right": frames[:1, 1]})
    with pytest.raises(ValueError, match=r"camera #0: images: dtype torch.int32"):
        SCRBackbone(enc64)(torch.zeros(2, 8, 8, 3, dtype=torch.int32))
    with pytest.raises(ValueError, match=r"head: maps of shape \(2, 1, 256, 8, 8\), expected \[B, 2, 256, 8, 8\]"):
        b.head(torch.zeros(2, 1, 256, 8, 8))
    missing = tmp_path / "no-such-export"
    with pytest.raises(FileNotFoundError, match=rf"export {missing}: no such folder"):
        SCRBackbone(missing)
    (tmp_path / "half" / "vae").mkdir(parents=True)
    with pytest.raises(FileNotFoundError, match=r"half: not a diffusers SD folder.*no text_encoder/, tokenizer/"):
        SCRBackbone(tmp_path / "half")
    with pytest.raises(ValueError, match=r"cameras: must be >= 1, got 0"):
        SCRBackbone(enc64, cameras=0)
    with pytest.raises(ValueError, match=r"head 'mlp' unknown; choose from compression, none"):
        SCRBackbone(enc64, head="mlp")
    with pytest.raises(ValueError, match=r"preset apply when loading"):
        SCRBackbone(enc64, "metaworld")


def test_imports_need_no_transformers():
    """The lerobot env may lack transformers: importing the package and the encoder class must not need it."""
    code = ("import sys\n"
            "class Block:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] in ('transformers', 'diffusers'):\n"
            "            raise ImportError('blocked ' + name)\n"
            "sys.meta_path.insert(0, Block())\n"
            "import scr_ft.policy\n"
            "from scr_ft import SCREncoder\n"
            "from scr_ft.policy import SCRBackbone, make_backbone\n"
            "assert 'transformers' not in sys.modules and 'diffusers' not in sys.modules\n"
            "print('ok')\n")
    res = subprocess.run([sys.executable, "-c", code], check=False, cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0 and res.stdout.strip() == "ok", res.stderr
    assert SCREncoder is not None
