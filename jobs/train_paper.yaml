# The SCR-FT paper's fine-tuning recipe as a TrainConfig file (every key is a `scr-ft train` flag).
#   scr-ft train --config jobs/train_paper.yaml --data manifests/scr_ft_mix --output-dir runs/scr_ft --gpus 2
# Flags given on the command line override these values; an unknown key is an error.
pretrained: stable-diffusion-v1-5/stable-diffusion-v1-5
max_steps: 5000          # one pass of the paper's schedule
batch_size: 512          # GLOBAL: split over all processes, then micro-batches x gradient accumulation
learning_rate: 1.0e-4
resolution: 256          # latents 4 x 32 x 32
lr_scheduler: constant   # the paper does not state a schedule; constant, no warmup
max_grad_norm: 1.0
mixed_precision: bf16
cache_latents: true      # VAE + CLIP once per row instead of every step (~1/3 of the step's FLOPs)
num_workers: 4
checkpoint_every: 500
checkpoints_total_limit: 3
