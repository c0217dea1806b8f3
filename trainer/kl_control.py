"""Adaptive KL coefficient of PI-GRPO (S4) as a transformers ``TrainerCallback``.

The rule, applied after every optimizer step k with the measured mean token KL
D_k (eq. S10d, as TRL logs it under ``"kl"``)::

    ema_k = D_1                              (k = 1)
    ema_k = (1 - c) ema_{k-1} + c D_k        (c = 0.10)
    every 10 steps: beta <- min(1.5 beta, beta_max)  if ema_k > 0.10
                    beta <- max(beta / 1.5, beta_min) if ema_k < 0.025
    ema above 0.20 for 25 consecutive steps -> save a checkpoint and stop.

``beta`` is constant within a step and changes between steps, as S4 requires: the
callback runs on the step's log record, after the update it describes. TRL 1.20's
``GRPOTrainer`` reads ``self.beta`` on each loss evaluation (``_compute_loss``), so
the callback writes that attribute through a setter bound after construction.
The controller state is written beside every checkpoint (``kl_control.json``) and read
back on resume.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from transformers import TrainerCallback

STATE_FILE = "kl_control.json"


@dataclass
class KLRule:
    """The constants of the rule (Table S1 defaults)."""

    ema_coef: float = 0.10
    adjust_every: int = 10
    high: float = 0.10
    low: float = 0.025
    factor: float = 1.5
    beta_min: float = 0.02
    beta_max: float = 1.0
    emergency: float = 0.20
    emergency_steps: int = 25

    def __post_init__(self) -> None:
        if not 0 < self.ema_coef <= 1:
            raise ValueError(f"KLRule.ema_coef must be in (0, 1], got {self.ema_coef!r}")
        if self.adjust_every < 1:
            raise ValueError(f"KLRule.adjust_every must be >= 1, got {self.adjust_every!r}")
        if not self.low < self.high:
            raise ValueError(f"KLRule.low ({self.low}) must be below KLRule.high ({self.high})")
        if not self.factor > 1:
            raise ValueError(f"KLRule.factor must be > 1, got {self.factor!r}")
        if not 0 < self.beta_min <= self.beta_max:
            raise ValueError(f"KLRule needs 0 < beta_min <= beta_max, got {self.beta_min}, {self.beta_max}")
        if self.emergency_steps < 1:
            raise ValueError(f"KLRule.emergency_steps must be >= 1, got {self.emergency_steps!r}")


@dataclass
class KLState:
    """Everything needed to continue the rule after a resume."""

    beta: float
    ema: float | None = None  # None until the first measurement
    steps_above: int = 0  # consecutive steps with ema > emergency
    last_step: int = 0  # optimizer step of the last measurement
    history: list[dict] = field(default_factory=list)  # one row per step: step, kl, ema, beta


@dataclass(frozen=True)
class KLDecision:
    beta: float  # the coefficient for the next step
    ema: float
    adjusted: bool  # beta changed at this step
    emergency: bool  # checkpoint and stop now


class AdaptiveKLController:
    """Pure bookkeeping of the rule; no torch, testable with plain floats."""

    def __init__(self, beta: float, rule: KLRule | None = None, state: KLState | None = None) -> None:
        self.rule = rule or KLRule()
        if not self.rule.beta_min <= beta <= self.rule.beta_max:
            raise ValueError(f"initial beta {beta!r} outside [{self.rule.beta_min}, {self.rule.beta_max}]")
        self.state = state or KLState(beta=float(beta))

    @property
    def beta(self) -> float:
        return self.state.beta

    def update(self, kl: float, step: int) -> KLDecision:
        """Feeds the KL measured at optimizer step ``step`` (1-based)."""
        if not math.isfinite(kl):
            raise ValueError(f"measured KL at step {step} is not finite: {kl!r}")
        r, s = self.rule, self.state
        s.ema = kl if s.ema is None else (1.0 - r.ema_coef) * s.ema + r.ema_coef * kl
        s.last_step = step
        old = s.beta
        if step % r.adjust_every == 0:
            if s.ema > r.high:
                s.beta = min(s.beta * r.factor, r.beta_max)
            elif s.ema < r.low:
                s.beta = max(s.beta / r.factor, r.beta_min)
        s.steps_above = s.steps_above + 1 if s.ema > r.emergency else 0
        emergency = s.steps_above >= r.emergency_steps
        s.history.append({"step": step, "kl": kl, "ema": s.ema, "beta": s.beta})
        return KLDecision(beta=s.beta, ema=s.ema, adjusted=s.beta != old, emergency=emergency)

    def to_json(self) -> dict:
        return {"rule": dataclasses.asdict(self.rule), "state": dataclasses.asdict(self.state)}

    @classmethod
    def from_json(cls, data: dict) -> AdaptiveKLController:
        state = KLState(**data["state"])
        return cls(state.beta, KLRule(**data["rule"]), state)


class AdaptiveKLCallback(TrainerCallback):
    """Applies :class:`AdaptiveKLController` to a trainer's ``beta`` after each step.

    Call :meth:`bind` with a setter (``lambda b: setattr(trainer, "beta", b)``) once the
    trainer exists. With ``logging_steps=1`` every optimizer step produces one log
    record carrying ``"kl"``.
    """

    def __init__(self, controller: AdaptiveKLController) -> None:
        self.controller = controller
        self._set_beta: Callable[[float], None] | None = None
        self.stopped_by_emergency = False

    def bind(self, set_beta: Callable[[float], None]) -> None:
        self._set_beta = set_beta
        set_beta(self.controller.beta)

    def on_log(self, args, state, control, logs=None, **kwargs):
        if not logs or "kl" not in logs or state.global_step <= self.controller.state.last_step:
            return control
        decision = self.controller.update(float(logs["kl"]), state.global_step)
        if self._set_beta is not None:
            self._set_beta(decision.beta)
        if state.log_history and state.log_history[-1].get("step") == state.global_step:
            state.log_history[-1].update({"kl_ema": decision.ema, "beta_next": decision.beta})
        if decision.emergency:
            self.stopped_by_emergency = True
            control.should_save = True
            control.should_training_stop = True
        return control

    def on_save(self, args, state, control, **kwargs):
        if state.is_world_process_zero:
            folder = Path(args.output_dir) / f"checkpoint-{state.global_step}"
            if folder.is_dir():
                save_state(self.controller, folder)
        return control


def save_state(controller: AdaptiveKLController, folder: str | os.PathLike) -> Path:
    path = Path(folder) / STATE_FILE
    path.write_text(json.dumps(controller.to_json(), indent=1))
    return path


def load_state(folder: str | os.PathLike) -> AdaptiveKLController:
    path = Path(folder) / STATE_FILE
    if not path.is_file():
        raise FileNotFoundError(f"no adaptive-KL state in checkpoint {folder} (expected {STATE_FILE})")
    return AdaptiveKLController.from_json(json.loads(path.read_text()))
