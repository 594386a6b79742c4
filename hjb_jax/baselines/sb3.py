"""Stable-Baselines3 PPO (the paper's baseline) on the gymnasium face, exported as a ``PPOModel``.

Needs the ``[sb3]`` extra (``stable-baselines3``, ``torch==2.13.0``). The agent is
SB3's ``MlpPolicy`` with separate policy and value MLPs (``trainer.ppo.policy_hidden``
/ ``value_hidden``, ``activation`` tanh or relu) and no observation normalisation.
Its arrays are copied into a :class:`hjb_jax.models.ppo.PPOModel` (torch
``Linear`` weights transposed; the mean action is ``clip(action_net(.), -1, 1)``,
as SB3 clips actions to the ``Box``); the primitive holds no pickle.

``trainer.ppo`` maps to SB3's arguments as: ``num_envs`` -> ``n_envs`` (a
``DummyVecEnv``), ``unroll_length`` -> ``n_steps``, ``num_minibatches`` ->
``batch_size = n_envs * n_steps / num_minibatches``, ``num_updates_per_batch`` ->
``n_epochs``, ``learning_rate``, ``entropy_cost`` -> ``ent_coef``, ``discounting`` ->
``gamma``, ``gae_lambda``, ``clipping_epsilon`` -> ``clip_range``. Not jittable:
SB3 steps one gymnasium env at a time (one jitted ``env_step`` per step).
"""

from __future__ import annotations

import time

import numpy as np

from hjb_jax import config as C
from hjb_jax.element import env as envlib
from hjb_jax.models.ppo import PPOModel


def _linears(seq) -> list:
    import torch

    return [m for m in seq.modules() if isinstance(m, torch.nn.Linear)]


def export_sb3(model, u_max: float, activation: str, robot=None) -> PPOModel:
    """A ``PPOModel`` from an SB3 ``PPO`` with an ``MlpPolicy`` (separate pi / vf nets), trained on
    the gymnasium env of ``robot`` (``None``: the single integrator)."""
    from hjb_jax.baselines.ppo import robot_layout

    pol = model.policy
    pi = _linears(pol.mlp_extractor.policy_net) + [pol.action_net]
    vf = _linears(pol.mlp_extractor.value_net) + [pol.value_net]
    w = lambda layers: [lin.weight.detach().cpu().numpy().T for lin in layers]  # noqa: E731
    b = lambda layers: [lin.bias.detach().cpu().numpy() for lin in layers]  # noqa: E731
    layout = robot_layout(robot)
    k = layout["obs_source"].shape[0]
    return PPOModel(np.zeros(k), np.ones(k), w(vf), b(vf), w(pi), b(pi), u_max, 1.0, activation, "clip",
                    **layout)


def train_sb3(p: C.PPOConfig, env_params: envlib.EnvParams, discount: float, seed: int, refgrid=None,
              progress: bool = True):
    """Train SB3 PPO on the gymnasium face of ``env_params``; returns ``(PPOModel, history)`` with the
    arguments and history of ``hjb_jax.baselines.ppo.train_ppo``."""
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.env_util import make_vec_env

    from hjb_jax.baselines.gym_env import ElementGymEnv
    from hjb_jax.baselines.ppo import checkpoint_metrics, discounting

    C.validate_ppo(p, sb3=True)
    torch.manual_seed(seed)
    venv = make_vec_env(ElementGymEnv, n_envs=p.num_envs, seed=seed,
                        env_kwargs={"params": env_params, "discount": float(discount), "exit_penalty": p.exit_penalty})
    n_batch = p.num_envs * p.unroll_length
    act = {"tanh": torch.nn.Tanh, "relu": torch.nn.ReLU}[p.activation]
    agent = PPO("MlpPolicy", venv, n_steps=p.unroll_length, batch_size=max(1, n_batch // p.num_minibatches),
                n_epochs=p.num_updates_per_batch, learning_rate=p.learning_rate, ent_coef=p.entropy_cost,
                gamma=discounting(p, discount, float(env_params.dt)), gae_lambda=p.gae_lambda,
                clip_range=p.clipping_epsilon,
                policy_kwargs={"net_arch": {"pi": list(p.policy_hidden), "vf": list(p.value_hidden)},
                               "activation_fn": act},
                seed=seed, device="cpu", verbose=0)
    u_max = float(env_params.u_bound)
    robot = env_params.robot
    rows: list[dict] = []
    every = max(n_batch, p.num_timesteps // p.num_evals)
    t0 = time.perf_counter()

    class Checkpoints(BaseCallback):
        def __init__(self):
            super().__init__()
            self.next = 0

        def _on_step(self) -> bool:
            return True

        def _on_rollout_start(self) -> None:
            if self.num_timesteps >= self.next:
                self.next += every
                m = checkpoint_metrics(export_sb3(self.model, u_max, p.activation, robot), refgrid, robot)
                ep = [e["r"] for e in self.model.ep_info_buffer] if self.model.ep_info_buffer else []
                r = {"step": int(self.num_timesteps), "walltime": time.perf_counter() - t0,
                     "eval_return": float(np.mean(ep)) if ep else np.nan, "loss": np.nan, **m}
                rows.append(r)
                if progress:
                    print(f"[sb3] step {r['step']:>9,d}  {r['walltime']:6.1f} s  train return "
                          f"{r['eval_return']:8.3f}  policy cosine {r.get('policy_cosine', np.nan):.3f}",
                          flush=True)

    agent.learn(total_timesteps=p.num_timesteps, callback=Checkpoints())
    train_seconds = time.perf_counter() - t0
    model = export_sb3(agent, u_max, p.activation, robot)
    rows.append({"step": int(agent.num_timesteps), "walltime": train_seconds, "loss": np.nan,
                 **checkpoint_metrics(model, refgrid, robot)})
    hist = {"train_seconds": train_seconds, "env_steps": int(agent.num_timesteps)}
    for k in ("step", "walltime", "eval_return", "loss", "policy_cosine", "policy_rel_error",
              "value_rel_rmse"):
        hist[k] = np.asarray([r.get(k, np.nan) for r in rows], np.float64)
    return model, hist
