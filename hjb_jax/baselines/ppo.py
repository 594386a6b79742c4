"""brax PPO on the element task (MATH.md section 7), exported as a ``PPOModel``.

``train_ppo`` runs ``brax.training.agents.ppo.train`` (unpatched) on
:class:`hjb_jax.baselines.brax_env.ElementBraxEnv` and returns the model plus a
history in the shape ``hjb_jax.runs.pipeline.run`` expects (``train_seconds``,
``env_steps``, per-checkpoint arrays). Not jittable as a whole: brax's loop is
Python over jitted epochs. At each of brax's evaluation points the hook
``policy_params_fn`` exports the current networks and, when an exact reference
exists, records the policy cosine and V error on the evaluation grid, with the
wall time since ``train()`` was called (compilation included).

Discounting: ``gamma = exp(-lambda dt)`` when ``lambda > 0`` (0.99005 for
lambda = 0.1, dt = 0.1), else 0.99 (``trainer.ppo.discounting`` overrides).
With reward ``-dt C`` the critic is then minus the discounted cost to go.
"""

from __future__ import annotations

import functools
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax import config as C
from hjb_jax.baselines.task import input_map, observation_spec
from hjb_jax.element import env as envlib
from hjb_jax.element.robots import Robot, SingleIntegrator
from hjb_jax.models.ppo import PPOModel


def discounting(p: C.PPOConfig, discount: float, dt: float) -> float:
    """brax's ``discounting``: ``exp(-lambda dt)``, 0.99 when lambda = 0, or ``p.discounting`` when set."""
    if p.discounting is not None:
        return float(p.discounting)
    lam = float(discount)
    return math.exp(-lam * dt) if lam > 0 else 0.99


def _layers(variables) -> tuple[list, list]:
    """Kernels and biases of a brax ``MLP`` (flax variables ``{'params': {'hidden_i': ...}}``)."""
    p = variables["params"] if "params" in variables else variables
    names = sorted(p, key=lambda k: int(k.split("_")[-1]))
    return [np.asarray(p[n]["kernel"]) for n in names], [np.asarray(p[n]["bias"]) for n in names]


def robot_layout(robot: Robot | None) -> dict:
    """The ``PPOModel`` keywords that make it observe and act like the env of ``robot``: the
    observation layout (``obs_source``, ``obs_kind``; an angle as ``(cos, sin)``) and the input map
    into the robot's input ball. ``None``: the single integrator."""
    robot = SingleIntegrator() if robot is None else robot
    source, kind = observation_spec(robot)
    return {"obs_source": source, "obs_kind": kind, "input_map": np.asarray(input_map(robot))}


def export_brax(params, u_max: float, reward_scaling: float, activation: str,
                normalize_observations: bool, robot: Robot | None = None) -> PPOModel:
    """A ``PPOModel`` from brax's ``(normalizer_params, policy_params, value_params)``, trained on the
    env of ``robot`` (``None``: the single integrator); it takes the robot's states (N, d)."""
    norm, pol, val = params
    layout = robot_layout(robot)
    if normalize_observations:
        mean, std = np.asarray(norm.mean), np.asarray(norm.std)
    else:
        k = layout["obs_source"].shape[0]
        mean, std = np.zeros(k, np.float32), np.ones(k, np.float32)
    vw, vb = _layers(val)
    pw, pb = _layers(pol)
    return PPOModel(mean, std, vw, vb, pw, pb, u_max, reward_scaling, activation, "tanh", **layout)


def checkpoint_metrics(model, refgrid, robot: Robot | None = None) -> dict[str, float]:
    """Policy cosine / vector error and V error of ``model`` on the reference grid; the policy is
    compared in the scaled inputs ``R^(1/2) u`` of ``robot`` (as ``metrics.json`` does for robots)."""
    from hjb_jax.reference.exact import metrics

    if refgrid is None:
        return {}
    grid, Vr, ur = refgrid
    u = model.policy(grid)
    if robot is not None and not envlib._euclidean(robot):
        L = jnp.linalg.cholesky(robot.R).T
        u, ur = u @ L.T, ur @ L.T
    m = metrics(model.value(grid), u, Vr, ur)
    return {k: float(m[k]) for k in ("policy_cosine", "policy_rel_error", "value_rel_rmse")}


