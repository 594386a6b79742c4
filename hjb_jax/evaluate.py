"""Evaluation of a learned primitive (issue: element learner, point 10).

- V relative RMSE and policy cosine / vector error against a reference on a
  dense grid inside the evaluation disc and outside the element;
- the HJB residual of Eq. (6) on held-out transitions;
- Monte-Carlo closed-loop cost of the greedy policy (used by ``hjb.branch_report``).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax import env as envlib
from hjb_jax import reference
from hjb_jax.hjb import advantages


def compare(V, u, V_ref, u_ref) -> dict[str, Array]:
    """``reference.metrics`` (V relative RMSE, policy cosine and vector error) plus ``value_min``.

    Args: V (N,), u (N, 2), V_ref (N,), u_ref (N, 2).
    """
    out = dict(reference.metrics(V, u, V_ref, u_ref))
    out["value_min"] = jnp.min(V)
    return out


def hjb_residual(model, tr: envlib.Transition, cost, discount) -> Float[Array, ""]:
    """RMS of ``A_actor - A_critic`` (Eq. 6) on transitions, relative to the mean cost."""
    adv = advantages(model, tr, cost, discount)
    return jnp.sqrt(jnp.mean((adv.actor - adv.critic) ** 2)) / jnp.mean(tr.cost)


def rollout_cost(model, env_params: envlib.EnvParams, key, n_starts: int, horizon: int,
                 discount):
    """Discounted closed-loop cost of the greedy policy ``u*`` from random starts.

    Episodes run for ``horizon`` steps of ``env_params.dt`` or until contact
    (the disc limit is lifted so that a policy heading outward pays for it).

    Returns:
        ``(starts (n, 2), J (n,))``.
    """
    p = env_params
    starts = jax.vmap(envlib.sample_state, (None, 0))(p, jax.random.split(key, n_starts))
    free = jnp.inf

    def body(carry, k):
        x, J, alive = carry
        u = model.policy(x)
        u = jnp.where(jnp.isfinite(u), u, 0.0)
        c = p.cost(x, u)
        x_next = jax.vmap(p.dynamics.integrate, (0, 0, None))(x, u, p.dt)
        t = k * p.dt
        J = J + jnp.where(alive, jnp.exp(-discount * t) * c * p.dt, 0.0)
        alive = alive & (p.shape.sdf(x_next) > 0) & (jnp.linalg.norm(x_next, axis=-1) < free)
        return (x_next, J, alive), None

    init = (starts, jnp.zeros(n_starts), jnp.ones(n_starts, bool))
    (x, J, alive), _ = jax.lax.scan(body, init, jnp.arange(horizon, dtype=jnp.float32))
    return starts, J
