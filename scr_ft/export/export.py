"""`scr-ft export`: a training checkpoint -> a complete diffusers Stable Diffusion folder.

    OUT/
      model_index.json            the base model's, byte for byte
      unet/                       the fine-tuned (or EMA) U-Net, cast explicitly to --dtype, safetensors
      vae/ text_encoder/ tokenizer/ scheduler/ (and any other base component)
                                  copied byte for byte from the base model (never re-cast)
      scr_encoder.json            the representation config + the paper's per-benchmark presets
      README.md                   model card with Hugging Face front matter
      loss.png                    the run's loss curve (when metrics were logged)
      checksums.sha256            sha256 of every other file; `scr-ft export --verify OUT` checks it

Everything is written into a temporary sibling folder, reloaded and checked, and only then
renamed to OUT; an existing OUT is replaced (with --overwrite) only after that check passed.
"""

from __future__ import annotations

import contextlib
import json
import logging
import re
import shutil
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from ..checksums import write_checksums
from ..errors import ExportError
from ..fs import tmp_name
from ..train.run_layout import COMPLETE_FILE, LOSS_PNG, METRICS_FILE, RUN_FILE, STATE_FILE, unet_dir

log = logging.getLogger(__name__)

DTYPES = {"fp32": torch.float32, "fp16": torch.float16, "bf16": torch.bfloat16}
# files a component folder may contribute: configs, tokenizer files, and non-variant safetensors
_WEIGHT = re.compile(r"^(diffusion_pytorch_model|model)(-\d{5}-of-\d{5})?\.safetensors(\.index\.json)?$")
_PICKLE_SUFFIXES = (".bin", ".ckpt", ".pt", ".pth", ".pkl", ".msgpack", ".h5")
# what to fetch of a hub base model: no pickles, no fp16 variants, no single-file checkpoints
HUB_PATTERNS = ["model_index.json", "*/config.json", "*/*_config.json", "*/*.txt", "*/vocab.json",
                "*/special_tokens_map.json", "*/tokenizer.json", "*/diffusion_pytorch_model.safetensors",
                "*/model.safetensors", "*/*.safetensors.index.json", "*/*-of-*.safetensors"]


@dataclass
class ExportResult:
    out_dir: Path
    checkpoint: Path
    step: int
    unet_source: str  # "unet" or "unet_ema"
    dtype: str
    base: str
    copied: list[str] = field(default_factory=list)  # files copied unchanged from the base
    max_abs_diff_vs_fp32: float = 0.0  # output change due to the dtype cast (0 for fp32)


def resolve_checkpoint(run: str | Path, checkpoint: int | None = None) -> tuple[Path, Path, int]:
    """(run folder, checkpoint folder, step) from a run folder (+ step) or a checkpoint folder.

    Raises:
        ExportError: no complete checkpoint, or the asked step is not there.
    """
    from ..train.checkpoint import (
        CheckpointError,
        checkpoint_problems,
        list_checkpoints,
        read_checkpoint_file,
    )

    run = Path(run)
    if not run.is_dir():
        raise ExportError(f"{run}: no such run or checkpoint folder")
    if (run / STATE_FILE).is_file() or (run / COMPLETE_FILE).is_file():  # a checkpoint folder itself
        problems = checkpoint_problems(run)
        if problems:
            raise ExportError(f"{run} is not a complete checkpoint: {'; '.join(problems[:5])}")
        try:
            state = read_checkpoint_file(run / STATE_FILE, lambda p: json.loads(p.read_text()))
        except CheckpointError as e:
            raise ExportError(str(e)) from e
        return run.parent, run, int(state["step"])
    ckpts = list_checkpoints(run)
    if not ckpts:
        raise ExportError(f"{run}: no complete checkpoint-<step>/ folder (with its {COMPLETE_FILE})")
    if checkpoint is None:
        step, path = ckpts[-1]
        return run, path, step
    for step, path in ckpts:
        if step == checkpoint:
            return run, path, step
    raise ExportError(f"--checkpoint {checkpoint}: not in {run} (has {', '.join(str(s) for s, _ in ckpts)})")


