"""`run_probe(encoders, cfg) -> ProbeResult`: demos -> cached features -> BC x seeds -> evaluation -> outputs.

Stages and their cost (each timed into results.json `seconds`):
    demos     scripted episodes, rendered once (reused from `demos_dir` when it already holds them)
    features  every demo frame x camera through the frozen encoder, once (the cache)
    train     BC epochs on cached features (cheap)
    eval      closed-loop rollouts: rendering + an encoder forward per step (the expensive part)

Each (encoder, task, chunk of `seed_chunk` seeds) is a unit: its rows go to <out>/units/ as soon as it
finishes, keyed by everything that shapes them (the protocol, the encoder's weights, the demos, the
seeds), so `resume=True` keeps finished units and computes only the rest. `plan_units` numbers the
units (encoder, then task, then chunk: the config alone decides it), `only=` computes some of them and
writes no outputs (probe/units.py runs them on an executor), `require_kept=True` merges finished
units and computes nothing.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from ..fs import write_json_atomic
from .config import ProbeConfig
from .envs.demos import EVAL_SEED_BASE, DemoSet, read_summary, stored_mismatch, write_demos
from .envs.pool import EnvPool
from .features import MODEL_FREE, EncoderSpec, FeatureEncoder, demo_features, encoder_identity
from .report import ProbeResult, RunRow, write_mp4, write_outputs

log = logging.getLogger(__name__)

UNITS_DIR = "units"
# settings that do not change a unit's rows: where things live and how many processes run it
_NOT_SHAPING = ("seeds", "seed_chunk", "out", "demos_dir", "cache_dir", "cpu_threads", "bc_threads", "env_workers")


class UnitsMissing(ValueError):
    """A merge (`require_kept=True`) found units not finished: `indices` (plan_units numbering)."""

    def __init__(self, message: str, indices: list[int]):
        super().__init__(message)
        self.indices = indices


@dataclass(frozen=True)
class UnitPlan:
    """One unit: its number (a SLURM array index), encoder label, task and seeds."""

    index: int
    encoder: str
    task: str
    seeds: tuple[int, ...]


def plan_units(encoders, cfg: ProbeConfig, seeds: dict[str, tuple[int, ...]] | None = None) -> list[UnitPlan]:
    """Every unit of a probe, numbered encoder by encoder, then task, then seed chunk (no model is read)."""
    out = []
    for spec in _as_specs(encoders):
        for task in cfg.tasks:
            for chunk in seed_chunks(tuple((seeds or {}).get(spec.label, cfg.seeds)), cfg.seed_chunk):
                out.append(UnitPlan(len(out), spec.label, task, chunk))
    return out


def ensure_demos(cfg: ProbeConfig, progress: bool = True) -> DemoSet:
    """The demos `cfg` needs, generating (or finishing) them when the folder falls short. Units run
    side by side (probe/units.py) take turns here: one writes, the others then find the demos."""
    from ..lock import FolderLock

    with FolderLock(Path(cfg.demos_dir).parent, "probe demos", name=f".{Path(cfg.demos_dir).name}.demos.lock",
                    wait=True):
        return _ensure_demos(cfg, progress)


def _ensure_demos(cfg: ProbeConfig, progress: bool) -> DemoSet:
    doc = read_summary(cfg.demos_dir, missing_ok=True)
    needed = cfg.demo_config()
    why = stored_mismatch(doc, needed, more_cameras=True)  # demos with more cameras serve the probe too
    if why:
        raise ValueError(f"{cfg.demos_dir}: {why}; point demos_dir elsewhere")
    if doc is not None and all(doc["tasks"].get(t, {}).get("episodes", 0) >= cfg.demos_per_task for t in cfg.tasks):
        return DemoSet(cfg.demos_dir)
    cams = tuple(doc["config"]["cameras"]) if doc else cfg.cameras  # finished with the cameras they have
    write_demos(cfg.demos_dir, replace(needed, cameras=cams), progress=progress)
    return DemoSet(cfg.demos_dir)


def _as_specs(encoders) -> list[EncoderSpec]:
    if isinstance(encoders, (str, Path)):
        return [EncoderSpec(kind="scr", path=str(encoders))]
    if isinstance(encoders, EncoderSpec):
        return [encoders]
    return list(encoders)


def run_probe(encoders, cfg: ProbeConfig | None = None, progress: bool = True,
              loaded: dict[str, FeatureEncoder] | None = None, resume: bool = False,
              seeds: dict[str, tuple[int, ...]] | None = None, only: set[int] | None = None,
              require_kept: bool = False) -> ProbeResult | None:
    """Run the probe for one or more encoders (a folder / hub id, an EncoderSpec, or a list).

    `loaded` may map a spec label to an already built FeatureEncoder (tests count its calls).
    `resume`: keep the units (encoder x task x seed chunk) a previous run with the same settings
    finished under cfg.out. `seeds` may give an encoder (by label) other seeds than cfg.seeds, e.g.
    references that need less power than the arms compared.
    Writes results.json/.csv/.png/.md, units/ and videos/ under cfg.out.
    `only`: compute just these units (`plan_units` numbers; finished ones kept when `resume`), write
    their unit files and nothing else, return None. `require_kept`: merge finished units only
    (implies resume); raises UnitsMissing naming the others.
    """
    import torch

    cfg = (cfg or ProbeConfig()).resolve()  # the config names its suite
    threads = torch.get_num_threads()
    if cfg.cpu_threads:
        torch.set_num_threads(cfg.cpu_threads)
    try:
        return _run(encoders, cfg, progress, loaded, resume or require_kept, seeds or {}, only, require_kept)
    finally:
        torch.set_num_threads(threads)


def seed_chunks(seeds: tuple[int, ...], chunk: int) -> list[tuple[int, ...]]:
    """`seeds` in order, `chunk` at a time (0: all at once)."""
    size = chunk or len(seeds)
    return [tuple(seeds[i:i + size]) for i in range(0, len(seeds), size)]


def unit_key(cfg: ProbeConfig, identity: dict, task: str, seeds: tuple[int, ...], demos: DemoSet) -> str:
    """A digest of everything that shapes one unit's rows."""
    shaping = {k: v for k, v in cfg.to_dict().items() if k not in _NOT_SHAPING}
    doc = {"config": shaping, "encoder": {k: v for k, v in identity.items() if k != "name"}, "task": task,
           "seeds": list(seeds), "demos": demos.summary}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _unit_path(out: Path, label: str, task: str, key: str) -> Path:
    return out / UNITS_DIR / f"{re.sub(r'[^A-Za-z0-9_.-]', '_', label)}_{task}_{key}.json"


