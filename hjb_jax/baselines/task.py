"""The discrete-time RL version of the element task, shared by the brax and gymnasium faces.

See ``hjb_jax.baselines.brax_env`` for the reward and termination rules (MATH.md
section 7). No brax import here: the gymnasium face needs only this module.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from hjb_jax.element import env as envlib
from hjb_jax.element.dynamics import clip_norm


def default_exit_penalty(params: envlib.EnvParams, discount: float = 0.0) -> float:
    """An upper bound of the cost to go from the training disc: ``(s + |v|) 2 R``.

    ``s = sqrt(|v|^2 + 2q)`` is the optimal relative speed of Eq. (9), and
    ``F(w) = s|w| + v.w <= (s + |v|)|w|`` with ``|w| <= 2R`` for targets in the
    disc of radius ``R``. With ``lambda > 0`` it is capped at ``q / lambda``,
    the cost of never arriving (Eq. (8)). Assumes ``R = r I``, ``u_c = 0``, constant ``q``.
    """
    import numpy as np

    v = float(np.linalg.norm(np.asarray(params.dynamics.velocity)))
    q = float(params.cost.q)
    bound = (np.sqrt(v**2 + 2 * q) + v) * 2 * float(params.domain_radius)
    if discount > 0 and q > 0:
        bound = min(bound, q / discount)
    return float(bound)


def action_to_input(a: Float[Array, "... 2"], u_max) -> Float[Array, "... 2"]:
    """``[-1, 1]^2 -> |u| <= u_max``: scale the box by ``u_max``, project onto the disc."""
    return clip_norm(u_max * jnp.clip(a, -1.0, 1.0), u_max)


def env_step(params: envlib.EnvParams, x: Float[Array, " 2"], a: Float[Array, " 2"], exit_penalty):
    """One RL step from position ``x``: ``(x_next, reward, terminated, left, transition)``.

    ``terminated``: contact with ``S``; ``left``: ``x_next`` left the training disc.
    Both end the episode (the step limit is not tested here).
    """
    u = action_to_input(a, params.u_bound)
    st = envlib.EnvState(x=x, t=jnp.zeros((), jnp.int32), key=jax.random.PRNGKey(0))
    nxt, tr = envlib.step(params, st, u)
    left = (~tr.terminated) & (jnp.linalg.norm(nxt.x) > params.domain_radius)
    reward = -params.dt * tr.cost - jnp.where(left, exit_penalty, 0.0)
    return nxt.x, reward, tr.terminated, left, tr
