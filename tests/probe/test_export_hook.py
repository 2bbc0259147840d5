"""`scr-ft export --probe ...`: the probe tables land in the model card."""

import re

import pytest

from scr_ft.checksums import verify_checksums
from tests.conftest import cli


@pytest.mark.slow
def test_export_probe_both_suites_put_both_tables_in_the_card(trained_run, light_demos, mw_demos, tmp_path,
                                                              monkeypatch):
    import shutil

    monkeypatch.chdir(tmp_path)  # probe outputs go to ./probes/<export name>/<suite>
    # the quick protocols' demos, written small beforehand so the test stays CI-sized: the shared
    # fixtures' (4 light_on demos from the left camera at 128 px; 4 button-press-topdown demos)
    shutil.copytree(light_demos, tmp_path / "probes" / "both" / "franka-kitchen" / "demos")
    shutil.copytree(mw_demos, tmp_path / "probes" / "both" / "metaworld" / "demos")
    out = tmp_path / "exports" / "both"
    assert cli(["export", str(trained_run), "--out", str(out), "--probe", "metaworld,franka-kitchen,quick"]) == 0
    card = (out / "README.md").read_text()
    assert "Meta-World probe (scr-ft, metaworld" in card and "Franka-Kitchen probe (scr-ft" in card
    assert card.index("Meta-World probe") < card.index("Franka-Kitchen probe")
    assert re.search(r"\| encoder \| button-press-topdown \| \*\*mean\*\* \|", card), card
    assert re.search(r"\| encoder \| light_on \| \*\*mean\*\* \|", card), card
    assert len(re.findall(r"\| this model \| [0-9.]+ ± [0-9.]+ \|", card)) == 2, card
    assert "No probe results yet" not in card
    assert (tmp_path / "probes" / "both" / "probe_results.json").is_file()
    assert (tmp_path / "probes" / "both" / "metaworld" / "results.json").is_file()
    assert verify_checksums(out) == []  # the card change is in checksums.sha256


def test_export_probe_bad_suite_exits_2(trained_run, tmp_path, capsys):
    assert cli(["export", str(trained_run), "--out", str(tmp_path / "x"), "--probe", "atari"]) == 2
    assert "--probe atari" in capsys.readouterr().err
