"""The probe demos' folder format (version 1), for the stages that read it without the simulator.

    <demos>/
      demos.json                          summary, written last (SUMMARY_FILE)
      <task>/episode_00000.parquet        one row per control step (EPISODE_PATTERN); columns
                                          frame_index, ... and one JPEG per camera (image_column)

`scr_ft.probe.envs.demos` writes it (and defines the full row schema); the `probe_demos` source turns
it into fine-tuning clips. Both import from here, so the data stages never import the probe.
"""

from __future__ import annotations

import json
from pathlib import Path

FORMAT_VERSION = 1
SUMMARY_FILE = "demos.json"
EPISODE_PATTERN = "episode_{index:05d}.parquet"
EPISODE_PREFIX, EPISODE_SUFFIX = "episode_", ".parquet"
DEMO_FPS = 12.5  # the kitchen's control step is 0.08 s

# each task's instruction: the caption text of its demo frames in a fine-tuning manifest
INSTRUCTIONS: dict[str, str] = {
    "knob_on": "turn on the bottom burner",
    "light_on": "turn on the light switch",
    "slide_open": "slide the cabinet door open",
    "hinge_open": "open the hinged cabinet door",
    "micro_open": "open the microwave door",
    # Meta-World's own task descriptions (Yu et al., 2019)
    "assembly": "pick up a nut and place it onto a peg",
    "bin-picking": "grasp the puck from one bin and place it into another bin",
    "button-press-topdown": "press a button from the top",
    "drawer-open": "open a drawer",
    "hammer": "hammer a screw on the wall",
}


def image_column(camera: str) -> str:
    """The column holding one camera's JPEGs (RGB, image_size x image_size)."""
    return f"image_{camera}"


def read_summary(root: str | Path, missing_ok: bool = False) -> dict | None:
    """Raises: FileNotFoundError / ValueError for a missing or unreadable demos folder."""
    path = Path(root) / SUMMARY_FILE
    if not path.is_file():
        if missing_ok:
            return None
        raise FileNotFoundError(f"{root}: no {SUMMARY_FILE}; write demos with `scr-ft probe-demos --out {root}`")
    doc = json.loads(path.read_text())
    if doc.get("format_version") != FORMAT_VERSION:
        raise ValueError(f"{path}: demo format {doc.get('format_version')!r}, this scr-ft reads {FORMAT_VERSION}")
    return doc
