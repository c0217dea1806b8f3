"""The server over real loopback sockets: equality with jaxsim, health, reflection,
bad input, deadlines, concurrency, token, TLS, graceful shutdown and the CLI."""

from __future__ import annotations

import math
import os
import pathlib
import random
import shutil
import signal
import subprocess
import sys
import threading
import time

import grpc
import numpy as np
import pytest
from grpc_health.v1 import health_pb2, health_pb2_grpc

import jaxsim
from reward_server import convert, service
from reward_server.client import RewardClient
from reward_server.config import ServerConfig
from reward_server.proto import reward_pb2 as pb
from reward_server.server import create_server

from ._cases import SHORT, assert_same_output, grid, take

REPO = pathlib.Path(__file__).resolve().parents[2]
REASONS = {
    "",
    "parse_error",
    "invalid_sign",
    "divergent",
    "routh_unstable",
    "nonpositive_phase_margin",
}


def local_evaluate(cols: dict, config) -> dict:
    cols = dict(cols)
    truncated = cols.pop("truncated", None)
    return jaxsim.evaluate(**cols, truncated=truncated, config=config)


@pytest.fixture(scope="module")
def pool(eval_config):
    cols = grid()
    return cols, local_evaluate(cols, eval_config)


# ------------------------------------------------------------------ equality


def test_every_reward_branch_over_the_wire_equals_jaxsim_in_process(client, pool):
    cols, local = pool
    reasons = set(local["failure_reason"].tolist())
    assert reasons == REASONS, f"the grid must reach every branch, reached {reasons}"
    safe = local["failure_reason"] == ""
    assert local["success"][safe].any() and not local["success"][safe].all()
    assert (local["r_fmt"] == 0).any() and (
        local["r_fmt"] == 1
    ).any()  # truncated and canonical
    wire = client.score(**cols)
    assert_same_output(wire, local, "grid")


def test_gains_only_calls_equal_jaxsim_without_optional_columns(
    client, eval_config, pool
):
    cols, _ = pool
    gains_only = {
        k: v
        for k, v in cols.items()
        if k not in ("completion", "truncated", "prev_iae")
    }
    local = local_evaluate(gains_only, eval_config)
    wire = client.score(**gains_only)
    assert "completion" not in wire and "prev_iae" not in wire
    assert_same_output(wire, local, "gains only")


def test_r_iae_of_a_gains_candidate_compares_it_with_the_items_current_controller(
    client, eval_config
):
    """S28 over the wire: without prev_iae the server simulates ``current``."""
    fopdt = pb.Process(type=pb.PROCESS_TYPE_FOPDT, k=1.0, t=10.0, theta=2.0)
    sopdt = pb.Process(type=pb.PROCESS_TYPE_SOPDT, k=0.7, tau1=20.0, tau2=5.0, theta=10.0)
    cur_f, cur_s = (0.8, 0.08, 0.5), (0.9, 0.03, 2.0)
    cases = [  # process, current, candidate, prev_iae
        (fopdt, cur_f, (1.2, 0.1, 0.5), None),
        (fopdt, cur_f, (0.5, 0.05, 0.0), None),
        (sopdt, cur_s, (1.5, 0.05, 3.0), None),
        (fopdt, cur_f, cur_f, None),  # the candidate is the controller
        (fopdt, cur_f, (1.2, 0.1, 0.5), 30.0),  # a given prev_iae wins
    ]
    items = []
    for process, cur, cand, prev in cases:
        item = pb.ScoreItem(process=process, current=pb.Gains(kp=cur[0], ki=cur[1], kd=cur[2]),
                            gains=pb.Gains(kp=cand[0], ki=cand[1], kd=cand[2]))
        if prev is not None:
            item.prev_iae = prev
        items.append(item)
    resp = client.score_request(pb.ScoreRequest(items=items))

    def row(process, gains):
        cols = dict(system=["fopdt" if process.type == pb.PROCESS_TYPE_FOPDT else "sopdt"],
                    k=[process.k], t=[process.t or math.nan], tau1=[process.tau1 or math.nan],
                    tau2=[process.tau2 or math.nan], theta=[process.theta])
        return cols, dict(kp=[gains[0]], ki=[gains[1]], kd=[gains[2]])

    for i, (process, cur, cand, prev) in enumerate(cases):
        plant, cand_g = row(process, cand)
        if prev is None:
            prev = jaxsim.evaluate(**plant, **row(process, cur)[1], config=eval_config)["iae"][0]
        local = jaxsim.evaluate(**plant, **cand_g, prev_iae=[prev], config=eval_config)
        r = resp.results[i]
        assert abs(r.components.r_iae - local["r_iae"][0]) <= 1e-12, i
        assert abs(r.reward - local["reward"][0]) <= 1e-12, i
    assert resp.results[3].components.r_iae == 0.0
    assert all(abs(resp.results[i].components.r_iae) > 1e-3 for i in (0, 1, 2, 4))


