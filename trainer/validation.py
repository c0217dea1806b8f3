"""Greedy validation of the policy on held-out cases, scored by the reward server.

Every rank generates for its own shard of the validation pool (``records[rank::world]``)
with the policy exactly as it is trained (same weights, same precision), sends the
shard's completions to the reward server in one batched call, and the per-case
columns are gathered across ranks before they are summarised (S4: Pass@1, mean
R_iae, mean reward, KL). The ``ValidationCallback`` runs this before the first step
and every ``validation_steps`` steps (on that step's log record) and keeps the selection of
:mod:`trainer.selection` up to date, saving the selected adapter.

No JAX here: scoring goes through ``reward_server.client``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from transformers import TrainerCallback

from trainer.records import PROCESS_COLUMNS
from trainer.selection import CheckpointSelector, ValidationSummary, summarize

log = logging.getLogger("trainer.validation")

SCORE_KEYS = ("success", "r_iae", "reward")


def _dist():
    import torch.distributed as dist

    if dist.is_available() and dist.is_initialized():
        return dist, dist.get_rank(), dist.get_world_size()
    return None, 0, 1


def generate_greedy(model, tokenizer, prompts: Sequence[list[dict]], max_new_tokens: int, batch_size: int,
                    enable_thinking: bool = False) -> tuple[list[str], list[bool]]:
    """Greedy completions and their truncation flags (no end-of-turn token within the limit)."""
    import torch

    eos_ids = {tokenizer.eos_token_id, tokenizer.pad_token_id} - {None}
    gen_eos = model.generation_config.eos_token_id
    if gen_eos is not None:
        eos_ids |= set(gen_eos if isinstance(gen_eos, list) else [gen_eos])
    texts, truncated = [], []
    old_side = tokenizer.padding_side
    tokenizer.padding_side = "left"
    was_training = model.training
    model.eval()
    device = next(model.parameters()).device
    try:
        for start in range(0, len(prompts), batch_size):
            chunk = [tokenizer.apply_chat_template(p, tokenize=False, add_generation_prompt=True,
                                                   enable_thinking=enable_thinking) for p in prompts[start:start + batch_size]]
            enc = tokenizer(chunk, return_tensors="pt", padding=True, add_special_tokens=False).to(device)
            with torch.no_grad():
                out = model.generate(**enc, do_sample=False, max_new_tokens=max_new_tokens,
                                     eos_token_id=sorted(eos_ids), pad_token_id=tokenizer.pad_token_id,
                                     temperature=None, top_p=None, top_k=None)
            for row in out[:, enc["input_ids"].shape[1]:].tolist():
                cut = next((i for i, t in enumerate(row) if t in eos_ids), None)
                ids = row if cut is None else row[:cut]
                texts.append(tokenizer.decode(ids, skip_special_tokens=True))
                truncated.append(cut is None and len(row) >= max_new_tokens)
    finally:
        tokenizer.padding_side = old_side
        if was_training:
            model.train()
    return texts, truncated


def score_completions(score_fn: Callable[..., dict], records: Sequence[dict], completions: Sequence[str],
                      truncated: Sequence[bool]) -> dict[str, list]:
    """One batched scoring call; returns the ``success``/``r_iae``/``reward`` columns."""
    cols = {c: [r[c] for r in records] for c in PROCESS_COLUMNS}
    prev = [float("nan") if v is None else v for v in cols.pop("prev_iae")]
    out = score_fn(**cols, prev_iae=prev, completion=list(completions), truncated=list(truncated))
    return {k: [v.item() if hasattr(v, "item") else v for v in out[k]] for k in SCORE_KEYS}


def validate(model, tokenizer, records: Sequence[dict], score_fn: Callable[..., dict], *, step: int, kl: float,
             max_new_tokens: int, batch_size: int, enable_thinking: bool = False,
             sent: list | None = None) -> ValidationSummary:
    """Validates on all ranks (each its shard) and returns the global summary (same on every rank).

    ``sent``, when given, receives this rank's completions as they were sent for scoring.
    """
    dist, rank, world = _dist()
    shard = list(records[rank::world])
    cols = {k: [] for k in SCORE_KEYS}
    if shard:
        texts, trunc = generate_greedy(model, tokenizer, [r["prompt"] for r in shard], max_new_tokens,
                                       batch_size, enable_thinking)
        if sent is not None:
            sent.extend(texts)
        cols = score_completions(score_fn, shard, texts, trunc)
    if dist is not None:
        gathered: list = [None] * world
        dist.all_gather_object(gathered, cols)
        cols = {k: [v for g in gathered for v in g[k]] for k in SCORE_KEYS}
    return summarize(step, cols["success"], cols["r_iae"], cols["reward"], kl)


class ValidationCallback(TrainerCallback):
    """Greedy validation at step 0 and every ``every`` steps; maintains the selection.

    ``bind(model_fn, tokenizer, kl_fn)`` must be called once the trainer exists:
    ``model_fn()`` returns the policy module, ``kl_fn()`` the current KL EMA.
    When a validation beats the selected policy, the adapter (or model) is saved to
    ``<output_dir>/selected`` on the main process.
    """

    def __init__(self, records: Sequence[dict], score_fn: Callable[..., dict], every: int, max_new_tokens: int,
                 batch_size: int, enable_thinking: bool = False, selector: CheckpointSelector | None = None):
        if not records:
            raise ValueError("ValidationCallback: the validation pool is empty")
        self.records = list(records)
        self.score_fn = score_fn
        self.every = every
        self.max_new_tokens = max_new_tokens
        self.batch_size = batch_size
        self.enable_thinking = enable_thinking
        self.selector = selector or CheckpointSelector()
        self.seconds: list[float] = []
        self.completions_sent: list[str] = []  # this rank's validation completions, in order
        self._model_fn = self._tokenizer = self._kl_fn = None

    def bind(self, model_fn: Callable, tokenizer, kl_fn: Callable[[], float]) -> None:
        self._model_fn, self._tokenizer, self._kl_fn = model_fn, tokenizer, kl_fn

    def run(self, args, state) -> ValidationSummary:
        t0 = time.perf_counter()
        kl = 0.0 if state.global_step == 0 else float(self._kl_fn() or 0.0)
        summary = validate(self._model_fn(), self._tokenizer, self.records, self.score_fn, step=state.global_step,
                           kl=kl if math.isfinite(kl) else math.inf, max_new_tokens=self.max_new_tokens,
                           batch_size=self.batch_size, enable_thinking=self.enable_thinking,
                           sent=self.completions_sent)
        improved = self.selector.offer(summary)
        self.seconds.append(time.perf_counter() - t0)
        if state.is_world_process_zero:
            log.info("validation step %d: %s%s", state.global_step, summary, " (selected)" if improved else "")
            if improved and summary.step > 0:
                folder = Path(args.output_dir) / "selected"
                self._model_fn().save_pretrained(str(folder))
                self._tokenizer.save_pretrained(str(folder))
                from trainer.selection import save_state

                save_state(self.selector, folder)
        state.log_history.append({"step": state.global_step, "val_pass_at_1": summary.pass_at_1,
                                  "val_mean_r_iae": summary.mean_r_iae, "val_mean_reward": summary.mean_reward,
                                  "val_kl": summary.kl})
        return summary

    def on_train_begin(self, args, state, control, **kwargs):
        if not self.selector.history:  # a resumed run already holds its step-0 baseline
            self.run(args, state)
        return control

    def on_log(self, args, state, control, logs=None, **kwargs):
        # Runs on the step's training log, after the KL callback has folded in this step's KL
        # and before the step's checkpoint is written (so the checkpoint holds the result).
        if not logs or "loss" not in logs:
            return control
        done = self.selector.history and self.selector.history[-1].step == state.global_step
        if state.global_step % self.every == 0 and not done:
            self.run(args, state)
        return control