def _read_unit(path: Path, key: str) -> dict | None:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return None  # missing, or cut short by a kill: computed again
    return doc if isinstance(doc, dict) and doc.get("key") == key else None


def _run(encoders, cfg: ProbeConfig, progress: bool, loaded, resume: bool, seeds_by_label: dict,
         only: set[int] | None = None, require_kept: bool = False) -> ProbeResult | None:
    from ..encoder.model import trained_settings
    from .envs.suites import get_suite

    suite = get_suite(cfg.suite)
    specs = _as_specs(encoders)
    for s in specs:
        s.validate()
        if s.kind in MODEL_FREE:
            continue
        # an export records its resolution and the preset chosen at export: a model is probed as it
        # was made; the suite's preset and the protocol's encoder_resolution are for models without
        trained = trained_settings(s.path)
        if s.preset is None:
            s.preset = trained.get("preset") or suite.preset
        if cfg.encoder_resolution and "resolution" not in trained:
            s.overrides.setdefault("resolution", cfg.encoder_resolution)
    labels = [s.label for s in specs]
    if len(set(labels)) != len(labels):
        raise ValueError(f"encoders: labels {labels} repeat; give each a name")
    unknown = sorted(set(seeds_by_label) - set(labels))
    if unknown:
        raise ValueError(f"seeds: given for {unknown}, which are not among the encoders {labels}")
    out = Path(cfg.out)
    seconds = {"demos": 0.0, "load": 0.0, "features": 0.0, "envs": 0.0, "train": 0.0, "eval": 0.0, "report": 0.0}
    index = {(u.encoder, u.task, u.seeds): u.index for u in plan_units(specs, cfg, seeds_by_label)}
    t0 = time.perf_counter()
    demos = ensure_demos(cfg, progress)
    seconds["demos"] = time.perf_counter() - t0
    expert = {t: demos.summary["tasks"][t]["expert_success_rate"] for t in cfg.tasks}
    log.info("probe: %d encoder(s) x %d task(s) x %d camera(s) x %d seed(s); %d demos/task", len(specs),
             len(cfg.tasks), len(cfg.cameras), len(cfg.seeds), cfg.demos_per_task)
    rows, identities, computed = [], [], 0
    cache = None if cfg.cache_dir == "-" else cfg.cache_dir
    eval_seeds = [EVAL_SEED_BASE + k for k in range(cfg.eval_episodes)]
    pools: dict[tuple, EnvPool] = {}  # per task: made once, shared by the encoders
    resumed = {"units": 0, "kept": {}}  # kept: unit file name -> the BC and evaluation seconds it recorded
    # which units this call computes: plan indices (all but the kept; none for a merge)
    todo = {"only": only, "missing": [] if require_kept else None, "index": index, "frames": 0}
    try:
        for spec in specs:
            seeds = tuple(seeds_by_label.get(spec.label, cfg.seeds))
            if only is not None and not any(index[(spec.label, t, c)] in only for t in cfg.tasks
                                            for c in seed_chunks(seeds, cfg.seed_chunk)):
                continue  # none of this encoder's units is asked for: not even loaded
            rows, computed = _run_encoder(cfg, spec, seeds, demos, loaded, pools, cache, eval_seeds, out, seconds,
                                          identities, rows, computed, progress, resume, resumed, todo)
    finally:
        for pool in pools.values():
            pool.close()
    if todo["missing"]:
        missing = todo["missing"]
        raise UnitsMissing(f"{out / UNITS_DIR}: {len(missing)} of {len(index)} unit(s) not finished (plan indices "
                           f"{_ranges(missing)}); run them (jobs/slurm/probe.sbatch: sbatch --array="
                           f"{_ranges(missing)}), then merge again", missing)
    if only is not None:
        return None
    t0 = time.perf_counter()
    result = ProbeResult(config=cfg.to_dict(), encoders=identities, rows=rows, expert=expert, seconds=seconds,
                         features_computed=computed, out=str(out), resumed=resumed if resumed["units"] else {},
                         eval_frames=todo["frames"])
    seconds["report"] = time.perf_counter() - t0  # the outputs below are written with the final timings
    write_outputs(result, out)
    return result


