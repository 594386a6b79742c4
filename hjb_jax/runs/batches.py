"""The exploration batches a run draws: one compiled program for the epoch's batch and the held-out one.

Shared by the pipeline (the posterior re-draws the last epoch's batch) and by continual learning
(the memory of a run's fit, and a resumed run's own batch), so that every caller draws the same
transitions from the same key through one compiled rollout.
"""

from __future__ import annotations

import equinox as eqx
import jax

from hjb_jax import config as C
from hjb_jax.element import env as envlib


@eqx.filter_jit
def exploration(env, key, n_envs: int, n_steps: int):
    """``n_envs x n_steps`` exploration transitions, leading shape ``(n_steps, n_envs)``."""
    return envlib.rollout_explore(env, key, n_envs, n_steps)


def last_epoch_batch(cfg: C.TrainConfig, built: C.Built):
    """The flat transitions of the run's last epoch, drawn again from its key
    ``split(PRNGKey(seed), epochs)[-1]`` (what ``hjb_jax.learn.train.train`` drew)."""
    t = cfg.trainer
    key = jax.random.split(jax.random.PRNGKey(cfg.seed), t.epochs)[-1]
    return envlib.flatten(exploration(built.env, key, t.n_envs, t.n_steps))
