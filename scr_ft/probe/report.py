"""Probe outputs: `ProbeResult`, results.json, results.csv, a bar chart PNG (OpenCV), MP4s, markdown.

Aggregation (the paper's): for each encoder and seed, success is averaged over tasks and cameras
(each task x camera scored by its best evaluation during training); the table reports the mean
over seeds +- the standard error (sample std / sqrt(seeds); 0 with one seed).
"""

from __future__ import annotations

import csv
import io
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..fs import tmp_name, write_bytes_atomic, write_json_atomic


@dataclass
class RunRow:
    encoder: str
    task: str
    camera: str
    seed: int
    best_success: float
    best_epoch: int
    history: list[dict] = field(default_factory=list)


@dataclass
class ProbeResult:
    config: dict[str, Any]
    encoders: list[dict[str, Any]]  # identity of each encoder (kind, path, config)
    rows: list[RunRow]
    expert: dict[str, float]  # task -> scripted-expert success rate on the demo seeds
    seconds: dict[str, float]  # stage -> wall seconds
    features_computed: int = 0  # frames encoded this run (0 when everything came from the cache)
    out: str = ""
    resumed: dict[str, Any] = field(default_factory=dict)  # {"units", "kept": {unit file: seconds}} of an earlier run
    eval_frames: int = 0  # frames the evaluation rendered in this run (kept units' are in their unit files)

    def mean_se(self, encoder: str, task: str | None = None) -> tuple[float, float]:
        """Mean +- standard error over seeds of the success averaged over tasks (or one task) and cameras."""
        per_seed: dict[int, list[float]] = {}
        for r in self.rows:
            if r.encoder == encoder and (task is None or r.task == task):
                per_seed.setdefault(r.seed, []).append(r.best_success)
        vals = np.array([np.mean(v) for v in per_seed.values()])
        if len(vals) == 0:
            return float("nan"), float("nan")
        se = float(vals.std(ddof=1) / np.sqrt(len(vals))) if len(vals) > 1 else 0.0
        return float(vals.mean()), se

    @property
    def encoder_names(self) -> list[str]:
        return list(dict.fromkeys(r.encoder for r in self.rows))

    @property
    def tasks(self) -> list[str]:
        return list(dict.fromkeys(r.task for r in self.rows))

    @classmethod
    def from_dict(cls, doc: dict[str, Any]) -> ProbeResult:
        """Read back a results.json written by `to_dict` (e.g. for a model card)."""
        return cls(config=doc["config"], encoders=doc["encoders"], rows=[RunRow(**r) for r in doc["runs"]],
                   expert=doc.get("expert_success", {}), seconds=doc.get("seconds", {}),
                   features_computed=doc.get("features_computed", 0), resumed=doc.get("resumed", {}),
                   eval_frames=doc.get("eval_frames", 0))

    @staticmethod
    def is_results_doc(doc: Any) -> bool:
        return isinstance(doc, dict) and {"config", "encoders", "runs"} <= set(doc)

    def to_dict(self) -> dict[str, Any]:
        summary = {e: {"mean": self.mean_se(e)[0], "se": self.mean_se(e)[1],
                       "per_task": {t: dict(zip(("mean", "se"), self.mean_se(e, t), strict=True)) for t in self.tasks}}
                   for e in self.encoder_names}
        return {"config": self.config, "encoders": self.encoders, "summary": summary, "expert_success": self.expert,
                "seconds": self.seconds, "features_computed": self.features_computed, "eval_frames": self.eval_frames,
                **({"resumed": self.resumed} if self.resumed else {}), "runs": [asdict(r) for r in self.rows]}


def results_markdown(result: ProbeResult) -> str:
    """A markdown table (success %, mean +- s.e. over seeds) for a model card or a log."""
    tasks = result.tasks
    cfg = result.config
    counts = {e: len({r.seed for r in result.rows if r.encoder == e}) for e in result.encoder_names}
    varied = len(set(counts.values())) > 1  # some encoders ran other seeds (e.g. references at fewer)
    head = "| encoder | " + " | ".join(tasks) + " | **mean** |" + (" seeds |" if varied else "")
    lines = [head, "|" + "---|" * (len(tasks) + 2 + varied)]
    for e in result.encoder_names:
        cells = [_pct(*result.mean_se(e, t)) for t in tasks]
        lines.append(f"| {e} | " + " | ".join(cells) + f" | **{_pct(*result.mean_se(e))}** |"
                     + (f" {counts[e]} |" if varied else ""))
    from .envs.suites import DEFAULT_SUITE, SUITES

    suite = SUITES.get(cfg.get("suite", DEFAULT_SUITE))
    title = suite.title if suite else f"{cfg.get('suite')} probe"
    history = f", history {cfg['history']} frames" if cfg.get("history", 1) > 1 else ""
    over = "the seeds in the last column" if varied else f"{len(cfg['seeds'])} seed(s)"
    if cfg.get("policy"):  # `scr-ft probe --policy`: a trained policy's one evaluation, no BC here
        note = (f"{title}: success % of the trained policy {cfg['policy']}, one evaluation x {cfg['eval_episodes']} "
                f"episodes (horizon {cfg['horizon']}), camera {', '.join(cfg['cameras'])}, {cfg['image_size']} px.")
        return note + "\n\n" + "\n".join(lines) + "\n"
    note = (f"{title}: success %, mean ± s.e. over {over}; {cfg['demos_per_task']} demos/task, "
            f"cameras {', '.join(cfg['cameras'])}, {cfg['image_size']} px{history}, {cfg['epochs']} epochs, "
            + (f"one evaluation of the final policy x {cfg['eval_episodes']} episodes."
               if cfg["eval_every"] >= cfg["epochs"] else
               f"best of evaluations every {cfg['eval_every']} epochs x {cfg['eval_episodes']} episodes."))
    return note + "\n\n" + "\n".join(lines) + "\n"


