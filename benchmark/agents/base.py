"""The agent interface: one batched call per tuning round.

An agent receives, for each active case, the chat so far and what a plant engineer
sees, and returns one raw text reply per case. The loop parses the reply with
jaxsim's parser, validates the gains in the simulator and builds the feedback; the
agent never scores itself. Failures (timeouts, HTTP errors, refusals) are returned
as a `Reply` with `error` set, never raised.
"""

from __future__ import annotations

import abc
import dataclasses
from collections.abc import Sequence

from benchmark.cases import Case
from benchmark.prompts import Observation


@dataclasses.dataclass(frozen=True)
class TurnRequest:
    """One case's state at the start of a round.

    Attributes:
      case: the case (only model-based references may read its process).
      round: 1-based round number.
      messages: the chat so far, ending with the user message of this round.
      observation: the response of the gains now in the loop.
      history: (kp, ki, kd, observation) of every applied controller so far,
        the initial controller first.
      style, variant: the requested style and prompt variant.
    """

    case: Case
    round: int
    messages: list[dict[str, str]]
    observation: Observation
    history: list[tuple[float, float, float, Observation]]
    style: str = "balanced"
    variant: str = "full"


@dataclasses.dataclass(frozen=True)
class Reply:
    """The agent's answer for one case and round.

    Attributes:
      text: raw reply text ("" when no reply came back).
      error: "" on success, else a short kind ("timeout", "http_503", "refusal",
        "connection", "malformed_response", "empty_reply", ...).
      latency_s: wall time spent for this reply, retries included, s.
      prompt_tokens, completion_tokens: token counts when known.
      truncated: generation stopped at the token limit.
      attempts: requests made (1 + retries).
    """

    text: str
    error: str = ""
    latency_s: float = 0.0
    prompt_tokens: int | None = None
    completion_tokens: int | None = None
    truncated: bool = False
    attempts: int = 1


class Agent(abc.ABC):
    """Base class of every agent (see module docstring)."""

    name: str = "agent"
    #: cases handled together by the loop (one `propose` call per round).
    batch_size: int = 256

    @abc.abstractmethod
    def propose(self, requests: Sequence[TurnRequest]) -> list[Reply]:
        """One reply per request, in order."""

    def describe(self) -> dict:
        """Settings recorded in the run metadata."""
        return {"name": self.name}

    def close(self) -> None:
        """Release resources (connections, models)."""
