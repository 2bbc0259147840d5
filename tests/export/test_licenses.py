"""Every manifest row says where it came from and under which terms; inspect and the model card count them."""

from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import pytest
import yaml

from scr_ft.inspect import inspect_manifest
from scr_ft.licenses import hub_id, is_non_commercial
from scr_ft.manifest import Manifest
from tests.conftest import cli, demo_recipe_dict, write_recipe

FIXTURE_V1 = Path(__file__).resolve().parents[1] / "fixtures" / "manifest_v1"


def _epic_bridge_recipe(root: Path, **bridge) -> dict:
    data = demo_recipe_dict(root)
    data["sources"] = [s for s in data["sources"] if s["kind"] != "ssv2"]
    data["sources"][1].update(bridge)
    return data


@pytest.fixture(scope="module")
def epic_bridge(sample_root, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("lic") / "m"
    recipe = write_recipe(out.parent / "r.yaml", _epic_bridge_recipe(sample_root, release="2023-08"))
    assert cli(["build-dataset", recipe, "--out", out, "--workers", "0", "--quiet"]) == 0
    return out


def test_rows_carry_dataset_release_license_and_source_file(epic_bridge):
    rows = Manifest(epic_bridge).table(["source", "dataset", "dataset_release", "license", "source_file",
                                        "media_path"]).to_pylist()
    epic = [r for r in rows if r["source"] == "epic_kitchens_100"]
    bridge = [r for r in rows if r["source"] == "bridge_v2"]
    assert epic and bridge
    assert {(r["dataset"], r["license"], r["dataset_release"]) for r in epic} == {("EPIC-KITCHENS-100", "CC-BY-NC-4.0", None)}
    assert {(r["dataset"], r["license"], r["dataset_release"]) for r in bridge} == {("BridgeData-V2", "CC-BY-4.0", "2023-08")}
    # EPIC rows name their annotation line (no root: the bytes do not depend on where data lives)
    assert all(r["source_file"].startswith("EPIC_100_train.csv:") for r in epic)
    assert all(r["source_file"] == r["media_path"] for r in bridge)
    summary = json.loads((epic_bridge / "manifest.json").read_text())
    assert summary["format_version"] == 3
    assert summary["licenses"] == {"CC-BY-NC-4.0": len(epic), "CC-BY-4.0": len(bridge)}


def test_inspect_counts_rows_per_license(epic_bridge, tmp_path):
    text = inspect_manifest(epic_bridge, tmp_path).text
    line = next(ln for ln in text.splitlines() if ln.startswith("licences (rows):"))
    n_epic = Manifest(epic_bridge).summary["per_source"]["epic_kitchens_100"]["rows"]
    assert f"CC-BY-NC-4.0 {n_epic}" in line and "[non-commercial terms: CC-BY-NC-4.0]" in line


def test_recipe_license_replaces_the_default(sample_root, tmp_path):
    recipe = _epic_bridge_recipe(sample_root, license="LicenseRef-our-own-terms", dataset="bridge-mirror")
    recipe["sources"] = recipe["sources"][1:]
    out = tmp_path / "m"
    assert cli(["build-dataset", write_recipe(tmp_path / "r.yaml", recipe), "--out", out, "--workers", "0",
                "--quiet"]) == 0
    rows = Manifest(out).table(["dataset", "license"]).to_pylist()
    assert rows and {(r["dataset"], r["license"]) for r in rows} == {("bridge-mirror", "LicenseRef-our-own-terms")}


def test_old_manifest_reads_with_license_columns_null(tmp_path):
    old = tmp_path / "v1"
    shutil.copytree(FIXTURE_V1, old)
    m = Manifest(old)
    table = m.table(["sample_id", "license", "source_file", "phash"])
    assert table.num_rows == m.num_rows and set(table.column("license").to_pylist()) == {None}
    assert m.license_rows() == {"unstated": m.num_rows}
    assert "licences (rows): unstated" in inspect_manifest(old, tmp_path / "i").text


def test_license_names():
    assert is_non_commercial("CC-BY-NC-4.0") and is_non_commercial("CC-BY-NC-SA-3.0")
    assert is_non_commercial("LicenseRef-Something-Something-v2")
    assert not is_non_commercial("CC-BY-4.0") and not is_non_commercial("Apache-2.0") and not is_non_commercial(None)
    assert hub_id("CC-BY-NC-4.0") == "cc-by-nc-4.0" and hub_id("LicenseRef-x") == "other"


def test_lerobot_license_from_its_dataset_card(tmp_path):
    from scr_ft.sources.lerobot import _card_license

    (tmp_path / "README.md").write_text("---\nlicense: apache-2.0\ntags:\n- LeRobot\n---\n# card\n")
    assert _card_license(str(tmp_path / "README.md")) == "Apache-2.0"
    (tmp_path / "README.md").write_text("---\nlicense: cc-by-nc-4.0\n---\n")
    assert _card_license(str(tmp_path / "README.md")) == "CC-BY-NC-4.0"
    assert _card_license(str(tmp_path / "missing.md")) is None


def test_export_card_lists_data_licenses_and_warns(epic_bridge, trained_run, tmp_path, caplog):
    from scr_ft.export import export_checkpoint

    run = tmp_path / "run"
    shutil.copytree(trained_run, run)
    doc = json.loads((run / "run.json").read_text())
    doc["config"]["data"] = str(epic_bridge)  # as if the run had trained on the EPIC + Bridge manifest
    (run / "run.json").write_text(json.dumps(doc))
    with caplog.at_level(logging.WARNING):
        export_checkpoint(run, tmp_path / "out")
    text = (tmp_path / "out" / "README.md").read_text()
    front = yaml.safe_load(text.split("---\n")[1])
    assert front["license"] == ["creativeml-openrail-m", "cc-by-nc-4.0", "cc-by-4.0"]
    section = text.split("## Training data")[1].split("## Training\n")[0]
    assert "| `CC-BY-NC-4.0` |" in section and "| `CC-BY-4.0` |" in section
    assert "**Non-commercial data**" in section and "`CC-BY-NC-4.0`" in section.split("**Non-commercial data**")[1]
    assert any("non-commercial" in r.getMessage() for r in caplog.records)


@pytest.mark.parametrize("spelling", ["CC-BY-NC-4.0", "CC BY-NC 4.0", "cc-by-nc-sa-4.0", "CC_BY_NC_ND_4.0",
                                      "CC BY NC 4.0", "Attribution-NonCommercial 4.0 International",
                                      "Creative Commons Attribution-NonCommercial-ShareAlike 4.0",
                                      "non-commercial research use", "research only",
                                      "LicenseRef-Something-Something-v2", "licenseref-something-something-v2"])
def test_non_commercial_terms_in_the_spellings_datasets_use(spelling):
    assert is_non_commercial(spelling)


@pytest.mark.parametrize("terms", ["CC-BY-4.0", "CC BY 4.0", "Apache-2.0", "MIT", "LicenseRef-NCSOFT", "CC0-1.0"])
def test_commercial_terms_are_not_flagged(terms):
    assert not is_non_commercial(terms)


@pytest.mark.parametrize(("value", "said"), [
    ("CC BY-NC 4.0", "did you mean 'CC-BY-NC-4.0'"), ("CC-BY-4.0\nbase_model: x", "not an SPDX licence id"),
    ("LicenseRef-our terms", "not an SPDX licence id"), ("Creative Commons", "LicenseRef-<name>")])
def test_recipe_licence_must_be_an_spdx_id_or_a_licenseref(sample_root, tmp_path, capsys, value, said):
    recipe = _epic_bridge_recipe(sample_root, license=value)
    assert cli(["build-dataset", write_recipe(tmp_path / "r.yaml", recipe), "--out", tmp_path / "m",
                "--workers", "0", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "sources[1].license" in err and said in err
    assert not (tmp_path / "m").exists()


def test_recipe_licence_in_another_case_is_written_as_the_spdx_id(sample_root, tmp_path):
    from scr_ft.config.recipe import parse_recipe

    recipe = parse_recipe(_epic_bridge_recipe(sample_root, license="cc-by-nc-sa-4.0"), "r.yaml", tmp_path)
    assert recipe.sources[1].license == "CC-BY-NC-SA-4.0"


def test_inspect_verify_checks_licence_counts_against_the_shards(epic_bridge, tmp_path, capsys):
    edited = tmp_path / "m"
    shutil.copytree(epic_bridge, edited)
    summary = json.loads((edited / "manifest.json").read_text())
    summary["licenses"] = {"CC-BY-4.0": summary["total_rows"]}  # the NC rows hidden
    (edited / "manifest.json").write_text(json.dumps(summary))
    report = inspect_manifest(edited, tmp_path / "i", verify=True)
    assert any("licence 'CC-BY-NC-4.0'" in p and "0 rows stated" in p for p in report.problems), report.problems
    assert inspect_manifest(epic_bridge, tmp_path / "j", verify=True).problems == []
