"""Run configs: shipped YAML holds the paper's values; bad keys and values are named."""

import pytest

from trainer.config import (
    CONFIG_DIR,
    GRPORunConfig,
    SFTRunConfig,
    load_config,
    parse_overrides,
)


def test_shipped_sft_config_is_table_s1():
    c = load_config(SFTRunConfig, CONFIG_DIR / "sft.yaml")
    assert (c.learning_rate, c.num_train_epochs, c.per_device_train_batch_size, c.gradient_accumulation_steps) == (
        1e-5, 3.0, 1, 8)
    assert (c.warmup_ratio, c.weight_decay, c.max_grad_norm, c.eval_steps, c.save_steps, c.max_length) == (
        0.03, 0.01, 1.0, 50, 50, 6144)
    assert c.bf16 is True


def test_shipped_grpo_config_is_table_s1():
    c = load_config(GRPORunConfig, CONFIG_DIR / "grpo.yaml")
    assert (c.num_generations, c.temperature, c.top_p, c.top_k, c.max_completion_length, c.max_prompt_length) == (
        4, 0.9, 0.95, 50, 64, 6144)
    assert (c.learning_rate, c.min_learning_rate, c.warmup_steps, c.max_steps, c.epsilon) == (
        1e-5, 1e-6, 50, 800, 0.2)
    assert c.prompts_per_rank_per_step == 4 and c.per_device_train_batch_size == 4  # micro-batch of 4 completions
    assert (c.beta, c.kl_high, c.kl_low, c.kl_factor, c.beta_min, c.beta_max) == (0.1, 0.1, 0.025, 1.5, 0.02, 1.0)
    assert (c.kl_emergency, c.kl_emergency_steps, c.kl_ema_coef, c.kl_adjust_every) == (0.2, 25, 0.1, 10)
    assert (c.lora_r, c.lora_alpha, c.lora_dropout, c.use_lora, c.quantization) == (16, 32, 0.0, True, "none")
    assert c.seed == 91001 and c.num_iterations == 1 and c.loss_type == "bnpo" and c.scale_rewards == "group"
    # every TRL default that changed across versions is written in the file itself
    text = (CONFIG_DIR / "grpo.yaml").read_text()
    for key in ("beta:", "loss_type:", "scale_rewards:", "num_iterations:"):
        assert key in text


def test_every_smoke_config_loads():
    load_config(SFTRunConfig, CONFIG_DIR / "sft_smoke.yaml")
    load_config(GRPORunConfig, CONFIG_DIR / "grpo_smoke.yaml")


def test_unknown_key_and_wrong_type_are_named(tmp_path):
    p = tmp_path / "c.yaml"
    p.write_text("learning_rat: 1.0e-5\n")
    with pytest.raises(ValueError, match=r"unknown option\(s\) \['learning_rat'\]"):
        load_config(SFTRunConfig, p)
    p.write_text("max_steps: ten\n")
    with pytest.raises(ValueError, match="'max_steps' must be .*'ten'"):
        load_config(SFTRunConfig, p)
    p.write_text("quantization: int8\n")
    with pytest.raises(ValueError, match="quantization must be one of"):
        load_config(GRPORunConfig, p)
    with pytest.raises(FileNotFoundError):
        load_config(GRPORunConfig, tmp_path / "missing.yaml")


def test_overrides_and_batch_divisibility():
    assert parse_overrides(["max_steps=2", "reward_server=[a:1, b:2]", "bf16=false"]) == {
        "max_steps": 2, "reward_server": ["a:1", "b:2"], "bf16": False}
    with pytest.raises(ValueError, match="key=value"):
        parse_overrides(["max_steps"])
    with pytest.raises(ValueError, match="multiple of num_generations"):
        GRPORunConfig(per_device_train_batch_size=3, gradient_accumulation_steps=1)


@pytest.mark.train
def test_learning_rate_schedule_warmup_then_cosine_to_min():
    import torch
    from transformers import get_scheduler

    c = load_config(GRPORunConfig, CONFIG_DIR / "grpo.yaml")
    opt = torch.optim.AdamW([torch.nn.Parameter(torch.zeros(1))], lr=c.learning_rate)
    sched = get_scheduler("cosine_with_min_lr", opt, num_warmup_steps=c.warmup_steps,
                          num_training_steps=c.max_steps, scheduler_specific_kwargs={"min_lr": c.min_learning_rate})
    lrs = []
    for _ in range(c.max_steps + 1):
        lrs.append(opt.param_groups[0]["lr"])
        opt.step()
        sched.step()
    assert lrs[25] == pytest.approx(0.5e-5)
    assert lrs[50] == pytest.approx(1e-5)
    assert lrs[800] == pytest.approx(1e-6)
    assert all(a >= b for a, b in zip(lrs[50:], lrs[51:]))
