"""The trainer: epochs of vmapped exploration rollouts, each followed by an update.

One epoch = ``n_envs`` episodes stepped ``n_steps`` times (``env.rollout_explore``:
vmap over episodes, ``lax.scan`` over time) then one call of the update rule
(``hjb_jax.learn.rules``). Epochs are a ``lax.scan`` too. :func:`make_train` is that
program as a pure function of the element (purejaxrl's ``make_train``); the jit
boundary is one *chunk* of epochs, compiled once per argument signature
(:func:`compiled_program`), and the Python loop over chunks in :func:`train`
exists only for the progress bar, logging and checkpoints. Every random number derives from ``seed``: the
epoch keys are ``split(PRNGKey(seed), epochs)`` whatever the chunking, so a
resumed run reproduces an uninterrupted one.
"""

from __future__ import annotations

import time
from typing import Callable, NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp

from hjb_jax.element import env as envlib
from hjb_jax.learn.rules import Task, UpdateRule


class TrainingDiverged(FloatingPointError):
    """A NaN or inf appeared in training; ``epoch`` and ``terms`` say where."""

    def __init__(self, epoch: int, terms: list[str]):
        self.epoch, self.terms = epoch, terms
        super().__init__(f"non-finite training value at epoch {epoch} (terms: {', '.join(terms)})")


def _check_finite(state, infos: dict, e0: int) -> None:
    """Raise ``TrainingDiverged`` naming the first bad epoch of a chunk and its terms."""
    import numpy as np

    per_epoch = {k: np.asarray(v).reshape(len(v), -1) for k, v in infos.items()}
    bad = {k: ~np.all(np.isfinite(v), axis=1) for k, v in per_epoch.items()}
    flags = np.any(np.stack(list(bad.values())), axis=0) if bad else np.zeros(0, bool)
    if flags.any():
        i = int(np.argmax(flags))
        raise TrainingDiverged(e0 + i, [k for k, b in bad.items() if b[i]])
    leaves = jax.tree.leaves(eqx.filter(state.model, eqx.is_inexact_array))
    if not all(bool(jnp.all(jnp.isfinite(v))) for v in leaves):
        raise TrainingDiverged(e0 + len(next(iter(per_epoch.values()), [])) - 1, ["parameters"])


class TrainState(NamedTuple):
    """What a checkpoint holds: model, the rule's state, and the next epoch index."""

    model: eqx.Module
    rule_state: object
    epoch: jax.Array


def epoch_fn(rule: UpdateRule, n_envs: int, n_steps: int) -> Callable:
    """One epoch as a pure function ``(env_params, task, TrainState, key) -> (TrainState, info)``."""

    def epoch(env_params, task, state: TrainState, key):
        tr = envlib.flatten(envlib.rollout_explore(env_params, key, n_envs, n_steps))
        model, rs, info = rule.update(state.model, state.rule_state, tr, task, state.epoch)
        info = dict(info)
        info["contacts"] = jnp.sum(tr.terminated)
        return TrainState(model, rs, state.epoch + 1), info

    return epoch


def make_train(rule: UpdateRule, n_envs: int, n_steps: int, batch_method: str | None = None) -> Callable:
    """The training program, in the purejaxrl manner: a pure function of the element.

        train_chunk(env_params, task, state, keys (E, 2)) -> (state, infos)

    runs ``E = len(keys)`` epochs as one ``lax.scan``. The element (``env_params``,
    ``task``) is an *argument*, not a constant baked into the program: jit it once
    (``eqx.filter_jit``) and every element of the same shapes (same vertex count)
    reuses the compiled program. ``batch_method`` trains B elements at once:
    ``env_params``, ``task`` and ``state`` then carry a leading axis of B (see
    :func:`stack`) and every element sees the same epoch keys, so element ``b``
    equals a separate run of it up to float round-off:

    - ``"vmap"``: vectorised, the elements share every kernel launch (the fast
      choice on a GPU);
    - ``"map"``: ``lax.map``, one element after another in one program (same
      FLOPs as separate runs, one compile; measured faster than ``vmap`` on a
      2-core CPU, where vectorising bigger arrays only adds memory traffic).
    """
    f = epoch_fn(rule, n_envs, n_steps)
    if batch_method is None:
        body = f
    elif batch_method == "vmap":
        body = jax.vmap(f, in_axes=(0, 0, 0, None))
    elif batch_method == "map":
        def body(env_params, task, state, key):
            return jax.lax.map(lambda a: f(*a, key), (env_params, task, state))
    else:
        raise ValueError(f"batch_method must be None, vmap or map (got {batch_method!r})")

    def train_chunk(env_params, task, state: TrainState, keys):
        # The scan carry holds arrays only (an MLP's activation function is a static leaf).
        dyn0, static = eqx.partition(state, eqx.is_array)

        def scan_body(dyn, k):
            new, info = body(env_params, task, eqx.combine(dyn, static), k)
            return eqx.filter(new, eqx.is_array), info

        dyn, info = jax.lax.scan(scan_body, dyn0, keys)
        return eqx.combine(dyn, static), info

    return train_chunk


def init_state(model, rule: UpdateRule) -> TrainState:
    """The ``TrainState`` at epoch 0 (the one initialisation; batched callers vmap it)."""
    return TrainState(model, rule.init(model), jnp.asarray(0, jnp.int32))


def stack(trees: list):
    """Stack pytrees of the same structure along a new leading axis (static leaves must agree)."""
    return jax.tree.map(lambda *a: jnp.stack(a) if eqx.is_array(a[0]) else a[0], *trees)