def _ranges(indices: list[int]) -> str:
    """[0, 1, 2, 5, 7, 8] -> '0-2,5,7-8' (sbatch --array's syntax)."""
    parts, start = [], None
    for k, i in enumerate(indices):
        if start is None:
            start = i
        if k + 1 == len(indices) or indices[k + 1] != i + 1:
            parts.append(str(start) if start == i else f"{start}-{i}")
            start = None
    return ",".join(parts)


def _run_encoder(cfg, spec, seeds, demos, loaded, pools, cache, eval_seeds, out, seconds, identities, rows, computed,
                 progress, resume, resumed, todo):
    """One encoder on every task: cached demo features, then BC + evaluation of every camera x seed,
    a chunk of seeds at a time; each finished chunk is written to <out>/units/ (kept by `resume`)."""
    import torch

    chunks = seed_chunks(seeds, cfg.seed_chunk)
    t0 = time.perf_counter()
    enc = (loaded or {}).get(spec.label)
    identity = None
    if enc is None and resume:  # every unit this call reads already kept: its rows need no model
        identity = encoder_identity(spec, device=cfg.device, dtype=cfg.dtype or None)
        if not _all_kept(cfg, spec, identity, chunks, demos, out, todo):
            identity = None
    if enc is None and identity is None:
        enc = FeatureEncoder(spec, device=cfg.device, dtype=cfg.dtype or None)
    seconds["load"] += time.perf_counter() - t0
    identities.append({"name": spec.label, **(identity if enc is None else enc.identity())})
    comp = cfg.compression_dim or (enc.compression_dim if enc is not None else 0) or 2048
    cams = cfg.cameras if spec.kind not in ("state", "blind") else (None,)  # FeatureEncoder.is_image
    for task in cfg.tasks:
        pending, done = [], {}  # done: chunk -> its rows, joined in seed order at the end
        for chunk in chunks:
            i = todo["index"][(spec.label, task, chunk)]
            if todo["only"] is not None and i not in todo["only"]:
                continue  # another call's unit
            key = unit_key(cfg, identities[-1], task, chunk, demos)
            path = _unit_path(out, spec.label, task, key)
            kept = _read_unit(path, key) if resume else None
            if kept is None and todo["missing"] is not None:
                todo["missing"].append(i)
                continue
            if kept is None:
                pending.append((chunk, path, key))
                continue
            done[chunk] = [RunRow(**r) for r in kept["rows"]]
            resumed["units"] += 1
            resumed["kept"][path.name] = kept["seconds"]
            if progress:
                print(f"  {spec.label} {task} seeds {list(chunk)}: kept from {path}", flush=True)
        if pending:
            computed = _run_chunks(cfg, enc, spec, task, seeds, chunks, pending, demos, cams, comp, pools, cache,
                                   eval_seeds, out, seconds, computed, done, progress, todo)
        rows += [r for chunk in chunks for r in done.get(chunk, [])]  # all chunks, unless `only` or missing
    if enc is not None and enc.scr is not None:
        enc.scr.to("cpu")
        del enc
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    return rows, computed


