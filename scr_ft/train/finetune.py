"""The SCR-FT fine-tuning loop: SD's own denoising loss, only the U-Net trains.

    trainer = Trainer(cfg); trainer.setup(); trainer.train(); trainer.cleanup()

One process per device (see launch.py). Everything random is a pure function of
(seed, rank, step, micro-batch): the noise, timesteps and VAE posterior samples come from a
generator seeded per micro-batch, and the data order from data.py. So a resumed run repeats the
uninterrupted one bit for bit, and no RNG stream has to be replayed.
"""

from __future__ import annotations

import logging
import math
import random
import time
from contextlib import nullcontext
from datetime import timedelta
from pathlib import Path
from typing import Any

import torch

from ..fs import write_json_atomic
from ..types import PAPER_IMAGE_SIZE
from .cache import LatentCacheRows, build_cache, default_cache_dir, finalize_cache, read_cache_info
from .checkpoint import Checkpointer, resolve_resume
from .components import frozen_fingerprint, load_frozen, load_noise_scheduler, load_unet
from .config import BatchPlan, TrainConfig, plan_batch, resolve_pretrained
from .data import TrainStream, make_loader
from .distributed import check_process_group, resolve_precision
from .ema import EMA
from .errors import TrainingDiverged, TrainingOutOfMemory
from .heldout import HeldOutLoss, split_validation
from .hooks import CheckpointHook
from .memory import GIB, sd15_memory_model
from .metrics import MetricsLog, plot_loss
from .objective import denoising_loss, lr_lambda, step_generator
from .rows import (
    ImageTransform,
    KeptRows,
    ManifestImageRows,
    cached_transform,
    lru_size,
    open_training_manifest,
    rows_without_duplicates,
    shard_sizes,
    training_resolution,
)
from .run_layout import RUN_FILE, TENSORBOARD_DIR, log_file, unet_dir

log = logging.getLogger("scr_ft.train")
BACKOFF_STEPS = 3  # optimizer steps of each start in which an out-of-memory error backs off


