"""One training run from a ``TrainConfig``: train, evaluate, save, draw.

This is what ``hjb-train`` does after Hydra has composed the config; it is a
plain function so that tests and scripts can call it in-process.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax import config as C
from hjb_jax import env as envlib
from hjb_jax import reference as ref
from hjb_jax.evaluate import compare, hjb_residual
from hjb_jax.primitive import Primitive, save_primitive
from hjb_jax.train import train
from hjb_jax.updates import Task


def evaluate_primitive(prim: Primitive, env_params, cfg: C.TrainConfig) -> dict:
    """Errors against the exact reference (when one exists) and the held-out HJB residual."""
    out: dict = {}
    vel = np.asarray(prim.velocity)
    std = bool(np.allclose(np.asarray(prim.cost.R), np.eye(2)) and np.allclose(prim.cost.u_c, 0))
    method = cfg.reference
    if method != "none" and std and float(prim.cost.q) > 0:
        fn, name = ref.reference(prim.shape, vel, float(prim.cost.q), float(prim.discount),
                                 method=method)
        grid = ref.evaluation_grid(prim.shape, cfg.env.eval_radius, spacing=0.1)
        Vr, ur = fn(grid)
        m = compare(prim.value(grid), prim.policy(grid), Vr, ur)
        out.update({k: float(v) for k, v in m.items()})
        out["reference"] = name
        out["eval_points"] = int(grid.shape[0])
    else:
        out["reference"] = "none"
    held = envlib.flatten(envlib.rollout_explore(env_params, jax.random.PRNGKey(cfg.seed + 10_007),
                                                 64, 64))
    out["hjb_residual"] = float(hjb_residual(prim.model, held, prim.cost, prim.discount))
    return out


def run(cfg: C.TrainConfig, out_dir: str | Path | None = None, resolved: dict | None = None) -> dict:
    """Train one primitive and write ``metrics.json``, the primitive and figures to ``out_dir``."""
    t_start = time.perf_counter()
    C.validate(cfg)
    out = Path(out_dir or cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    shape = C.build_shape(cfg.element)
    env_params = C.build_env(cfg, shape)
    if cfg.trainer.rule in ("ppo", "sb3_ppo"):  # the RL baselines (MATH.md section 7)
        from hjb_jax.baselines import train_baseline

        model, hist = train_baseline(cfg, shape, progress=cfg.progress)
        return _finish(cfg, out, t_start, shape, env_params, model, hist, resolved)
    model = C.build_model(cfg)
    rule = C.build_rule(cfg)
    task = Task(env_params.cost, jnp.float32(cfg.discount))
    t = cfg.trainer
    n_base = getattr(model, "n_base", None)
    if t.rule == "maximal_subsolution" and n_base and t.n_envs * t.n_steps < 20 * n_base:
        import warnings

        warnings.warn(f"{t.n_envs * t.n_steps} transitions for {n_base} GP base points: below 20 per "
                      "base point the fit is unreliable (measured: 2,000 transitions gave V rel. RMSE 6.6, "
                      "20,000 gave 0.04)", stacklevel=2)
    model, hist = train(env_params, model, rule, task, epochs=t.epochs, n_envs=t.n_envs,
                        n_steps=t.n_steps, seed=cfg.seed, chunk=t.chunk, progress=cfg.progress)
    if t.polish:
        model, h2 = train(env_params, model, C.build_polish_rule(cfg), task, epochs=1,
                          n_envs=t.polish_n_envs, n_steps=t.polish_n_steps, seed=cfg.seed + 1,
                          progress=False)
        hist["train_seconds"] += h2["train_seconds"]
        hist["env_steps"] += h2["env_steps"]
        for k in ("qp_converged", "qp_gap", "qp_dual"):
            hist[k] = h2[k]
    return _finish(cfg, out, t_start, shape, env_params, model, hist, resolved)


def _finish(cfg, out, t_start, shape, env_params, model, hist, resolved) -> dict:
    """Evaluate, save, draw and write ``metrics.json`` (shared by every trainer)."""
    jax.block_until_ready(model)
    prim = Primitive(model=model, shape=shape, velocity=env_params.dynamics.velocity,
                     cost=env_params.cost, discount=jnp.float32(cfg.discount),
                     domain_radius=jnp.float32(cfg.env.domain_radius), u_max=jnp.float32(cfg.u_max),
                     kind=cfg.element.role)
    metrics = evaluate_primitive(prim, env_params, cfg)
    metrics.update({"train_seconds": float(hist["train_seconds"]), "env_steps": int(hist["env_steps"]),
                    "final_loss": float(hist["loss"][-1]), "model": cfg.model.type,
                    "trainer": cfg.trainer.name})
    for k in ("qp_converged", "qp_gap", "qp_dual"):
        if k in hist:
            metrics[k] = float(hist[k][-1])
    if metrics.get("qp_converged", 1.0) < 1.0:
        import warnings

        warnings.warn(f"the critic QP stopped short of its tolerance (gap {metrics['qp_gap']:.2g}, relative "
                      f"dual residual {metrics.get('qp_dual', float('nan')):.2g}); check the metrics. "
                      "trainer.qp_iters or more transitions may help", stacklevel=3)
    resolved = resolved if resolved is not None else C.to_dict(cfg)
    save_primitive(out, prim, config=resolved, metrics=metrics)
    with open(out / "history.jsonl", "w") as f:
        n = len(hist["loss"])
        for i in range(n):
            f.write(json.dumps({"epoch": i, **{k: float(v[i]) for k, v in hist.items()
                                               if isinstance(v, np.ndarray) and len(v) == n}}) + "\n")
    if cfg.figures:
        from hjb_jax import plotting

        plotting.primitive_figures(prim, out, eval_radius=cfg.env.eval_radius)
    metrics["wall_seconds"] = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics
