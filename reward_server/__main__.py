"""Command line: ``python -m reward_server serve|score`` (also ``pid-reward-server``).

``serve`` runs the gRPC reward service; ``score IN.csv -o OUT.csv`` sends a CSV with the
columns of ``python -m jaxsim evaluate`` to a running server and writes the same
output columns that command writes. ``score`` never imports JAX.
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import sys

from reward_server.config import MiB, ServerConfig

_HELP = {f.name: f.metadata["help"] for f in dataclasses.fields(ServerConfig)}
_DEFAULTS = ServerConfig()


def _h(name: str, extra: str = "") -> str:
    default = getattr(_DEFAULTS, name)
    shown = ",".join(map(str, default)) if isinstance(default, tuple) else default
    return f"{_HELP[name]}{extra} (default: {shown})"


def _buckets(text: str) -> tuple[int, ...]:
    try:
        values = tuple(int(v) for v in text.split(",") if v.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"--lane-buckets must be comma-separated integers, got {text!r}"
        )
    if not values or min(values) < 1:
        raise argparse.ArgumentTypeError(
            f"--lane-buckets must be positive integers, got {text!r}"
        )
    return values


def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "serve",
        help="run the reward service",
        description=(
            "Run the gRPC reward service (pidreward.v1.RewardService, grpc.health.v1, "
            "reflection). Health is NOT_SERVING until every lane bucket is compiled; then "
            "'listening on HOST:PORT' is printed. SIGTERM/SIGINT drains in-flight calls "
            "within --grace seconds and exits 0."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument(
        "--address",
        default="127.0.0.1:50051",
        help="HOST:PORT to listen on; port 0 picks a free port",
    )
    p.add_argument(
        "--max-batch-lanes",
        type=int,
        default=_DEFAULTS.max_batch_lanes,
        help=_HELP["max_batch_lanes"],
    )
    p.add_argument(
        "--max-wait-ms",
        type=float,
        default=_DEFAULTS.max_wait_ms,
        help=_HELP["max_wait_ms"],
    )
    p.add_argument(
        "--no-batching",
        action="store_true",
        help="disable micro-batching: one simulator call per request (for comparisons)",
    )
    p.add_argument(
        "--max-items", type=int, default=_DEFAULTS.max_items, help=_HELP["max_items"]
    )
    p.add_argument(
        "--max-message-mb",
        type=float,
        default=_DEFAULTS.max_message_bytes / MiB,
        help="largest request or response message, MiB",
    )
    p.add_argument(
        "--dtype",
        choices=("float32", "float64"),
        default=_DEFAULTS.dtype,
        help=_HELP["dtype"],
    )
    p.add_argument(
        "--workers", type=int, default=_DEFAULTS.workers, help=_HELP["workers"]
    )
    p.add_argument(
        "--max-concurrent-rpcs",
        type=int,
        default=None,
        help=_HELP["max_concurrent_rpcs"],
    )
    p.add_argument("--tls-cert", default=None, help=_HELP["tls_cert"])
    p.add_argument("--tls-key", default=None, help=_HELP["tls_key"])
    p.add_argument(
        "--token-file",
        default=None,
        help=_HELP["token"]
        + "; the token is read from this file, or from the environment "
        "variable PID_REWARD_TOKEN (kept off the command line, where ps shows it)",
    )
    p.add_argument(
        "--sim-time", type=float, default=_DEFAULTS.sim_time, help=_HELP["sim_time"]
    )
    p.add_argument(
        "--n-samples", type=int, default=_DEFAULTS.n_samples, help=_HELP["n_samples"]
    )
    p.add_argument(
        "--max-theta", type=float, default=_DEFAULTS.max_theta, help=_HELP["max_theta"]
    )
    p.add_argument(
        "--lane-buckets",
        type=_buckets,
        default=",".join(map(str, _DEFAULTS.lane_buckets)),
        help=_HELP["lane_buckets"] + "; comma-separated",
    )
    p.add_argument(
        "--grace", type=float, default=_DEFAULTS.grace_s, help=_HELP["grace_s"]
    )
    p.add_argument(
        "--summary-interval",
        type=float,
        default=_DEFAULTS.summary_interval_s,
        help=_HELP["summary_interval_s"],
    )
    p.add_argument(
        "--log-level",
        default="INFO",
        choices=("DEBUG", "INFO", "WARNING", "ERROR"),
        help="DEBUG logs one line per call",
    )
    p.add_argument(
        "--devices",
        type=int,
        default=None,
        help="XLA host devices to shard each batch over (default: one per CPU core; "
        "an explicit --xla_force_host_platform_device_count in XLA_FLAGS wins)",
    )


def _add_score(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "score",
        help="score a CSV through a running server",
        description=(
            "Score every row of IN.csv on a running reward server. Input and output "
            "columns are those of 'python -m jaxsim evaluate': system,k,t,tau1,tau2,theta,"
            "kp,ki,kd[,prev_iae][,completion][,truncated] in, the echoed inputs and all "
            "metric and reward columns out."
        ),
        formatter_class=argparse.ArgumentDefaultsHelpFormatter,
    )
    p.add_argument("input", metavar="IN.csv", help="input CSV")
    p.add_argument(
        "-o", "--output", metavar="OUT.csv", required=True, help="output CSV"
    )
    p.add_argument(
        "--address",
        default="127.0.0.1:50051",
        help="HOST:PORT of the server; comma-separate several for round-robin",
    )
    p.add_argument(
        "--timeout", type=float, default=600.0, help="deadline per request, s"
    )
    p.add_argument(
        "--chunk",
        type=int,
        default=4096,
        help="rows per request (at most the server's --max-items)",
    )
    p.add_argument(
        "--token-file",
        default=None,
        help="file holding the shared token (or set PID_REWARD_TOKEN)",
    )
    p.add_argument(
        "--tls-ca",
        default=None,
        help="PEM root certificate(s) to verify a TLS server with",
    )
    p.add_argument(
        "--tls-server-name",
        default=None,
        help="host name the TLS certificate is checked against",
    )
    p.add_argument(
        "--expected-reward-version",
        default=None,
        help="refuse a server whose reward version differs",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="python -m reward_server",
        description="gRPC reward service for PID tuning: serve it, or score a CSV through it.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="{serve,score}")
    _add_serve(sub)
    _add_score(sub)
    return parser


def _token(path: str | None) -> str | None:
    if path:
        with open(path, encoding="utf-8") as f:
            token = f.read().strip()
        if not token:
            raise SystemExit(f"--token-file {path}: the file is empty")
        return token
    return os.environ.get("PID_REWARD_TOKEN") or None


def _serve(args: argparse.Namespace) -> int:
    try:
        cfg = ServerConfig(
            max_batch_lanes=args.max_batch_lanes,
            max_wait_ms=args.max_wait_ms,
            batching=not args.no_batching,
            max_items=args.max_items,
            max_message_bytes=int(args.max_message_mb * MiB),
            dtype=args.dtype,
            workers=args.workers,
            max_concurrent_rpcs=args.max_concurrent_rpcs,
            tls_cert=args.tls_cert,
            tls_key=args.tls_key,
            token=_token(args.token_file),
            sim_time=args.sim_time,
            n_samples=args.n_samples,
            max_theta=args.max_theta,
            lane_buckets=args.lane_buckets
            if isinstance(args.lane_buckets, tuple)
            else _buckets(args.lane_buckets),
            grace_s=args.grace,
            summary_interval_s=args.summary_interval,
        )
    except ValueError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    # Our loggers at the requested level; libraries (JAX is chatty at DEBUG) at INFO.
    logging.basicConfig(
        level=logging.INFO,
        stream=sys.stderr,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )
    logging.getLogger("reward_server").setLevel(args.log_level)
    # Process-level JAX settings, before the first JAX computation.
    os.environ.setdefault("XLA_PYTHON_CLIENT_PREALLOCATE", "false")
    from jaxsim.host import use_host_devices

    try:
        use_host_devices(args.devices)
    except ValueError as exc:
        print(f"error: --devices: {exc}", file=sys.stderr)
        return 2
    import jax

    jax.config.update("jax_enable_x64", cfg.dtype == "float64")
    from reward_server.server import serve

    return serve(args.address, cfg)


def _score(args: argparse.Namespace) -> int:
    from reward_server import csvio
    from reward_server.client import RewardClient, RewardRpcError, RewardVersionError

    try:
        raw, columns = csvio.read_input(args.input)
    except (OSError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    addresses = [a.strip() for a in args.address.split(",") if a.strip()]
    client = RewardClient(
        addresses if len(addresses) > 1 else addresses[0],
        timeout=args.timeout,
        token=_token(args.token_file),
        root_certificates=args.tls_ca,
        server_name=args.tls_server_name,
        expected_reward_version=args.expected_reward_version,
    )
    try:
        out = csvio.score_in_chunks(client, columns, args.chunk)
    except (RewardRpcError, RewardVersionError, ValueError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    finally:
        client.close()
    csvio.write_output(args.output, raw, out)
    print(f"scored {len(out['reward'])} rows -> {args.output}", file=sys.stderr)
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    return _serve(args) if args.command == "serve" else _score(args)


if __name__ == "__main__":
    sys.exit(main())
