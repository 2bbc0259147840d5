"""The CLI as a user runs it: demo, build-dataset errors, inspect pictures."""

import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from tests.conftest import cli, demo_recipe_dict, write_recipe

REPO = Path(__file__).resolve().parents[2]


def test_demo_data_stage(tmp_path, capsys):
    assert cli(["demo", "--out", str(tmp_path / "demo"), "--recipe", str(REPO / "data_recipes" / "demo.yaml"),
                 "--workers", "1", "--data-only"]) == 0
    out = capsys.readouterr().out
    assert "demo: 60 rows in 4 shards" in out and "skipped no_language=1" in out
    assert "0 duplicate images" in out
    sheet = cv2.imread(str(tmp_path / "demo" / "manifest" / "inspect" / "contact_sheet.png"))
    assert sheet.shape[1] == 6 * 192 and sheet.shape[0] >= 4 * 192 and sheet.std() > 10  # frames, not a blank
    chart = cv2.imread(str(tmp_path / "demo" / "manifest" / "inspect" / "caption_lengths.png"))
    assert chart.ndim == 3 and min(chart.shape[:2]) > 100 and chart.std() > 5


def test_bad_recipe_exits_2_naming_key_and_file(tmp_path, sample_root):
    data = demo_recipe_dict(sample_root, frame_per_clip=4)
    path = write_recipe(tmp_path / "typo.yaml", data)
    proc = subprocess.run([sys.executable, "-m", "scr_ft.cli", "build-dataset", str(path), "--out",
                           str(tmp_path / "m")], check=False, capture_output=True, text=True)
    assert proc.returncode == 2
    assert str(path) in proc.stderr and "frame_per_clip: unknown key" in proc.stderr
    assert "Traceback" not in proc.stderr and not (tmp_path / "m").exists()


def test_build_then_inspect_verify_detects_a_changed_shard(tmp_path, sample_root, capsys):
    path = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", str(path), "--out", str(tmp_path / "m"), "--workers", "0", "--quiet"]) == 0
    assert cli(["inspect", str(tmp_path / "m"), "--verify", "--samples", "5"]) == 0
    assert "every shard matches" in capsys.readouterr().out
    shard = tmp_path / "m" / "shards" / "shard-00002.parquet"
    shard.write_bytes(shard.read_bytes()[:-1] + b"\0")
    assert cli(["inspect", str(tmp_path / "m"), "--verify"]) == 2  # a damaged manifest is bad input
    assert "shard-00002.parquet: sha256 differs" in capsys.readouterr().out
    assert cli(["build-dataset", str(path), "--out", str(tmp_path / "m")]) == 2  # refuses to clobber


COMMANDS = ("build-dataset", "merge-manifests", "inspect", "make-sample-data", "demo", "train", "cache-latents",
            "tiny-model", "export", "attention", "probe", "probe-demos", "reproduce", "compare")


def test_every_command_answers_help_and_bad_input_exits_2(tmp_path, sample_root, capsys):
    for command in COMMANDS:  # registered, and its parser builds
        assert cli([command, "--help"]) == 0, command
        assert capsys.readouterr().out.startswith(f"usage: scr-ft {command} "), command
    assert cli(["frobnicate"]) == 2
    assert "invalid choice: 'frobnicate'" in capsys.readouterr().err
    path = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", path, "--out", tmp_path / "m", "--no-such-flag"]) == 2
    assert "unrecognized arguments: --no-such-flag" in capsys.readouterr().err
    # KEY=VALUE overrides reach the recipe's validation: the bad value is named with its file; nothing is written
    assert cli(["build-dataset", path, "clips_per_shard=0", "sources.1.kind=nope", "--out", tmp_path / "m"]) == 2
    err = capsys.readouterr().err
    assert str(path) in err and "clips_per_shard: must be in [1, 10000000], got 0" in err
    assert "sources[1].kind: must be one of" in err and not (tmp_path / "m").exists()


@pytest.mark.slow
def test_demo_runs_every_stage_that_exists(tmp_path, capsys):
    """The README's main command: data -> tiny model -> training -> export -> SCR features."""
    assert cli(["demo", "--out", str(tmp_path / "demo"), "--recipe", str(REPO / "data_recipes" / "demo.yaml"),
                 "--workers", "1", "--steps", "2"]) == 0
    out = capsys.readouterr().out
    assert "[6/6] export" in out and "exported checkpoint-2 (fp32)" in out
    assert "SCR features of 2 manifest images: (2, " in out
    assert (tmp_path / "demo" / "export" / "checksums.sha256").is_file()
    assert (tmp_path / "demo" / "run" / "checkpoint-2" / "unet" / "config.json").is_file()


def test_bad_slice_flags_exit_2(tmp_path, sample_root, capsys):
    path = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", path, "--out", tmp_path / "m", "--shard-index", "0"]) == 2
    assert "--shard-index and --num-shards go together" in capsys.readouterr().err
