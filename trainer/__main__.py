"""``python -m trainer {data,sft,grpo,validate,launch}``: SFT data, SFT, PI-GRPO, launcher.

Imports are lazy per subcommand: ``data`` is the only one that loads JAX (through
jaxsim and the benchmark); ``sft``, ``grpo``, ``validate`` and ``launch`` never do.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

DESCRIPTION = """\
Physics-informed fine-tuning of a small causal LM for PID tuning (paper section 2.3, S4).

  data      build the SFT chats, the GRPO prompt pool and the validation pool with jaxsim
  sft       full-parameter SFT with TRL's SFTTrainer (loss on the final assistant turn)
  grpo      PI-GRPO with TRL's GRPOTrainer, rewards from the reward server
  validate  greedy validation of a model (or adapter) on the validation pool
  launch    start reward server (+ trl vllm-serve) and accelerate launch on one box

Typical sequence (5-GPU box):
  python -m trainer data all --out runs/data --tokenizer MODEL_DIR
  python -m trainer launch sft  --config trainer/configs/sft.yaml  --gpus 0,1,2,3,4
  python -m trainer launch grpo --config trainer/configs/grpo.yaml --gpus 0,1,2,3,4
"""


def _add_run(sub, name: str, help: str) -> argparse.ArgumentParser:
    p = sub.add_parser(name, help=help, description=help)
    p.add_argument("--config", required=True, type=Path, help="YAML run config (see trainer/configs/)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE",
                   help="override one option, value parsed as YAML (repeatable), e.g. --set max_steps=10")
    p.add_argument("--resume", default=None,
                   help="checkpoint directory to resume from (optimizer, scheduler, sampler, KL state)")
    return p


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m trainer", description=DESCRIPTION,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    p = sub.add_parser("data", help="build SFT records and prompt pools (uses jaxsim)",
                       description="Build the SFT chats (S4), the GRPO first-turn prompt pool and the validation "
                                   "pool, all rendered by benchmark.prompts and verified with jaxsim.")
    from trainer.data import add_arguments as add_data

    add_data(p)
    _add_run(sub, "sft", "full-parameter SFT (TRL SFTTrainer)")
    _add_run(sub, "grpo", "physics-informed GRPO (TRL GRPOTrainer + reward server)")
    p = sub.add_parser("validate", help="greedy validation of a model on the validation pool",
                       description="Greedy validation (Pass@1, mean R_iae, mean reward) through the reward server.")
    p.add_argument("--model", required=True, help="model directory, or an adapter directory (with --base)")
    p.add_argument("--base", default=None, help="base model directory when --model is a LoRA adapter")
    p.add_argument("--validation-file", required=True, help="JSONL validation pool")
    p.add_argument("--reward-server", required=True, help="HOST:PORT of the reward server")
    p.add_argument("--max-new-tokens", type=int, default=64)
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--bf16", action="store_true", help="load the model in bf16 (the precision it was validated in)")
    from trainer.launch import add_arguments as add_launch

    add_launch(sub.add_parser("launch", help="run SFT or GRPO with its services on one box",
                              description="Start the reward server (CPU or its own GPU), optionally trl "
                                          "vllm-serve, then accelerate launch on the remaining GPUs; wait for "
                                          "health; tear everything down on exit or failure."))
    return parser


def _validate(args) -> int:
    import torch
    from transformers import AutoModelForCausalLM, AutoTokenizer

    from trainer.config import GRPORunConfig
    from trainer.grpo import load_prompt_pool, make_score_fn
    from trainer.validation import validate

    dtype = torch.bfloat16 if args.bf16 else torch.float32
    base = args.base or args.model
    model = AutoModelForCausalLM.from_pretrained(base, dtype=dtype)
    if args.base:
        from peft import PeftModel

        model = PeftModel.from_pretrained(model, args.model)
    tok = AutoTokenizer.from_pretrained(args.model if Path(args.model, "tokenizer_config.json").is_file() else base)
    recs = load_prompt_pool(args.validation_file, "validation pool")
    score = make_score_fn(GRPORunConfig(reward_server=[args.reward_server]))
    s = validate(model, tok, recs, score, step=0, kl=0.0, max_new_tokens=args.max_new_tokens,
                 batch_size=args.batch_size)
    print(json.dumps(s.__dict__, indent=1))
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    if args.command == "data":
        from jaxsim.host import use_host_devices

        use_host_devices()  # before JAX starts: a host device per core, whole loops compiled
        from trainer.data import main as data_main

        return data_main(args)
    if args.command == "launch":
        from trainer.launch import main as launch_main

        return launch_main(args)
    if args.command == "validate":
        return _validate(args)
    from trainer.config import GRPORunConfig, SFTRunConfig, load_config, parse_overrides

    overrides = parse_overrides(args.set)
    if args.command == "sft":
        from trainer.sft import run_sft

        manifest = run_sft(load_config(SFTRunConfig, args.config, overrides), args.resume)
        print(json.dumps({k: manifest[k] for k in ("model", "best_checkpoint", "best_eval_loss", "global_step")}))
        return 0
    from trainer.grpo import EXIT_REWARD_OUTAGE, RewardServerUnavailable, run_grpo

    try:
        manifest = run_grpo(load_config(GRPORunConfig, args.config, overrides), args.resume)
    except RewardServerUnavailable as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_REWARD_OUTAGE
    manifest.pop("trainer", None)
    print(json.dumps({k: manifest[k] for k in ("selected_step", "policy", "stopped", "global_step",
                                               "timing_per_step")}, default=str))
    return 0


if __name__ == "__main__":
    sys.exit(main())
