"""torch.hub entry points of scr-ft: `torch.hub.load(REPO_DIR, "scr_encoder", path=EXPORT, source="local")`.

REPO_DIR is a checkout of scr-ft (with scr-ft installed: `pip install -e ".[train]"`); EXPORT an
`scr-ft export` folder, any diffusers SD folder, or a Hugging Face hub id.
"""

dependencies = ["torch", "diffusers", "transformers", "safetensors"]


def scr_encoder(path, preset=None, **kwargs):
    """The SCR encoder (an nn.Module) of an export: `SCREncoder.from_pretrained(path, preset, **kwargs)`.

    kwargs: `device`, `dtype`, `verify`, `unet`, and config overrides such as `layers=`, `timestep=`.
    """
    from scr_ft.encoder import SCREncoder

    return SCREncoder.from_pretrained(path, preset, **kwargs)
