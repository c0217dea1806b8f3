"""The training processes never import JAX (STYLE A): only `trainer.data` may."""

import subprocess
import sys

import pytest

TRAINING_MODULES = [
    "trainer", "trainer.config", "trainer.records", "trainer.kl_control", "trainer.selection",
    "trainer.validation", "trainer.sft", "trainer.grpo", "trainer.launch", "trainer.__main__",
    "trainer.tiny_model", "trainer.perf",
    "reward_server.trl_reward", "reward_server.client",
]


def _modules_after(code: str) -> set[str]:
    out = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint(' '.join(sorted(sys.modules)))"],
                         capture_output=True, text=True, timeout=300, check=True)
    return set(out.stdout.split())


@pytest.mark.train
def test_training_modules_do_not_import_jax():
    mods = _modules_after("\n".join(f"import {m}" for m in TRAINING_MODULES)
                          + "\nfrom trainer.__main__ import build_parser\nbuild_parser()")
    assert "torch" in mods and "trl" in mods  # the imports did happen
    assert not {m for m in mods if m == "jax" or m.startswith(("jax.", "jaxsim"))}


def test_cli_help_explains_every_command():
    out = subprocess.run([sys.executable, "-m", "trainer", "--help"], capture_output=True, text=True, timeout=120,
                         check=True).stdout
    for word in ("data", "sft", "grpo", "validate", "launch"):
        assert word in out
    out = subprocess.run([sys.executable, "-m", "trainer", "data", "--help"], capture_output=True, text=True,
                         timeout=120, check=True).stdout
    assert "--min-distance" in out and "--tokenizer" in out
