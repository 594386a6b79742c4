"""The element task as a gymnasium ``Env``: ``gymnasium.make("hjb_jax/Element-v0", ...)``.

A thin adapter over :func:`hjb_jax.element.env.reset` and
:func:`hjb_jax.baselines.task.env_step` (the same step as the brax face):

- observation: the relative position ``x``, float32 (2,);
- action: ``a`` in ``[-1, 1]^2``, applied as ``u = clip_norm(u_max a, u_max)``
  (the box scaled by ``u_max``, projected onto the learner's disc ``|u| <= u_max``);
- reward ``-dt C(x, u)``; ``terminated`` on contact with ``S`` (no further cost) or
  on leaving the training disc (extra reward ``-exit_penalty``, by default an upper
  bound of the cost to go, ``hjb_jax.baselines.task.default_exit_penalty``); ``truncated`` at
  ``max_steps``;
- ``info``: ``cost`` (``C(x, u)``), ``contact``, ``left``.

``hjb_jax`` registers the id on import. Keyword arguments set the element
(``kind`` = rectangle | circle | polygon, ``width``, ``height``, ``radius``,
``vertices``, ``velocity``), the cost (``q``, ``r``) and the simulator (``dt``,
``max_steps``, ``domain_radius``, ``u_max``, ``near_fraction``, ``near_band``).
One jitted step per call: fine for SB3, slow next to the brax face.
"""

from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.baselines.task import default_exit_penalty, env_step
from hjb_jax.element import env as envlib

ENV_ID = "hjb_jax/Element-v0"

_reset = jax.jit(envlib.reset)


@jax.jit
def _step(params, x, a, exit_penalty):
    x_next, reward, terminated, left, tr = env_step(params, x, a, exit_penalty)
    return x_next, reward, terminated, left, tr.cost


def make_params(kind="rectangle", width=4.0, height=2.0, radius=1.0, vertices=None, velocity=(0.0, 0.0),
                q=0.5, r=1.0, dt=0.1, max_steps=100, domain_radius=5.5, u_max=1.0, near_fraction=0.0,
                near_band=1.0) -> envlib.EnvParams:
    """``EnvParams`` of an element task (``u_bound = u_max``); raises ``ConfigError`` on bad input."""
    from hjb_jax import config as C

    e = C.ElementConfig(kind=kind, width=width, height=height, radius=radius, vertices=vertices,
                        velocity=list(velocity))
    cfg = C.TrainConfig(element=e, cost=C.CostConfig(q=q, r=r), u_max=u_max,
                        env=C.EnvConfig(dt=dt, max_steps=max_steps, domain_radius=domain_radius,
                                        eval_radius=min(5.0, domain_radius), near_fraction=near_fraction,
                                        near_band=near_band))
    C.validate(cfg)
    return C.build_env(cfg, exploring=False)


class ElementGymEnv(gym.Env):
    """One element (goal or obstacle) at the origin of its frame; the agent reaches it.

    Args:
        discount: lambda; only caps the default exit penalty at ``q / lambda``.
        exit_penalty: reward ``-exit_penalty`` on leaving the disc (``None``: default).
        params: the element task itself (``EnvParams``; in-process callers such as SB3 PPO),
            or else
        **kwargs: the task as numbers, see :func:`make_params` (``gymnasium.make``).
    """

    metadata = {"render_modes": []}

    def __init__(self, discount: float = 0.0, exit_penalty: float | None = None, render_mode=None,
                 params: envlib.EnvParams | None = None, **kwargs):
        if params is not None and kwargs:
            raise TypeError(f"ElementGymEnv: pass params or the task's numbers, not both (got {sorted(kwargs)})")
        self.params = make_params(**kwargs) if params is None else params
        self.exit_penalty = float(default_exit_penalty(self.params, discount) if exit_penalty is None
                                  else exit_penalty)
        self.render_mode = render_mode
        speed = float(np.linalg.norm(np.asarray(self.params.dynamics.velocity)))
        dt, u_max = float(self.params.dt), float(self.params.u_bound)
        bound = float(self.params.domain_radius) + 2 * dt * (u_max + speed)  # reach of one step
        self.observation_space = gym.spaces.Box(-bound, bound, (2,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._x = jnp.zeros(2, jnp.float32)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._x = _reset(self.params, key).x
        self._t = 0
        return np.asarray(self._x, np.float32), {}

    def step(self, action):
        a = jnp.asarray(np.asarray(action, np.float32).reshape(2))
        x_next, reward, terminated, left, cost = _step(self.params, self._x, a, self.exit_penalty)
        self._x = x_next
        self._t += 1
        contact, left = bool(terminated), bool(left)
        truncated = (not (contact or left)) and self._t >= self.params.max_steps
        info = {"cost": float(cost), "contact": contact, "left": left}
        return np.asarray(x_next, np.float32), float(reward), contact or left, truncated, info
