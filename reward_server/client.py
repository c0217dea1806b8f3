"""Client of the reward service: ``RewardClient`` (blocking) and ``AsyncRewardClient``.

``RewardClient(address_or_list, timeout=...).score(**columns)`` takes and returns the
columns of ``jaxsim.evaluate`` (same signature, same keys), so code can switch between
in-process and remote scoring. Retries with exponential backoff on UNAVAILABLE and
RESOURCE_EXHAUSTED only are done by gRPC itself, from the service config; several
addresses are balanced with gRPC's ``round_robin`` policy.

Never imports JAX: training processes share their GPU with torch and vLLM.
"""

from __future__ import annotations

import ipaddress
import json
import socket
import threading
from collections.abc import Sequence
from typing import Any

import grpc
import numpy as np

from reward_server import convert
from reward_server.proto import reward_pb2 as pb, reward_pb2_grpc as pb_grpc

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["RewardService"].full_name
DEFAULT_MAX_MESSAGE_BYTES = 64 << 20
RETRYABLE_CODES = ("UNAVAILABLE", "RESOURCE_EXHAUSTED")


class RewardRpcError(grpc.RpcError, RuntimeError):
    """A failed call, with the server address in its message; ``code()`` is preserved."""

    def __init__(self, address: str, method: str, cause: grpc.RpcError):
        self._code = cause.code() if hasattr(cause, "code") else grpc.StatusCode.UNKNOWN
        self._details = cause.details() if hasattr(cause, "details") else str(cause)
        self.address = address
        self.method = method
        retried = " (after retries)" if self._code.name in RETRYABLE_CODES else ""
        super().__init__(
            f"reward server {address}: {method} failed{retried}: "
            f"{self._code.name}: {self._details}"
        )

    def code(self) -> grpc.StatusCode:
        return self._code

    def details(self) -> str:
        return self._details


class RewardVersionError(RuntimeError):
    """The server computes a different reward definition than the client expects."""


def _split_host_port(address: str) -> tuple[str, str]:
    host, sep, port = address.rpartition(":")
    if not sep or not port.isdigit():
        raise ValueError(f"address {address!r} must be HOST:PORT")
    return host.strip("[]"), port


def _is_ip(host: str) -> bool:
    try:
        ipaddress.ip_address(host)
    except ValueError:
        return False
    return True


def channel_target(addresses: str | Sequence[str]) -> tuple[str, str | None]:
    """gRPC target for one or several ``HOST:PORT`` addresses, and the TLS host name.

    One address is used as given (the DNS resolver may return several hosts, which
    round_robin then balances). Several are resolved here and joined into an
    ``ipv4:`` (or ``ipv6:``) address list, the target form round_robin spreads over.
    """
    if isinstance(addresses, str):
        addresses = [addresses]
    addresses = list(addresses)
    if not addresses:
        raise ValueError("no reward server address given")
    if len(addresses) == 1:
        return addresses[0], None
    v4, v6 = [], []
    first_host = None
    for addr in addresses:
        host, port = _split_host_port(addr)
        first_host = first_host or host
        ips = (
            [host]
            if _is_ip(host)
            else sorted(
                {
                    info[4][0]
                    for info in socket.getaddrinfo(
                        host, int(port), type=socket.SOCK_STREAM
                    )
                }
            )
        )
        for ip in ips:
            (v6 if ":" in ip else v4).append(
                f"[{ip}]:{port}" if ":" in ip else f"{ip}:{port}"
            )
    if v4:
        return "ipv4:" + ",".join(v4), None if _is_ip(first_host) else first_host
    return "ipv6:" + ",".join(v6), None if _is_ip(first_host) else first_host


def service_config(
    max_attempts: int, initial_backoff_s: float, max_backoff_s: float
) -> str:
    """round_robin plus a retry policy for UNAVAILABLE / RESOURCE_EXHAUSTED only."""
    method: dict[str, Any] = {"name": [{"service": SERVICE_NAME}]}
    if max_attempts > 1:  # gRPC refuses a retry policy with fewer than 2 attempts
        method["retryPolicy"] = {
            "maxAttempts": int(max_attempts),
            "initialBackoff": f"{initial_backoff_s:.3f}s",
            "maxBackoff": f"{max_backoff_s:.3f}s",
            "backoffMultiplier": 2.0,
            "retryableStatusCodes": list(RETRYABLE_CODES),
        }
    return json.dumps(
        {"loadBalancingConfig": [{"round_robin": {}}], "methodConfig": [method]}
    )


