"""Reward-server throughput and latency: ``python -m benchmark.perf.server``.

Two loads, each against in-process ``jaxsim.evaluate`` and against reward servers with
micro-batching on and off, measured in one run so the ratios are comparable:

* GRPO-shaped: 5 clients (one per GPU rank) each send 16 raw completions per call, in
  lock-step training steps (all 5 fire together; a step ends when the last returns).
* sweep: 1 client sends 4096 (process, gains) items per call.

The servers run in this process on loopback ports (so they share the compiled lane
buckets with the in-process baseline); client threads and servers therefore share the
GIL, which makes the wire numbers slightly pessimistic. The sweep's in-process and
server calls alternate, and the wire overhead is the median ratio of each server call
to the in-process call just before it, which cancels most of this machine's speed
swings. Compile time is reported apart from run time. Speed is printed, never asserted.

Below the table, one line per server says where a GRPO step's time goes, from the
batcher's own counters over the timed steps: evaluate calls per step, rows per call, and
the time inside ``jaxsim.evaluate`` against the mean step (the rest is decoding and
encoding, gRPC and the hand-over between threads); the last line times the Python-side
conversions of one sweep call.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import statistics
import threading
import time

import numpy as np


def _args(argv=None) -> argparse.Namespace:
    p = argparse.ArgumentParser(
        prog="python -m benchmark.perf.server",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--sim-time",
        type=float,
        default=4000.0,
        help="simulation horizon, s (paper: 4000)",
    )
    p.add_argument(
        "--n-samples",
        type=int,
        default=40001,
        help="samples per response (paper: 40001)",
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default="float64",
        help="simulation precision",
    )
    p.add_argument(
        "--clients",
        type=int,
        default=5,
        help="concurrent clients of the GRPO-shaped load",
    )
    p.add_argument(
        "--candidates",
        type=int,
        default=16,
        help="candidates per client call (GRPO-shaped)",
    )
    p.add_argument(
        "--steps",
        type=int,
        default=50,
        help="training steps measured per GRPO-shaped row",
    )
    p.add_argument(
        "--sweep-items", type=int, default=4096, help="items per call of the sweep load"
    )
    p.add_argument(
        "--sweep-calls", type=int, default=5, help="calls measured per sweep row"
    )
    p.add_argument(
        "--max-wait-ms",
        type=float,
        default=5.0,
        help="micro-batching wait of the batching server",
    )
    p.add_argument(
        "--lane-buckets",
        default=None,
        help="compiled batch sizes of the servers and the in-process baseline, "
        "comma-separated (default: the server's, 16,80,256; 80 = one GRPO step of 5 x 16)",
    )
    p.add_argument(
        "--seed", type=int, default=0, help="seed of the random plants and gains"
    )
    return p.parse_args(argv)


def _cases(n: int, rng: np.random.Generator, completions: bool, group: int = 1):
    """Random FOPDT/SOPDT plants over the ranges the GRPO trainer draws from (S3.1:
    FOPDT K 0.2-0.9, T 100-600 s; SOPDT K 0.1-3, slow lag 10-100 s, fast/slow 0.1-1;
    theta 1-200 s), gains scattered around IMC; ``group`` candidates share each plant
    (GRPO: 4 completions per prompt)."""
    import jaxsim

    m = -(-n // group)

    def per_plant(values):
        return np.repeat(values, group)[:n]

    sopdt = per_plant(rng.random(m) < 0.5)
    k = np.where(sopdt, per_plant(rng.uniform(0.1, 3.0, m)), per_plant(rng.uniform(0.2, 0.9, m)))
    t = np.where(sopdt, np.nan, per_plant(rng.uniform(100.0, 600.0, m)))
    slow = per_plant(rng.uniform(10.0, 100.0, m))
    tau1 = np.where(sopdt, slow * per_plant(rng.uniform(0.1, 1.0, m)), np.nan)
    tau2 = np.where(sopdt, slow, np.nan)
    theta = per_plant(rng.uniform(1.0, 200.0, m))
    system = np.where(sopdt, "sopdt", "fopdt").astype(object)
    kp, ki, kd = jaxsim.imc_gains(system, k, t, tau1, tau2, theta, style="balanced")
    scale = np.exp(rng.normal(0.0, 0.6, (3, n)))
    cand = (
        np.asarray(kp) * scale[0],
        np.asarray(ki) * scale[1],
        np.asarray(kd) * scale[2],
    )
    cols = dict(
        system=system,
        k=k,
        t=t,
        tau1=tau1,
        tau2=tau2,
        theta=theta,
        kp=np.asarray(kp),
        ki=np.asarray(ki),
        kd=np.asarray(kd),
    )
    if completions:
        cols["prev_iae"] = rng.uniform(10.0, 200.0, n)
        cols["completion"] = [jaxsim.format_gains(a, b, c) for a, b, c in zip(*cand)]
    else:
        cols["kp"], cols["ki"], cols["kd"] = cand
    return cols


def _slice(cols: dict, lo: int, hi: int) -> dict:
    return {k: (v[lo:hi] if v is not None else None) for k, v in cols.items()}


def _pct(values, q) -> float:
    return float(np.percentile(np.asarray(values) * 1e3, q))


def _grpo(call, cols: dict, clients: int, per: int, steps: int, on_start=None) -> dict:
    """Lock-step steps: every client fires ``per`` candidates; step = slowest client.

    ``on_start`` is called once, after the warm-up step and before the first timed one
    (all clients idle), e.g. to reset a server's batch counters."""
    barrier = threading.Barrier(clients + 1)
    step_lat: list[float] = []
    call_lat: list[list[float]] = [[] for _ in range(clients)]
    errors: list[BaseException] = []

    def client(c: int) -> None:
        for s in range(steps + 1):  # step 0 is a warm-up step, not counted
            lo = ((s * clients + c) * per) % (len(cols["k"]) - per)
            barrier.wait()
            t0 = time.perf_counter()
            try:
                call(_slice(cols, lo, lo + per))
            except BaseException as exc:  # reported by the caller
                errors.append(exc)
            if s:
                call_lat[c].append(time.perf_counter() - t0)
            barrier.wait()

    threads = [threading.Thread(target=client, args=(c,)) for c in range(clients)]
    for th in threads:
        th.start()
    wall = 0.0
    for s in range(steps + 1):
        if s == 1 and on_start is not None:
            on_start()
        barrier.wait()
        t0 = time.perf_counter()
        barrier.wait()
        if s:
            dt = time.perf_counter() - t0
            step_lat.append(dt)
            wall += dt
    for th in threads:
        th.join()
    if errors:
        raise errors[0]
    calls = [x for lat in call_lat for x in lat]
    return {
        "wall_s": wall,
        "cand_per_s": clients * per * steps / wall,
        "p50": _pct(calls, 50),
        "p99": _pct(calls, 99),
        "step_p50": _pct(step_lat, 50),
        "step_p99": _pct(step_lat, 99),
    }


