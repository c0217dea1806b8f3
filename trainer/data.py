"""``python -m trainer data``: SFT chats, the GRPO prompt pool and the validation pool (S4).

The only trainer module that simulates (jaxsim, imported lazily so that ``--help``
stays light). Every prompt is rendered by ``benchmark.prompts`` (balanced style, Full
variant), the code the benchmark evaluates with, and every number a prompt shows is
the number that was simulated: gains are rounded to the 6 significant digits of the
canonical reply *before* simulation, and the indicators are those of that simulation.

Pools (seeds per class; the samplers live in :mod:`trainer.pools`):

* validation: 100 FOPDT + 100 SOPDT (seeds 71001/72001) from ``benchmark.generator``,
  apart from the evaluation and demonstration cases;
* SFT: 20,000 + 20,000 (seeds 81001/82001) from the batched training sampler
  (``trainer.pools.sample_cases``), apart from evaluation, demonstration and validation;
* GRPO prompts: 8,000 + 8,000 (seeds 91001/92001), the same way.

"Apart" means a normalised process distance (``benchmark.cases.process_coordinates``)
of at least ``--min-distance`` to every case of the other pools, and no shared case
hash; the manifest records the check.

SFT record: ``initial_messages`` + [assistant gains, ``feedback_message``] x depth +
assistant target. About half of the records (``--feedback-fraction``) get 1-3
intermediate turns whose gains move from the initial controller toward the balanced
IMC target in log space with jitter; an intermediate is kept only if it still fails
the acceptance criteria. The target is verified by simulation (a record whose
target fails is dropped and counted).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import json
import os
import time
from pathlib import Path
from typing import Any

import numpy as np

from trainer.records import file_sha256, write_jsonl

SEEDS = {"validation": (71001, 72001), "sft": (81001, 82001), "grpo": (91001, 92001)}
COUNTS = {"validation": (100, 100), "sft": (20000, 20000), "grpo": (8000, 8000)}
SPLIT_SEED = 42
STYLE, VARIANT = "balanced", "full"


# ---------------------------------------------------------------------------
# Simulation helpers (jaxsim)
# ---------------------------------------------------------------------------


def _enable_x64() -> None:
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    import jax

    jax.config.update("jax_enable_x64", True)


def eval_config(sim_time: float, n_samples: int):
    import jaxsim
    from jaxsim.config import SimConfig

    return jaxsim.EvalConfig(sim=SimConfig(sim_time=sim_time, n_samples=n_samples))


def _proc_columns(cases) -> dict[str, np.ndarray]:
    from benchmark.cases import columns

    return columns(cases, gains="none")


def evaluate(proc: dict[str, np.ndarray], idx: np.ndarray, kp, ki, kd, config, chunk: int = 4096,
             desc: str = "simulate") -> dict[str, np.ndarray]:
    """Batched ``jaxsim.evaluate`` over rows ``idx`` of ``proc`` with the given gains.

    Calls of ``chunk`` rows (the largest compiled lane bucket), with a progress bar when
    there is more than one.
    """
    from tqdm.auto import tqdm

    import jaxsim

    if len(idx) == 0:
        return {}
    kp, ki, kd = (np.asarray(g, dtype=np.float64) for g in (kp, ki, kd))
    cols = {k: v[idx] for k, v in proc.items()}
    starts = range(0, len(idx), chunk)
    outs = []
    for s in tqdm(starts, desc=f"{desc} ({len(idx)} lanes)", disable=len(starts) < 2, leave=False):
        sl = slice(s, s + chunk)
        outs.append(jaxsim.evaluate(cols["system"][sl], cols["k"][sl], cols["t"][sl], cols["tau1"][sl],
                                    cols["tau2"][sl], cols["theta"][sl], kp[sl], ki[sl], kd[sl], config=config))
    return outs[0] if len(outs) == 1 else {k: np.concatenate([np.asarray(o[k]) for o in outs]) for k in outs[0]}


def round6(x) -> np.ndarray:
    from jaxsim.tuning import round_significant

    return np.asarray(round_significant(np.asarray(x, dtype=np.float64), 6), dtype=np.float64)


# ---------------------------------------------------------------------------
# Prompt records
# ---------------------------------------------------------------------------


def _observations(out: dict, n: int) -> list:
    from benchmark.prompts import observation_from_eval

    return [observation_from_eval(out, i) for i in range(n)]


def _process_fields(c) -> dict[str, Any]:
    return {"system": c.system, "k": c.k, "t": c.t, "tau1": c.tau1, "tau2": c.tau2, "theta": c.theta}


def _fit_demonstrations(obs, n_demos: int, tokenizer, limit: int | None) -> tuple[list[dict], int]:
    """Initial messages with whole demonstrations dropped from the end until the prompt fits."""
    from benchmark.prompts import initial_messages
    from trainer.records import chat_token_length

    for n in range(n_demos, -1, -1):
        msgs = initial_messages(obs, style=STYLE, variant=VARIANT, n_demonstrations=n)
        if tokenizer is None or chat_token_length(tokenizer, msgs, add_generation_prompt=True) <= limit:
            return msgs, n
    raise ValueError(f"prompt does not fit {limit} tokens even without demonstrations")


def prompt_records(cases: list, config, n_demonstrations: int = 10, tokenizer=None,
                   max_prompt_length: int | None = None, out_init: dict | None = None
                   ) -> tuple[list[dict], dict[str, Any]]:
    """First-turn prompts with the process and current gains as columns (GRPO and validation).

    ``out_init``: the evaluation of exactly these initial gains, when already at hand.
    """
    proc = _proc_columns(cases)
    kp, ki, kd = (round6([getattr(c, f"init_{g}") for c in cases]) for g in ("kp", "ki", "kd"))
    out = out_init if out_init is not None else evaluate(proc, np.arange(len(cases)), kp, ki, kd, config)
    obs = _observations(out, len(cases))
    recs, demos = [], collections.Counter()
    for i, c in enumerate(cases):
        msgs, n = _fit_demonstrations(obs[i], n_demonstrations, tokenizer, max_prompt_length)
        demos[n] += 1
        recs.append({"id": c.case_id, "case_hash": c.case_hash, "prompt": msgs, **_process_fields(c),
                     "kp": float(kp[i]), "ki": float(ki[i]), "kd": float(kd[i]), "prev_iae": float(out["iae"][i]),
                     "initial_success": bool(out["success"][i])})
    return recs, {"demonstrations_used": {str(k): v for k, v in sorted(demos.items())}}


# ---------------------------------------------------------------------------
# SFT chats
# ---------------------------------------------------------------------------


def _interpolate(g0: np.ndarray, gt: np.ndarray, f: np.ndarray, eps: np.ndarray) -> np.ndarray:
    """Log-space interpolation from g0 to gt at fraction f, times exp(eps); linear from a zero gain."""
    pos = (g0 > 0) & (gt > 0)
    safe0, safet = np.where(pos, g0, 1.0), np.where(pos, gt, 1.0)
    logi = np.exp((1 - f) * np.log(safe0) + f * np.log(safet) + eps)
    lin = ((1 - f) * g0 + f * gt) * np.exp(eps)
    return np.where(pos, logi, lin)


def sft_records(cases: list, config, seed: int, feedback_fraction: float = 0.5, max_depth: int = 3,
                n_demonstrations: int = 10, jitter_frac: float = 0.1, jitter_log: float = 0.15,
                attempts: int = 4, out_init: dict | None = None, out_target: dict | None = None
                ) -> tuple[list[dict], dict[str, Any]]:
    """SFT chats for ``cases`` (all simulations batched); returns records and counts.

    ``out_init``/``out_target``: evaluations of the initial and the balanced-IMC gains when
    already at hand (the training sampler returns them), so nothing is simulated twice.
    """
    import jaxsim
    from benchmark.prompts import (
        PROMPT_VERSION,
        canonical_reply,
        feedback_message,
        initial_messages,
    )

    rng = np.random.default_rng(seed)
    n = len(cases)
    proc = _proc_columns(cases)
    g0 = np.stack([round6([getattr(c, f"init_{g}") for c in cases]) for g in ("kp", "ki", "kd")], axis=1)
    gt = np.stack(round6(np.stack(jaxsim.imc_gains(proc["system"], proc["k"], proc["t"], proc["tau1"],
                                                   proc["tau2"], proc["theta"], style=STYLE, round_sig=6))), axis=1)
    everything = np.arange(n)
    out0 = out_init if out_init is not None else evaluate(proc, everything, *g0.T, config)
    outt = (out_target if out_target is not None
            else evaluate(proc, everything, *gt.T, dataclasses.replace(config, features=False)))
    stats = collections.Counter()
    keep = outt["success"].astype(bool) & ~out0["success"].astype(bool)
    stats["dropped_target_fails"] = int((~outt["success"].astype(bool)).sum())
    stats["dropped_initial_passes"] = int((out0["success"].astype(bool) & outt["success"].astype(bool)).sum())

    # depth per record: exactly round(fraction * n) feedback records, depth uniform on 1..max_depth
    depth = np.zeros(n, dtype=int)
    fb = rng.permutation(n)[: int(round(feedback_fraction * n))]
    depth[fb] = rng.integers(1, max_depth + 1, size=len(fb))
    depth[~keep] = 0
    # intermediate gains: rows (record, turn j of depth d)
    rows = [(i, j) for i in np.flatnonzero(depth) for j in range(1, depth[i] + 1)]
    ri = np.array([r[0] for r in rows], dtype=int)
    rj = np.array([r[1] for r in rows], dtype=int)
    gains = np.full((len(rows), 3), np.nan)
    iouts: dict[int, dict] = {}
    pending = np.arange(len(rows))
    for attempt in range(attempts):
        if len(pending) == 0:
            break
        f = rj[pending] / (depth[ri[pending]] + 1.0) + rng.uniform(-jitter_frac, jitter_frac, len(pending))
        f = np.clip(f, 0.05, 0.95)[:, None]
        cand = round6(_interpolate(g0[ri[pending]], gt[ri[pending]], f, rng.normal(0, jitter_log, (len(pending), 3))))
        out = evaluate(proc, ri[pending], *cand.T, config, desc=f"feedback turns, attempt {attempt + 1}")
        ok = ~out["success"].astype(bool)
        for m, r in enumerate(pending):
            if ok[m]:
                gains[r] = cand[m]
                iouts[int(r)] = {k: v[m] for k, v in out.items() if not isinstance(v, np.ndarray) or v.ndim == 1}
        stats["intermediates_resampled"] += int((~ok).sum())
        pending = pending[~ok]
    # a turn that could not be made failing ends the chain before it
    for r in pending:
        i, j = ri[r], rj[r]
        depth[i] = min(depth[i], j - 1)
    stats["chains_shortened"] = len(pending)

    from benchmark.prompts import observation_from_eval

    turn_of = {(int(i), int(j)): int(r) for r, (i, j) in enumerate(rows)}
    obs0 = _observations(out0, n)
    recs = []
    for i in np.flatnonzero(keep):
        c = cases[i]
        msgs = initial_messages(obs0[i], style=STYLE, variant=VARIANT, n_demonstrations=n_demonstrations)
        prev_iae = float(out0["iae"][i])
        for j in range(1, depth[i] + 1):
            r = turn_of[(int(i), j)]
            o = iouts[r]
            obs = observation_from_eval({k: [v] for k, v in o.items()}, 0)
            msgs.append({"role": "assistant", "content": canonical_reply(*gains[r])})
            msgs.append(feedback_message(obs, VARIANT, style=STYLE, previous_iae=prev_iae))
            prev_iae = float(o["iae"])
        msgs.append({"role": "assistant", "content": canonical_reply(*gt[i])})
        recs.append({
            "id": c.case_id, "case_id": c.case_id, "case_hash": c.case_hash, **_process_fields(c),
            "kind": "feedback" if depth[i] else "initial", "depth": int(depth[i]), "messages": msgs,
            "target": [float(x) for x in gt[i]], "target_iae": float(outt["iae"][i]),
            "initial": [float(x) for x in g0[i]], "initial_iae": float(out0["iae"][i]),
            "prompt_version": PROMPT_VERSION,
        })
    return recs, dict(stats)


def stratified_split(records: list[dict], eval_fraction: float = 0.05, seed: int = SPLIT_SEED
                     ) -> tuple[list[dict], list[dict]]:
    """Per (system, kind) stratum, a seeded ``eval_fraction`` goes to the validation split."""
    rng = np.random.default_rng(seed)
    strata: dict[tuple, list[int]] = collections.defaultdict(list)
    for i, r in enumerate(records):
        strata[(r["system"], r["kind"])].append(i)
    to_eval: set[int] = set()
    for key in sorted(strata):
        idx = strata[key]
        k = int(round(eval_fraction * len(idx)))
        to_eval.update(int(x) for x in rng.permutation(idx)[:k])
    train = [r for i, r in enumerate(records) if i not in to_eval]
    ev = [r for i, r in enumerate(records) if i in to_eval]
    return train, ev


def length_preflight(records: list[dict], tokenizer, limit: int) -> tuple[list[dict], dict[str, Any]]:
    """Token lengths with the model's tokenizer; records over ``limit`` are rejected (never truncated)."""
    texts = [tokenizer.apply_chat_template(r["messages"], tokenize=False, enable_thinking=False) for r in records]
    lengths = np.array([len(x) for x in tokenizer(texts, add_special_tokens=False)["input_ids"]])
    ok = lengths <= limit
    kept = [r for r, k in zip(records, ok) if k]
    return kept, {"limit": limit, "rejected": int((~ok).sum()), "max": int(lengths.max()) if len(lengths) else 0,
                  "p50": float(np.median(lengths)) if len(lengths) else 0.0,
                  "p99": float(np.percentile(lengths, 99)) if len(lengths) else 0.0}


