"""`scr-ft export` (with `--probe`: the probe run on the fresh export, its tables in the model card)
and `scr-ft attention`: thin argparse over export_checkpoint, the probe and SCREncoder.

Exit codes as every command's (`scr_ft.errors.EXIT_*`): an ExportError (no checkpoint, --out
exists, ...) or a file that fails --verify is bad input, 2.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import TYPE_CHECKING

from ..errors import EXIT_BAD_INPUT, fail, reported

if TYPE_CHECKING:
    from ..probe import ProbeResult


def cmd_export(args: argparse.Namespace) -> int:
    if args.verify:
        from ..checksums import verify_checksums

        problems = verify_checksums(args.verify)
        for p in problems:
            print(f"{args.verify}: {p}", file=sys.stderr)
        if not problems:
            print(f"{args.verify}: every file matches checksums.sha256")
        return EXIT_BAD_INPUT if problems else 0
    if not args.run or not args.out:
        return fail("scr-ft export RUN --out DIR (or scr-ft export --verify DIR)")
    from ..export.export import export_checkpoint
    from ..probe import card_markdown

    res = export_checkpoint(args.run, args.out, checkpoint=args.checkpoint, ema=args.ema, dtype=args.dtype,
                            base=args.base, preset=args.preset, name=args.name,
                            base_model_id=args.base_model_id, license=args.license,
                            probe_results=args.probe_results, overwrite=args.overwrite,
                            template=args.card_template, probe_markdown=card_markdown)
    print(f"exported {res.checkpoint.name}/{res.unet_source} (step {res.step}) as {res.dtype} -> {res.out_dir}")
    print(f"  frozen parts copied unchanged from {res.base}: {len(res.copied)} files")
    print(f"  reload check passed (output change from the fp32 checkpoint due to the cast: "
          f"{res.max_abs_diff_vs_fp32:.3g})")
    print(f"  use: SCREncoder.from_pretrained({str(res.out_dir)!r}); verify: scr-ft export --verify {res.out_dir}")
    if args.probe:
        return _probe_into_card(args, res.out_dir)
    return 0


def _probe_into_card(args: argparse.Namespace, out_dir) -> int:
    """Probe the fresh export, then export again with the results so the card (and checksums) hold them."""
    from ..export.export import export_checkpoint
    from ..probe import card_markdown

    try:
        _, table, results = probes_for_export(out_dir, spec=args.probe)
    except (ValueError, ImportError) as e:
        return fail(f"--probe {args.probe}: {e}")
    print(table)
    export_checkpoint(args.run, args.out, checkpoint=args.checkpoint, ema=args.ema, dtype=args.dtype,
                      base=args.base, preset=args.preset, name=args.name, base_model_id=args.base_model_id,
                      license=args.license, probe_results=results, overwrite=True, template=args.card_template,
                      probe_markdown=card_markdown)
    print(f"  probe results ({results}) written into {out_dir}/README.md")
    return 0


def probe_for_export(export_dir: str | Path, spec: str | None = None, out: str | Path | None = None,
                     **overrides) -> tuple[ProbeResult, str]:
    """Run the probe on an export; returns (result, markdown table). Outputs (with a feature cache
    that can reach GBs) go to `out`, default `probes/<export folder name>`: outside the export, so
    its checksums and uploads are unaffected.

    Raises:
        ValueError: a bad spec; ImportError: the probe extra is missing.
    """
    from ..probe import EncoderSpec, ProbeConfig, results_markdown, run_probe
    from ..probe.envs.suites import DEFAULT_SUITE, get_suite

    cfg = ProbeConfig.from_spec(spec or DEFAULT_SUITE, out=str(out or Path("probes") / Path(export_dir).resolve().name), **overrides)
    get_suite(cfg.suite).require_sim()
    result = run_probe(EncoderSpec(kind="scr", path=str(export_dir), name="this model"), cfg, progress=False)
    return result, results_markdown(result)


def probes_for_export(export_dir: str | Path, spec: str | None = None, out: str | Path | None = None,
                      **overrides) -> tuple[list[ProbeResult], str, Path]:
    """`probe_for_export` for each suite of `spec` (e.g. `metaworld,franka-kitchen,quick`).

    One suite writes to `out` (default `probes/<export folder name>`), several to `out/<suite>`.
    Returns the results, their tables joined, and the JSON file for the card: the suite's
    results.json, or `out/probe_results.json` ({"probes": [results, ...]}) for several.

    Raises:
        ValueError: a bad spec; ImportError: a suite's simulator is missing (checked before any run).
    """
    from ..fs import write_json_atomic
    from ..probe import ProbeConfig
    from ..probe.envs.suites import DEFAULT_SUITE, get_suite

    spec = spec or DEFAULT_SUITE
    base = Path(out or Path("probes") / Path(export_dir).resolve().name)
    suites = [c.suite for c in ProbeConfig.from_specs(spec)]
    for name in suites:
        get_suite(name).require_sim()
    quick = ",quick" if "quick" in [p.strip() for p in spec.split(",")] else ""
    results, tables = [], []
    for name in suites:
        where = base if len(suites) == 1 else base / name
        result, table = probe_for_export(export_dir, name + quick, out=where, **overrides)
        results.append(result)
        tables.append(table)
    if len(suites) == 1:
        return results, tables[0], Path(results[0].out) / "results.json"
    doc_path = base / "probe_results.json"
    write_json_atomic(doc_path, {"probes": [r.to_dict() for r in results]})
    return results, "\n".join(tables), doc_path


def cmd_attention(args: argparse.Namespace) -> int:
    import cv2

    from ..encoder import SCREncoder
    from ..encoder.attention import overlay_png
    from ..encoder.preprocess import to_pixels

    bgr = cv2.imread(args.image, cv2.IMREAD_COLOR)
    if bgr is None:
        return fail(f"{args.image}: not a readable image")
    overrides = {} if args.timestep is None else {"timestep": args.timestep}
    enc = SCREncoder.from_pretrained(args.model, preset=args.preset, device=args.device, verify=args.verify,
                                     **overrides)
    rgb = bgr[..., ::-1].copy()
    maps = enc.attention_maps(rgb[None], args.prompt)
    # show the image as the encoder saw it (resized + centre-cropped)
    seen = ((to_pixels(rgb[None], enc.config.resolution)[0].permute(1, 2, 0) + 1) * 127.5).round()
    words = args.word or maps.words
    try:
        out = overlay_png(seen.clamp(0, 255).byte().numpy(), maps, words, args.out)
    except ValueError as e:
        return fail(e)
    print(f"{out}: {len(words)} word map(s) ({', '.join(words)}) at t={enc.config.timestep}")
    return 0


def register(subparsers) -> None:
    """Add `export` and `attention` to the `scr-ft` subcommands."""
    p = subparsers.add_parser(
        "export", help="a training checkpoint -> a complete diffusers SD folder + scr_encoder.json + model card",
        description="Write a diffusers Stable Diffusion folder that StableDiffusionPipeline and SCREncoder "
                    "load: the fine-tuned U-Net (cast to --dtype), the base model's frozen parts copied "
                    "byte for byte, scr_encoder.json, README.md (model card) and checksums.sha256.")
    p.add_argument("run", nargs="?", help="run folder (newest checkpoint) or a checkpoint-<step> folder")
    p.add_argument("--out", help="export folder to create")
    p.add_argument("--checkpoint", type=int, help="export this step instead of the newest")
    p.add_argument("--ema", action="store_true", help="export unet_ema/ (runs trained with --ema)")
    p.add_argument("--dtype", default="fp32", choices=("fp32", "fp16", "bf16"),
                   help="dtype of the exported U-Net, cast explicitly (default fp32; frozen parts stay as they are)")
    p.add_argument("--base", help="base model folder or hub id for the frozen parts (default: the run's --pretrained)")
    p.add_argument("--preset", help="default representation preset in scr_encoder.json (default franka_kitchen)")
    p.add_argument("--name", help="model card title (default: the --out folder name)")
    p.add_argument("--base-model-id", help="model card base_model (default: the base's hub id as the run or "
                                           "its folder records it; left out when neither does)")
    p.add_argument("--license", help="model card license (default: creativeml-openrail-m, SD-1.5's)")
    p.add_argument("--probe-results", help="probe results JSON for the card (default: RUN/probe_results.json)")
    p.add_argument("--probe", metavar="SUITE[,SUITE][,quick]",
                   help="run the encoder probes on the export (franka-kitchen, metaworld or both, e.g. "
                        "metaworld,franka-kitchen,quick; needs scr-ft[probe]) and put their tables in the model card")
    p.add_argument("--card-template", help="model card template (default: the repo's MODEL_CARD.md)")
    p.add_argument("--overwrite", action="store_true", help="replace an existing --out after the new one is checked")
    p.add_argument("--verify", metavar="DIR", help="only check DIR against its checksums.sha256 (exit 2 on a mismatch)")
    p.set_defaults(func=reported(cmd_export))

    p = subparsers.add_parser(
        "attention", help="word-level cross-attention maps of a prompt over an image, as an overlay PNG",
        description="Run SCREncoder's U-Net on one image with a prompt and write a strip: the image as the "
                    "encoder saw it, then one heat map per word (heads summed, layers averaged).")
    p.add_argument("model", help="export folder, diffusers SD folder or hub id")
    p.add_argument("image", help="image file (any format OpenCV reads)")
    p.add_argument("--prompt", required=True, help='e.g. "Robot hand open the microwave"')
    p.add_argument("--out", default="attention.png", help="PNG to write (default attention.png)")
    p.add_argument("--word", action="append", help="only this word (repeatable; default every word)")
    p.add_argument("--timestep", type=int, help="diffusion timestep (default: the model's scr_encoder.json)")
    p.add_argument("--preset", help="representation preset (e.g. ovmm: t=100)")
    p.add_argument("--device", help="cuda or cpu (default: cuda when available)")
    p.add_argument("--verify", action="store_true", help="check checksums.sha256 first")
    p.set_defaults(func=reported(cmd_attention))