def _intact_hint(run: str | Path, checkpoint: int | None, damaged: Path) -> str:
    """For a damaged newest checkpoint of a run folder: which older one is intact (hashes them).

    An export of RUN does not fall back by itself as `--resume latest` does: it publishes, so
    the user should see the damage and choose the older step knowingly."""
    from ..train.checkpoint import newest_intact

    if checkpoint is not None or Path(run).resolve() == damaged.resolve():
        return ""
    intact, _ = newest_intact(Path(run))
    if intact is None:
        return f"; no checkpoint of {run} is intact"
    return f"; the newest intact one is {intact.name}: pass --checkpoint {intact.name.rsplit('-', 1)[1]} to export it"


def _run_info(run_dir: Path, ckpt: Path) -> tuple[dict[str, Any], dict[str, Any]]:
    """(resolved train config, derived quantities): run.json, else the checkpoint's own copy."""
    run_json = run_dir / RUN_FILE
    if run_json.is_file():
        doc = json.loads(run_json.read_text())
        return doc.get("config", {}), doc.get("derived", {})
    state = json.loads((ckpt / STATE_FILE).read_text())
    return state.get("config", {}), {}


def base_folder(base: str) -> Path:
    """A local folder holding the base model: the path itself, or a (cached) hub snapshot."""
    if Path(base).is_dir():
        return Path(base)
    from huggingface_hub import snapshot_download

    # the base U-Net is replaced by the fine-tuned one: do not fetch its 3.4 GB
    return Path(snapshot_download(base, allow_patterns=HUB_PATTERNS, ignore_patterns=["unet/*"]))


_HUB_ID = re.compile(r"[A-Za-z0-9][\w.-]*/[\w.-]+")


def recorded_base_id(base: str, folder: Path) -> str | None:
    """The hub id of the base model as the user or the folder states it, never a guess: `base`
    itself when it is a hub id, the id a hub cache snapshot's path records
    (`models--ORG--NAME/snapshots/...`), or model_index.json's `_name_or_path` when that is a hub
    id; None otherwise (a local folder such as the tiny random model)."""
    if not Path(base).exists() and _HUB_ID.fullmatch(base):
        return base
    for part in Path(folder).resolve().parts:
        if part.startswith("models--") and part.count("--") >= 2:
            return "/".join(part.removeprefix("models--").split("--", 1))
    with contextlib.suppress(OSError, ValueError, AttributeError):
        named = json.loads((Path(folder) / "model_index.json").read_text()).get("_name_or_path")
        if isinstance(named, str) and _HUB_ID.fullmatch(named) and not Path(named).exists():
            return named
    return None


def base_components(base: Path) -> list[str]:
    """Component folders named by model_index.json (entries with a class, not null).

    Raises:
        ExportError: no model_index.json (not a diffusers pipeline folder).
    """
    index = base / "model_index.json"
    if not index.is_file():
        raise ExportError(f"base model {base}: no model_index.json (a complete diffusers folder is needed; "
                          "pass --base with the SD-1.5 folder the run was trained from)")
    doc = json.loads(index.read_text())
    return [k for k, v in doc.items() if not k.startswith("_") and isinstance(v, list) and v[0] is not None]


