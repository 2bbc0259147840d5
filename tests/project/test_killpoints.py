"""scr_ft/killpoints.py, the instrument of the crash tests: a fresh child armed by its hook and a
fork of Forks die by SIGKILL just before the N-th filesystem step, and count the same steps."""

from __future__ import annotations

import signal
import subprocess
import sys

from scr_ft.killpoints import REPO, Forks, kill_env, steps_made, write_hook
from tests.conftest import demo_recipe_dict, write_recipe

# five renames: the 3rd is never made when the child is killed before it
_RENAMES = ("import os, sys; d = sys.argv[1]; open(d + '/f0', 'w').close()\n"
            "for i in range(5): os.replace(f'{d}/f{i}', f'{d}/f{i + 1}')")


def test_a_hooked_child_is_killed_before_its_nth_step_and_counts_them(tmp_path):
    hook = write_hook(tmp_path / "hook")
    (tmp_path / "a").mkdir()
    done = subprocess.run([sys.executable, "-c", _RENAMES, tmp_path / "a"], check=False,
                          env=kill_env(hook, count_file=tmp_path / "n"))
    assert done.returncode == 0 and steps_made(tmp_path / "n") == 5 and (tmp_path / "a/f5").exists()
    (tmp_path / "b").mkdir()
    killed = subprocess.run([sys.executable, "-c", _RENAMES, tmp_path / "b"], check=False, env=kill_env(hook, at=3))
    assert killed.returncode == -signal.SIGKILL and sorted(p.name for p in (tmp_path / "b").iterdir()) == ["f2"]


def test_forks_run_commands_killed_and_counted_like_fresh_children(tmp_path, sample_root):
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    build = ["build-dataset", recipe, "--workers", "0", "--quiet", "--out"]
    hook = write_hook(tmp_path / "hook")
    fresh = subprocess.run([sys.executable, "-m", "scr_ft.cli", *map(str, build), tmp_path / "fresh"], cwd=REPO,
                           env=kill_env(hook, count_file=tmp_path / "n0"), capture_output=True, text=True, check=False)
    assert fresh.returncode == 0, fresh.stderr
    (tmp_path / "bad.yaml").write_text("not: [a recipe")
    with Forks(["scr_ft.cli"]) as forks:
        code, output = forks.run(["build-dataset", tmp_path / "bad.yaml", "--out", tmp_path / "m"], log=tmp_path / "1.log")
        assert code == 2 and "bad.yaml" in output  # the command's own exit code and message
        code, _ = forks.run([*build, tmp_path / "forked"], log=tmp_path / "2.log", count_file=tmp_path / "n1")
        assert code == 0 and steps_made(tmp_path / "n1") == steps_made(tmp_path / "n0") > 2
        code, _ = forks.run([*build, tmp_path / "killed"], log=tmp_path / "3.log", at=2, count_file=tmp_path / "n2")
        assert code == -signal.SIGKILL and steps_made(tmp_path / "n2") == 2
