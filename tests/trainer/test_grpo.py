"""GRPO steps of the tiny SFT model against a real reward server on a loopback port.

The server runs in this process (it imports JAX; the trainer code does not) with a
short horizon. A recorder on the server's evaluation entry point captures what the
server received, which must be exactly the completions the trainer generated.
"""

import collections
import math

import pytest

pytestmark = pytest.mark.train
pytest.importorskip("grpc")

PROCESSES = [
    dict(system="fopdt", k=0.5, t=50.0, tau1=math.nan, tau2=math.nan, theta=5.0, kp=3.0, ki=0.02, kd=10.0),
    dict(system="sopdt", k=1.2, t=math.nan, tau1=10.0, tau2=5.0, theta=3.0, kp=1.0, ki=0.05, kd=2.0),
    dict(system="fopdt", k=0.8, t=80.0, tau1=math.nan, tau2=math.nan, theta=10.0, kp=2.0, ki=0.01, kd=5.0),
    dict(system="sopdt", k=0.6, t=math.nan, tau1=20.0, tau2=8.0, theta=6.0, kp=2.5, ki=0.04, kd=12.0),
]


def _prompt_records(n, tag):
    out = []
    for i in range(n):
        p = dict(PROCESSES[i % len(PROCESSES)], prev_iae=60.0 + i, id=f"{tag}{i}")
        p["prompt"] = [
            {"role": "system", "content": "Act as a control-engineering assistant for PID tuning."},
            {"role": "user", "content": f"Current PID gains P:{p['kp']:.6g}; I:{p['ki']:.6g}; D:{p['kd']:.6g}. "
                                        "Return only P:<value>; I:<value>; D:<value>."},
        ]
        out.append(p)
    return out


def _start_server():
    from reward_server.config import ServerConfig
    from reward_server.server import create_server

    cfg = ServerConfig(sim_time=400.0, n_samples=4001, lane_buckets=(16,), max_wait_ms=1.0,
                       summary_interval_s=3600.0, grace_s=0.0)
    server, port = create_server("127.0.0.1:0", cfg)
    server.start()
    assert server.wait_until_serving(timeout=600)
    return server, f"127.0.0.1:{port}"


@pytest.fixture(scope="module")
def reward_server():
    server, address = _start_server()
    yield address
    server.stop(0).wait(10)


@pytest.fixture()
def received(monkeypatch):
    """Every batch the server evaluates: its completions, process gains and rewards."""
    from reward_server import service

    calls = []
    original = service.evaluate_columns

    def recording(columns, config):
        out = original(columns, config)
        calls.append({"completion": list(columns["completion"]), "k": [float(x) for x in columns["k"]],
                      "reward": [float(x) for x in out["reward"]]})
        return out

    monkeypatch.setattr(service, "evaluate_columns", recording)
    return calls


@pytest.fixture()
def pools(tmp_path):
    from trainer.records import write_jsonl

    write_jsonl(tmp_path / "pool.jsonl", _prompt_records(12, "p"))
    write_jsonl(tmp_path / "val.jsonl", _prompt_records(3, "v"))
    return tmp_path


def _cfg(model, pools, address, **kw):
    from trainer.config import GRPORunConfig

    base = dict(model_name_or_path=model, train_file=str(pools / "pool.jsonl"),
                validation_file=str(pools / "val.jsonl"), output_dir=str(pools / "out"), reward_server=[address],
                reward_timeout_s=60.0, reward_retries=2, reward_retry_backoff_s=0.1, max_steps=2,
                per_device_train_batch_size=4, gradient_accumulation_steps=1, max_completion_length=24,
                max_prompt_length=1024, learning_rate=1e-3, warmup_steps=0, validation_steps=2, save_steps=1,
                validation_batch_size=4, bf16=False, use_vllm=False)
    base.update(kw)
    return GRPORunConfig(**base)