def copy_frozen(base: Path, out: Path) -> list[str]:
    """Copy model_index.json and every component but the U-Net, unchanged. Returns relative paths.

    Raises:
        ExportError: a component has pickled weights only (exports are safetensors only).
    """
    copied = []
    shutil.copyfile(base / "model_index.json", out / "model_index.json")
    copied.append("model_index.json")
    for comp in base_components(base):
        if comp == "unet":
            continue
        src = base / comp
        if not src.is_dir():
            raise ExportError(f"base model {base}: model_index.json names {comp!r} but {src} is missing")
        files = [p for p in sorted(src.iterdir()) if p.is_file()]
        keep = [p for p in files if _WEIGHT.match(p.name)
                or (p.suffix in (".json", ".txt") and ".safetensors.index" not in p.name)]
        has_weights = any(p.suffix == ".safetensors" for p in keep)
        if not has_weights and any(p.suffix in _PICKLE_SUFFIXES for p in files):
            raise ExportError(f"{src}: weights only as pickles ({', '.join(p.name for p in files)}); "
                              "exports carry safetensors only: convert the base model first")
        (out / comp).mkdir()
        for p in keep:
            shutil.copyfile(p, out / comp / p.name)  # bytes, not a load/save round trip
            copied.append(f"{comp}/{p.name}")
    return copied


def _fixed_inputs(config: Any) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    gen = torch.Generator().manual_seed(1234)
    side = 2 ** (len(config["block_out_channels"]) - 1)  # smallest latent every level can halve
    sample = torch.randn(1, config["in_channels"], side, side, generator=gen)
    text = torch.randn(1, 77, config["cross_attention_dim"], generator=gen)
    return sample, torch.tensor([500]), text


@torch.no_grad()
def check_reload(ckpt: Path, unet_source: str, exported: Path, dtype: torch.dtype) -> float:
    """Reload OUT/unet; its weights and its output on a fixed input must equal the checkpoint's
    cast to `dtype`. Returns how far the cast moved the output from the fp32 checkpoint.

    Raises:
        ExportError: naming the tensors or the output that differ.
    """
    from diffusers import UNet2DConditionModel
    from safetensors import safe_open

    ref = UNet2DConditionModel.from_pretrained(str(ckpt), subfolder=unet_source, use_safetensors=True)
    new = UNet2DConditionModel.from_pretrained(str(exported), subfolder="unet", use_safetensors=True)
    with safe_open(str(exported / "unet" / "diffusion_pytorch_model.safetensors"), "pt") as f:
        stored = {f.get_slice(k).get_dtype() for k in f.keys()}  # noqa: SIM118 (safe_open is not iterable)
    want = {torch.float32: "F32", torch.float16: "F16", torch.bfloat16: "BF16"}[dtype]
    if stored != {want}:
        raise ExportError(f"{exported}/unet: stored dtypes {sorted(stored)}, expected {want}")
    ref_sd = {k: v.to(dtype).float() for k, v in ref.state_dict().items()}
    new_sd = {k: v.float() for k, v in new.state_dict().items()}
    differ = sorted(k for k in ref_sd if k not in new_sd or not torch.equal(ref_sd[k], new_sd[k]))
    extra = sorted(set(new_sd) - set(ref_sd))
    if differ or extra:
        raise ExportError(f"reloaded U-Net differs from {ckpt / unet_source}: {len(differ)} tensor(s) differ "
                          f"(e.g. {differ[:3]}), {len(extra)} unexpected (e.g. {extra[:3]})")
    args = _fixed_inputs(new.config)
    out_fp32 = ref.eval()(*args, return_dict=False)[0]
    ref.to(dtype).float()  # the checkpoint as the cast stored it, computed in fp32 on any device
    out_ref = ref(*args, return_dict=False)[0]
    out_new = new.float().eval()(*args, return_dict=False)[0]
    if not torch.equal(out_ref, out_new):
        diff = (out_ref - out_new).abs().max().item()
        raise ExportError(f"reloaded U-Net output differs from the checkpoint's on the fixed input "
                          f"(max abs diff {diff:.3g})")
    return (out_fp32 - out_new).abs().max().item()