class Trainer:
    def __init__(self, cfg: TrainConfig, on_checkpoint: list[CheckpointHook] | None = None):
        cfg.validate()
        if cfg.probe_every and not on_checkpoint:
            raise ValueError("probe_every is set but no checkpoint hook runs the probe: pass "
                             "on_checkpoint=scr_ft.commands.train.train_hooks(cfg) (`scr-ft train` does)")
        self.on_checkpoint = list(on_checkpoint or [])
        cfg.pretrained = resolve_pretrained(cfg.pretrained)  # run.json must name it from any folder
        self.cfg = cfg
        self.run_dir = Path(cfg.output_dir)

    # ------------------------------------------------------------------------------------------
    def setup(self) -> None:
        cfg = self.cfg
        # 1. processes: fail on a launch trap before loading anything big
        self.acc = self._setup_accelerator()
        self.rank, self.world = self.acc.process_index, self.acc.num_processes
        self.device = self.acc.device
        self._setup_logging()
        # 2. data: a bad --data path, an empty manifest or a wrong schema fail here, cheaply
        self.manifest = open_training_manifest(cfg.data)
        if cfg.resolution is None:  # run_train resolves it; a Trainer made directly gets the same rule
            cfg.resolution = training_resolution(self.manifest)
        plan_batch(cfg, self.world, on_gpu=self.device.type == "cuda")  # a batch that does not split fails here
        self.weight_dtype = {"bf16": torch.bfloat16, "fp16": torch.float16}.get(self.acc.mixed_precision,
                                                                                 torch.float32)
        # 3. what we resume from (a full path is kept as given: never reduced to its basename), once
        # what a kill during the last save or prune left is undone
        self.checkpointer = Checkpointer(self.run_dir, self.acc, cfg.checkpoints_total_limit)
        self.checkpointer.clean_partial()
        self.acc.wait_for_everyone()
        self.resume_path = self._resolve_resume()
        self.resume_state = Checkpointer.read_state(self.resume_path) if self.resume_path else None
        if cfg.resume and self.resume_path is None:
            log.warning("--resume latest: no checkpoint in %s yet, starting from step 0", self.run_dir)
        # 4. models: the trainable U-Net, the frozen parts (or the cache that replaces them)
        self.noise_scheduler = load_noise_scheduler(cfg.pretrained)
        self.unet = self._setup_unet()
        self.plan, self.memory = self._plan_micro_batch()
        self.back_offs: list[dict[str, Any]] = []
        self.frozen, self.cache_info = self._setup_frozen_or_cache()
        # 5. data loader, starting exactly after the last consumed sample
        self.start_step = int(self.resume_state["step"]) if self.resume_state else 0
        self.loader = self._setup_loader()
        # 6. optimizer, LR schedule, EMA; then their saved state; then DDP wrapping
        self.optimizer = self._setup_optimizer()
        self.lr_scheduler = torch.optim.lr_scheduler.LambdaLR(self.optimizer, lr_lambda(cfg))
        self.ema = EMA(self.unet, cfg.ema_decay) if cfg.ema else None
        if self.resume_path:
            self.checkpointer.load(self.resume_path, self.optimizer, self.lr_scheduler, self.ema, cfg.seed)
            self._warn_config_changes()
        self.unet, self.optimizer = self.acc.prepare(self.unet, self.optimizer)
        self._prepare_heldout()
        # 7. logging: run.json, metrics.jsonl, TensorBoard
        self._setup_tracking()
        # 8. what the checkpoint hooks need (e.g. the probe proxy's demos), made once by rank 0
        if self.on_checkpoint:
            if self.acc.is_main_process:
                for hook in self.on_checkpoint:
                    hook.prepare()
            self.acc.wait_for_everyone()

    def _resolve_resume(self) -> Path | None:
        """resolve_resume on the main process only (it hashes the checkpoint: once, not once per
        rank); the other ranks take its answer, so all resume from one checkpoint or all stop."""
        from accelerate.utils import broadcast_object_list

        from .errors import CheckpointError

        answer: list[Any] = [None]
        error: Exception | None = None
        if self.acc.is_main_process:
            try:
                path = resolve_resume(self.run_dir, self.cfg.resume)
                answer = [("ok", str(path) if path else None)]
            except (OSError, ValueError, CheckpointError) as e:  # the other ranks learn of it too: none waits
                error, answer = e, [("error", str(e))]
        if self.world > 1:
            broadcast_object_list(answer)
        if error is not None:
            raise error
        kind, value = answer[0]
        if kind == "error":
            raise CheckpointError(value)
        return Path(value) if value else None

    def _setup_accelerator(self):
        from accelerate import Accelerator, InitProcessGroupKwargs
        from accelerate.utils import ProjectConfiguration

        cfg = self.cfg
        acc = Accelerator(
            mixed_precision=resolve_precision(cfg),
            cpu=cfg.cpu,
            log_with=cfg.trackers() or None,
            project_config=ProjectConfiguration(project_dir=cfg.output_dir,
                                                logging_dir=str(Path(cfg.output_dir) / TENSORBOARD_DIR)),
            # caching or a slow shared filesystem can keep ranks apart for long: don't time out
            kwargs_handlers=[InitProcessGroupKwargs(timeout=timedelta(hours=2))],
        )
        check_process_group(cfg, acc.num_processes, acc.device.type)
        return acc

    def _setup_logging(self) -> None:
        log_path = self.run_dir / log_file(self.rank)
        log_path.parent.mkdir(parents=True, exist_ok=True)
        handler = logging.FileHandler(log_path)
        handler.setFormatter(logging.Formatter("%(asctime)s %(levelname)s %(name)s: %(message)s"))
        root = logging.getLogger("scr_ft")
        root.addHandler(handler)
        root.setLevel(logging.INFO)
        if self.rank != 0:  # one voice on the console; every rank still logs to its own file
            for h in logging.getLogger().handlers:
                h.setLevel(logging.WARNING)
        self._log_handler = handler
        random.seed(self.cfg.seed + self.rank)
        torch.manual_seed(self.cfg.seed + self.rank)  # only for anything outside our own generators

    def _setup_unet(self):
        cfg = self.cfg
        unet = load_unet(cfg.pretrained, cfg.attention)
        if self.resume_path:
            Checkpointer.load_unet_weights(self.resume_path, unet)
        if cfg.gradient_checkpointing:
            unet.enable_gradient_checkpointing()
        unet.train()
        return unet.to(self.device)

    def _plan_micro_batch(self) -> tuple[BatchPlan, dict[str, Any] | None]:
        """The batch plan; on CUDA without micro_batch_size, its micro-batch is the largest the memory
        model fits in the free memory of the smallest card of the run (the U-Net already on it)."""
        cfg = self.cfg
        if self.device.type != "cuda" or cfg.micro_batch_size is not None:
            return plan_batch(cfg, self.world, on_gpu=self.device.type == "cuda"), None
        free, total = torch.cuda.mem_get_info(self.device)
        params = sum(p.numel() for p in self.unet.parameters())
        model = sd15_memory_model(self.acc.mixed_precision, cfg.gradient_checkpointing,
                                  cfg.resolution or PAPER_IMAGE_SIZE,  # unset before setup resolves it
                                  params, cfg.ema)
        # the U-Net's fp32 weights are on the card already: free memory no longer holds them
        fits = model.largest_micro(free + 4 * params)
        if self.world > 1:
            from accelerate.utils import gather_object

            fits = min(gather_object([fits]))
        plan = plan_batch(cfg, self.world, on_gpu=True, fits=fits)
        memory = {"free_gib": round(free / GIB, 2), "total_gib": round(total / GIB, 2), "model_fits": fits,
                  "model_estimate_gib": round(model.bytes_at(plan.micro_batch) / GIB, 2)}
        log.info("micro-batch %d by the memory model (%s)", plan.micro_batch, memory)
        return plan, memory

    def _setup_frozen_or_cache(self):
        cfg = self.cfg
        if not cfg.cache_latents:
            frozen = load_frozen(cfg.pretrained, self.device).cast(self.weight_dtype)
            self.empty_text = self._empty_prompt(frozen)
            return frozen, None
        # the frozen models are loaded even for an existing cache: their fingerprint must match it
        frozen = load_frozen(cfg.pretrained, self.device)
        self.empty_text = self._empty_prompt(frozen)
        fingerprint = frozen_fingerprint(frozen, cfg.resolution)
        cache_dir = Path(cfg.cache_dir) if cfg.cache_dir else default_cache_dir(self.manifest.root, fingerprint)
        if not (cache_dir / "cache.json").is_file():
            # every rank encodes its own shards: no rank-0-only work while others wait
            frozen.cast(self.weight_dtype)
            build_cache(self.manifest, frozen, fingerprint, cache_dir, cfg.resolution, self.device,
                        self.rank, self.world, batch=max(self.plan.micro_batch, 8))
            self.acc.wait_for_everyone()
            if self.acc.is_main_process:
                finalize_cache(self.manifest, cache_dir, fingerprint, cfg.resolution,
                               float(frozen.vae.config.scaling_factor), cfg.pretrained)
            self.acc.wait_for_everyone()
        del frozen
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        self.cache_dir = cache_dir
        return None, read_cache_info(cache_dir, self.manifest, cfg.resolution, fingerprint)

    def _empty_prompt(self, frozen) -> torch.Tensor | None:
        """[1, 77, D] text states of "" for caption dropout (None when dropout is off)."""
        if not self.cfg.proportion_empty_prompts:
            return None
        tok = frozen.tokenizer("", padding="max_length", max_length=frozen.tokenizer.model_max_length,
                               truncation=True, return_tensors="pt")
        with torch.no_grad():
            return frozen.text_encoder(tok.input_ids.to(self.device))[0].to(self.weight_dtype)

    def _setup_loader(self):
        cfg, plan = self.cfg, self.plan
        per_rank = plan.micro_batch * plan.grad_accum
        start_sample = self.start_step * per_rank
        self._report_resume_split(start_sample)
        if self.cache_info is not None:
            sizes = self.cache_info["shard_sizes"]
            source = LatentCacheRows(self.cache_dir, sizes, lru_size(sizes, cfg.shuffle_buffer))
            transform = cached_transform
        else:
            source = ManifestImageRows(self.manifest, lru_size(shard_sizes(self.manifest), cfg.shuffle_buffer))
            transform = ImageTransform(self.frozen.tokenizer, cfg.resolution)
        kept = rows_without_duplicates(self.manifest) if cfg.skip_duplicates else None
        if kept is not None:
            left_out = sum(source.shard_sizes) - sum(len(k) for k in kept)
            log.info("leaving out %d rows marked duplicate_of (--no-skip-duplicates keeps them)", left_out)
        self.heldout = None
        if cfg.validation_rows:
            try:
                kept, held = split_validation(source.shard_sizes, kept, cfg.validation_rows)
            except ValueError as e:
                from ..errors import ConfigError

                raise ConfigError("train config", [f"{e} (--data {cfg.data})"]) from e
            rows = [transform(row) for shard, r in held for row in source.fetch(shard, [r])]
            self.heldout = HeldOutLoss(rows, plan.micro_batch)
            log.info("holding out %d rows for the held-out loss", len(held))
        if kept is not None:
            source = KeptRows(source, kept)
        stream = TrainStream(source, transform, plan.micro_batch, cfg.seed, self.rank, self.world,
                             start_sample=start_sample, shuffle_buffer=cfg.shuffle_buffer)
        self.rows_per_rank = stream.order.length
        self.load_micro = plan.micro_batch  # rows per loaded batch; a back-off splits them
        self.train_rows = sum(source.shard_sizes)  # the manifest's rows less those left out
        return make_loader(stream, cfg.num_workers, pin_memory=self.device.type == "cuda")

    def _report_resume_split(self, start_sample: int) -> None:
        """Say how a checkpoint from another process count or micro-batch continues here.

        The step, and so the global sample position (step x global batch), carries over; each
        rank's data position and the accumulation are recomputed from this run's batch plan.
        """
        saved, plan = self.resume_state or {}, self.plan
        if not saved:
            return
        old = (saved.get("world_size"), saved.get("micro_batch"), saved.get("grad_accum"))
        if old == (plan.world_size, plan.micro_batch, plan.grad_accum):
            return
        log.warning(
            "resume from %s at step %d: world size %s -> %d, micro-batch %s -> %d, gradient accumulation "
            "%s -> %d, global batch %s -> %d; each rank starts at its sample %d (step x %d per rank). "
            "Noise and data order are those of a %d-rank run from here, not of the uninterrupted run: the "
            "rest of the current epoch is re-split over the new ranks, so rows already seen in it can come "
            "again and others wait for the next epoch; every later epoch holds each row once.",
            self.resume_path, self.start_step, old[0], plan.world_size, old[1], plan.micro_batch, old[2],
            plan.grad_accum, saved.get("global_batch"), plan.global_batch, start_sample,
            plan.micro_batch * plan.grad_accum, plan.world_size,
        )

    def _setup_optimizer(self):
        cfg = self.cfg
        params = [p for p in self.unet.parameters() if p.requires_grad]
        return torch.optim.AdamW(
            params, lr=cfg.learning_rate, betas=(cfg.adam_beta1, cfg.adam_beta2),
            weight_decay=cfg.weight_decay, eps=cfg.adam_epsilon,
            # fused kernels on CUDA; on CPU, foreach batches the ~700 small per-tensor updates
            fused=self.device.type == "cuda", foreach=self.device.type != "cuda",
        )

    def _warn_config_changes(self) -> None:
        saved = self.resume_state.get("config", {})
        now = self.cfg.to_dict()
        # fields whose change makes the continuation differ from an uninterrupted run
        exact = ("data", "pretrained", "batch_size", "learning_rate", "lr_scheduler", "lr_warmup_steps",
                 "resolution", "seed", "snr_gamma", "noise_offset", "max_grad_norm", "ema", "ema_decay",
                 "proportion_empty_prompts", "validation_rows")
        for key in exact:
            if key in saved and saved[key] != now[key]:
                log.warning("resume: %s changed from %r to %r; training continues with the new value",
                            key, saved[key], now[key])

    def _setup_tracking(self) -> None:
        cfg, plan = self.cfg, self.plan
        epoch_steps = self.train_rows / plan.global_batch
        self.derived = {
            "world_size": plan.world_size, "micro_batch": plan.micro_batch, "grad_accum": plan.grad_accum,
            "global_batch": plan.global_batch, "micro_batch_reason": plan.reason, "memory": self.memory,
            "back_offs": self.back_offs, "mixed_precision": self.acc.mixed_precision,
            "rows": self.train_rows, "rows_per_rank": self.rows_per_rank,
            "steps_per_epoch": round(epoch_steps, 3), "epochs": round(cfg.max_steps / epoch_steps, 3),
            "cached_latents": self.cache_info is not None,
            "resumed_from": None if not self.resume_state else {
                "checkpoint": str(self.resume_path), "step": self.start_step,
                "world_size": self.resume_state.get("world_size"), "micro_batch": self.resume_state.get("micro_batch"),
                "grad_accum": self.resume_state.get("grad_accum")},
            "trainable_params": sum(p.numel() for p in self.unet.parameters() if p.requires_grad),
            "validation_rows": self.cfg.validation_rows,
            "content_free_floor": self.heldout.floor if self.heldout is not None else None,
        }
        if self.acc.is_main_process:
            self.run_dir.mkdir(parents=True, exist_ok=True)
            self._write_run_file()
            self.metrics = MetricsLog(self.run_dir, self.start_step)
            log.info("run %s: %s", self.run_dir, self.derived)
        if cfg.trackers():
            flat = {k: (v if isinstance(v, (int, float, str, bool)) else str(v)) for k, v in cfg.to_dict().items()}
            # wandb writes under the run folder (RUN/wandb/), named after it, like tensorboard's RUN/tensorboard
            self.acc.init_trackers("scr_ft", config=flat, init_kwargs={
                "wandb": {"dir": str(self.run_dir), "name": self.run_dir.name}})

    def _write_run_file(self) -> None:
        write_json_atomic(self.run_dir / RUN_FILE, {"config": self.cfg.to_dict(), "derived": self.derived})

    # ------------------------------------------------------------------------------------------
    def _prepare_heldout(self) -> None:
        if self.heldout is None or not self.acc.is_main_process:
            return
        with self.acc.autocast():
            self.heldout.prepare(lambda b, g: self._latents_and_text(b, g, drop_captions=False),
                                 self.noise_scheduler, self.device)
        log.info("content-free floor of the held-out latents: %.5f", self.heldout.floor)

    def _log_heldout(self, step: int) -> None:
        """heldout_loss (and the floor it is read against) at `step`, main process only."""
        if self.heldout is None:
            return
        if self.acc.is_main_process:
            with self.acc.autocast():
                value = self.heldout.loss(self.acc.unwrap_model(self.unet), self.noise_scheduler)
            record = {"heldout_loss": value, "content_free_floor": self.heldout.floor}
            self.metrics.write({"step": step, **record})
            self.acc.log(record, step=step)
        self.acc.wait_for_everyone()

    def _latents_and_text(self, batch: dict[str, torch.Tensor], gen: torch.Generator, drop_captions: bool = True):
        dev = self.device
        if self.cache_info is not None:
            mean, std = batch["mean"].to(dev).float(), batch["std"].to(dev).float()
            text = batch["text"].to(dev, dtype=self.weight_dtype)
            scale = self.cache_info["scaling_factor"]
        else:
            with torch.no_grad():
                dist = self.frozen.vae.encode(batch["pixels"].to(dev, dtype=self.weight_dtype)).latent_dist
                mean, std = dist.mean.float(), dist.std.float()
                text = self.frozen.text_encoder(batch["input_ids"].to(dev))[0]
            scale = self.frozen.vae.config.scaling_factor
        if drop_captions and self.empty_text is not None:  # caption dropout: the prompt the encoder extracts with
            drop = torch.rand(text.shape[0], generator=gen, device=dev) < self.cfg.proportion_empty_prompts
            text = torch.where(drop[:, None, None], self.empty_text.to(text.dtype), text)
        # a fresh posterior sample each step, identical whether the posterior came from the cache or not
        eps = torch.randn(mean.shape, generator=gen, device=dev)
        return (mean + std * eps) * scale, text

    def train(self) -> dict[str, Any]:
        from tqdm.auto import tqdm

        cfg, acc, plan = self.cfg, self.acc, self.plan
        data = iter(self.loader)
        params = [p for p in self.unet.parameters() if p.requires_grad]
        bar = tqdm(total=cfg.max_steps, initial=self.start_step, disable=not acc.is_main_process,
                   desc="train", unit="step")
        t_last, step_last = time.perf_counter(), self.start_step
        loss_value = float("nan")
        every = cfg.validation_every or cfg.checkpoint_every
        if self.start_step == 0:
            self._log_heldout(0)  # the untrained model's: where the curve starts
        for step in range(self.start_step, cfg.max_steps):
            loaded = [next(data) for _ in range(plan.micro_batch * plan.grad_accum // self.load_micro)]
            while True:
                # in the first steps an out-of-memory error halves the micro-batch and the step is redone
                probing = step < self.start_step + BACKOFF_STEPS
                loss_sum, oom = self._accumulate(step, loaded, probing)
                if probing and self.world > 1:  # every rank backs off together, or none does
                    oom_any = acc.reduce(torch.tensor(float(oom is not None), device=self.device), reduction="sum")
                    oom = oom or ("out of memory on another rank" if float(oom_any) > 0 else None)
                if oom is None:
                    break
                self._back_off(step, oom)
            plan = self.plan
            loss_value = acc.reduce(loss_sum / plan.grad_accum, reduction="mean").item()
            if not math.isfinite(loss_value):
                self.optimizer.zero_grad(set_to_none=True)
                raise TrainingDiverged(self._diverged_message(step + 1, loss_value))
            if cfg.max_grad_norm > 0:
                grad_norm = float(acc.clip_grad_norm_(params, cfg.max_grad_norm))  # norm before clipping
            else:
                grad_norm = float(torch.linalg.vector_norm(
                    torch.stack([p.grad.detach().float().norm() for p in params if p.grad is not None])))
            lr = self.lr_scheduler.get_last_lr()[0]
            self.optimizer.step()
            self.lr_scheduler.step()
            self.optimizer.zero_grad(set_to_none=True)
            if self.ema is not None:
                self.ema.update(acc.unwrap_model(self.unet))
            done = step + 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss_value:.4f}")
            if done % cfg.log_every == 0 or done == cfg.max_steps:
                now = time.perf_counter()
                ips = (done - step_last) * plan.global_batch / max(now - t_last, 1e-9)
                t_last, step_last = now, done
                record = {"step": done, "loss": loss_value, "lr": lr, "grad_norm": grad_norm,
                          "images_per_s": round(ips, 2),
                          "epoch": round(done * plan.global_batch / self.train_rows, 4)}
                if acc.is_main_process:
                    self.metrics.write(record)
                acc.log({k: v for k, v in record.items() if k != "step"}, step=done)
            if done % every == 0 or done == cfg.max_steps:
                self._log_heldout(done)
            if done % cfg.checkpoint_every == 0 or done == cfg.max_steps:
                self.save_checkpoint(done)
        bar.close()
        if acc.is_main_process:
            plot_loss(self.run_dir)
        return {"step": cfg.max_steps, "loss": loss_value}

    def _accumulate(self, step: int, loaded: list[dict[str, torch.Tensor]], probing: bool):
        """Forward and backward over one step's micro-batches, gradients summed in .grad.

        Returns (loss sum, None), or, when `probing`, (None, the error's first line) on a CUDA
        out-of-memory error. A probing step syncs gradients itself after every micro-batch has
        run, so that no rank waits in DDP's all-reduce for a rank that ran out of memory.
        """
        cfg, acc, plan = self.cfg, self.acc, self.plan
        chunks = [{k: v[i : i + plan.micro_batch] for k, v in batch.items()}
                  for batch in loaded for i in range(0, self.load_micro, plan.micro_batch)]
        loss_sum = torch.zeros((), device=self.device)
        error = None
        for micro, batch in enumerate(chunks):
            gen = step_generator(cfg.seed, self.rank, step, micro, self.device)
            sync = micro == len(chunks) - 1 and not probing
            try:
                # gradients are all-reduced only on the last micro-batch of the step
                with nullcontext() if sync else acc.no_sync(self.unet):
                    with acc.autocast():
                        latents, text = self._latents_and_text(batch, gen)
                        loss = denoising_loss(self.unet, self.noise_scheduler, latents, text, gen,
                                              cfg.snr_gamma, cfg.noise_offset)
                    acc.backward(loss / plan.grad_accum)
            except torch.cuda.OutOfMemoryError as e:
                if not probing:
                    raise
                error = f"{type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
                break  # the frames of the failed step are let go when this returns
            loss_sum += loss.detach()
        if error is None and probing and self.world > 1:
            import torch.distributed as dist

            for p in self.unet.parameters():  # what DDP's reducer does: divide, then sum over ranks
                if p.grad is not None:
                    p.grad.div_(self.world)
                    dist.all_reduce(p.grad)
        return (None, error) if error is not None else (loss_sum, None)

    def _back_off(self, step: int, error: str) -> None:
        """Halve the micro-batch (double the accumulation) after an out-of-memory error, and say so."""
        self.optimizer.zero_grad(set_to_none=True)
        if torch.cuda.is_available():
            torch.cuda.empty_cache()
        old = self.plan
        try:
            self.plan = old.halved()
        except ValueError:
            raise TrainingOutOfMemory(
                f"out of memory at step {step + 1} with micro-batch {old.micro_batch} ({error}): nothing smaller "
                "to try; turn on --gradient-checkpointing, lower --resolution, or use a card with more memory"
            ) from None
        record = {"step": step + 1, "from": old.micro_batch, "to": self.plan.micro_batch,
                  "grad_accum": self.plan.grad_accum, "chosen_by": old.reason, "error": error}
        self.back_offs.append(record)
        log.warning("step %d: out of memory at micro-batch %d (%s); retrying the step at micro-batch %d with "
                    "gradient accumulation %d (global batch %d unchanged)", step + 1, old.micro_batch, error,
                    self.plan.micro_batch, self.plan.grad_accum, self.plan.global_batch)
        if self.heldout is not None:
            self.heldout.micro_batch = min(self.heldout.micro_batch, self.plan.micro_batch)
        self.derived.update(micro_batch=self.plan.micro_batch, grad_accum=self.plan.grad_accum,
                            micro_batch_reason=self.plan.reason)
        if self.acc.is_main_process:
            self._write_run_file()

    def _diverged_message(self, step: int, loss: float) -> str:
        from .checkpoint import list_checkpoints

        ckpts = list_checkpoints(self.run_dir)
        keep = f"the last good checkpoint is {ckpts[-1][1]}" if ckpts else "no checkpoint was saved yet"
        return (f"loss is {loss} at step {step}: stopped before applying the update, and {keep}. "
                "Try a lower --learning-rate, --max-grad-norm 1.0, or bf16 instead of fp16, then "
                "--resume latest.")

    def save_checkpoint(self, step: int) -> Path:
        per_rank = self.plan.micro_batch * self.plan.grad_accum
        state = {
            "samples_per_rank": step * per_rank,  # the data position: next sample of every rank
            "micro_batch": self.plan.micro_batch, "grad_accum": self.plan.grad_accum,
            "global_batch": self.plan.global_batch, "config": self.cfg.to_dict(),
        }
        path = self.checkpointer.save(step, self.unet, self.optimizer, self.lr_scheduler, self.ema, state)
        log.info("saved %s", path)
        if self.on_checkpoint:
            self._run_hooks(step, path)
        return path

    def _run_hooks(self, step: int, checkpoint: Path) -> None:
        """The checkpoint hooks on the saved U-Net (rank 0; the others wait at the barrier)."""
        if self.acc.is_main_process:
            unet = checkpoint / unet_dir(ema=self.ema is not None)
            for hook in self.on_checkpoint:
                values = hook(step, unet)
                if values:
                    self.metrics.write({"step": step, **values})
                    self.acc.log(values, step=step)
        self.acc.wait_for_everyone()

    def cleanup(self) -> None:
        self.acc.end_training()
        logging.getLogger("scr_ft").removeHandler(self._log_handler)
        self._log_handler.close()
        self.loader = None
