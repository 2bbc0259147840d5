"""`scr-ft inspect`: what a manifest holds, in numbers and pictures.

Writes `contact_sheet.png` (random samples with their captions) and `caption_lengths.png` (a
histogram of caption length in words, per source) and returns a text report. With `rejected`,
also `rejected.png`: per filter, the thumbnails of rejected frames the build kept (so no video
is decoded again) and near-duplicate rows beside the row they duplicate.
"""

from __future__ import annotations

import textwrap
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pyarrow.compute as pc

from .licenses import is_non_commercial
from .manifest import Manifest

_SOURCE_COLOURS = {"epic_kitchens_100": (60, 140, 230), "ssv2": (80, 190, 90), "bridge_v2": (220, 120, 60)}


@dataclass
class InspectReport:
    text: str
    contact_sheet: Path | None
    caption_histogram: Path | None
    problems: list[str] = field(default_factory=list)
    rejected_sheet: Path | None = None


def inspect_manifest(root: str | Path, out_dir: str | Path | None = None, samples: int = 24, seed: int = 0,
                     verify: bool = False, rejected: bool = False) -> InspectReport:
    manifest = Manifest(root)
    if out_dir:
        out = Path(out_dir)
    elif "://" in str(root) and not str(root).startswith("file://"):  # not a folder here: beside us, named
        out = Path(f"inspect-{str(root).rstrip('/').rsplit('/', 1)[-1]}")
    else:
        out = Path(str(root).removeprefix("file://")) / "inspect"
    out.mkdir(parents=True, exist_ok=True)
    s = manifest.summary
    lines = [(f"manifest {root}: {s['name']}, format v{s['format_version']}, {s['total_rows']} rows, "
              f"{len(s['shards'])} shards, {s['image_size']} px, {s['frames_per_clip']} frames/clip "
              f"({s['window']}), seed {s['seed']}")]
    lines.append(f"{'source':<20}{'clips':>9}{'ok':>9}{'rows':>10}  skipped / failed (by reason)")
    for source, c in s["per_source"].items():
        reasons = "; ".join(f"{kind} {r}={n}" for kind in ("skipped", "failed") for r, n in sorted(c[kind].items()))
        lines.append(f"{source:<20}{c['clips']:>9}{c['clips_ok']:>9}{c['rows']:>10}  {reasons or '-'}")
        filtered = "; ".join(f"{r}={n}" for r, n in sorted(c.get("rejected_frames", {}).items()))
        if filtered or c.get("duplicate_rows"):
            lines.append(f"{'':<20}filters: rejected frames {filtered or '-'}; replacement frames "
                         f"{c.get('replacement_frames', 0)}; near-duplicate rows {c.get('duplicate_rows', 0)}")
    lines.append(license_line(manifest))
    errors = manifest.errors()
    failed = errors.filter(pc.equal(errors.column("status"), "failed"))
    for row in failed.slice(0, 5).to_pylist():
        lines.append(f"  failed {row['source']} {row['clip_id']}: {row['reason']}: {row['detail']}")
    if failed.num_rows > 5:
        lines.append(f"  ... {failed.num_rows - 5} more failed clips in {Path(root) / 'errors'}")

    problems = manifest.verify() if verify else []
    if verify and not problems:  # the licence counts read the shards: only once their sha256 match
        problems = license_count_problems(manifest)
    if problems:  # do not read shards that fail their checksum
        return InspectReport("\n".join(lines + [f"PROBLEM: {p}" for p in problems]), None, None, problems)
    meta = manifest.table(["source", "caption", "image_sha256"])
    captions, sources = meta.column("caption").to_pylist(), meta.column("source").to_pylist()
    if meta.num_rows != manifest.num_rows:
        problems.append(f"shards hold {meta.num_rows} rows, manifest.json says {manifest.num_rows}")
    duplicates = meta.num_rows - len(set(meta.column("image_sha256").to_pylist()))
    lengths = [len(c.split()) for c in captions]
    if lengths:
        lines.append(f"caption length (words): min {min(lengths)}, median {int(np.median(lengths))}, "
                     f"max {max(lengths)}; {len(set(captions))} distinct captions; {duplicates} duplicate images")
    sheet = hist = None
    if lengths:
        hist = out / "caption_lengths.png"
        cv2.imwrite(str(hist), caption_histogram(lengths, sources))
        sheet = out / "contact_sheet.png"
        cv2.imwrite(str(sheet), contact_sheet(manifest, samples, seed))
        lines.append(f"contact sheet: {sheet}\ncaption histogram: {hist}")
    rejected_path = None
    if rejected:
        image, drawn = rejected_sheet(manifest)
        if drawn:
            rejected_path = out / "rejected.png"
            cv2.imwrite(str(rejected_path), image)
            lines.append(f"rejected frames ({drawn} drawn, by filter): {rejected_path}")
        else:
            lines.append("rejected frames: none (the recipe's filters rejected nothing, or it has no filters)")
    lines += [f"PROBLEM: {p}" for p in problems]
    if verify and not problems:
        lines.append("verify: every shard matches its sha256 and row count")
    return InspectReport("\n".join(lines), sheet, hist, problems, rejected_path)


