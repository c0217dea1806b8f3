"""RewardServicer: decode -> jaxsim (through the micro-batcher) -> encode. No maths here.

The reward is defined in jaxsim only; this module turns requests into
``jaxsim.evaluate`` calls (``convert`` does the decoding and validation, ``batching``
the coalescing) and reports the settings used, so clients can check them.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import threading
import time
from typing import Any

import grpc
import numpy as np

import jaxsim
from jaxsim.config import Criteria, SimConfig
from reward_server import convert
from reward_server.batching import JobDropped, MicroBatcher
from reward_server.config import ServerConfig
from reward_server.proto import reward_pb2 as pb, reward_pb2_grpc as pb_grpc

log = logging.getLogger(__name__)

SERVICE_NAME = pb.DESCRIPTOR.services_by_name["RewardService"].full_name
REWARD_VERSION = jaxsim.REWARD_VERSION


def eval_config(cfg: ServerConfig) -> jaxsim.EvalConfig:
    """The jaxsim configuration a server with ``cfg`` evaluates with."""
    return jaxsim.EvalConfig(
        sim=SimConfig(sim_time=cfg.sim_time, n_samples=cfg.n_samples),
        criteria=Criteria(),
        dtype=cfg.dtype,
        lane_buckets=cfg.lane_buckets,
        max_theta=cfg.max_theta,
        # The reward needs no peak features; skipping them keeps every call on the
        # scoring path (no trajectories). attenuation_ratio and oscillation_period
        # are therefore NaN over the wire; Simulate can return the trajectories.
        features=False,
    )


def settings_messages(
    config: jaxsim.EvalConfig,
) -> tuple[pb.SimSettings, pb.CriteriaSettings]:
    sim, crit = config.sim, config.criteria
    return (
        pb.SimSettings(
            sim_time=sim.sim_time,
            n_samples=sim.n_samples,
            setpoint=sim.setpoint,
            y_bound=sim.y_bound,
            dtype=config.dtype,
            max_theta=float(config.max_theta)
            if config.max_theta is not None
            else math.nan,
            features=config.features,
            sample_interval=config.sample_interval or 0.0,
            n_grid=config.n_grid,
            n_bisect=config.n_bisect,
        ),
        pb.CriteriaSettings(
            **{
                f.name: getattr(crit, f.name)
                for f in pb.CriteriaSettings.DESCRIPTOR.fields
            }
        ),
    )


def evaluate_columns(
    columns: dict[str, Any], config: jaxsim.EvalConfig
) -> dict[str, Any]:
    """One ``jaxsim.evaluate`` call on decoded columns.

    Each item's ``current`` gains go along, so that jaxsim scores R_iae of either kind
    of candidate against that controller when prev_iae is unset (S28).
    """
    completion = columns["completion"]
    has_completion = any(c is not None for c in completion)
    return jaxsim.evaluate(
        columns["system"],
        columns["k"],
        columns["t"],
        columns["tau1"],
        columns["tau2"],
        columns["theta"],
        columns["kp"],
        columns["ki"],
        columns["kd"],
        prev_iae=columns["prev_iae"],
        completion=completion if has_completion else None,
        truncated=columns["truncated"] if has_completion else None,
        config=config,
        scored_gains=True,  # the replies carry them; parsing once is enough
        current=(columns["current_kp"], columns["current_ki"], columns["current_kd"]),
    )


#: The batch output's column of encoded ScoreResult rows (see :func:`evaluate_and_encode`).
ENCODED_ROWS = "encoded_score_results"


def evaluate_and_encode(
    columns: dict[str, Any], config: jaxsim.EvalConfig
) -> dict[str, Any]:
    """The micro-batcher's evaluate function: one ``jaxsim.evaluate`` call on the
    coalesced columns, plus every row's ScoreResult encoded once for the whole batch
    (``ENCODED_ROWS``). The batcher slices it per request like any other column, so a
    Score request's response is only its rows joined. Encoding five 16-row responses
    one by one took 3.7x as long as one 80-row encoding (0.65 against 0.17 ms), and
    that time sits between a training step's simulation and its replies."""
    out = dict(evaluate_columns(columns, config))
    group_id = columns["group_id"]  # None on the rows of Simulate requests
    if any(g is not None for g in group_id):
        out[ENCODED_ROWS] = convert.score_result_rows(
            out, ["" if g is None else g for g in group_id]
        )
    return out


@dataclasses.dataclass
class CallStats:
    """Per-call counters for the periodic summary (thread-safe)."""

    _lock: threading.Lock = dataclasses.field(default_factory=threading.Lock)
    calls: int = 0
    items: int = 0
    errors: int = 0
    latencies_s: list = dataclasses.field(default_factory=list)

    def record(self, items: int, latency_s: float, ok: bool) -> None:
        with self._lock:
            self.calls += 1
            self.items += items
            self.errors += 0 if ok else 1
            self.latencies_s.append(latency_s)

    def take(self) -> tuple[int, int, int, list]:
        with self._lock:
            out = (self.calls, self.items, self.errors, self.latencies_s)
            self.calls = self.items = self.errors = 0
            self.latencies_s = []
        return out


