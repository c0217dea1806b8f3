"""Full-parameter SFT with TRL's ``SFTTrainer`` (S4, Table S1).

Each chat is split into prompt (every turn before the target) and completion (the
final assistant turn), and ``completion_only_loss=True`` masks everything but the
completion, so intermediate feedback turns are context, never targets. Records longer
than ``max_length`` are rejected before training; nothing is truncated. Evaluation
and checkpoints run every ``eval_steps``; the checkpoint with the lowest validation
loss is restored at the end and saved as ``<output_dir>/best`` with a manifest.

This module never imports JAX.
"""

from __future__ import annotations

import json
import platform
import time
from pathlib import Path
from typing import Any

from trainer.config import SFTRunConfig, config_to_dict
from trainer.records import (
    check_chat,
    file_sha256,
    preflight_lengths,
    read_jsonl,
    to_prompt_completion,
)

MANIFEST = "training_manifest.json"


def _versions() -> dict[str, str]:
    import torch
    import transformers
    import trl

    return {"python": platform.python_version(), "torch": torch.__version__,
            "transformers": transformers.__version__, "trl": trl.__version__}


def load_chats(path: str, split: str) -> list[dict]:
    recs = read_jsonl(path)
    if not recs:
        raise ValueError(f"{split} file {path} holds no records")
    for i, r in enumerate(recs):
        check_chat(r, f"{path} record {i} (id {r.get('id')!r})")
    return recs


def _use_bf16(flag: bool | None) -> bool:
    import torch

    return torch.cuda.is_available() if flag is None else bool(flag)


def build_trainer(cfg: SFTRunConfig, callbacks: list | None = None):
    """Loads model, tokenizer and data and returns a ready ``SFTTrainer``."""
    import torch
    from datasets import Dataset
    from transformers import AutoModelForCausalLM, AutoTokenizer
    from trl import SFTConfig, SFTTrainer

    for name in ("model_name_or_path", "train_file", "eval_file"):
        if not getattr(cfg, name):
            raise ValueError(f"SFTRunConfig.{name} is required")
    if cfg.save_steps % cfg.eval_steps:
        raise ValueError(f"SFTRunConfig.save_steps ({cfg.save_steps}) must be a multiple of eval_steps "
                         f"({cfg.eval_steps}) to restore the best checkpoint")
    bf16 = _use_bf16(cfg.bf16)
    tokenizer = AutoTokenizer.from_pretrained(cfg.model_name_or_path)
    if tokenizer.chat_template is None:
        raise ValueError(f"tokenizer of {cfg.model_name_or_path} has no chat template")
    model = AutoModelForCausalLM.from_pretrained(
        cfg.model_name_or_path, dtype=torch.bfloat16 if bf16 else torch.float32)

    datasets = {}
    for split, path in (("train", cfg.train_file), ("eval", cfg.eval_file)):
        recs = load_chats(path, split)
        preflight_lengths(tokenizer, [r["messages"] for r in recs], cfg.max_length, add_generation_prompt=False,
                          enable_thinking=cfg.enable_thinking, ids=[r.get("id") for r in recs],
                          what=f"{split} record")
        datasets[split] = Dataset.from_list([to_prompt_completion(r, cfg.enable_thinking) for r in recs])

    args = SFTConfig(
        output_dir=cfg.output_dir,
        max_length=cfg.max_length,
        completion_only_loss=True,
        assistant_only_loss=False,
        packing=False,
        learning_rate=cfg.learning_rate,
        num_train_epochs=cfg.num_train_epochs,
        max_steps=cfg.max_steps,
        per_device_train_batch_size=cfg.per_device_train_batch_size,
        per_device_eval_batch_size=cfg.per_device_eval_batch_size,
        gradient_accumulation_steps=cfg.gradient_accumulation_steps,
        warmup_steps=cfg.warmup_ratio,  # transformers 5: a value < 1 is a ratio of the total steps
        lr_scheduler_type=cfg.lr_scheduler_type,
        weight_decay=cfg.weight_decay,
        max_grad_norm=cfg.max_grad_norm,
        eval_strategy="steps",
        eval_steps=cfg.eval_steps,
        save_strategy="steps",
        save_steps=cfg.save_steps,
        save_total_limit=cfg.save_total_limit,
        load_best_model_at_end=True,
        metric_for_best_model="eval_loss",
        greater_is_better=False,
        logging_steps=cfg.logging_steps,
        bf16=bf16,
        use_cpu=not torch.cuda.is_available(),
        seed=cfg.seed,
        data_seed=cfg.seed,
        report_to=cfg.report_to,
        dataloader_num_workers=cfg.dataloader_num_workers,
        **({"gradient_checkpointing": True} if cfg.gradient_checkpointing else {}),
    )
    return SFTTrainer(model=model, args=args, train_dataset=datasets["train"], eval_dataset=datasets["eval"],
                      processing_class=tokenizer, callbacks=callbacks)


def run_sft(cfg: SFTRunConfig, resume_from_checkpoint: str | bool | None = None) -> dict[str, Any]:
    """Trains, restores the best checkpoint, saves it to ``<output_dir>/best``; returns the manifest."""
    t0 = time.perf_counter()
    trainer = build_trainer(cfg)
    result = trainer.train(resume_from_checkpoint=resume_from_checkpoint)
    best_dir = Path(cfg.output_dir) / "best"
    trainer.save_model(str(best_dir))
    trainer.processing_class.save_pretrained(str(best_dir))
    evals = [h for h in trainer.state.log_history if "eval_loss" in h]
    manifest = {
        "stage": "sft",
        "model": str(best_dir),
        "base_model": cfg.model_name_or_path,
        "best_checkpoint": trainer.state.best_model_checkpoint,
        "best_eval_loss": trainer.state.best_metric,
        "global_step": trainer.state.global_step,
        "train_loss": result.training_loss,
        "eval_history": [{"step": h["step"], "eval_loss": h["eval_loss"]} for h in evals],
        "loss": "final assistant turn only (prompt-completion split, completion_only_loss)",
        "precision": "bf16" if trainer.args.bf16 else "float32",
        "data": {
            "train_file": cfg.train_file, "train_sha256": file_sha256(cfg.train_file),
            "train_records": len(trainer.train_dataset),
            "eval_file": cfg.eval_file, "eval_sha256": file_sha256(cfg.eval_file),
            "eval_records": len(trainer.eval_dataset),
        },
        "config": config_to_dict(cfg),
        "versions": _versions(),
        "wall_time_s": time.perf_counter() - t0,
    }
    data_manifest = Path(cfg.train_file).with_name("sft_manifest.json")
    if data_manifest.is_file():
        manifest["data"]["manifest"] = json.loads(data_manifest.read_text())
    if trainer.is_world_process_zero():
        (best_dir / MANIFEST).write_text(json.dumps(manifest, indent=1, default=str))
    return manifest
