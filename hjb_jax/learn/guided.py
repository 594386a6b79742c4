"""Uncertainty-guided exploration (``env.start=uncertainty``, issue 16 item 3).

The budget of one uniform epoch (``n_envs`` episodes of ``n_steps``) is spent in ``rounds``:

1. round 0 starts its episodes from the simulator's own draw (:func:`hjb_jax.element.env.sample_state`);
2. after each round the maximal subsolution is fitted on *every* transition so far, and its
   posterior (:mod:`hjb_jax.learn.posterior`) gives ``sigma_V``;
3. the next round starts a ``1 - uniform`` share of its episodes at states drawn from a pool of
   ``pool`` candidates per episode (the simulator's draw, so outside ``S`` and inside the
   disc), each with probability proportional to ``sigma_V(x)^power`` (without replacement,
   Gumbel top-k); the rest keep the simulator's draw, so no region is ever starved.

The episodes themselves are the same exploration as uniform starts (the same inputs, and an
episode that ends restarts from the simulator's draw): only where they begin changes. The
posterior that guides a round reads that round's training transitions as its held-out set (the
noise model's residuals): the guidance then spends no transition outside the budget. The
trained model is the maximal subsolution on the union of all rounds, as one uniform epoch of the
same budget is on its batch; ``env_steps`` counts every transition of every round.

Each round's fit sees more rows than the last, so each compiles once (``rounds`` programs).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp

from hjb_jax.element import env as envlib


@dataclass
class GuidedSettings:
    """``env.start=uncertainty`` (``env.start_*``).

    Attributes:
        rounds: rounds the budget is split into (>= 2; round 0 starts uniformly).
        pool: candidate start states per episode of a guided round.
        power: starts are drawn with probability proportional to ``sigma_V^power``.
        uniform: share of a guided round's episodes that keep the simulator's own start draw.
    """

    rounds: int = 4
    pool: int = 8
    power: float = 2.0
    uniform: float = 0.25


def round_sizes(n_envs: int, rounds: int) -> list[int]:
    """Episodes per round: ``n_envs // rounds`` each, the remainder in round 0 (sum ``n_envs``)."""
    if rounds < 2:
        raise ValueError(f"env.start_rounds must be >= 2 (got {rounds})")
    if n_envs < rounds:
        raise ValueError(f"env.start_rounds={rounds} needs at least as many episodes (trainer.n_envs={n_envs})")
    e = n_envs // rounds
    return [n_envs - (rounds - 1) * e] + [e] * (rounds - 1)


def pick_starts(key, candidates, score, n: int, power: float):
    """``n`` of ``candidates`` (P, d), drawn without replacement with probability proportional to
    ``score^power`` (P,) (Gumbel top-k): (n, d). A zero or non-finite score is never preferred."""
    logit = power * jnp.log(jnp.maximum(jnp.where(jnp.isfinite(score), score, 0.0), 1e-30))
    g = jax.random.gumbel(key, score.shape, logit.dtype)
    _, idx = jax.lax.top_k(logit + g, n)
    return candidates[idx]


@eqx.filter_jit
def _guided_starts(env, prim_std, key, n: int, n_guided: int, pool: int, power: float):
    """The start states of one guided round, (n, d), and the mean ``sigma_V`` of the guided starts
    and of their candidate pool. ``prim_std`` maps states (N, d) -> sigma_V (N,)."""
    k_pool, k_pick, k_uni = jax.random.split(key, 3)
    cand = jax.vmap(envlib.sample_state, (None, 0))(env, jax.random.split(k_pool, pool * n_guided))
    sd = prim_std(cand)
    chosen = pick_starts(k_pick, cand, sd, n_guided, power)
    uni = _uniform_starts(env, k_uni, n - n_guided)
    return jnp.concatenate([chosen, uni]), jnp.mean(prim_std(chosen)), jnp.mean(sd)


