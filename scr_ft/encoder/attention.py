"""Word-level cross-attention maps (DAAM-style), recorded on stock diffusers attention layers.

Each cross-attention layer (`attn2` of every transformer block) is wrapped: the wrapper computes
softmax(Q K^T * scale) between the image tokens and the prompt's 77 CLIP token embeddings for
the record, then calls the original processor, so the U-Net's output is unchanged. Per layer the
heads are summed; every layer's map is bilinearly resized to the latent resolution and the layers
are averaged. Sub-word tokens of one word are summed into that word (as DAAM does). One U-Net
pass at the encoder's timestep is used (DAAM also aggregates over denoising steps; a
representation sees a single step).
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F


class _RecordingProcessor:
    def __init__(self, inner: Any, store: list[torch.Tensor]):
        self.inner = inner
        self.store = store

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, temb=None,
                 *args, **kwargs):
        if encoder_hidden_states is not None and hidden_states.ndim == 3:
            b, n, _ = hidden_states.shape
            q = attn.to_q(hidden_states).float()
            k = attn.to_k(encoder_hidden_states).float()
            heads = attn.heads
            q = q.view(b, n, heads, -1).transpose(1, 2)
            k = k.view(b, k.shape[1], heads, -1).transpose(1, 2)
            probs = (q @ k.transpose(-1, -2) * attn.scale).softmax(-1)  # [B, heads, HW, T]
            self.store.append(probs.sum(1))  # heads summed: [B, HW, T]
        return self.inner(attn, hidden_states, encoder_hidden_states, attention_mask, temb, *args, **kwargs)


@contextlib.contextmanager
def record_cross_attention(unet):
    """Yield a list that fills with one `[B, HW, T]` map per cross-attention call of a forward."""
    store: list[torch.Tensor] = []
    original = dict(unet.attn_processors)
    wrapped = {name: (_RecordingProcessor(p, store) if name.endswith("attn2.processor") else p)
               for name, p in original.items()}
    unet.set_attn_processor(wrapped)
    try:
        yield store
    finally:
        unet.set_attn_processor(original)


def aggregate(store: list[torch.Tensor], latent_hw: tuple[int, int]) -> torch.Tensor:
    """Average the recorded layers at the latent resolution: `[B, T, h, w]` (T = 77 token slots).

    Raises:
        RuntimeError: nothing was recorded (the model has no cross-attention layers).
    """
    if not store:
        raise RuntimeError("no cross-attention maps were recorded (does this U-Net have attn2 layers?)")
    h0, w0 = latent_hw
    total = None
    for probs in store:
        b, n, t = probs.shape
        f = math.sqrt(h0 * w0 / n)  # the layer's downsampling factor relative to the latent
        h, w = round(h0 / f), round(w0 / f)
        assert h * w == n, (h, w, n)
        m = probs.transpose(1, 2).reshape(b, t, h, w)
        if (h, w) != (h0, w0):
            m = F.interpolate(m, size=(h0, w0), mode="bilinear", align_corners=False)
        total = m if total is None else total + m
    return total / len(store)


def word_spans(tokenizer, prompt: str) -> tuple[list[str], list[list[int]]]:
    """Words of the prompt and, for each, its token positions in the padded 77-slot sequence.

    CLIP's BPE marks the last piece of a word with `</w>`; BOS sits at position 0.
    """
    pieces = tokenizer.tokenize(prompt)[: tokenizer.model_max_length - 2]
    words, spans, cur, cur_pos = [], [], "", []
    for i, piece in enumerate(pieces):
        end = piece.endswith("</w>")
        cur += piece[:-4] if end else piece
        cur_pos.append(i + 1)
        if end or i == len(pieces) - 1:
            words.append(cur)
            spans.append(cur_pos)
            cur, cur_pos = "", []
    return words, spans


@dataclass
class AttentionMaps:
    """Cross-attention of one prompt over a batch of images, at the latent resolution."""

    words: list[str]
    maps: torch.Tensor  # [B, n_words, h, w]: the word's tokens summed
    tokens: torch.Tensor  # [B, 77, h, w]: every token slot (BOS, words, EOS, padding)

    def resized(self, size: int | tuple[int, int]) -> torch.Tensor:
        """The word maps bilinearly resized (e.g. to the feature grid, or the image for overlays)."""
        size = (size, size) if isinstance(size, int) else size
        return F.interpolate(self.maps, size=size, mode="bilinear", align_corners=False)


def overlay_png(image_rgb, maps: AttentionMaps, words: list[str], out: str | Path, index: int = 0) -> Path:
    """Write a strip: the image, then one heat-map overlay per word (each map min-max normalised).

    Raises:
        ValueError: a requested word is not in the prompt.
    """
    import cv2
    import numpy as np

    img = np.ascontiguousarray(image_rgb[..., ::-1])  # OpenCV draws BGR
    h, w = img.shape[:2]
    up = maps.resized((h, w))[index].float().cpu().numpy()
    panels = [img.copy()]
    for word in words:
        if word not in maps.words:
            raise ValueError(f"word {word!r} is not in the prompt's words {maps.words}")
        m = up[maps.words.index(word)]
        m = (m - m.min()) / max(float(m.max() - m.min()), 1e-12)
        heat = cv2.applyColorMap((m * 255).astype(np.uint8), cv2.COLORMAP_JET)
        panel = cv2.addWeighted(img, 0.5, heat, 0.5, 0)
        scale = max(h / 256, 0.4)
        cv2.putText(panel, word, (4, int(20 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale, (0, 0, 0),
                    max(1, int(3 * scale)), cv2.LINE_AA)
        cv2.putText(panel, word, (4, int(20 * scale) + 2), cv2.FONT_HERSHEY_SIMPLEX, 0.6 * scale,
                    (255, 255, 255), max(1, int(scale)), cv2.LINE_AA)
        panels.append(panel)
    out = Path(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out), np.concatenate(panels, axis=1)):
        raise OSError(f"could not write {out}")
    return out
