"""`scr-ft compare RESULTS...`: one table and one chart over any number of probe results.json.

Every encoder of every file is an entry (a probe of an export, of a training checkpoint, a
`reproduce --mini` run). Each entry's success per BC seed is averaged over tasks and cameras, as
in the probe's own table. Against the baseline (the first entry, or `--baseline LABEL`) each
entry gets a difference in success with its standard error:

- paired, where the two entries were evaluated on the same episodes (same suite, tasks, cameras,
  episodes, horizon, demos and kitchen shift: the evaluation seeds follow from these) and share
  at least two BC seeds: d_s = a_s - b_s per shared seed, s.e. = std(d, ddof=1) / sqrt(n);
  the episode-to-episode noise both saw cancels, so this s.e. is the one to rank checkpoints by;
- unpaired otherwise: s.e. = sqrt(se_a^2 + se_b^2), with the reason it could not pair.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError
from ..fs import write_bytes_atomic, write_json_atomic
from .report import ProbeResult, RunRow, bar_chart

# ProbeConfig fields that fix which episodes an evaluation runs (and from which demos)
EVALUATION_KEYS = ("suite", "tasks", "cameras", "eval_episodes", "horizon", "scene_shift", "demos_per_task",
                   "image_size")


@dataclass
class Entry:
    label: str
    path: str
    encoder: str
    config: dict[str, Any]
    per_seed: dict[int, float]  # BC seed -> success averaged over tasks and cameras

    @property
    def mean_se(self) -> tuple[float, float]:
        vals = np.array(list(self.per_seed.values()), float)
        se = float(vals.std(ddof=1) / np.sqrt(len(vals))) if len(vals) > 1 else 0.0
        return float(vals.mean()), se

    def evaluation(self) -> dict[str, Any]:
        return {k: _plain(self.config.get(k)) for k in EVALUATION_KEYS}


def _plain(v: Any) -> Any:
    return list(v) if isinstance(v, tuple) else v


def read_results(path: str | Path) -> tuple[dict[str, Any], list[RunRow]]:
    """(probe config, runs) of a probe's results.json or of `reproduce --mini`'s.

    Raises:
        ConfigError: a missing, unparsable or non-probe file, named.
    """
    path = Path(path)
    if path.is_dir():
        path = path / "results.json"
    try:
        doc = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ConfigError(str(path), [f"cannot read a results.json ({e})"]) from e
    if isinstance(doc, dict) and "probe_config" in doc and "runs" in doc:
        config = doc["probe_config"]  # reproduce --mini keeps the probe's config under this key
    elif ProbeResult.is_results_doc(doc):
        config = doc["config"]
    else:
        raise ConfigError(str(path), ["not a probe results.json (needs config and runs, as `scr-ft probe` writes)"])
    try:
        rows = [RunRow(**r) for r in doc["runs"]]
    except TypeError as e:
        raise ConfigError(str(path), [f"runs: {e}"]) from e
    return config, rows


def load_entries(paths: list[str | Path]) -> list[Entry]:
    """One entry per (file, encoder); labels are the encoder names, prefixed by the file's folder
    where two files hold the same name."""
    raw = []
    for p in paths:
        config, rows = read_results(p)
        by_encoder: dict[str, dict[int, list[float]]] = {}
        for r in rows:
            by_encoder.setdefault(r.encoder, {}).setdefault(int(r.seed), []).append(float(r.best_success))
        for enc, seeds in by_encoder.items():
            raw.append((str(p), enc, config, {s: float(np.mean(v)) for s, v in sorted(seeds.items())}))
    names = [enc for _, enc, _, _ in raw]
    entries = []
    for path, enc, config, per_seed in raw:
        folder = Path(path).parent.name if Path(path).suffix == ".json" else Path(path).name
        label = enc if names.count(enc) == 1 else f"{folder}/{enc}"
        entries.append(Entry(label, path, enc, config, per_seed))
    labels = [e.label for e in entries]
    for i, e in enumerate(entries):  # still ambiguous (same folder name): number them
        if labels.count(e.label) > 1:
            e.label = f"{e.label}#{i}"
    return entries


def difference(a: Entry, b: Entry) -> dict[str, Any]:
    """a - b in success with its standard error, paired over shared BC seeds where the evaluation matches."""
    shared = sorted(set(a.per_seed) & set(b.per_seed))
    same_eval = a.evaluation() == b.evaluation()
    if same_eval and len(shared) >= 2:
        d = np.array([a.per_seed[s] - b.per_seed[s] for s in shared])
        return {"diff": float(d.mean()), "se": float(d.std(ddof=1) / np.sqrt(len(d))), "paired": True,
                "seeds": shared, "why_unpaired": None}
    (ma, sa), (mb, sb) = a.mean_se, b.mean_se
    why = ("different evaluation: " + ", ".join(k for k in EVALUATION_KEYS if a.evaluation()[k] != b.evaluation()[k])
           if not same_eval else f"{len(shared)} shared BC seed(s)")
    return {"diff": ma - mb, "se": float(np.hypot(sa, sb)), "paired": False, "seeds": shared, "why_unpaired": why}


def compare(paths: list[str | Path], baseline: str | None = None) -> dict[str, Any]:
    """The comparison document: every entry's mean +- s.e., and its difference from the baseline.

    Raises:
        ConfigError: no entries, or a baseline label that is not one of them.
    """
    entries = load_entries(paths)
    if not entries:
        raise ConfigError("compare", ["the results hold no probe runs"])
    labels = [e.label for e in entries]
    if baseline is None:
        base = entries[0]
    elif baseline in labels:
        base = entries[labels.index(baseline)]
    else:
        raise ConfigError("compare", [f"--baseline {baseline!r} is not one of: {', '.join(labels)}"])
    rows = []
    for e in entries:
        mean, se = e.mean_se
        row = {"label": e.label, "file": e.path, "encoder": e.encoder, "mean": mean, "se": se,
               "seeds": sorted(e.per_seed), "per_seed": {str(k): v for k, v in e.per_seed.items()}}
        if e is not base:
            row["vs_baseline"] = difference(e, base)
        rows.append(row)
    return {"baseline": base.label, "entries": rows}


def compare_markdown(doc: dict[str, Any]) -> str:
    lines = [f"success %, mean ± s.e. over BC seeds; difference from **{doc['baseline']}** in points", "",
             "| entry | success % | BC seeds | − baseline | s.e. | z | paired |", "|---|---|---|---|---|---|---|"]
    for r in doc["entries"]:
        d = r.get("vs_baseline")
        cells = ["baseline", "", "", ""] if d is None else [
            f"{100 * d['diff']:+.1f}", f"{100 * d['se']:.1f}", f"{d['diff'] / d['se']:.1f}" if d["se"] else "n/a",
            "yes" if d["paired"] else f"no ({d['why_unpaired']})"]
        lines.append(f"| {r['label']} | {100 * r['mean']:.1f} ± {100 * r['se']:.1f} | {len(r['seeds'])} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def write_compare(doc: dict[str, Any], out: str | Path) -> dict[str, str]:
    """compare.json, compare.md and compare.png (every entry's mean with s.e. bars) under `out`."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    # the probe's bar chart, one bar per entry: each seed's mean is one row, so its s.e. is the entry's
    rows = [RunRow(r["label"], "all", "all", int(s), v, 0) for r in doc["entries"] for s, v in r["per_seed"].items()]
    chart = ProbeResult(config={}, encoders=[], rows=rows, expert={}, seconds={})
    paths = {"json": out / "compare.json", "md": out / "compare.md", "png": out / "compare.png"}
    bar_chart(chart, paths["png"], width=max(900, 150 * len(doc["entries"]) + 80), groups=["mean"])
    write_bytes_atomic(paths["md"], compare_markdown(doc).encode())
    write_json_atomic(paths["json"], doc)
    return {k: str(v) for k, v in paths.items()}

