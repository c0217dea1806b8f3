# Full-parameter SFT of Qwen3-0.6B (paper S4, Table S1). Paths are filled in by the
# launcher or with --set key=value.
model_name_or_path: Qwen/Qwen3-0.6B      # a local directory with the weights
train_file: runs/data/sft_train.jsonl
eval_file: runs/data/sft_eval.jsonl
output_dir: runs/sft
max_length: 6144
learning_rate: 1.0e-5
num_train_epochs: 3
max_steps: -1
per_device_train_batch_size: 1
per_device_eval_batch_size: 1
gradient_accumulation_steps: 8
warmup_ratio: 0.03
lr_scheduler_type: linear
weight_decay: 0.01
max_grad_norm: 1.0
eval_steps: 50
save_steps: 50
save_total_limit: null
logging_steps: 10
bf16: true
gradient_checkpointing: false
seed: 42
enable_thinking: false
report_to: none
dataloader_num_workers: 0
