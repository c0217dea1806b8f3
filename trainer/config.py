"""Run configurations of the SFT and GRPO stages (S4, Table S1) and their YAML loader.

Every option is a dataclass field with a ``help`` text, in the style of TRL's
``GRPOConfig``; the shipped YAML files under ``trainer/configs/`` hold the paper's
values. Loading rejects unknown keys and values of the wrong type with an error that
names the file, the key and the value, so a typo never silently falls back to a
default. This module imports nothing heavier than PyYAML (no torch, no JAX).
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import yaml

CONFIG_DIR = Path(__file__).with_name("configs")


def _f(default: Any, help: str, **kw: Any) -> Any:
    if isinstance(default, list | dict):
        return field(default_factory=lambda d=default: type(d)(d), metadata={"help": help}, **kw)
    return field(default=default, metadata={"help": help}, **kw)


@dataclass
class SFTRunConfig:
    """Full-parameter SFT on the final assistant turn (S4, Table S1)."""

    model_name_or_path: str = _f("", "Causal LM directory (e.g. Qwen3-0.6B) loaded with from_pretrained.")
    train_file: str = _f("", "JSONL of chat records written by `python -m trainer data sft` (train split).")
    eval_file: str = _f("", "JSONL of the validation split (5 %, stratified).")
    output_dir: str = _f("runs/sft", "Where checkpoints, the best model and the manifest are written.")
    max_length: int = _f(6144, "Token limit of a whole chat. Longer records are an error (never truncated).")
    learning_rate: float = _f(1e-5, "AdamW peak learning rate.")
    num_train_epochs: float = _f(3.0, "Number of epochs.")
    max_steps: int = _f(-1, "Stop after this many optimizer steps (-1: run all epochs).")
    per_device_train_batch_size: int = _f(1, "Sequences per device per micro-batch.")
    per_device_eval_batch_size: int = _f(1, "Sequences per device per evaluation batch.")
    gradient_accumulation_steps: int = _f(8, "Micro-batches per optimizer step.")
    warmup_ratio: float = _f(0.03, "Fraction of the optimizer steps used for linear warm-up.")
    lr_scheduler_type: str = _f("linear", "transformers scheduler name after warm-up.")
    weight_decay: float = _f(0.01, "AdamW weight decay.")
    max_grad_norm: float = _f(1.0, "Gradient clipping norm.")
    eval_steps: int = _f(50, "Evaluate the validation loss every this many optimizer steps.")
    save_steps: int = _f(50, "Save a checkpoint every this many optimizer steps (a multiple of eval_steps).")
    save_total_limit: int | None = _f(None, "Keep at most this many checkpoints (the best is always kept).")
    logging_steps: int = _f(10, "Log the training loss every this many steps.")
    bf16: bool | None = _f(None, "bf16 mixed precision; null: on when a CUDA GPU is present.")
    gradient_checkpointing: bool = _f(False, "Trade compute for memory in the backward pass.")
    seed: int = _f(42, "Training seed (data order, dropout).")
    enable_thinking: bool = _f(False, "Passed to the chat template (Qwen3: false renders an empty think block).")
    report_to: str = _f("none", "transformers report_to (none, tensorboard, wandb, ...).")
    dataloader_num_workers: int = _f(0, "DataLoader worker processes.")


@dataclass
class GRPORunConfig:
    """Physics-informed GRPO from the selected SFT model (S4, Table S1)."""

    model_name_or_path: str = _f("", "The selected SFT model directory.")
    train_file: str = _f("", "JSONL prompt pool written by `python -m trainer data grpo` (seed 91001).")
    validation_file: str = _f("", "JSONL of the held-out validation cases (`python -m trainer data validation`).")
    output_dir: str = _f("runs/grpo", "Where checkpoints, the selected policy and the manifest are written.")
    reward_server: list[str] = _f(["127.0.0.1:50051"], "Reward server address(es) host:port.")
    reward_timeout_s: float = _f(60.0, "Deadline of one scoring RPC in s.")
    reward_retries: int = _f(5, "Attempts per scoring call before the run stops with a checkpoint.")
    reward_retry_backoff_s: float = _f(2.0, "First back-off between attempts in s (doubles each time).")
    # Sampling (S4)
    num_generations: int = _f(4, "Completions per prompt (G).")
    per_device_train_batch_size: int = _f(4, "Completions per micro-batch on each rank.")
    gradient_accumulation_steps: int = _f(4, "Micro-batches per optimizer step; prompts per rank and step = "
                                          "per_device_train_batch_size * gradient_accumulation_steps / num_generations.")
    temperature: float = _f(0.9, "Sampling temperature.")
    top_p: float = _f(0.95, "Nucleus sampling.")
    top_k: int = _f(50, "Top-k sampling.")
    max_completion_length: int = _f(64, "Completion token limit; a completion that reaches it is truncated (R_fmt = 0).")
    max_prompt_length: int = _f(6144, "Prompt token limit. The data command drops whole demonstrations to fit; "
                                      "a longer prompt here is an error.")
    # Optimisation
    learning_rate: float = _f(1e-5, "Peak learning rate after warm-up.")
    min_learning_rate: float = _f(1e-6, "Learning rate reached by the cosine at max_steps.")
    warmup_steps: int = _f(50, "Linear warm-up steps.")
    max_steps: int = _f(800, "Optimizer steps.")
    weight_decay: float = _f(0.0, "AdamW weight decay.")
    max_grad_norm: float = _f(1.0, "Gradient clipping norm.")
    epsilon: float = _f(0.2, "PPO clip range of the probability ratio.")
    # TRL defaults that changed across versions, all explicit.
    beta: float = _f(0.10, "Initial KL coefficient (adapted by the KL callback).")
    loss_type: str = _f("bnpo", "TRL loss aggregation; bnpo = sum over tokens / tokens in the micro-batch, "
                                "i.e. eq. S10b when a micro-batch holds one group of G completions.")
    scale_rewards: str = _f("group", "Advantage scaling: group standard deviation (S11).")
    num_iterations: int = _f(1, "Policy epochs per rollout (1, Table S1).")
    importance_sampling_level: str = _f("token", "Token-level ratios (S10c).")
    mask_truncated_completions: bool = _f(False, "Keep truncated completions in the loss (they carry R_fmt = 0).")
    # Adaptive KL (S4)
    kl_ema_coef: float = _f(0.10, "EMA coefficient of the measured KL.")
    kl_adjust_every: int = _f(10, "Adjust beta every this many steps.")
    kl_high: float = _f(0.10, "Multiply beta by kl_factor when the EMA is above this.")
    kl_low: float = _f(0.025, "Divide beta by kl_factor when the EMA is below this.")
    kl_target: float = _f(0.05, "Target KL (recorded; the band [kl_low, kl_high] brackets it).")
    kl_factor: float = _f(1.5, "Multiplicative beta step.")
    beta_min: float = _f(0.02, "Lower bound of beta.")
    beta_max: float = _f(1.0, "Upper bound of beta.")
    kl_emergency: float = _f(0.20, "EMA level that counts towards the emergency stop.")
    kl_emergency_steps: int = _f(25, "Consecutive steps above kl_emergency that save a checkpoint and stop.")
    # Policy parameterisation
    use_lora: bool = _f(True, "Train a LoRA adapter (false: full parameters).")
    quantization: str = _f("none", "Base weights: none (bf16 LoRA, default) or nf4 (4-bit QLoRA, GPU only).")
    lora_r: int = _f(16, "LoRA rank.")
    lora_alpha: int = _f(32, "LoRA scaling.")
    lora_dropout: float = _f(0.0, "LoRA dropout.")
    lora_target_modules: list[str] = _f(["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"],
                                        "Modules that get adapters.")
    # Validation and checkpoints
    validation_steps: int = _f(50, "Greedy validation before training and every this many steps.")
    validation_batch_size: int = _f(8, "Prompts per greedy generation batch on each rank.")
    validation_max_cases: int | None = _f(None, "Use only the first N validation cases (smoke runs).")
    save_steps: int = _f(50, "Resumable checkpoint every this many steps.")
    save_total_limit: int | None = _f(None, "Keep at most this many checkpoints.")
    logging_steps: int = _f(1, "Must be 1: the KL callback reads each step's KL from the logs.")
    # Generation backend
    use_vllm: bool | None = _f(None, "Generate with vLLM; null: when vLLM is installed and a CUDA GPU is present.")
    vllm_mode: str = _f("server", "server (a `trl vllm-serve` process on its own GPU) or colocate.")
    vllm_server_host: str = _f("127.0.0.1", "Host of `trl vllm-serve`.")
    vllm_server_port: int = _f(8000, "Port of `trl vllm-serve`.")
    vllm_gpu_memory_utilization: float = _f(0.3, "vLLM memory share in colocate mode.")
    bf16: bool | None = _f(None, "bf16 compute; null: on when a CUDA GPU is present.")
    gradient_checkpointing: bool = _f(False, "Trade compute for memory in the backward pass.")
    seed: int = _f(91001, "Training seed (prompt order, sampling).")
    enable_thinking: bool = _f(False, "Passed to the chat template.")
    report_to: str = _f("none", "transformers report_to.")

    def __post_init__(self) -> None:
        _check_choice(self, "quantization", ("none", "nf4"))
        _check_choice(self, "vllm_mode", ("server", "colocate"))
        _check_choice(self, "scale_rewards", ("group", "batch", "none"))
        if self.logging_steps != 1:
            raise ValueError(f"GRPORunConfig.logging_steps must be 1 (the KL callback reads every step), "
                             f"got {self.logging_steps!r}")
        if (self.per_device_train_batch_size * self.gradient_accumulation_steps) % self.num_generations:
            raise ValueError(
                "GRPORunConfig: per_device_train_batch_size * gradient_accumulation_steps "
                f"({self.per_device_train_batch_size} * {self.gradient_accumulation_steps}) must be a multiple "
                f"of num_generations ({self.num_generations})")
        if not 0 < self.beta_min <= self.beta <= self.beta_max:
            raise ValueError(f"GRPORunConfig.beta must lie in [beta_min, beta_max] = "
                             f"[{self.beta_min}, {self.beta_max}], got {self.beta!r}")
        if self.quantization == "nf4" and not self.use_lora:
            raise ValueError("GRPORunConfig.quantization='nf4' needs use_lora=true (QLoRA)")

    @property
    def prompts_per_rank_per_step(self) -> int:
        return self.per_device_train_batch_size * self.gradient_accumulation_steps // self.num_generations


def _check_choice(cfg: Any, name: str, choices: tuple[str, ...]) -> None:
    value = getattr(cfg, name)
    if value not in choices:
        raise ValueError(f"{type(cfg).__name__}.{name} must be one of {choices}, got {value!r}")


C = TypeVar("C")


def _accepts(tp: Any, value: Any) -> bool:
    """A small runtime check of the annotation types used above."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(a, value) for a in typing.get_args(tp))
    if tp is type(None):
        return value is None
    if origin is list:
        (item,) = typing.get_args(tp)
        return isinstance(value, list) and all(_accepts(item, v) for v in value)
    if tp is float:
        return isinstance(value, int | float) and not isinstance(value, bool)
    if tp is int:
        return isinstance(value, int) and not isinstance(value, bool)
    return isinstance(value, tp)


