"""Agents of the tuning benchmark: one interface (`Agent`), one module per agent.

`imc` (model-based reference), `identify` (model-free identify-and-retune
baseline), `openai` (any OpenAI-compatible chat endpoint), `hf` (a local
transformers model). Modules with heavy dependencies are imported on demand.
"""

from benchmark.agents.base import (
    Agent as Agent,
    Reply as Reply,
    TurnRequest as TurnRequest,
)

AGENTS = ("imc", "identify", "openai", "hf")

__all__ = ["AGENTS", "Agent", "Reply", "TurnRequest"]
