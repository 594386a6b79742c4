"""Evaluation of a learned primitive (issue: element learner, point 10).

- V relative RMSE and policy cosine / vector error against a reference on a
  dense grid inside the evaluation disc and outside the element;
- the HJB residual of Eq. (6) on held-out transitions;
- Monte-Carlo closed-loop cost of the greedy policy (used by ``hjb.branch_report``).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.element import env as envlib
from hjb_jax.reference import exact as reference
from hjb_jax.learn.hjb import advantages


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

    Episodes run for ``horizon`` steps of ``env_params.dt`` (through ``env.step``,
    so the last step ends at the contact event) or until contact. The input bound
    and the disc limit are lifted: the certificate is about the unconstrained
    value, and a policy heading outward must pay for it.

    Returns:
        ``(starts (n, 2), J (n,))``.
    """
    p = eqx.tree_at(lambda q: (q.u_bound, q.domain_radius), env_params,
                    (jnp.float32(1e6), jnp.float32(jnp.inf)))
    starts = jax.vmap(envlib.sample_state, (None, 0))(env_params, jax.random.split(key, n_starts))

    # env.step reads neither the key nor the step count here (no reset, no step limit).
    base = envlib.EnvState(x=starts, t=jnp.zeros(n_starts, jnp.int32),
                           key=jax.random.split(key, n_starts))

    def body(carry, t):
        x, J, alive = carry
        u = model.policy(x)
        u = jnp.where(jnp.isfinite(u), u, 0.0)
        nxt, tr = jax.vmap(envlib.step, (None, 0, 0))(p, base._replace(x=x), u)
        speed = jnp.linalg.norm(tr.xdot, axis=-1)
        h = jnp.where(tr.terminated, jnp.linalg.norm(nxt.x - x, axis=-1) / jnp.maximum(speed, 1e-12),
                      p.dt)
        J = J + jnp.where(alive, jnp.exp(-discount * t) * tr.cost * h, 0.0)
        alive = alive & ~tr.terminated
        return (nxt.x, J, alive), None

    init = (starts, jnp.zeros(n_starts), jnp.ones(n_starts, bool))
    ts = jnp.arange(horizon, dtype=jnp.float32) * p.dt
    (x, J, alive), _ = jax.lax.scan(body, init, ts)
    return starts, J
