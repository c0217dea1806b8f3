"""``python -m benchmark.perf.server`` end to end, on a short horizon.

The script starts real reward servers on loopback ports (batching on and off) and drives
them with the GRPO-shaped and sweep loads; this checks that every row is measured and
that the per-step breakdown counts the evaluate calls the batcher really made. Speeds
are printed by the script, never asserted here.
"""

import math
import re
import subprocess
import sys

import pytest

pytest.importorskip("grpc")

PATHS = (
    "in-process, 16 per call (5 threads)",
    "in-process, whole step in one call",
    "server, batching on",
    "server, batching off",
)


@pytest.fixture(scope="module")
def output() -> str:
    proc = subprocess.run(
        [sys.executable, "-m", "benchmark.perf.server", "--sim-time", "20",
         "--n-samples", "201", "--steps", "3", "--sweep-items", "64", "--sweep-calls", "1",
         "--lane-buckets", "16,80"],
        capture_output=True, text=True, timeout=600, check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc.stdout


def _row(text: str, load: str, path: str) -> list[str]:
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if cells[:2] == [load, path]:
            return cells
    raise AssertionError(f"no row {load!r} / {path!r} in:\n{text}")


def test_every_row_is_measured(output):
    rows = [_row(output, "GRPO 5x16", p) for p in PATHS]
    rows += [_row(output, "sweep 64", "in-process"), _row(output, "sweep 64", "server, batching on")]
    for cells in rows:
        rate = float(cells[2])
        assert math.isfinite(rate) and rate > 0, cells
        assert float(cells[3]) <= float(cells[4]), cells  # p50 <= p99
    for label in ("micro-batching speed-up", "wire overhead", "p99 of one 80-candidate"):
        assert label in output


def _step_line(text: str, path: str) -> tuple[float, int, float, float]:
    m = re.search(
        rf"GRPO step, {re.escape(path)}: ([\d.]+) evaluate calls per step of (\d+) rows each "
        rf"\(lane-bucket fill ([\d.]+)\), ([\d.]+) ms of the ([\d.]+) ms mean step", text)
    assert m, text
    calls, rows, fill, eval_ms, step_ms = m.groups()
    assert 0 < float(eval_ms) <= float(step_ms)
    return float(calls), int(rows), float(fill), float(step_ms)


def test_step_breakdown_counts_the_batchers_calls(output):
    # Without batching every 16-candidate request is its own evaluate call.
    calls, rows, fill, _ = _step_line(output, "server, batching off")
    assert (calls, rows, fill) == (5.0, 16, 1.0)
    # With batching the step's 80 candidates go in at most five calls (one when the
    # five requests arrive within the batching wait, which fills the 80 bucket).
    calls, rows, _, _ = _step_line(output, "server, batching on")
    assert 1.0 <= calls <= 5.0
    assert abs(calls * rows - 80) <= calls / 2 + 0.005 * rows + 1e-9  # printed rounding


def test_single_call_costs_are_printed(output):
    # One request's slice and one whole step, each evaluated alone in-process.
    m = re.search(r"one in-process evaluate call alone \(best of 20\): "
                  r"16 rows ([\d.]+) ms, 80 rows ([\d.]+) ms", output)
    assert m, output
    assert all(float(v) > 0 for v in m.groups())
