"""Run shard tasks on this machine: N worker processes watched by the parent.

Native decoders can hang or crash on a bad file, where no Python timeout reaches them. So the
parent hears a heartbeat before every clip; a worker silent for longer than `clip_timeout_s`, or
one that dies, is replaced, and its shard is redone with that clip recorded as failed
(`timeout` / `worker_crashed`). A shard is written only when it is complete, so redoing it
loses nothing. `workers=0` runs inline in this process (no timeout; for debugging).
"""

from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import pickle
import socket
import time
import traceback
from collections.abc import Iterator
from concurrent.futures import Future, ThreadPoolExecutor
from multiprocessing.connection import Connection, wait

from ..lock import die_with_parent
from .base import Executor, ShardFailure, ShardWork, Task

_POLL_S = 0.2
_SHARD_RETRIES = 2  # for errors outside any clip (e.g. a failed write)


def _worker(work: ShardWork, tasks: mp.Queue, events: Connection, wid: int, parent: int) -> None:
    # `events` is this worker's own pipe, written synchronously: a shared mp.Queue sends from a
    # feeder thread, so a worker killed right after put() may never send its heartbeat, or die
    # holding the queue's lock and block every other worker
    die_with_parent(parent)  # a killed build leaves no worker behind, even one killed while we imported
    work.prepare()
    events.send(("ready", wid, -1, None))  # the watchdog's clock starts now, not at spawn
    while (task := tasks.get()) is not None:
        try:
            stats = work(task, lambda pos: events.send(("clip", wid, task.index, pos)))
            events.send(("done", wid, task.index, stats))
        except Exception:  # noqa: BLE001 - reported to the parent, which retries the shard
            events.send(("error", wid, task.index, traceback.format_exc()))


class LocalExecutor(Executor):
    name = "local"

    _started: _Pool | None = None

    @contextlib.contextmanager
    def starting(self, work: ShardWork) -> Iterator[None]:
        """Workers start (import, parse the recipe) while the caller plans."""
        if self.workers == 0 or self._started is not None:
            yield
            return
        self._started = _Pool(self, work)
        try:
            self._started.start(self.workers)
            yield
        finally:
            pool, self._started = self._started, None
            pool.close()

    def _run(self, work: ShardWork, tasks: list[Task], on_clip_done, on_shard_done) -> list[ShardFailure]:
        if self.workers == 0:
            return self._run_inline(work, tasks, on_clip_done, on_shard_done)
        if self._started is not None and self._started.work is work:
            return self._started.run(tasks, on_clip_done, on_shard_done)
        pool = _Pool(self, work)
        try:
            pool.start(min(self.workers, len(tasks)))
            return pool.run(tasks, on_clip_done, on_shard_done)
        finally:
            pool.close()

    def _run_inline(self, work, tasks, on_clip_done, on_shard_done) -> list[ShardFailure]:
        failures = []
        work.prepare()
        for task in tasks:
            try:
                stats = work(task, lambda pos: on_clip_done(1) if pos else None)
                on_clip_done(1)
                on_shard_done(stats)
            except Exception:  # noqa: BLE001
                failures.append(ShardFailure(task.index, traceback.format_exc()))
        return failures