def test_response_carries_statuses_parsed_gains_version_and_settings(client, pool):
    cols, local = pool
    req = convert.score_request_from_columns(
        **cols, group_id=[f"g{i // 4}" for i in range(len(cols["k"]))]
    )
    resp = client.score_request(req)
    assert resp.reward_version == service.REWARD_VERSION
    assert (resp.sim.sim_time, resp.sim.n_samples, resp.sim.dtype) == (
        400.0,
        4001,
        "float64",
    )
    assert resp.sim.max_theta == 200.0 and resp.criteria.overshoot_pct == 15.0
    for i, r in enumerate(resp.results):
        assert r.group_id == f"g{i // 4}"
        reason = local["failure_reason"][i]
        expected = (
            pb.ITEM_STATUS_UNSAFE
            if reason
            else pb.ITEM_STATUS_SUCCESS
            if local["success"][i]
            else pb.ITEM_STATUS_SAFE
        )
        assert (r.status, r.failure_reason, r.safe) == (expected, reason, not reason)
        if reason:
            assert r.reward == -1.0
        text = cols["completion"][i]
        if text is None:
            want = (cols["kp"][i], cols["ki"][i], cols["kd"][i])
        else:
            p = jaxsim.parse_completion(text, truncated=bool(cols["truncated"][i]))
            want = (p.kp, p.ki, p.kd)
        np.testing.assert_array_equal([r.parsed.kp, r.parsed.ki, r.parsed.kd], want)


def test_paper_default_horizon_equals_jaxsim_in_process():
    cfg = ServerConfig(lane_buckets=(16,), max_items=16, summary_interval_s=3600.0)
    srv, _ = create_server("127.0.0.1:0", cfg)
    srv.start()
    try:
        assert srv.wait_until_serving(900)
        cols = take(grid(), [0, 1, 4, 6, 14, 20, 27, 30, 33, 40, 45, 51])
        local = local_evaluate(cols, service.eval_config(cfg))
        assert local["finite"].any()
        with RewardClient(srv.address, timeout=300) as c:
            assert_same_output(c.score(**cols), local, "paper horizon")
            assert c.server_settings["sim.n_samples"] == 40001
    finally:
        srv.stop(0).wait(10)


