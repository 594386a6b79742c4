"""Relative input-affine dynamics of the agent with respect to one element.

The agent is a single integrator ``pdot = u``; the element translates at the
constant velocity ``v`` (``v = 0``: static). In the element's frame the state is
``x = p_agent - p_element`` and

    xdot = f(x) + g(x) u,    f(x) = -v,    g(x) = I,    |u| <= u_max.

This is Eq. (1) of MATH.md. Only the simulator (``env``) and the exact
references read ``f`` and ``g``; the learner sees transitions only.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, Float


class ElementDynamics(eqx.Module):
    """Constant-velocity element, single-integrator agent (traced fields: vmappable).

    Attributes:
        velocity: (2,) element velocity in its own frame.
    """

    velocity: Float[Array, " 2"]

    def __init__(self, velocity=(0.0, 0.0)):
        self.velocity = jnp.asarray(velocity, jnp.float32)

    def f(self, x: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
        """Drift ``f(x) = -v``, shape of ``x``."""
        return jnp.broadcast_to(-self.velocity, x.shape)

    def g(self, x: Float[Array, "... 2"]) -> Float[Array, "... 2 2"]:
        """Input matrix ``g(x) = I``."""
        return jnp.broadcast_to(jnp.eye(2, dtype=x.dtype), x.shape + (2,))

    def xdot(self, x: Float[Array, "... 2"], u: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
        """Eq. (1): ``f(x) + g(x) u``."""
        return self.f(x) + jnp.einsum("...ij,...j->...i", self.g(x), u)

    def integrate(self, x: Float[Array, " 2"], u: Float[Array, " 2"], dt) -> Float[Array, " 2"]:
        """One zero-order-hold step with classical RK4 (exact for these dynamics)."""
        k1 = self.xdot(x, u)
        k2 = self.xdot(x + 0.5 * dt * k1, u)
        k3 = self.xdot(x + 0.5 * dt * k2, u)
        k4 = self.xdot(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def clip_norm(u: Float[Array, "... m"], u_max) -> Float[Array, "... m"]:
    """Scale ``u`` onto the ball ``|u| <= u_max`` (NaN-free at ``u = 0``)."""
    n = jnp.linalg.norm(u, axis=-1, keepdims=True)
    scale = jnp.minimum(1.0, u_max / jnp.maximum(n, 1e-12))
    return u * scale