def _counts(records: list[dict]) -> dict[str, Any]:
    c = collections.Counter((r["system"], r["kind"], r["depth"]) for r in records)
    return {
        "total": len(records),
        "by_system": dict(collections.Counter(r["system"] for r in records)),
        "by_kind": dict(collections.Counter(r["kind"] for r in records)),
        "by_depth": {str(k): v for k, v in sorted(collections.Counter(r["depth"] for r in records).items())},
        "by_system_kind_depth": {f"{s}/{k}/{d}": v for (s, k, d), v in sorted(c.items())},
    }


# ---------------------------------------------------------------------------
# Command line
# ---------------------------------------------------------------------------


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("what", choices=("validation", "sft", "grpo", "all"),
                   help="validation: 200 held-out prompt cases; sft: the SFT chats and their 95/5 split; "
                        "grpo: the first-turn prompt pool; all: the three in that order")
    p.add_argument("--out", type=Path, default=Path("runs/data"), help="output folder")
    p.add_argument("--fopdt", type=int, default=None, help="FOPDT count (default: 100 / 20,000 / 8,000)")
    p.add_argument("--sopdt", type=int, default=None, help="SOPDT count (default: 100 / 20,000 / 8,000)")
    p.add_argument("--seed", type=int, default=None,
                   help="FOPDT seed; SOPDT uses seed + 1000 (defaults: 71001 / 81001 / 91001)")
    p.add_argument("--min-distance", type=float, default=0.02,
                   help="least normalised process distance to the evaluation, demonstration and validation "
                        "cases (benchmark.cases.process_coordinates)")
    p.add_argument("--validation-cases", type=Path, default=None,
                   help="validation cases CSV to keep training pools apart from (default: OUT/validation_cases.csv)")
    p.add_argument("--sampler", choices=("generator", "train"), default=None,
                   help="case source: benchmark.generator (default for validation) or the batched training "
                        "sampler trainer.data.sample_cases (default for sft and grpo)")
    p.add_argument("--candidates", type=int, default=8,
                   help="perturbed controllers screened per case and pass by the case generator")
    p.add_argument("--n-demonstrations", type=int, default=10, help="demonstrations per initial prompt")
    p.add_argument("--feedback-fraction", type=float, default=0.5, help="share of SFT chats with feedback turns")
    p.add_argument("--max-depth", type=int, default=3, help="most intermediate feedback turns")
    p.add_argument("--eval-fraction", type=float, default=0.05, help="SFT validation split (stratified)")
    p.add_argument("--split-seed", type=int, default=SPLIT_SEED, help="seed of the stratified split")
    p.add_argument("--tokenizer", default=None,
                   help="model directory whose tokenizer checks lengths (SFT records over --max-length are "
                        "rejected; prompts over --max-prompt-length lose demonstrations from the end)")
    p.add_argument("--max-length", type=int, default=6144, help="SFT chat token limit")
    p.add_argument("--max-prompt-length", type=int, default=6144, help="GRPO/validation prompt token limit")
    p.add_argument("--sim-time", type=float, default=4000.0, help="simulation horizon, s (paper: 4000)")
    p.add_argument("--n-samples", type=int, default=40001, help="samples incl. both ends (paper: 40001)")