def test_simulate_returns_metrics_and_decimated_trajectories(client, eval_config, pool):
    cols, _ = pool
    rows = take(cols, [0, 1, 13, 27, 40])
    gains = {
        k: v
        for k, v in rows.items()
        if k not in ("completion", "truncated", "prev_iae")
    }
    local = local_evaluate(gains, eval_config)
    out = client.simulate(**gains, trajectories=True, decimate=10)
    for key in convert.METRIC_COLUMNS:
        if key in out:
            np.testing.assert_allclose(
                np.asarray(out[key], dtype=float),
                np.asarray(local[key], dtype=float),
                rtol=1e-12,
                atol=1e-12,
                equal_nan=True,
                err_msg=key,
            )
    tr = jaxsim.simulate_trajectories(**gains, config=eval_config.sim, decimate=10)
    np.testing.assert_array_equal(out["time"], np.asarray(tr.time))
    assert out["y"].shape == (5, len(out["time"])) and len(out["time"]) < 4001
    for name in ("y", "u", "e"):
        np.testing.assert_allclose(
            out[name],
            np.asarray(getattr(tr, name)),
            rtol=1e-12,
            atol=1e-12,
            equal_nan=True,
        )
    no_traj = client.simulate(**gains)
    assert "y" not in no_traj and no_traj["iae"].shape == (5,)


# ------------------------------------------------------------------ health, reflection


def _health(address: str, service_name: str = "") -> str:
    with grpc.insecure_channel(address) as ch:
        resp = health_pb2_grpc.HealthStub(ch).Check(
            health_pb2.HealthCheckRequest(service=service_name), timeout=10
        )
    return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)


def test_health_is_serving_and_reflection_lists_the_service(server):
    assert _health(server.address) == "SERVING"
    assert _health(server.address, service.SERVICE_NAME) == "SERVING"
    from grpc_reflection.v1alpha.proto_reflection_descriptor_database import (
        ProtoReflectionDescriptorDatabase,
    )

    with grpc.insecure_channel(server.address) as ch:
        db = ProtoReflectionDescriptorDatabase(ch)
        services = set(db.get_services())
        assert {"pidreward.v1.RewardService", "grpc.health.v1.Health"} <= services
        desc = db.FindFileContainingSymbol("pidreward.v1.RewardService")
        assert desc.name == "reward_server/proto/reward.proto"


def test_health_is_not_serving_until_warmup_returns(short_cfg, monkeypatch):
    gate = threading.Event()
    real_warmup = jaxsim.warmup
    monkeypatch.setattr(
        jaxsim, "warmup", lambda config: (gate.wait(60), real_warmup(config))
    )
    srv, _ = create_server("127.0.0.1:0", short_cfg)
    srv.start()
    try:
        assert _health(srv.address) == "NOT_SERVING"
        assert _health(srv.address, service.SERVICE_NAME) == "NOT_SERVING"
        with RewardClient(srv.address, timeout=10, max_attempts=1) as c:
            with pytest.raises(grpc.RpcError) as info:
                c.score(**take(grid(), [0]))
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
            assert "warming up" in info.value.details()
            gate.set()
            c.wait_until_serving(timeout=600)
            assert c.health() == "SERVING"
            assert c.score(**take(grid(), [0]))["reward"].shape == (1,)
    finally:
        gate.set()
        srv.stop(0).wait(10)


# ------------------------------------------------------------------ bad input, deadlines


def _valid_request(n=3) -> pb.ScoreRequest:
    cols = grid()
    return convert.score_request_from_columns(
        **take(cols, np.arange(n) % len(cols["k"]))
    )


def _edited(i, fn) -> pb.ScoreRequest:
    req = _valid_request()
    fn(req.items[i])
    return req


WIRE_BAD = [
    (lambda: pb.ScoreRequest(), "items: request has no items"),
    (lambda: _valid_request(513), "request has 513 items, more than the limit of 512"),
    (
        lambda: _edited(1, lambda it: setattr(it.process, "k", math.nan)),
        "items[1].process.k: nan must be finite and > 0",
    ),
    (
        lambda: _edited(0, lambda it: setattr(it.process, "k", -1.0)),
        "items[0].process.k: -1.0 must be finite and > 0",
    ),
    (
        lambda: _edited(0, lambda it: setattr(it.process, "t", 0.0)),
        "items[0].process.t: 0.0 must be finite and > 0",
    ),
    (
        lambda: _edited(2, lambda it: setattr(it.process, "theta", -1.0)),
        "items[2].process.theta: -1.0 must be finite and >= 0",
    ),
    (
        lambda: _edited(2, lambda it: setattr(it.process, "theta", 250.0)),
        "items[2].process.theta: 250.0 s is beyond the configured maximum dead time 200.0 s",
    ),
    (
        lambda: _edited(1, lambda it: it.ClearField("candidate")),
        "items[1].candidate: no candidate",
    ),
    (
        lambda: _edited(1, lambda it: setattr(it.process, "type", 0)),
        "items[1].process.type",
    ),
]