def export_checkpoint(run: str | Path, out: str | Path, **options: Any) -> ExportResult:
    """Write the export folder; see the module docstring for its layout and `_export` for options.

    One export at a time writes OUT (a second gets LockHeld naming the first); the temporary and
    set-aside folders of an export that was killed are cleaned up first, and an OUT that a kill
    left set aside (between the two renames of --overwrite) is put back.
    """
    from ..lock import FolderLock, remove_leftovers

    out = Path(out).absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    with FolderLock(out.parent, f"export to {out}", name=f".{out.name}.export.lock", remove_on_release=True):
        aside = sorted(out.parent.glob(f".{out.name}.old-*"))
        if aside and not out.exists():
            aside[-1].rename(out)
            log.warning("restored %s from %s: the export replacing it was killed", out, aside[-1].name)
        remove_leftovers(out.parent, all_dead=True, prefix=f".{out.name}.")
        return _export(run, out, **options)


def _export(run: str | Path, out: str | Path, *, checkpoint: int | None = None, ema: bool = False,
                      dtype: str = "fp32", base: str | None = None, preset: str | None = None,
                      name: str | None = None, base_model_id: str | None = None, license: str | None = None,
                      probe_results: str | Path | None = None, overwrite: bool = False,
                      template: str | Path | None = None,
                      probe_markdown: Callable[[Any], str | None] | None = None) -> ExportResult:
    """Write the export folder; see the module docstring for its layout.

    Args:
        run: a run folder (the newest checkpoint is used) or a checkpoint-<step> folder.
        out: the export folder to create.
        checkpoint: the step to export instead of the newest.
        ema: export `unet_ema/` instead of `unet/`.
        dtype: fp32, fp16 or bf16: the exported U-Net is cast to it explicitly.
        base: the base model (folder or hub id) for the frozen parts; default: the run's `pretrained`.
        preset: the default representation preset in scr_encoder.json (default franka_kitchen); a
            preset named here is recorded as the model's own, which `scr-ft probe` then uses too.
        name: the model card title (default: OUT's folder name).
        base_model_id: the card's `base_model` (default: what `recorded_base_id` finds: the base's
            hub id as given or as its folder records it; left out of the card when neither says).
        license: the card's license (default: SD-1.5's creativeml-openrail-m).
        probe_results: a JSON file of probe results (default: RUN/probe_results.json when present).
        overwrite: replace an existing OUT (only after the new export passed its checks).
        template: the model card template (default: the repo's MODEL_CARD.md).
        probe_markdown: renders the probe results document for the card (`scr_ft.probe.card_markdown`,
            which `scr-ft export` passes); None for any other. Without it: a generic table.

    Raises:
        ExportError: a bad argument, a missing part, or a failed reload check.
    """
    from ..encoder.config import DEFAULT_PRESET, PRESETS, write_encoder_file
    from ..plots import draw_loss_png
    from ..train.config import PAPER_BASE_MODEL
    from ..train.metrics import read_metrics
    from .card import DEFAULT_LICENSE, TEMPLATE, build_card

    if dtype not in DTYPES:
        raise ExportError(f"--dtype {dtype!r}: choose one of {', '.join(DTYPES)}")
    if preset is not None and preset not in PRESETS:
        raise ExportError(f"--preset {preset!r}: choose one of {', '.join(PRESETS)}")
    out = Path(out)
    if out.exists() and not out.is_dir():  # --overwrite replaces an earlier export, never another file
        raise ExportError(f"--out {out}: exists and is not a folder; an export is a folder")
    if out.exists() and not overwrite:
        raise ExportError(f"{out} exists: choose another --out or pass --overwrite (it is replaced only "
                          "after the new export passed its checks)")
    template = Path(template or TEMPLATE)
    if not template.is_file():
        raise ExportError(f"model card template {template} not found (pass --card-template)")
    run_dir, ckpt, step = resolve_checkpoint(run, checkpoint)
    from ..train.checkpoint import CheckpointError, checkpoint_problems, read_checkpoint_file

    unet_source = unet_dir(ema)
    if not (ckpt / unet_source / "config.json").is_file():
        hint = " (the run was trained without --ema)" if ema else ""
        raise ExportError(f"{ckpt}: no {unet_source}/ folder{hint}")
    # every byte export reads, before it is published: the U-Net (3.4 GB at SD-1.5 size, hashed
    # once per export) and trainer_state.json; the optimizer is not read, so not hashed
    problems = checkpoint_problems(ckpt, hashes=True, only=(f"{unet_source}/", STATE_FILE))
    if problems:
        raise ExportError(f"{ckpt} is damaged: {'; '.join(problems[:5])}{_intact_hint(run, checkpoint, ckpt)}")
    config, derived = _run_info(run_dir, ckpt)
    base = base or config.get("pretrained") or PAPER_BASE_MODEL
    try:
        base_path = base_folder(base)
    except Exception as e:  # hub and validation errors come in many types: one readable message
        raise ExportError(f"base model {base!r}: not a folder here ({Path.cwd()}) and not fetchable from the hub "
                          f"({type(e).__name__}: {e}); pass --base with the model folder the run used") from e
    if base_model_id is None:
        base_model_id = recorded_base_id(base, base_path)
        if base_model_id is None:
            log.warning("card base_model left out: %s is a local folder that records no hub id "
                        "(pass --base-model-id to name it)", base)
    probe = Path(probe_results) if probe_results else run_dir / "probe_results.json"
    if probe_results and not probe.is_file():
        raise ExportError(f"--probe-results {probe}: no such file")
    probe_doc = json.loads(probe.read_text()) if probe.is_file() else None

    tmp = out.parent / tmp_name(out.name, "export")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    try:
        from diffusers import UNet2DConditionModel

        copied = copy_frozen(base_path, tmp)
        unet = read_checkpoint_file(ckpt / unet_source / "diffusion_pytorch_model.safetensors", lambda p:
                                    UNet2DConditionModel.from_pretrained(str(ckpt), subfolder=unet_source,
                                                                         use_safetensors=True))
        # save_pretrained(variant=...) would only rename: the cast is explicit
        unet.to(DTYPES[dtype]).save_pretrained(str(tmp / "unet"), safe_serialization=True, max_shard_size="20GB")
        unet_config = dict(unet.config)
        del unet
        # what the run was trained with travels with the model: every consumer reads it from here
        trained_with = {"resolution": config.get("resolution"), "base_model": str(base), "preset": preset}
        encoder_doc = json.loads(write_encoder_file(tmp, preset or DEFAULT_PRESET, trained_with).read_text())
        metrics = read_metrics(run_dir / METRICS_FILE)
        png = draw_loss_png(metrics, tmp / LOSS_PNG, title=f"({run_dir.name})")
        export_info = {"checkpoint": f"{ckpt.name} (step {step})", "exported_unet": unet_source,
                       "exported_dtype": dtype, "base_model_files": str(base)}
        card = build_card(name=name or out.name, base_model=base_model_id, license=license or DEFAULT_LICENSE,
                          run_config=config, derived=derived, export_info=export_info, metrics=metrics,
                          loss_png=png.name if png else None, probe_results=probe_doc, encoder_doc=encoder_doc, unet_config=unet_config,
                          template=template, load_path=out.name, probe_markdown=probe_markdown)
        (tmp / "README.md").write_text(card)
        drift = check_reload(ckpt, unet_source, tmp, DTYPES[dtype])
        write_checksums(tmp)
    except Exception as e:
        shutil.rmtree(tmp, ignore_errors=True)
        if isinstance(e, (ExportError, CheckpointError)):
            raise ExportError(f"{e} (nothing was written to {out})") from e
        raise
    if out.exists():  # --overwrite: swap only now that the new export is complete and checked
        old = out.parent / tmp_name(out.name, "old")
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old)
    else:
        tmp.rename(out)
    log.info("exported %s/%s (step %d, %s) -> %s", ckpt.name, unet_source, step, dtype, out)
    return ExportResult(out_dir=out, checkpoint=ckpt, step=step, unet_source=unet_source, dtype=dtype,
                        base=str(base), copied=copied, max_abs_diff_vs_fp32=drift)
