"""Shared inputs and assertions for the reward-server tests."""

from __future__ import annotations

import numpy as np

# Short horizon (the paper's dt = 0.1 s, a tenth of its 4000 s) wherever the exact
# paper horizon is not the point; one test in test_server.py uses the paper defaults.
SHORT = dict(
    sim_time=400.0,
    n_samples=4001,
    lane_buckets=(16, 64),
    max_batch_lanes=64,
    max_items=512,
    max_theta=200.0,
    max_wait_ms=2.0,
    workers=48,
    summary_interval_s=3600.0,
)

# Wire results equal in-process results to this tolerance (the 1e-12).
RTOL = ATOL = 1e-12

_PLANTS = [
    # system, k, t, tau1, tau2, theta
    ("fopdt", 1.0, 10.0, np.nan, np.nan, 2.0),
    ("fopdt", 2.5, 4.0, np.nan, np.nan, 0.0),
    ("sopdt", 1.0, np.nan, 8.0, 3.0, 1.5),
    ("sopdt", 0.7, np.nan, 20.0, 5.0, 10.0),
]
_GAINS = [
    # kp, ki, kd: moderate, sluggish, aggressive, unstable, huge derivative, bad signs
    (0.8, 0.08, 0.5),
    (1.2, 0.1, 2.0),
    (0.05, 0.0005, 0.0),
    (0.3, 0.01, 0.0),
    (4.0, 1.0, 0.0),
    (20.0, 5.0, 0.0),
    (1.0, 0.1, 100.0),
    (1.0, 0.1, 1000.0),
    (-1.0, 0.1, 0.0),
    (1.0, -0.1, 0.0),
    (1.0, 0.1, -0.2),
    (2.0, 0.0, 0.0),
    (0.5, 0.05, 0.0),
]
_COMPLETIONS = [
    None,
    "Kp=0.8, Ki=0.08, Kd=0.5",
    "P:1.2; I:0.1; D:2",
    "I suggest Kp = 0.9, Ki = 0.05 and Kd = 0.3 for this loop.",
    "The controller should be tuned more gently. " * 4 + "Kp=0.5, Ki=0.05, Kd=0",
    "no idea",
    "",
    "Kp=nan, Ki=1, Kd=0",
]


def grid() -> dict[str, object]:
    """Plants x gains x completions (with and without prev_iae / truncation)."""
    rows = []
    for p_i, plant in enumerate(_PLANTS):
        for g_i, gains in enumerate(_GAINS):
            comp = _COMPLETIONS[(p_i + g_i) % len(_COMPLETIONS)]
            truncated = comp is not None and (p_i + g_i) % 3 == 0
            prev = np.nan if (p_i + g_i) % 4 == 0 else 5.0 + 3 * g_i
            rows.append((*plant, *gains, prev, comp, truncated))
    # Loops whose simulation stays bounded over the short horizon although they are
    # unstable: reached only by the Routh gate (Padé) or the exact-delay margin.
    rows.append(
        ("fopdt", 1.0, 2000.0, np.nan, np.nan, 200.0, 25.0, 0.0, 0.0, 10.0, None, False)
    )
    rows.append(
        (
            "fopdt",
            1.0,
            50.0,
            np.nan,
            np.nan,
            20.0,
            4.716341116036566,
            0.0,
            0.0,
            10.0,
            None,
            False,
        )
    )
    cols = list(zip(*rows))
    names = ("system", "k", "t", "tau1", "tau2", "theta", "kp", "ki", "kd")
    out: dict[str, object] = {
        n: np.asarray(c, dtype=object if n == "system" else np.float64)
        for n, c in zip(names, cols[:9])
    }
    out["system"] = list(cols[0])
    out["prev_iae"] = np.asarray(cols[9], dtype=np.float64)
    out["completion"] = list(cols[10])
    out["truncated"] = np.asarray(cols[11], dtype=bool)
    return out


def take(cols: dict, idx) -> dict:
    idx = np.asarray(idx)
    out = {}
    for name, v in cols.items():
        if v is None:
            out[name] = None
        elif isinstance(v, list):
            out[name] = [v[i] for i in idx]
        else:
            out[name] = np.asarray(v)[idx]
    return out


def assert_same_output(wire: dict, local: dict, what: str = "") -> None:
    """Same keys in the same order; numbers to 1e-12, everything else exactly."""
    assert list(wire) == list(local), what
    for key in local:
        a, b = np.asarray(wire[key]), np.asarray(local[key])
        assert a.shape == b.shape, (what, key, a.shape, b.shape)
        if np.issubdtype(b.dtype, np.floating):
            np.testing.assert_allclose(
                a, b, rtol=RTOL, atol=ATOL, equal_nan=True, err_msg=f"{what} {key}"
            )
        else:
            assert a.tolist() == b.tolist(), (what, key)
