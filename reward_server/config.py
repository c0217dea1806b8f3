"""Server configuration: one frozen dataclass, with the help text of every CLI flag.

Plain Python (no JAX import), so that the command line can be parsed and
``jax_enable_x64`` set before JAX is first imported.
"""

from __future__ import annotations

import dataclasses
from typing import Any

MiB = 1 << 20


def _opt(default: Any, help: str, **kw: Any) -> Any:
    return dataclasses.field(default=default, metadata={"help": help, **kw})


@dataclasses.dataclass(frozen=True)
class ServerConfig:
    """Everything ``python -m reward_server serve`` can be told (see ``--help``)."""

    max_batch_lanes: int = _opt(
        4096,
        "most candidates coalesced into one simulator call; a single larger request "
        "still runs, on its own",
    )
    max_wait_ms: float = _opt(
        5.0,
        "how long the oldest queued request waits for others to join its batch (ms); "
        "0 takes only what is already queued",
    )
    batching: bool = _opt(
        True, "coalesce concurrent requests; off runs one simulator call per request"
    )
    max_items: int = _opt(
        4096, "most items one request may hold (INVALID_ARGUMENT above)"
    )
    max_message_bytes: int = _opt(
        64 * MiB, "largest request or response message, bytes (gRPC default is 4 MiB)"
    )
    dtype: str = _opt("float64", "simulation precision: float32 or float64")
    workers: int = _opt(
        64,
        "RPC worker threads (concurrent calls in flight; they mostly wait on the batch)",
    )
    max_concurrent_rpcs: int | None = _opt(
        None,
        "refuse calls beyond this many in flight with RESOURCE_EXHAUSTED (default: no limit)",
    )
    tls_cert: str | None = _opt(
        None, "PEM certificate chain file; with --tls-key serves TLS"
    )
    tls_key: str | None = _opt(None, "PEM private key file for --tls-cert")
    token: str | None = _opt(
        None,
        "shared secret: calls must send metadata 'authorization: Bearer <token>' or get "
        "UNAUTHENTICATED (health and reflection stay open)",
    )
    sim_time: float = _opt(4000.0, "simulation horizon, s (paper: 4000)")
    n_samples: int = _opt(
        40001, "samples per response including both ends (paper: 40001)"
    )
    max_theta: float = _opt(
        200.0,
        "largest dead time a request may carry, s; fixes the compiled delay-buffer size",
    )
    lane_buckets: tuple[int, ...] = _opt(
        (16, 80, 256),
        "compiled batch sizes; every call is padded up to one of them (all are compiled "
        "at start-up, before health turns SERVING); 80 holds one GRPO step of 5 ranks x 16",
    )
    grace_s: float = _opt(
        10.0, "on SIGTERM/SIGINT, how long in-flight calls may take to finish, s"
    )
    summary_interval_s: float = _opt(
        60.0,
        "period of the summary log line (calls, items, p50/p99 latency, batch fill), s",
    )

    def __post_init__(self) -> None:
        checks = (
            ("max_batch_lanes", self.max_batch_lanes >= 1, ">= 1"),
            ("max_wait_ms", self.max_wait_ms >= 0, ">= 0"),
            ("max_items", self.max_items >= 1, ">= 1"),
            ("max_message_bytes", self.max_message_bytes >= 1024, ">= 1024"),
            ("dtype", self.dtype in ("float32", "float64"), "float32 or float64"),
            ("workers", self.workers >= 1, ">= 1"),
            ("sim_time", self.sim_time > 0, "> 0"),
            ("n_samples", self.n_samples >= 2, ">= 2"),
            ("max_theta", self.max_theta >= 0, ">= 0"),
            (
                "lane_buckets",
                len(self.lane_buckets) > 0 and min(self.lane_buckets) >= 1,
                "a non-empty list of positive sizes",
            ),
            ("grace_s", self.grace_s >= 0, ">= 0"),
            ("summary_interval_s", self.summary_interval_s > 0, "> 0"),
        )
        for name, ok, want in checks:
            if not ok:
                raise ValueError(
                    f"ServerConfig.{name} must be {want}, got {getattr(self, name)!r}"
                )
        if (self.tls_cert is None) != (self.tls_key is None):
            raise ValueError("ServerConfig.tls_cert and tls_key must be given together")
        object.__setattr__(
            self, "lane_buckets", tuple(sorted(int(b) for b in self.lane_buckets))
        )

    @property
    def max_wait_s(self) -> float:
        return self.max_wait_ms / 1e3
