"""`run_probe(encoders, cfg) -> ProbeResult`: demos -> cached features -> BC x seeds -> evaluation -> outputs.

Stages and their cost (each timed into results.json `seconds`):
    demos     scripted episodes, rendered once (reused from `demos_dir` when it already holds them)
    features  every demo frame x camera through the frozen encoder, once (the cache)
    train     BC epochs on cached features (cheap)
    eval      closed-loop rollouts: rendering + an encoder forward per step (the expensive part)

Each (encoder, task, chunk of `seed_chunk` seeds) is a unit: its rows go to <out>/units/ as soon as it
finishes, keyed by everything that shapes them (the protocol, the encoder's weights, the demos, the
seeds), so `resume=True` keeps finished units and computes only the rest.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
from dataclasses import asdict
from pathlib import Path

from ..fs import write_json_atomic
from .config import ProbeConfig
from .envs.demos import EVAL_SEED_BASE, DemoConfig, DemoSet, read_summary, write_demos
from .envs.pool import EnvPool
from .features import MODEL_FREE, EncoderSpec, FeatureEncoder, demo_features
from .report import ProbeResult, RunRow, write_mp4, write_outputs

log = logging.getLogger(__name__)

UNITS_DIR = "units"
# settings that do not change a unit's rows: where things live and how many processes run it
_NOT_SHAPING = ("seeds", "seed_chunk", "out", "demos_dir", "cache_dir", "cpu_threads", "bc_threads", "env_workers")


def ensure_demos(cfg: ProbeConfig, progress: bool = True) -> DemoSet:
    """The demos `cfg` needs, generating (or finishing) them when the folder falls short."""
    doc = read_summary(cfg.demos_dir, missing_ok=True)
    if doc is not None and doc.get("suite", "franka-kitchen") != cfg.suite:
        raise ValueError(f"{cfg.demos_dir}: holds {doc.get('suite', 'franka-kitchen')} demos, the probe runs "
                         f"{cfg.suite}; point demos_dir elsewhere")
    enough = doc is not None and all(doc["tasks"].get(t, {}).get("episodes", 0) >= cfg.demos_per_task for t in cfg.tasks)
    same = doc is not None and doc["config"]["image_size"] == cfg.image_size \
        and doc["config"].get("scene_shift", 0.0) == cfg.scene_shift
    if enough and same and set(cfg.cameras) <= set(doc["config"]["cameras"]):
        return DemoSet(cfg.demos_dir)
    cams = tuple(doc["config"]["cameras"]) if doc else cfg.cameras
    if not set(cfg.cameras) <= set(cams):
        raise ValueError(f"{cfg.demos_dir}: demos have cameras {list(cams)}, the probe needs {list(cfg.cameras)}; "
                         f"point demos_dir elsewhere")
    write_demos(cfg.demos_dir, DemoConfig(suite=cfg.suite, tasks=cfg.tasks, cameras=cams, per_task=cfg.demos_per_task,
                                          image_size=cfg.image_size, scene_shift=cfg.scene_shift), progress=progress)
    return DemoSet(cfg.demos_dir)


def _as_specs(encoders) -> list[EncoderSpec]:
    if isinstance(encoders, (str, Path)):
        return [EncoderSpec(kind="scr", path=str(encoders))]
    if isinstance(encoders, EncoderSpec):
        return [encoders]
    return list(encoders)


def run_probe(encoders, cfg: ProbeConfig | None = None, progress: bool = True,
              loaded: dict[str, FeatureEncoder] | None = None, resume: bool = False,
              seeds: dict[str, tuple[int, ...]] | None = None) -> ProbeResult:
    """Run the probe for one or more encoders (a folder / hub id, an EncoderSpec, or a list).

    `loaded` may map a spec label to an already built FeatureEncoder (tests count its calls).
    `resume`: keep the units (encoder x task x seed chunk) a previous run with the same settings
    finished under cfg.out. `seeds` may give an encoder (by label) other seeds than cfg.seeds, e.g.
    references that need less power than the arms compared.
    Writes results.json/.csv/.png/.md, units/ and videos/ under cfg.out.
    """
    import torch

    cfg = (cfg or ProbeConfig()).resolve()  # the config names its suite
    threads = torch.get_num_threads()
    if cfg.cpu_threads:
        torch.set_num_threads(cfg.cpu_threads)
    try:
        return _run(encoders, cfg, progress, loaded, resume, seeds or {})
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


def _run(encoders, cfg: ProbeConfig, progress: bool, loaded, resume: bool, seeds_by_label: dict) -> ProbeResult:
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
    try:
        for spec in specs:
            seeds = tuple(seeds_by_label.get(spec.label, cfg.seeds))
            rows, computed = _run_encoder(cfg, spec, seeds, demos, loaded, pools, cache, eval_seeds, out, seconds,
                                          identities, rows, computed, progress, resume, resumed)
    finally:
        for pool in pools.values():
            pool.close()
    t0 = time.perf_counter()
    result = ProbeResult(config=cfg.to_dict(), encoders=identities, rows=rows, expert=expert, seconds=seconds,
                         features_computed=computed, out=str(out), resumed=resumed if resumed["units"] else {})
    seconds["report"] = time.perf_counter() - t0  # the outputs below are written with the final timings
    write_outputs(result, out)
    return result


def _run_encoder(cfg, spec, seeds, demos, loaded, pools, cache, eval_seeds, out, seconds, identities, rows, computed,
                 progress, resume, resumed):
    """One encoder on every task: cached demo features, then BC + evaluation of every camera x seed,
    a chunk of seeds at a time; each finished chunk is written to <out>/units/ (kept by `resume`)."""
    import torch

    t0 = time.perf_counter()
    enc = (loaded or {}).get(spec.label) or FeatureEncoder(spec, device=cfg.device, dtype=cfg.dtype or None)
    seconds["load"] += time.perf_counter() - t0
    identities.append({"name": spec.label, **enc.identity()})
    comp = cfg.compression_dim or enc.compression_dim or 2048
    cams = cfg.cameras if enc.is_image else (None,)
    chunks = seed_chunks(seeds, cfg.seed_chunk)
    for task in cfg.tasks:
        pending, done = [], {}  # done: chunk -> its rows, joined in seed order at the end
        for chunk in chunks:
            key = unit_key(cfg, identities[-1], task, chunk, demos)
            path = _unit_path(out, spec.label, task, key)
            kept = _read_unit(path, key) if resume else None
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
                                   eval_seeds, out, seconds, computed, done, progress)
        rows += [r for chunk in chunks for r in done[chunk]]
    if enc.scr is not None:
        enc.scr.to("cpu")
        del enc
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
    return rows, computed


def _run_chunks(cfg, enc, spec, task, seeds, chunks, pending, demos, cams, comp, pools, cache, eval_seeds, out,
                seconds, computed, done, progress) -> int:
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
        before = seconds["train"], seconds["eval"]
        new = _train_jobs(cfg, enc, spec, task, datas, pools[pool_key], comp, eval_seeds, out, seconds, progress,
                          chunk, video_seed=seeds[0], stop_at_success=not suite.success_at_end)
        done[chunk] = new
        write_json_atomic(path, {"key": key, "encoder": spec.label, "task": task, "seeds": list(chunk),
                                 "rows": [asdict(r) for r in new],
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
