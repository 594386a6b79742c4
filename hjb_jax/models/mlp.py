"""MLP critic plus actor (equinox). ``grad V`` comes from ``jax.grad``.

Each network is a stack of tanh hidden layers (``eqx.nn.Linear``) followed by a
linear *head*: ``V(x) = value_scale * [phi(x), 1] . w_V`` and
``u*(x) = [psi(x), 1] @ W_u``. Keeping the head explicit lets the same
second-order machinery as the GP work on it: with the hidden features fixed the
model is linear in its heads, so the maximal-subsolution QP and the
Levenberg-Marquardt actor fit (``hjb_jax.learn.rules``) polish a first-order run.
Inputs are divided by ``input_scale`` (the domain radius).
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.models.base import LinearHeads


def _hidden(key, width, depth):
    keys = jax.random.split(key, depth)
    sizes = [2] + [width] * depth
    return tuple(eqx.nn.Linear(sizes[i], sizes[i + 1], key=keys[i]) for i in range(depth))


def _features(hidden, x):
    h = x
    for layer in hidden:
        h = jnp.tanh(layer(h))
    return jnp.concatenate([h, jnp.ones((1,), h.dtype)])


class MLPModel(LinearHeads):
    """Critic ``V`` and actor ``u*``, each ``depth`` tanh layers of ``width`` plus a linear head.

    Attributes:
        critic_hidden / actor_hidden: tuples of ``eqx.nn.Linear``.
        critic_head: (width + 1,) weights and bias of V (before ``value_scale``).
        actor_head: (width + 1, 2) weights and bias of u*.
        input_scale: states are divided by it.
        value_scale: scale of V's head.
    """

    critic_hidden: tuple
    actor_hidden: tuple
    critic_head: Float[Array, " w1"]
    actor_head: Float[Array, "w1 2"]
    input_scale: Float[Array, ""]
    value_scale: Float[Array, ""]
    critic_field: ClassVar[str] = "critic_head"
    actor_field: ClassVar[str] = "actor_head"
    qp_whiten: ClassVar[bool] = True  # hidden features are nearly collinear (condition ~1e8 at init)

    def __init__(self, key, width: int = 64, depth: int = 2, input_scale=5.5, value_scale=5.0):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        self.critic_hidden = _hidden(k1, width, depth)
        self.actor_hidden = _hidden(k2, width, depth)
        lim = 1.0 / jnp.sqrt(width)
        self.critic_head = jax.random.uniform(k3, (width + 1,), minval=-lim, maxval=lim)
        self.actor_head = jax.random.uniform(k4, (width + 1, 2), minval=-lim, maxval=lim)
        self.input_scale = jnp.asarray(input_scale, jnp.float32)
        self.value_scale = jnp.asarray(value_scale, jnp.float32)

    @property
    def width(self) -> int:
        return self.critic_head.shape[0] - 1

    @property
    def depth(self) -> int:
        return len(self.critic_hidden)

    def value1(self, x):
        return self.value_scale * _features(self.critic_hidden, x / self.input_scale) @ self.critic_head

    def policy1(self, x):
        return _features(self.actor_hidden, x / self.input_scale) @ self.actor_head

    def trainable(self):
        """Every weight but the fixed input and value scales."""
        spec = jax.tree.map(eqx.is_inexact_array, self)
        return eqx.tree_at(lambda m: (m.input_scale, m.value_scale), spec, (False, False))

    # --- linear-in-the-head view (used by the second-order rules)
    def critic_features(self, x: Float[Array, "N 2"]) -> Float[Array, "N w1"]:
        """Rows ``phi`` with ``V(x) = phi(x) @ critic_head``: (N, 2) -> (N, width + 1)."""
        return self.value_scale * jax.vmap(lambda xi: _features(self.critic_hidden, xi / self.input_scale))(x)

    def actor_features(self, x):
        return jax.vmap(lambda xi: _features(self.actor_hidden, xi / self.input_scale))(x)

