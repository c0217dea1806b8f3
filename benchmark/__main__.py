"""Command line of the tuning benchmark: `python -m benchmark {run,report,demo,generate,demonstrations}`."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

DESCRIPTION = """\
Closed-loop PID tuning benchmark (section 4.1 of the paper). An agent sees what a
plant engineer sees (current gains, IAE, observed dead time, requested style,
response features and their diagnosis), proposes gains, the simulator validates
them and unresolved deficiencies come back as feedback, for up to --rounds rounds.

  run             run one agent on a case pool (resumes an interrupted run)
  report          compare run directories (Pass@k, final metrics, paper numbers)
  demo            IMC + the model-free baseline on the 200 frozen cases, report, plots
  generate        write a new case pool with the S6 protocol
  demonstrations  rebuild the packaged demonstration table of the prompts
"""


def _enable_x64() -> None:
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from jaxsim.host import use_host_devices

    use_host_devices()  # batches shard over every core
    import jax

    jax.config.update("jax_enable_x64", True)


def _add_sim(p: argparse.ArgumentParser) -> None:
    p.add_argument("--sim-time", type=float, default=4000.0,
                   help="simulation horizon in s (paper: 4000)")
    p.add_argument("--n-samples", type=int, default=40001,
                   help="samples including both ends (paper: 40001, i.e. dt = 0.1 s)")


def _add_cases(p: argparse.ArgumentParser) -> None:
    p.add_argument("--cases", default="all", choices=("all", "fopdt", "sopdt"),
                   help="process class to run (default: all)")
    p.add_argument("--pool", default="evaluation",
                   help="'evaluation' (the 200 frozen cases), 'demonstration' or a CSV path "
                        "with the columns of evaluation_cases.csv")
    p.add_argument("--limit", type=int, default=None,
                   help="run only the first N cases of each selected class")
    p.add_argument("--case-id", action="append", default=None,
                   help="run only this case (repeatable)")


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m benchmark", description=DESCRIPTION,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)

    r = sub.add_parser("run", help="run one agent", formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    r.add_argument("--agent", required=True, choices=("imc", "identify", "openai", "hf"),
                   help="imc: model-based reference (knows the process); identify: model-free "
                        "identify-and-retune baseline; openai: an OpenAI-compatible chat server; "
                        "hf: a local transformers model directory")
    r.add_argument("-o", "--output", required=True, help="run directory (rounds.jsonl, summary.csv)")
    _add_cases(r)
    r.add_argument("--variant", default="full", choices=("full", "kpi3", "numeric8"),
                   help="prompt variant: diagnoses + 8 indicators, 3 headline indicators, or 8 numbers")
    r.add_argument("--style", default="balanced", choices=("balanced", "aggressive", "conservative"),
                   help="requested control style (selects the demonstrations)")
    r.add_argument("--rounds", type=int, default=None,
                   help="tuning rounds per case (default 8; 1 for --agent imc)")
    r.add_argument("--demonstrations", type=int, default=10,
                   help="demonstrations in the initial prompt")
    r.add_argument("--batch-size", type=int, default=None,
                   help="cases advanced together per round (default: the agent's)")
    r.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_sim(r)
    g = r.add_argument_group("openai agent")
    g.add_argument("--model", help="model name (openai) or model directory (hf)")
    g.add_argument("--base-url", default=None, help="e.g. http://127.0.0.1:8000/v1")
    g.add_argument("--api-key-env", default="OPENAI_API_KEY",
                   help="environment variable holding the API key")
    g.add_argument("--temperature", type=float, default=0.1, help="sampling temperature (paper: 0.1)")
    g.add_argument("--top-p", type=float, default=0.1, help="nucleus sampling top-p (paper: 0.1)")
    g.add_argument("--max-tokens", type=int, default=None,
                   help="completion token limit (default 256 openai, 64 hf)")
    g.add_argument("--timeout", type=float, default=60.0, help="per-request timeout, s")
    g.add_argument("--max-retries", type=int, default=3,
                   help="retries after timeouts, connection errors, 429 and 5xx")
    g.add_argument("--concurrency", type=int, default=8, help="requests in flight at once")
    g.add_argument("--thinking", default="off", choices=("off", "server"),
                   help="off: send the thinking-off switches; server: send nothing")
    g.add_argument("--seed", type=int, default=None, help="sampling seed sent to the server")
    g.add_argument("--extra-body", default=None, help="JSON object merged into every request")
    h = r.add_argument_group("hf agent")
    h.add_argument("--device", default=None, help="torch device (default: cuda if available)")
    h.add_argument("--dtype", default="auto", help="torch dtype: auto, float32, bfloat16")
    h.add_argument("--do-sample", action="store_true", help="sample instead of greedy decoding")
    h.add_argument("--hf-batch-size", type=int, default=8, help="prompts per generate call")
    i = r.add_argument_group("identify agent")
    i.add_argument("--method", default="imc", choices=("imc", "simc"), help="retuning rule")
    i.add_argument("--fit-model", default="class", choices=("class", "fopdt"),
                   help="class: fit the model of the process class; fopdt: always FOPDT")
    i.add_argument("--noise", type=float, default=0.0,
                   help="std of white noise added to the recorded output before fitting")

    rep = sub.add_parser("report", help="compare runs")
    rep.add_argument("runs", nargs="+", help="run directories")
    rep.add_argument("--published-stats", action="store_true",
                     help="final overshoot/sse from 1-s samples, sse over the last 100 s "
                          "(how the paper computed them), instead of full resolution")
    rep.add_argument("--plots", default=None, help="write PNG figures into this directory")

    d = sub.add_parser("demo", help="IMC and the model-free baseline, report and plots",
                       formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    d.add_argument("-o", "--output", default="runs/demo", help="output directory")
    _add_cases(d)
    d.add_argument("--rounds", type=int, default=8, help="rounds of the model-free baseline")
    d.add_argument("--no-plots", action="store_true", help="skip the PNG figures")
    d.add_argument("--no-progress", action="store_true", help="no progress bar")
    _add_sim(d)

    gen = sub.add_parser("generate", help="new case pool (S6 protocol)",
                         formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    gen.add_argument("-o", "--output", required=True, help="CSV to write")
    gen.add_argument("--system", default="fopdt", choices=("fopdt", "sopdt"), help="process class")
    gen.add_argument("-n", type=int, default=100, help="cases to generate")
    gen.add_argument("--seed", type=int, required=True, help="random seed")
    gen.add_argument("--exclude", action="append", default=None,
                     help="pools to keep apart from: 'evaluation', 'demonstration' or CSV paths "
                          "(default: both frozen pools)")
    gen.add_argument("--min-distance", type=float, default=0.02,
                     help="minimum normalised process distance to any excluded case "
                          "(see benchmark.cases.PROCESS_RANGES)")
    gen.add_argument("--candidates", type=int, default=16,
                     help="perturbation candidates screened per case and pass")
    gen.add_argument("--id-prefix", default=None, help="case_id prefix")
    _add_sim(gen)

    dm = sub.add_parser("demonstrations", help="rebuild benchmark/data/demonstrations.json")
    dm.add_argument("-o", "--output", default=None, help="path (default: the packaged file)")
    return ap


def _select(args):
    from benchmark.cases import load_cases

    cases = load_cases(args.pool, args.cases)
    if args.case_id:
        want = set(args.case_id)
        missing = want - {c.case_id for c in cases}
        if missing:
            raise SystemExit(f"--case-id: unknown case {min(missing)!r}")
        cases = [c for c in cases if c.case_id in want]
    if args.limit is not None:
        if args.limit < 1:
            raise SystemExit(f"--limit must be >= 1, got {args.limit}")
        out = []
        for s in ("fopdt", "sopdt"):
            out += [c for c in cases if c.system == s][: args.limit]
        cases = out
    if not cases:
        raise SystemExit("no cases selected")
    return cases


def _agent(args, config):
    if args.agent == "imc":
        from benchmark.agents.imc import IMCAgent

        return IMCAgent()
    if args.agent == "identify":
        from benchmark.agents.identify import IdentifyAgent

        return IdentifyAgent(sim=config.eval_config().sim, method=args.method, model=args.fit_model,
                             noise=args.noise, seed=args.seed if args.seed is not None else 0)
    if not args.model:
        raise SystemExit(f"--agent {args.agent} needs --model")
    if args.agent == "openai":
        from benchmark.agents.openai_chat import OpenAIChatAgent

        extra = json.loads(args.extra_body) if args.extra_body else None
        if extra is not None and not isinstance(extra, dict):
            raise SystemExit(f"--extra-body must be a JSON object, got {args.extra_body!r}")
        return OpenAIChatAgent(
            args.model, base_url=args.base_url, api_key_env=args.api_key_env,
            temperature=args.temperature, top_p=args.top_p, max_tokens=args.max_tokens or 256,
            timeout=args.timeout, max_retries=args.max_retries, concurrency=args.concurrency,
            thinking=args.thinking, seed=args.seed, extra_body=extra,
        )  # fmt: skip
    from benchmark.agents.hf import HFAgent

    return HFAgent(
        args.model, max_new_tokens=args.max_tokens or 64, batch_size=args.hf_batch_size,
        do_sample=args.do_sample, temperature=args.temperature, top_p=args.top_p,
        device=args.device, dtype=args.dtype, seed=args.seed if args.seed is not None else 42,
    )  # fmt: skip


def _cmd_run(args) -> int:
    from benchmark import loop, report

    cases = _select(args)
    rounds = args.rounds if args.rounds is not None else (1 if args.agent == "imc" else 8)
    config = loop.RunConfig(rounds=rounds, variant=args.variant, style=args.style,
                            n_demonstrations=args.demonstrations, sim_time=args.sim_time,
                            n_samples=args.n_samples)
    agent = _agent(args, config)
    t0 = time.perf_counter()
    try:
        loop.run(cases, agent, args.output, config, batch_size=args.batch_size,
                 progress=not args.no_progress)
    finally:
        agent.close()
    print(f"wall time {time.perf_counter() - t0:.1f} s")
    print(report.report([args.output]))
    return 0


def _cmd_report(args) -> int:
    from benchmark import report

    for d in args.runs:
        if not (Path(d) / "rounds.jsonl").exists():
            raise SystemExit(f"report: {d} has no rounds.jsonl")
    print(report.report(args.runs, published=args.published_stats))
    if args.plots:
        from benchmark import plots

        for p in plots.write_all(args.runs, args.plots):
            print(f"wrote {p}")
    return 0


def _cmd_demo(args) -> int:
    from benchmark import loop, report
    from benchmark.agents.identify import IdentifyAgent
    from benchmark.agents.imc import IMCAgent

    cases = _select(args)
    out = Path(args.output)
    walls = {}
    for name, agent, rounds in (
        ("imc", IMCAgent(), 1),
        ("identify", None, args.rounds),
    ):
        config = loop.RunConfig(rounds=rounds, sim_time=args.sim_time, n_samples=args.n_samples)
        if agent is None:
            agent = IdentifyAgent(sim=config.eval_config().sim)
        t0 = time.perf_counter()
        loop.run(cases, agent, out / name, config, progress=not args.no_progress)
        walls[name] = time.perf_counter() - t0
    dirs = [out / "imc", out / "identify"]
    text = report.report(dirs)
    text += "\n\nWall time: " + ", ".join(f"{k} {v:.1f} s" for k, v in walls.items())
    text += f" ({len(cases)} cases)"
    (out / "report.txt").write_text(text + "\n")
    print(text)
    if not args.no_plots:
        from benchmark import plots

        for p in plots.write_all(dirs, out):
            print(f"wrote {p}")
    return 0


def _cmd_generate(args) -> int:
    from benchmark import cases as cs, generator

    exclude = []
    for name in args.exclude or ["evaluation", "demonstration"]:
        exclude += cs.load_cases(name)
    sim = generator.SimSettings(args.sim_time, args.n_samples)
    pool = generator.generate(args.system, args.n, args.seed, exclude=exclude,
                              min_distance=args.min_distance, candidates=args.candidates,
                              sim=sim, id_prefix=args.id_prefix)
    cs.write_cases(args.output, pool)
    print(f"wrote {len(pool)} cases to {args.output}")
    return 0


def _cmd_demonstrations(args) -> int:
    from benchmark import demonstrations

    path = demonstrations.write_table(args.output)
    print(f"wrote {path}")
    return 0


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    _enable_x64()
    cmd = {"run": _cmd_run, "report": _cmd_report, "demo": _cmd_demo,
           "generate": _cmd_generate, "demonstrations": _cmd_demonstrations}[args.command]
    try:
        return cmd(args)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
