"""A PPO actor-critic as a ``ValueModel``: brax's (or SB3's) forward pass in jnp.

The arrays are exported from a trained agent (``hjb_jax.baselines.ppo`` /
``hjb_jax.baselines.sb3``); nothing of brax, flax or torch is needed to evaluate
it, and ``grad V`` comes from ``jax.grad`` like every model's.

- observation ``o = (phi(x) - obs_mean) / obs_std`` (brax's ``running_statistics.normalize``;
  mean 0 and std 1 when observations were not normalised, as in SB3), where ``phi`` is the
  environment's own observation of the state (:func:`observe`): each coordinate as it is,
  an angle (a periodic coordinate, the unicycle's heading) as ``(cos, sin)``. The model takes
  the robot's state ``x`` (d,) and applies ``phi`` itself, so its ``value``/``policy`` take
  ``(N, d)`` states like every model's;
- critic ``V_phi(x) = MLP_v(o)``, hidden layers with ``activation``, a linear output;
- cost to go (Eq. (3)) ``V(x) = -V_phi(x) / reward_scaling``: the reward is
  ``-dt C`` and the discount ``exp(-lambda dt)``, so ``-V_phi`` approximates the
  Riemann sum of the discounted cost (``hjb_jax.baselines.brax_env``);
- actor: ``loc`` = the first two outputs of ``MLP_pi(o)`` (brax's policy head
  also outputs the scale; SB3's action net outputs only the mean). The
  deterministic action is ``tanh(loc)`` (brax, ``squash = "tanh"``) or
  ``clip(loc, -1, 1)`` (SB3, ``squash = "clip"``), and
  ``u*(x) = M clip_norm(u_max * action, u_max)``, the environment's own map
  (``hjb_jax.baselines.task.action_to_input``): ``M = I`` for a robot with ``R = I``, else
  ``M = L^{-T}`` with ``R = L L^T``, so that ``u*^T R u* <= u_max^2`` (the robot's input ball).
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


# The kinds of observation coordinate (``obs_kind``): the state coordinate itself, its cosine, its sine.
RAW, COS, SIN = 0, 1, 2


def observation_layout(periodic) -> tuple[np.ndarray, np.ndarray]:
    """``(source, kind)``, each (k,) float32: the observation of a state with these periodic flags.

    Coordinate ``i`` of the state gives one observation coordinate ``x_i`` when it is not periodic,
    and two, ``(cos x_i, sin x_i)``, when it is (an angle): the unicycle's ``(p, theta)`` is
    observed as ``(p, cos theta, sin theta)`` (k = 4). The layout is stored as float arrays (the
    kind and the state index per observation coordinate) so that it travels with a saved model.
    """
    src, kind = [], []
    for i, per in enumerate(periodic):
        if per:
            src += [i, i]
            kind += [COS, SIN]
        else:
            src.append(i)
            kind.append(RAW)
    return np.asarray(src, np.float32), np.asarray(kind, np.float32)


def observe(x: Float[Array, "... d"], source: Float[Array, " k"], kind: Float[Array, " k"]) -> Float[Array, "... k"]:
    """The observation ``phi(x)`` of :func:`observation_layout`'s ``(source, kind)``, (..., k)."""
    xs = jnp.take(x, source.astype(jnp.int32), axis=-1)
    k = kind.astype(jnp.int32)
    return jnp.where(k == RAW, xs, jnp.where(k == COS, jnp.cos(xs), jnp.sin(xs)))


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
        obs_mean, obs_std: (k,) observation normaliser.
        obs_source, obs_kind: (k,) the observation of a state (:func:`observation_layout`;
            the identity for a state without periodic coordinates).
        input_map: (2, 2) ``M``: the input is ``M`` times the action scaled into the disc.
        value_w, value_b: tuples of (n_in, n_out) kernels and (n_out,) biases; last is (h, 1).
        policy_w, policy_b: the same for the policy; the last layer has 2 or 4 outputs.
        u_max: input bound.
        reward_scaling: the reward was multiplied by it in training.
        activation: ``swish`` | ``tanh`` | ``relu`` (static).
        squash: ``tanh`` (brax) or ``clip`` (SB3) (static).
    """

    obs_mean: Float[Array, " k"]
    obs_std: Float[Array, " k"]
    obs_source: Float[Array, " k"]
    obs_kind: Float[Array, " k"]
    input_map: Float[Array, "2 2"]
    value_w: tuple
    value_b: tuple
    policy_w: tuple
    policy_b: tuple
    u_max: Float[Array, ""]
    reward_scaling: Float[Array, ""]
    activation: str = eqx.field(static=True, default="swish")
    squash: str = eqx.field(static=True, default="tanh")

    def __init__(self, obs_mean, obs_std, value_w, value_b, policy_w, policy_b, u_max,
                 reward_scaling=1.0, activation="swish", squash="tanh", obs_source=None, obs_kind=None,
                 input_map=None):
        f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        self.obs_mean, self.obs_std = f(obs_mean), f(obs_std)
        k = int(self.obs_mean.shape[0])
        self.obs_source = f(np.arange(k) if obs_source is None else obs_source)
        self.obs_kind = f(np.zeros(k) if obs_kind is None else obs_kind)
        self.input_map = f(np.eye(2) if input_map is None else input_map)
        if self.obs_source.shape != (k,) or self.obs_kind.shape != (k,):
            raise ValueError(f"obs_source and obs_kind must have the shape of obs_mean ({k},) "
                             f"(got {self.obs_source.shape} and {self.obs_kind.shape})")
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
        """Zeros with the layer sizes ``[k, h1, ..., out]`` (for loading; ``k`` the observation size,
        whose layout and the input map are arrays and are read with the weights)."""
        z = lambda sizes: ([np.zeros((a, b), np.float32) for a, b in zip(sizes[:-1], sizes[1:])],  # noqa: E731
                           [np.zeros((b,), np.float32) for b in sizes[1:]])
        vw, vb = z(value_sizes)
        pw, pb = z(policy_sizes)
        k = int(value_sizes[0])
        return cls(np.zeros(k), np.ones(k), vw, vb, pw, pb, 1.0, 1.0, activation, squash)

    @property
    def policy_sizes(self) -> list[int]:
        return [int(self.policy_w[0].shape[0])] + [int(w.shape[1]) for w in self.policy_w]

    @property
    def value_sizes(self) -> list[int]:
        return [int(self.value_w[0].shape[0])] + [int(w.shape[1]) for w in self.value_w]

    def _obs(self, x):
        return (observe(x, self.obs_source, self.obs_kind) - self.obs_mean) / self.obs_std

    def critic1(self, x: Float[Array, " d"]) -> Float[Array, ""]:
        """The PPO critic ``V_phi`` (a return: minus a cost)."""
        return _mlp(self.value_w, self.value_b, self.activation, self._obs(x))[0]

    def value1(self, x):
        return -self.critic1(x) / self.reward_scaling

    def policy1(self, x):
        loc = _mlp(self.policy_w, self.policy_b, self.activation, self._obs(x))[:2]
        a = jnp.tanh(loc) if self.squash == "tanh" else jnp.clip(loc, -1.0, 1.0)
        return self.input_map @ clip_norm(self.u_max * a, self.u_max)

