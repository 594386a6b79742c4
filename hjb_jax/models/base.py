"""What a model gives, and what an update rule may ask of it.

Two interfaces, both ``eqx.Module`` base classes:

- :class:`ValueModel`: every model. A critic ``V`` and an actor ``u*`` over the
  element frame: ``value1``/``policy1`` on one point, batch methods by ``vmap``,
  ``grad V`` by ``jax.grad``, and ``trainable()`` (the leaves a first-order rule
  moves). ``prepared()`` returns the same function in the fastest form for
  repeated evaluation (the composer calls it once per scene).
- :class:`LinearHeads`: a model that is linear in a critic head and an actor head
  (GP, MLP with its hidden layers fixed). The second-order rules of
  ``hjb_jax.learn.rules`` (the maximal-subsolution QP, the Levenberg-Marquardt
  actor) need exactly this view: feature rows, directional feature rows, the
  heads and a way to replace them. They never ask a model its class.

A new model implements one of the two; the rules and the composer need nothing else.
"""

from __future__ import annotations

from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.models.rows import DenseRows


class ValueModel(eqx.Module):
    """A critic ``V`` and actor ``u*`` over the element frame (states of dimension d = 2)."""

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

    def value_policy(self, x: Float[Array, "N 2"]) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
        """``(V (N,), u* (N, 2))``; models that can share work between the two override it."""
        return self.value(x), self.policy(x)

    def trainable(self):
        """Filter spec (a pytree of bools like ``self``) of the leaves a first-order rule trains."""
        return jax.tree.map(eqx.is_inexact_array, self)

    def prepared(self) -> ValueModel:
        """The same ``V`` and ``u*`` in the form fastest to evaluate repeatedly (default: ``self``)."""
        return self


class LinearHeads(ValueModel):
    """A model linear in a critic head and an actor head:

        V(x) = phi(x) @ critic_head,     u*(x) = psi(x) @ actor_head.

    Subclasses name the two fields (``critic_field``, ``actor_field``) and give
    the feature rows. ``qp_whiten`` says whether the QP must solve in whitened
    coordinates (features nearly collinear on the data, as an MLP's at init).
    """

    critic_field: ClassVar[str] = ""
    actor_field: ClassVar[str] = ""
    qp_whiten: ClassVar[bool] = False

    def critic_weights(self) -> Float[Array, " p"]:
        """The critic head (the field named ``critic_field``)."""
        return getattr(self, self.critic_field)

    def actor_weights(self) -> Float[Array, "p_u 2"]:
        """The actor head (the field named ``actor_field``)."""
        return getattr(self, self.actor_field)

    def critic_features(self, x: Float[Array, "N 2"]) -> Float[Array, "N p"]:
        """Rows ``phi(x_i)`` with ``V(x_i) = phi(x_i) @ critic_head``."""
        raise NotImplementedError

    def critic_directional(self, x: Float[Array, "N 2"], d: Float[Array, "N 2"]) -> Float[Array, "N p"]:
        """Rows ``d phi(x_i) / dx . d_i``, so that ``grad V(x_i) . d_i = rows @ critic_head`` (by ``jax.jvp``)."""
        f1 = lambda xi: self.critic_features(xi[None])[0]  # noqa: E731
        return jax.vmap(lambda xi, di: jax.jvp(f1, (xi,), (di,))[1])(x, d)

    def actor_features(self, x: Float[Array, "N 2"]) -> Float[Array, "N p_u"]:
        """Rows ``psi(x_i)`` with ``u*(x_i) = psi(x_i) @ actor_head``."""
        raise NotImplementedError

    # --- the same rows as row objects (``hjb_jax.models.rows``); a local basis returns sparse ones
    def critic_rows(self, x: Float[Array, "N 2"]):
        """``critic_features`` as rows (dense here)."""
        return DenseRows(self.critic_features(x))

    def critic_directional_rows(self, x: Float[Array, "N 2"], d: Float[Array, "N 2"]):
        """``critic_directional`` as rows, over the same columns as ``critic_rows(x)``."""
        return DenseRows(self.critic_directional(x, d))

    def actor_rows(self, x: Float[Array, "N 2"]):
        """``actor_features`` as rows."""
        return DenseRows(self.actor_features(x))

    def qp_penalty(self, ridge, weight) -> Float[Array, "p p"]:
        """The QP's regulariser on the critic head: ``ridge I`` unless a model needs more.

        ``weight`` is the objective's mean weight per head entry (``mean |J^T 1| / M``), the unit in
        which a model may express a penalty on the function rather than on its weights."""
        del weight
        p = self.critic_weights().shape[0]
        return ridge * jnp.eye(p, dtype=self.critic_weights().dtype)

    def with_heads(self, critic_head=None, actor_head=None):
        """A copy with the linear heads replaced (``None`` keeps one)."""
        m = self
        if critic_head is not None:
            m = eqx.tree_at(lambda t: getattr(t, self.critic_field), m, critic_head)
        if actor_head is not None:
            m = eqx.tree_at(lambda t: getattr(t, self.actor_field), m, actor_head)
        return m
