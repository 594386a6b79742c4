"""A PPO actor-critic as a ``ValueModel``: brax's (or SB3's) forward pass in jnp.

The arrays are exported from a trained agent (``hjb_jax.baselines.ppo`` /
``hjb_jax.baselines.sb3``); nothing of brax, flax or torch is needed to evaluate
it, and ``grad V`` comes from ``jax.grad`` like every model's.

- observation ``o = (x - obs_mean) / obs_std`` (brax's ``running_statistics.normalize``;
  mean 0 and std 1 when observations were not normalised, as in SB3);
- critic ``V_phi(x) = MLP_v(o)``, hidden layers with ``activation``, a linear output;
- cost to go (Eq. (3)) ``V(x) = -V_phi(x) / reward_scaling``: the reward is
  ``-dt C`` and the discount ``exp(-lambda dt)``, so ``-V_phi`` approximates the
  Riemann sum of the discounted cost (``hjb_jax.baselines.brax_env``);
- actor: ``loc`` = the first two outputs of ``MLP_pi(o)`` (brax's policy head
  also outputs the scale; SB3's action net outputs only the mean). The
  deterministic action is ``tanh(loc)`` (brax, ``squash = "tanh"``) or
  ``clip(loc, -1, 1)`` (SB3, ``squash = "clip"``), and
  ``u*(x) = clip_norm(u_max * action, u_max)``, the environment's own map.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from hjb_jax.element.dynamics import clip_norm
from hjb_jax.models.base import ValueModel

ACTIVATIONS = {"swish": jax.nn.swish, "tanh": jnp.tanh, "relu": jax.nn.relu}


def _mlp(weights, biases, activation, h):
    act = ACTIVATIONS[activation]
    n = len(weights)
    for i, (w, b) in enumerate(zip(weights, biases)):
        h = h @ w + b
        if i < n - 1:
            h = act(h)
    return h


class PPOModel(ValueModel):
    """Critic and deterministic actor of a PPO agent.

    Attributes:
        obs_mean, obs_std: (2,) observation normaliser.
        value_w, value_b: tuples of (n_in, n_out) kernels and (n_out,) biases; last is (h, 1).
        policy_w, policy_b: the same for the policy; the last layer has 2 or 4 outputs.
        u_max: input bound.
        reward_scaling: the reward was multiplied by it in training.
        activation: ``swish`` | ``tanh`` | ``relu`` (static).
        squash: ``tanh`` (brax) or ``clip`` (SB3) (static).
    """

    obs_mean: Float[Array, " 2"]
    obs_std: Float[Array, " 2"]
    value_w: tuple
    value_b: tuple
    policy_w: tuple
    policy_b: tuple
    u_max: Float[Array, ""]
    reward_scaling: Float[Array, ""]
    activation: str = eqx.field(static=True, default="swish")
    squash: str = eqx.field(static=True, default="tanh")

    def __init__(self, obs_mean, obs_std, value_w, value_b, policy_w, policy_b, u_max,
                 reward_scaling=1.0, activation="swish", squash="tanh"):
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        self.obs_mean, self.obs_std = f(obs_mean), f(obs_std)
        self.value_w, self.value_b = tuple(map(f, value_w)), tuple(map(f, value_b))
        self.policy_w, self.policy_b = tuple(map(f, policy_w)), tuple(map(f, policy_b))
        self.u_max = f(u_max)
        self.reward_scaling = f(reward_scaling)
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {', '.join(ACTIVATIONS)} (got {activation!r})")
        if squash not in ("tanh", "clip"):
            raise ValueError(f"squash must be 'tanh' or 'clip' (got {squash!r})")
        self.activation, self.squash = activation, squash

    @classmethod
    def skeleton(cls, policy_sizes, value_sizes, activation="swish", squash="tanh"):
        """Zeros with the layer sizes ``[2, h1, ..., out]`` (for loading)."""
        z = lambda sizes: ([np.zeros((a, b), np.float32) for a, b in zip(sizes[:-1], sizes[1:])],  # noqa: E731
                           [np.zeros((b,), np.float32) for b in sizes[1:]])
        vw, vb = z(value_sizes)
        pw, pb = z(policy_sizes)
        return cls(np.zeros(2), np.ones(2), vw, vb, pw, pb, 1.0, 1.0, activation, squash)

    @property
    def policy_sizes(self) -> list[int]:
        return [int(self.policy_w[0].shape[0])] + [int(w.shape[1]) for w in self.policy_w]

    @property
    def value_sizes(self) -> list[int]:
        return [int(self.value_w[0].shape[0])] + [int(w.shape[1]) for w in self.value_w]

    def _obs(self, x):
        return (x - self.obs_mean) / self.obs_std

    def critic1(self, x: Float[Array, " 2"]) -> Float[Array, ""]:
        """The PPO critic ``V_phi`` (a return: minus a cost)."""
        return _mlp(self.value_w, self.value_b, self.activation, self._obs(x))[0]

    def value1(self, x):
        return -self.critic1(x) / self.reward_scaling

    def policy1(self, x):
        loc = _mlp(self.policy_w, self.policy_b, self.activation, self._obs(x))[:2]
        a = jnp.tanh(loc) if self.squash == "tanh" else jnp.clip(loc, -1.0, 1.0)
        return clip_norm(self.u_max * a, self.u_max)

