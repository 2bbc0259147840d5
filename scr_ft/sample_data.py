"""Sample data in the three datasets' real on-disk layouts, with frames that encode their index.

Every generated frame carries a 4x4 grid of black/white cells (16 bits, LSB first) in its centre
square, so anyone can decode which frame a manifest image came from (`decode_index`) - after
JPEG, video compression, short-side resize and centre crop. `make_sample_data` writes the demo
set; the lower-level writers are what tests use to plant bad inputs.

Videos are written with PyAV (a core dependency): OpenCV's wheels encode neither H.264 nor VP9.
"""

from __future__ import annotations

import csv
import fractions
import functools
import io
import json
import os
import tarfile
from collections.abc import Iterable
from pathlib import Path

import cv2
import numpy as np

from .media import encode_jpeg
from .media.encode import encode_video
from .sources.epic_kitchens import COLUMNS as EPIC_COLUMNS

_CODE_SIDE = 0.6  # fraction of the short side covered by the code grid
_GRID = 4


def _code_box(h: int, w: int) -> tuple[int, int, float]:
    side = _CODE_SIDE * min(h, w)
    return round((h - side) / 2), round((w - side) / 2), side / _GRID


@functools.lru_cache(maxsize=2)
def _background(width: int, height: int, hue: int) -> np.ndarray:
    # cached: the colour changes every 4 frames, and converting a 1080p frame costs more than encoding it
    hsv = np.empty((height, width, 3), np.uint8)
    hsv[..., 0] = hue
    hsv[..., 1] = 120
    hsv[..., 2] = np.linspace(90, 200, width, dtype=np.uint8)[None, :]
    return cv2.cvtColor(hsv, cv2.COLOR_HSV2BGR)


