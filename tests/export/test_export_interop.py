"""An export loads with plain diffusers and torch.hub; SCREncoder behaves as a plain nn.Module in a policy."""

from pathlib import Path

import numpy as np
import pytest
import torch
from torch import nn

REPO = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def frames() -> np.ndarray:
    return np.random.default_rng(0).integers(0, 255, (2, 64, 64, 3), dtype=np.uint8)


def test_diffusers_loads_the_export(exported):
    from diffusers import StableDiffusionPipeline, UNet2DConditionModel

    pipe = StableDiffusionPipeline.from_pretrained(exported, safety_checker=None, requires_safety_checker=False)
    unet = UNet2DConditionModel.from_pretrained(exported, subfolder="unet")
    a, b = pipe.unet.state_dict(), unet.state_dict()
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    image = pipe("Robot hand open drawer", num_inference_steps=2, height=64, width=64, output_type="np",
                 generator=torch.Generator().manual_seed(0)).images
    assert image.shape == (1, 64, 64, 3) and np.isfinite(image).all()


def test_torch_hub_loads_the_encoder_through_hubconf(exported, frames):
    from scr_ft.encoder import SCREncoder

    enc = torch.hub.load(str(REPO), "scr_encoder", path=str(exported), source="local", device="cpu")
    assert isinstance(enc, SCREncoder)
    ref = SCREncoder.from_pretrained(exported, device="cpu")
    assert torch.allclose(enc(frames), ref(frames))


class _Policy(nn.Module):
    """What a user writes: the frozen encoder, a trainable compression layer and a head."""

    def __init__(self, encoder):
        super().__init__()
        self.encoder = encoder
        self.compress = encoder.compression_layer()
        self.head = nn.Linear(encoder.config.compression_dim, 9)

    def forward(self, images):
        return self.head(self.compress(self.encoder(images)))


def test_encoder_as_a_plain_module_in_a_policy(exported, frames):
    from scr_ft.encoder import SCREncoder

    enc = SCREncoder.from_pretrained(exported, device="cpu")
    policy = _Policy(enc).to("cpu")
    assert enc.device == torch.device("cpu")
    trainable = [n for n, p in policy.named_parameters() if p.requires_grad]
    assert trainable and all(n.startswith(("compress.", "head.")) for n in trainable)
    # state_dict holds only what trains: the frozen SD parts come from the export
    state = policy.state_dict()
    assert set(state) == {n for n, _ in policy.named_parameters() if not n.startswith("encoder.")} | {
        n for n, _ in policy.named_buffers() if not n.startswith("encoder.")}
    assert sorted(enc.frozen_parts()) == ["text_encoder", "unet", "vae"]
    other = _Policy(SCREncoder.from_pretrained(exported, device="cpu"))
    assert not other.load_state_dict(state, strict=True).missing_keys
    assert torch.equal(other.head.weight, policy.head.weight)
    # a training step moves only the trainable parts
    opt = torch.optim.SGD([p for p in policy.parameters() if p.requires_grad], lr=0.1)
    before = policy.encoder.unet.conv_in.weight.clone()
    policy.train()
    assert not policy.encoder.training  # the representation stays in eval mode
    policy(frames).pow(2).mean().backward()
    opt.step()
    assert torch.equal(before, policy.encoder.unet.conv_in.weight)
    # unfreezing a part puts it back in state_dict
    enc.unet.requires_grad_(True)
    try:
        assert any(k.startswith("encoder.unet.") for k in policy.state_dict())
    finally:
        enc.unet.requires_grad_(False)


@pytest.mark.slow
def test_torch_compile(exported, frames):
    from scr_ft.encoder import SCREncoder

    enc = SCREncoder.from_pretrained(exported, device="cpu")
    # aot_eager runs TorchDynamo's capture and AOTAutograd, what inductor compiles from, without the
    # C++ code generation that takes minutes on a 2-core CPU; the default backend runs the same graphs
    compiled = torch.compile(enc, backend="aot_eager")
    assert torch.allclose(compiled(frames), enc(frames), atol=1e-5)
