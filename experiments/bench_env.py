"""Environment throughput: the vmapped element env against gymnasium's vector env.

    python experiments/bench_env.py [--n-envs 4096] [--steps 200] [--gym-envs 16] [--gym-steps 500] [--quick]

Both sides run the same task, the static 4x2 rectangle as an RL env
(``hjb_jax.baselines.task.env_step``: reward ``-dt C``, contact and leaving the
disc end an episode, auto-reset to a fresh start), with uniformly random actions:

- hjb_jax: ``--n-envs`` episodes vmapped, ``--steps`` steps in one ``lax.scan``
  (actions drawn inside the scan), jitted once; median of 5 calls, compile apart;
- gymnasium: ``gymnasium.make_vec("hjb_jax/Element-v0", num_envs=--gym-envs,
  vectorization_mode="sync")``, the registered gymnasium face of the same step,
  actions from ``action_space.sample()``; median of 5 runs of ``--gym-steps``.

Prints env steps/s for both and the ratio; ``--json`` writes them.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


def jax_rate(n_envs: int, steps: int, repeats: int = 5) -> dict:
    import jax
    import jax.numpy as jnp

    from hjb_jax.baselines.gym_env import make_params
    from hjb_jax.baselines.task import default_exit_penalty, env_step
    from hjb_jax.element import env as envlib

    params = make_params()
    pen = jnp.float32(default_exit_penalty(params, 0.1))

    def one(carry, key):
        x, t = carry
        ka, kr = jax.random.split(key)
        a = jax.random.uniform(ka, (2,), minval=-1.0, maxval=1.0)
        x2, r, term, left, _ = env_step(params, x, a, pen)
        t2 = t + 1
        done = term | left | (t2 >= params.max_steps)
        x0 = envlib.reset(params, kr).x
        return (jnp.where(done, x0, x2), jnp.where(done, 0, t2)), r

    @jax.jit
    def run(key):
        k0, k1 = jax.random.split(key)
        x0 = jax.vmap(lambda k: envlib.reset(params, k).x)(jax.random.split(k0, n_envs))
        keys = jax.random.split(k1, steps * n_envs).reshape(steps, n_envs, 2)

        def body(c, ks):
            c, r = jax.vmap(one)(c, ks)
            return c, jnp.sum(r)

        _, rs = jax.lax.scan(body, (x0, jnp.zeros(n_envs, jnp.int32)), keys)
        return jnp.sum(rs)

    t0 = time.perf_counter()
    jax.block_until_ready(run(jax.random.PRNGKey(0)))
    first = time.perf_counter() - t0
    ts = []
    for i in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(run(jax.random.PRNGKey(i + 1)))
        ts.append(time.perf_counter() - t0)
    med = float(np.median(ts))
    return {"steps_per_s": n_envs * steps / med, "seconds": med, "compile_seconds": first - med}


def gym_rate(n_envs: int, steps: int, repeats: int = 5) -> dict:
    import gymnasium as gym

    import hjb_jax  # noqa: F401  (registers hjb_jax/Element-v0)

    env = gym.make_vec("hjb_jax/Element-v0", num_envs=n_envs, vectorization_mode="sync")
    env.action_space.seed(0)
    env.reset(seed=0)
    for _ in range(20):  # warm the jitted step
        env.step(env.action_space.sample())
    ts = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(steps):
            env.step(env.action_space.sample())
        ts.append(time.perf_counter() - t0)
    env.close()
    med = float(np.median(ts))
    return {"steps_per_s": n_envs * steps / med, "seconds": med, "kind": "SyncVectorEnv"}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n-envs", type=int, default=4096)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--gym-envs", type=int, default=16)
    ap.add_argument("--gym-steps", type=int, default=500)
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--json", default="experiments/out/bench_env.json")
    a = ap.parse_args(argv)
    if a.quick:
        a.n_envs, a.steps, a.gym_steps = 512, 200, 50
    j = jax_rate(a.n_envs, a.steps)
    g = gym_rate(a.gym_envs, a.gym_steps)
    res = {"n_envs": a.n_envs, "steps": a.steps, "jax_steps_per_s": j["steps_per_s"],
           "jax_compile_seconds": j["compile_seconds"], "gym_n_envs": a.gym_envs, "gym_steps": a.gym_steps,
           "gym_steps_per_s": g["steps_per_s"], "gym_kind": g["kind"], "ratio": j["steps_per_s"] / g["steps_per_s"]}
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    print(f"vmapped element env ({a.n_envs} envs x {a.steps} steps): {j['steps_per_s']:,.0f} steps/s "
          f"(compile {j['compile_seconds']:.1f} s apart)")
    print(f"gymnasium SyncVectorEnv ({a.gym_envs} envs x {a.gym_steps} steps): {g['steps_per_s']:,.0f} steps/s")
    print(f"ratio {res['ratio']:.0f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
