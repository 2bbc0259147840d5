"""Evaluation episodes stepped in lockstep, in this process or spread over worker processes.

Rendering dominates a CPU evaluation: a 64 px Franka-Kitchen frame costs ~30 ms on Mesa's
llvmpipe (the kitchen's ~140k visible mesh triangles; the pixel count barely matters), against
~3 ms for a physics step and ~3.5 ms per frame for the tiny U-Net's forward at a batch of 10.
The renderer is single-threaded, so `EnvPool(workers=2)` on two cores renders two frames at a
time: each worker owns a share of the envs and, per call, steps them, renders the next frame
and returns it JPEG-round-tripped (the demos' path). The parent keeps the encoder and the
policies. Same episodes, same frames, same success test as in-process (`workers=0`).

Workers are `spawn`ed (EGL contexts and torch's thread pools do not survive a fork): a script
that builds a pool must guard its entry point with `if __name__ == "__main__":`.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from typing import Any, Self

import numpy as np

from ...types import PAPER_IMAGE_SIZE


@dataclass
class Obs:
    proprio: np.ndarray  # [P] float32
    success: bool  # the env's own completion test, at some step of this episode so far
    done: bool  # horizon reached
    image: np.ndarray | None = None  # the JPEG-round-tripped frame of the requested camera, if any
    state: np.ndarray | None = None  # the task object's privileged state, if requested


def _observe(env, res, camera: str | None, want_state: bool) -> Obs:
    from .demos import jpeg_roundtrip

    image = jpeg_roundtrip(env.render(camera)) if camera is not None else None
    state = env.task_state() if want_state else None
    return Obs(res.proprio, bool(res.success), bool(res.done), image, state)


class _Envs:
    """The envs of one process and the two calls the pool makes on them."""

    def __init__(self, envs: list):
        self.envs = envs

    def __len__(self) -> int:
        return len(self.envs)

    def reset(self, items) -> list[Obs]:
        return [_observe(self.envs[i], self.envs[i].reset(seed), cam, st) for i, seed, cam, st in items]

    def step(self, items, stop_at_success: bool) -> list[Obs]:
        out = []
        for i, action, cam, st in items:
            env = self.envs[i]
            res = env.step(action)
            ended = (res.success and stop_at_success) or res.done  # no frame after the last step
            out.append(_observe(env, res, None if ended else cam, st and not ended))
        return out

    def close(self) -> None:
        for e in self.envs:
            e.close()


def gl_threads(workers: int) -> int:
    """Mesa llvmpipe rasterizer threads per render worker: the cores the workers leave over, shared
    (0: rasterize in the rendering thread). Its default, one thread per core in every worker, puts
    `workers x cores` threads on the cores for frames whose cost is the (single-threaded) vertex
    work on ~140k triangles; a 64 px frame is one 64 x 64 raster tile anyway. The rasterizer's
    output does not depend on its thread count (tests/probe/test_frames.py)."""
    from .demos import cpu_cores

    return max(0, cpu_cores() // max(1, workers) - 1)


def _worker(conn, suite: str, task: str, image_size: int, horizon: int, options: dict, n: int,
            lp_threads: int = 0) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("LP_NUM_THREADS", str(lp_threads))  # before the first GL context
    from .suites import get_suite

    try:
        envs = _Envs([get_suite(suite).make_env(task, (), image_size, horizon, **options) for _ in range(n)])
    except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
        conn.send(("error", f"{type(e).__name__}: {e}"))
        return
    conn.send("ready")
    try:
        while True:
            msg = conn.recv()
            if msg[0] == "close":
                break
            try:
                conn.send(("ok", envs.reset(msg[1]) if msg[0] == "reset" else envs.step(msg[1], msg[2])))
            except Exception as e:  # noqa: BLE001 - reported to the parent, which raises it
                conn.send(("error", f"{type(e).__name__}: {e}"))
    finally:
        envs.close()
        conn.close()


class EnvPool:
    """`n_envs` envs of one task; `workers` > 0 spreads them over that many processes.

    `reset([(env, seed, camera|None, want_state)])` and `step([(env, action, camera|None, want_state)],
    stop_at_success)` return one `Obs` per item, in order; `step` renders no frame for an episode
    that has just ended. Use as a context manager or call `close()`.
    """

    def __init__(self, suite: str, task: str, n_envs: int, image_size: int = PAPER_IMAGE_SIZE, horizon: int | None = None,
                 workers: int = 0, options: dict[str, Any] | None = None):
        from .suites import get_suite

        s = get_suite(suite)
        horizon = horizon or s.demo_horizon
        options = options or {}
        self.n_envs, self.workers = n_envs, min(workers, n_envs)
        self.frames = 0  # frames rendered (observations carrying an image), for the bench's render floor
        self._local, self._procs, self._conns = None, [], []
        if self.workers <= 0:
            self._local = _Envs([s.make_env(task, (), image_size, horizon, **options) for _ in range(n_envs)])
            return
        import multiprocessing as mp

        ctx = mp.get_context("spawn")
        self._owner = [i % self.workers for i in range(n_envs)]  # env i lives in worker i % workers
        self._slot = [i // self.workers for i in range(n_envs)]  # ... as its env number slot
        try:
            for w in range(self.workers):
                parent, child = ctx.Pipe()
                n = sum(1 for o in self._owner if o == w)
                p = ctx.Process(target=_worker, args=(child, suite, task, image_size, horizon, options, n,
                                                      gl_threads(self.workers)), daemon=True)
                p.start()
                child.close()
                self._procs.append(p)
                self._conns.append(parent)
            for w, c in enumerate(self._conns):
                try:
                    ready = c.recv()
                except EOFError:  # the worker died before it could say why (its traceback is on stderr)
                    self._procs[w].join(5)
                    raise RuntimeError(
                        f"env worker {w} exited during startup (exit code {self._procs[w].exitcode}); workers are "
                        "spawned, so a script that runs the probe must guard its entry point with "
                        "`if __name__ == '__main__':` (or pass env_workers=0)") from None
                if ready != "ready":
                    raise RuntimeError(f"env worker {w} failed to start: {ready[1]}")
        except BaseException:
            self.close()
            raise

    def __len__(self) -> int:
        return self.n_envs

    def reset(self, items: list[tuple]) -> list[Obs]:
        return self._counted(self._local.reset(items) if self._local is not None else self._call("reset", items))

    def step(self, items: list[tuple], stop_at_success: bool = True) -> list[Obs]:
        if self._local is not None:
            return self._counted(self._local.step(items, stop_at_success))
        return self._counted(self._call("step", items, stop_at_success))

    def _counted(self, obs: list[Obs]) -> list[Obs]:
        self.frames += sum(o.image is not None for o in obs)
        return obs

    def _call(self, op: str, items: list[tuple], *extra) -> list[Obs]:
        shares: list[list[tuple]] = [[] for _ in self._conns]
        where = []
        for item in items:
            w = self._owner[item[0]]
            where.append((w, len(shares[w])))
            shares[w].append((self._slot[item[0]], *item[1:]))
        busy = [w for w, share in enumerate(shares) if share]
        for w in busy:  # all workers run at once; then collect
            self._conns[w].send((op, shares[w], *extra))
        answers = {}
        for w in busy:
            status, payload = self._conns[w].recv()
            if status != "ok":
                raise RuntimeError(f"env worker {w}: {payload}")
            answers[w] = payload
        return [answers[w][k] for w, k in where]

    def close(self) -> None:
        if self._local is not None:
            self._local.close()
            self._local = None
        for c in self._conns:
            try:
                c.send(("close",))
            except (BrokenPipeError, OSError):
                pass
        for p in self._procs:
            p.join(timeout=30)
            if p.is_alive():
                p.terminate()
        for c in self._conns:
            c.close()
        self._procs, self._conns = [], []

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def auto_workers(device: str) -> int:
    """Render processes for a CPU evaluation: one per core (2 on a 2-core machine); none on CUDA,
    whose EGL renders in the driver, or on a single core."""
    from .demos import cpu_cores

    if device.startswith("cuda"):
        return 0
    n = cpu_cores()
    return n if n > 1 else 0