class _ClientBase:
    """Channel settings shared by the blocking and the asyncio client (picklable)."""

    def __init__(
        self,
        address: str | Sequence[str],
        timeout: float = 30.0,
        *,
        token: str | None = None,
        tls: bool = False,
        root_certificates: bytes | str | None = None,
        server_name: str | None = None,
        expected_reward_version: str | None = None,
        max_attempts: int = 5,
        initial_backoff_s: float = 0.1,
        max_backoff_s: float = 2.0,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        wait_for_ready: bool = False,
    ):
        if not timeout or timeout <= 0:
            raise ValueError(f"timeout must be > 0 seconds, got {timeout!r}")
        if not 1 <= max_attempts <= 5:
            raise ValueError(
                f"max_attempts must be in 1..5 (gRPC's cap), got {max_attempts!r}"
            )
        self.address = address if isinstance(address, str) else list(address)
        self.timeout = float(timeout)
        self.token = token
        if isinstance(root_certificates, str):
            with open(root_certificates, "rb") as f:
                root_certificates = f.read()
        self.tls = bool(tls or root_certificates is not None)
        self.root_certificates = root_certificates
        self.server_name = server_name
        self.expected_reward_version = expected_reward_version
        self.max_attempts = max_attempts
        self.initial_backoff_s = initial_backoff_s
        self.max_backoff_s = max_backoff_s
        self.max_message_bytes = int(max_message_bytes)
        self.wait_for_ready = wait_for_ready
        self.server_settings: dict[str, Any] | None = None
        self.reward_version: str | None = None
        self._channel = None
        self._stub = None
        self._lock = threading.Lock()

    def __getstate__(self) -> dict[str, Any]:
        state = self.__dict__.copy()
        state.update(_channel=None, _stub=None, _lock=None)
        return state

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)
        self._lock = threading.Lock()

    @property
    def _address_text(self) -> str:
        return self.address if isinstance(self.address, str) else ",".join(self.address)

    def _channel_args(
        self,
    ) -> tuple[str, list[tuple[str, Any]], grpc.ChannelCredentials | None]:
        target, host = channel_target(self.address)
        n = self.max_message_bytes
        options = [
            (
                "grpc.service_config",
                service_config(
                    self.max_attempts, self.initial_backoff_s, self.max_backoff_s
                ),
            ),
            ("grpc.enable_retries", 1),
            ("grpc.max_receive_message_length", n),
            ("grpc.max_send_message_length", n),
            # Requests larger than the retry buffer are not retried; the default is 256 KiB.
            ("grpc.per_rpc_retry_buffer_size", n),
            ("grpc.retry_buffer_size", 4 * n),
        ]
        name = self.server_name or host
        if self.tls and name:
            options.append(("grpc.ssl_target_name_override", name))
        creds = (
            grpc.ssl_channel_credentials(root_certificates=self.root_certificates)
            if self.tls
            else None
        )
        return target, options, creds

    def _metadata(self) -> tuple[tuple[str, str], ...] | None:
        return (("authorization", f"Bearer {self.token}"),) if self.token else None

    def _check(self, response: Any) -> None:
        version = response.reward_version
        if (
            self.expected_reward_version is not None
            and version != self.expected_reward_version
        ):
            raise RewardVersionError(
                f"reward server {self._address_text} computes reward {version!r}, but this "
                f"client expects {self.expected_reward_version!r}; refusing its rewards"
            )
        self.reward_version = version
        self.server_settings = convert.settings_dict(response.sim, response.criteria)

    @staticmethod
    def _score_request(
        system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae, completion, trajectories,
        truncated, group_id,
    ) -> tuple[pb.ScoreRequest, dict[str, np.ndarray]]:
        """The ScoreRequest of ``score``'s columns and the input columns it echoes."""
        if trajectories:
            raise ValueError(
                "score(trajectories=True) is not sent over the wire; "
                "use simulate(..., trajectories=True) for y/u/e"
            )
        request = convert.score_request_from_columns(
            system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae, completion,
            truncated=truncated, group_id=group_id,
        )
        inputs = convert.echo_inputs(
            system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae, completion, truncated
        )
        return request, inputs

    @staticmethod
    def _score_output(
        response: pb.ScoreResponse, inputs: dict[str, Any]
    ) -> dict[str, np.ndarray]:
        results = convert.result_columns(response.results)
        return {**inputs, **results}

    @staticmethod
    def _simulate_request(
        system, k, t, tau1, tau2, theta, kp, ki, kd, trajectories, decimate
    ):
        req = convert.score_request_from_columns(
            system, k, t, tau1, tau2, theta, kp, ki, kd
        )
        return pb.SimulateRequest(
            items=[
                pb.SimulateItem(process=it.process, gains=it.gains) for it in req.items
            ],
            trajectories=bool(trajectories),
            decimate=int(decimate),
        )

    @staticmethod
    def _simulate_output(
        response: pb.SimulateResponse, trajectories: bool
    ) -> dict[str, np.ndarray]:
        out = convert.result_columns(response.results)
        if trajectories:
            out["time"] = np.asarray(response.time)
            for name in ("y", "u", "e"):
                out[name] = np.asarray(
                    [list(getattr(r.trajectory, name)) for r in response.results],
                    dtype=np.float64,
                )
        return out