class _Pool:
    """Book-keeping of the parent: which worker holds which shard, and when it last spoke."""

    def __init__(self, ex: LocalExecutor, work: ShardWork):
        self.ctx = mp.get_context("spawn")  # no fork: decoders' threads and locks do not survive it
        self.timeout = ex.timeout_for(work)
        self.work = work
        self.n = ex.workers
        self.on_clip_done = self.on_shard_done = lambda _: None
        self.events: dict[int, Connection] = {}  # wid -> the parent's end of that worker's pipe
        self.procs: dict[int, tuple[mp.Process, mp.Queue]] = {}
        self.busy: dict[int, tuple[Task, int, float]] = {}  # wid -> (task, clip pos, last heard)
        self.ready: set[int] = set()  # workers that finished starting: only they get shards
        self.heard: set[int] = set()  # workers that reached a clip: a death before that is not a clip's fault
        self.progress: dict[int, int] = {}  # shard -> clips counted by the progress bar
        self.next_wid = 0
        self.start_failures = 0
        # work.ahead(task), where the work has it (fetching a shard's small remote files), runs in
        # threads of this process for the next few tasks while the workers decode; a task goes
        # out once its own is done, and a finished one wakes the loop through `_wake`
        self.ahead = getattr(work, "ahead", None)
        self.prepared: dict[int, Future] = {}  # shard -> its ahead(task), running or done
        self.fetcher: ThreadPoolExecutor | None = None
        self._wake, self._woken = socket.socketpair()

    def _spawn(self) -> int:
        wid, self.next_wid = self.next_wid, self.next_wid + 1
        q = self.ctx.Queue()
        receiver, sender = self.ctx.Pipe(duplex=False)
        # a work whose tasks start processes of their own (a probe unit's env workers) cannot run in a
        # daemon process; die_with_parent still ends it with this one
        p = self.ctx.Process(target=_worker, args=(self.work, q, sender, wid, os.getpid()),
                             daemon=not getattr(self.work, "spawns_processes", False))
        p.start()
        sender.close()  # the worker holds it now: its death ends the pipe
        self.procs[wid] = (p, q)
        self.events[wid] = receiver
        return wid

    def _replace(self, wid: int) -> None:
        proc, q = self.procs.pop(wid)
        self._drain(wid)  # what it said before it died counts (its last clip)
        self.events.pop(wid).close()
        self.ready.discard(wid)
        if proc.is_alive():
            proc.kill()
        proc.join(5)
        q.close()
        self._spawn()

    def _count(self, index: int, done_upto: int) -> None:
        seen = self.progress.get(index, 0)
        if done_upto > seen:
            self.on_clip_done(done_upto - seen)
            self.progress[index] = done_upto

    def start(self, count: int) -> None:
        for _ in range(count):
            self._spawn()

    def run(self, tasks: list[Task], on_clip_done, on_shard_done) -> list[ShardFailure]:
        self.on_clip_done, self.on_shard_done = on_clip_done, on_shard_done
        self.pending = pending = list(tasks)
        self.retries = retries = {}
        self.failures = failures = []
        while pending or self.busy:
            self._prepare(pending)  # from the start: while the workers still start up
            for wid in [w for w in self.procs if w not in self.busy and w in self.ready]:
                task = self._next(pending)
                if task is None:
                    break
                self.procs[wid][1].put(task)
                self.busy[wid] = (task, 0, time.monotonic())
            for conn in wait([*self.events.values(), self._woken], timeout=_POLL_S):
                if conn is self._woken:
                    self._woken.recv(4096)
                    continue
                wid = next(w for w, c in self.events.items() if c is conn)
                self._drain(wid)
            self._watch(pending, retries, failures)
        return failures

    def _prepare(self, pending: list[Task]) -> None:
        """Start `ahead` for the next tasks in line, one more than there are workers."""
        if self.ahead is None:
            return
        if self.fetcher is None:
            self.fetcher = ThreadPoolExecutor(self.n, thread_name_prefix="scr-ft-ahead")  # a task per worker at once
        for task in pending[: self.n + 1]:
            if task.index not in self.prepared:
                self.prepared[task.index] = future = self.fetcher.submit(self.ahead, task)
                future.add_done_callback(lambda _: self._wake.send(b"."))

    def _next(self, pending: list[Task]) -> Task | None:
        """The first task in line whose `ahead` is done (as it made it; as it was, if that failed:
        its reader then fetches for itself); None while those are still being prepared."""
        if self.ahead is None:
            return pending.pop(0) if pending else None
        self._prepare(pending)  # the task taken last moved another into line
        for i, task in enumerate(pending[: self.n + 1]):
            future = self.prepared[task.index]
            if future.done():
                pending.pop(i)
                del self.prepared[task.index]
                return future.result() if future.exception() is None else task
        return None

    def close(self) -> None:
        if self.fetcher is not None:
            self.fetcher.shutdown(wait=True, cancel_futures=True)
        self._wake.close()
        self._woken.close()
        for wid in self.procs:
            self._drain(wid)  # a worker that finished starting says so: it is stopped, not killed
        for wid, (proc, q) in self.procs.items():
            if proc.is_alive() and wid in self.ready:
                q.put(None)
        for wid, (proc, _) in self.procs.items():
            if wid in self.ready:
                proc.join(5)
            if proc.is_alive():  # still starting (it holds no shard) or stuck
                proc.kill()
                proc.join(5)

    def _drain(self, wid: int) -> None:
        """Handle every message waiting in worker `wid`'s pipe (none once it is closed or broken)."""
        conn = self.events[wid]
        while True:
            try:
                if not conn.poll():
                    return
                kind, wid, index, payload = conn.recv()
            except (EOFError, OSError, pickle.UnpicklingError):  # the worker died (mid-message)
                return
            self._handle(kind, wid, index, payload)

    def _handle(self, kind, wid, index, payload) -> None:
        if kind == "ready":
            self.ready.add(wid)
        else:
            self.heard.add(wid)
        if kind == "clip" and wid in self.busy:
            task = self.busy[wid][0]
            self.busy[wid] = (task, payload, time.monotonic())
            self._count(index, payload)
        elif kind == "done" and wid in self.busy:
            task = self.busy.pop(wid)[0]
            self._count(index, len(task.clips))
            self.on_shard_done(payload)
        elif kind == "error" and wid in self.busy:
            self._retry(self.busy.pop(wid)[0], payload, self.pending, self.retries, self.failures)

    @staticmethod
    def _retry(task: Task, error: str, pending, retries: dict[int, int], failures) -> None:
        retries[task.index] = retries.get(task.index, 0) + 1
        if retries[task.index] > _SHARD_RETRIES:
            failures.append(ShardFailure(task.index, error))
        else:
            pending.insert(0, task)

    def _watch(self, pending: list[Task], retries: dict[int, int], failures: list[ShardFailure]) -> None:
        """Replace hung or dead workers; their shard is redone with the culprit clip marked failed."""
        now = time.monotonic()
        for wid in [w for w, (p, _) in self.procs.items() if not p.is_alive()]:
            self._drain(wid)  # its last words (the clip it started, or its shard done) first
        for wid in [w for w, (p, _) in self.procs.items() if w not in self.busy and not p.is_alive()]:
            code = self.procs[wid][0].exitcode
            self._replace(wid)  # died while starting: no shard was its fault
            self.start_failures += 1
            if self.start_failures > _SHARD_RETRIES + len(self.procs):
                failures.extend(ShardFailure(t.index, f"worker processes exit while starting (exit code {code}; "
                                                      "see the traceback above)") for t in pending)
                pending.clear()
        for wid, (task, pos, heard) in list(self.busy.items()):
            proc = self.procs[wid][0]
            if not proc.is_alive() and wid not in self.heard:
                del self.busy[wid]
                self._replace(wid)
                self._retry(task, f"worker exited with code {proc.exitcode} before its first clip "
                                  "(see the traceback above)", pending, retries, failures)
                continue
            if not proc.is_alive():
                reason = ("worker_crashed", f"the worker died (exit code {proc.exitcode}) on this clip")
            elif now - heard > self.timeout:
                reason = ("timeout", f"no progress for {self.timeout:g} s (clip_timeout_s)")
            else:
                continue
            task.forced[pos] = reason
            del self.busy[wid]
            self._replace(wid)
            pending.insert(0, task)
