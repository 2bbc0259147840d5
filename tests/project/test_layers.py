"""The import graph of scr_ft flows one way (scripts/check_imports.py), and the checker catches what it should."""

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import load_script

ROOT = Path(__file__).resolve().parents[2]
check_imports = load_script("scripts/check_imports.py")

LAYERS = [("low", ["pkg", "pkg.base"]), ("mid", ["pkg.mid"]), ("top", ["pkg.*.cli"])]


def write_package(root: Path, files: dict[str, str]) -> Path:
    pkg = root / "pkg"
    for rel, text in {"__init__.py": "", "base.py": "", "mid/__init__.py": "", **files}.items():
        (pkg / rel).parent.mkdir(parents=True, exist_ok=True)
        (pkg / rel).write_text(text)
    return pkg


def test_scr_ft_imports_flow_one_way():
    problems = check_imports.check()
    assert problems == [], "\n".join(problems)


def test_every_module_is_in_a_layer():
    for f in (ROOT / "scr_ft").rglob("*.py"):
        check_imports.unit_of(check_imports.module_name(f, ROOT / "scr_ft"), check_imports.LAYERS)


def test_upward_import_inside_a_function_is_found(tmp_path):
    pkg = write_package(tmp_path, {"base.py": "def f():\n    from .mid import thing\n",
                                   "mid/__init__.py": "from .. import base\n"})
    assert check_imports.check(pkg, LAYERS, {}) == [
        "upward: pkg/base.py:2 pkg.base (low) imports pkg.mid (mid)",
        "cycle: pkg.base <-> pkg.mid (pkg/base.py:2 imports pkg.mid; pkg/mid/__init__.py:1 imports pkg.base)",
    ]


def test_cycle_between_peers_and_allowed_edges(tmp_path):
    layers = [("low", ["pkg", "pkg.a", "pkg.b"])]
    pkg = write_package(tmp_path, {"a.py": "import pkg.b\n", "b.py": "from . import a\n"})
    assert check_imports.check(pkg, layers, {}) == [
        "cycle: pkg.a <-> pkg.b (pkg/a.py:1 imports pkg.b; pkg/b.py:1 imports pkg.a)"]
    assert check_imports.check(pkg, layers, {("pkg.b", "pkg.a"): "why"}) == []
    assert check_imports.check(pkg, [*layers, ("gone", ["pkg.c"])], {("pkg.b", "pkg.a"): "why"}) == [
        "stale: LAYERS entry pkg.c (gone) matches no module"]


def test_workflow_modules_may_import_anything(tmp_path):
    pkg = write_package(tmp_path, {"mid/cli.py": "from ..base import x\nfrom pkg.mid import y\n",
                                   "mid/core.py": "from ..base import x\n"})
    assert check_imports.check(pkg, LAYERS, {}) == []
    assert check_imports.unit_of("pkg.mid.cli", LAYERS) == (2, "pkg.mid.cli")
    assert check_imports.unit_of("pkg.mid.core", LAYERS) == (1, "pkg.mid")
    with pytest.raises(ValueError, match="pkg2: in no layer"):
        check_imports.unit_of("pkg2", LAYERS)


def test_script_exit_status():
    run = subprocess.run([sys.executable, str(ROOT / "scripts" / "check_imports.py")], check=False, capture_output=True,
                         text=True)
    assert run.returncode == 0, run.stdout
    assert run.stdout.strip().endswith("imports flow one way: no violation")


def test_root_package_entry_names_only_itself(tmp_path):
    """The package root can sit in any layer (scr_ft's face is at the top) without taking in modules
    nobody placed: a new module must be given a layer."""
    layers = [("low", ["pkg.base"]), ("mid", ["pkg.mid"]), ("top", ["pkg"])]
    assert check_imports.unit_of("pkg", layers) == (2, "pkg")
    with pytest.raises(ValueError, match="pkg.new: in no layer"):
        check_imports.unit_of("pkg.new", layers)
    pkg = write_package(tmp_path, {"__init__.py": "def f():\n    from .mid import thing\n",
                                   "mid/__init__.py": "from ..base import x\n"})
    assert check_imports.check(pkg, layers, {}) == []  # the face imports down; nothing imports the face


def test_no_exception_is_needed():
    assert check_imports.ALLOWED == {}
