"""The element task as a discrete-time RL environment: a brax ``Env`` face.

A thin adapter over :func:`hjb_jax.element.env.step` (MATH.md section 7) for any robot of
``params`` (MATH.md section 8): the state is the robot's relative state ``x`` (d,). One step of
``dt`` under the action ``a`` in ``[-1, 1]^2`` (brax PPO's ``tanh`` output):

- input ``u = M clip_norm(u_max * a, u_max)``: the box ``[-u_max, u_max]^2`` is
  projected onto the disc and mapped into the robot's input ball ``u^T R u <= u_max^2``
  (``M = I`` for the single and double integrators; :func:`hjb_jax.baselines.task.action_to_input`);
- reward ``r_k = -dt C(x_k, u_k)`` (Eq. (2), with the robot's ``R``);
- *contact* (the position enters ``S``) ends the episode with no further cost, so the
  discounted return from ``x`` is minus the discounted cost to go;
- *leaving* the training domain (the position leaves the disc, or the double integrator's
  relative speed leaves ``speed_max``) ends the episode with the extra reward
  ``-exit_penalty``. The default (:func:`default_exit_penalty`) is an upper bound
  of the cost to go from any point of the domain, so that fleeing never pays;
- the step limit (``max_steps``) is brax's ``EpisodeWrapper`` truncation.

Observation: :func:`hjb_jax.baselines.task.observation` of the state, (k,): the state itself,
the unicycle's heading as ``(cos, sin)`` (k = 2, 4, 4 for the single integrator, unicycle and
double integrator). Where the observation is the state itself (no angle to encode) the state is
``State.obs`` and ``pipeline_state`` is ``None``; otherwise the state rides in
``State.pipeline_state`` (brax's auto-reset restores it with the first observation). Episodes
start from :func:`hjb_jax.element.env.reset` (uniform in the disc, with ``near_fraction`` of them
in the band near ``S``; headings uniform, relative velocities uniform in the ball). Note that
brax's auto-reset restores the first observation cached for each env slot (shared/NOTES-brax.md);
the start distribution is sampled once per slot.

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

from hjb_jax.baselines.task import action_to_input, default_exit_penalty, env_step, observation, observation_spec
from hjb_jax.element import env as envlib

__all__ = ["ElementBraxEnv", "action_to_input", "default_exit_penalty", "env_step", "observation"]


class ElementBraxEnv(Env):
    """The element task for brax PPO (``brax.training.agents.ppo.train``).

    Args:
        params: the element task for any robot; its ``u_bound`` is the action bound ``u_max``
            (its ``u_center`` must be 0, as in ``build_env(cfg, exploring=False)``).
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
        return State(pipeline_state=self._carry(s.x), obs=observation(self.params, s.x), reward=zero,
                     done=zero, metrics={"contact": zero, "left": zero}, info={})

    def step(self, state: State, action: jax.Array) -> State:
        x = state.obs if self._carry(state.obs) is None else state.pipeline_state
        x_next, reward, terminated, left, _ = env_step(self.params, x, action, self.exit_penalty)
        done = (terminated | left).astype(jnp.float32)
        state.metrics.update(contact=terminated.astype(jnp.float32), left=left.astype(jnp.float32))
        return state.replace(pipeline_state=self._carry(x_next), obs=observation(self.params, x_next),
                             reward=reward.astype(jnp.float32), done=done)

    def _carry(self, x):
        """What ``pipeline_state`` holds: the state when the observation encodes it, else ``None``."""
        return x if any(self.params.robot.periodic) else None

    @property
    def observation_size(self) -> int:
        return int(observation_spec(self.params.robot)[0].shape[0])

    @property
    def action_size(self) -> int:
        return 2

    @property
    def backend(self) -> str:
        return "hjb_jax"
