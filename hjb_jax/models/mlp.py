"""Equinox MLP critic plus actor. ``grad V`` comes from ``jax.grad``.

Inputs are scaled by the training-domain radius and the critic's output by
``value_scale``. ``V >= 0`` and ``V = 0`` on contact are enforced by the loss
(a softplus head cannot reach 0 on contact with a usable gradient).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.models.base import ValueModel


class MLPModel(ValueModel):
    """Critic ``V`` and actor ``u*`` as two equinox MLPs.

    Attributes:
        critic: MLP 2 -> 1.
        actor: MLP 2 -> 2.
        input_scale: states are divided by it (the domain radius).
        value_scale: scale of the critic's output.
    """

    critic: eqx.nn.MLP
    actor: eqx.nn.MLP
    input_scale: Float[Array, ""]
    value_scale: Float[Array, ""]

    def __init__(self, key, width: int = 64, depth: int = 2, input_scale=5.5, value_scale=5.0):
        k1, k2 = jax.random.split(key)
        self.critic = eqx.nn.MLP(2, "scalar", width, depth, activation=jax.nn.tanh, key=k1)
        self.actor = eqx.nn.MLP(2, 2, width, depth, activation=jax.nn.tanh, key=k2)
        self.input_scale = jnp.asarray(input_scale, jnp.float32)
        self.value_scale = jnp.asarray(value_scale, jnp.float32)

    def value1(self, x):
        return self.value_scale * self.critic(x / self.input_scale)

    def policy1(self, x):
        return self.actor(x / self.input_scale)
