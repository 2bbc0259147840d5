"""Feed scr-ft commands bad inputs and classify how each one ends.

    python bench/bad_input_sweep.py [--only NAME[,NAME]] [--keep] [--repo CHECKOUT]

Every case writes its own damaged copy of a valid base (the sample data of `make-sample-data`,
a synthetic manifest, a 1-step run of the tiny model) into a temp folder and runs one `scr-ft`
command as a subprocess. Each ends as one of:

  clean   exit 2 with an `error: ...` line and no traceback, or exit 0 with the bad input
          recorded as a row in errors/ (a reason other than unexpected_error / timeout /
          worker_crashed, which are the build's catch-alls for a crash or a hang), or exit 0
          where that is the right answer (stated per case, e.g. a UTF-16 CSV read correctly)
  crash   a traceback, exit 1 or another code, a signal, or no end within the case's time limit
  silent  exit 0 and the bad input was accepted: rows made from it and no errors/ row

Per case, `clean` says what counts as clean. The table gives the exit code, the class and the
first line of stderr; the last line is `N cases: clean X, crash Y, silent Z`.
"""

from __future__ import annotations

import argparse
import json
import os
import pickle
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[1]  # the fixtures' helpers come from here
sys.path.insert(0, str(REPO))
TARGET = REPO  # the checkout whose scr-ft the commands run (--repo)

# build failures that mean the code crashed or hung on the input, not that it judged it
_CATCH_ALL = {"unexpected_error", "timeout", "worker_crashed"}


@dataclass
class Base:
    """The valid inputs every case starts from (built once)."""

    tmp: Path
    data: Path  # make-sample-data output
    manifest: Path  # a 2-shard synthetic manifest (64 px), what training reads
    built: Path  # a manifest build-dataset wrote from the sample's Bridge trajectories
    model: Path  # tiny-model
    run: Path  # a run with checkpoint-1


@dataclass
class Outcome:
    rc: int | None  # None: killed at the time limit
    stderr: str
    folder: Path  # where the case wrote


@dataclass
class Case:
    name: str
    clean: str  # what counts as clean for this case
    prepare: Callable[[Base, Path], list[str]]  # writes the bad input into the folder; returns scr-ft argv
    judge_ok: Callable[[Outcome], str] | None = None  # exit 0: "clean" or "silent" (default: silent)
    timeout: float = 120.0
    env: dict[str, str] | None = None


def scr_ft(argv: list[str], timeout: float, env: dict[str, str] | None = None) -> tuple[int | None, str]:
    full_env = {**os.environ, "PYTHONPATH": str(TARGET), "OMP_NUM_THREADS": "1", **(env or {})}
    try:
        p = subprocess.run([sys.executable, "-m", "scr_ft.cli", *argv], cwd=TARGET, env=full_env,
                           capture_output=True, text=True, errors="replace", timeout=timeout, check=False)
    except subprocess.TimeoutExpired as e:
        err = e.stderr.decode(errors="replace") if isinstance(e.stderr, bytes) else (e.stderr or "")
        return None, err
    return p.returncode, p.stderr


def classify(case: Case, out: Outcome) -> str:
    if out.rc is None or out.rc < 0 or "Traceback (most recent call last)" in out.stderr:
        return "crash"
    if out.rc == 2:
        return "clean" if any(line.startswith("error: ") for line in out.stderr.splitlines()) else "crash"
    if out.rc == 0:
        return case.judge_ok(out) if case.judge_ok else "silent"
    return "crash"


# --- helpers for building cases -----------------------------------------------------------------

def recipe(folder: Path, sources: list[dict], **top) -> Path:
    path = folder / "recipe.yaml"
    path.write_text(yaml.safe_dump({"name": "sweep", "seed": 0, "clips_per_shard": 4, **top, "sources": sources},
                                   sort_keys=False))
    return path


def copy_data(base: Base, folder: Path) -> Path:
    shutil.copytree(base.data, folder / "data")
    return folder / "data"