def _counts_for(kind: str, args) -> tuple[int, int]:
    d = COUNTS[kind]
    return (d[0] if args.fopdt is None else args.fopdt, d[1] if args.sopdt is None else args.sopdt)


def _seeds_for(kind: str, args) -> tuple[int, int]:
    return SEEDS[kind] if args.seed is None else (args.seed, args.seed + 1000)


def _references(args, with_validation: bool) -> dict[str, list]:
    from benchmark.cases import load_cases, read_cases

    refs = {"evaluation": load_cases("evaluation"), "demonstration": load_cases("demonstration")}
    if with_validation:
        path = args.validation_cases or args.out / "validation_cases.csv"
        if not Path(path).is_file():
            raise ValueError(f"validation cases {path} not found: run `python -m trainer data validation --out "
                             f"{args.out}` first, or pass --validation-cases")
        refs["validation"] = read_cases(path)
    return refs


def _write_manifest(path: Path, body: dict) -> None:
    path.write_text(json.dumps(body, indent=1, default=str) + "\n")


def _exclusion(pool, refs, min_distance):
    from trainer.pools import exclusion_report

    return exclusion_report(pool, refs, min_distance)


def _common(args, kind: str, t0: float, refs, pool, report) -> dict[str, Any]:
    from benchmark.prompts import PROMPT_VERSION

    return {"kind": kind, "prompt_version": PROMPT_VERSION, "style": STYLE, "variant": VARIANT,
            "seeds": dict(zip(("fopdt", "sopdt"), _seeds_for(kind, args))),
            "requested": dict(zip(("fopdt", "sopdt"), _counts_for(kind, args))),
            "cases": len(pool), "distinct_processes": _distinct(pool),
            "n_demonstrations": args.n_demonstrations,
            "simulation": {"sim_time": args.sim_time, "n_samples": args.n_samples},
            "exclusion": report, "tokenizer": args.tokenizer}


