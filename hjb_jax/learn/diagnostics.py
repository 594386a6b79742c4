"""Model-free diagnostics of a candidate V and u*: they read transitions and closed-loop rollouts only.

- the HJB residual of Eq. (6) on held-out transitions;
- the Monte-Carlo closed-loop cost of the greedy policy;
- ``branch_report``: the candidate held against the maximal-subsolution characterisation.

Errors against an exact reference are ``hjb_jax.reference.exact.metrics``.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.element import env as envlib
from hjb_jax.element.cost import Cost
from hjb_jax.element.env import Transition
from hjb_jax.learn.hjb import advantages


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


class BranchReport(NamedTuple):
    """How a candidate ``V`` fares against the value-function branch.

    Attributes:
        residual_rms: RMS of the Eq. (6) residual (small for *every* a.e. solution).
        subsolution_violation: mean of ``relu(-A_critic)`` relative to mean cost.
        min_value: smallest ``V`` over the sampled states (the value is >= 0).
        rollout_gap: mean of ``(J_pi - V) / max(V, eps)`` where ``J_pi`` is the
            Monte-Carlo cost of the greedy policy from sampled starts. For a
            subsolution ``V``, ``V <= V_true <= J_pi``; a gap near 0 certifies
            that ``V`` is the value function, a large gap flags a wrong branch
            (phantom targets, wrong kink orientation, the negative branch).
    """

    residual_rms: Float[Array, ""]
    subsolution_violation: Float[Array, ""]
    min_value: Float[Array, ""]
    rollout_gap: Float[Array, ""]


def branch_report(model, tr: Transition, cost: Cost, discount, env_params, key,
                  n_starts: int = 256, horizon: int = 400) -> BranchReport:
    """Check a candidate against the maximal-subsolution characterisation (model-free).

    Uses only observed transitions and closed-loop rollouts of the candidate's
    own policy in the environment (no access to ``f`` or ``g``).
    """
    adv = advantages(model, tr, cost, discount)
    res = jnp.sqrt(jnp.mean((adv.actor - adv.critic) ** 2))
    viol = jnp.mean(jax.nn.relu(-adv.critic)) / jnp.mean(tr.cost)
    starts, J = rollout_cost(model, env_params, key, n_starts, horizon, discount)
    V0 = model.value(starts)
    gap = jnp.mean((J - V0) / jnp.maximum(jnp.abs(V0), 0.1))
    return BranchReport(residual_rms=res, subsolution_violation=viol,
                        min_value=jnp.min(adv.value), rollout_gap=gap)
