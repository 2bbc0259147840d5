"""The robomimic adapter: a clear ImportError without robomimic; with it, SCRConv inside robomimic's own
VisualCore (skipped where robomimic does not import: it is no dependency of scr-ft, see docs/integrations.md)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[2]


def test_without_robomimic_the_import_error_says_what_to_install():
    code = ("import sys\n"
            "class Block:\n"
            "    def find_spec(self, name, path=None, target=None):\n"
            "        if name.split('.')[0] == 'robomimic':\n"
            "            raise ModuleNotFoundError(\"No module named 'robomimic'\")\n"
            "sys.meta_path.insert(0, Block())\n"
            "import scr_ft.policy\n"  # the package itself never needs robomimic
            "try:\n"
            "    import scr_ft.policy.robomimic\n"
            "except ImportError as e:\n"
            "    print(e)\n")
    res = subprocess.run([sys.executable, "-c", code], check=False, cwd=ROOT, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == ("scr_ft.policy.robomimic needs robomimic (pip install robomimic; it imports "
                                  "torchvision and matplotlib): No module named 'robomimic'")


def _robomimic():
    try:
        import scr_ft.policy.robomimic as adapter
    except ImportError as e:
        pytest.skip(f"robomimic does not import here: {e}")
    from robomimic.models.obs_core import VisualCore

    return adapter, VisualCore


def test_scrconv_is_a_robomimic_backbone_by_name(tiny_model):
    adapter, VisualCore = _robomimic()
    from robomimic.models.base_nets import ConvBase

    kwargs = {"path": str(tiny_model), "device": "cpu", "overrides": {"resolution": 64}}
    core = VisualCore(input_shape=[3, 84, 84], backbone_class="SCRConv", backbone_kwargs=kwargs, pool_class=None,
                      flatten=True, feature_dimension=64)
    assert isinstance(core.backbone, adapter.SCRConv) and isinstance(core.backbone, ConvBase)
    assert core.backbone.output_shape([3, 84, 84]) == [2048] and core.output_shape([3, 84, 84]) == [64]
    x = torch.rand(2, 3, 84, 84)
    core.train()
    out = core(x)
    assert out.shape == (2, 64)
    out.square().mean().backward()
    backbone = core.backbone.nets
    assert all(p.grad is None for p in backbone.encoder.parameters())
    assert all(p.grad is not None for p in backbone.heads.parameters())
    assert not backbone.encoder.unet.training  # robomimic's .train() leaves the frozen encoder in eval
    # the backbone's vector is SCRBackbone's, at any input side robomimic crops to
    core.eval()
    with torch.no_grad():
        torch.testing.assert_close(core.backbone(x), backbone(x))
        assert core.backbone(torch.rand(1, 3, 76, 76)).shape == (1, 2048)


def test_scrconv_maps_feed_robomimics_spatial_softmax(tiny_model):
    _, VisualCore = _robomimic()
    kwargs = {"path": str(tiny_model), "device": "cpu", "head": "none", "overrides": {"resolution": 64}}
    core = VisualCore(input_shape=[3, 64, 64], backbone_class="SCRConv", backbone_kwargs=kwargs,
                      pool_class="SpatialSoftmax", pool_kwargs={"num_kp": 8}, flatten=True, feature_dimension=None)
    assert core.backbone.output_shape([3, 64, 64]) == [256, 8, 8]
    assert core(torch.rand(2, 3, 64, 64)).shape == (2, 16)  # 8 keypoints x (x, y)
    with pytest.raises(ValueError, match="SCRConv: images must be RGB"):
        VisualCore(input_shape=[1, 64, 64], backbone_class="SCRConv", backbone_kwargs=kwargs, pool_class=None)
