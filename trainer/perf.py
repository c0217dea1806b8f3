"""Wall time of GRPO steps on the CPU smoke configuration, split into generation, reward, update.

``python -m trainer.perf [--steps 4] [--sim-time 4000 --n-samples 40001]`` builds the tiny
Qwen3-architecture model, gives it a short SFT on canonical replies (so completions
parse and are simulated), writes a small validation and GRPO prompt pool with
``python -m trainer data`` (full prompts: ten demonstrations), starts the reward
server as its own process (paper horizon by default), runs ``trainer/configs/grpo_smoke.yaml``
(4 prompts x 4 completions, 64 tokens) and prints one row per step. The first step
carries one-off costs (allocator, first generation); the summary line averages the others.

This process never imports JAX; the data command and the reward server run as
subprocesses, as on a training box.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from trainer.config import CONFIG_DIR, GRPORunConfig, load_config
from trainer.launch import Services, wait_for_reward_server


def _time_parseable_reward(address: str, work: Path, cfg: GRPORunConfig, repeats: int = 3) -> dict:
    """One scoring RPC of G x prompts completions that all parse, so every one is simulated."""
    import csv

    from reward_server.client import RewardClient
    from trainer.records import PROCESS_COLUMNS, read_jsonl

    n = cfg.prompts_per_rank_per_step * cfg.num_generations
    pool = read_jsonl(work / "data" / "grpo_prompts.jsonl")
    with open(work / "data" / "grpo_cases.csv") as fh:
        imc = {r["case_id"]: r for r in csv.DictReader(fh)}
    rows = [pool[i % len(pool)] for i in range(n)]
    cols = {c: [r[c] for r in rows] for c in PROCESS_COLUMNS}
    completion = [f"P:{float(imc[r['id']]['imc_kp']):.6g}; I:{float(imc[r['id']]['imc_ki']):.6g}; "
                  f"D:{float(imc[r['id']]['imc_kd']):.6g}" for r in rows]
    client = RewardClient(address, timeout=120.0)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        client.score(**cols, completion=completion, truncated=[False] * n)
        times.append(time.perf_counter() - t0)
    return {"n": n, "min_s": min(times), "repeats": repeats}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m trainer.perf", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--steps", type=int, default=4, help="GRPO steps to time")
    p.add_argument("--sim-time", type=float, default=4000.0, help="reward simulation horizon, s")
    p.add_argument("--n-samples", type=int, default=40001, help="reward simulation samples")
    p.add_argument("--workdir", type=Path, default=None, help="keep the run here (default: a temp folder)")
    args = p.parse_args(argv)

    import torch

    from trainer.grpo import run_grpo
    from trainer.tiny_model import build_tiny_model, sft_on_canonical_replies

    work = args.workdir or Path(tempfile.mkdtemp(prefix="trainer_perf_"))
    work.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    model = sft_on_canonical_replies(build_tiny_model(work / "tiny"), work / "sft")
    t_sft = time.perf_counter() - t0
    sim = ["--sim-time", str(args.sim_time), "--n-samples", str(args.n_samples)]
    t0 = time.perf_counter()
    for what, n in (("validation", "10"), ("grpo", "10")):
        subprocess.run([sys.executable, "-m", "trainer", "data", what, "--out", str(work / "data"), "--fopdt", n,
                        "--sopdt", n, "--sampler", "train", *sim], check=True)
    t_data = time.perf_counter() - t0

    services = Services()
    try:
        proc = services.start("reward_server", [sys.executable, "-m", "reward_server", "serve", "--address",
                                                "127.0.0.1:0", "--sim-time", str(args.sim_time), "--n-samples",
                                                str(args.n_samples), "--lane-buckets", "16"],
                              {"JAX_PLATFORMS": "cpu"}, work)
        t0 = time.perf_counter()
        address = wait_for_reward_server(proc, 900.0, work / "reward_server.log")
        t_server = time.perf_counter() - t0
        cfg = load_config(GRPORunConfig, CONFIG_DIR / "grpo_smoke.yaml", {
            "model_name_or_path": model, "train_file": str(work / "data" / "grpo_prompts.jsonl"),
            "validation_file": str(work / "data" / "validation.jsonl"), "output_dir": str(work / "grpo"),
            "reward_server": [address], "max_steps": args.steps, "save_steps": 10_000, "validation_max_cases": 4})
        manifest = run_grpo(cfg)
        parseable = _time_parseable_reward(address, work, cfg)
    finally:
        services.stop_all()
    trainer = manifest.pop("trainer")
    steps = sorted(trainer.step_timer.seconds)
    gen, rew = trainer.timings["generation_s"], trainer.timings["reward_s"]
    rows = []
    for n, step in enumerate(steps):
        total = trainer.step_timer.seconds[step]
        rows.append((step, total, gen[n], rew[n], total - gen[n] - rew[n]))
    print(f"\nGRPO step timing, CPU smoke configuration ({cfg.prompts_per_rank_per_step} prompts x "
          f"{cfg.num_generations} completions, {cfg.max_completion_length} tokens, tiny Qwen3 model, "
          f"reward {args.n_samples} samples over {args.sim_time:g} s)")
    print(f"machine: {platform.processor() or platform.machine()}, torch {torch.__version__}, "
          f"{torch.get_num_threads()} threads")
    print(f"one-off: tiny model + SFT {t_sft:.1f} s, data {t_data:.1f} s, reward-server warm-up {t_server:.1f} s")
    print(f"{'step':>4} {'total s':>9} {'generation s':>13} {'reward s':>9} {'update s':>9}")
    for r in rows:
        print(f"{r[0]:>4} {r[1]:>9.3f} {r[2]:>13.3f} {r[3]:>9.3f} {r[4]:>9.3f}")
    if len(rows) > 1:
        mean = [statistics.fmean(r[i] for r in rows[1:]) for i in range(1, 5)]
        print(f"mean of steps 2..{rows[-1][0]}: total {mean[0]:.3f} s = generation {mean[1]:.3f} + "
              f"reward {mean[2]:.3f} + update {mean[3]:.3f}")
    print(f"reward call with {parseable['n']} parseable completions (the pool's balanced IMC gains as canonical "
          f"replies, i.e. every one simulated): min {parseable['min_s']:.3f} s over {parseable['repeats']} calls")
    parsed = [h.get("pid_reward/safe") for h in trainer.state.log_history if "pid_reward/safe" in h]
    print(f"share of safe (parsed and stable) completions per step: {parsed}")
    prompt_tokens = [len(trainer.processing_class.apply_chat_template(r["prompt"], tokenize=True,
                                                                       add_generation_prompt=True)["input_ids"])
                     for r in trainer.train_dataset.select(range(4))]
    print(f"prompt lengths (tiny tokenizer): {prompt_tokens}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