@pytest.mark.parametrize("factory, message", WIRE_BAD)
def test_malformed_requests_are_invalid_argument_and_the_server_keeps_serving(
    client, server, factory, message
):
    with pytest.raises(grpc.RpcError) as info:
        client.score_request(factory())
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert message in info.value.details()
    assert _health(server.address) == "SERVING"
    assert client.score(**take(grid(), [0]))["reward"].shape == (1,)


def test_sopdt_tau_and_missing_process_are_refused(client):
    cols = take(grid(), [26, 27])  # SOPDT rows
    req = convert.score_request_from_columns(**cols)
    req.items[1].process.tau2 = -3.0
    with pytest.raises(grpc.RpcError) as info:
        client.score_request(req)
    assert info.value.code() == grpc.StatusCode.INVALID_ARGUMENT
    assert "items[1].process.tau2: -3.0 must be finite and > 0" in info.value.details()


def test_a_deadline_shorter_than_the_work_is_deadline_exceeded_and_dropped(
    client, server
):
    gate = threading.Event()
    blocker = server.batcher.submit_call(lambda: gate.wait(30))
    server.batcher.take_stats()
    try:
        t0 = time.perf_counter()
        with pytest.raises(grpc.RpcError) as info:
            client.score(**take(grid(), [0, 1]), timeout=0.3)
        assert info.value.code() == grpc.StatusCode.DEADLINE_EXCEEDED
        assert time.perf_counter() - t0 < 5
    finally:
        gate.set()
        blocker.result(30)
    deadline = time.monotonic() + 10
    while server.batcher.take_stats().dropped < 1:
        assert time.monotonic() < deadline, "the expired job was not dropped"
        time.sleep(0.05)


# ------------------------------------------------------------------ concurrency


@pytest.mark.timeout(300)
def test_32_threads_x_50_mixed_requests_all_correct_and_in_order(client, pool):
    cols, local = pool
    n = len(cols["k"])
    errors: list[BaseException] = []
    done = [0] * 32

    def worker(seed: int) -> None:
        rng = random.Random(seed)
        try:
            for _ in range(50):
                idx = rng.sample(range(n), rng.randint(1, 8))
                out = client.score(**take(cols, idx))
                want = take(local, idx)
                assert_same_output(out, want, f"thread {seed}")
                done[seed] += 1
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(s,)) for s in range(32)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(280)
    assert not errors, errors[:3]
    assert done == [50] * 32


# ------------------------------------------------------------------ token, TLS, shutdown


def test_token_is_required_except_for_health(short_cfg):
    cfg = ServerConfig(**{**SHORT, "token": "s3cret"})
    srv, _ = create_server("127.0.0.1:0", cfg)
    srv.start()
    try:
        assert srv.wait_until_serving(600)
        rows = take(grid(), [0])
        for token in (None, "wrong"):
            with RewardClient(srv.address, timeout=30, token=token) as c:
                with pytest.raises(grpc.RpcError) as info:
                    c.score(**rows)
                assert info.value.code() == grpc.StatusCode.UNAUTHENTICATED
                assert c.health() == "SERVING"  # health stays open for probes
        with RewardClient(srv.address, timeout=30, token="s3cret") as c:
            assert c.score(**rows)["reward"].shape == (1,)
    finally:
        srv.stop(0).wait(10)


