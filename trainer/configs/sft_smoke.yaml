# CPU smoke run: a few steps on a small data set (python -m trainer data sft --fopdt 8 --sopdt 8 ...).
model_name_or_path: runs/tiny_model
train_file: runs/smoke/data/sft_train.jsonl
eval_file: runs/smoke/data/sft_eval.jsonl
output_dir: runs/smoke/sft
max_length: 8192
learning_rate: 1.0e-4
num_train_epochs: 1
max_steps: 4
per_device_train_batch_size: 1
gradient_accumulation_steps: 2
warmup_ratio: 0.0
eval_steps: 2
save_steps: 2
logging_steps: 1
bf16: false
seed: 42
