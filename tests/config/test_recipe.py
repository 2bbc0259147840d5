from pathlib import Path

import pytest
import yaml

from scr_ft.config import load_recipe
from scr_ft.config.parse import apply_overrides
from scr_ft.errors import RecipeError
from tests.conftest import demo_recipe_dict, write_recipe

REPO = Path(__file__).resolve().parents[2]


def test_defaults_are_the_papers(sample_root, tmp_path):
    data = demo_recipe_dict(sample_root)
    data.pop("seed"), data.pop("clips_per_shard")
    recipe = load_recipe(write_recipe(tmp_path / "r.yaml", data))
    assert (recipe.frames_per_clip, recipe.window, recipe.image_size) == (4, "middle_third", 256)
    assert [s.embodiment for s in recipe.sources] == ["Human hand", "Human hand", "Robot hand"]
    assert recipe.caption_template == "{embodiment} {text}"


def test_every_problem_is_reported_with_key_and_file(sample_root, tmp_path):
    data = demo_recipe_dict(sample_root, frames_per_clip="four", colour="red")
    data["sources"][0]["annotations"] = str(tmp_path / "missing.csv")
    data["sources"][1]["max_frames"] = 3
    data["sources"][2]["kind"] = "bridge"
    path = write_recipe(tmp_path / "bad.yaml", data)
    with pytest.raises(RecipeError) as err:
        load_recipe(path)
    msg = str(err.value)
    assert str(path) in msg
    assert "frames_per_clip: expected an integer, got 'four'" in msg
    assert "colour: unknown key" in msg
    assert "sources[0].annotations: path does not exist" in msg and "missing.csv" in msg
    assert "sources[1].max_frames: unknown key" in msg
    assert "sources[2].kind: must be one of" in msg
    assert len(err.value.problems) == 5


def test_missing_required_key_and_bad_template(sample_root, tmp_path):
    data = demo_recipe_dict(sample_root, caption_template="{embodiment}: {label}")
    del data["sources"][1]["annotations"]
    with pytest.raises(RecipeError) as err:
        load_recipe(write_recipe(tmp_path / "r.yaml", data))
    assert "sources[1].annotations: required key is missing" in str(err.value)
    assert "caption_template: bad template" in str(err.value)


def test_relative_paths_env_vars_and_overrides(sample_root, tmp_path, monkeypatch):
    link = tmp_path / "recipes"
    link.mkdir()
    monkeypatch.setenv("SAMPLES", str(sample_root))
    data = {"name": "x", "sources": [
        {"kind": "bridge_v2", "media": "${SAMPLES}/bridge/raw", "max_clips": 2},
        {"kind": "ssv2", "annotations": "${UNSET_VAR_FOR_TEST:-" + str(sample_root) + "}/labels/train.json",
         "media": "../" + str(Path("x")) + "/../" + "data_rel"},
    ]}
    (tmp_path / "data_rel").mkdir()
    recipe = load_recipe(write_recipe(link / "r.yaml", data), ["seed=9", "sources.0.max_clips=3"])
    assert recipe.seed == 9 and recipe.sources[0].max_clips == 3
    assert recipe.sources[0].media == str(sample_root / "bridge" / "raw")
    assert recipe.sources[1].annotations == str(sample_root / "labels" / "train.json")
    assert recipe.sources[1].media == str((tmp_path / "data_rel").resolve())
    with pytest.raises(RecipeError, match=r"\$NOT_SET_ANYWHERE is not set"):
        data["sources"][0]["media"] = "$NOT_SET_ANYWHERE/raw"
        load_recipe(write_recipe(link / "r2.yaml", data))


def test_override_errors():
    with pytest.raises(ValueError, match="expected key=value"):
        apply_overrides({}, ["seed"])
    with pytest.raises(ValueError, match="not an index"):
        apply_overrides({"sources": [{}]}, ["sources.3.max_clips=1"])


def test_yaml_is_loaded_safely(tmp_path):
    path = tmp_path / "evil.yaml"
    path.write_text("name: !!python/object/apply:os.system ['echo pwned']\nsources: []\n")
    with pytest.raises(RecipeError, match="not valid YAML"):
        load_recipe(path)


@pytest.mark.parametrize("recipe", sorted((REPO / "data_recipes").glob("*.yaml")), ids=lambda p: p.name)
def test_shipped_recipes_validate(recipe, monkeypatch, tmp_path):
    for var in ("EPIC_KITCHENS_ROOT", "SSV2_ROOT", "BRIDGE_ROOT", "SCR_FT_SAMPLE_DATA"):
        monkeypatch.setenv(var, str(tmp_path))
    text = recipe.read_text()
    assert text.lstrip().startswith("#"), "shipped recipes open with the command that runs them"
    parsed = load_recipe(recipe, check_paths=False)
    assert parsed.name and parsed.sources
    assert yaml.safe_load(text)["name"] == parsed.name
