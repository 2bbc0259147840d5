"""results.png: every encoder gets its own colour and its own legend entry (reproduce --mini has seven)."""

from __future__ import annotations

import cv2

from scr_ft.probe.report import _COLOURS, ProbeResult, RunRow, bar_chart

NAMES = ("base", "fine-tuned", "control", "random", "pixels", "blind", "state")


def test_seven_encoders_get_seven_colours_each_in_the_legend(tmp_path):
    rows = [RunRow(name, "knob_on", "left", seed, 0.2 + 0.1 * i, 100, []) for i, name in enumerate(NAMES)
            for seed in (0, 1)]
    result = ProbeResult(config={}, encoders=[{"name": n} for n in NAMES], rows=rows, expert={}, seconds={},
                         features_computed=0, out=str(tmp_path))
    bar_chart(result, tmp_path / "c.png")
    img = cv2.imread(str(tmp_path / "c.png"))
    legend, plot = img[-30:], img[:-70]
    assert len(set(_COLOURS[:len(NAMES)])) == len(NAMES)
    for colour in _COLOURS[:len(NAMES)]:
        # each colour is a bar in the plot and a patch in the legend
        assert (plot == colour).all(-1).sum() > 50, colour
        assert (legend == colour).all(-1).sum() >= 14 * 14, colour
    # one task: no separate "mean" group repeating its bars (each colour drawn once in the plot)
    counts = [(plot == c).all(-1).any(0).sum() for c in _COLOURS[:len(NAMES)]]
    assert max(counts) < img.shape[1] / len(NAMES), counts
