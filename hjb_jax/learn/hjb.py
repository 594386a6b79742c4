"""The HJB advantages and loss of Eq. (6) of MATH.md, and branch diagnostics.

    A_critic = C(x, u) + grad V(x)^T xdot - lambda V(x)
    A_actor  = 1/2 (u - u*(x))^T R (u - u*(x))
    loss     = 1/2 (A_actor - A_critic)^2   (+ V = 0 on S)

Least squares on (6) alone cannot tell the value function from the other a.e.
solutions of the PDE (MATH.md section 2). The value function is the *maximal
subsolution*: ``A_critic >= 0`` for every observed ``(x, u, xdot)`` and, among
those, the largest. The loss therefore carries two optional branch-selection
terms, a subsolution penalty and a push toward larger ``V``;
``hjb_jax.learn.diagnostics.branch_report`` checks a candidate against the data.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.element.cost import Cost
from hjb_jax.element.env import Transition


class LossWeights(eqx.Module):
    """Weights of the loss terms (traced: they may be annealed by a schedule).

    Attributes:
        residual: Eq. (6) residual (gradients reach critic and actor).
        actor_residual: Eq. (6) residual with the critic held fixed
            (``stop_gradient``): fits ``u*`` to the current ``V`` without pulling
            ``V`` toward the other a.e. solutions.
        contact: ``1/2 V(x_contact)^2`` on terminated transitions.
        subsolution: ``1/2 relu(-A_critic)^2`` (hinge on the subsolution condition).
        positivity: ``1/2 relu(-V)^2``.
        push: coefficient of ``-mean V`` (the push toward the maximal subsolution).
    """

    residual: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=1.0)
    actor_residual: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)
    contact: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=10.0)
    subsolution: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)
    positivity: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)
    push: Float[Array, ""] = eqx.field(converter=jnp.asarray, default=0.0)


class Advantages(NamedTuple):
    """Per-transition quantities, each (N,)."""

    actor: Float[Array, " N"]
    critic: Float[Array, " N"]
    value: Float[Array, " N"]


def critic_advantage(model, tr: Transition, discount) -> tuple[Float[Array, " N"], Float[Array, " N"]]:
    """``(A_critic, V)`` of Eq. (6) on a flat batch: ``C + grad V . xdot - lambda V``, each (N,)."""
    V = model.value(tr.x)
    return tr.cost + jnp.sum(model.grad_value(tr.x) * tr.xdot, -1) - discount * V, V


def advantages(model, tr: Transition, cost: Cost, discount) -> Advantages:
    """Eq. (6) advantages on a flat batch of transitions (leaves (N, ...))."""
    a_critic, V = critic_advantage(model, tr, discount)
    a_actor = cost.quad(tr.u, model.policy(tr.x))
    return Advantages(actor=a_actor, critic=a_critic, value=V)


def _masked_mean(v, mask):
    m = mask.astype(v.dtype)
    return jnp.sum(v * m) / jnp.maximum(jnp.sum(m), 1.0)


def loss_terms(model, tr: Transition, cost: Cost, discount) -> dict[str, Array]:
    """Every term of the loss, unweighted, as scalars (see ``LossWeights``)."""
    adv = advantages(model, tr, cost, discount)
    v_contact = model.value(tr.x_next)
    return {
        "residual": 0.5 * jnp.mean((adv.actor - adv.critic) ** 2),
        "actor_residual": 0.5 * jnp.mean((adv.actor - jax.lax.stop_gradient(adv.critic)) ** 2),
        "contact": 0.5 * _masked_mean(v_contact**2, tr.terminated),
        "subsolution": 0.5 * jnp.mean(jax.nn.relu(-adv.critic) ** 2),
        "positivity": 0.5 * jnp.mean(jax.nn.relu(-adv.value) ** 2),
        "push": -jnp.mean(adv.value),
    }


def hjb_loss(model, tr: Transition, cost: Cost, discount, weights: LossWeights):
    """Weighted loss and its terms: ``(scalar, dict)``."""
    terms = loss_terms(model, tr, cost, discount)
    total = sum(getattr(weights, k) * v for k, v in terms.items())
    return total, terms