@pytest.mark.skipif(shutil.which("openssl") is None, reason="needs the openssl command")
def test_tls(short_cfg, tmp_path):
    key, cert = tmp_path / "key.pem", tmp_path / "cert.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "1",
            "-keyout",
            str(key),
            "-out",
            str(cert),
            "-subj",
            "/CN=localhost",
            "-addext",
            "subjectAltName=DNS:localhost,IP:127.0.0.1",
        ],
        check=True,
        capture_output=True,
    )
    cfg = ServerConfig(**{**SHORT, "tls_cert": str(cert), "tls_key": str(key)})
    srv, _ = create_server("127.0.0.1:0", cfg)
    srv.start()
    try:
        assert srv.wait_until_serving(600)
        rows = take(grid(), [0, 30])
        with RewardClient(
            srv.address,
            timeout=30,
            root_certificates=str(cert),
            server_name="localhost",
        ) as c:
            assert c.score(**rows)["reward"].shape == (2,)
        with RewardClient(srv.address, timeout=5, max_attempts=1) as plain:
            with pytest.raises(grpc.RpcError) as info:
                plain.score(**rows)
            assert info.value.code() == grpc.StatusCode.UNAVAILABLE
    finally:
        srv.stop(0).wait(10)


def test_shutdown_drains_an_in_flight_call(short_cfg, eval_config):
    srv, _ = create_server("127.0.0.1:0", short_cfg)
    srv.start()
    assert srv.wait_until_serving(600)
    rows = take(grid(), [0, 1, 2])
    gate = threading.Event()
    blocker = srv.batcher.submit_call(lambda: gate.wait(30))
    result: dict = {}
    c = RewardClient(srv.address, timeout=60)

    def call():
        try:
            result["out"] = c.score(**rows)
        except BaseException as exc:
            result["error"] = exc

    t = threading.Thread(target=call)
    t.start()
    deadline = time.monotonic() + 10
    while not any(
        job.fn is None for job in list(srv.batcher._pending)
    ):  # Score is queued
        assert time.monotonic() < deadline
        time.sleep(0.01)
    stopped = srv.stop(grace=20)
    # Stopping closes the port at once: new calls are refused while the old one waits.
    with RewardClient(srv.address, timeout=5, max_attempts=1) as late:
        with pytest.raises(grpc.RpcError) as refused:
            late.score(**rows)
    assert refused.value.code() == grpc.StatusCode.UNAVAILABLE
    assert not stopped.is_set()  # still waiting for the in-flight call
    gate.set()
    t.join(30)
    blocker.result(5)
    assert "error" not in result, result.get("error")
    assert_same_output(result["out"], local_evaluate(rows, eval_config), "drained call")
    assert stopped.wait(30)
    c.close()


def test_summary_line(server, client):
    client.score(**take(grid(), [0, 1]))
    line = server.log_summary()
    assert "calls=" in line and "p99=" in line and "batch_fill=" in line


# ------------------------------------------------------------------ command line


def _env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(REPO) + os.pathsep + env.get("PYTHONPATH", "")
    return env


def test_help_explains_every_flag():
    out = subprocess.run(
        [sys.executable, "-m", "reward_server", "serve", "--help"],
        capture_output=True,
        text=True,
        check=True,
        env=_env(),
    ).stdout
    for flag in (
        "--address",
        "--max-batch-lanes",
        "--max-wait-ms",
        "--max-items",
        "--max-message-mb",
        "--dtype",
        "--workers",
        "--tls-cert",
        "--tls-key",
        "--token-file",
        "--sim-time",
        "--n-samples",
        "--max-theta",
        "--lane-buckets",
        "--no-batching",
        "--grace",
    ):
        assert flag in out
    assert "127.0.0.1:50051" in out


