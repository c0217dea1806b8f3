# accelerate launch config for the GRPO/SFT ranks on one 5-GPU box. The launcher sets
# --num_processes to the number of training GPUs it was given and CUDA_VISIBLE_DEVICES
# to those GPUs (the reward server and `trl vllm-serve` get their own devices).
compute_environment: LOCAL_MACHINE
distributed_type: MULTI_GPU
num_machines: 1
num_processes: 5
machine_rank: 0
main_training_function: main
mixed_precision: bf16
gpu_ids: all
rdzv_backend: static
same_network: true
use_cpu: false
downcast_bf16: 'no'
tpu_use_cluster: false
tpu_use_sudo: false
