"""Hostile or malformed inputs end in a clean exit 2 naming the file (or an errors/ row), never a
traceback, a hang or memory exhaustion."""

from __future__ import annotations

from pathlib import Path

import pytest
import yaml

from scr_ft.errors import ConfigError
from tests.conftest import cli, demo_recipe_dict, write_recipe


def _alias_bomb(levels: int = 9) -> str:
    """ "Billion laughs": each level lists the previous one nine times (9^9 strings once expanded)."""
    lines = ['l0: &l0 ["lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol", "lol"]']
    for i in range(1, levels):
        lines.append(f"l{i}: &l{i} [" + ", ".join([f"*l{i - 1}"] * 9) + "]")
    return "\n".join(lines) + "\n"


def test_a_yaml_alias_bomb_in_a_recipe_exits_2_with_a_short_message(sample_root, tmp_path, capsys):
    data = demo_recipe_dict(sample_root)
    body = yaml.safe_dump(data, sort_keys=False).replace("name: test\n", "name: test\ncaption_template: *l8\n")
    recipe = tmp_path / "bomb.yaml"
    # the anchors sit under an extra key: also an unknown-key problem, which must not quote them whole
    recipe.write_text("anchors:\n" + "".join(f"  {line}\n" for line in _alias_bomb().splitlines()) + body)
    assert cli(["build-dataset", recipe, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert str(recipe) in err and "alias" in err
    assert len(err) < 1000
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("name", ["train.yaml", "probe.yaml", "encoder.yaml"])
def test_every_config_file_refuses_yaml_aliases(tmp_path, name):
    from scr_ft.config.parse import load_config_file

    path = tmp_path / name
    path.write_text(_alias_bomb() + "max_steps: 1\n")
    with pytest.raises(ConfigError) as e:
        load_config_file(path)
    assert "alias" in str(e.value) and str(path) in str(e.value)


def test_a_huge_value_is_quoted_short_in_the_error(sample_root, tmp_path, capsys):
    """No aliases, just a big list where a string belongs: the message quotes a bounded prefix."""
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root, caption_template=["lol"] * 100_000))
    assert cli(["build-dataset", recipe, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert "caption_template: expected a string" in err and str(recipe) in err
    assert len(err) < 1000


def test_a_binary_recipe_exits_2_naming_the_file(tmp_path, capsys):
    recipe = tmp_path / "recipe.yaml"
    recipe.write_bytes(bytes(range(256)) * 4)
    assert cli(["build-dataset", recipe, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert str(recipe) in err and "not UTF-8" in err


# --- decompression bombs: the pixel limit is checked from the header, before decoding ------------

def _patch_jpeg_size(jpeg: bytes, width: int, height: int) -> bytes:
    """`jpeg` with its start-of-frame header claiming `width` x `height` (the scan data unchanged)."""
    i = 2
    while jpeg[i + 1] not in (0xC0, 0xC1, 0xC2):
        i += 2 + int.from_bytes(jpeg[i + 2 : i + 4], "big")
    return jpeg[: i + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + jpeg[i + 9 :]


def _small_jpeg(width: int = 24, height: int = 16, **params) -> bytes:
    import cv2
    import numpy as np

    img = (np.arange(width * height * 3) % 251).astype(np.uint8).reshape(height, width, 3)
    flags = [v for k, val in params.items() for v in (getattr(cv2, k), val)]
    return cv2.imencode(".jpg", img, flags)[1].tobytes()


@pytest.mark.parametrize("ext,params", [(".jpg", {}), (".jpg", {"IMWRITE_JPEG_PROGRESSIVE": 1}), (".png", {}),
                                        (".webp", {"IMWRITE_WEBP_QUALITY": 80}),
                                        (".webp", {"IMWRITE_WEBP_QUALITY": 101})])  # 101: lossless
def test_image_size_reads_the_header(ext, params):
    import cv2
    import numpy as np

    from scr_ft.media.image import image_size

    for w, h in [(1, 1), (37, 19), (300, 1001)]:
        img = np.full((h, w, 3), 128, np.uint8)
        flags = [v for k, val in params.items() for v in (getattr(cv2, k), val)]
        data = cv2.imencode(ext, img, flags)[1].tobytes()
        assert image_size(data) == (w, h), (ext, params, w, h)
    assert image_size(b"GIF89a...") is None
    assert image_size(b"\xff\xd8\xff\xe0\x00") is None  # cut inside the first segment


def test_a_jpeg_with_an_exif_segment_before_the_frame_header():
    from scr_ft.media.image import decode_image, image_size

    jpeg = _small_jpeg(40, 30)
    app1 = b"\xff\xe1" + (2 + 300).to_bytes(2, "big") + b"Exif\x00\x00" + b"\xff" * 294
    assert image_size(jpeg[:2] + app1 + jpeg[2:]) == (40, 30)
    # stray bytes before a marker: libjpeg skips them (with a warning), so the size is still read
    app0_end = 4 + int.from_bytes(jpeg[4:6], "big")
    stray = jpeg[:app0_end] + b"\x00\x13\x37" + jpeg[app0_end:]
    assert image_size(stray) == (40, 30) and decode_image(stray, "x").shape == (30, 40, 3)


def test_a_format_whose_size_cannot_be_read_first_is_not_decoded():
    import cv2
    import numpy as np

    from scr_ft.errors import ClipError
    from scr_ft.media.image import decode_image

    bmp = cv2.imencode(".bmp", np.zeros((8, 8, 3), np.uint8))[1].tobytes()
    with pytest.raises(ClipError) as e:
        decode_image(bmp, "frame.bmp")
    assert e.value.reason == "corrupt_image" and "not a JPEG, PNG or WebP" in e.value.detail


def test_a_decompression_bomb_jpeg_is_refused_before_decoding(monkeypatch):
    import cv2

    from scr_ft.errors import ClipError
    from scr_ft.media.image import decode_image

    bomb = _patch_jpeg_size(_small_jpeg(), 20000, 20000)
    assert len(bomb) < 2000
    monkeypatch.setattr(cv2, "imdecode", lambda *a: pytest.fail("decoded a 400 MP image"))
    with pytest.raises(ClipError) as e:
        decode_image(bomb, "frame.jpg")
    assert e.value.reason == "image_too_large" and "20000x20000" in e.value.detail and "frame.jpg" in e.value.detail


def test_a_bomb_frame_is_an_image_too_large_errors_row(sample_copy, tmp_path):
    from scr_ft.config import load_recipe
    from scr_ft.manifest import Manifest
    from scr_ft.pipeline import build_dataset

    traj = next((sample_copy / "bridge" / "raw").rglob("traj0"))
    bomb = _patch_jpeg_size(_small_jpeg(), 20000, 20000)
    for img in (traj / "images0").glob("im_*.jpg"):
        img.write_bytes(bomb)
    recipe = write_recipe(tmp_path / "r.yaml", {"name": "b", "clips_per_shard": 2, "sources": [
        {"kind": "bridge_v2", "media": str(sample_copy / "bridge" / "raw")}]})
    summary = build_dataset(load_recipe(recipe), tmp_path / "m", workers=0, progress=False)
    assert summary["total_rows"] > 0  # the other trajectories are kept
    (row,) = [e for e in Manifest(tmp_path / "m").errors().to_pylist() if e["clip_id"].endswith("traj0")]
    assert row["status"] == "failed" and row["reason"] == "image_too_large" and "20000x20000" in row["detail"]


def test_max_image_pixels_applies_to_video_frames(sample_root, tmp_path):
    from scr_ft.config import load_recipe
    from scr_ft.manifest import Manifest
    from scr_ft.pipeline import build_dataset

    data = {"name": "v", "max_image_pixels": 100, "sources": [
        {"kind": "ssv2", "annotations": str(sample_root / "labels" / "train.json"),
         "media": str(sample_root / "20bn-something-something-v2")}]}
    recipe = write_recipe(tmp_path / "r.yaml", data)
    with pytest.raises(Exception, match="all .* clips failed"):
        build_dataset(load_recipe(recipe), tmp_path / "m", workers=0, progress=False)
    reasons = {e["reason"] for e in Manifest(tmp_path / "m").errors().to_pylist()}
    assert reasons == {"image_too_large"}


def test_max_image_pixels_is_validated(sample_root, tmp_path, capsys):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root, max_image_pixels=0))
    assert cli(["build-dataset", recipe, "--out", tmp_path / "out"]) == 2
    assert "max_image_pixels: must be in [1, " in capsys.readouterr().err


def test_the_default_pixel_limit_keeps_the_recipe_hash(sample_root):
    from scr_ft.config import parse_recipe

    data = demo_recipe_dict(sample_root)
    plain = parse_recipe(data, "r", Path("."), check_paths=False)
    explicit = parse_recipe({**data, "max_image_pixels": 100_000_000}, "r", Path("."), check_paths=False)
    other = parse_recipe({**data, "max_image_pixels": 5_000_000}, "r", Path("."), check_paths=False)
    assert plain.sha256() == explicit.sha256() != other.sha256()


def test_mcap_raw_and_compressed_images_and_lerobot_videos_obey_the_limit(sample_root):
    from scr_ft.errors import ClipError
    from scr_ft.media.image import max_image_pixels
    from scr_ft.media.video import check_video_pixels
    from scr_ft.sources.mcap.pixels import message_image

    raw = {"height": 20000, "width": 20000, "encoding": "rgb8", "step": 60000, "data": b"\x00" * 10}
    compressed = {"format": "jpeg", "data": _small_jpeg(40, 30)}
    video = str(next((sample_root / "20bn-something-something-v2").glob("*.webm")))
    with max_image_pixels(1000):
        for refused in (lambda: message_image("raw", raw, "rec.mcap:/cam@1"),
                        lambda: message_image("compressed", compressed, "rec.mcap:/cam@1"),
                        lambda: check_video_pixels(video)):
            with pytest.raises(ClipError, match="image_too_large"):
                refused()
    check_video_pixels(video)  # the limit is back to the default: no error


# --- files that used to end in a traceback: each is an exit 2 naming the file ----------------------

def _epic_only(root: Path, tmp: Path) -> Path:
    return write_recipe(tmp / "epic.yaml", {"name": "e", "sources": [
        {"kind": "epic_kitchens_100", "annotations": str(root / "EPIC_100_train.csv"),
         "media": str(root / "EPIC-KITCHENS")}]})


def _build_rows(recipe: Path, out: Path) -> list[dict]:
    from scr_ft.config import load_recipe
    from scr_ft.manifest import Manifest
    from scr_ft.pipeline import build_dataset

    build_dataset(load_recipe(recipe), out, workers=0, progress=False)
    return Manifest(out).table(["sample_id", "caption", "image_sha256"]).to_pylist()


def test_a_latin1_epic_csv_exits_2_naming_the_file_and_line(sample_copy, tmp_path, capsys):
    from scr_ft.sample_data import EPIC_SAMPLE, epic_row, write_epic_csv

    csv_path = sample_copy / "EPIC_100_train.csv"
    rows = [epic_row(*r) for r in EPIC_SAMPLE]
    rows[2]["narration"] = "open the caf\u00e9 drawer"
    write_epic_csv(csv_path, rows)
    csv_path.write_bytes(csv_path.read_text(encoding="utf-8").encode("latin-1"))
    assert cli(["build-dataset", _epic_only(sample_copy, tmp_path), "--out", tmp_path / "m", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{csv_path}: line 4 (byte " in err and "not UTF-8" in err and "Traceback" not in err


def test_a_utf16_epic_csv_is_read_like_the_utf8_one(sample_copy, tmp_path):
    from scr_ft.sample_data import EPIC_SAMPLE, epic_row, write_epic_csv

    csv_path = sample_copy / "EPIC_100_train.csv"
    write_epic_csv(csv_path, [epic_row(*r) for r in EPIC_SAMPLE])
    recipe = _epic_only(sample_copy, tmp_path)
    plain = _build_rows(recipe, tmp_path / "plain")
    csv_path.write_bytes(csv_path.read_text(encoding="utf-8").encode("utf-16"))  # BOM + UTF-16-LE
    assert csv_path.read_bytes()[:2] == b"\xff\xfe"
    assert _build_rows(recipe, tmp_path / "utf16") == plain and plain


def test_a_narration_over_the_csv_field_limit_exits_2_naming_the_file(sample_copy, tmp_path, capsys):
    from scr_ft.sample_data import EPIC_SAMPLE, epic_row, write_epic_csv

    rows = [epic_row(*r) for r in EPIC_SAMPLE]
    rows[1]["narration"] = "take " + "x" * 140_000
    write_epic_csv(sample_copy / "EPIC_100_train.csv", rows)
    assert cli(["build-dataset", _epic_only(sample_copy, tmp_path), "--out", tmp_path / "m", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert f"{sample_copy / 'EPIC_100_train.csv'}: line 3" in err and "field limit" in err
    assert len(err) < 500


def test_an_ssv2_label_that_is_a_dict_is_a_malformed_row(sample_copy, tmp_path):
    import json

    from scr_ft.manifest import Manifest

    labels_path = sample_copy / "labels" / "train.json"
    labels = json.loads(labels_path.read_text())
    labels[0]["label"] = {"text": "Pushing something"}
    labels_path.write_text(json.dumps(labels))
    recipe = write_recipe(tmp_path / "s.yaml", {"name": "s", "sources": [
        {"kind": "ssv2", "annotations": str(labels_path), "media": str(sample_copy / "20bn-something-something-v2")}]})
    assert cli(["build-dataset", recipe, "--out", tmp_path / "m", "--quiet"]) == 0
    (row,) = [e for e in Manifest(tmp_path / "m").errors().to_pylist() if e["clip_id"] == str(labels[0]["id"])]
    assert row["status"] == "failed" and row["reason"] == "malformed_row" and "label is a JSON dict" in row["detail"]


def _bridge_manifest(root: Path, tmp: Path) -> Path:
    recipe = write_recipe(tmp / "b.yaml", {"name": "b", "clips_per_shard": 2, "sources": [
        {"kind": "bridge_v2", "media": str(root / "bridge" / "raw")}]})
    assert cli(["build-dataset", recipe, "--out", tmp / "m", "--quiet", "--workers", "0"]) == 0
    return tmp / "m"


def test_a_truncated_shard_with_a_matching_sha256_is_refused_by_train(sample_root, tmp_path, capsys):
    import json

    from scr_ft.fs import sha256_file

    m = _bridge_manifest(sample_root, tmp_path)
    summary = json.loads((m / "manifest.json").read_text())
    shard = m / summary["shards"][1]["file"]
    shard.write_bytes(shard.read_bytes()[: shard.stat().st_size // 2])
    summary["shards"][1]["sha256"] = sha256_file(shard)  # the checksum updated along with it
    (m / "manifest.json").write_text(json.dumps(summary))
    capsys.readouterr()
    assert cli(["train", "--data", m, "--pretrained", tmp_path / "no-model", "--output-dir", tmp_path / "run",
                "--cpu", "--report-to", "none"]) == 2
    err = capsys.readouterr().err
    assert f"shard {shard} is not a readable Parquet file" in err and "Traceback" not in err


def test_a_shard_that_is_a_symlink_out_of_the_manifest_exits_2(sample_root, tmp_path, capsys):
    import json

    m = _bridge_manifest(sample_root, tmp_path)
    shard = m / json.loads((m / "manifest.json").read_text())["shards"][0]["file"]
    outside = tmp_path / "outside.parquet"
    shard.rename(outside)
    shard.symlink_to(outside)
    capsys.readouterr()
    assert cli(["inspect", m, "--out", tmp_path / "inspect"]) == 2
    err = capsys.readouterr().err
    assert "shards/shard-00000.parquet" in err and "not a link out of it" in err and "Traceback" not in err


@pytest.mark.parametrize("command", ["build-dataset", "train"])
def test_an_output_folder_that_is_a_file_exits_2(sample_root, tmp_path, capsys, command, request):
    out = tmp_path / "out"
    out.write_text("keep me\n")
    if command == "build-dataset":
        argv = ["build-dataset", write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root)), "--out", out,
                "--quiet"]
    else:
        from tests.synthetic import write_synthetic_manifest

        data = write_synthetic_manifest(tmp_path / "m", [4])
        argv = ["train", "--data", data, "--pretrained", request.getfixturevalue("tiny_model"), "--output-dir", out,
                "--cpu", "--report-to", "none", "--resolution", "64", "--max-steps", "1", "--batch-size", "2"]
    assert cli(argv) == 2
    err = capsys.readouterr().err
    assert f"{out}: exists and is not a folder" in err
    assert out.read_text() == "keep me\n"


def test_resume_on_a_read_only_folder_exits_2_naming_the_lock_file(sample_root, tmp_path, capsys, monkeypatch):
    """Read-only is simulated in-process: tests may run as root, whom a chmod does not stop."""
    import errno
    import os

    m = _bridge_manifest(sample_root, tmp_path)
    (m / ".scr-ft.lock").unlink(missing_ok=True)
    before = {p.relative_to(m): p.read_bytes() for p in m.rglob("*") if p.is_file()}
    real_open = os.open

    def read_only_open(path, flags, *args, **kwargs):
        if flags & (os.O_CREAT | os.O_WRONLY | os.O_RDWR):
            raise OSError(errno.EROFS, os.strerror(errno.EROFS), str(path))
        return real_open(path, flags, *args, **kwargs)

    monkeypatch.setattr(os, "open", read_only_open)
    recipe = tmp_path / "b.yaml"
    assert cli(["build-dataset", recipe, "--out", m, "--quiet", "--resume"]) == 2
    err = capsys.readouterr().err
    assert f"{m / '.scr-ft.lock'}: Read-only file system" in err and "Traceback" not in err
    monkeypatch.undo()
    assert {p.relative_to(m): p.read_bytes() for p in m.rglob("*") if p.is_file()} == before


def test_export_overwrite_onto_a_file_exits_2_and_leaves_it(trained_run, tmp_path, capsys):
    out = tmp_path / "export"
    out.write_text("keep me\n")
    assert cli(["export", trained_run, "--out", out, "--overwrite"]) == 2
    assert f"--out {out}: exists and is not a folder" in capsys.readouterr().err
    assert out.read_text() == "keep me\n" and sorted(p.name for p in tmp_path.iterdir()) == ["export"]


def test_a_huge_template_field_is_quoted_short(sample_root, tmp_path, capsys):
    template = "{" + "k" * 100_000 + "} {text}"
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root, caption_template=template))
    assert cli(["build-dataset", recipe, "--out", tmp_path / "out"]) == 2
    err = capsys.readouterr().err
    assert "caption_template: bad template" in err and len(err) < 1000
