"""Train-state checkpoints: atomic, versioned, pickle-free, resumable.

Layout of ``<run_dir>/train_state/``::

    latest.json        commit marker: format version, epoch, the checkpoint's
                       sub-directory, wall seconds so far, and the resolved run
                       config that wrote it (plain JSON)
    epoch_000040/      orbax checkpoint of the ``TrainState`` arrays
    epoch_000020/      the previous one (two are kept)

A save writes the arrays into a temporary sibling, renames it into place and
only then replaces ``latest.json`` (``os.replace`` is atomic on POSIX), so a
run killed at any instant leaves either the old or the new checkpoint, never a
half-written one. Loading reads JSON and raw arrays only; nothing is unpickled
or executed. A resumed run reproduces an uninterrupted one exactly because the
epoch keys derive from the seed alone (``hjb_jax.learn.train``).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from hjb_jax.storage import array_leaves, fill_leaves, read_arrays, write_arrays, write_json

FORMAT_VERSION = 1
KEEP = 2
# Keys of the resolved config that do not change the trained parameters.
_NEUTRAL = {"out_dir", "progress", "figures", "resume", "checkpoint_every", "reference", "trainer.chunk"}


class CheckpointError(ValueError):
    """A train-state checkpoint is missing, corrupted, of another version or of another run."""


def save_train_state(run_dir, state, *, config: dict, seconds: float = 0.0) -> Path:
    """Write ``state`` (a ``TrainState``) under ``run_dir/train_state``; returns its directory."""
    root = Path(run_dir).absolute() / "train_state"
    root.mkdir(parents=True, exist_ok=True)
    epoch = int(state.epoch)
    name = f"epoch_{epoch:06d}"
    arrays = array_leaves(state)
    write_arrays(root / name, arrays, digits=4)
    meta = {"format_version": FORMAT_VERSION, "epoch": epoch, "dir": name, "n_arrays": len(arrays),
            "seconds": float(seconds), "config": config}
    write_json(root / "latest.json", json.dumps(meta, indent=2))
    # Keep the newest KEEP checkpoints (the one just committed is always kept).
    old = sorted(p for p in root.iterdir() if p.is_dir() and p.name.startswith("epoch_"))
    for p in old[:-KEEP]:
        if p.name != name:
            shutil.rmtree(p, ignore_errors=True)
    return root / name


def latest_meta(run_dir) -> dict | None:
    """The ``latest.json`` of ``run_dir`` (None when there is no checkpoint)."""
    path = Path(run_dir) / "train_state" / "latest.json"
    if not path.is_file():
        return None
    try:
        meta = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise CheckpointError(f"{path}: corrupted JSON ({e})") from None
    if meta.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(f"{path}: format_version {meta.get('format_version')!r} is not supported "
                              f"(this hjb_jax reads {FORMAT_VERSION})")
    return meta


def load_train_state(run_dir, like, *, config: dict | None = None):
    """Restore the latest ``TrainState`` of ``run_dir`` into the structure of ``like``.

    Args:
        run_dir: the run directory (holding ``train_state/``).
        like: a ``TrainState`` of the same run (e.g. the fresh initial one): it
            supplies the tree structure, shapes and dtypes.
        config: the resolved config of the resuming run; a checkpoint written by
            a run that differs in a key that changes the parameters is refused,
            naming the key.

    Returns:
        ``(state, meta)``; raises ``CheckpointError`` when there is no usable checkpoint.
    """
    meta = latest_meta(run_dir)
    root = Path(run_dir) / "train_state"
    if meta is None:
        raise CheckpointError(f"{root}: no checkpoint (latest.json missing)")
    if config is not None:
        from hjb_jax.config.schema import diff

        d = [f"{k} ({a!r} in the checkpoint, {b!r} now)"
             for k, a, b in diff(meta.get("config", {}), config, ignore=_NEUTRAL)]
        if d:
            raise CheckpointError(f"{root}: written by a different run config: " + "; ".join(d[:3]))
    like_arrays = array_leaves(like)
    if meta.get("n_arrays") != len(like_arrays):
        raise CheckpointError(f"{root}: {meta.get('n_arrays')} arrays in the checkpoint, the model and "
                              f"update rule need {len(like_arrays)}")
    try:
        arrays = read_arrays(root / meta["dir"], like_arrays, digits=4)
    except Exception as e:  # orbax / tensorstore errors on truncated or corrupted data
        raise CheckpointError(f"{root / meta.get('dir', '?')}: cannot read the checkpoint "
                              f"({type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''})") from None
    try:
        state = fill_leaves(like, arrays, str(root))
    except ValueError as e:
        raise CheckpointError(str(e)) from None
    if int(state.epoch) != int(meta["epoch"]):
        raise CheckpointError(f"{root}: latest.json says epoch {meta['epoch']}, the arrays say "
                              f"{int(state.epoch)}")
    return state, meta
