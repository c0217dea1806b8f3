"""Physics-informed GRPO with TRL's ``GRPOTrainer`` (S4, Table S1).

Wiring:

* policy: the selected SFT model, a plain bf16 LoRA adapter by default (``quantization:
  nf4`` for 4-bit QLoRA on a GPU); validation and export use the very same weights in
  the same precision, and the export is the adapter plus the base it was validated on;
* data: first-turn prompts from the seeded pool of ``python -m trainer data grpo``;
  process and current gains travel as dataset columns to the reward function;
* reward: ``reward_server.trl_reward.PIDRewardFunction`` (one batched RPC per rank and
  generation batch), wrapped in :class:`RetryingReward` (bounded retries, then a
  resumable checkpoint and a clear error);
* KL: :class:`trainer.kl_control.AdaptiveKLCallback` adapts ``trainer.beta``;
* validation and selection: :class:`trainer.validation.ValidationCallback`.

This module never imports JAX.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

from transformers import TrainerCallback
from trl import GRPOConfig, GRPOTrainer

from trainer.config import GRPORunConfig, config_to_dict
from trainer.kl_control import (
    AdaptiveKLCallback,
    AdaptiveKLController,
    KLRule,
    load_state as load_kl_state,
    save_state as save_kl_state,
)
from trainer.records import PROCESS_COLUMNS, file_sha256, preflight_lengths, read_jsonl
from trainer.selection import load_state as load_selection, save_state as save_selection

log = logging.getLogger("trainer.grpo")
MANIFEST = "training_manifest.json"
EXIT_REWARD_OUTAGE = 3


class RewardServerUnavailable(RuntimeError):
    """The reward server did not answer within the configured retries."""


class RetryingReward:
    """A TRL reward function that retries a failing inner call a bounded number of times.

    Picklable (it keeps only the inner callable and numbers) and named, as TRL expects.
    After ``retries`` failed attempts it raises :class:`RewardServerUnavailable`; the
    GRPO runner then saves a resumable checkpoint and stops.
    """

    def __init__(self, inner, retries: int = 5, backoff_s: float = 2.0, name: str = "pid_reward"):
        if retries < 1:
            raise ValueError(f"RetryingReward.retries must be >= 1, got {retries!r}")
        self.inner = inner
        self.retries = retries
        self.backoff_s = backoff_s
        self.__name__ = name
        self.seconds = 0.0  # wall time spent in scoring, for the step timing split
        self.calls: list[dict] = []  # per call: number of completions and the prompt ids (last 64 calls)

    def __call__(self, prompts=None, completions=None, completion_ids=None, **kwargs) -> list[float]:
        t0 = time.perf_counter()
        try:
            out = call_with_retries(
                lambda: self.inner(prompts=prompts, completions=completions, completion_ids=completion_ids,
                                   **kwargs), self.retries, self.backoff_s, "reward call")
        finally:
            self.seconds += time.perf_counter() - t0
        self.calls = (self.calls + [{"n": len(completions), "ids": list(kwargs.get("id") or [])}])[-64:]
        return out


def call_with_retries(fn, retries: int, backoff_s: float, what: str):
    """``fn()`` with up to ``retries`` attempts and doubling back-off; then RewardServerUnavailable."""
    delay, err = backoff_s, None
    for attempt in range(1, retries + 1):
        try:
            return fn()
        except Exception as exc:  # grpc.RpcError, connection errors, timeouts alike
            err = exc
            log.warning("%s failed (attempt %d/%d): %s", what, attempt, retries, exc)
            if attempt < retries:
                time.sleep(delay)
                delay *= 2
    raise RewardServerUnavailable(f"reward server did not answer after {retries} attempts: {err!r}") from err


def end_token_ids(tokenizer, model=None) -> list[int]:
    """Ids that end a completion normally: the tokenizer's and the generation config's EOS."""
    ids = {tokenizer.eos_token_id} - {None}
    gen = getattr(getattr(model, "generation_config", None), "eos_token_id", None)
    if gen is not None:
        ids |= set(gen if isinstance(gen, list) else [gen])
    return sorted(ids)


def make_reward_function(cfg: GRPORunConfig, tokenizer, model=None) -> RetryingReward:
    from reward_server.trl_reward import PIDRewardFunction

    address = cfg.reward_server if len(cfg.reward_server) > 1 else cfg.reward_server[0]
    inner = PIDRewardFunction(address, timeout=cfg.reward_timeout_s, max_completion_length=cfg.max_completion_length,
                              eos_token=end_token_ids(tokenizer, model))
    return RetryingReward(inner, retries=cfg.reward_retries, backoff_s=cfg.reward_retry_backoff_s)


def make_score_fn(cfg: GRPORunConfig):
    """Validation scoring: ``RewardClient.score`` with the same bounded retries."""
    from reward_server.client import RewardClient

    client = RewardClient(cfg.reward_server if len(cfg.reward_server) > 1 else cfg.reward_server[0],
                          timeout=cfg.reward_timeout_s)

    def score(**cols):
        return call_with_retries(lambda: client.score(**cols), cfg.reward_retries, cfg.reward_retry_backoff_s,
                                 "validation scoring")

    return score


class StepTimer(TrainerCallback):
    """Wall time of each optimizer step, from its first micro-batch to its end (validation excluded)."""

    def __init__(self) -> None:
        self.begin: dict[int, float] = {}
        self.seconds: dict[int, float] = {}

    def on_step_begin(self, args, state, control, **kwargs):
        self.begin.setdefault(state.global_step + 1, time.perf_counter())
        return control

    def on_step_end(self, args, state, control, **kwargs):
        if state.global_step in self.begin:
            self.seconds[state.global_step] = time.perf_counter() - self.begin[state.global_step]
        return control


class PIDGRPOTrainer(GRPOTrainer):
    """``GRPOTrainer`` plus per-step timing and the KL/selection state in checkpoints."""

    kl_callback: AdaptiveKLCallback | None = None
    validation_callback: Any = None
    step_timer: StepTimer | None = None

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.timings: dict[str, list[float]] = defaultdict(list)
        self.generated: list[list[str]] = []  # decoded completions of each generation batch

    def _generate(self, prompts: list):
        t0 = time.perf_counter()
        out = super()._generate(prompts)
        self.timings["generation_s"].append(time.perf_counter() - t0)
        completion_ids = out[1]
        self.generated.append(self.processing_class.batch_decode(completion_ids, skip_special_tokens=True))
        self.generated = self.generated[-8:]
        return out

    def _calculate_rewards(self, inputs, prompts, completions, completion_ids_list):
        t0 = time.perf_counter()
        out = super()._calculate_rewards(inputs, prompts, completions, completion_ids_list)
        self.timings["reward_s"].append(time.perf_counter() - t0)
        return out

    def _save_checkpoint(self, model, trial):
        super()._save_checkpoint(model, trial)
        if self.args.should_save:
            folder = Path(self._get_output_dir(trial=trial)) / f"checkpoint-{self.state.global_step}"
            if self.kl_callback is not None:
                save_kl_state(self.kl_callback.controller, folder)
            if self.validation_callback is not None:
                save_selection(self.validation_callback.selector, folder)

    def _load_optimizer_and_scheduler(self, checkpoint):
        super()._load_optimizer_and_scheduler(checkpoint)
        if checkpoint is None:
            return
        if self.kl_callback is not None:
            restored = load_kl_state(checkpoint)
            self.kl_callback.controller.state = restored.state
            self.beta = restored.beta
        if self.validation_callback is not None and (Path(checkpoint) / "selection.json").is_file():
            self.validation_callback.selector = load_selection(checkpoint)

    def save_emergency_checkpoint(self) -> str:
        folder = Path(self.args.output_dir) / f"checkpoint-{self.state.global_step}"
        if not (folder / "trainer_state.json").is_file():
            self._save_checkpoint(self.model, trial=None)
        return str(folder)


def _use_bf16(flag: bool | None) -> bool:
    import torch

    return torch.cuda.is_available() if flag is None else bool(flag)


def load_prompt_pool(path: str, what: str) -> list[dict]:
    recs = read_jsonl(path)
    if not recs:
        raise ValueError(f"{what} file {path} holds no records")
    for i, r in enumerate(recs):
        missing = [c for c in ("prompt", *PROCESS_COLUMNS) if c not in r]
        if missing:
            raise ValueError(f"{path} record {i} (id {r.get('id')!r}) lacks column(s) {missing}")
    return recs


def resolve_use_vllm(cfg: GRPORunConfig) -> bool:
    """``use_vllm: null`` means vLLM when it is installed and a GPU is present."""
    import importlib.util

    import torch

    available = importlib.util.find_spec("vllm") is not None and torch.cuda.is_available()
    if cfg.use_vllm and not available:
        raise RuntimeError("GRPORunConfig.use_vllm is true but vLLM or a CUDA GPU is missing "
                           "(pip install '.[gpu]', or set use_vllm: false)")
    return available if cfg.use_vllm is None else bool(cfg.use_vllm)


def grpo_args(cfg: GRPORunConfig, bf16: bool) -> GRPOConfig:
    import torch

    vllm = {}
    if resolve_use_vllm(cfg):
        vllm = dict(use_vllm=True, vllm_mode=cfg.vllm_mode, vllm_server_host=cfg.vllm_server_host,
                    vllm_server_port=cfg.vllm_server_port,
                    vllm_gpu_memory_utilization=cfg.vllm_gpu_memory_utilization)
    return GRPOConfig(
        output_dir=cfg.output_dir,
        learning_rate=cfg.learning_rate,
        lr_scheduler_type="cosine_with_min_lr",
        lr_scheduler_kwargs={"min_lr": cfg.min_learning_rate},
        warmup_steps=cfg.warmup_steps,
        max_steps=cfg.max_steps,
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        gradient_accumulation_steps=cfg.gradient_accumulation_steps,
        num_generations=cfg.num_generations,
        max_completion_length=cfg.max_completion_length,
        temperature=cfg.temperature,
        top_p=cfg.top_p,
        top_k=cfg.top_k,
        beta=cfg.beta,
        loss_type=cfg.loss_type,
        scale_rewards=cfg.scale_rewards,
        num_iterations=cfg.num_iterations,
        epsilon=cfg.epsilon,
        importance_sampling_level=cfg.importance_sampling_level,
        mask_truncated_completions=cfg.mask_truncated_completions,
        chat_template_kwargs={"enable_thinking": cfg.enable_thinking},
        logging_steps=cfg.logging_steps,
        save_strategy="steps",
        save_steps=cfg.save_steps,
        save_total_limit=cfg.save_total_limit,
        bf16=bf16,
        use_cpu=not torch.cuda.is_available(),
        seed=cfg.seed,
        data_seed=cfg.seed,
        report_to=cfg.report_to,
        remove_unused_columns=False,
        shuffle_dataset=True,
        log_completions=False,
        **({"gradient_checkpointing": True} if cfg.gradient_checkpointing else {}),
        **vllm,
    )


def load_policy(cfg: GRPORunConfig, bf16: bool):
    """The SFT model and tokenizer, and the peft config (None for full-parameter GRPO)."""
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    tokenizer = AutoTokenizer.from_pretrained(cfg.model_name_or_path)
    kwargs: dict[str, Any] = {"dtype": torch.bfloat16 if bf16 else torch.float32}
    if cfg.quantization == "nf4":
        if not torch.cuda.is_available():
            raise RuntimeError("quantization='nf4' (QLoRA) needs a CUDA GPU and bitsandbytes")
        from transformers import BitsAndBytesConfig

        kwargs["quantization_config"] = BitsAndBytesConfig(
            load_in_4bit=True, bnb_4bit_quant_type="nf4", bnb_4bit_compute_dtype=torch.bfloat16,
            bnb_4bit_use_double_quant=False)
    model = AutoModelForCausalLM.from_pretrained(cfg.model_name_or_path, **kwargs)
    peft_config = None
    if cfg.use_lora:
        from peft import LoraConfig

        peft_config = LoraConfig(r=cfg.lora_r, lora_alpha=cfg.lora_alpha, lora_dropout=cfg.lora_dropout,
                                 target_modules=list(cfg.lora_target_modules), task_type="CAUSAL_LM")
    return model, tokenizer, peft_config


def build_trainer(cfg: GRPORunConfig, reward_fn=None, score_fn=None, world_size: int | None = None,
                  callbacks: list | None = None):
    """A ready :class:`PIDGRPOTrainer` with the KL and validation callbacks bound."""
    from datasets import Dataset

    from trainer.validation import ValidationCallback

    for name in ("model_name_or_path", "train_file", "validation_file"):
        if not getattr(cfg, name):
            raise ValueError(f"GRPORunConfig.{name} is required")
    bf16 = _use_bf16(cfg.bf16)
    model, tokenizer, peft_config = load_policy(cfg, bf16)
    pool = load_prompt_pool(cfg.train_file, "prompt pool")
    val = load_prompt_pool(cfg.validation_file, "validation pool")[: cfg.validation_max_cases]
    for recs, what in ((pool, "training prompt"), (val, "validation prompt")):
        preflight_lengths(tokenizer, [r["prompt"] for r in recs], cfg.max_prompt_length, add_generation_prompt=True,
                          enable_thinking=cfg.enable_thinking, ids=[r.get("id") for r in recs], what=what)
    world = world_size or int(os.environ.get("WORLD_SIZE", "1"))
    needed = cfg.max_steps * world * cfg.prompts_per_rank_per_step
    distinct = len({tuple(repr(r[c]) for c in ("system", "k", "t", "tau1", "tau2", "theta")) for r in pool})
    if distinct < needed:
        raise ValueError(f"prompt pool {cfg.train_file} holds {distinct} distinct processes but {cfg.max_steps} steps "
                         f"x {world} ranks x {cfg.prompts_per_rank_per_step} prompts consume {needed}: build a larger "
                         "pool (python -m trainer data grpo --fopdt N --sopdt N)")
    keep = ("prompt", *PROCESS_COLUMNS, "id")
    dataset = Dataset.from_list([{k: r.get(k) for k in keep} for r in pool])

    reward_fn = reward_fn or make_reward_function(cfg, tokenizer, model)
    score_fn = score_fn or make_score_fn(cfg)
    kl_cb = AdaptiveKLCallback(AdaptiveKLController(cfg.beta, KLRule(
        ema_coef=cfg.kl_ema_coef, adjust_every=cfg.kl_adjust_every, high=cfg.kl_high, low=cfg.kl_low,
        factor=cfg.kl_factor, beta_min=cfg.beta_min, beta_max=cfg.beta_max, emergency=cfg.kl_emergency,
        emergency_steps=cfg.kl_emergency_steps)))
    val_cb = ValidationCallback(val, score_fn, every=cfg.validation_steps, max_new_tokens=cfg.max_completion_length,
                                batch_size=cfg.validation_batch_size, enable_thinking=cfg.enable_thinking)
    timer = StepTimer()
    trainer = PIDGRPOTrainer(model=model, reward_funcs=[reward_fn], args=grpo_args(cfg, bf16), train_dataset=dataset,
                             processing_class=tokenizer, peft_config=peft_config, callbacks=[timer, kl_cb, val_cb, *(callbacks or [])])
    trainer.kl_callback, trainer.validation_callback, trainer.step_timer = kl_cb, val_cb, timer
    kl_cb.bind(lambda b: setattr(trainer, "beta", b))
    val_cb.bind(lambda: trainer.model, tokenizer, lambda: kl_cb.controller.state.ema)
    return trainer


def step_timing(trainer: PIDGRPOTrainer) -> dict[str, float]:
    """Mean seconds per optimizer step: generation, reward, and update (the rest of the step:
    reference and old log-probabilities, forward/backward, optimizer)."""
    steps = max(len(trainer.step_timer.seconds), 1)
    gen = sum(trainer.timings["generation_s"]) / steps
    rew = sum(trainer.timings["reward_s"]) / steps
    total = sum(trainer.step_timer.seconds.values()) / steps
    return {"steps": len(trainer.step_timer.seconds), "step_s": total, "generation_s": gen, "reward_s": rew,
            "update_s": max(total - gen - rew, 0.0)}


def _export(trainer: PIDGRPOTrainer, cfg: GRPORunConfig, started: float, stopped: str) -> dict:
    sel = trainer.validation_callback.selector
    best = sel.best
    out = Path(cfg.output_dir)
    if best is None or best.step == 0:
        policy = {"kind": "sft", "model": cfg.model_name_or_path}
    else:
        policy = {"kind": "lora" if cfg.use_lora else "full", "path": str(out / "selected"),
                  "base_model": cfg.model_name_or_path}
    policy["precision"] = {"none": "bf16" if trainer.args.bf16 else "float32", "nf4": "nf4 base + bf16 LoRA"}[
        cfg.quantization]
    policy["note"] = ("no GRPO checkpoint beat the step-0 SFT model; deploy the SFT model as validated"
                      if policy["kind"] == "sft" else
                      "validated with exactly these weights and this precision: load the base in the same "
                      "precision and apply the adapter, do not merge into a different dtype")
    manifest = {
        "stage": "grpo",
        "selected_step": None if best is None else best.step,
        "policy": policy,
        "selection": sel.to_json(),
        "stopped": stopped,
        "global_step": trainer.state.global_step,
        "kl": trainer.kl_callback.controller.to_json()["state"],
        "timing_per_step": step_timing(trainer),
        "validation_seconds": trainer.validation_callback.seconds,
        "data": {"train_file": cfg.train_file, "train_sha256": file_sha256(cfg.train_file),
                 "validation_file": cfg.validation_file, "validation_sha256": file_sha256(cfg.validation_file)},
        "config": config_to_dict(cfg),
        "wall_time_s": time.perf_counter() - started,
    }
    if trainer.is_world_process_zero():
        out.mkdir(parents=True, exist_ok=True)
        (out / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
        save_selection(sel, out)
    return manifest


def run_grpo(cfg: GRPORunConfig, resume_from_checkpoint: str | bool | None = None, *, reward_fn=None,
             score_fn=None, callbacks: list | None = None) -> dict:
    """Trains; on a reward-server outage saves a resumable checkpoint and raises; returns the manifest."""
    started = time.perf_counter()
    trainer = build_trainer(cfg, reward_fn=reward_fn, score_fn=score_fn, callbacks=callbacks)
    try:
        trainer.train(resume_from_checkpoint=resume_from_checkpoint)
    except RewardServerUnavailable as exc:
        folder = trainer.save_emergency_checkpoint()
        _export(trainer, cfg, started, stopped=f"reward server outage at step {trainer.state.global_step}")
        raise RewardServerUnavailable(f"{exc}; resumable checkpoint: {folder} "
                                      f"(rerun with --resume {folder})") from exc
    stopped = "kl emergency" if trainer.kl_callback.stopped_by_emergency else "max_steps"
    manifest = _export(trainer, cfg, started, stopped)
    manifest["trainer"] = trainer  # not serialised: for callers that want to inspect the run
    return manifest