def unstack(tree, n: int) -> list:
    """Inverse of :func:`stack`: ``n`` pytrees."""
    return [jax.tree.map(lambda a, i=i: a[i] if eqx.is_array(a) else a, tree) for i in range(n)]


def resolve_batch_method(method: str) -> str:
    """``"auto"`` -> ``"map"`` on CPU, ``"vmap"`` on an accelerator; others are checked."""
    if method not in ("auto", "vmap", "map"):
        raise ValueError(f"batch_method must be auto, vmap or map (got {method!r})")
    if method == "auto":
        return "map" if jax.default_backend() == "cpu" else "vmap"
    return method


_PROGRAMS: dict = {}


def compiled_program(rule: UpdateRule, n_envs: int, n_steps: int, batch_method: str | None, args: tuple):
    """The compiled :func:`make_train` program for ``args = (env_params, task, state, keys)``.

    Kept per (rule, budget, batch method, argument shapes and static leaves): the
    element's numbers are arguments, so a second element of the same shapes (or a
    resumed chunk) runs without compiling. The cache holds at most 16 programs.
    """
    dyn, static = eqx.partition(args, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dyn)
    sig = (rule, n_envs, n_steps, batch_method, treedef, tuple((a.shape, a.dtype) for a in leaves),
           jax.tree.structure(static), tuple(jax.tree.leaves(static)))
    prog = _PROGRAMS.get(sig)
    if prog is None:
        if len(_PROGRAMS) >= 16:
            _PROGRAMS.pop(next(iter(_PROGRAMS)))
        prog = eqx.filter_jit(make_train(rule, n_envs, n_steps, batch_method)).lower(*args).compile()
        _PROGRAMS[sig] = prog
    return prog


def _chunk_size(epochs: int, target: int) -> int:
    """Largest divisor of ``epochs`` not above ``target`` (equal chunks: one compile)."""
    target = max(1, min(target, epochs))
    for c in range(target, 0, -1):
        if epochs % c == 0:
            return c
    return 1


def train(env_params: envlib.EnvParams, model, rule: UpdateRule, task: Task, *, epochs: int,
          n_envs: int, n_steps: int, seed: int = 0, chunk: int = 50, progress: bool = True,
          state: TrainState | None = None, on_chunk: Callable | None = None, batched: bool = False,
          batch_method: str = "auto", on_compiled: Callable | None = None):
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
        on_compiled: ``on_compiled(compile_seconds)`` once the program is compiled,
            before the first epoch runs (benchmarks start their clocks there).
        batched: ``env_params``, ``task`` and ``model`` (or ``state``) carry a leading
            batch axis of B elements (see :func:`stack`): one vmapped program trains
            all B with the same epoch keys as B separate runs; diagnostics get shape
            ``(epochs, B)``.
        batch_method: how a batch runs inside the one compiled program: ``"vmap"``
            (vectorised: the elements share every kernel launch; the fast choice on a
            GPU), ``"map"`` (``lax.map``: one element after another, same FLOPs as
            separate runs but one compile; measured faster than ``vmap`` on a 2-core
            CPU, where vectorising bigger arrays only adds memory traffic), or
            ``"auto"``: ``map`` on CPU, ``vmap`` elsewhere.

    Returns:
        the trained model and a dict of per-epoch diagnostics (NumPy arrays),
        with ``env_steps``, ``train_seconds`` (compilation included) and
        ``compile_seconds`` (the ahead-of-time compilation alone).
    """
    import numpy as np
    from tqdm.auto import tqdm

    method = resolve_batch_method(batch_method) if batched else None
    if state is None:
        state = eqx.filter_vmap(lambda m: init_state(m, rule))(model) if batched else init_state(model, rule)
    keys = jax.random.split(jax.random.PRNGKey(seed), epochs)
    c = _chunk_size(epochs, chunk)
    start = int(jnp.max(state.epoch))
    if start % c:
        raise ValueError(f"resume epoch {start} is not a multiple of the chunk size {c}")
    history: dict[str, list] = {}
    t0 = time.perf_counter()
    steps_per_epoch = n_envs * n_steps * (int(state.epoch.shape[0]) if batched else 1)
    # Compiled ahead of time (so that the compile time is reported on its own), once per
    # program and argument signature: a second element of the same shapes reuses it.
    run_chunk = compiled_program(rule, n_envs, n_steps, method, (env_params, task, state, keys[start:start + c])) \
        if start < epochs else None
    compile_seconds = time.perf_counter() - t0
    if on_compiled is not None:
        on_compiled(compile_seconds)
    bar = tqdm(total=epochs, initial=start, disable=not progress, desc="train", unit="epoch")
    try:
        for e0 in range(start, epochs, c):
            new_state, infos = run_chunk(env_params, task, state, keys[e0:e0 + c])
            infos = jax.tree.map(np.asarray, infos)
            _check_finite(new_state, infos, e0)
            state = new_state
            for k, v in infos.items():
                history.setdefault(k, []).append(v)
            loss = float(np.max(infos["loss"][-1]))
            el = max(time.perf_counter() - t0 - compile_seconds, 1e-9)
            bar.update(c)
            bar.set_postfix(loss=f"{loss:.3g}", sps=f"{(e0 + c - start) * steps_per_epoch / el:.3g}")
            if on_chunk is not None:
                on_chunk(state, infos)
    finally:
        bar.close()
    hist = {k: np.concatenate(v) for k, v in history.items()}
    hist["train_seconds"] = time.perf_counter() - t0
    hist["compile_seconds"] = compile_seconds
    hist["env_steps"] = (epochs - start) * steps_per_epoch
    return state.model, hist

