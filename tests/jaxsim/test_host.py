"""jaxsim.host: one XLA host device per core, set before JAX initialises."""

import json
import os
import subprocess
import sys

import pytest

from jaxsim.host import cpu_cores, use_host_devices

_PROBE = """
import json, os, sys, warnings
from jaxsim.host import use_host_devices
n = use_host_devices({devices})
import jax
devices = len(jax.local_devices())  # initialises the backends
flags = os.environ.pop("XLA_FLAGS")
with warnings.catch_warnings(record=True) as late:
    warnings.simplefilter("always")
    use_host_devices(7)  # too late now: ignored, with a warning
print(json.dumps({{"returned": n, "devices": devices, "flags": flags,
                  "late": [str(w.message) for w in late], "after": os.environ.get("XLA_FLAGS")}}))
"""


def _probe(devices, flags=None) -> dict:
    env = {k: v for k, v in os.environ.items() if k != "XLA_FLAGS"}
    if flags is not None:
        env["XLA_FLAGS"] = flags
    env["JAX_PLATFORMS"] = "cpu"
    out = subprocess.run([sys.executable, "-c", _PROBE.format(devices=devices)], env=env,
                         capture_output=True, text=True, timeout=120, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def test_requested_count_reaches_xla():
    res = _probe(3)
    assert res["returned"] == 3 and res["devices"] == 3
    assert "--xla_force_host_platform_device_count=3" in res["flags"]
    # A second call after JAX started cannot change anything and says so.
    assert len(res["late"]) == 1 and "ignored" in res["late"][0] and res["after"] is None


def test_default_is_one_device_per_core():
    res = _probe(None)
    assert res["devices"] == res["returned"] == cpu_cores()


def test_explicit_flag_wins_and_other_flags_are_kept():
    res = _probe(5, flags="--xla_cpu_enable_fast_math=false --xla_force_host_platform_device_count=2")
    assert res["returned"] == 2 and res["devices"] == 2
    assert res["flags"].startswith("--xla_cpu_enable_fast_math=false")
    # Whole-loop compilation is on by default.
    assert "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=" in res["flags"]


def test_backend_options_are_added_and_never_override(monkeypatch):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    monkeypatch.setattr("jax._src.xla_bridge.backends_are_initialized", lambda: False)
    use_host_devices(3)
    assert os.environ["XLA_FLAGS"] == (
        "--xla_force_host_platform_device_count=3 --xla_backend_extra_options="
        "xla_cpu_small_while_loop_byte_threshold=1000000000000000")
    # The caller's backend options stay, with their values; only missing ones are added.
    monkeypatch.setenv("XLA_FLAGS", "--xla_backend_extra_options=xla_cpu_optimize_for_size --foo=1")
    assert use_host_devices(4) == 4
    assert os.environ["XLA_FLAGS"] == (
        "--foo=1 --xla_force_host_platform_device_count=4 --xla_backend_extra_options="
        "xla_cpu_optimize_for_size,xla_cpu_small_while_loop_byte_threshold=1000000000000000")
    # Nothing missing: XLA_FLAGS is left exactly as it was.
    monkeypatch.setenv("XLA_FLAGS", "--xla_force_host_platform_device_count=2 "
                                    "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=7")
    assert use_host_devices(compile_loops=True) == 2
    assert os.environ["XLA_FLAGS"] == ("--xla_force_host_platform_device_count=2 "
                                       "--xla_backend_extra_options=xla_cpu_small_while_loop_byte_threshold=7")
    monkeypatch.delenv("XLA_FLAGS")
    use_host_devices(2, compile_loops=False)
    assert os.environ["XLA_FLAGS"] == "--xla_force_host_platform_device_count=2"


@pytest.mark.parametrize("bad", [0, -1])
def test_bad_count_names_the_value(monkeypatch, bad):
    monkeypatch.delenv("XLA_FLAGS", raising=False)
    with pytest.raises(ValueError, match=f"got {bad}"):
        use_host_devices(bad)
