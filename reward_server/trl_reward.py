"""TRL reward functions backed by the reward server: ``GRPOTrainer(reward_funcs=[...])``.

``PIDRewardFunction`` (blocking) and ``AsyncPIDRewardFunction`` (``async def
__call__``, which TRL awaits alongside its other async reward functions) are callable
classes: they keep only the address and options, open their channel on the first
call and are picklable, like TRL's own ``_RepetitionPenalty``.

Each call sends the rank's whole slice as one request. TRL gathers rewards across
ranks only after the call, so a slice may hold partial GRPO groups; nothing here
assumes complete groups. The plant and the current controller arrive as dataset
columns by keyword (``system, k, t, tau1, tau2, theta, kp, ki, kd`` and optionally
``prev_iae``, the current controller's IAE; without it the server simulates the
current controller for R_iae). A transport failure after gRPC's retries raises
:class:`RewardServerError`; a reward is never silently 0 or None.

Never imports JAX.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Sequence
from typing import Any

import numpy as np

from reward_server.client import AsyncRewardClient, RewardClient, RewardRpcError

REQUIRED_COLUMNS = ("system", "k", "theta", "kp", "ki", "kd")


class RewardServerError(RuntimeError):
    """Rewards could not be obtained from the server (after gRPC's retries)."""


def completion_text(completion: Any) -> str:
    """Text of a completion: a string, or a chat list whose last assistant turn is used."""
    if isinstance(completion, str):
        return completion
    if isinstance(completion, dict):
        completion = [completion]
    if isinstance(completion, Sequence):
        for message in reversed(completion):
            if (
                isinstance(message, dict)
                and message.get("role", "assistant") == "assistant"
            ):
                content = message.get("content", "")
                if isinstance(content, str):
                    return content
                # Multimodal-style content: a list of parts, keep the text ones.
                return "".join(
                    part.get("text", "") for part in content if isinstance(part, dict)
                )
        return ""
    raise TypeError(
        f"completion must be a string or a list of chat messages, got {type(completion).__name__}"
    )


def _float_column(
    kwargs: dict[str, Any], name: str, n: int, required: bool
) -> np.ndarray:
    values = kwargs.get(name)
    if values is None:
        if required:
            raise KeyError(
                f"reward function needs the dataset column {name!r} "
                f"(got columns: {sorted(k for k in kwargs if not k.startswith('log_'))})"
            )
        return np.full(n, np.nan)
    if len(values) != n:
        raise ValueError(
            f"dataset column {name!r} has {len(values)} rows, expected {n}"
        )
    return np.asarray(
        [np.nan if v is None else float(v) for v in values], dtype=np.float64
    )


class _PIDRewardBase:
    __name__ = "pid_reward"

    def __init__(
        self,
        address: str | Sequence[str],
        timeout: float = 30.0,
        max_completion_length: int = 64,
        eos_token: int | Iterable[int] | None = None,
        **client_kwargs: Any,
    ):
        """
        Args:
          address: ``HOST:PORT`` of the reward server, or a list (round-robin).
          timeout: per-call deadline, s.
          max_completion_length: TRL's ``max_completion_length`` (tokens).
          eos_token: id(s) of the end-of-sequence token(s). A completion is truncated
            when it holds ``max_completion_length`` tokens and does not end in one of
            them (S5.3: r_fmt = 0); without ids, a full-length completion counts as
            truncated.
          **client_kwargs: passed to the client (token, tls, root_certificates,
            expected_reward_version, max_attempts, ...).
        """
        if max_completion_length < 1:
            raise ValueError(
                f"max_completion_length must be >= 1, got {max_completion_length!r}"
            )
        self.address = address
        self.timeout = timeout
        self.max_completion_length = int(max_completion_length)
        if eos_token is None:
            self.eos_token_ids: frozenset[int] = frozenset()
        elif isinstance(eos_token, int):
            self.eos_token_ids = frozenset({eos_token})
        else:
            self.eos_token_ids = frozenset(int(t) for t in eos_token)
        self.client_kwargs = client_kwargs
        self._client = None

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state["_client"] = None
        return state

    def truncated(
        self, completion_ids: Sequence[Sequence[int]] | None, n: int
    ) -> np.ndarray:
        if completion_ids is None:
            return np.zeros(n, dtype=bool)
        out = np.zeros(n, dtype=bool)
        for i, ids in enumerate(completion_ids):
            ids = list(ids)
            full = len(ids) >= self.max_completion_length
            ended = bool(ids) and int(ids[-1]) in self.eos_token_ids
            out[i] = full and not ended
        return out

    def _columns(self, prompts, completions, completion_ids, kwargs) -> dict[str, Any]:
        if completions is None:
            raise ValueError("reward function called without completions")
        n = len(completions)
        system = kwargs.get("system")
        if system is None:
            raise KeyError(
                "reward function needs the dataset column 'system' (fopdt/sopdt)"
            )
        if len(system) != n:
            raise ValueError(
                f"dataset column 'system' has {len(system)} rows, expected {n}"
            )
        cols: dict[str, Any] = {"system": [str(s).lower() for s in system]}
        for name in ("k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd"):
            cols[name] = _float_column(
                kwargs, name, n, required=name in REQUIRED_COLUMNS
            )
        cols["prev_iae"] = _float_column(kwargs, "prev_iae", n, required=False)
        cols["completion"] = [completion_text(c) for c in completions]
        cols["truncated"] = self.truncated(completion_ids, n)
        if prompts is not None and len(prompts) == n:
            cols["group_id"] = [
                hashlib.sha1(repr(p).encode()).hexdigest()[:12] for p in prompts
            ]
        return cols

    def _error(self, exc: RewardRpcError) -> RewardServerError:
        return RewardServerError(
            f"could not score {self.__name__} rewards: {exc} "
            "(the training step cannot go on without them; is the reward server running?)"
        )

    @staticmethod
    def _log(out: dict[str, np.ndarray], kwargs: dict[str, Any]) -> list[float]:
        rewards = out["reward"]
        if not np.all(np.isfinite(rewards)):
            raise RewardServerError(
                f"reward server returned non-finite rewards: {rewards.tolist()}"
            )
        log_metric = kwargs.get("log_metric")
        if callable(log_metric):
            log_metric("pid_reward/safe", float(np.mean(out["failure_reason"] == "")))
            log_metric("pid_reward/success", float(np.mean(out["success"])))
        log_extra = kwargs.get("log_extra")
        if callable(log_extra):
            log_extra("failure_reason", [str(r) for r in out["failure_reason"]])
        return [float(r) for r in rewards]


class PIDRewardFunction(_PIDRewardBase):
    """Blocking TRL reward function; see the module docstring."""

    def _client_(self) -> RewardClient:
        if self._client is None:
            self._client = RewardClient(
                self.address, timeout=self.timeout, **self.client_kwargs
            )
        return self._client

    def __call__(
        self, prompts=None, completions=None, completion_ids=None, **kwargs: Any
    ) -> list[float]:
        cols = self._columns(prompts, completions, completion_ids, kwargs)
        try:
            out = self._client_().score(**cols)
        except RewardRpcError as exc:
            raise self._error(exc) from exc
        return self._log(out, kwargs)


class AsyncPIDRewardFunction(_PIDRewardBase):
    """``async`` TRL reward function (TRL runs it on its own event loop)."""

    __name__ = "pid_reward_async"

    def _client_(self) -> AsyncRewardClient:
        if self._client is None:
            self._client = AsyncRewardClient(
                self.address, timeout=self.timeout, **self.client_kwargs
            )
        return self._client

    async def __call__(
        self, prompts=None, completions=None, completion_ids=None, **kwargs: Any
    ) -> list[float]:
        cols = self._columns(prompts, completions, completion_ids, kwargs)
        try:
            out = await self._client_().score(**cols)
        except RewardRpcError as exc:
            raise self._error(exc) from exc
        return self._log(out, kwargs)
