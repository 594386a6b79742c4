"""Arrays on disk: atomic, pickle-free orbax writes and checked reads (primitives and train states).

Layer 0: imports nothing of hjb_jax. A pytree is stored as the flat list of its
array leaves (``array_leaves``), under keys ``a000``, ``a001``, ... (``digits``
wide); its structure comes back from a skeleton of the same type
(``fill_leaves``). Nothing is unpickled or executed on load.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def array_leaves(tree) -> list[np.ndarray]:
    """The array leaves of a pytree, in ``jax.tree.leaves`` order, as NumPy arrays."""
    return [np.asarray(v) for v in jax.tree.leaves(eqx.filter(tree, eqx.is_array))]


def write_arrays(dest: Path, arrays: list[np.ndarray], digits: int) -> None:
    """Write ``arrays`` as an orbax checkpoint at ``dest``, atomically.

    The checkpoint is written into a temporary sibling and renamed into place; an
    existing ``dest`` is moved aside first and removed after, so a kill at any
    instant leaves the old or the new checkpoint, never a half-written one.
    """
    import orbax.checkpoint as ocp

    dest = Path(dest).absolute()
    tmp = Path(tempfile.mkdtemp(prefix=f".{dest.name}.tmp-", dir=dest.parent))
    try:
        with ocp.StandardCheckpointer() as ckpt:
            ckpt.save(tmp / "arrays", {f"a{i:0{digits}d}": v for i, v in enumerate(arrays)})
            ckpt.wait_until_finished()
        if dest.exists():
            old = dest.parent / f".{dest.name}.old-{os.getpid()}"
            os.replace(dest, old)
            shutil.rmtree(old, ignore_errors=True)
        os.replace(tmp / "arrays", dest)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def read_arrays(src: Path, like: list, digits: int) -> list[np.ndarray]:
    """Read the checkpoint at ``src`` into arrays shaped and typed like ``like`` (orbax errors pass through)."""
    import orbax.checkpoint as ocp

    target = {f"a{i:0{digits}d}": np.zeros(v.shape, v.dtype) for i, v in enumerate(like)}
    with ocp.StandardCheckpointer() as ckpt:
        arrays = ckpt.restore(Path(src).absolute(), target)
    return [np.asarray(arrays[f"a{i:0{digits}d}"]) for i in range(len(like))]


def fill_leaves(skeleton, arrays: list[np.ndarray], where: str):
    """``skeleton`` with its array leaves replaced by ``arrays`` (cast to the skeleton's dtypes).

    Raises ``ValueError`` naming ``where`` when the count or a shape differs.
    """
    dyn, static = eqx.partition(skeleton, eqx.is_array)
    leaves, treedef = jax.tree.flatten(dyn)
    if len(arrays) != len(leaves):
        raise ValueError(f"{where}: {len(arrays)} arrays on disk, the structure needs {len(leaves)}")
    for i, (a, ref) in enumerate(zip(arrays, leaves)):
        if a.shape != ref.shape:
            raise ValueError(f"{where}: array {i} has shape {a.shape}, expected {ref.shape}")
    new = [jnp.asarray(a, ref.dtype) for a, ref in zip(arrays, leaves)]
    return eqx.combine(jax.tree.unflatten(treedef, new), static)


def write_json(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (a temporary sibling, then ``os.replace``)."""
    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.tmp-", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
