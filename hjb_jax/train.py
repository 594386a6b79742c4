"""The trainer: epochs of vmapped exploration rollouts, each followed by an update.

One epoch = ``n_envs`` episodes stepped ``n_steps`` times (``env.rollout_explore``:
vmap over episodes, ``lax.scan`` over time) then one call of the update rule
(``hjb_jax.updates``). Epochs are a ``lax.scan`` too; the jit boundary is one
*chunk* of epochs, and the Python loop over chunks exists only for the progress
bar, logging and checkpoints. Every random number derives from ``seed``: the
epoch keys are ``split(PRNGKey(seed), epochs)`` whatever the chunking, so a
resumed run reproduces an uninterrupted one.

Run as a script (``python -m hjb_jax.train`` or ``hjb-train``) it is the Hydra CLI
of ``hjb_jax.cli.train``.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from hjb_jax import env as envlib
from hjb_jax.updates import Task, UpdateRule


class TrainState(NamedTuple):
    """What a checkpoint holds: model, the rule's state, and the next epoch index."""

    model: eqx.Module
    rule_state: object
    epoch: jax.Array


def make_epoch(env_params: envlib.EnvParams, rule: UpdateRule, task: Task, n_envs: int,
               n_steps: int) -> Callable:
    """The scan body of one epoch: ``(TrainState, key) -> (TrainState, info)``."""

    def epoch(state: TrainState, key):
        tr = envlib.flatten(envlib.rollout_explore(env_params, key, n_envs, n_steps))
        model, rs, info = rule.update(state.model, state.rule_state, tr, task, state.epoch)
        info = dict(info)
        info["contacts"] = jnp.sum(tr.terminated)
        return TrainState(model, rs, state.epoch + 1), info

    return epoch


def _chunk_size(epochs: int, target: int) -> int:
    """Largest divisor of ``epochs`` not above ``target`` (equal chunks: one compile)."""
    target = max(1, min(target, epochs))
    for c in range(target, 0, -1):
        if epochs % c == 0:
            return c
    return 1


def train(env_params: envlib.EnvParams, model, rule: UpdateRule, task: Task, *, epochs: int,
          n_envs: int, n_steps: int, seed: int = 0, chunk: int = 50, progress: bool = True,
          state: TrainState | None = None, on_chunk: Callable | None = None):
    """Train ``model`` and return ``(model, history)``.

    Args:
        env_params: the element task (the exploration bound is ``env_params.u_bound``).
        model: initial model (GP or MLP).
        rule: update rule.
        task: cost and discount seen by the rule.
        epochs, n_envs, n_steps: budget; ``epochs * n_envs * n_steps`` env steps.
        seed: everything random derives from it.
        chunk: epochs per jitted call (rounded to a divisor of ``epochs``).
        progress: show a tqdm bar (epoch, loss, env steps/s, ETA).
        state: resume from this ``TrainState`` (its ``epoch`` says where).
        on_chunk: ``on_chunk(state, infos)`` after every chunk (checkpoints, logs).

    Returns:
        the trained model and a dict of per-epoch diagnostics (NumPy arrays),
        with ``env_steps`` and ``train_seconds``.
    """
    import numpy as np
    from tqdm.auto import tqdm

    if state is None:
        state = TrainState(model, rule.init(model), jnp.asarray(0, jnp.int32))
    keys = jax.random.split(jax.random.PRNGKey(seed), epochs)
    c = _chunk_size(epochs, chunk)
    body = make_epoch(env_params, rule, task, n_envs, n_steps)
    # The scan carry holds arrays only (an MLP's activation function is a static leaf).
    _, static = eqx.partition(state, eqx.is_array)

    def scan_body(dyn, k):
        new, info = body(eqx.combine(dyn, static), k)
        return eqx.filter(new, eqx.is_array), info

    @eqx.filter_jit
    def run_chunk(s, ks):
        dyn, info = jax.lax.scan(scan_body, eqx.filter(s, eqx.is_array), ks)
        return eqx.combine(dyn, static), info
    start = int(state.epoch)
    if start % c:
        raise ValueError(f"resume epoch {start} is not a multiple of the chunk size {c}")
    history: dict[str, list] = {}
    t0 = time.perf_counter()
    steps_per_epoch = n_envs * n_steps
    bar = tqdm(total=epochs, initial=start, disable=not progress, desc="train", unit="epoch")
    for e0 in range(start, epochs, c):
        state, infos = run_chunk(state, keys[e0:e0 + c])
        infos = jax.tree.map(np.asarray, infos)
        for k, v in infos.items():
            history.setdefault(k, []).append(v)
        loss = float(infos["loss"][-1])
        if not np.isfinite(loss):
            bad = [k for k, v in infos.items() if not np.all(np.isfinite(v))]
            raise FloatingPointError(
                f"non-finite training value at epoch <= {e0 + c} (terms: {', '.join(bad)})")
        el = time.perf_counter() - t0
        bar.update(c)
        bar.set_postfix(loss=f"{loss:.3g}", sps=f"{(e0 + c - start) * steps_per_epoch / el:.3g}")
        if on_chunk is not None:
            on_chunk(state, infos)
    bar.close()
    hist = {k: np.concatenate(v) for k, v in history.items()}
    hist["train_seconds"] = time.perf_counter() - t0
    hist["env_steps"] = (epochs - start) * steps_per_epoch
    return state.model, hist


if __name__ == "__main__":  # pragma: no cover - the CLI is tested through subprocesses
    from hjb_jax.cli.train import main

    main()