def make_frame(index: int, width: int, height: int, hue: int = 0) -> np.ndarray:
    """A BGR frame: a colour that drifts with the index, and the index code in the centre."""
    if not 0 <= index < 1 << (_GRID * _GRID):
        raise ValueError(f"index {index} does not fit the {_GRID * _GRID}-bit code")
    img = _background(width, height, (hue + index // 4) % 180).copy()
    top, left, cell = _code_box(height, width)
    for bit in range(_GRID * _GRID):
        r, c = divmod(bit, _GRID)
        y0, x0 = int(top + r * cell), int(left + c * cell)
        y1, x1 = int(top + (r + 1) * cell), int(left + (c + 1) * cell)
        img[y0:y1, x0:x1] = 255 if (index >> bit) & 1 else 0
    return img


def decode_index(img: np.ndarray) -> int:
    """The index a `make_frame` image carries (works on resized / centre-cropped copies)."""
    gray = img if img.ndim == 2 else img.mean(axis=2)
    h, w = gray.shape
    top, left, cell = _code_box(h, w)
    value = 0
    for bit in range(_GRID * _GRID):
        r, c = divmod(bit, _GRID)
        y0, x0 = int(top + (r + 0.25) * cell), int(left + (c + 0.25) * cell)
        y1, x1 = int(top + (r + 0.75) * cell), int(left + (c + 0.75) * cell)
        if gray[y0:y1, x0:x1].mean() > 128:
            value |= 1 << bit
    return value


def write_video(
    path: str | os.PathLike,
    num_frames: int,
    fps: fractions.Fraction | float,
    width: int,
    height: int,
    codec: str = "libx264",
    first_index: int = 0,
    hue: int = 0,
    gop: int = 48,
) -> None:
    """Encode frames first_index.. with PyAV. libx264 is set to use B-frames (as camera files do)."""
    options = {
        "libx264": {"bf": "2", "g": str(gop), "preset": "ultrafast", "crf": "23"},
        "libx265": {"preset": "ultrafast", "x265-params": f"bframes=2:keyint={gop}:log-level=error"},
        "libvpx-vp9": {"crf": "32", "b": "0", "deadline": "realtime", "cpu-used": "8"},
        "libvpx": {"crf": "10", "b": "1M", "deadline": "realtime", "cpu-used": "8"},
    }.get(codec, {})
    frames = (make_frame(i, width, height, hue)[..., ::-1] for i in range(first_index, first_index + num_frames))
    encode_video(path, frames, fps, width, height, codec, options)


def write_frame_tar(path: str | os.PathLike, numbers: Iterable[int], width: int = 456, height: int = 256,
                    hue: int = 0) -> None:
    """An EPIC rgb_frames tar: flat members ./frame_%010d.jpg; each frame encodes its number."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with tarfile.open(path, "w") as tar:
        for n in numbers:
            data = encode_jpeg(make_frame(n, width, height, hue), 90)
            info = tarfile.TarInfo(f"./frame_{n:010d}.jpg")
            info.size = len(data)
            tar.addfile(info, io.BytesIO(data))


def write_frame_folder(folder: str | os.PathLike, numbers: Iterable[int], width: int = 456, height: int = 256,
                       hue: int = 0) -> None:
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    for n in numbers:
        (folder / f"frame_{n:010d}.jpg").write_bytes(encode_jpeg(make_frame(n, width, height, hue), 90))


def _hms(seconds: float, decimals: int) -> str:
    h, rem = divmod(seconds, 3600)
    m, s = divmod(rem, 60)
    return f"{int(h):02d}:{int(m):02d}:{s:0{3 + decimals}.{decimals}f}"


def epic_row(narration_id: str, start_frame: int, stop_frame: int, narration: str,
             nouns: list[str] | None = None) -> dict[str, str]:
    """One EPIC_100_*.csv row with the real formatting (timestamps, list literals)."""
    video_id = narration_id.rsplit("_", 1)[0]
    grid = 50 if len(video_id.split("_")[-1]) == 3 else 60
    verb, *rest = narration.split(" ", 1)
    nouns = nouns or [rest[0] if rest else "thing"]
    return {
        "narration_id": narration_id, "participant_id": video_id.split("_")[0], "video_id": video_id,
        "narration_timestamp": _hms(start_frame / grid, 3), "start_timestamp": _hms(start_frame / grid, 2),
        "stop_timestamp": _hms(stop_frame / grid, 2), "start_frame": str(start_frame),
        "stop_frame": str(stop_frame), "narration": narration, "verb": verb, "verb_class": "0",
        "noun": nouns[0], "noun_class": "0", "all_nouns": str(nouns),
        "all_noun_classes": str([0] * len(nouns)),
    }


def write_epic_csv(path: str | os.PathLike, rows: list[dict[str, str]]) -> None:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="", encoding="utf-8") as f:
        writer = csv.DictWriter(f, fieldnames=EPIC_COLUMNS)
        writer.writeheader()
        writer.writerows(rows)


def ssv2_entry(clip_id: int, label: str, template: str, placeholders: list[str]) -> dict:
    return {"id": str(clip_id), "label": label, "template": template, "placeholders": placeholders}


def write_bridge_traj(traj_dir: str | os.PathLike, num_frames: int, instruction: str | None,
                      width: int = 640, height: int = 480, hue: int = 100) -> None:
    """A raw BridgeData V2 trajectory: images0/im_<k>.jpg, lang.txt, and opaque pickle files."""
    traj_dir = Path(traj_dir)
    (traj_dir / "images0").mkdir(parents=True, exist_ok=True)
    for k in range(num_frames):
        (traj_dir / "images0" / f"im_{k}.jpg").write_bytes(encode_jpeg(make_frame(k, width, height, hue), 90))
    if instruction is not None:
        (traj_dir / "lang.txt").write_text(f"{instruction}\nconfidence: 1\n")
    for name in ("obs_dict.pkl", "policy_out.pkl", "agent_data.pkl"):
        # Not pickles at all: a reader that unpickles them fails loudly.
        (traj_dir / name).write_bytes(b"scr-ft sample data: never unpickle dataset files\n")


EPIC_SAMPLE = [  # (narration_id, start_frame, stop_frame, narration)
    ("P01_01_0", 1, 180, "open fridge"),
    ("P01_01_1", 200, 420, "take milk"),
    ("P01_01_2", 450, 700, "pour milk into cup"),
    ("P01_01_3", 720, 1100, "put milk back in fridge"),
    ("P02_101_0", 10, 120, "wash plate"),
    ("P02_101_1", 130, 290, "put plate on rack"),
    ("P03_03_0", 5, 60, "turn on tap"),
    ("P03_03_1", 70, 150, "rinse sponge"),
]
SSV2_SAMPLE = [  # (id, label, template, placeholders, seconds, codec)
    (1001, "pushing cup from left to right", "Pushing [something] from left to right", ["cup"], 3.0, "libvpx-vp9"),
    (1002, "opening drawer", "Opening [something]", ["drawer"], 2.5, "libvpx-vp9"),
    (1003, "putting spoon into mug", "Putting [something] into [something]", ["spoon", "mug"], 4.0, "libvpx"),
    (1004, "holding potato next to vicks vaporub bottle", "Holding [something] next to [something]",
     ["potato", "vicks vaporub bottle"], 2.0, "libvpx-vp9"),
]
BRIDGE_SAMPLE = [  # (trajectory, frames, instruction)
    ("traj0", 24, "put the carrot in the pot"),
    ("traj1", 30, "open the microwave"),
    ("traj2", 18, "move the spoon to the left burner"),
    ("traj3", 21, None),  # scripted trajectories often have no language: skipped and counted
]


def make_sample_data(root: str | os.PathLike) -> dict[str, Path]:
    """Write the demo dataset (a few seconds of each source) under `root`; returns the roots."""
    root = Path(root)
    epic, ssv2, bridge = root / "EPIC-KITCHENS", root / "20bn-something-something-v2", root / "bridge" / "raw"
    # EPIC-55 video at its real 59.94 fps (60 fps annotation grid): the drift case.
    write_video(epic / "P01" / "videos" / "P01_01.MP4", 1200, fractions.Fraction(60000, 1001), 456, 256, hue=10)
    write_frame_tar(epic / "P02" / "rgb_frames" / "P02_101.tar", range(1, 301), hue=40)
    write_frame_folder(epic / "P03" / "rgb_frames" / "P03_03", range(1, 161), hue=70)
    write_epic_csv(root / "EPIC_100_train.csv", [epic_row(*r) for r in EPIC_SAMPLE])
    for i, (clip_id, _, _, _, seconds, codec) in enumerate(SSV2_SAMPLE):
        write_video(ssv2 / f"{clip_id}.webm", int(seconds * 12), 12, 427, 240, codec=codec, hue=125 + 9 * i)
    labels = root / "labels"
    labels.mkdir(parents=True, exist_ok=True)
    (labels / "train.json").write_text(json.dumps([ssv2_entry(*e[:4]) for e in SSV2_SAMPLE], indent=1))
    dated = bridge / "toykitchen1" / "2023-05-01_10-00-00"
    (dated / "collection_metadata.json").parent.mkdir(parents=True, exist_ok=True)
    (dated / "collection_metadata.json").write_text(json.dumps({"camera_topics": ["/cam0/image_raw"]}))
    for i, (name, frames, instruction) in enumerate(BRIDGE_SAMPLE):
        write_bridge_traj(dated / "raw" / "traj_group0" / name, frames, instruction, hue=95 + 12 * i)
    return {"epic_kitchens_100": epic, "ssv2": ssv2, "bridge_v2": bridge}