def license_count_problems(manifest: Manifest) -> list[str]:
    """Where manifest.json's rows per licence (what the card and `inspect` report) disagree with
    the shards' `license` column (what the rows really are): an edited or stale summary."""
    from collections import Counter

    from .licenses import UNSTATED

    stated = manifest.summary.get("licenses")
    if stated is None:  # before format 3: counted from the shards anyway
        return []
    actual = Counter(v or UNSTATED for v in manifest.table(["license"]).column("license").to_pylist())
    wrong = sorted(k for k in set(stated) | set(actual) if int(stated.get(k, 0)) != actual.get(k, 0))
    return [f"{manifest.folder.uri('manifest.json')}: licence {k!r}: {stated.get(k, 0)} rows stated, "
            f"{actual.get(k, 0)} in the shards" for k in wrong]


def license_line(manifest: Manifest) -> str:
    counts = manifest.license_rows()
    nc = [lic for lic in counts if is_non_commercial(lic)]
    text = "licences (rows): " + ("; ".join(f"{lic} {n}" for lic, n in counts.items()) or "-")
    return text + (f"  [non-commercial terms: {', '.join(nc)}]" if nc else "")


def _pick_rows(manifest: Manifest, samples: int, seed: int) -> list[tuple[int, int]]:
    counts = [sh["rows"] for sh in manifest.summary["shards"]]
    total = sum(counts)
    chosen = np.sort(np.random.default_rng(seed).choice(total, size=min(samples, total), replace=False))
    starts = np.cumsum([0] + counts)
    shards = np.searchsorted(starts, chosen, side="right") - 1
    return [(int(s), int(g - starts[s])) for s, g in zip(shards, chosen)]


def contact_sheet(manifest: Manifest, samples: int = 24, seed: int = 0, tile: int = 192, cols: int = 6) -> np.ndarray:
    """A grid of random samples (seeded), each with its source colour bar and wrapped caption."""
    picks = _pick_rows(manifest, samples, seed)
    by_shard: dict[int, list[int]] = {}
    for shard, offset in picks:
        by_shard.setdefault(shard, []).append(offset)
    rows = []
    for shard, offsets in sorted(by_shard.items()):
        table = manifest.read_shard(shard, ["image", "caption", "source", "clip_id"]).take(offsets)
        rows.extend(table.to_pylist())
    caption_h, font = 46, cv2.FONT_HERSHEY_SIMPLEX
    cols = max(1, min(cols, len(rows)))
    grid_rows = (len(rows) + cols - 1) // cols
    sheet = np.full((grid_rows * (tile + caption_h), cols * tile, 3), 255, np.uint8)
    for i, row in enumerate(rows):
        y, x = (i // cols) * (tile + caption_h), (i % cols) * tile
        img = cv2.imdecode(np.frombuffer(row["image"], np.uint8), cv2.IMREAD_COLOR)
        sheet[y : y + tile, x : x + tile] = cv2.resize(img, (tile, tile), interpolation=cv2.INTER_AREA)
        sheet[y + tile : y + tile + 4, x : x + tile] = _SOURCE_COLOURS.get(row["source"], (128, 128, 128))
        for j, text in enumerate(textwrap.wrap(row["caption"], 34)[:3]):
            cv2.putText(sheet, text, (x + 3, y + tile + 17 + 12 * j), font, 0.33, (20, 20, 20), 1, cv2.LINE_AA)
    return sheet


def _near_duplicate_pairs(manifest: Manifest, limit: int) -> list[dict]:
    """Up to `limit` rows marked duplicate_of, each as a thumbnail beside its original."""
    marked, wanted = [], set()
    for i in range(len(manifest.summary["shards"])):
        t = manifest.read_shard(i, ["sample_id", "duplicate_of"]).to_pylist()
        for j, r in enumerate(t):
            if r["duplicate_of"] is not None and len(marked) < limit:
                marked.append((i, j, r))
                wanted.update((r["sample_id"], r["duplicate_of"]))
        if len(marked) >= limit:
            break
    if not marked:
        return []
    images = {}
    for i in range(len(manifest.summary["shards"])):
        t = manifest.read_shard(i, ["sample_id"]).column("sample_id").to_pylist()
        take = [j for j, sid in enumerate(t) if sid in wanted]
        if take:
            for r in manifest.read_shard(i, ["sample_id", "image"]).take(take).to_pylist():
                images[r["sample_id"]] = r["image"]
    out = []
    for _, _, r in marked:
        pair = [_decode(images[r["sample_id"]]), _decode(images[r["duplicate_of"]])]
        out.append({"image": np.concatenate(pair, axis=1), "label": f"{r['sample_id']}",
                    "detail": f"duplicate of {r['duplicate_of']}"})
    return out


def _decode(data: bytes) -> np.ndarray:
    return cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)


