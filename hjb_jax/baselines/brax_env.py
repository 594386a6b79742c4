"""The element task as a discrete-time RL environment: a brax ``Env`` face.

A thin adapter over :func:`hjb_jax.env.step` (MATH.md section 7). One step of
``dt`` under the action ``a`` in ``[-1, 1]^2`` (brax PPO's ``tanh`` output):

- input ``u = clip_norm(u_max * a, u_max)``: the box ``[-u_max, u_max]^2`` is
  projected onto the disc ``|u| <= u_max``, the learner's bound;
- reward ``r_k = -dt C(x_k, u_k)`` (Eq. (2));
- *contact* (``x`` enters ``S``) ends the episode with no further cost, so the
  discounted return from ``x`` is minus the discounted cost to go;
- *leaving* the training disc ends the episode with the extra reward
  ``-exit_penalty``. The default (:func:`default_exit_penalty`) is an upper bound
  of the cost to go from any point of the disc, so that fleeing never pays;
- the step limit (``max_steps``) is brax's ``EpisodeWrapper`` truncation.

Observation: the relative position ``x`` (2,). Episodes start from
:func:`hjb_jax.env.reset` (uniform in the disc, with ``near_fraction`` of them in
the band near ``S``). Note that brax's auto-reset restores the first observation
cached for each env slot (shared/NOTES-brax.md); the start distribution is
sampled once per slot.

With ``reward_scaling = 1`` and discounting ``gamma = exp(-lambda dt)`` the
critic ``V_phi`` approximates ``-sum_k gamma^k dt C_k``, the Riemann sum of
Eq. (3): the cost to go is ``V = -V_phi`` (``hjb_jax.models.ppo``).

brax's training loop is not jittable as a whole (it is a Python loop over
jitted epochs); this environment's ``reset``/``step`` are pure and jittable.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from brax.envs.base import Env, State
from jaxtyping import Array, Float

from hjb_jax import env as envlib
from hjb_jax.dynamics import clip_norm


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


class ElementBraxEnv(Env):
    """The element task for brax PPO (``brax.training.agents.ppo.train``).

    Args:
        params: the element task; its ``u_bound`` is the action bound ``u_max``.
        exit_penalty: reward ``-exit_penalty`` when the disc is left
            (``None``: :func:`default_exit_penalty`).
        discount: lambda (only used by the default exit penalty).
    """

    def __init__(self, params: envlib.EnvParams, exit_penalty: float | None = None, discount: float = 0.0):
        self.params = params
        self.exit_penalty = float(default_exit_penalty(params, discount) if exit_penalty is None
                                  else exit_penalty)

    def reset(self, rng: jax.Array) -> State:
        s = envlib.reset(self.params, rng)
        zero = jnp.zeros((), jnp.float32)
        return State(pipeline_state=None, obs=s.x, reward=zero, done=zero,
                     metrics={"contact": zero, "left": zero}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        x_next, reward, terminated, left, _ = env_step(self.params, state.obs, action, self.exit_penalty)
        done = (terminated | left).astype(jnp.float32)
        state.metrics.update(contact=terminated.astype(jnp.float32), left=left.astype(jnp.float32))
        return state.replace(obs=x_next, reward=reward.astype(jnp.float32), done=done)

    @property
    def observation_size(self) -> int:
        return 2

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "hjb_jax"
