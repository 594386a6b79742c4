"""``trainer.keep_memory`` and ``resume_from``: continual learning in ``hjb-train`` (issue 16 item 5).

A run with ``trainer.keep_memory=true`` writes, next to its primitive, the
:class:`hjb_jax.learn.continual.Memory` of its fit:

    memory/       an orbax checkpoint of the memory's arrays (float64, no pickle)
    memory.json   its static fields, the arrays' shapes, the settings and element it was built
                  with, the seeds of the batches it holds and the number of transitions

``hjb-train resume_from=DIR seed=S`` loads the primitive and memory in ``DIR``, draws its own batch
(``seed``, ``trainer.n_envs x trainer.n_steps``, as a fresh one-epoch run would), re-solves the
maximal subsolution of the union with :func:`hjb_jax.learn.continual.merge` and writes the merged
primitive and the merged memory to ``out_dir``. The posterior is not built for a merged primitive
(``metrics["posterior"]`` says so): it would need the information of every batch, which the
memory does not carry yet.
"""

from __future__ import annotations

import json
import shutil
import time
import warnings
from dataclasses import asdict
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax import config as C
from hjb_jax.element import geometry
from hjb_jax.element.robots import robot_to_dict
from hjb_jax.learn.continual import Memory, memory_from_fit, merge
from hjb_jax.runs.batches import last_epoch_batch
from hjb_jax.storage import read_arrays, write_arrays, write_json

MEMORY_FORMAT = 1
FIELDS = ("critic", "feature_sum", "count", "kept_x", "kept_xdot", "kept_cost", "kept_valid", "dropped_slack",
          "contact_x", "contact_valid", "positivity_x", "positivity_valid", "actor_gram", "actor_rhs0",
          "actor_cross", "actor_count", "discount", "R")
WORKING_SET = 100_000  # rows per interior-point solve of the merge (measured: one round at 400,000 + 400,000)
MERGE_TOL = 1e-5  # the fit's interior-point tolerance
# metrics["posterior"] of a merged primitive
MERGED_POSTERIOR = "not built (resume_from: the sequential posterior of a merged primitive is not built yet)"
# trainer.subsolution keys that only steer the solver: they may differ between the runs
SOLVER_KEYS = ("qp_iters", "actor_iters", "working_set", "working_rounds", "actor_cg_iters", "qp_dual_start")


def _identity(built: C.Built, s) -> dict:
    """What a merge must share with the stored run: the element, task, robot, basis and QP settings."""
    from hjb_jax.primitive.core import model_spec

    d = {"shape": geometry.shape_to_dict(built.shape),
         "velocity": np.asarray(built.env.dynamics.velocity).tolist(),
         "cost": {"q": float(built.task.cost.q), "R": np.asarray(built.task.cost.R).tolist()},
         "discount": float(built.task.discount), "domain_radius": float(built.env.domain_radius),
         "robot": robot_to_dict(built.env.robot), "model": model_spec(built.model),
         "subsolution": {k: v for k, v in asdict(s).items() if k not in SOLVER_KEYS}}
    return json.loads(json.dumps(d))  # as JSON gives it back


def save_memory(out: Path, mem: Memory, built: C.Built, s, seeds: list[int]) -> dict:
    """Write ``mem`` to ``out/memory`` and ``out/memory.json`` (the JSON last: the commit marker)."""
    if mem.information is not None or mem.eta is not None:
        raise ValueError("save_memory: a memory with posterior information is not stored yet")
    (out / "memory.json").unlink(missing_ok=True)
    arrays = [np.asarray(getattr(mem, f)) for f in FIELDS]
    write_arrays(out / "memory", arrays, digits=3)
    meta = {"format_version": MEMORY_FORMAT, "n_basis": int(mem.n_basis),
            "stencil": None if mem.stencil is None else [int(o) for o in mem.stencil],
            "midpoint": bool(mem.midpoint),
            "arrays": {f: {"shape": list(a.shape), "dtype": str(a.dtype)} for f, a in zip(FIELDS, arrays)},
            "identity": _identity(built, s), "seeds": [int(v) for v in seeds],
            "transitions": int(float(mem.count)), "nbytes": int(mem.nbytes())}
    write_json(out / "memory.json", json.dumps(meta, indent=2))
    return meta


def drop_memory(out: Path) -> None:
    """Remove a stale memory from ``out`` (a run that keeps none must not leave an older one there)."""
    (out / "memory.json").unlink(missing_ok=True)
    shutil.rmtree(out / "memory", ignore_errors=True)