def train_ppo(p: C.PPOConfig, env_params: envlib.EnvParams, discount: float, seed: int, refgrid=None,
              progress: bool = True):
    """Train brax PPO on the element task; returns ``(PPOModel, history)``.

    Args:
        p: ``trainer.ppo``: brax's arguments.
        env_params: the element task for any robot, with ``u_bound = u_max`` (or
            ``trainer.ppo.action_bound``); the model takes that robot's states (N, d).
        discount: lambda (the reward's discounting, see :func:`discounting`).
        seed: brax's seed.
        progress: print one line per brax evaluation point.
        refgrid: ``(grid, V_ref, u_ref)`` for the checkpoint metrics, or ``None`` (no
            reference: ``hjb_jax.reference.choice.Reference.on_grid``).

    Returns:
        ``(model, hist)``; ``hist`` has ``train_seconds``, ``env_steps`` and arrays per
        checkpoint: ``step``, ``walltime``, ``eval_return``, ``loss`` (brax's total loss,
        NaN at step 0), ``policy_cosine``, ``value_rel_rmse`` (NaN without reference).
    """
    from brax.training.agents.ppo import networks as ppo_networks
    from brax.training.agents.ppo import train as ppo

    from hjb_jax.baselines.brax_env import ElementBraxEnv
    from hjb_jax.models.ppo import ACTIVATIONS

    C.validate_ppo(p)
    env = ElementBraxEnv(env_params, p.exit_penalty, float(discount))
    factory = functools.partial(ppo_networks.make_ppo_networks,
                                policy_hidden_layer_sizes=tuple(p.policy_hidden),
                                value_hidden_layer_sizes=tuple(p.value_hidden),
                                activation=ACTIVATIONS[p.activation])
    u_max = float(env_params.u_bound)
    robot = env_params.robot
    rows: dict[int, dict] = {}  # by env step; brax calls the two hooks in either order
    t0 = [time.perf_counter()]

    def row(step):
        return rows.setdefault(int(step), {"step": int(step)})

    def report(r):
        if progress and "eval_return" in r and "walltime" in r:
            print(f"[ppo] step {r['step']:>9,d}  {r['walltime']:6.1f} s  eval return "
                  f"{r['eval_return']:8.3f}  policy cosine {r.get('policy_cosine', float('nan')):.3f}",
                  flush=True)

    def on_params(step, make_policy, params):
        model = export_brax(params, u_max, p.reward_scaling, p.activation, p.normalize_observations, robot)
        r = row(step)
        r.update(walltime=time.perf_counter() - t0[0], **checkpoint_metrics(model, refgrid, robot))
        report(r)

    def on_progress(step, metrics):
        r = row(step)
        r.update(eval_return=float(metrics.get("eval/episode_reward", np.nan)),
                 loss=float(metrics.get("training/total_loss", np.nan)))
        report(r)

    t0[0] = time.perf_counter()
    make_policy, params, _ = ppo.train(
        environment=env, num_timesteps=p.num_timesteps, episode_length=int(env_params.max_steps),
        num_envs=p.num_envs, batch_size=p.batch_size, num_minibatches=p.num_minibatches,
        unroll_length=p.unroll_length, num_updates_per_batch=p.num_updates_per_batch,
        learning_rate=p.learning_rate, entropy_cost=p.entropy_cost,
        discounting=discounting(p, discount, float(env_params.dt)),
        gae_lambda=p.gae_lambda, clipping_epsilon=p.clipping_epsilon, reward_scaling=p.reward_scaling,
        normalize_observations=p.normalize_observations, network_factory=factory, seed=seed,
        num_evals=p.num_evals, num_eval_envs=128, deterministic_eval=True,
        progress_fn=on_progress, policy_params_fn=on_params)
    jax.block_until_ready(params)
    train_seconds = time.perf_counter() - t0[0]
    model = export_brax(params, u_max, p.reward_scaling, p.activation, p.normalize_observations, robot)
    rows = [rows[k] for k in sorted(rows)]
    hist = {"train_seconds": train_seconds, "env_steps": int(rows[-1]["step"] if rows else p.num_timesteps)}
    for k in ("step", "walltime", "eval_return", "loss", "policy_cosine", "policy_rel_error",
              "value_rel_rmse"):
        hist[k] = np.asarray([r.get(k, np.nan) for r in rows], np.float64)
    return model, hist


def time_to_cosine(hist: dict, target: float = 0.95) -> tuple[float, int] | None:
    """``(wall seconds, env steps)`` at the first checkpoint with ``policy_cosine >= target``, or None."""
    cos = np.asarray(hist.get("policy_cosine", []))
    hit = np.flatnonzero(cos >= target)
    if hit.size == 0:
        return None
    i = int(hit[0])
    return float(hist["walltime"][i]), int(hist["step"][i])

