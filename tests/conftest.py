"""Test-wide JAX settings: float64 on, as in the library's CLI entry points.

The library never flips global JAX flags; tests and entry points do, once, here.
"""

from jaxsim.host import use_host_devices

# Two host devices so that sharding over local devices is exercised on CPU, and the
# XLA options the entry points set (an XLA_FLAGS given by the caller wins).
use_host_devices(2)

import jax  # noqa: E402

jax.config.update("jax_enable_x64", True)