class RewardServicer(pb_grpc.RewardServiceServicer):
    """Dispatches Score and Simulate; the work is in convert, batching and jaxsim."""

    def __init__(
        self, cfg: ServerConfig, batcher: MicroBatcher, config: jaxsim.EvalConfig
    ):
        self.cfg = cfg
        self.batcher = batcher
        self.config = config
        self.limits = convert.Limits(max_items=cfg.max_items, max_theta=cfg.max_theta)
        self.sim_settings, self.criteria_settings = settings_messages(config)
        self.ready = threading.Event()
        self.stats = CallStats()

    # ---------------------------------------------------------------- helpers
    def _check_ready(self, context: grpc.ServicerContext) -> None:
        if not self.ready.is_set():
            context.abort(
                grpc.StatusCode.UNAVAILABLE, "warming up: compiling the lane buckets"
            )

    @staticmethod
    def _deadline(context: grpc.ServicerContext) -> float | None:
        remaining = context.time_remaining()
        return None if remaining is None else time.monotonic() + remaining

    def _wait(self, handle, context: grpc.ServicerContext, what: str) -> Any:
        context.add_callback(handle.cancel)  # a cancelled call's work is dropped
        remaining = context.time_remaining()
        try:
            return handle.result(timeout=remaining)
        except TimeoutError:
            handle.cancel()
            context.abort(
                grpc.StatusCode.DEADLINE_EXCEEDED, f"{what}: deadline exceeded"
            )
        except JobDropped as exc:
            code = (
                grpc.StatusCode.CANCELLED
                if exc.reason == "cancelled"
                else grpc.StatusCode.DEADLINE_EXCEEDED
            )
            context.abort(code, f"{what}: {exc.reason} before the simulation ran")
        except Exception as exc:  # an error inside jaxsim: report, do not hide
            log.exception("%s failed", what)
            context.abort(
                grpc.StatusCode.INTERNAL, f"{what}: {type(exc).__name__}: {exc}"
            )

    def _decode(self, fn, request, context: grpc.ServicerContext) -> dict[str, Any]:
        try:
            return fn(request, self.limits)
        except convert.RequestError as exc:
            context.abort(grpc.StatusCode.INVALID_ARGUMENT, str(exc))

    def _finish(self, method: str, n: int, t0: float, context, ok: bool) -> None:
        dt = time.perf_counter() - t0
        self.stats.record(n, dt, ok)
        if log.isEnabledFor(logging.DEBUG):
            log.debug(
                "%s items=%d ok=%s %.1f ms peer=%s",
                method,
                n,
                ok,
                dt * 1e3,
                context.peer(),
            )

    # ---------------------------------------------------------------- RPCs
    def Score(
        self, request: pb.ScoreRequest, context: grpc.ServicerContext
    ) -> pb.ScoreResponse:
        t0 = time.perf_counter()
        ok = False
        try:
            self._check_ready(context)
            cols = self._decode(convert.columns_from_score_request, request, context)
            n = len(cols["group_id"])
            handle = self.batcher.submit(cols, n, self._deadline(context))
            out = self._wait(handle, context, "Score")
            resp = convert.score_response_from_rows(
                out[ENCODED_ROWS],
                reward_version=REWARD_VERSION,
                sim=self.sim_settings,
                criteria=self.criteria_settings,
            )
            ok = True
            return resp
        finally:
            self._finish("Score", len(request.items), t0, context, ok)

    def Simulate(
        self, request: pb.SimulateRequest, context: grpc.ServicerContext
    ) -> pb.SimulateResponse:
        t0 = time.perf_counter()
        ok = False
        try:
            self._check_ready(context)
            cols = self._decode(convert.columns_from_simulate_request, request, context)
            n = len(cols["k"])
            decimate = int(request.decimate) or 1
            if request.trajectories:
                self._check_trajectory_size(n, decimate, context)
            cols.update(
                prev_iae=np.full(n, np.nan),
                current_kp=cols["kp"],  # a Simulate row is its own controller
                current_ki=cols["ki"],
                current_kd=cols["kd"],
                completion=np.full(n, None, dtype=object),
                truncated=np.zeros(n, dtype=bool),
                group_id=np.full(n, None, dtype=object),  # not a Score row
            )
            deadline = self._deadline(context)
            handle = self.batcher.submit(cols, n, deadline)
            traj_handle = None
            if request.trajectories:
                traj_handle = self.batcher.submit_call(
                    lambda: self._trajectories(cols, decimate), deadline
                )
            out = self._wait(handle, context, "Simulate")
            time_grid, traj = None, None
            if traj_handle is not None:
                time_grid, traj = self._wait(
                    traj_handle, context, "Simulate trajectories"
                )
            resp = convert.simulate_response_from_columns(
                out,
                time=time_grid,
                trajectories=traj,
                reward_version=REWARD_VERSION,
                sim=self.sim_settings,
                criteria=self.criteria_settings,
            )
            ok = True
            return resp
        finally:
            self._finish("Simulate", len(request.items), t0, context, ok)

    def _check_trajectory_size(self, n: int, decimate: int, context) -> None:
        m = -(-self.config.sim.n_samples // decimate)
        size = n * 3 * m * 8
        if size > 0.9 * self.cfg.max_message_bytes:
            context.abort(
                grpc.StatusCode.INVALID_ARGUMENT,
                f"decimate: {n} trajectories x 3 signals x {m} samples ({size / 2**20:.1f} MiB) "
                f"exceed the message limit of {self.cfg.max_message_bytes / 2**20:.1f} MiB "
                "(server flag --max-message-mb); raise decimate or send fewer items",
            )

    def _trajectories(self, cols: dict[str, Any], decimate: int):
        """y/u/e of every row (jaxsim pads to the lane buckets itself)."""
        keys = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
        tr = jaxsim.simulate_trajectories(
            *(cols[key] for key in keys), config=self.config, decimate=decimate
        )
        return np.asarray(tr.time), {
            name: np.asarray(getattr(tr, name)) for name in ("y", "u", "e")
        }
