"""Pictures drawn with OpenCV (no plotting library): the loss curve of a run."""

from __future__ import annotations

from pathlib import Path
from typing import Any


def draw_loss_png(metrics: list[dict[str, Any]], out: str | Path, title: str = "") -> Path | None:
    """Loss vs step as a PNG drawn with OpenCV (no plotting library needed); None without data.

    Draws the training loss; where the records hold them, the held-out loss (`heldout_loss`) and
    the content-free floor (`content_free_floor`, a dashed line): the loss a denoiser that ignores
    the image reaches, so a held-out curve below it shows the model learns the images.
    """
    import cv2
    import numpy as np

    series = {key: [(r["step"], r[key]) for r in metrics if key in r and "step" in r and r[key] is not None]
              for key in ("loss", "heldout_loss")}
    floors = [r["content_free_floor"] for r in metrics if r.get("content_free_floor") is not None]
    pts = series["loss"] + series["heldout_loss"]
    if not pts:
        return None
    w, h, ml, mr, mt, mb = 720, 420, 80, 20, 40, 50
    img = np.full((h, w, 3), 255, np.uint8)
    steps = np.array([p[0] for p in pts], float)
    values = np.array([p[1] for p in pts] + floors[-1:], float)
    s0, s1 = steps.min(), max(steps.max(), steps.min() + 1)
    l0, l1 = values.min(), values.max()
    pad = (l1 - l0) * 0.05 or max(abs(l1) * 0.05, 1e-6)
    l0, l1 = l0 - pad, l1 + pad

    def xy(step, value):
        x = ml + (np.asarray(step, float) - s0) / (s1 - s0) * (w - ml - mr)
        y = mt + (l1 - np.asarray(value, float)) / (l1 - l0) * (h - mt - mb)
        return x, y

    cv2.rectangle(img, (ml, mt), (w - mr, h - mb), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for frac in (0.0, 0.5, 1.0):
        yy = int(mt + frac * (h - mt - mb))
        cv2.line(img, (ml - 4, yy), (ml, yy), (0, 0, 0), 1)
        cv2.putText(img, f"{l1 - frac * (l1 - l0):.4g}", (4, yy + 4), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
        xx = int(ml + frac * (w - ml - mr))
        cv2.putText(img, f"{s0 + frac * (s1 - s0):.0f}", (xx - 10, h - mb + 18), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    legend = []
    if floors:
        _, fy = xy(s0, floors[-1])
        for x0 in range(ml, w - mr, 12):  # dashed
            cv2.line(img, (x0, round(fy)), (min(x0 + 6, w - mr), round(fy)), (120, 120, 120), 1)
        legend.append((f"content-free floor {floors[-1]:.4g}", (120, 120, 120)))
    for key, colour, name in (("loss", (180, 90, 20), "train"), ("heldout_loss", (20, 110, 230), "held-out")):
        if not series[key]:
            continue
        x, y = xy([p[0] for p in series[key]], [p[1] for p in series[key]])
        line = np.stack([x, y], 1).round().astype(np.int32).reshape(-1, 1, 2)
        cv2.polylines(img, [line], False, colour, 2, cv2.LINE_AA)
        if len(line) == 1 or key == "heldout_loss":
            for p in line[:, 0]:
                cv2.circle(img, tuple(int(c) for c in p), 3, colour, -1)
        legend.append((name, colour))
    if len(legend) > 1:
        for i, (text, colour) in enumerate(legend):
            yy = mt + 16 + 16 * i
            cv2.line(img, (w - mr - 200, yy - 4), (w - mr - 180, yy - 4), colour, 2)
            cv2.putText(img, text, (w - mr - 175, yy), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, "optimizer step", (w // 2 - 50, h - 10), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, f"denoising loss {title}".strip(), (ml, 25), font, 0.55, (0, 0, 0), 1, cv2.LINE_AA)
    out = Path(out)
    if not cv2.imwrite(str(out), img):
        raise OSError(f"could not write {out}")
    return out