def epic(data: Path) -> dict:
    return {"kind": "epic_kitchens_100", "annotations": str(data / "EPIC_100_train.csv"),
            "media": str(data / "EPIC-KITCHENS")}


def ssv2(data: Path) -> dict:
    return {"kind": "ssv2", "annotations": str(data / "labels" / "train.json"),
            "media": str(data / "20bn-something-something-v2")}


def bridge(data: Path) -> dict:
    return {"kind": "bridge_v2", "media": str(data / "bridge" / "raw")}


def build(folder: Path, rec: Path, *extra: str) -> list[str]:
    return ["build-dataset", str(rec), "--out", str(folder / "out"), "--quiet", "--workers", "0", *extra]


def trajectories(data: Path) -> list[Path]:
    return sorted(p.parent for p in (data / "bridge" / "raw").rglob("images0"))


def built(out: Outcome) -> tuple[list[dict], list[dict]]:
    """(rows without the image, errors/ rows) of the case's manifest."""
    from scr_ft.manifest import Manifest

    m = Manifest(out.folder / "out")
    cols = ["source", "clip_id", "caption", "media_path", "frame_index"]
    rows = [r for i in range(len(m.summary["shards"])) for r in m.read_shard(i, cols).to_pylist()]
    return rows, m.errors().to_pylist()


def error_row_for(match: Callable[[dict], bool], reasons: set[str] | None = None) -> Callable[[Outcome], str]:
    """exit 0 is clean when an errors/ row matches (with one of `reasons`, if given, and never a catch-all)."""
    def judge(out: Outcome) -> str:
        _, errors = built(out)
        hits = [e for e in errors if match(e)]
        if any(e["reason"] in _CATCH_ALL for e in hits):
            return "crash"
        if hits and (reasons is None or any(e["reason"] in reasons for e in hits)):
            return "clean"
        return "silent"
    return judge


def mentions(text: str) -> Callable[[dict], bool]:
    return lambda e: text in e["clip_id"] or text in e["detail"] or text in (e.get("media_path") or "")


