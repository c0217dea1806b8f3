"""The model-based reference: IMC gains from the true process, one round."""

from __future__ import annotations

import time
from collections.abc import Sequence

import numpy as np

import jaxsim
from benchmark.agents.base import Agent, Reply, TurnRequest
from benchmark.cases import columns
from benchmark.prompts import canonical_reply


class IMCAgent(Agent):
    """Replies with the IMC controller of the requested style (S9), computed from the
    case's true process. It knows the process, so it is a reference, not a tuner:
    every round gives the same gains (run it with one round)."""

    name = "imc"

    def __init__(self, style: str | None = None):
        self.style = style  # None: the request's style

    def propose(self, requests: Sequence[TurnRequest]) -> list[Reply]:
        t0 = time.perf_counter()
        out: list[Reply | None] = [None] * len(requests)
        styles = {self.style or r.style for r in requests}
        for style in styles:
            idx = [i for i, r in enumerate(requests) if (self.style or r.style) == style]
            col = columns([requests[i].case for i in idx], gains="none")
            kp, ki, kd = jaxsim.imc_gains(
                col["system"], col["k"], col["t"], col["tau1"], col["tau2"], col["theta"],
                style=style, round_sig=6,
            )
            dt = (time.perf_counter() - t0) / max(len(requests), 1)
            for j, i in enumerate(idx):
                out[i] = Reply(canonical_reply(kp[j], ki[j], kd[j]), latency_s=dt)
        return [r for r in out if r is not None]

    def describe(self) -> dict:
        return {"name": self.name, "style": self.style}


def imc_reference(cases, style: str = "balanced") -> np.ndarray:
    """[n, 3] IMC gains of the cases (rounded to 6 significant digits)."""
    col = columns(cases, gains="none")
    return np.stack(
        jaxsim.imc_gains(col["system"], col["k"], col["t"], col["tau1"], col["tau2"], col["theta"],
                         style=style, round_sig=6),
        axis=1,
    )
