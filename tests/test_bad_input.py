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
    from scr_ft.media.image import image_size

    jpeg = _small_jpeg(40, 30)
    app1 = b"\xff\xe1" + (2 + 300).to_bytes(2, "big") + b"Exif\x00\x00" + b"\xff" * 294
    assert image_size(jpeg[:2] + app1 + jpeg[2:]) == (40, 30)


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
