"""The gRPC server: create_server() -> (server, port), serve(), health, graceful stop.

Health (``grpc.health.v1``) reports NOT_SERVING until ``jaxsim.warmup`` has compiled
every lane bucket, then SERVING; Score/Simulate calls before that get UNAVAILABLE,
which clients retry. Server reflection lists the service. An optional shared token
is checked by an interceptor; TLS is on when a certificate and key are given.
"""

from __future__ import annotations

import hmac
import logging
import signal
import sys
import threading
import time
from concurrent import futures

import grpc
import numpy as np
from grpc_health.v1 import health, health_pb2, health_pb2_grpc
from grpc_reflection.v1alpha import reflection

from reward_server.config import ServerConfig

log = logging.getLogger("reward_server")

_OPEN_METHOD_PREFIXES = ("/grpc.health.v1.Health/", "/grpc.reflection.")


class _TokenInterceptor(grpc.ServerInterceptor):
    """Refuses calls without ``authorization: Bearer <token>`` (UNAUTHENTICATED)."""

    def __init__(self, token: str):
        self._expected = f"Bearer {token}".encode()

        def deny(request, context):
            context.abort(
                grpc.StatusCode.UNAUTHENTICATED,
                "missing or wrong token: send metadata 'authorization: Bearer <token>'",
            )

        self._deny = grpc.unary_unary_rpc_method_handler(deny)

    def intercept_service(self, continuation, handler_call_details):
        if handler_call_details.method.startswith(_OPEN_METHOD_PREFIXES):
            return continuation(handler_call_details)
        for key, value in handler_call_details.invocation_metadata or ():
            if key == "authorization":
                got = value.encode() if isinstance(value, str) else value
                if hmac.compare_digest(got, self._expected):
                    return continuation(handler_call_details)
        return self._deny


def _read(path: str) -> bytes:
    with open(path, "rb") as f:
        return f.read()


