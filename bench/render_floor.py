"""How far can the probe's evaluation drop on this machine without changing a pixel? Its render floor.

    python bench/render_floor.py                    # the small protocol: knob_on, left camera, 64 px
    python bench/render_floor.py --frames 400 --size 128 --camera top

Per frame of a Franka-Kitchen camera (the env's own renderer and settings, so the frames are the
probe's): the whole scene, the Franka arm's visual meshes alone (geom group 0: ~134k triangles), the
kitchen alone (group 1), nothing (the fixed cost); one renderer alone, then one in each of
--procs processes at once (the probe's env workers). Then the small protocol's evaluation renders
(image encoders x seeds x episodes x horizon, an upper bound: an episode stops at its success) and
the wall time they need at the measured parallel rate: no evaluation that renders the same frames
on these cores can take less. Prints a table and a JSON line.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

PARTS = {"scene": (0, 1, 2), "arm (group 0)": (0,), "kitchen (group 1)": (1,), "nothing": ()}


def _time_parts(camera: str, size: int, frames: int, barrier=None, parts: tuple[str, ...] = tuple(PARTS)
                ) -> dict[str, float]:
    from scr_ft.probe.envs.kitchen import KitchenEnv

    env = KitchenEnv("knob_on", (camera,), image_size=size)
    env.reset(1000)
    env.render(camera)  # the renderer is made on first use
    option = env._renderer._scene_option
    out = {}
    for name in parts:
        groups = PARTS[name]
        for g in range(6):
            option.geomgroup[g] = int(g in groups)
        env.render(camera)
        if barrier is not None:
            barrier.wait()
        t0 = time.perf_counter()
        for _ in range(frames):
            env.render(camera)
        out[name] = (time.perf_counter() - t0) / frames * 1000
    env.close()
    return out


def _worker(args, barrier, queue, parts=tuple(PARTS)) -> None:
    os.environ.setdefault("LP_NUM_THREADS", "0")
    queue.put(_time_parts(*args, barrier=barrier, parts=parts))


def side_by_side(camera: str, size: int, frames: int, procs: int, parts: tuple[str, ...] = tuple(PARTS)
                 ) -> dict[str, float]:
    """ms per frame of each part with `procs` renderers at once (one per process, as the env workers),
    averaged over the processes."""
    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(procs), ctx.Queue()
    workers = [ctx.Process(target=_worker, args=((camera, size, frames), barrier, queue, parts))
               for _ in range(procs)]
    for p in workers:
        p.start()
    side = [queue.get() for _ in workers]
    for p in workers:
        p.join()
    return {k: sum(s[k] for s in side) / len(side) for k in parts}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--camera", default="left")
    ap.add_argument("--size", type=int, default=64)
    ap.add_argument("--frames", type=int, default=200, help="frames timed per part")
    ap.add_argument("--procs", type=int, default=2, help="renderers at once (the probe's env workers)")
    args = ap.parse_args()
    os.environ.setdefault("LP_NUM_THREADS", "0")  # as the probe's workers on 2 cores (probe/envs/pool.py)
    load0 = os.getloadavg()[0]
    alone = _time_parts(args.camera, args.size, args.frames)
    together = side_by_side(args.camera, args.size, args.frames, args.procs)

    from scr_ft.probe import ProbeConfig

    cfg = ProbeConfig.small()
    image_encoders = 3  # the bench's scr, random, pixels (blind and state render nothing)
    renders = image_encoders * len(cfg.seeds) * cfg.eval_episodes * cfg.horizon * len(cfg.tasks) * len(cfg.cameras)
    floor_s = renders * together["scene"] / 1000 / args.procs
    print(f"{args.camera} camera, {args.size} px, {args.frames} frames a part, load {load0:.1f} -> "
          f"{os.getloadavg()[0]:.1f}\n")
    print(f"| part | ms/frame, 1 renderer | ms/frame, {args.procs} at once |\n|---|---:|---:|")
    for k in PARTS:
        print(f"| {k} | {alone[k]:.1f} | {together[k]:.1f} |")
    print(f"\nsmall protocol evaluation: at most {renders} renders ({image_encoders} image encoders x "
          f"{len(cfg.seeds)} seeds x {cfg.eval_episodes} episodes x {cfg.horizon} steps); at "
          f"{together['scene']:.1f} ms on each of {args.procs} renderers: >= {floor_s:.0f} s of evaluation wall "
          f"time if no episode succeeds")
    print(json.dumps({"alone_ms": alone, "together_ms": together, "procs": args.procs, "renders_max": renders,
                      "floor_s": round(floor_s, 1), "load": [load0, os.getloadavg()[0]]}))


if __name__ == "__main__":
    main()