def _all_kept(cfg, spec, identity, chunks, demos, out, todo) -> bool:
    """Whether every unit of `spec` this call reads (`todo["only"]` or all) is kept under `identity`."""
    ident = {"name": spec.label, **identity}
    for task in cfg.tasks:
        for chunk in chunks:
            if todo["only"] is not None and todo["index"][(spec.label, task, chunk)] not in todo["only"]:
                continue
            key = unit_key(cfg, ident, task, chunk, demos)
            if _read_unit(_unit_path(out, spec.label, task, key), key) is None:
                return False
    return True


def _run_chunks(cfg, enc, spec, task, seeds, chunks, pending, demos, cams, comp, pools, cache, eval_seeds, out,
                seconds, computed, done, progress, todo) -> int:
    """Cached demo features of `task`, then BC + evaluation of each pending chunk, each written as a unit."""
    from .envs.suites import get_suite

    suite = get_suite(cfg.suite)
    datas = {}
    for cam in cams:
        t0 = time.perf_counter()
        datas[cam] = demo_features(enc, demos, task, cam, cache, batch=cfg.encode_batch,
                                   limit=cfg.demos_per_task)
        seconds["features"] += time.perf_counter() - t0
        computed += datas[cam].computed
    # one lockstep evaluation for every camera x seed policy: the encoder's batches span them all;
    # the envs step (and, for image kinds, render) in worker processes: the physics of the
    # state and blind references is worth spreading too (3.4 ms a step, 20 envs a lockstep step)
    n_envs = min(cfg.parallel_envs, cfg.eval_episodes * len(cams) * len(chunks[0]))
    workers = cfg.env_workers
    pool_key = (task, n_envs, workers)
    if pool_key not in pools:
        t0 = time.perf_counter()
        options = {"scene_shift": cfg.scene_shift} if cfg.scene_shift else {}
        pools[pool_key] = EnvPool(cfg.suite, task, n_envs, cfg.image_size, cfg.horizon, workers, options)
        seconds["envs"] += time.perf_counter() - t0
    for chunk, path, key in pending:
        before, frames = (seconds["train"], seconds["eval"]), pools[pool_key].frames
        new = _train_jobs(cfg, enc, spec, task, datas, pools[pool_key], comp, eval_seeds, out, seconds, progress,
                          chunk, video_seed=seeds[0], stop_at_success=not suite.success_at_end)
        done[chunk] = new
        frames = pools[pool_key].frames - frames
        todo["frames"] += frames
        write_json_atomic(path, {"key": key, "encoder": spec.label, "task": task, "seeds": list(chunk),
                                 "rows": [asdict(r) for r in new], "eval_frames": frames,
                                 "seconds": {"train": seconds["train"] - before[0],
                                             "eval": seconds["eval"] - before[1]}})
    return computed


def _train_jobs(cfg, enc, spec, task, datas, envs, comp, eval_seeds, out, seconds, progress, seeds, video_seed,
                stop_at_success=True) -> list[RunRow]:
    from .bc import rollout_many, train_bc_many

    jobs = [(cam, seed) for cam in datas for seed in seeds]
    videos = [cfg.video_episodes if (seed == video_seed and cam is not None) else 0 for cam, seed in jobs]

    def evaluate(policies):
        return rollout_many(list(zip(policies, [cam for cam, _ in jobs], strict=True)), enc, envs, eval_seeds,
                            video_episodes=videos, encode_batch=cfg.encode_batch, stop_at_success=stop_at_success)

    results = train_bc_many([(datas[cam], seed) for cam, seed in jobs], cfg.epochs, cfg.batch_size, cfg.learning_rate,
                            cfg.hidden, comp, evaluate=evaluate, eval_every=cfg.eval_every, device=cfg.device,
                            hidden_layers=cfg.hidden_layers, activation=cfg.activation, history=cfg.history,
                            lr_schedule=cfg.lr_schedule, head_norm=cfg.head_norm, threads=cfg.bc_threads)
    rows = []
    for (cam, seed), res in zip(jobs, results, strict=True):
        seconds["train"] += res.seconds_train
        seconds["eval"] += res.seconds_eval
        camera = cam or ("state" if spec.kind == "state" else "none")
        rows.append(RunRow(spec.label, task, camera, seed, res.best_success, res.best_epoch, res.history))
        for k, frames in enumerate(res.best_frames):
            if frames:
                write_mp4(out / "videos" / f"{spec.label}_{task}_{cam}_seed{seed}_ep{k}.mp4", frames)
        if progress:
            print(f"  {spec.label} {task} {camera} seed {seed}: best success {res.best_success:.2f} "
                  f"(epoch {res.best_epoch})", flush=True)
    return rows
