"""GPU-only paths: 4-bit NF4 QLoRA and vLLM generation (skipped without CUDA)."""

import importlib.util

import pytest

torch = pytest.importorskip("torch")

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.train,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
]


@pytest.mark.skipif(importlib.util.find_spec("bitsandbytes") is None, reason="needs bitsandbytes")
def test_qlora_nf4_policy_loads_and_validates_in_its_own_precision(sft_tiny_model_dir):
    from trainer.config import GRPORunConfig
    from trainer.grpo import load_policy

    cfg = GRPORunConfig(model_name_or_path=sft_tiny_model_dir, quantization="nf4")
    model, tok, peft_config = load_policy(cfg, bf16=True)
    assert peft_config.r == 16
    assert any("4bit" in type(m).__name__ for m in model.modules())


@pytest.mark.skipif(importlib.util.find_spec("vllm") is None, reason="needs vLLM")
def test_use_vllm_null_picks_vllm_on_a_gpu():
    from trainer.config import GRPORunConfig
    from trainer.grpo import resolve_use_vllm

    assert resolve_use_vllm(GRPORunConfig(use_vllm=None)) is True
