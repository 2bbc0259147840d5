"""SCREncoder: the Stable Control Representation read from any diffusers SD folder.

    image -> resize 256 + centre crop -> [-1, 1] -> VAE posterior (mean, or a sample) x scaling factor
          -> noised to t with the model's DDPM schedule (t = 0: no noise) -> U-Net(z_t, t, prompt)
          -> outputs of the selected blocks (forward hooks; the forward stops after the last one)
          -> each bilinearly resized to spatial_size -> concatenated on channels

On SD-1.5 with the paper's layers (down_1..3 + mid) the output is `[B, 4480, 8, 8]`.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import nn

from .attention import AttentionMaps, aggregate, record_cross_attention, word_spans
from .config import LAYER_ORDER, PROMPTED, EncoderConfig, read_encoder_file, recorded_settings, resolve_config
from .head import build_compression_layer
from .preprocess import to_pixels

log = logging.getLogger(__name__)

DTYPES = {"fp32": torch.float32, "float32": torch.float32, "fp16": torch.float16, "float16": torch.float16,
          "bf16": torch.bfloat16, "bfloat16": torch.bfloat16}


class _EarlyExit(Exception):
    """Raised by the hook of the last needed block: nothing after it is computed."""


def _block(unet, name: str) -> nn.Module:
    if name == "mid":
        return unet.mid_block
    kind, i = name.split("_")
    return (unet.down_blocks if kind == "down" else unet.up_blocks)[int(i)]


def block_channels(unet_config: Any) -> dict[str, int]:
    """Output channels of every block, from the U-Net config alone."""
    out = list(unet_config["block_out_channels"])
    rev = out[::-1]
    ch = {f"down_{i}": c for i, c in enumerate(out)}
    ch["mid"] = out[-1]
    ch.update({f"up_{i}": c for i, c in enumerate(rev)})
    return ch


def resolve_dtype(dtype: Any, device: torch.device) -> torch.dtype:
    """None -> fp16 on CUDA, fp32 elsewhere; strings 'fp16'/'bf16'/'fp32' or torch dtypes.

    Raises:
        ValueError: an unknown dtype name.
    """
    if dtype is None:
        return torch.float16 if device.type == "cuda" else torch.float32
    if isinstance(dtype, torch.dtype):
        return dtype
    if dtype not in DTYPES:
        raise ValueError(f"dtype {dtype!r} unknown; use one of fp32, fp16, bf16")
    return DTYPES[dtype]


class SCREncoder(nn.Module):
    """Frozen SD parts + a representation config. Call it on a batch of images."""

    def __init__(self, unet, vae, text_encoder, tokenizer, scheduler, config: EncoderConfig):
        super().__init__()
        config.validate()
        self.unet, self.vae, self.text_encoder = unet, vae, text_encoder
        self.tokenizer, self.scheduler, self.config = tokenizer, scheduler, config
        self.source: str | None = None  # the folder or hub id and preset it was loaded with (from_pretrained)
        self.preset: str | None = None
        for m in (unet, vae, text_encoder):
            m.requires_grad_(False)
            m.eval()
        self._text_cache: dict[tuple, torch.Tensor] = {}
        self._fixed_noise: dict[tuple, torch.Tensor] = {}
        self._random = torch.Generator().manual_seed(config.seed)
        # A policy that trains only its compression layer saves only that: the frozen SD parts
        # (~1 GB for SD-1.5) come from the export, not from each policy checkpoint.
        self._register_state_dict_hook(_drop_frozen_parts)
        self._register_load_state_dict_pre_hook(_keep_frozen_parts, with_module=True)

    _SD_PARTS = ("unet", "vae", "text_encoder")

    def frozen_parts(self) -> list[str]:
        """The SD parts with no trainable parameter: left out of state_dict, kept on load_state_dict."""
        return [name for name in self._SD_PARTS
                if not any(p.requires_grad for p in getattr(self, name).parameters())]

    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, path_or_hub_id: str | Path, preset: str | None = None, *, verify: bool = False,
                        device: str | torch.device | None = None, dtype: Any = None,
                        unet: str | Path | None = None, **overrides: Any) -> SCREncoder:
        """Load from a diffusers SD folder or hub id (an scr-ft export or a plain SD-1.5).

        Config precedence: the folder's `scr_encoder.json` default (the paper's franka_kitchen
        settings when absent) < `preset` < keyword overrides (`layers=`, `timestep=`, `prompt=`, ...).

        Args:
            path_or_hub_id: local folder or Hugging Face repo id.
            preset: one of `config.PRESETS` (franka_kitchen, metaworld, ovmm, ...).
            verify: check `checksums.sha256` first; raises naming every file that differs.
            device: default CUDA when available, else CPU.
            dtype: fp32/fp16/bf16; default fp16 on CUDA, fp32 on CPU.
            unet: a diffusers U-Net folder to use instead of the folder's `unet/` (e.g. a bare
                `unet_ema` folder on top of the base SD-1.5).

        Raises:
            ValueError: bad config fields, unknown preset, or failed verification.
        """
        from diffusers import AutoencoderKL, DDPMScheduler, UNet2DConditionModel

        src = str(path_or_hub_id)
        local = Path(src).is_dir()
        _check_source(src, unet)
        if verify:
            from ..checksums import verify_checksums

            folder = Path(src) if local else Path(_snapshot(src))
            problems = verify_checksums(folder)
            if problems:
                raise ValueError(f"{src}: verification failed:\n  " + "\n  ".join(problems))
        doc = model_encoder_file(src)
        config = resolve_config(doc, preset, overrides, source=f"encoder config of {src}")
        if preset in PROMPTED and not config.prompt:
            log.warning("preset %s takes the task's text as prompt: pass prompt=... here or to the call", preset)

        device = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
        dtype = resolve_dtype(dtype, device)
        if unet is not None:
            unet_model = UNet2DConditionModel.from_pretrained(str(unet), use_safetensors=True)
        else:
            unet_model = UNet2DConditionModel.from_pretrained(src, subfolder="unet", use_safetensors=True)
        vae = AutoencoderKL.from_pretrained(src, subfolder="vae", use_safetensors=True)
        text_encoder, tokenizer = _text_parts(src)
        scheduler = DDPMScheduler.from_pretrained(src, subfolder="scheduler")  # the training schedule
        enc = cls(unet_model, vae, text_encoder, tokenizer, scheduler, config)
        enc.source, enc.preset = src, preset  # what a policy checkpoint records to load it again
        return enc.to(device=device, dtype=dtype)

    def train(self, mode: bool = True) -> SCREncoder:
        """Stays in eval mode: a policy calling .train() on its modules must not switch the frozen
        representation's dropout on."""
        return super().train(False)

    # ------------------------------------------------------------------------------------------
    @property
    def device(self) -> torch.device:
        return next(self.unet.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        return next(self.unet.parameters()).dtype

    @property
    def layer_channels(self) -> dict[str, int]:
        """Channels of each selected layer, in concatenation order."""
        ch = block_channels(self.unet.config)
        return {name: ch[name] for name in self.config.ordered_layers()}

    @property
    def out_channels(self) -> int:
        return sum(self.layer_channels.values())

    @property
    def output_shape(self) -> tuple[int, int, int]:
        s = self.config.spatial_size
        return self.out_channels, s, s

    def compression_layer(self, out_dim: int | None = None) -> nn.Sequential:
        """A fresh, trainable compression layer for this encoder's output (see build_compression_layer).

        out_dim defaults to the config's compression_dim (the paper's per-benchmark value).
        """
        return build_compression_layer(self.out_channels, out_dim or self.config.compression_dim,
                                       self.config.spatial_size)

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def encode_prompt(self, prompt: str) -> torch.Tensor:
        """CLIP last hidden state `[1, 77, D]` of a prompt (cached: a policy reuses one prompt)."""
        key = (prompt, self.device, self.dtype)  # a later .to() must not reuse stale tensors
        if key not in self._text_cache:
            tok = self.tokenizer(prompt, padding="max_length", max_length=self.tokenizer.model_max_length,
                                 truncation=True, return_tensors="pt")
            self._text_cache[key] = self.text_encoder(tok.input_ids.to(self.device))[0].to(self.dtype)
        return self._text_cache[key]

    def _text(self, prompt: str | list[str] | None, batch: int) -> torch.Tensor:
        prompt = self.config.prompt if prompt is None else prompt
        if isinstance(prompt, str):
            return self.encode_prompt(prompt).expand(batch, -1, -1)
        if len(prompt) != batch:
            raise ValueError(f"prompt: {len(prompt)} prompts for {batch} images")
        return torch.cat([self.encode_prompt(p) for p in prompt])

    def _noise(self, shape: torch.Size, fixed: bool, stream: int) -> torch.Tensor:
        """stream 0: diffusion noise, 1: posterior sample (independent maps, also when fixed)."""
        # generated on CPU in fp32 so a seed gives the same noise on every device and dtype
        if fixed:
            key = (stream, tuple(shape[1:]))
            if key not in self._fixed_noise:
                gen = torch.Generator().manual_seed(self.config.seed * 2 + stream)
                self._fixed_noise[key] = torch.randn(key[1], generator=gen)
            return self._fixed_noise[key].expand(shape).to(self.device)
        return torch.randn(tuple(shape), generator=self._random).to(self.device)

    @torch.no_grad()
    def latents(self, images: Any) -> torch.Tensor:
        """z_t: the (noised) scaled VAE latents `[B, 4, R/8, R/8]`, in the encoder's dtype."""
        cfg = self.config
        pixels = to_pixels(images, cfg.resolution, self.device, self.dtype)
        dist = self.vae.encode(pixels).latent_dist
        z = dist.mean.float()
        if cfg.latent == "sample":
            z = z + dist.std.float() * self._noise(z.shape, cfg.noise == "fixed", stream=1)
        z = z * self.vae.config.scaling_factor
        if cfg.timestep > 0:
            t = torch.full((z.shape[0],), cfg.timestep, dtype=torch.long, device=self.device)
            z = self.scheduler.add_noise(z, self._noise(z.shape, cfg.noise == "fixed", stream=0), t)
        return z.to(self.dtype)

    def _run_unet(self, z: torch.Tensor, text: torch.Tensor, layers: tuple[str, ...],
                  early_exit: bool) -> dict[str, torch.Tensor]:
        maps: dict[str, torch.Tensor] = {}
        last = max(layers, key=LAYER_ORDER.index)
        handles = []

        def hook_for(name):
            def hook(module, args, output):
                maps[name] = output[0] if isinstance(output, tuple) else output  # down blocks: (h, skips)
                if early_exit and name == last:
                    raise _EarlyExit

            return hook

        for name in layers:
            handles.append(_block(self.unet, name).register_forward_hook(hook_for(name)))
        t = torch.full((z.shape[0],), self.config.timestep, device=self.device, dtype=torch.long)
        try:
            self.unet(z, t, encoder_hidden_states=text, return_dict=False)  # the same t as the noise
        except _EarlyExit:
            pass
        finally:
            for h in handles:
                h.remove()
        return maps

    @torch.no_grad()
    def extract(self, images: Any, prompt: str | list[str] | None = None,
                layers: tuple[str, ...] | None = None) -> dict[str, torch.Tensor]:
        """The selected blocks' raw output maps (native resolution, encoder dtype), by layer name."""
        layers = tuple(layers or self.config.ordered_layers())
        z = self.latents(images)
        return self._run_unet(z, self._text(prompt, z.shape[0]), layers, early_exit=True)

    def _concat(self, maps: dict[str, torch.Tensor]) -> torch.Tensor:
        s = self.config.spatial_size
        parts = []
        for name in self.config.ordered_layers():
            m = maps[name].float()
            if m.shape[-2:] != (s, s):
                m = F.interpolate(m, size=(s, s), mode="bilinear", align_corners=False)
            parts.append(m)
        return torch.cat(parts, dim=1)

    @torch.no_grad()
    def forward(self, images: Any, prompt: str | list[str] | None = None,
                return_attention: bool | None = None) -> torch.Tensor | tuple[torch.Tensor, AttentionMaps]:
        """Images -> `[B, out_channels, spatial_size, spatial_size]` float32 features.

        With `return_attention` (default: the config's `attention`, on in the ovmm preset), one
        full U-Net pass also records the prompt's word-level cross-attention maps and the result
        is `(features, AttentionMaps)`; how to fuse them is the policy's choice.
        """
        return_attention = self.config.attention if return_attention is None else return_attention
        z = self.latents(images)
        text = self._text(prompt, z.shape[0])
        layers = self.config.ordered_layers()
        if not return_attention:
            return self._concat(self._run_unet(z, text, layers, early_exit=True))
        p = self.config.prompt if prompt is None else prompt
        if not isinstance(p, str):
            raise TypeError("return_attention: needs one prompt (a str) for the whole batch")
        with record_cross_attention(self.unet) as store:
            maps = self._run_unet(z, text, layers, early_exit=False)  # attention of every layer
        return self._concat(maps), self._word_maps(store, z.shape[-2:], p)

    @torch.no_grad()
    def attention_maps(self, images: Any, prompt: str | None = None) -> AttentionMaps:
        """Word-level cross-attention maps of `prompt` over the images (full U-Net pass at t)."""
        p = self.config.prompt if prompt is None else prompt
        if not p:
            raise ValueError("attention_maps: give a non-empty prompt (its words are what the maps show)")
        z = self.latents(images)
        with record_cross_attention(self.unet) as store:
            self.unet(z, torch.full((z.shape[0],), self.config.timestep, device=self.device),
                      encoder_hidden_states=self._text(p, z.shape[0]), return_dict=False)
        return self._word_maps(store, z.shape[-2:], p)

    def _word_maps(self, store: list[torch.Tensor], latent_hw, prompt: str) -> AttentionMaps:
        tokens = aggregate(store, tuple(latent_hw))
        words, spans = word_spans(self.tokenizer, prompt)
        if words:
            maps = torch.stack([tokens[:, span].sum(1) for span in spans], dim=1)
        else:
            maps = tokens[:, :0]
        return AttentionMaps(words=words, maps=maps, tokens=tokens)


def _check_source(src: str, unet: str | Path | None) -> None:
    """A local path that is no SD folder fails here, naming it (diffusers would take it for a hub id).

    Raises:
        FileNotFoundError: no such folder, or a folder without the SD parts.
    """
    path = Path(src)
    if path.is_dir():
        missing = [p for p in ("vae", "text_encoder", "tokenizer", "scheduler", *(() if unet else ("unet",)))
                   if not (path / p).is_dir()]
        if missing:
            raise FileNotFoundError(f"export {src}: not a diffusers SD folder (an scr-ft export or SD-1.5): "
                                    f"no {', '.join(p + '/' for p in missing)}")
    elif path.exists():
        raise FileNotFoundError(f"export {src}: is a file; give the export's folder")
    elif path.is_absolute() or src.startswith((".", "~")) or src.count("/") != 1:
        raise FileNotFoundError(f"export {src}: no such folder (nor a hub id of the form org/name)")


def _drop_frozen_parts(module: SCREncoder, state_dict: dict, prefix: str, local_metadata: Any) -> None:
    for part in module.frozen_parts():
        for key in [k for k in state_dict if k.startswith(f"{prefix}{part}.")]:
            del state_dict[key]


def _keep_frozen_parts(module: SCREncoder, state_dict: dict, prefix: str, local_metadata: Any, strict: bool,
                       missing_keys: list, unexpected_keys: list, error_msgs: list) -> None:
    """A state dict saved without the frozen parts loads strictly: those keep their loaded weights."""
    for part in module.frozen_parts():
        full = f"{prefix}{part}."
        if not any(k.startswith(full) for k in state_dict):
            for key, value in getattr(module, part).state_dict().items():
                state_dict[full + key] = value


def model_encoder_file(path_or_hub_id: str | Path) -> dict[str, Any] | None:
    """The parsed scr_encoder.json of a local folder or hub repo; None when it has none."""
    src = str(path_or_hub_id)
    return read_encoder_file(src if Path(src).is_dir() else _hub_file_folder(src))


def trained_settings(path_or_hub_id: str | Path) -> dict[str, Any]:
    """What a model folder or hub repo records it was trained with (see `recorded_settings`)."""
    return recorded_settings(model_encoder_file(path_or_hub_id))


def _text_parts(src: str):
    """The CLIP text encoder and tokenizer of a local folder or hub repo.

    transformers 5 writes a CLIPTextModel's weights without the `text_model.` prefix and a
    tokenizer as tokenizer.json only; transformers 4.x (the one lerobot 0.4's environment takes:
    huggingface-hub < 0.36) reads neither. A local folder written that way is read under 4.x by
    adding the prefix back and with the fast tokenizer; everything else loads the usual way.
    """
    import transformers
    from transformers import CLIPTextModel, CLIPTokenizer

    folder = Path(src)
    if int(transformers.__version__.split(".")[0]) >= 5 or not folder.is_dir():
        return (CLIPTextModel.from_pretrained(src, subfolder="text_encoder", use_safetensors=True),
                CLIPTokenizer.from_pretrained(src, subfolder="tokenizer"))
    from safetensors import safe_open
    from safetensors.torch import load_file
    from transformers import CLIPTextConfig, CLIPTokenizerFast

    weights = folder / "text_encoder" / "model.safetensors"
    keys = []
    if weights.is_file():
        with safe_open(str(weights), "pt") as f:
            keys = list(f.keys())
    if keys and not any(k.startswith("text_model.") for k in keys):
        state = load_file(str(weights))
        text_encoder = CLIPTextModel(CLIPTextConfig.from_pretrained(str(folder / "text_encoder")))
        missing, unexpected = text_encoder.load_state_dict({f"text_model.{k}": v for k, v in state.items()},
                                                           strict=False)
        if unexpected or [k for k in missing if "position_ids" not in k]:  # position_ids: a buffer
            raise ValueError(f"{weights}: does not match its config.json (missing {missing[:3]}, "
                             f"unexpected {unexpected[:3]})")
    else:
        text_encoder = CLIPTextModel.from_pretrained(src, subfolder="text_encoder", use_safetensors=True)
    slow_files = (folder / "tokenizer" / "vocab.json").is_file()
    tokenizer = (CLIPTokenizer if slow_files else CLIPTokenizerFast).from_pretrained(src, subfolder="tokenizer")
    return text_encoder, tokenizer


def _hub_file_folder(repo_id: str) -> str | None:
    """The folder holding a hub repo's scr_encoder.json, or None (plain SD repo, or offline)."""
    from huggingface_hub import hf_hub_download
    from huggingface_hub.errors import EntryNotFoundError, LocalEntryNotFoundError

    from .config import CONFIG_FILE

    try:
        return str(Path(hf_hub_download(repo_id, CONFIG_FILE)).parent)
    except (EntryNotFoundError, LocalEntryNotFoundError):
        return None


def _snapshot(repo_id: str) -> str:
    """Fetch exactly the files a hub export's checksums.sha256 lists (plus that file); their folder."""
    from huggingface_hub import hf_hub_download, snapshot_download

    from ..checksums import CHECKSUM_FILE

    listing = Path(hf_hub_download(repo_id, CHECKSUM_FILE)).read_text().splitlines()
    names = [line.partition("  ")[2] for line in listing if line.strip()]
    return snapshot_download(repo_id, allow_patterns=[CHECKSUM_FILE, *names])
