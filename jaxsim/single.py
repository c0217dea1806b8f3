"""One-lane simulation for studies: traceable inputs, so ``jax.vmap`` and ``jax.grad`` work.

``simulate`` runs the same scoring scan as the batched path on a single loop whose
parameters may be traced values (gains under ``jax.grad``, grids under
``jax.vmap``). Static settings (horizon, the largest dead time to allow, chunk)
are keyword arguments and part of the jit cache key.

Example::

    iae = lambda kp: jaxsim.simulate(k, t, 0.0, theta, kp, ki, kd).iae
    jax.grad(iae)(1.2)                       # dIAE/dKp
    jax.vmap(jaxsim.simulate, in_axes=(None,) * 4 + (0, 0, None))(...)   # a gain grid
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import kernel as _sim
from .config import Criteria, SimConfig


class LaneMetrics(NamedTuple):
    """S1 metrics of one lane as JAX scalars (see :mod:`jaxsim.metrics`)."""

    finite: jax.Array
    iae: jax.Array
    overshoot_pct: jax.Array
    sse_pct: jax.Array
    settling_time: jax.Array  # NaN when unsettled
    settled: jax.Array
    crossings: jax.Array
    t63: jax.Array  # NaN when never reached
    control_rms: jax.Array
    y_max: jax.Array
    y_final: jax.Array


def _coeffs(k, tau1, tau2, theta, kp, ki, kd, sim: SimConfig, noise_stream=0) -> _sim.LaneCoeffs:
    """Traceable version of ``simulate.lane_coeffs`` for one lane."""
    dt = sim.dt
    delay = theta / dt
    weights = _sim.delay_weights(delay, jnp)
    sopdt = tau2 > 0
    a2 = jnp.where(sopdt, dt / jnp.where(sopdt, tau2, 1.0), 0.0)
    k_theta = _sim.first_sample_index(theta, dt, jnp)
    one = lambda x: jnp.reshape(x, (1,))
    opt = _sim.option_values(k, sim, jnp)
    return _sim.LaneCoeffs(
        k=one(k), a1=one(dt / tau1), a2=one(a2), sopdt=one(sopdt),
        w0=one(weights.w0), w1=one(weights.w1), w_first=one(weights.w_first),
        lag=one(weights.lag),
        kp=one(kp), ki=one(ki), kd_dt=one(kd / dt), k_theta=one(k_theta.astype(jnp.int32)),
        lane_id=None if sim.noise is None else one(jnp.asarray(noise_stream, jnp.uint32)),
        **{name: None if v is None else one(v) for name, v in opt._asdict().items()})


def simulate(k, tau1, tau2, theta, kp, ki, kd, *, sim: SimConfig = SimConfig(),
             criteria: Criteria = Criteria(), max_theta: float = 200.0,
             chunk: int = 1, noise_stream=0) -> LaneMetrics:
    """Simulate one PID loop (S2) and return its S1 metrics, differentiably.

    Args:
      k: process gain. tau1, tau2: lags in s (tau2 = 0: FOPDT with T = tau1).
      theta: dead time in s, at most ``max_theta``. kp, ki [1/s], kd [s]: PID gains.
      sim, criteria: static settings. max_theta: sizes the delay buffer.
      chunk: steps per scan iteration; must not exceed max(ceil(theta/dt), 1) (1 is
        always valid).
      noise_stream: the measurement-noise stream with ``sim.noise`` (as a row index
        of :func:`jaxsim.evaluate`).

    Returns:
      :class:`LaneMetrics` of JAX scalars.

    Raises:
      ValueError: a concrete theta beyond ``max_theta``, or one too short for
        ``chunk``. A traced theta (under ``jax.vmap``/``jax.grad``) cannot be checked
        on the host: out of range, its lane comes back with finite False and NaN
        metrics instead of numbers read from the wrong end of the delay line.
    """
    if chunk < 1:
        raise ValueError(f"chunk must be >= 1, got {chunk!r}")
    if not isinstance(theta, jax.core.Tracer):
        values = np.atleast_1d(np.asarray(theta, np.float64))
        bad = ~_delay_fits(values, sim, max_theta, chunk, np)
        if np.any(bad):
            raise ValueError(
                f"theta = {float(values[np.argmax(bad)])!r} is outside what this call can simulate: "
                f"it needs theta <= max_theta = {max_theta!r} and "
                f"max(ceil(theta/dt), 1) >= chunk = {chunk!r}")
    return _simulate(k, tau1, tau2, theta, kp, ki, kd, sim=sim, criteria=criteria,
                     max_theta=max_theta, chunk=chunk, noise_stream=noise_stream)


def _delay_fits(theta, sim: SimConfig, max_theta: float, chunk: int, xp):
    """Whether the delay line of ``max_theta`` holds ``theta`` and a chunk fits in it:
    theta <= max_theta and max(ceil(theta/dt), 1) >= chunk (NumPy or ``jax.numpy``)."""
    return (theta <= max_theta) & (xp.maximum(xp.ceil(theta / sim.dt), 1) >= chunk)


@functools.partial(jax.jit, static_argnames=("sim", "criteria", "max_theta", "chunk"))
def _simulate(k, tau1, tau2, theta, kp, ki, kd, *, sim: SimConfig, criteria: Criteria,
              max_theta: float, chunk: int, noise_stream) -> LaneMetrics:
    # Dtype follows the inputs (float32 stays float32 under x64); the default float
    # only when no input is floating.
    dtype = jnp.result_type(k, tau1, tau2, theta, kp, ki, kd)
    if not jnp.issubdtype(dtype, jnp.floating):
        dtype = jnp.result_type(float)
    args = [jnp.asarray(a, dtype) for a in (k, tau1, tau2, theta, kp, ki, kd)]
    c = _coeffs(*args, sim, noise_stream)
    max_lag = int(np.ceil(max_theta / sim.dt))
    cfg = _sim.KernelConfig(sim, criteria, chunk=chunk,
                            buffer_len=_sim.buffer_length(max_lag, chunk))
    final, acc, _, _ = _sim._scan(c, cfg, dtype, record=False, accumulate=True)
    n, dt, r = sim.n_samples, sim.dt, sim.setpoint
    m = min(criteria.tail_samples, n)
    # A dead time the delay line cannot hold, or shorter than a chunk (see simulate).
    fits = _delay_fits(args[3], sim, max_theta, chunk, jnp)
    settled = (acc.last_outside[0] < n - 1) & fits
    reached = acc.t63_index[0] >= 0
    out = LaneMetrics(
        finite=final.alive[0] & fits,
        iae=acc.abs_e[0] * dt,
        overshoot_pct=jnp.maximum(0.0, (acc.y_max[0] - r) / r) * 100.0,
        sse_pct=jnp.abs(acc.tail[0] / m - r) / abs(r) * 100.0,
        settling_time=jnp.where(settled, ((acc.last_outside[0] + 1) * dt).astype(dtype), jnp.nan),
        settled=settled,
        crossings=acc.crossings[0],
        t63=jnp.where(reached, jnp.maximum(0.0, (acc.t63_index[0] * dt).astype(dtype) - args[3]),
                      jnp.nan),
        control_rms=jnp.sqrt(acc.u_sq[0] / n),
        y_max=acc.y_max[0],
        y_final=final.y[0],
    )
    return out._replace(**{name: jnp.where(fits, getattr(out, name), jnp.nan) for name in
                           ("iae", "overshoot_pct", "sse_pct", "settling_time", "t63",
                            "control_rms", "y_max", "y_final")})
