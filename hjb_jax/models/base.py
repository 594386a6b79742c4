"""Shared model interface: ``value1`` on one point; batch methods derived by vmap."""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
from jaxtyping import Array, Float


class ValueModel(eqx.Module):
    """A critic ``V`` and actor ``u*`` over the element frame.

    Subclasses implement ``value1(x (2,)) -> ()`` and ``policy1(x (2,)) -> (2,)``.
    ``grad V`` always comes from ``jax.grad`` of ``value1``. Models that are linear
    in a critic head and an actor head (GP, MLP) name those fields in
    ``critic_field`` / ``actor_field`` and provide ``critic_features``,
    ``critic_directional`` and ``actor_features``; the second-order rules of
    ``hjb_jax.learn.rules`` use that view.
    """

    critic_field: ClassVar[str] = ""
    actor_field: ClassVar[str] = ""

    def with_heads(self, critic_head=None, actor_head=None):
        """A copy with the linear heads replaced (``None`` keeps one)."""
        m = self
        if critic_head is not None:
            m = eqx.tree_at(lambda t: getattr(t, self.critic_field), m, critic_head)
        if actor_head is not None:
            m = eqx.tree_at(lambda t: getattr(t, self.actor_field), m, actor_head)
        return m

    def value1(self, x: Float[Array, " 2"]) -> Float[Array, ""]:
        raise NotImplementedError

    def policy1(self, x: Float[Array, " 2"]) -> Float[Array, " 2"]:
        raise NotImplementedError

    def value(self, x: Float[Array, "N 2"]) -> Float[Array, " N"]:
        """V at a batch of points: (N, 2) -> (N,)."""
        return jax.vmap(self.value1)(x)

    def grad_value(self, x: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
        """grad V by ``jax.grad``: (N, 2) -> (N, 2)."""
        return jax.vmap(jax.grad(self.value1))(x)

    def policy(self, x: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
        """u* at a batch of points: (N, 2) -> (N, 2)."""
        return jax.vmap(self.policy1)(x)
