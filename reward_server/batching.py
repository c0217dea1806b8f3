"""Dynamic micro-batching: coalesce concurrent requests into one jitted call.

One worker thread owns the accelerator. Request handlers :meth:`MicroBatcher.submit`
their rows and wait on a future; the worker takes the oldest pending job, keeps
collecting jobs until the batch holds ``max_lanes`` rows or the oldest job has waited
``max_wait_s``, drops jobs whose call was cancelled or whose deadline passed, calls the
evaluate function once on the concatenated columns and hands each job its slice.

Rows never interact (jaxsim vmaps one kernel over them, and pads to its compiled lane
buckets itself), so coalescing and padding do not change any row's result. The batcher
does not import jaxsim: it is given the function to call, which keeps it testable with a
stand-in.
"""

from __future__ import annotations

import collections
import dataclasses
import logging
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import Future
from typing import Any

import numpy as np

log = logging.getLogger(__name__)

Columns = Mapping[str, Any]
EvaluateFn = Callable[[Columns], Mapping[str, Any]]


class JobDropped(Exception):
    """The job was removed before it ran: its call was cancelled or its deadline passed."""

    def __init__(self, reason: str):
        self.reason = reason
        super().__init__(reason)


class _Job:
    __slots__ = ("cancelled", "columns", "deadline", "enqueued", "fn", "future", "n")

    def __init__(
        self, columns: Columns | None, n: int, deadline: float | None, fn=None
    ):
        self.columns = columns
        self.n = n
        self.future: Future = Future()
        self.deadline = deadline  # time.monotonic() value, or None
        self.enqueued = time.monotonic()
        self.cancelled = False
        self.fn = fn  # an exclusive call, run alone instead of a coalesced evaluate

    def drop_reason(self, now: float) -> str | None:
        if self.cancelled:
            return "cancelled"
        if self.deadline is not None and now >= self.deadline:
            return "deadline exceeded"
        return None


class JobHandle:
    """What :meth:`MicroBatcher.submit` returns: wait on it, or cancel it."""

    def __init__(self, job: _Job, batcher: MicroBatcher):
        self._job = job
        self._batcher = batcher

    def result(self, timeout: float | None = None) -> Any:
        """The job's output; raises TimeoutError, JobDropped or the evaluate error."""
        return self._job.future.result(timeout)

    def cancel(self) -> None:
        """Drop the job if it has not started (its result is discarded otherwise)."""
        self._job.cancelled = True
        self._batcher._wake()


@dataclasses.dataclass
class BatchStats:
    """Counters since the last :meth:`MicroBatcher.take_stats` call."""

    calls: int = 0  # evaluate calls
    rows: int = 0  # real rows evaluated
    padded_rows: int = 0  # rows after padding to the lane buckets
    jobs: int = 0  # jobs served
    dropped: int = 0  # jobs dropped (cancelled or past their deadline)
    busy_s: float = 0.0  # time spent inside evaluate

    @property
    def fill(self) -> float:
        """Mean fraction of the padded lanes that held real rows."""
        return self.rows / self.padded_rows if self.padded_rows else float("nan")


