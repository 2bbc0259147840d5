"""The export's README.md: the MODEL_CARD.md template (shipped in the package) filled from the run folder.

Everything comes from files the run wrote (run.json, metrics.jsonl) and the manifest's
manifest.json, so a card never states something the run did not record.
"""

from __future__ import annotations

import json
import logging
import os
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

log = logging.getLogger(__name__)

TEMPLATE = Path(__file__).with_name("MODEL_CARD.md")  # package data; the repo's MODEL_CARD.md links here
DEFAULT_LICENSE = "creativeml-openrail-m"  # SD-1.5's license; a fine-tune inherits it
_PLACEHOLDER = re.compile(r"\{\{(\w+)\}\}")


def render(template: str, values: dict[str, str]) -> str:
    """Replace every `{{key}}`.

    Raises:
        KeyError: the template names a key that has no value (a typo would ship otherwise).
    """
    missing = sorted({m for m in _PLACEHOLDER.findall(template) if m not in values})
    if missing:
        raise KeyError(f"model card template: no value for {missing}")
    return _PLACEHOLDER.sub(lambda m: values[m.group(1)], template)


def front_matter(template: str, values: dict[str, Any]) -> str:
    """The card's YAML front matter: the template's keys, each `{{key}}` replaced by its value
    (a string, a list, or None to leave the key out), written by a YAML emitter so that no value
    can add keys or break the block (a licence holding a newline stays one string)."""
    import yaml

    def token(m: re.Match) -> str:
        return f"__card_{m.group(1)}__"

    text = re.sub(r"^\{\{(\w+)\}\}$", lambda m: f"- {token(m)}", template, flags=re.MULTILINE)  # a list's items
    doc = yaml.safe_load(_PLACEHOLDER.sub(token, text)) or {}
    missing = sorted({m for m in _PLACEHOLDER.findall(template) if m not in values})
    if missing:
        raise KeyError(f"model card template: no value for {missing}")

    def fill(v: Any) -> Any:
        if isinstance(v, str) and (m := re.fullmatch(r"__card_(\w+)__", v)):
            return values[m.group(1)]
        if isinstance(v, list) and len(v) == 1 and isinstance(v[0], str) and re.fullmatch(r"__card_\w+__", v[0]):
            got = fill(v[0])
            return got if isinstance(got, list) or got is None else [got]
        return v

    out = {k: fill(v) for k, v in doc.items()}
    if out.get("base_model") is None:  # nobody said what it was fine-tuned from: claim no relation either
        out.pop("base_model_relation", None)
    out = {k: v for k, v in out.items() if v is not None}
    return yaml.safe_dump(out, sort_keys=False, allow_unicode=True, width=10**6)


def _table(header: list[str], rows: list[list[Any]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c).replace("|", "\\|") for c in r) + " |" for r in rows]
    return "\n".join(lines)


def data_section(manifest_dir: str | None) -> dict[str, Any]:
    """name, format version, recipe hash, rows-per-source table and the dataset list."""
    from ..errors import ManifestError
    from ..inspect import license_count_problems
    from ..manifest import Manifest

    out = {"manifest_name": "unknown", "manifest_format_version": "?", "recipe_sha256": "n/a",
           "datasets": [], "data_table": f"The training manifest `{manifest_dir}` was not found at export time.",
           "licenses": {}, "data_licenses": "The licences of the training data are unknown (no manifest)."}
    if not manifest_dir:
        return out
    try:
        manifest = Manifest(manifest_dir)
        summary = manifest.summary
        mismatch = license_count_problems(manifest)
        licenses = manifest.license_rows()
    except Exception as e:  # noqa: BLE001 - unreadable (gone, unreachable store, damaged): the card says so
        reason = f"{type(e).__name__}: {e}" if not isinstance(e, (ManifestError, OSError)) else str(e)
        log.warning("model card: the training data's summary could not be read (%s); the card says so", reason)
        out["data_table"] = (f"**The training manifest `{shareable(manifest_dir)}` could not be read at export time** "
                             f"({shareable(reason)}): this card states nothing about the training data.")
        out["data_licenses"] = ("**The licences of the training data are unknown**: its manifest could not be read "
                                "at export time. Some of the data may be under non-commercial terms.")
        return out
    if mismatch:
        from ..errors import ExportError

        raise ExportError("the training manifest's licence counts disagree with its shards, so the card would "
                          f"state wrong terms: {'; '.join(mismatch[:3])}")
    per = summary.get("per_source", {})
    total = sum(int(c.get("rows", 0)) for c in per.values()) or 1
    rows = [[s, c.get("clips", c.get("clips_ok", "?")), c.get("rows", 0), f"{100 * c.get('rows', 0) / total:.1f} %"]
            for s, c in sorted(per.items())]
    rows.append(["**total**", sum(int(r[1]) for r in rows if isinstance(r[1], int)), summary.get("total_rows", total), ""])
    out.update(manifest_name=summary.get("name") or Path(manifest_dir).name,
               manifest_format_version=str(summary.get("format_version", "?")),
               recipe_sha256=summary.get("recipe_sha256", "n/a"), datasets=sorted(per),
               data_table=_table(["source", "clips", "rows (frames)", "share"], rows),
               licenses=licenses, data_licenses=licenses_section(licenses, per))
    return out


