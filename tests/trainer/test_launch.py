"""The launcher's device plan and its command lines (nothing is started)."""

import argparse

import pytest

from trainer.config import CONFIG_DIR
from trainer.launch import add_arguments, make_plan


def _args(*argv):
    p = argparse.ArgumentParser()
    add_arguments(p)
    return p.parse_args(list(argv))


def test_five_gpus_reward_on_cpu_vllm_on_its_own_gpu():
    plan = make_plan(_args("grpo", "--config", str(CONFIG_DIR / "grpo.yaml"), "--gpus", "0,1,2,3,4",
                           "--reward-port", "50099", "--set", "use_vllm=true"))
    assert plan.vllm_gpu == "4" and plan.training_gpus == ["0", "1", "2", "3"]
    assert plan.envs["reward_server"]["CUDA_VISIBLE_DEVICES"] == "" and plan.envs["train"]["CUDA_VISIBLE_DEVICES"] == "0,1,2,3"
    train = plan.commands["train"]
    assert train[:2] == ["accelerate", "launch"] and train[train.index("--num_processes") + 1] == "4"
    assert "reward_server=[127.0.0.1:50099]" in train and "vllm_server_port=8000" in train
    assert plan.commands["reward_server"][-2:] == ["--address", "127.0.0.1:50099"]
    assert plan.commands["vllm"][:3] == ["trl", "vllm-serve", "--model"]


def test_reward_server_on_its_own_gpu_and_no_vllm():
    plan = make_plan(_args("grpo", "--config", str(CONFIG_DIR / "grpo.yaml"), "--gpus", "0,1,2,3,4",
                           "--reward-device", "0", "--set", "use_vllm=false"))
    assert plan.training_gpus == ["1", "2", "3", "4"] and plan.vllm_gpu is None
    assert plan.envs["reward_server"]["CUDA_VISIBLE_DEVICES"] == "0"
    assert "use_vllm=false" in plan.commands["train"]


def test_cpu_run_uses_one_plain_process_and_external_server():
    plan = make_plan(_args("grpo", "--config", str(CONFIG_DIR / "grpo_smoke.yaml"),
                           "--reward-address", "127.0.0.1:6000"))
    assert "reward_server" not in plan.commands and plan.training_gpus == []
    assert plan.commands["train"][1:4] == ["-m", "trainer", "grpo"]


def test_bad_device_plans_are_refused():
    with pytest.raises(ValueError, match="twice"):
        make_plan(_args("grpo", "--config", str(CONFIG_DIR / "grpo.yaml"), "--gpus", "0,0"))
    with pytest.raises(ValueError, match="--reward-device '7'"):
        make_plan(_args("grpo", "--config", str(CONFIG_DIR / "grpo.yaml"), "--gpus", "0,1", "--reward-device", "7"))
    with pytest.raises(ValueError, match="vLLM server mode needs"):
        make_plan(_args("grpo", "--config", str(CONFIG_DIR / "grpo.yaml"), "--gpus", "0", "--set", "use_vllm=true"))


@pytest.mark.train
def test_services_wait_for_health_and_tear_down(tmp_path):
    """A real reward server process: started, healthy, then its whole process group stopped."""
    import sys

    pytest.importorskip("jaxsim")
    from reward_server.client import RewardClient
    from trainer.launch import Services, wait_for_reward_server

    services = Services()
    try:
        # Unbuffered, as CI runs it: print() would then write text and newline separately.
        proc = services.start("reward_server", [sys.executable, "-m", "reward_server", "serve", "--address",
                                                "127.0.0.1:0", "--sim-time", "400", "--n-samples", "4001",
                                                "--lane-buckets", "16"],
                              {"JAX_PLATFORMS": "cpu", "PYTHONUNBUFFERED": "1"}, tmp_path)
        address = wait_for_reward_server(proc, 600.0, tmp_path / "reward_server.log")
        assert RewardClient(address, timeout=30.0).health() == "SERVING"
    finally:
        services.stop_all(grace_s=20.0)
    assert proc.poll() is not None and not services.procs
    lines = (tmp_path / "reward_server.log").read_text().splitlines()
    announced = [i for i, line in enumerate(lines) if line.startswith("listening on ")]
    warmed = [i for i, line in enumerate(lines) if "warm-up compiled lane buckets" in line]
    # The warm-up line is logged before serving is announced, so it can never split the address line.
    assert len(announced) == 1 and lines[announced[0]] == f"listening on {address}"
    assert len(warmed) == 1 and warmed[0] < announced[0]


def test_address_line_must_be_whole(tmp_path):
    """A line another writer ran into is skipped; the next whole announcement is taken."""
    import subprocess
    import sys

    from trainer.launch import wait_for_reward_server

    script = ("print('listening on 127.0.0.1:330612026-12-14 23:04:40,172 INFO warm-up done'); "
              "print('listening on 127.0.0.1:33061')")
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        assert wait_for_reward_server(proc, 30.0, tmp_path / "log") == "127.0.0.1:33061"
    finally:
        proc.wait(10)
    assert (tmp_path / "log").read_text().count("listening on") == 2
