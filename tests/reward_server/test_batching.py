"""MicroBatcher: coalescing, limits, dropping cancelled/expired work, error isolation.

The batcher is given the function it calls, so these tests use a row-wise NumPy
stand-in that also records every call; the real jaxsim path is covered in
test_server.py.
"""

import threading
import time

import numpy as np
import pytest

from reward_server.batching import JobDropped, MicroBatcher, padded_size, split_output


class RecordingFn:
    """Row-wise function (y = 2x + row-independent constant) that records call sizes."""

    def __init__(
        self, gate: threading.Event | None = None, poison: float | None = None
    ):
        self.sizes: list[int] = []
        self.seen: list[np.ndarray] = []
        self.gate = gate
        self.poison = poison
        self.started = threading.Event()

    def __call__(self, cols):
        self.started.set()
        if self.gate is not None:
            self.gate.wait(10)
        x = np.asarray(cols["x"])
        if self.poison is not None and np.any(x == self.poison):
            raise FloatingPointError("poisoned row")
        self.sizes.append(len(x))
        self.seen.append(x.copy())
        return {
            "y": 2 * x + 1,
            "label": np.asarray(cols["label"]),
            "grid": np.arange(3.0),
        }


def _job(n, start):
    x = np.arange(start, start + n, dtype=np.float64)
    return {"x": x, "label": np.array([f"r{int(v)}" for v in x], dtype=object)}


def test_padded_size():
    buckets = (16, 64, 256)
    assert [padded_size(n, buckets) for n in (1, 16, 17, 64, 65, 256, 257, 600)] == [
        16,
        16,
        64,
        64,
        256,
        256,
        512,
        768,
    ]


def test_split_output_slices_row_arrays_and_passes_the_rest():
    out = {"y": np.arange(5), "grid": np.arange(7), "scalar": 3.0}
    a, b = split_output(out, [2, 3])
    np.testing.assert_array_equal(a["y"], [0, 1])
    np.testing.assert_array_equal(b["y"], [2, 3, 4])
    np.testing.assert_array_equal(b["grid"], np.arange(7))
    assert a["scalar"] == 3.0


