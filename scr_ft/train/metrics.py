"""Run metrics: one JSON line per logged step (rank 0 only) and a loss-curve PNG at the end."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

from .run_layout import LOSS_PNG, METRICS_FILE

__all__ = ["LOSS_PNG", "METRICS_FILE", "MetricsLog", "plot_loss", "read_metrics"]


class MetricsLog:
    """Append-only JSONL. On resume, lines past the resumed step (a crashed tail) are dropped."""

    def __init__(self, run_dir: str | Path, resume_step: int = 0):
        self.path = Path(run_dir) / METRICS_FILE
        kept = [r for r in read_metrics(self.path) if r.get("step", 0) <= resume_step] if resume_step else []
        self.path.parent.mkdir(parents=True, exist_ok=True)
        with open(self.path, "w") as f:
            f.writelines(json.dumps(r) + "\n" for r in kept)

    def write(self, record: dict[str, Any]) -> None:
        with open(self.path, "a") as f:
            f.write(json.dumps(record) + "\n")


def read_metrics(path: str | Path) -> list[dict[str, Any]]:
    path = Path(path)
    if not path.is_file():
        return []
    out = []
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            break  # a torn last line from a crash
    return out


def plot_loss(run_dir: str | Path) -> Path | None:
    """Write RUN/loss.png from metrics.jsonl (None when nothing was logged)."""
    from ..plots import draw_loss_png

    return draw_loss_png(read_metrics(Path(run_dir) / METRICS_FILE), Path(run_dir) / LOSS_PNG,
                         title=f"({Path(run_dir).name})")