def jpeg_bomb(width: int, height: int) -> bytes:
    """A small valid JPEG whose frame header claims width x height."""
    import cv2
    import numpy as np

    data = cv2.imencode(".jpg", np.full((16, 16, 3), 90, np.uint8))[1].tobytes()
    i = 2
    while data[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(data[i + 2 : i + 4], "big")
    return data[: i + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + data[i + 9 :]


def epic_rows(data: Path) -> list[dict]:
    import csv

    with open(data / "EPIC_100_train.csv", newline="", encoding="utf-8") as f:
        return list(csv.DictReader(f))


def write_epic(data: Path, rows: list[dict], encoding: str = "utf-8") -> None:
    import csv
    import io

    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=list(rows[0]))
    w.writeheader()
    w.writerows(rows)
    (data / "EPIC_100_train.csv").write_bytes(buf.getvalue().encode(encoding))


def train(base: Base, folder: Path, data: Path, *extra: str, output: Path | None = None) -> list[str]:
    return ["train", "--data", str(data), "--pretrained", str(base.model), "--output-dir",
            str(output or folder / "run"), "--cpu", "--report-to", "none", "--max-steps", "1", "--batch-size", "2",
            "--resolution", "32", "--allow-resize", "--num-workers", "0", "--checkpoint-every", "1", *extra]


def copy_run(base: Base, folder: Path) -> Path:
    shutil.copytree(base.run, folder / "run")
    return folder / "run"


def refresh_complete(ckpt: Path, rel: str) -> None:
    """Update COMPLETE.json for a replaced file, as a careful tamperer would."""
    from scr_ft.fs import sha256_file

    complete = ckpt / "COMPLETE.json"
    doc = json.loads(complete.read_text())
    files = doc.get("files", doc)
    files[rel] = {"size": (ckpt / rel).stat().st_size, "sha256": sha256_file(ckpt / rel)}
    complete.write_text(json.dumps(doc))


class _Marker:
    """Unpickling this writes a file: proof that untrusted pickle data was executed."""

    def __init__(self, path: str):
        self.path = path

    def __reduce__(self):
        return (open, (self.path, "w"))


# --- the cases ------------------------------------------------------------------------------------

def _alias_bomb(base: Base, folder: Path) -> list[str]:
    data = base.data
    lines = ['l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    lines += [f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]" for i in range(1, 9)]
    text = "anchors:\n" + "".join(f"  {x}\n" for x in lines)
    text += yaml.safe_dump({"name": "bomb", "sources": [bridge(data)]}, sort_keys=False)
    text += "caption_template: *l8\n"
    (folder / "recipe.yaml").write_text(text)
    return build(folder, folder / "recipe.yaml")


def _binary_recipe(base: Base, folder: Path) -> list[str]:
    (folder / "recipe.yaml").write_bytes(bytes(range(256)) * 8)
    return build(folder, folder / "recipe.yaml")


def _jpeg_bomb(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    # 144 MP: above the default 100 MP limit, yet cheap enough to let the unguarded decode time out
    for img in (trajectories(data)[0] / "images0").glob("im_*.jpg"):
        img.write_bytes(jpeg_bomb(12000, 12000))
    return ["build-dataset", str(recipe(folder, [bridge(data)], clip_timeout_s=15)), "--out", str(folder / "out"),
            "--quiet", "--workers", "1"]


def _epic_latin1(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    rows = epic_rows(data)
    rows[0]["narration"] = "open the caf\u00e9 drawer"
    write_epic(data, rows, "latin-1")
    return build(folder, recipe(folder, [epic(data)]))


def _epic_utf16(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    write_epic(data, epic_rows(data), "utf-16")  # with its BOM, as Excel's "Unicode text" saves it
    return build(folder, recipe(folder, [epic(data)]))


def _epic_rows_read(out: Outcome) -> str:
    rows, _ = built(out)
    return "clean" if any(r["source"] == "epic_kitchens_100" for r in rows) else "silent"


def _epic_huge_narration(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    rows = epic_rows(data)
    rows[0]["narration"] = "take " + "x" * 140_000
    write_epic(data, rows)
    return build(folder, recipe(folder, [epic(data)]))


def _epic_nul(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    rows = epic_rows(data)
    rows[0]["narration"] = "open the\x00 drawer"
    write_epic(data, rows)
    folder.joinpath("bad_id").write_text(rows[0]["narration_id"])
    return build(folder, recipe(folder, [epic(data)]))


def _judge_nul(out: Outcome) -> str:
    bad = out.folder.joinpath("bad_id").read_text()
    rows, errors = built(out)
    if any(e["clip_id"] == bad for e in errors):
        return "clean"
    return "silent" if any("\x00" in r["caption"] for r in rows) else "clean"


def _epic_duplicate_id(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    rows = epic_rows(data)
    rows[1]["narration_id"] = rows[0]["narration_id"]
    write_epic(data, rows)
    folder.joinpath("bad_id").write_text(rows[0]["narration_id"])
    return build(folder, recipe(folder, [epic(data)]))


def _judge_duplicate(out: Outcome) -> str:
    bad = out.folder.joinpath("bad_id").read_text()
    rows, errors = built(out)
    if any(e["clip_id"] == bad for e in errors):
        return "clean"
    # one clip gives frames_per_clip (4) rows: more under one id means both narrations went in under it
    return "silent" if sum(r["clip_id"] == bad for r in rows) > 4 else "clean"


def _epic_participant_escape(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    rows = epic_rows(data)
    row = next(r for r in rows if r["video_id"] == "P01_01")
    outside = data / "x" / "videos"  # EPIC-KITCHENS/../x: outside the media root
    outside.mkdir(parents=True)
    shutil.copy(data / "EPIC-KITCHENS" / "P01" / "videos" / "P01_01.MP4", outside / "P01_01.MP4")
    row["participant_id"] = "../x"
    write_epic(data, rows)
    return build(folder, recipe(folder, [epic(data)]))


def _rows_from(text: str) -> Callable[[Outcome], str]:
    """exit 0: silent when rows were made from media whose path holds `text`, else clean if an
    errors/ row names it."""
    def judge(out: Outcome) -> str:
        rows, _ = built(out)
        if any(text in (r["media_path"] or "") or text in r["clip_id"] for r in rows):
            return "silent"
        return error_row_for(mentions(text))(out)
    return judge


def _ssv2_id_escape(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    media = data / "20bn-something-something-v2"
    (data / "outside").mkdir()
    shutil.copy(next(media.glob("*.webm")), data / "outside" / "x.webm")
    labels = json.loads((data / "labels" / "train.json").read_text())
    labels.append({"id": "../outside/x", "label": "Pushing something", "template": "Pushing [something]",
                   "placeholders": ["something"]})
    (data / "labels" / "train.json").write_text(json.dumps(labels))
    return build(folder, recipe(folder, [ssv2(data)]))


def _ssv2_label_dict(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    labels = json.loads((data / "labels" / "train.json").read_text())
    labels[0]["label"] = {"text": "Pushing something"}
    (data / "labels" / "train.json").write_text(json.dumps(labels))
    folder.joinpath("bad_id").write_text(str(labels[0]["id"]))
    return build(folder, recipe(folder, [ssv2(data)]))


def _judge_bad_id(out: Outcome) -> str:
    bad = out.folder.joinpath("bad_id").read_text()
    return error_row_for(lambda e: e["clip_id"] == bad)(out)


def _frame_symlink_outside(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    traj = trajectories(data)[0]
    outside = folder / "elsewhere"
    outside.mkdir()
    for img in (traj / "images0").glob("im_*.jpg"):
        shutil.move(img, outside / img.name)
        img.symlink_to(outside / img.name)
    folder.joinpath("bad_id").write_text(traj.name)
    return build(folder, recipe(folder, [bridge(data)]))


def _judge_traj(out: Outcome) -> str:
    bad = out.folder.joinpath("bad_id").read_text()
    return error_row_for(lambda e: e["clip_id"] == bad or e["clip_id"].endswith("/" + bad))(out)


def _bridge_binary_lang(base: Base, folder: Path) -> list[str]:
    data = copy_data(base, folder)
    traj = next(t for t in trajectories(data) if (t / "lang.txt").exists())
    (traj / "lang.txt").write_bytes(b"\x89\xfe\x00\xff" + bytes(range(128, 256)))
    folder.joinpath("bad_id").write_text(traj.name)
    return build(folder, recipe(folder, [bridge(data)]))


def _epic_and_build_base(base: Base, folder: Path) -> Path:
    data = copy_data(base, folder)
    return recipe(folder, [bridge(data)])


def _out_is_a_file(base: Base, folder: Path) -> list[str]:
    rec = _epic_and_build_base(base, folder)
    (folder / "out").write_text("a file, not a folder\n")
    return build(folder, rec)


def _resume_read_only(base: Base, folder: Path) -> list[str]:
    rec = _epic_and_build_base(base, folder)
    hook = folder / "hook"
    hook.mkdir()
    # tests may run as root, where a read-only chmod does not stop writes: the lock file's creation
    # fails as on a read-only mount instead
    (hook / "sitecustomize.py").write_text(
        "import errno, os\n_open = os.open\n"
        "def _ro(path, *a, **k):\n"
        "    if str(path).endswith('.scr-ft.lock') or '.scr-ft.lock' in os.path.basename(str(path)):\n"
        "        raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))\n"
        "    return _open(path, *a, **k)\nos.open = _ro\n")
    (folder / "out").mkdir()
    return build(folder, rec, "--resume")


def _manifest_copy(base: Base, folder: Path, built_one: bool = False) -> Path:
    shutil.copytree(base.built if built_one else base.manifest, folder / "m")
    return folder / "m"


def _rewrite_summary(m: Path, shard: Path, rows: int | None = None) -> None:
    """manifest.json updated for a replaced first shard, as a careful tamperer would."""
    from scr_ft.fs import sha256_file

    summary = json.loads((m / "manifest.json").read_text())
    entry = summary["shards"][0]
    entry["sha256"] = sha256_file(shard)
    if rows is not None:
        summary["total_rows"] -= entry["rows"] - rows
        entry["rows"] = rows
    (m / "manifest.json").write_text(json.dumps(summary))


def _first_shard(m: Path) -> Path:
    return m / json.loads((m / "manifest.json").read_text())["shards"][0]["file"]


def _truncate_shard(base: Base, folder: Path, built_one: bool = False) -> Path:
    m = _manifest_copy(base, folder, built_one)
    shard = _first_shard(m)
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    _rewrite_summary(m, shard)  # the checksum updated along with it
    return m


def _symlink_shard(base: Base, folder: Path) -> Path:
    m = _manifest_copy(base, folder, built_one=True)
    shard = _first_shard(m)
    real = folder / "real.parquet"
    shutil.move(shard, real)
    shard.symlink_to(real)
    return m


def _zero_row_manifest(base: Base, folder: Path) -> Path:
    from tests.synthetic import write_synthetic_manifest

    return write_synthetic_manifest(folder / "m", [0], image_size=64)


def _zero_row_shard(base: Base, folder: Path) -> Path:
    """The built manifest with its first shard replaced by an empty one (recorded as 0 rows)."""
    import pyarrow.parquet as pq

    m = _manifest_copy(base, folder, built_one=True)
    shard = _first_shard(m)
    pq.write_table(pq.read_table(shard).schema.empty_table(), shard)
    _rewrite_summary(m, shard, rows=0)
    return m


def _inspect(m: Path, folder: Path, *extra: str) -> list[str]:
    return ["inspect", str(m), "--out", str(folder / "inspect"), *extra]


def _zero_rows_inspected(out: Outcome) -> str:
    return "clean"  # an empty shard described without a traceback is the right answer


def _tamper_checkpoint(base: Base, folder: Path) -> list[str]:
    run = copy_run(base, folder)
    weights = next((run / "checkpoint-1" / "unet").glob("*.safetensors"))
    raw = bytearray(weights.read_bytes())
    raw[len(raw) // 2] ^= 0xFF
    weights.write_bytes(bytes(raw))
    # one more step, so training goes on from the tampered weights
    return train(base, folder, base.manifest, "--resume", str(run / "checkpoint-1"), "--max-steps", "2", output=run)


def _pickle_optimizer(base: Base, folder: Path) -> list[str]:
    run = copy_run(base, folder)
    ckpt = run / "checkpoint-1"
    with open(ckpt / "optimizer.pt", "wb") as f:
        pickle.dump({"state": _Marker(str(folder / "UNPICKLED"))}, f)
    refresh_complete(ckpt, "optimizer.pt")
    return train(base, folder, base.manifest, "--resume", str(ckpt), output=run)


def _judge_unpickled(out: Outcome) -> str:
    return "silent" if (out.folder / "UNPICKLED").exists() else "clean"


def _output_dir_is_a_file(base: Base, folder: Path) -> list[str]:
    (folder / "run").write_text("a file\n")
    return train(base, folder, base.manifest)


def _export_out_is_a_file(base: Base, folder: Path, *extra: str) -> list[str]:
    (folder / "export").write_text("a file\n")
    return ["export", str(base.run), "--out", str(folder / "export"), *extra]


CASES = [
    Case("recipe_alias_bomb", "exit 2 naming the recipe (YAML aliases refused), within 60 s", _alias_bomb,
         timeout=60),
    Case("recipe_binary", "exit 2 naming the recipe", _binary_recipe),
    Case("jpeg_decompression_bomb", "exit 0, the trajectory an errors/ row image_too_large", _jpeg_bomb,
         error_row_for(mentions("traj"), {"image_too_large"}), timeout=180),
    Case("epic_csv_latin1", "exit 2 naming the CSV (not UTF-8, with the line)", _epic_latin1),
    Case("epic_csv_utf16", "exit 0 with the EPIC rows (UTF-16 BOM decoded), or exit 2 naming the CSV",
         _epic_utf16, _epic_rows_read),
    Case("epic_narration_over_csv_field_limit", "exit 2 naming the CSV and row, or an errors/ row for it",
         _epic_huge_narration, error_row_for(lambda e: True)),
    Case("epic_nul_in_narration", "exit 2, or an errors/ row for the narration (never a caption with NUL)",
         _epic_nul, _judge_nul),
    Case("epic_duplicate_narration_id", "exit 2, or an errors/ row for the repeated id", _epic_duplicate_id,
         _judge_duplicate),
    Case("epic_participant_id_escapes_root", "exit 2, or an errors/ row; no rows from EPIC-KITCHENS/../x",
         _epic_participant_escape, _rows_from("../x")),
    Case("ssv2_id_escapes_root", "exit 2, or an errors/ row; no rows from ../outside/x.webm", _ssv2_id_escape,
         _rows_from("../outside")),
    Case("ssv2_label_is_a_dict", "exit 2, or an errors/ row for that id", _ssv2_label_dict, _judge_bad_id),
    Case("bridge_frame_symlink_outside_root", "exit 2, or an errors/ row for the trajectory",
         _frame_symlink_outside, _judge_traj),
    Case("bridge_binary_lang_txt", "exit 2, or an errors/ row for the trajectory", _bridge_binary_lang,
         _judge_traj),
    Case("build_out_is_a_file", "exit 2 naming --out", _out_is_a_file),
    Case("build_resume_read_only", "exit 2 naming the lock file", _resume_read_only),
    Case("inspect_truncated_shard_sha_updated", "exit 2 naming the shard",
         lambda b, f: _inspect(_truncate_shard(b, f, built_one=True), f)),
    Case("train_truncated_shard_sha_updated", "exit 2 naming the shard",
         lambda b, f: train(b, f, _truncate_shard(b, f)), timeout=240),
    Case("inspect_symlinked_shard", "exit 2 naming the shard", lambda b, f: _inspect(_symlink_shard(b, f), f)),
    Case("inspect_zero_row_shard", "exit 0 describing an empty manifest, or exit 2",
         lambda b, f: _inspect(_zero_row_shard(b, f), f), _zero_rows_inspected),
    Case("train_zero_row_shard", "exit 2 (nothing to train on)",
         lambda b, f: train(b, f, _zero_row_manifest(b, f)), timeout=240),
    Case("train_output_dir_is_a_file", "exit 2 naming --output-dir", _output_dir_is_a_file, timeout=240),
    Case("export_out_is_a_file", "exit 2 naming --out", _export_out_is_a_file, timeout=240),
    Case("export_overwrite_onto_a_file", "exit 2 naming --out, the file left as it was",
         lambda b, f: _export_out_is_a_file(b, f, "--overwrite"), timeout=240),
    Case("resume_tampered_checkpoint_byte", "exit 2 naming the checkpoint file", _tamper_checkpoint, timeout=240),
    Case("resume_pickle_optimizer_pt", "exit 2 naming optimizer.pt; never unpickled", _pickle_optimizer,
         _judge_unpickled, timeout=240),
]


def make_base(tmp: Path) -> Base:
    from tests.synthetic import write_synthetic_manifest

    data = tmp / "base" / "data"
    manifest = write_synthetic_manifest(tmp / "base" / "manifest", [4, 4], image_size=64)
    model, run = tmp / "base" / "tiny", tmp / "base" / "run"
    for argv in (["make-sample-data", str(data)], ["tiny-model", str(model)]):
        rc, err = scr_ft(argv, 300)
        if rc != 0:
            raise SystemExit(f"base: scr-ft {' '.join(argv)} failed:\n{err}")
    built = tmp / "base" / "built"
    base = Base(tmp, data, manifest, built, model, run)
    rec = recipe(tmp / "base", [bridge(data)], clips_per_shard=2)
    rc, err = scr_ft(["build-dataset", str(rec), "--out", str(built), "--quiet", "--workers", "0"], 300)
    if rc != 0:
        raise SystemExit(f"base: build-dataset failed:\n{err}")
    rc, err = scr_ft(train(base, tmp / "base", manifest, output=run), 300)
    if rc != 0 or not (run / "checkpoint-1").is_dir():
        raise SystemExit(f"base: the 1-step training run failed:\n{err}")
    return base


def first_line(text: str) -> str:
    """What ended the command: its `error:` line, else a traceback's exception line, else the last line."""
    lines = [x for x in text.splitlines() if x.strip()]
    line = next((x for x in lines if x.startswith("error: ")), None)
    if line is None:
        line = next((x for x in reversed(lines) if not x.startswith(" ") and "Error" in x), lines[-1] if lines else "")
    return line if len(line) <= 110 else line[:107] + "..."


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--only", help="comma-separated case names")
    ap.add_argument("--keep", action="store_true", help="keep the temp folder (printed)")
    ap.add_argument("--repo", type=Path, help="run another checkout's scr-ft (e.g. an older commit's worktree)")
    args = ap.parse_args()
    global TARGET
    TARGET = (args.repo or REPO).resolve()
    cases = CASES
    if args.only:
        wanted = set(args.only.split(","))
        cases = [c for c in CASES if c.name in wanted]
        if unknown := wanted - {c.name for c in cases}:
            ap.error(f"unknown cases {sorted(unknown)}; known: {', '.join(c.name for c in CASES)}")
    tmp = Path(tempfile.mkdtemp(prefix="scr-ft-bad-input-"))
    start = time.monotonic()
    try:
        base = make_base(tmp)
        print(f"base ready in {time.monotonic() - start:.0f} s ({tmp})", flush=True)
        results = []
        for case in cases:
            folder = tmp / case.name
            folder.mkdir()
            t0 = time.monotonic()
            argv = case.prepare(base, folder)
            env = dict(case.env or {})
            if (folder / "hook").is_dir():
                env["PYTHONPATH"] = os.pathsep.join([str(folder / "hook"), str(TARGET)])
            rc, err = scr_ft(argv, case.timeout, env)
            out = Outcome(rc, err, folder)
            try:
                kind = classify(case, out)
            except Exception as e:  # noqa: BLE001 - a judge that cannot read the output: the command misbehaved
                kind, err = "crash", f"judge: {type(e).__name__}: {e}\n{err}"
            seconds = time.monotonic() - t0
            said = first_line(err) if rc != 0 else ""  # a run that went through has only logs to show
            results.append((case, rc, kind, seconds, said))
            print(f"{case.name:<38} {'-' if rc is None else rc:>4}  {kind:<6} {seconds:5.1f}s  {said}", flush=True)
        print()
        print(f"{'case':<38} {'rc':>4}  {'class':<6}  clean means")
        for case, rc, kind, _, _ in results:
            print(f"{case.name:<38} {'-' if rc is None else rc:>4}  {kind:<6}  {case.clean}")
        counts = {k: sum(1 for r in results if r[2] == k) for k in ("clean", "crash", "silent")}
        print(f"\nsweep took {time.monotonic() - start:.0f} s")
        print(f"{len(results)} cases: clean {counts['clean']}, crash {counts['crash']}, silent {counts['silent']}")
        return 0
    finally:
        if args.keep:
            print(f"kept {tmp}")
        else:
            shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