def rejected_sheet(manifest: Manifest, per_reason: int = 12, tile: int = 128) -> tuple[np.ndarray, int]:
    """One band per filter: rejected frames with clip, frame and the measured value; near-duplicate
    rows of the cross-clip pass as (duplicate | original) pairs. Returns (image, tiles drawn)."""
    bands: dict[str, list[dict]] = {}
    for r in manifest.rejected().to_pylist():
        band = bands.setdefault(r["reason"], [])
        if len(band) < per_reason:
            band.append({"image": _decode(r["image"]), "label": f"{r['clip_id']} f{r['frame_index']}",
                         "detail": r["detail"]})
    pairs = _near_duplicate_pairs(manifest, per_reason // 2) if manifest.summary.get("total_duplicate_rows") else []
    if pairs:
        bands["near_duplicates (duplicate_of, across clips)"] = pairs
    font, head_h, label_h, width = cv2.FONT_HERSHEY_SIMPLEX, 26, 34, 6 * tile
    blocks = []
    for reason, items in bands.items():
        total = sum(c.get("rejected_frames", {}).get(reason, 0) for c in manifest.summary["per_source"].values())
        head = np.full((head_h, width, 3), 235, np.uint8)
        count = f"{total} frames rejected" if total else f"{len(items)} shown"
        cv2.putText(head, f"{reason}: {count}", (6, 18), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        blocks.append(head)
        x, row = 0, np.full((tile + label_h, width, 3), 255, np.uint8)
        for item in items:
            h, w = item["image"].shape[:2]
            tw = tile * max(1, round(w / h))
            if x + tw > width:
                blocks.append(row)
                x, row = 0, np.full((tile + label_h, width, 3), 255, np.uint8)
            row[:tile, x : x + tw] = cv2.resize(item["image"], (tw, tile), interpolation=cv2.INTER_AREA)
            for j, text in enumerate((item["label"][-28 * tw // tile:], item["detail"][: 28 * tw // tile])):
                cv2.putText(row, text, (x + 2, tile + 13 + 13 * j), font, 0.32, (20, 20, 20), 1, cv2.LINE_AA)
            x += tw
        blocks.append(row)
    drawn = sum(len(v) for v in bands.values())
    return (np.concatenate(blocks) if blocks else np.full((1, width, 3), 255, np.uint8)), drawn


def caption_histogram(lengths: list[int], sources: list[str], width: int = 640, height: int = 320) -> np.ndarray:
    """Stacked bars of caption length (words) per source, drawn with OpenCV."""
    img = np.full((height, width, 3), 255, np.uint8)
    font = cv2.FONT_HERSHEY_SIMPLEX
    top, bottom, left = 30, height - 40, 40
    max_len = max(lengths)
    per_source = {s: Counter(n for n, src in zip(lengths, sources) if src == s) for s in dict.fromkeys(sources)}
    totals = Counter(lengths)
    peak = max(totals.values())
    bar_w = max(2, (width - left - 20) // (max_len + 1))
    for n in range(max_len + 1):
        y = bottom
        for source, counter in per_source.items():
            h = int((bottom - top) * counter.get(n, 0) / peak)
            if h:
                cv2.rectangle(img, (left + n * bar_w, y - h), (left + (n + 1) * bar_w - 2, y),
                              _SOURCE_COLOURS.get(source, (128, 128, 128)), -1)
                y -= h
        if n % max(1, (max_len + 1) // 10) == 0:
            cv2.putText(img, str(n), (left + n * bar_w, bottom + 15), font, 0.4, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.line(img, (left, bottom), (width - 10, bottom), (0, 0, 0), 1)
    cv2.putText(img, f"caption length (words); peak {peak} rows", (left, 18), font, 0.45, (0, 0, 0), 1, cv2.LINE_AA)
    for i, source in enumerate(per_source):
        cv2.putText(img, source, (width - 170, 40 + 16 * i), font, 0.4,
                    _SOURCE_COLOURS.get(source, (128, 128, 128)), 1, cv2.LINE_AA)
    return img
