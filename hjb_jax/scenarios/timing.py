"""Wall time of one controller step (the composer's latency, reported by ``hjb-compose``)."""

from __future__ import annotations

import time

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["time_step_us"]


def time_step_us(controller, agent_pos, cars, n: int = 500, warmup: int = 20) -> dict[str, float]:
    """Wall time of one jitted ``controller.step`` call (microseconds): p50 and p99 over
    ``n`` calls, each synchronised with ``block_until_ready``. The controller is closed
    over (its arrays are compile-time constants, as in a deployed controller); only the
    agent and car positions are arguments. Not jittable (it is the timer)."""
    f = jax.jit(lambda a, e: controller.step(a, e)[0])
    agent_pos, cars = jnp.asarray(agent_pos, jnp.float32), jnp.asarray(cars, jnp.float32)
    for _ in range(warmup):
        jax.block_until_ready(f(agent_pos, cars))
    ts = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        jax.block_until_ready(f(agent_pos, cars))
        ts[i] = time.perf_counter() - t0
    ts *= 1e6
    return {"p50": float(np.median(ts)), "p99": float(np.percentile(ts, 99)),
            "mean": float(ts.mean()), "n": int(n)}