class RewardClient(_ClientBase):
    """Blocking client. Thread-safe; the channel opens lazily on the first call.

    Args:
      address: ``HOST:PORT`` or a list of them (balanced round-robin).
      timeout: default per-call deadline, s.
      token: shared secret sent as ``authorization: Bearer <token>``.
      tls / root_certificates / server_name: TLS (PEM bytes or a file path; system roots
        when only ``tls=True``), and the host name to verify the certificate against.
      expected_reward_version: refuse a server whose reward version differs.
      max_attempts, initial_backoff_s, max_backoff_s: gRPC retry policy (UNAVAILABLE and
        RESOURCE_EXHAUSTED only).
      max_message_bytes: largest message either way.
      wait_for_ready: queue calls while the server is unreachable instead of failing.
    """

    def _stub_(self) -> pb_grpc.RewardServiceStub:
        with self._lock:
            if self._stub is None:
                target, options, creds = self._channel_args()
                self._channel = (
                    grpc.secure_channel(target, creds, options=options)
                    if creds is not None
                    else grpc.insecure_channel(target, options=options)
                )
                self._stub = pb_grpc.RewardServiceStub(self._channel)
            return self._stub

    def _call(self, method: str, request: Any, timeout: float | None) -> Any:
        fn = getattr(self._stub_(), method)
        try:
            response = fn(
                request,
                timeout=self.timeout if timeout is None else timeout,
                metadata=self._metadata(),
                wait_for_ready=self.wait_for_ready,
            )
        except grpc.RpcError as exc:
            raise RewardRpcError(self._address_text, method, exc) from exc
        self._check(response)
        return response

    def score_request(
        self, request: pb.ScoreRequest, timeout: float | None = None
    ) -> pb.ScoreResponse:
        """Send a ready-made ScoreRequest; returns the raw ScoreResponse."""
        return self._call("Score", request, timeout)

    def score(
        self,
        system,
        k,
        t,
        tau1,
        tau2,
        theta,
        kp,
        ki,
        kd,
        prev_iae=None,
        completion=None,
        trajectories: bool = False,
        *,
        truncated=None,
        group_id: Sequence[str] | None = None,
        timeout: float | None = None,
    ) -> dict[str, np.ndarray]:
        """``jaxsim.evaluate`` over the wire: same arguments, same output keys.

        Raises:
          grpc.RpcError: (a :class:`RewardRpcError`) the call failed; ``code()`` is the
            server's status, e.g. INVALID_ARGUMENT with the item and field in the message.
          RewardVersionError: the server's reward version is not the expected one.
          ValueError: ``trajectories=True`` (use :meth:`simulate`) or ragged columns.
        """
        request, inputs = self._score_request(
            system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae, completion, trajectories,
            truncated, group_id,
        )
        return self._score_output(self.score_request(request, timeout), inputs)

    def simulate(
        self,
        system,
        k,
        t,
        tau1,
        tau2,
        theta,
        kp,
        ki,
        kd,
        *,
        trajectories: bool = False,
        decimate: int = 1,
        timeout: float | None = None,
    ) -> dict[str, np.ndarray]:
        """Metrics (and, with ``trajectories``, ``time`` [M], ``y``/``u``/``e`` [rows, M])."""
        request = self._simulate_request(
            system, k, t, tau1, tau2, theta, kp, ki, kd, trajectories, decimate
        )
        response = self._call("Simulate", request, timeout)
        return self._simulate_output(response, trajectories)

    def health(self, service: str = "", timeout: float | None = None) -> str:
        """The server's health status name (``SERVING``, ``NOT_SERVING``, ...)."""
        from grpc_health.v1 import health_pb2, health_pb2_grpc

        self._stub_()
        stub = health_pb2_grpc.HealthStub(self._channel)
        try:
            resp = stub.Check(
                health_pb2.HealthCheckRequest(service=service),
                timeout=self.timeout if timeout is None else timeout,
            )
        except grpc.RpcError as exc:
            raise RewardRpcError(self._address_text, "Health.Check", exc) from exc
        return health_pb2.HealthCheckResponse.ServingStatus.Name(resp.status)

    def wait_until_serving(self, timeout: float = 600.0, poll_s: float = 0.2) -> None:
        """Poll health until SERVING; raises TimeoutError with the last status."""
        import time

        end = time.monotonic() + timeout
        last = "no answer"
        while time.monotonic() < end:
            try:
                last = self.health(timeout=min(5.0, max(0.1, end - time.monotonic())))
                if last == "SERVING":
                    return
            except RewardRpcError as exc:
                last = exc.code().name
            time.sleep(poll_s)
        raise TimeoutError(
            f"reward server {self._address_text} not SERVING after {timeout} s ({last})"
        )

    def close(self) -> None:
        with self._lock:
            if self._channel is not None:
                self._channel.close()
            self._channel = self._stub = None

    def __enter__(self) -> RewardClient:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