def _distinct(pool) -> int:
    from trainer.pools import distinct_processes

    return distinct_processes(pool)


def _tokenizer(args):
    if not args.tokenizer:
        return None
    from transformers import AutoTokenizer

    return AutoTokenizer.from_pretrained(args.tokenizer)


def _pool(args, kind: str, refs: dict[str, list]):
    """(cases, out_init, out_imc, sampler log) of one pool; outs are None when not at hand."""
    from trainer.pools import generate_pool, training_pool

    exclude = [c for r in refs.values() for c in r]
    config = eval_config(args.sim_time, args.n_samples)
    sampler = args.sampler or ("generator" if kind == "validation" else "train")
    log: list = []
    if sampler == "generator":
        try:
            pool = generate_pool(kind, *_counts_for(kind, args), exclude=exclude, min_distance=args.min_distance,
                                 sim_time=args.sim_time, n_samples=args.n_samples, seeds=_seeds_for(kind, args),
                                 candidates=args.candidates, log=log)
            return pool, None, None, {"sampler": "benchmark.generator", "chunks": log}
        except RuntimeError as err:  # a slot the generator cannot fill: fall back, and say so
            print(f"{kind}: case generator failed ({err}); using the training sampler", flush=True)
            sampler = "train (generator failed: " + str(err) + ")"
    pool, o_init, o_imc = training_pool(kind, *_counts_for(kind, args), exclude=exclude,
                                        min_distance=args.min_distance, config=config, seeds=_seeds_for(kind, args))
    return pool, o_init, o_imc, {"sampler": sampler if sampler != "train" else "trainer.data.sample_cases"}


