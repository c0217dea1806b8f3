"""Checkpoint selection of PI-GRPO (S4): lexicographic over validation summaries.

A validation run of a policy on the held-out cases gives, in order of priority::

    (Pass@1, mean R_iae, mean reward, -KL)

and a checkpoint replaces the current choice only if its tuple is strictly greater.
The step-0 SFT policy is validated first and stays selected unless a GRPO
checkpoint beats it. Pure Python: no torch, no JAX.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path

STATE_FILE = "selection.json"


@dataclass(frozen=True)
class ValidationSummary:
    """Greedy validation of one policy over ``n_cases`` held-out cases."""

    step: int  # optimizer step (0 = the SFT model)
    pass_at_1: float  # fraction of cases whose first recommendation succeeds, [0, 1]
    mean_r_iae: float  # mean bounded IAE-improvement score (S28), [-1, 1]
    mean_reward: float  # mean gated reward (S12), [-1, 1]
    kl: float  # KL to the SFT reference at this step (EMA), >= 0; 0 at step 0
    n_cases: int

    def key(self) -> tuple[float, float, float, float]:
        """Larger is better, compared lexicographically."""
        return (self.pass_at_1, self.mean_r_iae, self.mean_reward, -self.kl)


def summarize(step: int, success: Sequence, r_iae: Sequence, reward: Sequence, kl: float) -> ValidationSummary:
    """Builds a summary from per-case reward-server columns (``success``, ``r_iae``, ``reward``)."""
    n = len(success)
    if n == 0 or len(r_iae) != n or len(reward) != n:
        raise ValueError(f"summarize: need equal, non-empty columns, got {n}, {len(r_iae)}, {len(reward)}")
    return ValidationSummary(
        step=int(step),
        pass_at_1=sum(bool(s) for s in success) / n,
        mean_r_iae=math.fsum(float(x) for x in r_iae) / n,
        mean_reward=math.fsum(float(x) for x in reward) / n,
        kl=float(kl),
        n_cases=n,
    )


def is_better(candidate: ValidationSummary, incumbent: ValidationSummary) -> bool:
    """Strict lexicographic improvement; ties keep the incumbent."""
    return candidate.key() > incumbent.key()


@dataclass
class CheckpointSelector:
    """Validation history and the selected step."""

    history: list[ValidationSummary] = field(default_factory=list)
    best: ValidationSummary | None = None

    def offer(self, summary: ValidationSummary) -> bool:
        """Records ``summary``; returns True when it becomes the selected policy.

        The first summary offered must be the step-0 baseline.
        """
        if self.best is None and summary.step != 0:
            raise ValueError(f"the first validation must be the step-0 SFT baseline, got step {summary.step}")
        self.history.append(summary)
        if self.best is None or is_better(summary, self.best):
            self.best = summary
            return True
        return False

    @property
    def selected_step(self) -> int | None:
        return None if self.best is None else self.best.step

    def to_json(self) -> dict:
        return {
            "order": ["pass_at_1", "mean_r_iae", "mean_reward", "-kl"],
            "selected_step": self.selected_step,
            "best": None if self.best is None else dataclasses.asdict(self.best),
            "history": [dataclasses.asdict(h) for h in self.history],
        }

    @classmethod
    def from_json(cls, data: Mapping) -> CheckpointSelector:
        history = [ValidationSummary(**h) for h in data.get("history", [])]
        best = ValidationSummary(**data["best"]) if data.get("best") else None
        return cls(history=history, best=best)


def select(summaries: Sequence[ValidationSummary]) -> ValidationSummary:
    """The selected summary of a finished history (step 0 first)."""
    selector = CheckpointSelector()
    for s in summaries:
        selector.offer(s)
    if selector.best is None:
        raise ValueError("select: empty validation history")
    return selector.best


def save_state(selector: CheckpointSelector, folder: str | os.PathLike) -> Path:
    path = Path(folder) / STATE_FILE
    path.write_text(json.dumps(selector.to_json(), indent=1))
    return path


def load_state(folder: str | os.PathLike) -> CheckpointSelector:
    path = Path(folder) / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no selection state in {folder} (expected {STATE_FILE})")
    return CheckpointSelector.from_json(json.loads(path.read_text()))