@eqx.filter_jit
def _uniform_starts(env, key, n: int):
    return jax.vmap(envlib.sample_state, (None, 0))(env, jax.random.split(key, n))


@eqx.filter_jit
def _rollout(env, key, starts, n_steps: int, n: int):
    return envlib.rollout_explore(env, key, n, n_steps, starts=starts)


@eqx.filter_jit
def _fit(rule, model, data, task):
    model, _, info = rule.update(model, rule.init(model), envlib.flatten(data), task, jnp.int32(0))
    return model, info


def train_guided(env, model, rule, task, posterior_settings, g: GuidedSettings, *, n_envs: int,
                 n_steps: int, seed: int = 0, progress: bool = True):
    """Train ``model`` by uncertainty-guided rounds (see the module docstring).

    Args:
        env: the exploration task; ``model``, ``rule`` (the maximal subsolution), ``task``.
        posterior_settings: :class:`hjb_jax.learn.posterior.PosteriorSettings` of the guiding posteriors.
        g: the rounds' settings.
        n_envs, n_steps: the budget, as for one uniform epoch.
        seed: round ``r`` draws from ``split(PRNGKey(seed), rounds)[r]``.

    Returns:
        ``(model, history, data)``: the model fitted on every transition; per-round diagnostics
        (NumPy arrays of length ``rounds``: ``round_env_steps``, ``round_guided``, the mean
        ``sigma_V`` of a round's guided starts ``start_sigma`` and of their pool ``pool_sigma``
        (NaN in round 0), the QP's), with
        ``train_seconds`` and ``env_steps``; ``data`` the union of the rounds' transitions,
        leading shape ``(n_steps, n_envs)``.
    """
    import numpy as np
    from tqdm.auto import tqdm

    from hjb_jax.learn.posterior import fit_posterior

    sizes = round_sizes(n_envs, g.rounds)
    keys = jax.random.split(jax.random.PRNGKey(seed), g.rounds)
    t0 = time.perf_counter()
    data, hist = None, {}
    bar = tqdm(total=g.rounds, disable=not progress, desc="guided", unit="round")
    try:
        for r, n in enumerate(sizes):
            k_start, k_roll = jax.random.split(keys[r])
            n_guided, sd_start, sd_pool = 0, np.nan, np.nan
            if r == 0:  # the simulator's draw (passed as starts: one rollout program for every round)
                starts = _uniform_starts(env, k_start, n)
            else:
                n_guided = int(round((1.0 - g.uniform) * n))
                post = fit_posterior(model, envlib.flatten(data), data, task, posterior_settings, env.domain_radius)
                std = jax.tree_util.Partial(_std, post, model)
                starts, sd_start, sd_pool = _guided_starts(env, std, k_start, n, n_guided, g.pool, float(g.power))
            batch = _rollout(env, k_roll, starts, n_steps, n)
            data = batch if data is None else jax.tree.map(lambda a, b: jnp.concatenate([a, b], 1), data, batch)
            model, info = _fit(rule, model, data, task)
            info = jax.tree.map(np.asarray, info)
            info.update(round_env_steps=np.asarray((sum(sizes[:r + 1])) * n_steps),
                        round_guided=np.asarray(n_guided), contacts=np.asarray(jnp.sum(batch.terminated)),
                        start_sigma=np.asarray(sd_start, np.float32), pool_sigma=np.asarray(sd_pool, np.float32))
            for k, v in info.items():
                hist.setdefault(k, []).append(v)
            bar.update(1)
            bar.set_postfix(steps=f"{sum(sizes[:r + 1]) * n_steps:,}")
    finally:
        bar.close()
    out = {k: np.stack(v) for k, v in hist.items()}
    out["train_seconds"] = time.perf_counter() - t0
    out["compile_seconds"] = float("nan")
    out["env_steps"] = n_envs * n_steps
    return model, out, data


def _std(post, model, x):
    return post.value_std(model, x)


__all__ = ["GuidedSettings", "pick_starts", "round_sizes", "train_guided"]