def build_prompt_pool(args, kind: str) -> dict[str, Any]:
    from benchmark.cases import write_cases

    t0 = time.perf_counter()
    refs = _references(args, with_validation=kind == "grpo")
    pool, o_init, _, sampling = _pool(args, kind, refs)
    t_pool = time.perf_counter() - t0
    report = _exclusion(pool, refs, args.min_distance)
    if not report["ok"]:
        raise ValueError(f"{kind} pool is not apart from the other pools: {report}")
    recs, extra = prompt_records(pool, eval_config(args.sim_time, args.n_samples), args.n_demonstrations,
                                 _tokenizer(args), args.max_prompt_length, out_init=o_init)
    name = "validation" if kind == "validation" else "grpo_prompts"
    stem = name.split("_")[0]
    args.out.mkdir(parents=True, exist_ok=True)
    write_cases(args.out / f"{stem}_cases.csv", pool)
    write_jsonl(args.out / f"{name}.jsonl", recs)
    manifest = _common(args, kind, t0, refs, pool, report)
    manifest.update(extra, sampling=sampling, records=len(recs), file=f"{name}.jsonl",
                    sha256=file_sha256(args.out / f"{name}.jsonl"),
                    initial_success=sum(r["initial_success"] for r in recs),
                    wall_time_s={"pool": t_pool, "total": time.perf_counter() - t0})
    _write_manifest(args.out / f"{stem}_manifest.json", manifest)
    return manifest


