"""One launcher for a training box: reward server, optional ``trl vllm-serve``, ``accelerate launch``.

Device plan on a 5-GPU box (``--gpus 0,1,2,3,4``)::

    reward server   CPU by default (``--reward-device cpu``) or its own GPU (``--reward-device 4``)
    trl vllm-serve  its own GPU when the GRPO config generates with vLLM in server mode
    training ranks  every remaining GPU, one ``accelerate launch`` process each

The launcher starts the services, waits until each reports healthy (the reward server
prints ``listening on HOST:PORT`` once its health is SERVING; vLLM answers ``/health/``),
then runs the training command and tears everything down (process groups, SIGTERM then
SIGKILL) when training ends, fails, or the launcher is interrupted. Its exit code is
the training's; a reward-server outage during training exits with code 3 and leaves a
resumable checkpoint (``--resume``).
"""

from __future__ import annotations

import argparse
import os
import queue
import re
import shlex
import signal
import socket
import subprocess
import sys
import threading
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from trainer.config import CONFIG_DIR, GRPORunConfig, load_config, parse_overrides


@dataclass
class Plan:
    """What will run where."""

    stage: str
    training_gpus: list[str]
    reward_device: str | None  # "cpu", a GPU id, or None (use an external server)
    vllm_gpu: str | None
    reward_address: str
    vllm_port: int | None
    commands: dict[str, list[str]] = field(default_factory=dict)
    envs: dict[str, dict[str, str]] = field(default_factory=dict)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _gpu_list(text: str) -> list[str]:
    gpus = [g.strip() for g in text.split(",") if g.strip()]
    if len(set(gpus)) != len(gpus):
        raise ValueError(f"--gpus lists a device twice: {text!r}")
    return gpus


def make_plan(args: argparse.Namespace) -> Plan:
    gpus = _gpu_list(args.gpus) if args.gpus else []
    overrides = parse_overrides(args.set)
    reward_device = None if args.reward_address else args.reward_device
    if reward_device not in (None, "cpu"):
        if reward_device not in gpus:
            raise ValueError(f"--reward-device {reward_device!r} is not one of --gpus {gpus}")
        gpus.remove(reward_device)
    vllm_gpu, vllm_port = None, None
    if args.stage == "grpo":
        cfg = load_config(GRPORunConfig, args.config, overrides)
        wants_vllm = cfg.use_vllm if cfg.use_vllm is not None else bool(gpus) and _vllm_installed()
        if wants_vllm and cfg.vllm_mode == "server":
            if len(gpus) < 2:
                raise ValueError("vLLM server mode needs a GPU of its own plus at least one training GPU; "
                                 f"left: {gpus}")
            vllm_gpu = args.vllm_gpu if args.vllm_gpu is not None else gpus[-1]
            if vllm_gpu not in gpus:
                raise ValueError(f"--vllm-gpu {vllm_gpu!r} is not one of the free GPUs {gpus}")
            gpus.remove(vllm_gpu)
            vllm_port = args.vllm_port or cfg.vllm_server_port
            overrides.update(use_vllm=True, vllm_server_host="127.0.0.1", vllm_server_port=vllm_port)
        elif not wants_vllm:
            overrides["use_vllm"] = False
    port = args.reward_port or free_port()
    address = args.reward_address or f"127.0.0.1:{port}"
    plan = Plan(args.stage, gpus, reward_device, vllm_gpu, address, vllm_port)
    if args.stage == "grpo":
        overrides["reward_server"] = [address]
    py = [sys.executable]
    if reward_device is not None and args.stage == "grpo":
        plan.commands["reward_server"] = py + ["-m", "reward_server", "serve", "--address", address,
                                               *shlex.split(args.reward_args or "")]
        env = {"XLA_PYTHON_CLIENT_PREALLOCATE": "false"}
        if reward_device == "cpu":
            env.update(CUDA_VISIBLE_DEVICES="", JAX_PLATFORMS="cpu")
        else:
            env.update(CUDA_VISIBLE_DEVICES=reward_device)
        plan.envs["reward_server"] = env
    if vllm_gpu is not None:
        plan.commands["vllm"] = ["trl", "vllm-serve", "--model", cfg.model_name_or_path, "--host", "127.0.0.1",
                                 "--port", str(vllm_port), *shlex.split(args.vllm_args or "")]
        plan.envs["vllm"] = {"CUDA_VISIBLE_DEVICES": vllm_gpu}
    sets = [a for k, v in overrides.items() for a in ("--set", f"{k}={_yaml_value(v)}")]
    train = ["-m", "trainer", args.stage, "--config", str(args.config), *sets]
    if args.resume:
        train += ["--resume", args.resume]
    if gpus:
        plan.commands["train"] = ["accelerate", "launch", "--config_file", str(args.accelerate_config),
                                  "--num_processes", str(len(gpus)), *train]
        plan.envs["train"] = {"CUDA_VISIBLE_DEVICES": ",".join(gpus)}
    else:  # CPU: one process, no accelerate
        plan.commands["train"] = py + train
        plan.envs["train"] = {"CUDA_VISIBLE_DEVICES": ""}
    return plan


