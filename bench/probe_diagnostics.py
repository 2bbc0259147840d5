"""What do the features of a `scr-ft reproduce --mini` run contain? No simulator: on the probe's demos.

For the random, base, fine-tuned and control tiny U-Nets (and any NAME=PATH model given), at several encoder
settings, and for the pixels / state / blind references, prints:
  shift R^2   a ridge regression from the frozen features to the kitchen's (x, y) shift, fitted on the
              first episodes and scored on the held-out ones (the best of a few ridge strengths on the
              held-out split, so an upper bound): does the representation carry where the kitchen is,
              which the moving-kitchen probe needs? Twice: on the features as BC's head receives them
              (raw), and z-scored per feature. A large gap says the information is there but in
              dimensions whose scale a head without per-feature normalisation (`--head-norm group`)
              may not reach; the `batch` head standardises per channel.
  action MSE  held-out action error of a 50-epoch BC fit (`scr_ft.probe.offline_action_error`,
              normalised action units; lower is better), once per head normalisation (group, batch).

    python bench/probe_diagnostics.py mini                      # OUT of `scr-ft reproduce --mini OUT`
    python bench/probe_diagnostics.py mini long=runs/export1000 # also another export
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import torch

from scr_ft.demo_format import INSTRUCTIONS
from scr_ft.probe import offline_action_error
from scr_ft.probe.envs.demos import DemoSet
from scr_ft.probe.features import EncoderSpec, FeatureEncoder, demo_features

RIDGE = (1e0, 1e1, 1e2, 1e3, 1e4)


HEADS = ("group", "batch")


def shift_r2(features: torch.Tensor, shift: np.ndarray, n_fit: int, standardise: bool) -> float:
    """Held-out R^2 of kernel (dual) ridge from flattened features to the shift; rows [:n_fit] fit.

    Centred on the fit rows either way (ridge has no intercept); `standardise` also divides each
    feature by its fit-row std, which a head without per-feature normalisation never does."""
    x = features.reshape(len(features), -1).double().numpy()
    x = x - x[:n_fit].mean(0)
    if standardise:
        x = x / (x[:n_fit].std(0) + 1e-6)
    y = shift - shift[:n_fit].mean(0)
    gram, cross = x[:n_fit] @ x[:n_fit].T, x[n_fit:] @ x[:n_fit].T
    total = ((y[n_fit:] - y[n_fit:].mean(0)) ** 2).sum()
    best = -np.inf
    for lam in RIDGE:
        pred = cross @ np.linalg.solve(gram + lam * np.eye(n_fit), y[:n_fit])
        best = max(best, 1 - ((pred - y[n_fit:]) ** 2).sum() / total)
    return float(best)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("out", help="folder of a `scr-ft reproduce --mini OUT` run")
    ap.add_argument("models", nargs="*", help="NAME=PATH: more exports to compare")
    ap.add_argument("--task", default="knob_on")
    ap.add_argument("--episodes", type=int, default=20, help="demo episodes used (the last --held-out are held out)")
    ap.add_argument("--held-out", type=int, default=4)
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    out = Path(args.out)
    demos = out / "probe" / "demos"
    ds = DemoSet(demos)
    eps = ds.episodes(args.task, cameras=(), limit=args.episodes)
    if len(eps) <= args.held_out:
        raise SystemExit(f"{demos}: {len(eps)} {args.task} episodes, need more than --held-out {args.held_out}")
    shift = np.concatenate([e.state[:, -2:] for e in eps]).astype(np.float64)
    if not np.abs(shift).max() > 0:
        raise SystemExit(f"{demos}: the kitchen does not move in these demos (scene_shift 0): no shift to read")
    n_fit = sum(len(e.action) for e in eps[:-args.held_out])
    camera = ds.cameras[0]

    def measure(label: str, setting: str, enc: FeatureEncoder) -> dict:
        t0 = time.perf_counter()
        feats = demo_features(enc, ds, args.task, camera, None, limit=args.episodes).features
        has = feats.reshape(len(feats), -1).shape[1] > 0
        r2 = {f"shift_r2_{kind}": shift_r2(feats, shift, n_fit, kind == "z") if has else float("nan")
              for kind in ("raw", "z")}
        mse = {f"action_mse_{head}": offline_action_error(None, demos, tasks=(args.task,), episodes=args.episodes,
                                                          held_out=args.held_out, encoder=enc,
                                                          head_norm=head)["action_mse"] for head in HEADS}
        row = {"encoder": label, "setting": setting, **r2, **mse, "seconds": round(time.perf_counter() - t0, 1)}
        print(json.dumps(row), flush=True)
        return row

    rows = [measure(kind, "-", FeatureEncoder(EncoderSpec(kind))) for kind in ("pixels", "state", "blind")]
    caption = "Robot hand " + INSTRUCTIONS[args.task]
    settings = {"preset (t=0, down_1..mid, empty prompt)": {}, f"prompt '{caption}'": {"prompt": caption},
                "timestep 100": {"timestep": 100}, "mid only": {"layers": ["mid"]}, "up_3 only": {"layers": ["up_3"]}}
    models = {"random": out / "tiny_model", **{arm: out / "exports" / arm for arm in ("base", "fine-tuned", "control")
                                               if (out / "exports" / arm).is_dir()},
              **{k: Path(v) for k, v in (m.split("=", 1) for m in args.models)}}
    resolution = json.loads((demos / "demos.json").read_text())["config"]["image_size"]
    for name, path in models.items():
        for setting, overrides in settings.items():
            enc = FeatureEncoder(EncoderSpec("scr", str(path), overrides={"resolution": resolution, **overrides}))
            rows.append(measure(name, setting, enc))
    print(f"\n{args.task}, {len(eps)} episodes ({args.held_out} held out), camera {camera}\n")
    names = list(models)
    print("cells: shift R² raw / z-scored; action MSE group head / batch head\n")

    def cell(r: dict) -> str:
        return (f"{r['shift_r2_raw']:.2f} / {r['shift_r2_z']:.2f}; "
                f"{r['action_mse_group']:.3f} / {r['action_mse_batch']:.3f}")

    print("| setting | " + " | ".join(names) + " |")
    print("|---|" + "---|" * len(names))
    for setting in settings:
        cells = [next(r for r in rows if r["encoder"] == n and r["setting"] == setting) for n in names]
        print(f"| {setting} | " + " | ".join(cell(c) for c in cells) + " |")
    print("| references | " + ", ".join(f"{r['encoder']} {cell(r)}" for r in rows[:3]) + " |")


if __name__ == "__main__":
    main()