@pytest.mark.timeout(300)
def test_cli_serve_subprocess_scores_and_exits_0_on_sigterm(tmp_path, eval_config):
    log_path = tmp_path / "server.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "reward_server",
            "serve",
            "--address",
            "127.0.0.1:0",
            "--sim-time",
            "40",
            "--n-samples",
            "401",
            "--lane-buckets",
            "16",
            "--max-theta",
            "20",
            "--log-level",
            "DEBUG",
        ],
        stdout=subprocess.PIPE,
        stderr=log,
        text=True,
        env=_env(),
        cwd=tmp_path,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), (
            line,
            log_path.read_text()[-3000:],
        )
        address = line.split()[-1]
        rows = take(grid(), [0, 1, 2, 3])
        with RewardClient(address, timeout=60) as c:
            out = c.score(**rows)
            assert c.server_settings["sim.n_samples"] == 401
        cfg = jaxsim.EvalConfig(
            sim=jaxsim.config.SimConfig(sim_time=40.0, n_samples=401),
            lane_buckets=(16,),
            max_theta=20.0,
            features=False,  # as the server evaluates (reward_server.service.eval_config)
        )
        assert_same_output(out, local_evaluate(rows, cfg), "cli server")
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(60) == 0
        err = log_path.read_text()
        assert "Score items=4" in err and "summary:" in err
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        log.close()


def _write_csv(path, cols, names):
    import csv

    with open(path, "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(names)
        for i in range(len(cols["k"])):
            row = [cols[n][i] for n in names]
            w.writerow(
                [
                    "" if (v is None or (isinstance(v, float) and math.isnan(v))) else v
                    for v in row
                ]
            )


def _read_csv(path):
    import csv

    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.timeout(300)
def test_cli_score_writes_what_jaxsim_evaluate_writes(server, tmp_path):
    cols = take(grid(), [i for i in range(0, 54, 3) if grid()["completion"][i] != ""])
    names = [
        "system",
        "k",
        "t",
        "tau1",
        "tau2",
        "theta",
        "kp",
        "ki",
        "kd",
        "prev_iae",
        "completion",
        "truncated",
    ]
    path_in = tmp_path / "in.csv"
    _write_csv(path_in, cols, names)
    subprocess.run(
        [
            sys.executable,
            "-m",
            "reward_server",
            "score",
            str(path_in),
            "-o",
            str(tmp_path / "wire.csv"),
            "--address",
            server.address,
        ],
        check=True,
        capture_output=True,
        text=True,
        env=_env(),
    )
    subprocess.run(
        [
            sys.executable,
            "-m",
            "jaxsim",
            "evaluate",
            str(path_in),
            "-o",
            str(tmp_path / "local.csv"),
            "--sim-time",
            "400",
            "--n-samples",
            "4001",
            "--no-features",  # the server scores without peak features
            "-q",
        ],
        check=True,
        capture_output=True,
        text=True,
        env=_env(),
    )
    wire, local = _read_csv(tmp_path / "wire.csv"), _read_csv(tmp_path / "local.csv")
    assert list(wire[0]) == list(local[0])
    assert len(wire) == len(local) == len(cols["k"])
    for i, (a, b) in enumerate(zip(wire, local)):
        for key in b:
            if a[key] == b[key]:
                continue
            # Numbers may differ in the last bits between two processes' compilations.
            np.testing.assert_allclose(
                float(a[key]),
                float(b[key]),
                rtol=1e-12,
                atol=1e-12,
                err_msg=f"row {i} column {key}",
            )


def test_cli_score_reports_a_refused_row(server, tmp_path):
    cols = take(grid(), [0, 1])
    cols["theta"] = np.array([1.0, 500.0])
    path_in = tmp_path / "in.csv"
    _write_csv(
        path_in, cols, ["system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd"]
    )
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "reward_server",
            "score",
            str(path_in),
            "-o",
            str(tmp_path / "out.csv"),
            "--address",
            server.address,
        ],
        capture_output=True,
        text=True,
        env=_env(),
    )
    assert proc.returncode == 1
    assert "INVALID_ARGUMENT: items[1].process.theta: 500.0 s is beyond" in proc.stderr
