# Two nodes x 8 GPUs. Run on EVERY node, changing only --machine_rank (0 on the head node):
#   accelerate launch --config_file jobs/accelerate/2node_8gpu.yaml --machine_rank 0 \
#       --main_process_ip HEAD_HOST -m scr_ft.train --config jobs/train_paper.yaml \
#       --data manifests/scr_ft_mix --output-dir /shared/runs/scr_ft --gpus 8 --nodes 2 --resume latest
# --output-dir must be on a filesystem every node sees (each rank writes its RNG into the checkpoint).
# --gpus 8 --nodes 2 makes the run check that 16 processes joined.
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 2
machine_rank: 0
main_process_ip: HEAD_HOST
main_process_port: 29500
num_processes: 16         # total over all nodes
gpu_ids: all
mixed_precision: bf16
main_training_function: main
rdzv_backend: c10d
same_network: true
use_cpu: false