class AsyncRewardClient(_ClientBase):
    """asyncio client (``grpc.aio``), same options as :class:`RewardClient`.

    The channel is bound to the event loop it was opened in; it is reopened if a
    later call runs in another loop.
    """

    _loop = None

    def __getstate__(self) -> dict[str, Any]:
        state = super().__getstate__()
        state["_loop"] = None
        return state

    def _stub_(self) -> pb_grpc.RewardServiceStub:
        import asyncio

        loop = asyncio.get_running_loop()
        with self._lock:
            if self._stub is None or self._loop is not loop:
                target, options, creds = self._channel_args()
                self._channel = (
                    grpc.aio.secure_channel(target, creds, options=options)
                    if creds is not None
                    else grpc.aio.insecure_channel(target, options=options)
                )
                self._stub = pb_grpc.RewardServiceStub(self._channel)
                self._loop = loop
            return self._stub

    async def _call(self, method: str, request: Any, timeout: float | None) -> Any:
        fn = getattr(self._stub_(), method)
        try:
            response = await fn(
                request,
                timeout=self.timeout if timeout is None else timeout,
                metadata=self._metadata(),
                wait_for_ready=self.wait_for_ready,
            )
        except grpc.RpcError as exc:
            raise RewardRpcError(self._address_text, method, exc) from exc
        self._check(response)
        return response

    async def score_request(
        self, request: pb.ScoreRequest, timeout: float | None = None
    ) -> pb.ScoreResponse:
        return await self._call("Score", request, timeout)

    async def score(
        self,
        system,
        k,
        t,
        tau1,
        tau2,
        theta,
        kp,
        ki,
        kd,
        prev_iae=None,
        completion=None,
        trajectories: bool = False,
        *,
        truncated=None,
        group_id=None,
        timeout=None,
    ) -> dict[str, np.ndarray]:
        """Awaitable :meth:`RewardClient.score`."""
        request, inputs = self._score_request(
            system, k, t, tau1, tau2, theta, kp, ki, kd, prev_iae, completion, trajectories,
            truncated, group_id,
        )
        return self._score_output(await self.score_request(request, timeout), inputs)

    async def simulate(
        self,
        system,
        k,
        t,
        tau1,
        tau2,
        theta,
        kp,
        ki,
        kd,
        *,
        trajectories: bool = False,
        decimate: int = 1,
        timeout: float | None = None,
    ) -> dict[str, np.ndarray]:
        request = self._simulate_request(
            system, k, t, tau1, tau2, theta, kp, ki, kd, trajectories, decimate
        )
        response = await self._call("Simulate", request, timeout)
        return self._simulate_output(response, trajectories)

    async def close(self) -> None:
        channel, self._channel, self._stub = self._channel, None, None
        if channel is not None:
            await channel.close()
