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