def padded_size(n: int, buckets: Sequence[int]) -> int:
    """Lanes a call of ``n`` rows occupies: the next bucket, or whole largest buckets."""
    for b in sorted(buckets):
        if n <= b:
            return b
    big = max(buckets)
    return -(-n // big) * big


def concat_columns(jobs: Sequence[_Job]) -> dict[str, np.ndarray]:
    keys = jobs[0].columns.keys()
    return {
        key: np.concatenate([np.asarray(j.columns[key]) for j in jobs]) for key in keys
    }


def split_output(out: Mapping[str, Any], sizes: Sequence[int]) -> list[dict[str, Any]]:
    """Slice every row-indexed array of ``out`` back into per-job pieces."""
    total = sum(sizes)
    bounds = np.cumsum([0, *sizes])
    parts: list[dict[str, Any]] = [{} for _ in sizes]
    for key, value in out.items():
        arr = np.asarray(value) if not isinstance(value, np.ndarray) else value
        row_indexed = arr.ndim >= 1 and arr.shape[0] == total
        for i, part in enumerate(parts):
            part[key] = arr[bounds[i] : bounds[i + 1]] if row_indexed else value
    return parts


class MicroBatcher:
    """A queue and one worker thread that coalesces jobs into evaluate calls.

    Args:
      evaluate_fn: called with the concatenated columns; returns a dict of arrays whose
        row-indexed entries are split back per job.
      max_lanes: most rows per coalesced call (one larger job still runs, alone).
      max_wait_s: how long the oldest pending job may wait for others to join. A
        batch goes at once when its rows exactly fill a lane bucket larger than the
        oldest job (e.g. five 16-row GRPO slices in the 80 bucket): more rows would
        only spill into the next bucket.
      enabled: False runs every job on its own (batching disabled, for comparisons).
      lane_buckets: the compiled lane sizes (the full-bucket rule above and the
        batch-fill statistic).
    """

    def __init__(
        self,
        evaluate_fn: EvaluateFn,
        *,
        max_lanes: int = 4096,
        max_wait_s: float = 0.005,
        enabled: bool = True,
        lane_buckets: Sequence[int] = (16, 80, 256),
    ):
        if max_lanes < 1:
            raise ValueError(f"max_lanes must be >= 1, got {max_lanes}")
        if max_wait_s < 0:
            raise ValueError(f"max_wait_s must be >= 0, got {max_wait_s}")
        self._fn = evaluate_fn
        self.max_lanes = int(max_lanes)
        self.max_wait_s = float(max_wait_s)
        self.enabled = bool(enabled)
        self.lane_buckets = tuple(lane_buckets)
        self._pending: collections.deque[_Job] = collections.deque()
        self._cond = threading.Condition()
        self._stopping = False
        self._stats = BatchStats()
        self._stats_lock = threading.Lock()
        self._thread = threading.Thread(
            target=self._run, name="reward-batcher", daemon=True
        )
        self._thread.start()

    # ------------------------------------------------------------------ public
    def submit(
        self, columns: Columns, n: int, deadline: float | None = None
    ) -> JobHandle:
        """Queue ``n`` rows; ``deadline`` is a ``time.monotonic()`` value or None."""
        return self._put(_Job(columns, int(n), deadline))

    def submit_call(
        self, fn: Callable[[], Any], deadline: float | None = None
    ) -> JobHandle:
        """Queue a call that runs alone on the worker thread (e.g. trajectories)."""
        return self._put(_Job(None, 0, deadline, fn=fn))

    def take_stats(self) -> BatchStats:
        with self._stats_lock:
            stats, self._stats = self._stats, BatchStats()
        return stats

    def stop(self, timeout: float | None = None) -> None:
        """Finish the pending jobs, then stop the worker."""
        with self._cond:
            self._stopping = True
            self._cond.notify_all()
        self._thread.join(timeout)

    # ------------------------------------------------------------------ worker
    def _put(self, job: _Job) -> JobHandle:
        with self._cond:
            if self._stopping:
                raise RuntimeError("the batcher is stopped")
            self._pending.append(job)
            self._cond.notify_all()
        return JobHandle(job, self)

    def _wake(self) -> None:
        with self._cond:
            self._cond.notify_all()

    def _drop_inactive_locked(self, now: float) -> None:
        keep = collections.deque()
        for job in self._pending:
            reason = job.drop_reason(now)
            if reason is None:
                keep.append(job)
            else:
                self._fail(job, JobDropped(reason))
        self._pending = keep

    def _take_batch(self) -> list[_Job] | None:
        with self._cond:
            while True:
                now = time.monotonic()
                self._drop_inactive_locked(now)
                if not self._pending:
                    if self._stopping:
                        return None
                    self._cond.wait()
                    continue
                head = self._pending[0]
                if head.fn is not None or not self.enabled:
                    return [self._pending.popleft()]
                # The prefix of coalescable jobs that fits in max_lanes (at least one).
                take, lanes = 0, 0
                for job in self._pending:
                    if job.fn is not None or (take and lanes + job.n > self.max_lanes):
                        break
                    take += 1
                    lanes += job.n
                blocked = take < len(self._pending)  # the next job does not fit
                full = lanes > head.n and lanes in self.lane_buckets
                wait = head.enqueued + self.max_wait_s - now
                if blocked or full or lanes >= self.max_lanes or wait <= 0 or self._stopping:
                    return [self._pending.popleft() for _ in range(take)]
                self._cond.wait(wait)

    def _run(self) -> None:
        while True:
            batch = self._take_batch()
            if batch is None:
                return
            now = time.monotonic()
            live = []
            for job in batch:
                reason = job.drop_reason(now)
                if reason is None:
                    live.append(job)
                else:
                    self._fail(job, JobDropped(reason))
            if not live:
                continue
            if live[0].fn is not None:
                self._run_call(live[0])
            else:
                self._run_batch(live)

    def _run_call(self, job: _Job) -> None:
        try:
            result = job.fn()
        except Exception as exc:  # handed to the caller's future
            self._fail(job, exc)
        else:
            self._succeed(job, result)

    def _run_batch(self, jobs: list[_Job]) -> None:
        sizes = [j.n for j in jobs]
        t0 = time.perf_counter()
        try:
            columns = jobs[0].columns if len(jobs) == 1 else concat_columns(jobs)
            out = self._fn(columns)
        except Exception as exc:
            if len(jobs) > 1:
                # Isolate the job that failed: the others must not share its error.
                log.warning(
                    "coalesced call of %d jobs failed (%s); retrying one by one",
                    len(jobs),
                    exc,
                )
                for job in jobs:
                    self._run_batch([job])
                return
            log.exception("evaluate failed for a job of %d rows", sizes[0])
            self._fail(jobs[0], exc)
            return
        busy = time.perf_counter() - t0
        parts = split_output(out, sizes) if len(jobs) > 1 else [dict(out)]
        for job, part in zip(jobs, parts):
            self._succeed(job, part)
        with self._stats_lock:
            s = self._stats
            s.calls += 1
            s.rows += sum(sizes)
            s.padded_rows += padded_size(sum(sizes), self.lane_buckets)
            s.jobs += len(jobs)
            s.busy_s += busy
        log.debug(
            "evaluate: %d jobs, %d rows, %.1f ms", len(jobs), sum(sizes), busy * 1e3
        )

    def _succeed(self, job: _Job, result: Any) -> None:
        if not job.future.done():
            job.future.set_result(result)

    def _fail(self, job: _Job, exc: BaseException) -> None:
        if isinstance(exc, JobDropped):
            with self._stats_lock:
                self._stats.dropped += 1
        if not job.future.done():
            job.future.set_exception(exc)