class RewardServer:
    """A started-on-demand reward server; :func:`create_server` builds it.

    Mirrors ``grpc.Server`` (start, stop, wait_for_termination) and adds
    :meth:`wait_until_serving` and the batcher/servicer it owns.
    """

    def __init__(self, address: str, cfg: ServerConfig):
        import jax

        if cfg.dtype == "float64" and not jax.config.jax_enable_x64:
            raise RuntimeError(
                "dtype float64 needs jax_enable_x64: call "
                "jax.config.update('jax_enable_x64', True) at process start-up "
                "(python -m reward_server serve does), or use dtype float32"
            )
        from reward_server import service
        from reward_server.batching import MicroBatcher

        self.cfg = cfg
        self.eval_config = service.eval_config(cfg)
        self.batcher = MicroBatcher(
            lambda cols: service.evaluate_and_encode(cols, self.eval_config),
            max_lanes=cfg.max_batch_lanes,
            max_wait_s=cfg.max_wait_s,
            enabled=cfg.batching,
            lane_buckets=cfg.lane_buckets,
        )
        self.servicer = service.RewardServicer(cfg, self.batcher, self.eval_config)
        self.health = health.HealthServicer(
            experimental_non_blocking=True,
            experimental_thread_pool=futures.ThreadPoolExecutor(max_workers=1),
        )
        options = [
            ("grpc.max_receive_message_length", cfg.max_message_bytes),
            ("grpc.max_send_message_length", cfg.max_message_bytes),
            ("grpc.so_reuseport", 0),
        ]
        self.grpc_server = grpc.server(
            futures.ThreadPoolExecutor(
                max_workers=cfg.workers, thread_name_prefix="reward-rpc"
            ),
            interceptors=[_TokenInterceptor(cfg.token)] if cfg.token else [],
            options=options,
            maximum_concurrent_rpcs=cfg.max_concurrent_rpcs,
        )
        service.pb_grpc.add_RewardServiceServicer_to_server(
            self.servicer, self.grpc_server
        )
        health_pb2_grpc.add_HealthServicer_to_server(self.health, self.grpc_server)
        self._service_names = (service.SERVICE_NAME, health.SERVICE_NAME)
        reflection.enable_server_reflection(
            (*self._service_names, reflection.SERVICE_NAME), self.grpc_server
        )
        for name in ("", service.SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.NOT_SERVING)
        if cfg.tls_cert:
            creds = grpc.ssl_server_credentials(
                [(_read(cfg.tls_key), _read(cfg.tls_cert))]
            )
            self.port = self.grpc_server.add_secure_port(address, creds)
        else:
            self.port = self.grpc_server.add_insecure_port(address)
        if self.port == 0:
            raise RuntimeError(f"could not bind {address!r}")
        self.address = f"{address.rsplit(':', 1)[0]}:{self.port}"
        self.warmup_error: BaseException | None = None
        self._serving = threading.Event()
        self._warm_done = threading.Event()
        self._stopped = threading.Event()
        self._summary_thread = threading.Thread(
            target=self._summaries, name="reward-summary", daemon=True
        )

    # ---------------------------------------------------------------- lifecycle
    def start(self) -> RewardServer:
        """Start listening (NOT_SERVING) and compile the buckets in the background."""
        self.grpc_server.start()
        threading.Thread(target=self._warmup, name="reward-warmup", daemon=True).start()
        self._summary_thread.start()
        return self

    def _warmup(self) -> None:
        import jaxsim
        from reward_server import service

        t0 = time.perf_counter()
        try:
            jaxsim.warmup(self.eval_config)
        except BaseException as exc:  # reported by wait_until_serving / serve
            log.exception("warm-up failed; health stays NOT_SERVING")
            self.warmup_error = exc
            self._warm_done.set()
            return
        if self._stopped.is_set():
            self._warm_done.set()
            return
        # Logged before serving is announced: serve() prints the address line the
        # launcher parses once _serving is set, and nothing may interleave with it.
        log.info(
            "warm-up compiled lane buckets %s in %.1f s (%s, %d samples over %g s)",
            list(self.cfg.lane_buckets),
            time.perf_counter() - t0,
            self.cfg.dtype,
            self.cfg.n_samples,
            self.cfg.sim_time,
        )
        self.servicer.ready.set()
        for name in ("", service.SERVICE_NAME):
            self.health.set(name, health_pb2.HealthCheckResponse.SERVING)
        self._serving.set()
        self._warm_done.set()

    def wait_until_serving(self, timeout: float | None = None) -> bool:
        """Block until health is SERVING; raise if the warm-up failed."""
        self._warm_done.wait(timeout)
        if self.warmup_error is not None:
            raise RuntimeError(
                f"reward server warm-up failed: {self.warmup_error!r}"
            ) from (self.warmup_error)
        return self._serving.is_set()

    def stop(self, grace: float | None = None) -> threading.Event:
        """Refuse new calls, let in-flight calls finish within ``grace`` s, then stop.

        Returns an event that is set once everything has stopped (like grpc.Server.stop).
        """
        grace = self.cfg.grace_s if grace is None else grace
        self._stopped.set()
        self.health.enter_graceful_shutdown()
        done = self.grpc_server.stop(grace)
        finished = threading.Event()

        def _finish() -> None:
            done.wait()
            self.batcher.stop(timeout=grace + 5.0)
            finished.set()

        threading.Thread(target=_finish, name="reward-stop", daemon=True).start()
        return finished

    def wait_for_termination(self, timeout: float | None = None) -> bool:
        return self.grpc_server.wait_for_termination(timeout)

    # ---------------------------------------------------------------- summary
    def _summaries(self) -> None:
        while not self._stopped.wait(self.cfg.summary_interval_s):
            self.log_summary()

    def log_summary(self) -> str:
        """Log (info) and return one summary line since the previous one."""
        calls, items, errors, lat = self.servicer.stats.take()
        b = self.batcher.take_stats()
        if lat:
            p50, p99 = (float(np.percentile(lat, q)) * 1e3 for q in (50, 99))
        else:
            p50 = p99 = float("nan")
        line = (
            f"summary: calls={calls} items={items} errors={errors} "
            f"p50={p50:.1f}ms p99={p99:.1f}ms sim_calls={b.calls} "
            f"rows_per_call={(b.rows / b.calls if b.calls else 0):.1f} "
            f"batch_fill={b.fill:.2f} dropped={b.dropped}"
        )
        log.info(line)
        return line


def create_server(
    address: str, cfg: ServerConfig | None = None
) -> tuple[RewardServer, int]:
    """Build (not start) a reward server bound to ``address``; port 0 picks a free one."""
    server = RewardServer(address, cfg or ServerConfig())
    return server, server.port


def serve(address: str, cfg: ServerConfig) -> int:
    """Run until SIGTERM/SIGINT, then drain in-flight calls; returns the exit code."""
    stop = threading.Event()
    previous = {}
    for sig in (signal.SIGTERM, signal.SIGINT):
        previous[sig] = signal.signal(sig, lambda signum, frame: stop.set())
    try:
        server, _ = create_server(address, cfg)
        server.start()
        while not stop.is_set():
            try:
                if server.wait_until_serving(timeout=0.2):
                    break
            except RuntimeError as exc:
                print(str(exc), file=sys.stderr, flush=True)
                server.stop(0).wait(5)
                return 1
        if not stop.is_set():
            # One write: under PYTHONUNBUFFERED print() writes the text and the newline
            # separately, and a log line on the shared pipe could land in between.
            sys.stdout.write(f"listening on {server.address}\n")
            sys.stdout.flush()
        stop.wait()
        log.info(
            "signal received: draining in-flight calls (grace %.1f s)", cfg.grace_s
        )
        server.stop(cfg.grace_s).wait(cfg.grace_s + 10.0)
        server.log_summary()
        return 0
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
