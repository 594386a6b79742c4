"""GP scaling: training-step and prediction time against the number of base points.

    python experiments/bench_scaling.py [--ns 128 256 512 1024] [--transitions 5000] [--repeats 5]

A *training step* is one update of the default rule (the maximal-subsolution
critic QP, float64 interior point, plus the Levenberg-Marquardt actor) on a
fixed batch of ``--transitions`` exploration transitions of the static 4x2
rectangle; *prediction* is ``value`` and ``policy`` on 10,000 points. The base
points are a square grid on the radius-6.5 disc with the spacing that gives
about ``n`` points. Each time is the median of ``--repeats`` calls after a
compile call; the fitted exponent is the least-squares slope of
log(time) on log(n).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np


def _median_time(f, args, repeats):
    import jax

    jax.block_until_ready(f(*args))
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--ns", type=int, nargs="+", default=[128, 256, 512, 1024])
    ap.add_argument("--transitions", type=int, default=5000)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--json", default="experiments/out/bench_scaling.json")
    a = ap.parse_args(argv)
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from hjb_jax import config as C
    from hjb_jax.element import env as envlib
    from hjb_jax.learn.rules import Task
    from hjb_jax.models.gp import GPModel, disc_base_points

    cfg = C.TrainConfig()
    env = C.build_env(cfg)
    rule = C.build_rule(cfg)
    task = Task(env.cost, jnp.float32(cfg.discount))
    n_envs = max(1, a.transitions // cfg.trainer.n_steps)
    tr = envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(0), n_envs, cfg.trainer.n_steps))
    pts = jax.random.uniform(jax.random.PRNGKey(1), (10_000, 2), minval=-5.0, maxval=5.0)
    radius = cfg.env.domain_radius + cfg.model.base_margin
    rows = []
    for n in a.ns:
        spacing = math.sqrt(math.pi * radius**2 / n)
        base = disc_base_points(radius, spacing)
        model = GPModel(base, cfg.model.lengthscale, jitter=cfg.model.jitter)
        step = eqx.filter_jit(lambda m, tr: rule.update(m, (), tr, task, 0)[0])
        pred = eqx.filter_jit(lambda m, x: (m.value(x), m.policy(x)))
        t_step = _median_time(step, (model, tr), a.repeats)
        t_pred = _median_time(pred, (model, pts), a.repeats)
        rows.append({"n_base": int(model.n_base), "step_seconds": t_step, "predict_seconds": t_pred})
        print(f"n={model.n_base}: step {t_step:.3f} s, predict {t_pred * 1e3:.2f} ms", flush=True)
    ln = np.log([r["n_base"] for r in rows])
    k_step = float(np.polyfit(ln, np.log([r["step_seconds"] for r in rows]), 1)[0])
    k_pred = float(np.polyfit(ln, np.log([r["predict_seconds"] for r in rows]), 1)[0])
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"rows": rows, "step_exponent": k_step, "predict_exponent": k_pred,
                               "transitions": int(tr.x.shape[0]), "jax": jax.__version__}, indent=2))
    print(f"\nGP scaling ({tr.x.shape[0]:,} transitions per step; 10,000 prediction points; "
          f"median of {a.repeats})\n")
    print("| base points | training step s | prediction ms |")
    print("|---|---|---|")
    for r in rows:
        print(f"| {r['n_base']} | {r['step_seconds']:.3f} | {r['predict_seconds'] * 1e3:.2f} |")
    print(f"\nfitted exponent: training step n^{k_step:.2f}, prediction n^{k_pred:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