def licenses_section(licenses: dict[str, int], per_source: dict[str, Any]) -> str:
    """Rows per licence with the sources holding them, and a warning where terms forbid commercial use."""
    from ..licenses import UNSTATED, is_non_commercial

    total = sum(licenses.values()) or 1
    holders = {lic: sorted(s for s, c in per_source.items() if lic in c.get("licenses", {})) for lic in licenses}
    rows = [[f"`{lic}`", n, f"{100 * n / total:.1f} %", ", ".join(holders[lic]) or "-",
             "non-commercial" if is_non_commercial(lic) else ("not stated by the source" if lic == UNSTATED else "")]
            for lic, n in licenses.items()]
    text = "Licences of the training rows (manifest column `license`):\n\n" + _table(
        ["licence", "rows", "share", "sources", "note"], rows)
    nc = [lic for lic in licenses if is_non_commercial(lic)]
    if nc:
        text += (f"\n\n**Non-commercial data**: {sum(licenses[x] for x in nc)} training rows are under "
                 f"{', '.join(f'`{x}`' for x in nc)}, whose terms do not allow commercial use. Check those terms "
                 "before using this checkpoint outside research.")
    if UNSTATED in licenses:
        text += (f"\n\n{licenses[UNSTATED]} rows come from sources that state no licence (set `license:` on "
                 "those sources in the recipe).")
    return text


def card_licenses(model_license: str, data_licenses: dict[str, int]) -> str | list[str]:
    """The front matter's `license` value: the model's own, then each training-data licence in the
    Hub's spelling (a list only when the data adds any)."""
    from ..licenses import UNSTATED, hub_id

    ids = list(dict.fromkeys([model_license] + [hub_id(x) for x in data_licenses if x != UNSTATED]))
    return ids[0] if len(ids) == 1 else ids


