"""bench/gpu_check.sh: its --dry-run runs every part of the GPU check, tiny, on CPU."""

import json
import os
import re
import subprocess
import sys
from importlib.metadata import version
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "bench"))
import gpu_check


@pytest.mark.slow
def test_dry_run_runs_every_part_on_cpu(tmp_path):
    env = {**os.environ, "PYTHON": sys.executable, "SCR_FT_WHEELS": "none", "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(["bash", str(ROOT / "bench" / "gpu_check.sh"), "--dry-run", "--workdir", str(tmp_path),
                           "--json", str(tmp_path / "r.json")], capture_output=True, text=True, env=env,
                          timeout=900, check=False)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    results = json.loads((tmp_path / "r.json").read_text())["results"]
    parts = [r["part"] for r in results]
    assert parts.count("a") == 2 and parts.count("b") == 1 and parts.count("c") == 1  # plain + channels_last
    assert parts.count("d") == 1
    memory = [r for r in results if r["part"] == "e"]  # the memory model's check, plain and checkpointed
    assert [r["checkpointing"] for r in memory] == [False, True]
    assert all(r["model_fits"] > 0 and r["model_estimate_gib"] > 0 and r["images_per_s"] > 0 for r in memory)
    probe = next(r for r in results if r["part"] == "d")
    if "error" not in probe:  # the closed-loop probe ran (the simulator is installed here)
        assert probe["closed_loop_steps"] == 2 * 20 and probe["seconds"]["eval"] > 0
        assert probe["full_protocol_closed_loop_steps"] == 1_875_000
    else:
        assert probe["error"].startswith("skipped, no simulator")
    assert all(r["images_per_s"] > 0 for r in results if "error" not in r)
    train = next(r for r in results if r["part"] == "b")
    assert train["rc"] == 0 and train["vs_bare"] > 0
    assert "| b | scr-ft train, micro 2, 3 steps |" in proc.stdout


@pytest.mark.parametrize("argv, message", [
    (["--train-steps", "5", "--train-warmup", "5"], "--train-warmup must be below --train-steps"),
    (["--micro", "0"], "micro-batches must be >= 1"),
    (["--encoder-iters", "0"], "--encoder-iters must be >= 1"),
])
def test_bad_arguments_fail_before_any_work(argv, message, capsys):
    with pytest.raises(SystemExit):
        gpu_check.parse_args(argv)
    assert message in capsys.readouterr().err


def test_carried_wheels_match_the_tested_versions():
    text = (ROOT / "bench" / "gpu_check.sh").read_text()
    arrays = [part.split(")", 1)[0] for part in text.split("PACKAGES=(")[1:]]  # PACKAGES and PROBE_PACKAGES
    assert len(arrays) == 2
    pinned = dict(re.findall(r"([A-Za-z_]+)==([\w.]+)", " ".join(arrays)))
    for name, pin in pinned.items():
        assert version(name) == pin, f"gpu_check.sh carries {name}=={pin}, the tested environment has {version(name)}"
