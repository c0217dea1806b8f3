"""RewardClient and the TRL reward functions, against real loopback servers."""

from __future__ import annotations

import asyncio
import inspect
import pickle
import threading
from concurrent import futures

import grpc
import numpy as np
import pytest

import jaxsim
from reward_server import client as client_mod, convert
from reward_server.client import (
    AsyncRewardClient,
    RewardClient,
    RewardRpcError,
    RewardVersionError,
)
from reward_server.proto import reward_pb2 as pb, reward_pb2_grpc as pb_grpc
from reward_server.trl_reward import (
    AsyncPIDRewardFunction,
    PIDRewardFunction,
    RewardServerError,
    completion_text,
)

from ._cases import assert_same_output, grid, take

# ------------------------------------------------------------------ a scripted server


class ScriptedServicer(pb_grpc.RewardServiceServicer):
    """Answers Score with reward = item index + offset after failing `fail` times."""

    def __init__(
        self,
        fail: list[grpc.StatusCode] = (),
        offset: float = 0.0,
        version: str = "v-test",
    ):
        self.fail = list(fail)
        self.offset = offset
        self.version = version
        self.calls = 0
        self.lock = threading.Lock()

    def Score(self, request, context):
        with self.lock:
            self.calls += 1
            code = self.fail.pop(0) if self.fail else None
        if code is not None:
            context.abort(code, "scripted failure")
        return pb.ScoreResponse(
            results=[
                pb.ScoreResult(reward=i + self.offset)
                for i in range(len(request.items))
            ],
            reward_version=self.version,
        )


@pytest.fixture
def scripted():
    servers = []

    def start(servicer):
        srv = grpc.server(futures.ThreadPoolExecutor(4))
        pb_grpc.add_RewardServiceServicer_to_server(servicer, srv)
        port = srv.add_insecure_port("127.0.0.1:0")
        srv.start()
        servers.append(srv)
        return f"127.0.0.1:{port}"

    yield start
    for srv in servers:
        srv.stop(0)


def _one_item_request() -> pb.ScoreRequest:
    return convert.score_request_from_columns(**take(grid(), [0]))


def test_unavailable_and_resource_exhausted_are_retried(scripted):
    servicer = ScriptedServicer(
        [grpc.StatusCode.UNAVAILABLE, grpc.StatusCode.RESOURCE_EXHAUSTED]
    )
    address = scripted(servicer)
    with RewardClient(
        address, timeout=10, initial_backoff_s=0.01, max_backoff_s=0.05
    ) as c:
        resp = c.score_request(_one_item_request())
    assert servicer.calls == 3 and resp.results[0].reward == 0.0


@pytest.mark.parametrize(
    "code",
    [
        grpc.StatusCode.INVALID_ARGUMENT,
        grpc.StatusCode.INTERNAL,
        grpc.StatusCode.UNAUTHENTICATED,
    ],
)
def test_other_codes_are_not_retried_and_keep_their_code(scripted, code):
    servicer = ScriptedServicer([code, code])
    address = scripted(servicer)
    with RewardClient(address, timeout=10, initial_backoff_s=0.01) as c:
        with pytest.raises(grpc.RpcError) as info:
            c.score_request(_one_item_request())
    assert servicer.calls == 1
    assert isinstance(info.value, RewardRpcError) and info.value.code() == code
    assert address in str(info.value) and "scripted failure" in str(info.value)


def test_retries_give_up_with_a_clear_error(scripted):
    servicer = ScriptedServicer([grpc.StatusCode.UNAVAILABLE] * 10)
    address = scripted(servicer)
    with RewardClient(address, timeout=10, max_attempts=3, initial_backoff_s=0.01) as c:
        with pytest.raises(RewardRpcError, match="after retries.*UNAVAILABLE"):
            c.score_request(_one_item_request())
    assert servicer.calls == 3


def test_several_addresses_are_balanced_round_robin(scripted):
    a, b = ScriptedServicer(offset=0.0), ScriptedServicer(offset=100.0)
    addresses = [scripted(a), scripted(b)]
    target, _ = client_mod.channel_target(addresses)
    assert target.startswith("ipv4:") and target.count(",") == 1
    with RewardClient(addresses, timeout=10, wait_for_ready=True) as c:
        for _ in range(20):
            c.score_request(_one_item_request())
    assert a.calls > 2 and b.calls > 2 and a.calls + b.calls == 20