def test_two_steps_server_receives_exactly_the_generated_completions(sft_tiny_model_dir, pools, reward_server,
                                                                     received):
    import torch

    from trainer.grpo import run_grpo

    manifest = run_grpo(_cfg(sft_tiny_model_dir, pools, reward_server))
    trainer = manifest.pop("trainer")
    generated = [c for batch in trainer.generated for c in batch]
    sent_for_validation = trainer.validation_callback.completions_sent
    assert len(generated) == 2 * 4 and len(sent_for_validation) == 2 * 3  # validation at steps 0 and 2
    got = [c for call in received for c in call["completion"]]
    assert collections.Counter(got) == collections.Counter(generated + sent_for_validation)
    assert {k for call in received for k in call["k"]} <= {p["k"] for p in PROCESSES}
    # the rewards the trainer logged are the server's
    train_calls = [c for c in received if len(c["completion"]) == 4]
    logged = [h["reward"] for h in trainer.state.log_history if "reward" in h and "step" in h]
    assert len(train_calls) == 2 and len(logged) == 2
    for call, value in zip(train_calls, logged):
        assert sum(call["reward"]) / 4 == pytest.approx(value, abs=1e-6)
    # the update moved the adapter (LoRA B starts at zero)
    lora_b = [p for n, p in trainer.model.named_parameters() if "lora_B" in n]
    assert lora_b and any(torch.count_nonzero(p) > 0 for p in lora_b)
    assert [h["step"] for h in manifest["kl"]["history"]] == [1, 2]
    assert [h["step"] for h in manifest["selection"]["history"]] == [0, 2]
    assert set(manifest["timing_per_step"]) >= {"generation_s", "reward_s", "update_s"}
    assert (pools / "out" / "checkpoint-2" / "kl_control.json").is_file()


def test_outage_stops_with_checkpoint_and_resume_continues(sft_tiny_model_dir, pools, reward_server):
    from transformers import TrainerCallback

    from trainer.grpo import RewardServerUnavailable, run_grpo

    reference = run_grpo(_cfg(sft_tiny_model_dir, pools, reward_server, max_steps=3, validation_steps=100,
                              save_steps=100, output_dir=str(pools / "uninterrupted")))
    reference_ids = [c["ids"] for c in reference.pop("trainer").reward_funcs[0].calls]
    assert len(reference_ids) == 3

    doomed, doomed_address = _start_server()

    class StopServerAfterFirstStep(TrainerCallback):
        def on_step_end(self, args, state, control, **kwargs):
            if state.global_step == 1:
                doomed.stop(0).wait(10)

    cfg = _cfg(sft_tiny_model_dir, pools, doomed_address, max_steps=3, validation_steps=100, save_steps=100)
    with pytest.raises(RewardServerUnavailable, match="resumable checkpoint: .*checkpoint-1"):
        run_grpo(cfg, callbacks=[StopServerAfterFirstStep()])
    ckpt = pools / "out" / "checkpoint-1"
    assert (ckpt / "optimizer.pt").is_file() and (ckpt / "kl_control.json").is_file()

    resumed = run_grpo(_cfg(sft_tiny_model_dir, pools, reward_server, max_steps=3, validation_steps=100,
                            save_steps=100), resume_from_checkpoint=str(ckpt))
    trainer = resumed.pop("trainer")
    assert trainer.state.global_step == 3
    assert len(trainer.step_timer.seconds) == 2  # only steps 2 and 3 ran after the resume
    assert [h["step"] for h in resumed["kl"]["history"]] == [1, 2, 3]  # KL state carried over
    assert [h["step"] for h in resumed["selection"]["history"]] == [0]  # step-0 baseline not re-run
    assert trainer.lr_scheduler.last_epoch == 3
    # the sampler continued where it stopped: steps 2 and 3 drew the prompts of an uninterrupted run
    assert [c["ids"] for c in trainer.reward_funcs[0].calls] == reference_ids[1:]


def test_validate_command_scores_a_model_through_the_server(sft_tiny_model_dir, pools, reward_server, received,
                                                             capsys):
    import json

    from trainer.__main__ import main

    assert main(["validate", "--model", sft_tiny_model_dir, "--validation-file", str(pools / "val.jsonl"),
                 "--reward-server", reward_server, "--max-new-tokens", "24"]) == 0
    out = capsys.readouterr().out
    summary = json.loads(out[out.index("{"):])
    assert summary["n_cases"] == 3 and summary["step"] == 0
    assert len(received) == 1 and len(received[0]["completion"]) == 3  # one batched scoring call
    rewards = received[0]["reward"]
    assert summary["mean_reward"] == pytest.approx(sum(rewards) / 3)
