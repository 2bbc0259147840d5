"""SCR_FT_* environment settings: checked at start-up, one error naming the variable, nothing written."""

from __future__ import annotations

import pytest

from scr_ft import settings
from tests.conftest import cli, demo_recipe_dict, write_recipe


@pytest.mark.parametrize(("name", "value", "said"), [
    ("SCR_FT_CACHE_GB", "abc", "expected a finite number >= 0"),
    ("SCR_FT_CACHE_GB", "nan", "expected a finite number >= 0"),
    ("SCR_FT_CACHE_GB", "-1", "expected a finite number >= 0"),
    ("SCR_FT_REMOTE_RETRIES", "abc", "expected an integer >= 1"),
    ("SCR_FT_REMOTE_RETRIES", "0", "expected an integer >= 1"),
    ("SCR_FT_REMOTE_FETCHES", "eight", "expected an integer >= 1"),
    ("SCR_FT_REMOTE_FETCHES", "0", "expected an integer >= 1"),
    ("SCR_FT_REMOTE_TIMEOUT_S", "inf", "expected a finite number > 0"),
    ("SCR_FT_CACHE_DIR", "{file}", "not a folder"),
    ("SCR_FT_CACHE_DIR", "{file}/below", "cannot write there"),
])
def test_a_bad_setting_is_one_error_naming_it_before_anything_is_written(sample_root, tmp_path, monkeypatch,
                                                                         capsys, name, value, said):
    (tmp_path / "a-file").write_text("x")
    monkeypatch.setenv(name, value.format(file=tmp_path / "a-file"))
    recipe = write_recipe(tmp_path / "r.yaml", demo_recipe_dict(sample_root))
    assert cli(["build-dataset", recipe, "--out", tmp_path / "m", "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"error: {name}=") and said in err, err
    assert not (tmp_path / "m").exists()


def test_good_settings_are_read(tmp_path, monkeypatch):
    monkeypatch.setenv("SCR_FT_CACHE_GB", " 0.5 ")
    monkeypatch.setenv("SCR_FT_REMOTE_RETRIES", "2")
    monkeypatch.setenv("SCR_FT_REMOTE_FETCHES", " 3")
    monkeypatch.setenv("SCR_FT_CACHE_DIR", str(tmp_path / "new" / "cache"))
    settings.check_environment()
    assert settings.cache_gb() == 0.5 and settings.remote_retries() == 2 and settings.remote_fetches() == 3
    assert (tmp_path / "new" / "cache").is_dir()  # created, and shown writable
    monkeypatch.delenv("SCR_FT_CACHE_GB")
    assert settings.cache_gb() == settings.DEFAULT_CACHE_GB
    monkeypatch.delenv("SCR_FT_REMOTE_FETCHES")
    assert settings.remote_fetches() == settings.DEFAULT_FETCHES
