"""Which BC head gives the probe's references more power? `group` (scr-ft's) vs `batch` (the SCR authors').

    python bench/head_norm.py MINI            # MINI: the folder of a finished `scr-ft reproduce --mini MINI`

The miniature's probe ran with one head (its results.json records which); this bench runs the same
probe - the same config, demos, feature cache, BC seeds and evaluation episodes - with the other head
on base, random, pixels, blind and state, into MINI/probe-head-<head>/. Then, per head, paired over BC
seeds (scr_ft.probe.compare.difference):

    state - pixels   the probe's power (issue 10's measure): privileged state over the content-free image floor
    pixels - blind   does the image floor itself use the image
    base - random    the base model over its random init

Decision rule (docs/miniature.md, fixed before the run): keep the head whose state - pixels is the
larger number of its own paired s.e.; a difference of less than 1 (in those units) keeps `group`,
the default already in use. Prints a table and writes MINI/head_norm.json.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

CONTRASTS = (("state", "pixels"), ("pixels", "blind"), ("base", "random"))
LABELS = ("base", "random", "pixels", "blind", "state")


def contrasts(results: Path) -> dict[str, dict]:
    from scr_ft.probe.compare import difference, load_entries

    entries = {e.label: e for e in load_entries([results]) if e.label in LABELS}
    out = {}
    for a, b in CONTRASTS:
        d = difference(entries[a], entries[b])
        out[f"{a}-{b}"] = {"mean": d["diff"], "se": d["se"], "paired": d["paired"],
                           "z": d["diff"] / d["se"] if d["se"] > 0 else float("inf")}
    out["means"] = {k: entries[k].mean_se[0] for k in LABELS}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("mini", help="folder of a finished `scr-ft reproduce --mini` run")
    args = ap.parse_args()

    from scr_ft.probe import ProbeConfig
    from scr_ft.probe.features import EncoderSpec
    from scr_ft.probe.run import run_probe

    mini = Path(args.mini)
    first = mini / "probe" / "results.json"
    if not first.is_file():
        raise SystemExit(f"{first}: missing; run `scr-ft reproduce --mini {mini}` first")
    config = json.loads(first.read_text())["config"]
    ran = config.get("head_norm", "group")
    other = "batch" if ran == "group" else "group"
    out = mini / f"probe-head-{other}"
    cfg = ProbeConfig.from_dict({**config, "head_norm": other, "out": str(out)})
    specs = [EncoderSpec("scr", str(mini / "exports" / "base"), name="base"),
             EncoderSpec("scr", str(mini / "tiny_model"), name="random"), EncoderSpec("pixels", name="pixels"),
             EncoderSpec("blind", name="blind"), EncoderSpec("state", name="state")]
    if not (out / "results.json").is_file():
        run_probe(specs, cfg)
    heads = {ran: contrasts(first), other: contrasts(out / "results.json")}
    z = {h: heads[h]["state-pixels"]["z"] for h in heads}
    keep = max(z, key=z.get) if abs(z["batch"] - z["group"]) >= 1 else "group"
    print(f"\n{len(cfg.seeds)} BC seeds x {cfg.eval_episodes} episodes, {', '.join(cfg.tasks)}, "
          f"{', '.join(cfg.cameras)} camera; success in points, paired differences +- s.e. (z = diff / s.e.)\n")
    print("| head | " + " | ".join(LABELS) + " | " + " | ".join(f"{a} - {b}" for a, b in CONTRASTS) + " |")
    print("|---|" + "---:|" * (len(LABELS) + len(CONTRASTS)))
    for h, c in heads.items():
        cells = [f"{100 * c['means'][k]:.1f}" for k in LABELS]
        cells += [f"{100 * c[f'{a}-{b}']['mean']:+.1f} ± {100 * c[f'{a}-{b}']['se']:.1f} (z {c[f'{a}-{b}']['z']:.1f})"
                  for a, b in CONTRASTS]
        print(f"| {h} | " + " | ".join(cells) + " |")
    print(f"\nrule: the larger state - pixels z, unless within 1 -> keep: {keep}")
    (mini / "head_norm.json").write_text(json.dumps({"heads": heads, "keep": keep, "ran_first": ran}, indent=2))


if __name__ == "__main__":
    main()