def _sweeps(paths: dict, cols: dict, calls: int) -> dict:
    """The sweep load on each of ``paths`` (name -> call), their calls interleaved, so
    that every path sees the same spells of this machine's varying speed."""
    lat: dict = {name: [] for name in paths}
    for call in paths.values():
        call(cols)  # warm (first call after compile)
    for _ in range(calls):
        for name, call in paths.items():
            t0 = time.perf_counter()
            call(cols)
            lat[name].append(time.perf_counter() - t0)
    n = len(cols["k"])
    first = next(iter(lat.values()))
    return {
        name: {
            "cand_per_s": n / statistics.mean(v),
            "p50": _pct(v, 50),
            "p99": _pct(v, 99),
            # Each call against the first path's call of the same round.
            "paired_ratio": statistics.median(a / b for a, b in zip(v, first)),
        }
        for name, v in lat.items()
    }


def main(argv=None) -> int:
    args = _args(argv)
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from jaxsim.host import use_host_devices

    n_dev = use_host_devices()  # as `python -m reward_server serve` does
    import jax

    jax.config.update("jax_enable_x64", args.dtype == "float64")
    import grpc

    import jaxsim
    from reward_server.client import RewardClient
    from reward_server.config import ServerConfig
    from reward_server.server import create_server
    from reward_server.service import eval_config

    buckets = (ServerConfig().lane_buckets if args.lane_buckets is None
               else tuple(int(b) for b in args.lane_buckets.split(",")))
    base = dict(
        sim_time=args.sim_time,
        n_samples=args.n_samples,
        dtype=args.dtype,
        lane_buckets=buckets,
        # jaxsim runs a call in blocks of the largest bucket, so a call (and a
        # coalesced batch) may be larger than any bucket.
        max_items=max(max(buckets), args.sweep_items),
        max_batch_lanes=max(max(buckets), args.sweep_items),
        max_wait_ms=args.max_wait_ms,
        summary_interval_s=3600.0,
    )
    cfg_on = ServerConfig(**base)
    cfg_off = ServerConfig(**{**base, "batching": False})
    config = eval_config(cfg_on)

    print(
        f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}, {n_dev} host devices), "
        f"cores: {os.cpu_count()}, "
        f"dtype: {args.dtype}, horizon: {args.sim_time:g} s / {args.n_samples} samples"
    )
    print(
        f"jax {jax.__version__}, grpcio {grpc.__version__}, numpy {np.__version__}, "
        f"python {platform.python_version()}; lane buckets {list(buckets)}"
    )

    t0 = time.perf_counter()
    jaxsim.warmup(config)
    print(
        f"compile (jaxsim.warmup, {len(buckets)} buckets): {time.perf_counter() - t0:.1f} s"
    )

    rng = np.random.default_rng(args.seed)
    grpo_cols = _cases(
        args.clients * args.candidates * 8, rng, completions=True, group=4
    )
    sweep_cols = _cases(args.sweep_items, rng, completions=False)

    def inproc(cols):
        return jaxsim.evaluate(**cols, config=config)

    grpo_label = f"GRPO {args.clients}x{args.candidates}"
    sweep_label = f"sweep {args.sweep_items}"
    rows = []
    rows.append(
        (
            grpo_label,
            "in-process, 16 per call (5 threads)",
            _grpo(inproc, grpo_cols, args.clients, args.candidates, args.steps),
        )
    )

    def inproc_step(cols):  # one 80-candidate call per step, the in-process best case
        return jaxsim.evaluate(**cols, config=config)

    rows.append(
        (
            grpo_label,
            "in-process, whole step in one call",
            _grpo(
                inproc_step, grpo_cols, 1, args.clients * args.candidates, args.steps
            ),
        )
    )

    for label, cfg in (
        ("server, batching on", cfg_on),
        ("server, batching off", cfg_off),
    ):
        srv, _ = create_server("127.0.0.1:0", cfg)
        srv.start()
        srv.wait_until_serving(3600)
        clients = [RewardClient(srv.address, timeout=3600) for _ in range(args.clients)]
        local = threading.local()
        pool = iter(clients)
        lock = threading.Lock()

        def wire(cols, _pool=pool, _lock=lock, _local=local):
            if not hasattr(_local, "c"):
                with _lock:
                    _local.c = next(_pool)
            return _local.c.score(**cols)

        grpo = _grpo(wire, grpo_cols, args.clients, args.candidates, args.steps,
                     on_start=srv.batcher.take_stats)
        grpo["batches"] = srv.batcher.take_stats()  # the timed steps' evaluate calls
        rows.append((grpo_label, label, grpo))
        if cfg.batching:
            sweep_client = RewardClient(srv.address, timeout=3600)
            sweep = _sweeps({"in-process": inproc,
                             label: lambda c, _c=sweep_client: _c.score(**c)},
                            sweep_cols, args.sweep_calls)
            rows += [(sweep_label, path, r) for path, r in sweep.items()]
            sweep_client.close()
        for c in clients:
            c.close()
        srv.stop(0).wait(30)

    print()
    print(
        "| load | path | candidates/s | call p50 (ms) | call p99 (ms) | step p99 (ms) |"
    )
    print("| --- | --- | ---: | ---: | ---: | ---: |")
    for load, path, r in rows:
        step = f"{r['step_p99']:.0f}" if "step_p99" in r else "-"
        print(
            f"| {load} | {path} | {r['cand_per_s']:.0f} | {r['p50']:.0f} | {r['p99']:.0f} | {step} |"
        )
    by = {(load, path): r for load, path, r in rows}
    on = by[(grpo_label, "server, batching on")]
    off = by[(grpo_label, "server, batching off")]
    wire_sweep = by[(sweep_label, "server, batching on")]
    overhead = wire_sweep["paired_ratio"] - 1.0
    print()
    print(
        f"micro-batching speed-up (GRPO-shaped, on / off): {on['cand_per_s'] / off['cand_per_s']:.2f}x  (target >= 4x)"
    )
    print(
        f"wire overhead, {args.sweep_items}-item calls (median of {args.sweep_calls} server calls, "
        f"each against the in-process call just before it): {100 * overhead:.1f} %  (target <= 20 %)"
    )
    print(
        f"p99 of one {args.clients * args.candidates}-candidate training step (batching on): "
        f"{on['step_p99']:.0f} ms  (target < 250 ms)"
    )
    for path in ("server, batching on", "server, batching off"):
        print(_step_line(path, by[(grpo_label, path)], args.steps))
    print(_call_cost_line(grpo_cols, config, (args.candidates, args.clients * args.candidates)))
    print()
    print(_conversion_line(sweep_cols, jaxsim.evaluate(**sweep_cols, config=config,
                                                        scored_gains=True), config))
    return 0