def test_channel_target_forms():
    assert client_mod.channel_target("h:1") == ("h:1", None)
    assert client_mod.channel_target(["127.0.0.1:1", "127.0.0.2:2"]) == (
        "ipv4:127.0.0.1:1,127.0.0.2:2",
        None,
    )
    target, name = client_mod.channel_target(["localhost:5", "127.0.0.1:6"])
    assert "127.0.0.1:5" in target and name == "localhost"
    with pytest.raises(ValueError, match="HOST:PORT"):
        client_mod.channel_target(["nohost", "127.0.0.1:1"])
    cfg = client_mod.service_config(5, 0.1, 2.0)
    assert (
        '"round_robin"' in cfg
        and '"UNAVAILABLE"' in cfg
        and '"RESOURCE_EXHAUSTED"' in cfg
    )


def test_reward_version_mismatch_is_refused(scripted):
    address = scripted(ScriptedServicer(version="pidtune-reward-v0"))
    with RewardClient(
        address, timeout=10, expected_reward_version="pidtune-reward-v2"
    ) as c:
        with pytest.raises(
            RewardVersionError,
            match="computes reward 'pidtune-reward-v0'.*expects 'pidtune-reward-v2'",
        ):
            c.score_request(_one_item_request())
    with RewardClient(
        address, timeout=10, expected_reward_version="pidtune-reward-v0"
    ) as c:
        assert (
            c.score_request(_one_item_request()).reward_version == "pidtune-reward-v0"
        )


def test_version_check_against_the_real_server(server):
    from reward_server import service

    with RewardClient(
        server.address, timeout=60, expected_reward_version=service.REWARD_VERSION
    ) as c:
        c.score(**take(grid(), [0]))
        assert c.reward_version == service.REWARD_VERSION
    with RewardClient(
        server.address, timeout=60, expected_reward_version="something-else"
    ) as c:
        with pytest.raises(RewardVersionError):
            c.score(**take(grid(), [0]))


def test_score_trajectories_flag_points_to_simulate(client):
    with pytest.raises(ValueError, match="simulate"):
        client.score(**take(grid(), [0]), trajectories=True)


# ------------------------------------------------------------------ pickling, laziness


def test_clients_and_reward_functions_pickle_before_and_after_use(server, client):
    rows = take(grid(), [0, 1])
    fresh = pickle.loads(pickle.dumps(RewardClient(server.address, timeout=60)))
    used = RewardClient(server.address, timeout=60)
    first = used.score(**rows)
    again = pickle.loads(pickle.dumps(used))
    assert again._channel is None  # the channel does not travel; it reopens lazily
    assert_same_output(again.score(**rows), first, "unpickled")
    assert_same_output(fresh.score(**rows), first, "fresh")
    used.close()
    for fn in (
        PIDRewardFunction(server.address),
        AsyncPIDRewardFunction(server.address),
    ):
        clone = pickle.loads(pickle.dumps(fn))
        assert clone.__name__ == fn.__name__ and clone._client is None
    assert PIDRewardFunction(server.address).__name__ == "pid_reward"
    assert inspect.iscoroutinefunction(AsyncPIDRewardFunction.__call__)
    assert not inspect.iscoroutinefunction(PIDRewardFunction.__call__)


# ------------------------------------------------------------------ TRL reward function


def _trl_batch(cols: dict, max_len: int, eos: int):
    """What GRPOTrainer passes: prompts, completions (chat form), ids, dataset columns."""
    n = len(cols["k"])
    texts = [
        c
        if c is not None
        else "P:{}; I:{}; D:{}".format(cols["kp"][i], cols["ki"][i], cols["kd"][i])
        for i, c in enumerate(cols["completion"])
    ]
    completions = [[{"role": "assistant", "content": t}] for t in texts]
    ids = [
        [5] * (max_len if cols["truncated"][i] else 3)
        + ([] if cols["truncated"][i] else [eos])
        for i in range(n)
    ]
    prompts = [[{"role": "user", "content": f"tune plant {i // 4}"}] for i in range(n)]
    dataset = {
        name: list(np.asarray(cols[name]).tolist())
        if name != "system"
        else list(cols[name])
        for name in ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
    }
    dataset["prev_iae"] = [None if np.isnan(v) else float(v) for v in cols["prev_iae"]]
    return texts, dict(
        prompts=prompts, completions=completions, completion_ids=ids, **dataset
    )


