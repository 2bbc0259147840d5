"""`scr-ft export --probe franka-kitchen,quick`: the probe table lands in the model card."""

import re

from scr_ft.cli import main
from scr_ft.export.checksums import verify_checksums


def test_export_probe_writes_the_table_into_the_card(trained_run, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)  # probe outputs go to ./probes/<export name>
    out = tmp_path / "exports" / "fk"
    assert main(["export", str(trained_run), "--out", str(out), "--probe", "franka-kitchen,quick"]) == 0
    card = (out / "README.md").read_text()
    assert "Franka-Kitchen probe (scr-ft, offline MuJoCo kitchen" in card
    assert re.search(r"\| this model \| [0-9.]+ ± [0-9.]+ \|", card), card
    assert "No probe results yet" not in card
    assert (tmp_path / "probes" / "fk" / "results.json").is_file()
    assert verify_checksums(out) == []  # the card change is in checksums.sha256


def test_export_probe_bad_suite_exits_2(trained_run, tmp_path, capsys):
    assert main(["export", str(trained_run), "--out", str(tmp_path / "x"), "--probe", "metaworld"]) == 2
    assert "--probe metaworld" in capsys.readouterr().err
