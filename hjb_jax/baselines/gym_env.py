"""The element task as a gymnasium ``Env``: ``gymnasium.make("hjb_jax/Element-v0", ...)``.

A thin adapter over :func:`hjb_jax.element.env.reset` and
:func:`hjb_jax.baselines.task.env_step` (the same step as the brax face), for any robot
(``robot`` = single_integrator | unicycle | double_integrator, MATH.md section 8):

- state: the robot's relative state ``x`` (d = 2, 3, 4);
- observation: :func:`hjb_jax.baselines.task.observation` of it, float32 (k,): the state
  itself, the unicycle's heading as ``(cos, sin)`` (k = 2, 4, 4);
- action: ``a`` in ``[-1, 1]^2``, applied as ``u = M clip_norm(u_max a, u_max)``
  (the box scaled by ``u_max``, projected onto the disc, mapped into the robot's input ball
  ``u^T R u <= u_max^2``: ``M = I`` but for the unicycle, whose turn rate reaches
  ``u_max / sqrt(r_omega)``);
- reward ``-dt C(x, u)`` with the robot's ``R``; ``terminated`` on contact of the position
  with ``S`` (no further cost) or on leaving the training domain (the disc, or the double
  integrator's relative speed ``speed_max``; extra reward ``-exit_penalty``, by default an
  upper bound of the cost to go, ``hjb_jax.baselines.task.default_exit_penalty``);
  ``truncated`` at ``max_steps``;
- ``info``: ``cost`` (``C(x, u)``), ``contact``, ``left`` and ``state`` (``x``).

``hjb_jax`` registers the id on import. Keyword arguments set the robot (``robot``,
``r_omega``), the element (``kind`` = rectangle | circle | polygon, ``width``, ``height``,
``radius``, ``vertices``, ``velocity``), the cost (``q``, ``r``) and the simulator (``dt``,
``max_steps``, ``domain_radius``, ``u_max``, ``near_fraction``, ``near_band``, ``speed_max``).
A bad value raises ``ConfigError`` (a ``ValueError``) naming the field (``robot``, ``element.radius``).
One jitted step per call: fine for SB3, slow next to the brax face.
"""

from __future__ import annotations

import gymnasium as gym
import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.baselines.task import default_exit_penalty, env_step, observation, observation_spec
from hjb_jax.element import env as envlib

ENV_ID = "hjb_jax/Element-v0"

_reset = jax.jit(envlib.reset)


@jax.jit
def _step(params, x, a, exit_penalty):
    x_next, reward, terminated, left, tr = env_step(params, x, a, exit_penalty)
    return x_next, observation(params, x_next), reward, terminated, left, tr.cost


_reset_obs = jax.jit(lambda params, x: observation(params, x))


def make_params(kind="rectangle", width=4.0, height=2.0, radius=1.0, vertices=None, velocity=(0.0, 0.0),
                q=0.5, r=1.0, dt=0.1, max_steps=100, domain_radius=5.5, u_max=1.0, near_fraction=0.0,
                near_band=1.0, robot="single_integrator", r_omega=0.1, speed_max=1.5) -> envlib.EnvParams:
    """``EnvParams`` of an element task for ``robot`` (``u_bound = u_max``, the cost weight ``r`` times
    the robot's ``R``); raises ``ConfigError`` (a ``ValueError``) naming the field on bad input."""
    from hjb_jax import config as C
    from hjb_jax.config.schema import RobotConfig

    e = C.ElementConfig(kind=kind, width=width, height=height, radius=radius, vertices=vertices,
                        velocity=list(velocity))
    cfg = C.TrainConfig(element=e, cost=C.CostConfig(q=q, r=r), u_max=u_max,
                        robot=RobotConfig(name=robot, r_omega=r_omega),
                        env=C.EnvConfig(dt=dt, max_steps=max_steps, domain_radius=domain_radius,
                                        eval_radius=min(5.0, domain_radius), near_fraction=near_fraction,
                                        near_band=near_band, speed_max=speed_max))
    cfg.model.type = "bspline"  # no model is built; validate refuses the default dense GP for d > 2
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
        self.observation_space = gym.spaces.Box(*_obs_bounds(self.params), dtype=np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self._x = jnp.zeros(self.params.state_dim, jnp.float32)
        self._t = 0

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        key = jax.random.PRNGKey(int(self.np_random.integers(0, 2**31 - 1)))
        self._x = _reset(self.params, key).x
        self._t = 0
        return np.asarray(_reset_obs(self.params, self._x), np.float32), {"state": np.asarray(self._x)}

    def step(self, action):
        a = jnp.asarray(np.asarray(action, np.float32).reshape(2))
        x_next, obs, reward, terminated, left, cost = _step(self.params, self._x, a, self.exit_penalty)
        self._x = x_next
        self._t += 1
        contact, left = bool(terminated), bool(left)
        truncated = (not (contact or left)) and self._t >= self.params.max_steps
        info = {"cost": float(cost), "contact": contact, "left": left, "state": np.asarray(x_next)}
        return np.asarray(obs, np.float32), float(reward), contact or left, truncated, info


def _obs_bounds(params: envlib.EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """``(low, high)`` of the observation (k,): what one step can reach from the training domain.

    Position: the disc grown by two steps of the fastest relative motion (the input bound, the
    element's speed and, for the double integrator, its relative speeds); an angle's
    ``(cos, sin)``: ``[-1, 1]``; a relative velocity: ``speed_max`` grown by two steps of input."""
    robot = params.robot
    dt, u = float(params.dt), float(params.u_bound)
    speed = float(np.linalg.norm(np.asarray(params.dynamics.velocity)))
    vel = [i for i, per in enumerate(robot.periodic) if i >= 2 and not per]
    w_max = float(params.speed_max) + 2 * dt * u if vel else 0.0
    reach = u if not vel else w_max  # the unicycle's |v| <= u_max in its R-ball (R[0, 0] = 1)
    pos = float(params.domain_radius) + 2 * dt * (reach + speed)  # reach of one step
    source, kind = observation_spec(robot)
    high = np.where(kind != 0, 1.0, np.where(source < 2, pos, w_max)).astype(np.float32)
    return -high, high