def _pct(mean: float, se: float) -> str:
    return "n/a" if np.isnan(mean) else f"{100 * mean:.1f} ± {100 * se:.1f}"


def write_csv(result: ProbeResult, path: Path) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(["encoder", "task", "camera", "seed", "best_success", "best_epoch"])
    for r in result.rows:
        w.writerow([r.encoder, r.task, r.camera, r.seed, f"{r.best_success:.4f}", r.best_epoch])
    for e in result.encoder_names:
        for t in [*result.tasks, None]:
            m, se = result.mean_se(e, t)
            w.writerow([e, t or "mean", "all", "mean", f"{m:.4f}", f"se={se:.4f}"])
    write_bytes_atomic(path, buf.getvalue().encode())


# BGR; ten colours, so a probe of up to ten encoders (reproduce --mini has seven) never repeats one
_COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148), (75, 86, 140),
            (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


def bar_chart(result: ProbeResult, path: Path, width: int = 900, height: int = 420,
              groups: list[str] | None = None) -> None:
    """Tasks (plus the mean) x encoders, success % with standard-error bars; drawn with OpenCV.
    `groups`: which of them (default: every task, then the mean; one task alone: it is its own mean).
    Every encoder has its own colour and legend entry."""
    import cv2

    encs = result.encoder_names
    groups = groups or ([*result.tasks, "mean"] if len(result.tasks) > 1 else list(result.tasks))
    img = np.full((height, width, 3), 255, np.uint8)
    left, right, top, bottom = 60, 20, 40, 70
    ph, pw = height - top - bottom, width - left - right
    font = cv2.FONT_HERSHEY_SIMPLEX
    for v in range(0, 101, 25):
        y = top + ph - int(ph * v / 100)
        cv2.line(img, (left, y), (width - right, y), (225, 225, 225), 1)
        cv2.putText(img, f"{v}", (left - 35, y + 4), font, 0.4, (60, 60, 60), 1, cv2.LINE_AA)
    cv2.putText(img, "success % (mean +- s.e.)", (left, 22), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    gw = pw / len(groups)
    bw = gw * 0.8 / max(1, len(encs))
    for gi, g in enumerate(groups):
        for ei, e in enumerate(encs):
            m, se = result.mean_se(e, None if g == "mean" else g)
            if np.isnan(m):
                continue
            x0 = int(left + gi * gw + gw * 0.1 + ei * bw)
            y0 = top + ph - int(ph * m)
            cv2.rectangle(img, (x0, y0), (int(x0 + bw) - 2, top + ph), _COLOURS[ei % len(_COLOURS)], -1)
            xc = int(x0 + bw / 2)
            y_lo, y_hi = top + ph - int(ph * max(0.0, m - se)), top + ph - int(ph * min(1.0, m + se))
            cv2.line(img, (xc, y_lo), (xc, y_hi), (0, 0, 0), 1)
            cv2.line(img, (xc - 4, y_hi), (xc + 4, y_hi), (0, 0, 0), 1)
            cv2.line(img, (xc - 4, y_lo), (xc + 4, y_lo), (0, 0, 0), 1)
        cv2.putText(img, g, (int(left + gi * gw + 4), top + ph + 18), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    step = min(150, pw // max(1, len(encs)))  # the legend fits the width, however many encoders
    for ei, e in enumerate(encs):
        x = left + ei * step
        cv2.rectangle(img, (x, height - 28), (x + 14, height - 14), _COLOURS[ei % len(_COLOURS)], -1)
        cv2.putText(img, e[:max(3, (step - 24) // 7)], (x + 20, height - 16), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    ok, buf = cv2.imencode(".png", img)
    assert ok
    write_bytes_atomic(path, buf.tobytes())


def write_mp4(path: Path, frames: list[np.ndarray], fps: float = 12.5) -> None:
    """RGB uint8 frames -> H.264 MP4 (cropped to even sizes for yuv420p), written then renamed."""
    from ..media.encode import encode_video

    h, w = frames[0].shape[:2]
    h, w = h - h % 2, w - w % 2
    tmp = path.with_name(tmp_name(path.name, suffix=".mp4"))
    try:
        encode_video(tmp, (f[:h, :w] for f in frames), fps, w, h, "libx264", {"preset": "ultrafast", "crf": "23"})
        tmp.replace(path)
    finally:
        tmp.unlink(missing_ok=True)


def write_outputs(result: ProbeResult, out: Path) -> dict[str, str]:
    """results.json, results.csv, results.png, results.md under `out`; returns their paths."""
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / f"results.{k}" for k in ("json", "csv", "png", "md")}
    write_csv(result, paths["csv"])
    bar_chart(result, paths["png"])
    write_bytes_atomic(paths["md"], results_markdown(result).encode())
    write_json_atomic(paths["json"], result.to_dict())  # last: its presence marks a finished probe
    return {k: str(v) for k, v in paths.items()}


def card_markdown(doc: Any) -> str | None:
    """The model card's probe section for a results.json, or for {"probes": [results, ...]}; None
    for any other document (export then renders it as a generic table)."""
    if ProbeResult.is_results_doc(doc):
        return results_markdown(ProbeResult.from_dict(doc))
    if isinstance(doc, dict) and isinstance(doc.get("probes"), list) \
            and all(ProbeResult.is_results_doc(d) for d in doc["probes"]):  # several suites
        return "\n".join(results_markdown(ProbeResult.from_dict(d)) for d in doc["probes"])
    return None
