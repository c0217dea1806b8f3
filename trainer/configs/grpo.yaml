# PI-GRPO from the selected SFT model (paper S4, Table S1), 5 training ranks.
# Every TRL default that changed across versions is set explicitly here.
model_name_or_path: runs/sft/best
train_file: runs/data/grpo_prompts.jsonl      # >= 16,000 distinct processes (seed 91001)
validation_file: runs/data/validation.jsonl   # 100 FOPDT + 100 SOPDT held-out cases
output_dir: runs/grpo
reward_server: ["127.0.0.1:50051"]
reward_timeout_s: 60.0
reward_retries: 5
reward_retry_backoff_s: 2.0
# sampling: 4 prompts x 4 completions per rank and step, micro-batches of 4 completions
num_generations: 4
per_device_train_batch_size: 4
gradient_accumulation_steps: 4
temperature: 0.9
top_p: 0.95
top_k: 50
max_completion_length: 64
max_prompt_length: 6144
# optimisation: warm-up to 1e-5 over 50 steps, cosine to 1e-6 at step 800
learning_rate: 1.0e-5
min_learning_rate: 1.0e-6
warmup_steps: 50
max_steps: 800
weight_decay: 0.0
max_grad_norm: 1.0
epsilon: 0.2
beta: 0.10
loss_type: bnpo
scale_rewards: group
num_iterations: 1
importance_sampling_level: token
mask_truncated_completions: false
# adaptive KL
kl_ema_coef: 0.10
kl_adjust_every: 10
kl_high: 0.10
kl_low: 0.025
kl_target: 0.05
kl_factor: 1.5
beta_min: 0.02
beta_max: 1.0
kl_emergency: 0.20
kl_emergency_steps: 25
# policy: plain bf16 LoRA (set quantization: nf4 for 4-bit QLoRA)
use_lora: true
quantization: none
lora_r: 16
lora_alpha: 32
lora_dropout: 0.0
lora_target_modules: [q_proj, k_proj, v_proj, o_proj, gate_proj, up_proj, down_proj]
# validation and checkpoints
validation_steps: 50
validation_batch_size: 8
validation_max_cases: null
save_steps: 50
save_total_limit: null
logging_steps: 1
# generation backend: vLLM server on its own GPU (the launcher starts `trl vllm-serve`)
use_vllm: null                # null: vLLM when installed and a GPU is present
vllm_mode: server
vllm_server_host: 127.0.0.1
vllm_server_port: 8000
vllm_gpu_memory_utilization: 0.3
bf16: true
gradient_checkpointing: false
seed: 91001
enable_thinking: false
report_to: none
