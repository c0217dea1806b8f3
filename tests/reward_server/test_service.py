"""RewardServicer without a network (grpc_testing): status mapping and dispatch."""

from __future__ import annotations

import threading
import time

import grpc
import grpc_testing
import numpy as np
import pytest

import jaxsim
from reward_server import convert, service
from reward_server.batching import MicroBatcher
from reward_server.proto import reward_pb2 as pb

from ._cases import assert_same_output, grid, take

DESC = pb.DESCRIPTOR.services_by_name["RewardService"]


@pytest.fixture(scope="module")
def servicer(short_cfg, eval_config):
    batcher = MicroBatcher(
        lambda cols: service.evaluate_and_encode(cols, eval_config),
        max_lanes=short_cfg.max_batch_lanes,
        max_wait_s=0.0,
        lane_buckets=short_cfg.lane_buckets,
    )
    s = service.RewardServicer(short_cfg, batcher, eval_config)
    s.ready.set()
    yield s
    batcher.stop(10)


def _call(servicer, method, request, timeout=None):
    server = grpc_testing.server_from_dictionary(
        {DESC: servicer}, grpc_testing.strict_real_time()
    )
    rpc = server.invoke_unary_unary(DESC.methods_by_name[method], (), request, timeout)
    response, _, code, details = rpc.termination()
    return response, code, details


def test_score_dispatches_to_jaxsim(servicer, eval_config):
    cols = take(grid(), [0, 5, 13, 21, 30, 47])
    response, code, _ = _call(
        servicer, "Score", convert.score_request_from_columns(**cols)
    )
    assert code == grpc.StatusCode.OK
    local = jaxsim.evaluate(
        **{k: v for k, v in cols.items() if k != "truncated"},
        truncated=cols["truncated"],
        config=eval_config,
    )
    results = convert.result_columns(response.results)
    wire = {**{k: local[k] for k in local if k not in results}, **results}
    assert_same_output({k: wire[k] for k in local}, local, "grpc_testing")
    assert response.reward_version == service.REWARD_VERSION


def test_malformed_request_is_invalid_argument(servicer):
    req = convert.score_request_from_columns(**take(grid(), [0, 1]))
    req.items[1].process.theta = 1e6
    _, code, details = _call(servicer, "Score", req)
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details.startswith("items[1].process.theta: 1000000.0 s is beyond")


def test_calls_before_warmup_are_unavailable(short_cfg, eval_config):
    batcher = MicroBatcher(lambda cols: {}, max_lanes=16)
    try:
        cold = service.RewardServicer(short_cfg, batcher, eval_config)
        req = convert.score_request_from_columns(**take(grid(), [0]))
        _, code, details = _call(cold, "Score", req)
        assert code == grpc.StatusCode.UNAVAILABLE and "warming up" in details
    finally:
        batcher.stop(5)


def test_simulator_errors_are_internal_with_the_reason(short_cfg, eval_config):
    def broken(cols):
        raise FloatingPointError("overflow in lane 3")

    batcher = MicroBatcher(broken, max_lanes=16)
    try:
        s = service.RewardServicer(short_cfg, batcher, eval_config)
        s.ready.set()
        _, code, details = _call(
            s, "Score", convert.score_request_from_columns(**take(grid(), [0]))
        )
        assert code == grpc.StatusCode.INTERNAL
        assert "FloatingPointError: overflow in lane 3" in details
    finally:
        batcher.stop(5)


def test_deadline_while_queued_is_deadline_exceeded(servicer):
    gate = threading.Event()
    blocker = servicer.batcher.submit_call(lambda: gate.wait(30))
    try:
        req = convert.score_request_from_columns(**take(grid(), [0]))
        _, code, _ = _call(servicer, "Score", req, timeout=0.2)
        # grpc_testing replaces the details of a timed-out call with its own text.
        assert code == grpc.StatusCode.DEADLINE_EXCEEDED
    finally:
        gate.set()
        blocker.result(30)


def test_oversized_trajectory_request_is_refused(servicer):
    cols = take(grid(), list(range(40)))
    req = pb.SimulateRequest(
        items=[
            pb.SimulateItem(process=it.process, gains=it.current)
            for it in convert.score_request_from_columns(**cols).items
        ],
        trajectories=True,
        decimate=1,
    )
    small = type(servicer.cfg)(
        **{
            **{f: getattr(servicer.cfg, f) for f in servicer.cfg.__dataclass_fields__},
            "max_message_bytes": 1 << 20,
        }
    )
    s = service.RewardServicer(small, servicer.batcher, servicer.config)
    s.ready.set()
    _, code, details = _call(s, "Simulate", req)
    assert code == grpc.StatusCode.INVALID_ARGUMENT
    assert details.startswith("decimate: 40 trajectories x 3 signals x 4001 samples")
    assert np.isfinite(float(details.split("(")[1].split()[0]))


def test_coalesced_score_and_simulate_calls_each_get_their_own_rows(servicer, eval_config):
    """Two Score calls and a Simulate call queued together run as one batch; each Score
    reply holds exactly its own rows (encoded once for the batch) and group ids."""
    batcher = servicer.batcher
    gate = threading.Event()
    blocker = batcher.submit_call(lambda: gate.wait(30))
    batcher.take_stats()
    score_rows = {"a": [0, 5, 13], "b": [21, 30]}
    requests = {
        name: convert.score_request_from_columns(
            **take(grid(), idx), group_id=[f"{name}{i}" for i in range(len(idx))]
        )
        for name, idx in score_rows.items()
    }
    sim_items = convert.score_request_from_columns(**take(grid(), [40, 47])).items
    requests["sim"] = pb.SimulateRequest(
        items=[pb.SimulateItem(process=it.process, gains=it.current) for it in sim_items]
    )
    replies = {}

    def call(name):
        method = "Simulate" if name == "sim" else "Score"
        replies[name] = _call(servicer, method, requests[name])

    threads = [threading.Thread(target=call, args=(name,)) for name in requests]
    try:
        for t in threads:
            t.start()
        deadline = time.monotonic() + 20
        while len(batcher._pending) < 3 and time.monotonic() < deadline:
            time.sleep(0.01)
        assert len(batcher._pending) == 3
    finally:
        gate.set()
        blocker.result(30)
    for t in threads:
        t.join(60)
    stats = batcher.take_stats()
    assert (stats.calls, stats.jobs, stats.rows) == (1, 3, 7)
    for name, idx in score_rows.items():
        response, code, _ = replies[name]
        assert code == grpc.StatusCode.OK
        cols = take(grid(), idx)
        local = jaxsim.evaluate(**cols, config=eval_config)
        results = convert.result_columns(response.results)
        wire = {**{k: local[k] for k in local if k not in results}, **results}
        assert_same_output({k: wire[k] for k in local}, local, name)
        assert [r.group_id for r in response.results] == [f"{name}{i}" for i in range(len(idx))]
    response, code, _ = replies["sim"]
    assert code == grpc.StatusCode.OK and len(response.results) == 2


def test_rows_are_encoded_only_for_batches_holding_score_rows(eval_config):
    cols = convert.columns_from_score_request(
        convert.score_request_from_columns(**take(grid(), [0, 1])), convert.Limits()
    )
    assert service.ENCODED_ROWS in service.evaluate_and_encode(cols, eval_config)
    cols["group_id"] = np.full(2, None, dtype=object)  # as Simulate requests submit
    assert service.ENCODED_ROWS not in service.evaluate_and_encode(cols, eval_config)