def test_concurrent_jobs_are_coalesced_and_each_gets_its_own_rows():
    fn = RecordingFn()
    b = MicroBatcher(fn, max_lanes=1024, max_wait_s=0.2)
    try:
        barrier = threading.Barrier(8)
        results = {}

        def client(i):
            cols = _job(5 + i, 100 * i)
            barrier.wait()
            results[i] = (cols, b.submit(cols, len(cols["x"])).result(10))

        threads = [threading.Thread(target=client, args=(i,)) for i in range(8)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for cols, out in results.values():
            np.testing.assert_array_equal(out["y"], 2 * cols["x"] + 1)
            np.testing.assert_array_equal(out["label"], cols["label"])
            np.testing.assert_array_equal(out["grid"], np.arange(3.0))
        assert sum(fn.sizes) == sum(5 + i for i in range(8))
        assert len(fn.sizes) < 8  # at least two jobs shared a call
        stats = b.take_stats()
        assert (
            stats.jobs == 8
            and stats.rows == sum(fn.sizes)
            and stats.calls == len(fn.sizes)
        )
        assert 0 < stats.fill <= 1
    finally:
        b.stop(5)


def test_a_batch_that_fills_a_bucket_goes_without_waiting():
    fn = RecordingFn()
    b = MicroBatcher(fn, max_lanes=4096, max_wait_s=30.0, lane_buckets=(16, 80, 256))
    try:
        t0 = time.monotonic()
        handles = [b.submit(_job(16, 100 * i), 16) for i in range(5)]  # 5 x 16 = 80
        for h in handles:
            h.result(10)
        assert time.monotonic() - t0 < 10  # not the 30 s wait
        assert fn.sizes == [80]
        # One job alone that equals a bucket still waits for company.
        lone = b.submit(_job(16, 0), 16)
        with pytest.raises(TimeoutError):
            lone.result(0.3)
        assert fn.sizes == [80]
        b.submit(_job(64, 1000), 64)  # 16 + 64 = 80: both go at once
        assert lone.result(10)["y"].shape == (16,) and fn.sizes == [80, 80]
    finally:
        b.stop(5)


def test_max_lanes_bounds_a_coalesced_call():
    gate = threading.Event()
    fn = RecordingFn(gate=gate)
    b = MicroBatcher(fn, max_lanes=10, max_wait_s=0.05)
    try:
        first = b.submit(_job(1, 0), 1)
        assert fn.started.wait(5)  # the worker is busy; the next jobs queue up
        handles = [b.submit(_job(4, 10 * i), 4) for i in range(1, 6)]
        big = b.submit(_job(25, 1000), 25)  # larger than max_lanes: runs alone
        gate.set()
        first.result(5)
        for h in handles:
            h.result(5)
        assert big.result(5)["y"].shape == (25,)
        assert fn.sizes[0] == 1
        assert max(fn.sizes[1:-1]) <= 10 and fn.sizes[-1] == 25
        assert sum(fn.sizes) == 1 + 20 + 25
    finally:
        b.stop(5)


def test_disabled_batching_runs_one_call_per_job():
    gate = threading.Event()
    fn = RecordingFn(gate=gate)
    b = MicroBatcher(fn, max_lanes=1024, max_wait_s=0.05, enabled=False)
    try:
        handles = [b.submit(_job(3, 10 * i), 3) for i in range(4)]
        gate.set()
        for h in handles:
            h.result(5)
        assert fn.sizes == [3, 3, 3, 3]
    finally:
        b.stop(5)


def test_cancelled_and_expired_jobs_are_dropped_before_the_call():
    gate = threading.Event()
    fn = RecordingFn(gate=gate)
    b = MicroBatcher(fn, max_lanes=1024, max_wait_s=0.0)
    try:
        blocker = b.submit(_job(1, 0), 1)
        assert fn.started.wait(5)
        cancelled = b.submit(_job(2, 500), 2)
        expired = b.submit(_job(2, 700), 2, deadline=time.monotonic() + 0.01)
        kept = b.submit(_job(2, 900), 2)
        cancelled.cancel()
        time.sleep(0.05)  # let the deadline pass while the worker is busy
        gate.set()
        blocker.result(5)
        np.testing.assert_array_equal(
            kept.result(5)["y"], 2 * np.array([900.0, 901.0]) + 1
        )
        with pytest.raises(JobDropped, match="cancelled"):
            cancelled.result(5)
        with pytest.raises(JobDropped, match="deadline"):
            expired.result(5)
        seen = np.concatenate(fn.seen)
        assert not np.isin([500, 501, 700, 701], seen).any()
        assert b.take_stats().dropped == 2
    finally:
        b.stop(5)


def test_a_failing_job_does_not_fail_the_jobs_it_was_batched_with():
    gate = threading.Event()
    fn = RecordingFn(gate=gate, poison=666.0)
    b = MicroBatcher(fn, max_lanes=1024, max_wait_s=0.0)
    try:
        blocker = b.submit(_job(1, 0), 1)
        assert fn.started.wait(5)
        good1 = b.submit(_job(3, 100), 3)
        bad = b.submit(_job(3, 665), 3)  # holds 666
        good2 = b.submit(_job(3, 200), 3)
        gate.set()
        blocker.result(5)
        np.testing.assert_array_equal(
            good1.result(5)["y"], 2 * np.arange(100.0, 103.0) + 1
        )
        np.testing.assert_array_equal(
            good2.result(5)["y"], 2 * np.arange(200.0, 203.0) + 1
        )
        with pytest.raises(FloatingPointError, match="poisoned"):
            bad.result(5)
    finally:
        b.stop(5)


def test_exclusive_calls_run_alone_in_order():
    fn = RecordingFn()
    b = MicroBatcher(fn, max_lanes=1024, max_wait_s=0.0)
    try:
        order = []
        h1 = b.submit_call(lambda: order.append("a") or "A")
        h2 = b.submit(_job(2, 0), 2)
        h3 = b.submit_call(lambda: order.append("b") or "B")
        assert h1.result(5) == "A" and h3.result(5) == "B"
        h2.result(5)
        assert order == ["a", "b"]
    finally:
        b.stop(5)


def test_stop_finishes_pending_jobs_then_refuses_new_ones():
    gate = threading.Event()
    fn = RecordingFn(gate=gate)
    b = MicroBatcher(fn, max_lanes=1024, max_wait_s=0.0)
    first = b.submit(_job(1, 0), 1)
    assert fn.started.wait(5)
    pending = b.submit(_job(2, 10), 2)
    stopper = threading.Thread(target=b.stop, args=(5,))
    stopper.start()
    gate.set()
    stopper.join(10)
    assert first.result(1)["y"].shape == (1,)
    assert pending.result(1)["y"].shape == (2,)
    with pytest.raises(RuntimeError, match="stopped"):
        b.submit(_job(1, 0), 1)


@pytest.mark.parametrize("kwargs", [{"max_lanes": 0}, {"max_wait_s": -1.0}])
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        MicroBatcher(lambda c: c, **kwargs)