def test_trl_reward_function_equals_jaxsim(server, eval_config):
    cols = grid()
    texts, kwargs = _trl_batch(cols, max_len=12, eos=2)
    logged = {}
    f = PIDRewardFunction(
        server.address, timeout=120, max_completion_length=12, eos_token=2
    )
    rewards = f(
        **kwargs,
        trainer_state=object(),
        log_metric=lambda k, v: logged.__setitem__(k, v),
        log_extra=lambda k, v: logged.__setitem__(k, v),
    )
    local = jaxsim.evaluate(
        cols["system"],
        cols["k"],
        cols["t"],
        cols["tau1"],
        cols["tau2"],
        cols["theta"],
        cols["kp"],
        cols["ki"],
        cols["kd"],
        prev_iae=cols["prev_iae"],
        completion=texts,
        truncated=cols["truncated"],
        config=eval_config,
    )
    assert isinstance(rewards, list) and all(isinstance(r, float) for r in rewards)
    np.testing.assert_allclose(rewards, local["reward"], rtol=1e-12, atol=1e-12)
    assert (np.asarray(rewards) == -1).any() and (np.asarray(rewards) > 0.5).any()
    assert 0 < logged["pid_reward/safe"] < 1 and len(logged["failure_reason"]) == len(
        rewards
    )

    async_f = AsyncPIDRewardFunction(
        server.address, timeout=120, max_completion_length=12, eos_token=[2, 0]
    )
    async_rewards = asyncio.run(async_f(**kwargs, trainer_state=None))
    np.testing.assert_allclose(async_rewards, rewards, rtol=0, atol=0)


def test_trl_reward_function_plain_string_completions_and_missing_columns(server):
    cols = take(grid(), [0, 1])
    f = PIDRewardFunction(server.address, timeout=60)
    kwargs = {
        name: list(np.asarray(cols[name]).tolist())
        if name != "system"
        else cols["system"]
        for name in ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
    }
    out = f(prompts=["p", "p"], completions=["Kp=1, Ki=0.1, Kd=0", "nothing"], **kwargs)
    assert out[1] == -1.0 and len(out) == 2
    del kwargs["theta"]
    with pytest.raises(KeyError, match="dataset column 'theta'"):
        f(prompts=["p", "p"], completions=["a", "b"], **kwargs)


def test_transport_failure_raises_never_returns_zero():
    with socket_closed_port() as port:
        f = PIDRewardFunction(
            f"127.0.0.1:{port}", timeout=3, max_attempts=2, initial_backoff_s=0.01
        )
        cols = take(grid(), [0])
        kwargs = {
            name: list(np.asarray(cols[name]).tolist())
            if name != "system"
            else cols["system"]
            for name in ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
        }
        with pytest.raises(
            RewardServerError,
            match=rf"127.0.0.1:{port}.*UNAVAILABLE.*reward server running",
        ):
            f(prompts=["p"], completions=["Kp=1, Ki=0.1, Kd=0"], **kwargs)
        af = AsyncPIDRewardFunction(
            f"127.0.0.1:{port}", timeout=3, max_attempts=2, initial_backoff_s=0.01
        )
        with pytest.raises(RewardServerError, match="UNAVAILABLE"):
            asyncio.run(af(prompts=["p"], completions=["Kp=1, Ki=0.1, Kd=0"], **kwargs))


class socket_closed_port:
    """A loopback port that was free a moment ago (nothing listens on it)."""

    def __enter__(self) -> int:
        import socket

        s = socket.socket()
        s.bind(("127.0.0.1", 0))
        self.port = s.getsockname()[1]
        s.close()
        return self.port

    def __exit__(self, *exc) -> None:
        return None


def test_completion_text_and_truncation_rules():
    assert completion_text("Kp=1") == "Kp=1"
    assert completion_text([{"role": "assistant", "content": "a"}]) == "a"
    assert (
        completion_text(
            [
                {
                    "role": "assistant",
                    "content": [
                        {"type": "text", "text": "x"},
                        {"type": "text", "text": "y"},
                    ],
                }
            ]
        )
        == "xy"
    )
    assert (
        completion_text(
            [
                {"role": "assistant", "content": "first"},
                {"role": "tool", "content": "t"},
                {"role": "assistant", "content": "last"},
            ]
        )
        == "last"
    )
    with pytest.raises(TypeError):
        completion_text(3)
    f = PIDRewardFunction("127.0.0.1:1", max_completion_length=4, eos_token=9)
    flags = f.truncated([[1, 2, 3, 4], [1, 2, 3, 9], [1, 9], [1, 2, 3, 4, 5]], 4)
    assert flags.tolist() == [True, False, False, True]
    assert PIDRewardFunction("127.0.0.1:1", max_completion_length=2).truncated(
        [[1, 2], [1]], 2
    ).tolist() == [True, False]
    assert f.truncated(None, 3).tolist() == [False, False, False]


def test_async_client_scores_like_the_blocking_one(server, client):
    rows = take(grid(), [3, 9, 27])

    async def go():
        c = AsyncRewardClient(server.address, timeout=60)
        try:
            return await asyncio.gather(c.score(**rows), c.score(**rows))
        finally:
            await c.close()

    a, b = asyncio.run(go())
    want = client.score(**rows)
    assert_same_output(a, want, "async")
    assert_same_output(b, want, "async")
