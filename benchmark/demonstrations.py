"""Builds the packaged demonstration table (`benchmark/data/demonstrations.json`).

For each of the 20 demonstration source cases (S3): the observation of its initial
controller (simulated at full resolution with the default settings) and its IMC
gains for the three styles, rounded to 6 significant digits. The prompts read the
table, so rendering a prompt needs no simulator; tests check the table against a
fresh simulation.
"""

from __future__ import annotations

import dataclasses
import json
from importlib import resources
from pathlib import Path

import numpy as np

import jaxsim
from benchmark import prompts
from benchmark.cases import columns, load_cases


def build_table() -> dict:
    """The table as a JSON-ready dict."""
    cases = load_cases("demonstration")
    col = columns(cases)
    out = jaxsim.evaluate(col["system"], col["k"], col["t"], col["tau1"], col["tau2"], col["theta"],
                          col["kp"], col["ki"], col["kd"], config=jaxsim.EvalConfig())
    targets = {
        s: np.stack(jaxsim.imc_gains(col["system"], col["k"], col["t"], col["tau1"], col["tau2"],
                                     col["theta"], style=s, round_sig=6), axis=1)
        for s in prompts.STYLES
    }
    rows = []
    for i, c in enumerate(cases):
        obs = prompts.observation_from_eval(out, i)
        rows.append({
            "case_id": c.case_id, "case_hash": c.case_hash,
            "observation": dataclasses.asdict(obs),
            "targets": {s: [float(x) for x in targets[s][i]] for s in prompts.STYLES},
        })  # fmt: skip
    return {"prompt_version": prompts.PROMPT_VERSION, "source": "demonstration_cases.csv",
            "cases": rows}


def write_table(path: str | None = None) -> Path:
    """Write the table (default: the packaged file) and return its path."""
    if path is None:
        path = str(resources.files("benchmark").joinpath("data", prompts.DEMONSTRATIONS_FILE))
    p = Path(path)
    p.write_text(json.dumps(build_table(), indent=1) + "\n")
    prompts.demonstrations.cache_clear()
    return p