def shareable(value: Any) -> Any:
    """`value` with every absolute local path cut to `<local>/NAME`: a published card names no
    folder of the machine that trained it (run.json keeps the full paths)."""
    if isinstance(value, dict):
        return {k: shareable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(shareable(v) for v in value)
    if isinstance(value, str) and os.path.isabs(value):
        return f"<local>/{os.path.basename(value.rstrip(os.sep))}"
    return value


def training_section(config: dict[str, Any], derived: dict[str, Any], export_info: dict[str, Any]) -> str:
    rows = [[f"`{k}`", f"`{shareable(v)}`"] for k, v in export_info.items()]
    rows += [[f"`{k}`", f"`{shareable(v)}`"] for k, v in config.items() if k not in ("output_dir",)]
    rows += [[f"`derived.{k}`", f"`{shareable(v)}`"] for k, v in derived.items()]
    return _table(["argument", "value"], rows)


def loss_section(metrics: list[dict[str, Any]], png_name: str | None) -> str:
    losses = [(r["step"], r["loss"]) for r in metrics if "loss" in r and "step" in r]
    if not losses:
        return "No loss was logged (the run folder has no metrics.jsonl)."
    first, last = losses[0], losses[-1]
    best = min(losses, key=lambda x: x[1])
    text = (f"Denoising loss (MSE, mean over the global batch): {first[1]:.4f} at step {first[0]}, "
            f"{last[1]:.4f} at step {last[0]}, lowest {best[1]:.4f} at step {best[0]} "
            f"({len(losses)} logged steps).")
    return text + (f"\n\n![training loss]({png_name})" if png_name else "")


def representation_section(encoder_doc: dict[str, Any], unet_config: dict[str, Any]) -> tuple[str, str]:
    """(presets table, output shape of the default preset) for the card."""
    from ..encoder.model import block_channels

    ch = block_channels(unet_config)
    rows = []
    for name, c in encoder_doc["presets"].items():
        dim = sum(ch[x] for x in c["layers"])
        rows.append([f"`{name}`" + (" (default)" if name == encoder_doc["default_preset"] else ""), c["timestep"],
                     "task text" if name in encoder_doc.get("prompted_presets", []) else "empty",
                     "yes" if c["attention"] else "no", " + ".join(c["layers"]),
                     f"{dim} x {c['spatial_size']} x {c['spatial_size']}", c["compression_dim"]])
    d = encoder_doc["config"]
    shape = f"[B, {sum(ch[x] for x in d['layers'])}, {d['spatial_size']}, {d['spatial_size']}]"
    text = (f"Images are resized to {d['resolution']} px and centre-cropped, encoded with the VAE "
            f"(posterior {d['latent']}), noised to the preset's timestep with the model's DDPM schedule "
            f"(the same t is given to the U-Net; t = 0 adds no noise), and the outputs of the listed "
            f"U-Net blocks are bilinearly resized to {d['spatial_size']} x {d['spatial_size']} and "
            "concatenated on channels. Presets follow the SCR paper's per-benchmark table:\n\n")
    return text + _table(["preset", "timestep", "prompt", "attention maps", "layers", "features",
                          "post-compression dim"], rows), shape


def probe_section(results: Any, render: Callable[[Any], str | None] | None = None) -> str:
    """A JSON object of metric -> value, or a list of row objects, as a table. `render` turns a
    document it knows (the probe's results.json: `scr_ft.probe.card_markdown`) into markdown and
    gives None for any other."""
    if results is None:
        return ("No probe results yet: `scr-ft export ... --probe metaworld,franka-kitchen` runs the probes, or "
                "re-export with `--probe-results RESULTS.json`.")
    text = render(results) if render is not None else None
    if text is not None:
        return text
    if isinstance(results, dict) and all(not isinstance(v, (dict, list)) for v in results.values()):
        return _table(["metric", "value"], [[k, v] for k, v in results.items()])
    if isinstance(results, dict) and isinstance(results.get("results"), list):
        results = results["results"]
    if isinstance(results, list) and all(isinstance(r, dict) for r in results):
        keys = list(dict.fromkeys(k for r in results for k in r))
        return _table(keys, [[r.get(k, "") for k in keys] for r in results])
    return "```json\n" + json.dumps(results, indent=2) + "\n```"


def build_card(*, name: str, base_model: str | None, license: str, run_config: dict[str, Any], derived: dict[str, Any],
               export_info: dict[str, Any], metrics: list[dict[str, Any]], loss_png: str | None,
               probe_results: Any, encoder_doc: dict[str, Any], unet_config: dict[str, Any],
               template: str | Path = TEMPLATE, load_path: str | None = None,
               probe_markdown: Callable[[Any], str | None] | None = None) -> str:
    """The rendered README.md text (YAML front matter + body). `load_path`: what the usage snippet
    loads (default: `name`); the export passes its folder's name, so the snippet runs beside it.
    `probe_markdown`: see `probe_section`."""
    data = data_section(run_config.get("data"))
    representation, feature_shape = representation_section(encoder_doc, unet_config)
    datasets = list(data["datasets"]) or ["unknown"]
    from ..licenses import is_non_commercial

    nc = [x for x in data["licenses"] if is_non_commercial(x)]
    if nc:
        log.warning("the training data includes rows under non-commercial terms (%s): the model card says so",
                    ", ".join(nc))
    values = {
        "base_model": base_model, "license": card_licenses(license, data["licenses"]), "datasets": datasets,
        "name": name, "data_licenses": data["data_licenses"],
        "load_path": load_path or name,
        "manifest_name": data["manifest_name"], "manifest_format_version": data["manifest_format_version"],
        "recipe_sha256": data["recipe_sha256"], "data_table": data["data_table"],
        "training_args": training_section(run_config, derived, export_info),
        "loss_curve": loss_section(metrics, loss_png), "probe_results": probe_section(probe_results, probe_markdown),
        "representation": representation, "feature_shape": feature_shape,
    }
    text = Path(template).read_text()
    if text.startswith("---\n") and "\n---\n" in text[4:]:
        head, body = text[4:].split("\n---\n", 1)
        return "---\n" + front_matter(head, values) + "---\n" + render(body, values)
    return render(text, values)
