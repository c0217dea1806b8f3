"""Fixtures: a tiny random Qwen3-architecture model and a tokenizer built by the test.

``trainer.tiny_model.build_tiny_model`` trains the tokenizer with the ``tokenizers``
library and saves both into a temporary directory; the code under test reads them back
through ``from_pretrained``, the path a real checkpoint takes.
"""

from __future__ import annotations

import pytest

pytest.importorskip("torch")
pytest.importorskip("transformers")
pytest.importorskip("tokenizers")

from trainer.tiny_model import build_tiny_model, sft_on_canonical_replies


@pytest.fixture(scope="session")
def tiny_model_dir(tmp_path_factory) -> str:
    return build_tiny_model(tmp_path_factory.mktemp("tiny_qwen3"))


@pytest.fixture(scope="session")
def sft_tiny_model_dir(tiny_model_dir, tmp_path_factory) -> str:
    """The tiny model after a short SFT on canonical replies, so that GRPO samples parseable gains."""
    return sft_on_canonical_replies(tiny_model_dir, tmp_path_factory.mktemp("sft_tiny"))