def _yaml_value(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, list):
        return "[" + ", ".join(str(x) for x in v) + "]"
    return str(v)


def _vllm_installed() -> bool:
    import importlib.util

    return importlib.util.find_spec("vllm") is not None


class Services:
    """Started child processes (each its own process group), stopped in reverse order."""

    def __init__(self) -> None:
        self.procs: list[tuple[str, subprocess.Popen]] = []

    def start(self, name: str, cmd: list[str], env: dict[str, str], log_dir: Path) -> subprocess.Popen:
        log_dir.mkdir(parents=True, exist_ok=True)
        full_env = {**os.environ, **env}
        if name == "train":  # the training's own output stays on the launcher's terminal
            stdout, stderr = None, None
        elif name == "reward_server":  # read for the "listening on" line, then copied to its log
            stdout, stderr = subprocess.PIPE, subprocess.STDOUT
        else:
            stdout, stderr = open(log_dir / f"{name}.log", "w"), subprocess.STDOUT
        proc = subprocess.Popen(cmd, env=full_env, stdout=stdout, stderr=stderr, text=True, start_new_session=True)
        self.procs.append((name, proc))
        return proc

    def stop_all(self, grace_s: float = 15.0) -> None:
        for name, proc in reversed(self.procs):
            if proc.poll() is None:
                try:
                    os.killpg(proc.pid, signal.SIGTERM)
                except ProcessLookupError:
                    continue
        deadline = time.monotonic() + grace_s
        for name, proc in reversed(self.procs):
            try:
                proc.wait(timeout=max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                try:
                    os.killpg(proc.pid, signal.SIGKILL)
                except ProcessLookupError:
                    pass
                proc.wait()
        self.procs.clear()


# The whole line, so that a line another writer garbled is never taken for an address.
_LISTENING = re.compile(r"listening on (\S+:\d+)")


def wait_for_reward_server(proc: subprocess.Popen, timeout_s: float, log_path: Path) -> str:
    """Reads the server's stdout until ``listening on HOST:PORT``; copies it to ``log_path``."""
    lines: queue.Queue = queue.Queue()
    log = open(log_path, "w")

    def pump() -> None:
        for line in proc.stdout:
            log.write(line)
            log.flush()
            lines.put(line)
        lines.put(None)

    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            line = lines.get(timeout=0.5)
        except queue.Empty:
            continue
        if line is None:
            raise RuntimeError(f"reward server exited with code {proc.wait()} before serving; see {log_path}")
        announced = _LISTENING.fullmatch(line.strip())
        if announced:
            return announced.group(1)
    raise TimeoutError(f"reward server not serving after {timeout_s:.0f} s; see {log_path}")


def wait_for_http(url: str, proc: subprocess.Popen, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with code {proc.returncode} before it was healthy")
        try:
            with urllib.request.urlopen(url, timeout=2) as r:
                if r.status == 200:
                    return
        except OSError:
            pass
        time.sleep(1.0)
    raise TimeoutError(f"{what} not healthy at {url} after {timeout_s:.0f} s")


def run(plan: Plan, log_dir: Path, health_timeout_s: float = 900.0) -> int:
    services = Services()
    previous = {s: signal.getsignal(s) for s in (signal.SIGTERM, signal.SIGINT)}

    def _interrupt(signum, frame):
        raise KeyboardInterrupt

    for s in previous:
        signal.signal(s, _interrupt)
    try:
        if "reward_server" in plan.commands:
            proc = services.start("reward_server", plan.commands["reward_server"], plan.envs["reward_server"], log_dir)
            addr = wait_for_reward_server(proc, health_timeout_s, log_dir / "reward_server.log")
            print(f"reward server serving on {addr}", flush=True)
        if "vllm" in plan.commands:
            proc = services.start("vllm", plan.commands["vllm"], plan.envs["vllm"], log_dir)
            wait_for_http(f"http://127.0.0.1:{plan.vllm_port}/health/", proc, health_timeout_s, "trl vllm-serve")
            print(f"vLLM serving on 127.0.0.1:{plan.vllm_port}", flush=True)
        train = services.start("train", plan.commands["train"], plan.envs["train"], log_dir)
        while train.poll() is None:
            for name, p in services.procs:
                if name != "train" and p.poll() is not None:
                    print(f"{name} exited with code {p.returncode} during training; the trainer's bounded "
                          "retries will stop it with a resumable checkpoint", file=sys.stderr, flush=True)
            time.sleep(2.0)
        return train.returncode
    except KeyboardInterrupt:
        print("interrupted: stopping all services", file=sys.stderr, flush=True)
        return 130
    except (RuntimeError, TimeoutError) as exc:
        print(f"launch failed: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        services.stop_all()
        for s, h in previous.items():
            signal.signal(s, h)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("stage", choices=("grpo", "sft"), help="which training command to run")
    p.add_argument("--config", required=True, type=Path, help="YAML run config (trainer/configs/*.yaml)")
    p.add_argument("--gpus", default="", help="comma-separated GPU ids of this box, e.g. 0,1,2,3,4 (empty: CPU)")
    p.add_argument("--reward-device", default="cpu",
                   help="'cpu' (default) or one GPU id from --gpus for the reward server")
    p.add_argument("--reward-address", default=None,
                   help="use an already running reward server at HOST:PORT instead of starting one")
    p.add_argument("--reward-port", type=int, default=None, help="port for the started reward server (default: free)")
    p.add_argument("--reward-args", default="", help="extra arguments for `python -m reward_server serve`")
    p.add_argument("--vllm-gpu", default=None, help="GPU id for `trl vllm-serve` (default: the last free GPU)")
    p.add_argument("--vllm-port", type=int, default=None, help="port of `trl vllm-serve` (default: the config's)")
    p.add_argument("--vllm-args", default="", help="extra arguments for `trl vllm-serve`")
    p.add_argument("--accelerate-config", type=Path, default=CONFIG_DIR / "accelerate_5gpu.yaml",
                   help="accelerate config for the training ranks (--num_processes is set from the GPUs)")
    p.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a config option (repeatable)")
    p.add_argument("--resume", default=None, help="checkpoint directory to resume from")
    p.add_argument("--log-dir", type=Path, default=Path("runs/launch_logs"), help="service logs go here")
    p.add_argument("--health-timeout", type=float, default=900.0, help="seconds to wait for each service")
    p.add_argument("--dry-run", action="store_true", help="print the plan and the commands, start nothing")


def main(args: argparse.Namespace) -> int:
    plan = make_plan(args)
    print(f"training ranks on GPUs {plan.training_gpus or ['cpu']}; reward server: "
          f"{plan.reward_device or 'external'} at {plan.reward_address}; vLLM: {plan.vllm_gpu or 'off'}", flush=True)
    for name, cmd in plan.commands.items():
        env = " ".join(f"{k}={v}" for k, v in plan.envs.get(name, {}).items())
        print(f"  {name}: {env} {shlex.join(cmd)}", flush=True)
    if args.dry_run:
        return 0
    return run(plan, args.log_dir, args.health_timeout)