def config_from_dict(cls: type[C], data: dict[str, Any], source: str = "<dict>") -> C:
    """Builds ``cls`` from a mapping; unknown keys and wrong types raise ``ValueError``."""
    if not isinstance(data, dict):
        raise ValueError(f"{source}: expected a mapping of option names to values, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    unknown = sorted(set(data) - set(names))
    if unknown:
        raise ValueError(f"{source}: unknown option(s) {unknown} for {cls.__name__}; valid options: {names}")
    values = {}
    for key, value in data.items():
        if key == "reward_server" and isinstance(value, str):
            value = [value]
        if isinstance(value, int) and not isinstance(value, bool) and hints[key] is float:
            value = float(value)
        if isinstance(value, str) and hints[key] in (float, float | None):
            try:  # YAML 1.1 reads 1e-5 as a string
                value = float(value)
            except ValueError:
                pass
        if not _accepts(hints[key], value):
            raise ValueError(f"{source}: option {key!r} must be {hints[key]}, got {value!r}")
        values[key] = value
    return cls(**values)


def load_config(cls: type[C], path: str | Path, overrides: dict[str, Any] | None = None) -> C:
    """Reads a YAML file into ``cls``; ``overrides`` (e.g. from ``--set key=value``) win."""
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"config file not found: {path}")
    data = yaml.safe_load(path.read_text()) or {}
    if not isinstance(data, dict):
        raise ValueError(f"{path}: expected a mapping at the top level")
    data.update(overrides or {})
    return config_from_dict(cls, data, source=str(path))


def parse_overrides(items: list[str] | None) -> dict[str, Any]:
    """``["max_steps=2", "reward_server=[a:1, b:2]"]`` -> values parsed as YAML scalars."""
    out: dict[str, Any] = {}
    for item in items or []:
        if "=" not in item:
            raise ValueError(f"--set expects key=value, got {item!r}")
        key, raw = item.split("=", 1)
        out[key.strip()] = yaml.safe_load(raw)
    return out


def config_to_dict(cfg: Any) -> dict[str, Any]:
    return dataclasses.asdict(cfg)