def build_sft(args) -> dict[str, Any]:
    from benchmark.cases import write_cases

    t0 = time.perf_counter()
    refs = _references(args, with_validation=True)
    pool, o_init, o_imc, sampling = _pool(args, "sft", refs)
    t_pool = time.perf_counter() - t0
    report = _exclusion(pool, refs, args.min_distance)
    if not report["ok"]:
        raise ValueError(f"SFT pool is not apart from the other pools: {report}")
    t1 = time.perf_counter()
    recs, stats = sft_records(pool, eval_config(args.sim_time, args.n_samples), seed=_seeds_for("sft", args)[0],
                              feedback_fraction=args.feedback_fraction, max_depth=args.max_depth,
                              n_demonstrations=args.n_demonstrations, out_init=o_init, out_target=o_imc)
    t_chats = time.perf_counter() - t1
    preflight = None
    tok = _tokenizer(args)
    t2 = time.perf_counter()
    if tok is not None:
        recs, preflight = length_preflight(recs, tok, args.max_length)
    train, ev = stratified_split(recs, args.eval_fraction, args.split_seed)
    args.out.mkdir(parents=True, exist_ok=True)
    write_cases(args.out / "sft_cases.csv", pool)
    write_jsonl(args.out / "sft_train.jsonl", train)
    write_jsonl(args.out / "sft_eval.jsonl", ev)
    manifest = _common(args, "sft", t0, refs, pool, report)
    manifest.update(
        sampling=sampling, records=_counts(recs), train=_counts(train), eval=_counts(ev), generation=stats,
        split={"eval_fraction": args.eval_fraction, "seed": args.split_seed, "strata": "system x kind"},
        files={"sft_train.jsonl": file_sha256(args.out / "sft_train.jsonl"),
               "sft_eval.jsonl": file_sha256(args.out / "sft_eval.jsonl")},
        token_preflight=preflight or "skipped (no --tokenizer); `python -m trainer sft` checks again",
        wall_time_s={"pool": t_pool, "chats": t_chats, "preflight_and_write": time.perf_counter() - t2,
                     "total": time.perf_counter() - t0},
    )
    _write_manifest(args.out / "sft_manifest.json", manifest)
    return manifest


def main(args: argparse.Namespace) -> int:
    _enable_x64()
    order = ["validation", "sft", "grpo"] if args.what == "all" else [args.what]
    for what in order:
        m = build_sft(args) if what == "sft" else build_prompt_pool(args, what)
        print(f"{what}: {m['records'] if what != 'sft' else m['records']['total']} records in "
              f"{m['wall_time_s']['total']:.1f} s -> {args.out}", flush=True)
    return 0
