"""Test-wide JAX settings: float64 on, as in the library's CLI entry points.

The library never flips global JAX flags; tests and entry points do, once, here.
"""

import os

# Two host devices so that sharding over local devices is exercised on CPU.
os.environ.setdefault("XLA_FLAGS", "--xla_force_host_platform_device_count=2")

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