def _step_line(path: str, r: dict, steps: int) -> str:
    """Where a GRPO step's time goes on a server: its evaluate calls against the rest."""
    b = r["batches"]
    step_ms = 1e3 * r["wall_s"] / steps
    eval_ms = 1e3 * b.busy_s / steps
    return (
        f"GRPO step, {path}: {b.calls / steps:.2f} evaluate calls per step of "
        f"{b.rows / b.calls:.0f} rows each (lane-bucket fill {b.fill:.2f}), "
        f"{eval_ms:.1f} ms of the {step_ms:.1f} ms mean step in evaluate "
        f"({100 * eval_ms / step_ms:.0f} %); the rest is request/response conversion, "
        f"gRPC and thread hand-offs"
    )


def _best_ms(fn, repeats: int = 5) -> float:
    """Minimum wall time of ``repeats`` calls of ``fn``, in ms."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def _call_cost_line(cols: dict, config, sizes: tuple[int, ...]) -> str:
    """What coalescing can save: one in-process ``evaluate`` of each size, alone (no
    other thread running), as the server calls it."""
    import jaxsim

    parts = []
    for n in sizes:
        rows = _slice(cols, 0, n)
        call = functools.partial(jaxsim.evaluate, **rows, config=config, scored_gains=True)
        call()
        parts.append(f"{n} rows {_best_ms(call, 20):.1f} ms")
    return "one in-process evaluate call alone (best of 20): " + ", ".join(parts)


def _conversion_line(cols: dict, out: dict, config) -> str:
    """Where the wire overhead goes: the Python-side conversions of one sweep call."""
    from reward_server import convert
    from reward_server.proto import reward_pb2 as pb

    limits = convert.Limits(max_items=len(cols["k"]), max_theta=config.max_theta)

    def build_request():
        return convert.score_request_from_columns(**cols)

    def build_response():
        return convert.score_response_from_columns(
            out, decoded["group_id"], reward_version="v",
            sim=pb.SimSettings(), criteria=pb.CriteriaSettings())

    request = build_request()
    decoded = convert.columns_from_score_request(request, limits)
    response = build_response()
    steps = {
        "client builds the request": build_request,
        "server decodes it": lambda: convert.columns_from_score_request(request, limits),
        "server builds the response": build_response,
        "client decodes it": lambda: convert.result_columns(response.results),
    }
    parts = ", ".join(f"{name} {_best_ms(fn):.1f} ms" for name, fn in steps.items())
    return f"conversions of one {len(cols['k'])}-item call (best of 5): {parts}"


if __name__ == "__main__":
    raise SystemExit(main())
