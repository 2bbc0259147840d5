"""docs/integrations.md: every snippet runs (robomimic's only where robomimic imports), on the tiny pipeline."""

from __future__ import annotations

import importlib
import inspect
import re
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

ROOT = Path(__file__).resolve().parents[2]
DOC = ROOT / "docs" / "integrations.md"
# MultiImageObsEncoder.__init__'s parameters (diffusion_policy/model/vision/multi_image_obs_encoder.py; the
# package is not on PyPI): the documented config may name no other key
DP_ENCODER_ARGS = {"_target_", "shape_meta", "rgb_model", "resize_shape", "crop_shape", "random_crop",
                   "use_group_norm", "share_rgb_model", "imagenet_norm"}


def _sections() -> dict[str, list[tuple[str, str]]]:
    """heading -> [(fence language, code), ...] of docs/integrations.md."""
    out: dict[str, list[tuple[str, str]]] = {}
    heading = ""
    lang, code = None, []
    for line in DOC.read_text().splitlines():
        if lang is None and line.startswith("## "):
            heading = line[3:].strip()
            out.setdefault(heading, [])
        elif line.startswith("```"):
            if lang is None:
                lang, code = line[3:].strip(), []
            else:
                out.setdefault(heading, []).append((lang, "\n".join(code) + "\n"))
                lang = None
        elif lang is not None:
            code.append(line)
    return out


def _run(heading: str, export: Path) -> dict:
    blocks = [code for lang, code in _sections()[heading] if lang == "python"]
    assert blocks, f"docs/integrations.md ## {heading}: no python snippet"
    namespace: dict = {}
    for code in blocks:
        code, n = re.subn(r'^EXPORT = "[^"]*"', f"EXPORT = {str(export)!r}", code, flags=re.MULTILINE)
        assert n == 1, f"## {heading}: each snippet sets EXPORT = \"...\" once"
        exec(compile(code, f"{DOC}:{heading}", "exec"), namespace)  # noqa: S102 - our own docs page
    return namespace


def test_the_backbone_snippet_runs_and_does_what_it_says(tiny_model):
    ns = _run("The backbone", tiny_model)
    backbone, features = ns["backbone"], ns["features"]
    assert backbone.output_shape == (4096,) and features.shape == (2, 4096)
    assert torch.equal(ns["same"], features)  # dict input == stacked input
    assert ns["maps"].shape == (2, 2, *backbone.encoder.output_shape)
    assert sorted({k.split(".")[0] for k in ns["head"]}) == ["heads"]
    backbone.eval()
    ns["again"].eval()
    frames = np.random.default_rng(0).integers(0, 255, (1, 2, 70, 90, 3), dtype=np.uint8)
    assert torch.equal(ns["again"](frames), backbone(frames))


def test_the_robomimic_snippet_runs_a_robomimic_bc_policy(tiny_model):
    try:
        import scr_ft.policy.robomimic  # noqa: F401
    except ImportError as e:
        pytest.skip(f"robomimic does not import here: {e}")
    ns = _run("robomimic", tiny_model)
    assert tuple(ns["action"].shape) == (1, 7)
    from scr_ft.policy.robomimic import SCRConv

    assert any(isinstance(m, SCRConv) for m in ns["algo"].nets.modules())


def _locate(target: str):
    """What Hydra's `_target_` resolves: hydra.utils.get_method when hydra is installed, else the same
    import-then-getattr by hand."""
    try:
        from hydra.utils import get_method
    except ImportError:
        module, _, name = target.rpartition(".")
        return getattr(importlib.import_module(module), name)
    return get_method(target)


def test_the_diffusion_policy_config_builds_a_flat_per_camera_backbone(tiny_model):
    (_lang, text), = [b for b in _sections()["diffusion_policy"] if b[0] == "yaml"]
    encoder = yaml.safe_load(text)["policy"]["obs_encoder"]
    assert set(encoder) <= DP_ENCODER_ARGS, set(encoder) - DP_ENCODER_ARGS
    spec = dict(encoder["rgb_model"])
    factory = _locate(spec.pop("_target_"))
    sig = inspect.signature(factory)
    assert set(spec) <= set(sig.parameters)
    spec["path"] = str(tiny_model)
    rgb_model = factory(**spec, device="cpu")
    assert isinstance(rgb_model, torch.nn.Module)
    # MultiImageObsEncoder with share_rgb_model: every camera's crop in one batch, then [B, N * D]
    h, w = encoder["crop_shape"]
    cams = [torch.rand(2, 3, h, w), torch.rand(2, 3, h, w)]
    out = rgb_model(torch.cat(cams))
    assert out.ndim == 2 and out.shape == (4, *rgb_model.output_shape)
    flat = torch.moveaxis(out.reshape(2, 2, -1), 0, 1).reshape(2, -1)
    assert flat.shape == (2, 2 * 2048)
    torch.testing.assert_close(flat[:, :2048], rgb_model(cams[0]), rtol=1e-5, atol=1e-5)
    try:
        from hydra.utils import instantiate
    except ImportError:
        return
    built = instantiate({**encoder["rgb_model"], "path": str(tiny_model), "device": "cpu"})
    assert type(built) is type(rgb_model) and built.output_shape == rgb_model.output_shape


def test_the_lerobot_section_is_there():
    assert "LeRobot" in _sections()