def load_memory(d: Path) -> tuple[Memory, dict]:
    """The memory in primitive directory ``d`` and its ``memory.json``; ``ConfigError`` naming
    ``trainer.keep_memory=true`` when there is none."""
    meta_path = d / "memory.json"
    if not meta_path.is_file():
        raise C.ConfigError(f"resume_from={d}: the primitive has no memory (memory.json); train it with "
                            "trainer.keep_memory=true")
    try:
        meta = json.loads(meta_path.read_text())
        if meta.get("format_version") != MEMORY_FORMAT:
            raise C.ConfigError(f"resume_from={d}: memory.json format_version {meta.get('format_version')!r} is "
                                f"not supported (this hjb_jax reads {MEMORY_FORMAT})")
        like = [np.zeros(meta["arrays"][f]["shape"], np.dtype(meta["arrays"][f]["dtype"])) for f in FIELDS]
        arrays = read_arrays(d / "memory", like, digits=3)
    except C.ConfigError:
        raise
    except Exception as e:  # malformed JSON, missing fields, orbax errors on truncated data
        raise C.ConfigError(f"resume_from={d}: cannot read the memory ({type(e).__name__}: {e})") from None
    bad = [f for f, a in zip(FIELDS, arrays) if a.dtype.kind == "f" and np.any(np.isnan(a))]
    if bad:
        raise C.ConfigError(f"resume_from={d}: the memory holds NaN entries in {', '.join(bad)}")
    with jax.enable_x64(True):  # float64 leaves stay float64
        leaves = {f: jnp.asarray(a) for f, a in zip(FIELDS, arrays)}
        mem = Memory(**leaves, information=None, eta=None, n_basis=int(meta["n_basis"]),
                     stencil=None if meta["stencil"] is None else tuple(int(o) for o in meta["stencil"]),
                     midpoint=bool(meta["midpoint"]))
    return mem, meta


def memory_of_run(cfg: C.TrainConfig, built: C.Built, model) -> Memory:
    """The memory of a fresh run's fit (its one batch, drawn again from the epoch's key)."""
    return memory_from_fit(model, last_epoch_batch(cfg, built), built.task, cfg.trainer.subsolution)


def merge_run(cfg: C.TrainConfig, built: C.Built, out: Path):
    """``resume_from=DIR``: merge this run's batch into the primitive and memory in ``DIR``.

    Returns ``(model, history, extra metrics, merged memory, its batches' seeds)``; the pipeline
    writes them like any run's (``hjb_jax.runs.pipeline.run``)."""
    from hjb_jax.primitive.core import PrimitiveLoadError, load_primitive

    src = Path(cfg.resume_from)
    if not src.is_dir():
        raise C.ConfigError(f"resume_from={src}: no such directory")
    try:
        prim = load_primitive(src, robot=built.env.robot)
    except PrimitiveLoadError as e:
        raise C.ConfigError(f"resume_from={src}: not a primitive ({e})") from None
    mem, meta = load_memory(src)
    s = cfg.trainer.subsolution
    found = C.diff(meta["identity"], _identity(built, s))
    if found:
        k, a, b = found[0]
        raise C.ConfigError(f"resume_from={src}: this config differs from the stored run in {k} ({b!r} against "
                            f"{a!r}); a merge needs the same element, task, model basis and "
                            f"trainer.subsolution (except {', '.join(SOLVER_KEYS)})"
                            + ("; with model.knot_spacing=null the B-spline's spacing follows the budget "
                               "(trainer.n_envs x trainer.n_steps): set model.knot_spacing to pin it"
                               if str(k).startswith("model") else ""))
    if cfg.seed in meta["seeds"]:
        warnings.warn(f"resume_from={src}: seed={cfg.seed} is a seed the memory already holds "
                      f"({meta['seeds']}): the same transitions are added twice", stacklevel=3)
    shutil.rmtree(out / "train_state", ignore_errors=True)
    t0 = time.perf_counter()
    tr = last_epoch_batch(cfg, built)
    jax.block_until_ready(tr)
    model, new_mem, info = merge(mem, prim.model, tr, built.task, s, working_set=WORKING_SET, tol=MERGE_TOL)
    jax.block_until_ready((model, new_mem))
    seconds = time.perf_counter() - t0
    info = {k: np.asarray(v) for k, v in info.items()}
    n_new = int(tr.x.shape[0])
    hist = {"train_seconds": seconds, "env_steps": n_new, "loss": np.asarray([0.5 * float(info["actor_rms"]) ** 2])}
    for k in ("qp_converged", "qp_gap", "qp_primal", "qp_iterations", "qp_rounds"):
        hist[k] = np.asarray([float(info[k])])
    hist["contacts"] = np.asarray([int(jnp.sum(tr.terminated))])
    extra = {"resumed_from": str(src.absolute()), "merged_transitions": int(float(new_mem.count)),
             "merge_seconds": seconds, "merge_certified": bool(info["certified"]),
             "merge_kept_rows": int(info["kept_rows"]), "merge_actor_rms": float(info["actor_rms"])}
    return model, hist, extra, new_mem, [*meta["seeds"], int(cfg.seed)]
