"""Where the Franka-Kitchen probe's time goes: FLOP counts of the encoder forward and the full protocol's
work counts, so a GPU run's time can be budgeted stage by stage.

    python bench/probe_costs.py                          # FLOPs (meta tensors: no memory, no weights)
    python bench/probe_costs.py --gpu-tflops 400 --render-fps 600 --bc-step-ms 3

FLOPs are counted with torch's FlopCounterMode on SD-1.5-sized random modules built on the meta
device: the VAE encoder (posterior mean) and the U-Net forward up to the mid block (SCREncoder's
early exit for the franka_kitchen preset), at 256 px, batch 1. The protocol's counts (closed-loop
steps, BC steps, demo frames) follow from ProbeConfig(); the estimate divides them by the rates
given on the command line (defaults: assumptions, printed as such, not measurements).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

MEAN_EPISODE_STEPS = 100  # scripted experts take 56-105 steps; failed BC episodes run to the horizon (150)


def encoder_gflops(resolution: int = 256) -> dict[str, float]:
    from diffusers import AutoencoderKL, UNet2DConditionModel
    from torch.utils.flop_counter import FlopCounterMode

    from scr_ft.models.tiny import sd15_unet_config

    with torch.device("meta"):
        unet = UNet2DConditionModel.from_config(sd15_unet_config())
        vae = AutoencoderKL(in_channels=3, out_channels=3, down_block_types=("DownEncoderBlock2D",) * 4,
                            up_block_types=("UpDecoderBlock2D",) * 4, block_out_channels=(128, 256, 512, 512),
                            layers_per_block=2, latent_channels=4, norm_num_groups=32, sample_size=512)
        x = torch.zeros(1, 3, resolution, resolution)
        text = torch.zeros(1, 77, 768)
        t = torch.zeros(1, dtype=torch.long)
    out = {}
    with FlopCounterMode(display=False) as fc:
        vae.encoder(x)
    out["vae_encoder"] = fc.get_total_flops() / 1e9
    with FlopCounterMode(display=False) as fc:
        z = torch.zeros(1, 4, resolution // 8, resolution // 8, device="meta")
        emb = unet.time_embedding(unet.time_proj(t).to(z.dtype))
        h = unet.conv_in(z)
        for block in unet.down_blocks:
            if getattr(block, "has_cross_attention", False):
                h, _ = block(h, emb, encoder_hidden_states=text)
            else:
                h, _ = block(h, emb)
        unet.mid_block(h, emb, encoder_hidden_states=text)
    out["unet_to_mid"] = fc.get_total_flops() / 1e9
    with FlopCounterMode(display=False) as fc:
        unet(z, t, encoder_hidden_states=text)
    out["unet_full"] = fc.get_total_flops() / 1e9
    out["encoder"] = out["vae_encoder"] + out["unet_to_mid"]
    return out


def protocol_counts() -> dict[str, float]:
    from scr_ft.probe import ProbeConfig

    c = ProbeConfig()
    policies = len(c.tasks) * len(c.cameras) * len(c.seeds)
    evals = c.epochs // c.eval_every + (c.epochs % c.eval_every > 0)
    frames_per_demo_task = c.demos_per_task * MEAN_EPISODE_STEPS
    return {"policies": policies, "evaluations_per_policy": evals,
            "closed_loop_steps": policies * evals * c.eval_episodes * MEAN_EPISODE_STEPS,
            "demo_frames": len(c.tasks) * len(c.cameras) * frames_per_demo_task,
            "bc_steps": policies * c.epochs * -(-frames_per_demo_task // c.batch_size),
            "lockstep_episodes_per_task": len(c.cameras) * len(c.seeds) * c.eval_episodes}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--resolution", type=int, default=256)
    p.add_argument("--gpu-tflops", type=float, default=300.0, help="assumed sustained fp16 TFLOP/s of the encoder")
    p.add_argument("--render-fps", type=float, default=500.0, help="assumed frames/s of MuJoCo EGL on the GPU host")
    p.add_argument("--sim-steps-per-s", type=float, default=300.0, help="MuJoCo steps/s per core (measured ~226-330)")
    p.add_argument("--cores", type=int, default=16)
    p.add_argument("--bc-step-ms", type=float, default=3.0, help="assumed ms per BC step on the GPU")
    args = p.parse_args()
    g = encoder_gflops(args.resolution)
    n = protocol_counts()
    closed = n["closed_loop_steps"]
    est = {
        "encoder_forwards_eval_s": closed * g["encoder"] / (args.gpu_tflops * 1e3),
        "encoder_forwards_demos_s": n["demo_frames"] * g["encoder"] / (args.gpu_tflops * 1e3),
        "rendering_eval_s": closed / args.render_fps,
        "physics_eval_s": closed / (args.sim_steps_per_s * args.cores),
        "bc_s": n["bc_steps"] * args.bc_step_ms / 1e3,
    }
    est["total_s"] = sum(est.values())
    print(json.dumps({"gflops_per_image": g, "counts": n, "assumed": vars(args), "estimate_s": est}, indent=1))
    print(f"\nencoder forward at {args.resolution} px: VAE encoder {g['vae_encoder']:.1f} + U-Net to mid "
          f"{g['unet_to_mid']:.1f} = {g['encoder']:.1f} GFLOP/image (full U-Net forward {g['unet_full']:.1f})")
    print(f"full protocol: {n['policies']} policies, {closed / 1e3:.0f}k closed-loop steps, "
          f"{n['demo_frames'] / 1e3:.1f}k demo frames, {n['bc_steps'] / 1e3:.0f}k BC steps; "
          f"{n['lockstep_episodes_per_task']} episodes per task per evaluation run in lockstep")
    for k, v in est.items():
        print(f"  {k:26s} {v / 60:7.1f} min")
    return 0


if __name__ == "__main__":
    sys.exit(main())
