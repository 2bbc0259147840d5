"""Pictures drawn with OpenCV (no plotting library): the loss curve of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def draw_loss_png(metrics: list[dict[str, Any]], out: str | Path, title: str = "") -> Path | None:
    """Loss vs step as a PNG drawn with OpenCV (no plotting library needed); None without data."""
    import cv2
    import numpy as np

    pts = [(r["step"], r["loss"]) for r in metrics if "loss" in r and "step" in r]
    if not pts:
        return None
    w, h, ml, mr, mt, mb = 720, 420, 80, 20, 40, 50
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([p[0] for p in pts], float)
    loss = np.array([p[1] for p in pts], float)
    s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)
    l0, l1 = loss.min(), loss.max()
    pad = (l1 - l0) * 0.05 or max(abs(l1) * 0.05, 1e-6)
    l0, l1 = l0 - pad, l1 + pad
    x = ml + (steps - s0) / (s1 - s0) * (w - ml - mr)
    y = mt + (l1 - loss) / (l1 - l0) * (h - mt - mb)
    cv2.rectangle(img, (ml, mt), (w - mr, h - mb), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for frac in (0.0, 0.5, 1.0):
        yy = int(mt + frac * (h - mt - mb))
        cv2.line(img, (ml - 4, yy), (ml, yy), (0, 0, 0), 1)
        cv2.putText(img, f"{l1 - frac * (l1 - l0):.4g}", (4, yy + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xx = int(ml + frac * (w - ml - mr))
        cv2.putText(img, f"{s0 + frac * (s1 - s0):.0f}", (xx - 10, h - mb + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    line = np.stack([x, y], 1).round().astype(np.int32).reshape(-1, 1, 2)
    cv2.polylines(img, [line], False, (180, 90, 20), 2, cv2.LINE_AA)
    if len(pts) == 1:
        cv2.circle(img, tuple(line[0, 0]), 4, (180, 90, 20), -1)
    cv2.putText(img, "optimizer step", (w // 2 - 50, h - 10), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"denoising loss {title}".strip(), (ml, 25), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    out = Path(out)
    if not cv2.imwrite(str(out), img):
        raise OSError(f"could not write {out}")
    return out
