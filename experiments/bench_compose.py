"""Time one jitted composer step and whole closed-loop episodes (Eq. (12) of MATH.md) on the street crossing: p50 / p99.

    python experiments/bench_compose.py [--model gp|bspline|both] [--goal DIR --obstacle DIR]
                                        [--cars-per-lane 4] [--n 2000] [--sync-dispatch]

With no primitive directories it builds untrained primitives of the default size of each
``--model`` (GP: 529 base points; B-spline: the refined default grid of ``model=bspline``,
6,536 weights, of which a query reads 16), with random weights (the timing does not depend
on them). ``both`` (the default) times GP primitives, the baseline, and B-spline
primitives in the same process, interleaved. Reports, per model, the full step (8
obstacles by default: 2 lanes x 4 cars) and where its time goes:

* ``obstacle_evals``: V and u* of all obstacles (one batched call of the shared primitive,
  frame transform included); ``goal_eval``: u* of the goal primitive; ``frames``: the frame
  transforms alone;
* ``rows``: everything of a step but the QP (Eq. (11) for every obstacle and u_g);
* ``qcqp_solve``: ``qcqp.solve`` alone on the step's rows;

each as the median and 99th percentile of ``--n`` calls synchronised with
``block_until_ready`` and interleaved in rounds with the others (this machine is shared:
a burst of load then hits every variant alike), next to ``dispatch_floor`` (a jitted
identity: the cost of any call), plus the oracle's step for comparison. Two jit styles:
``args`` (the composer's arrays are jit arguments, as in ``hjb-compose``) and
``const`` (closed over, as a deployed controller would be compiled).

JAX's CPU client runs any program of more than 1,000 flops on a worker thread and makes the
caller wait for it (two thread hand-offs per call: several microseconds, and a chance to be
descheduled on a loaded machine). ``--sync-dispatch`` sets ``jax_cpu_enable_async_dispatch =
False`` for the whole process (a controller that calls one step per control tick gains nothing
from asynchronous dispatch), so that every call runs on the calling thread; it cannot be
changed within one process, so compare it with a default run made just before or after.
"""

from __future__ import annotations

import argparse
import json
import os
import time

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np


def _time_all(fns: dict, n: int, rounds: int = 10, warmup: int = 20) -> dict[str, dict]:
    """Time each ``name -> (f, args)`` over ``n`` calls in total, interleaved in ``rounds``
    rounds (so that a burst of load on this shared machine hits all of them alike).
    Wall p50 / p99 over all calls, the best round's p50, and the mean process CPU time."""
    for f, args in fns.values():
        for _ in range(warmup):
            jax.block_until_ready(f(*args))
    per = max(n // rounds, 1)
    ts = {k: [] for k in fns}
    cs = {k: [] for k in fns}
    p50s = {k: [] for k in fns}
    for _ in range(rounds):
        for k, (f, args) in fns.items():
            t_round = []
            for _ in range(per):
                c0, t0 = time.process_time(), time.perf_counter()
                jax.block_until_ready(f(*args))
                t_round.append(time.perf_counter() - t0)
                cs[k].append(time.process_time() - c0)
            ts[k] += t_round
            p50s[k].append(np.median(t_round))
    out = {}
    for k in fns:
        t = np.asarray(ts[k]) * 1e6
        out[k] = {"p50_us": round(float(np.median(t)), 1), "p99_us": round(float(np.percentile(t, 99)), 1),
                  "best_round_p50_us": round(float(np.min(p50s[k]) * 1e6), 1),
                  "cpu_mean_us": round(float(np.mean(cs[k]) * 1e6), 1)}
    return out


def _untrained(kind: str, width: float, height: float, velocity, model: str = "gp"):
    """A primitive of the default ``model=<model>`` size for this element, with random heads."""
    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config
    from hjb_jax.primitive.core import Primitive

    # hjb-train's own config for the model, budget included: the B-spline's grid follows the budget
    # (model.knot_spacing=null), and at its default 400,000 transitions it is the 0.2 refined grid
    cfg, _ = train_config([f"model={model}"])
    cfg.element.width, cfg.element.height, cfg.element.velocity = width, height, list(velocity)
    m = C.build_model(cfg)
    kv, ku = jax.random.split(jax.random.PRNGKey(0))
    m = m.with_heads(jax.random.uniform(kv, m.critic_weights().shape),
                     jax.random.normal(ku, m.actor_weights().shape))
    env = C.build_env(cfg)
    return Primitive(model=m, shape=env.shape, velocity=env.dynamics.velocity, cost=env.cost,
                     discount=jnp.float32(0.0), domain_radius=jnp.float32(cfg.env.domain_radius),
                     u_max=jnp.float32(1.0), kind=kind)


def _weights(prim) -> int:
    """Number of critic weights of a primitive's model (base points for a GP)."""
    m = prim.model
    return int(m.critic_weights().shape[0]) if hasattr(m, "critic_weights") else -1


def _model_fns(name: str, comp, agent, cars) -> tuple[dict, dict]:
    """The timed variants of one composer (``name/...`` -> (f, args)) and what its step sees."""
    from hjb_jax.compose import composer as Cm
    from hjb_jax.compose.frames import to_element_frame
    from hjb_jax.qcqp import exact as qcqp

    dyn, static = eqx.partition(comp, eqx.is_array)
    grp = comp.groups[0]
    u, info = Cm.compose_step(comp, agent, cars)

    def obstacles(p, e):
        return grp.primitive.model.value_policy(to_element_frame(p, e, grp.heading))

    def rows(p, e):  # one output, like the step (each returned array costs a little)
        _, i = Cm.compose_step(comp, p, e)
        return jnp.concatenate([i.G.ravel(), i.rhs, i.u_goal])

    fns = {
        f"{name}/step_args": (jax.jit(lambda d, p, e: Cm.compose_step(eqx.combine(d, static), p, e)[0]),
                              (dyn, agent, cars)),
        f"{name}/step_const": (jax.jit(lambda p, e: Cm.compose_step(comp, p, e)[0]), (agent, cars)),
        f"{name}/obstacle_evals": (jax.jit(obstacles), (agent, cars)),
        f"{name}/goal_eval": (jax.jit(lambda p: comp.goal.model.value_policy(p[None])[1]), (agent,)),
        f"{name}/frames": (jax.jit(lambda p, e: to_element_frame(p, e, grp.heading)), (agent, cars)),
        f"{name}/rows": (jax.jit(rows), (agent, cars)),
        f"{name}/qcqp_solve": (jax.jit(lambda u, G, h: qcqp.solve(u, G, h, 1.0).u), (info.u_goal, info.G, info.rhs)),
    }
    active = np.asarray(info.active)
    seen = {"model": type(grp.primitive.model).__name__, "active_obstacles": int(active.sum()),
            "qp_binding": bool(active.any() and not np.allclose(np.asarray(u), np.asarray(info.u_goal), atol=1e-6))}
    return fns, seen


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=["gp", "bspline", "both"], default="both",
                    help="untrained primitives to time (both: GP, the baseline, and B-spline in one process)")
    ap.add_argument("--goal", help="a saved goal primitive (with --obstacle: time these instead of --model)")
    ap.add_argument("--obstacle")
    ap.add_argument("--cars-per-lane", type=int, default=4)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=100, help="closed-loop episodes (vmapped seeds); 0: skip")
    ap.add_argument("--sync-dispatch", action="store_true",
                    help="jax_cpu_enable_async_dispatch = False for this process (see the module docstring)")
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    a = ap.parse_args(argv)
    if a.sync_dispatch:  # before the CPU client exists (it reads the flag once)
        jax.config.update("jax_cpu_enable_async_dispatch", False)

    from hjb_jax import scenarios as S
    from hjb_jax.compose import composer as Cm
    from hjb_jax.compose.oracle import make_oracle
    from hjb_jax.primitive.core import load_primitive

    cfg = S.StreetCrossing(cars_per_lane=a.cars_per_lane)
    scene = S.street_scene(cfg)
    if a.goal and a.obstacle:
        prims = {"loaded": (load_primitive(a.goal), load_primitive(a.obstacle))}
    else:
        kinds = ["gp", "bspline"] if a.model == "both" else [a.model]
        prims = {k: (_untrained("goal", 2.0, 2.0, (0.0, 0.0), k), _untrained("obstacle", 4.0, 2.0, (0.8, 0.0), k))
                 for k in kinds}
    comps = {k: Cm.make_composer(S.element_specs(scene, goal, car), p=1.0, c=1.0, V_min=0.6,
                                 domain_margin=1.0, pullback=0.6) for k, (goal, car) in prims.items()}
    cars = S.initial_cars(scene, jax.random.PRNGKey(0))
    agent = jnp.asarray([0.3, 1.5], jnp.float32)
    J = scene.n_cars
    out: dict = {"n_obstacles": J, "calls": a.n, "models_timed": list(comps),
                 "sync_dispatch": bool(a.sync_dispatch),
                 "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(),
                 "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
                 "load_avg_1min": os.getloadavg()[0]}

    orc = make_oracle(scene, c=1.0)
    od, ost = eqx.partition(orc, eqx.is_array)
    fns = {"dispatch_floor": (jax.jit(lambda p, e: p), (agent, cars)),
           "oracle_step": (jax.jit(lambda d, p, e: eqx.combine(d, ost).step(p, e)[0]), (od, agent, cars))}
    models = {}
    for k, comp in comps.items():
        f, models[k] = _model_fns(k, comp, agent, cars)
        models[k]["weights"] = _weights(prims[k][1])
        fns.update(f)
    res = _time_all(fns, n=a.n)
    out["dispatch_floor"], out["oracle_step"] = res["dispatch_floor"], res["oracle_step"]
    for k in comps:
        models[k].update({key.split("/", 1)[1]: v for key, v in res.items() if key.startswith(k + "/")})

    B = 256
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    agents = jax.random.uniform(keys[0], (B, 2), minval=-3.0, maxval=8.0)
    carsB = jax.vmap(lambda k: S.initial_cars(scene, k))(keys)
    tb = _time_all({k: (jax.jit(jax.vmap(lambda p, e, c=c: Cm.compose_step(c, p, e)[0])), (agents, carsB))
                    for k, c in comps.items()}, n=max(a.n // 20, 20))
    for k in comps:
        models[k]["vmap256_per_step_us"] = round(tb[k]["p50_us"] / B, 2)
    # Closed loop: whole street-crossing episodes, vmapped over 100 seeds (median of 5 calls).
    ep_keys = jax.random.split(jax.random.PRNGKey(2), max(a.episodes, 1))
    controllers = list(comps.items()) + [("oracle", orc)] if a.episodes > 0 else []
    for name, ctrl in controllers:
        f_roll = jax.jit(lambda k, c=ctrl: S.rollout_batch(scene, c, k))
        t0 = time.perf_counter()
        jax.block_until_ready(f_roll(ep_keys))
        compile_s = time.perf_counter() - t0
        ts = []
        for _ in range(5):
            t0 = time.perf_counter()
            jax.block_until_ready(f_roll(ep_keys))
            ts.append(time.perf_counter() - t0)
        med = float(np.median(ts))
        cl = {"episodes": a.episodes, "steps_per_episode": int(scene.horizon), "seconds": med,
              "episodes_per_s": a.episodes / med, "steps_per_s": a.episodes * int(scene.horizon) / med,
              "compile_seconds": compile_s - med}
        if name == "oracle":
            out["closed_loop_oracle"] = cl
        else:
            models[name]["closed_loop"] = cl
    out["models"] = models
    # The GP composer is the baseline: its numbers also stay under the top-level keys that
    # bench.py and earlier runs read (step_const, step_args, gp_evals, ...).
    base = "gp" if "gp" in models else next(iter(models))
    bm = models[base]
    out.update({"n_base": bm["weights"], "active_obstacles": bm["active_obstacles"],
                "step_args": bm["step_args"], "step_const": bm["step_const"],
                "gp_evals": bm["obstacle_evals"], "qcqp_solve": bm["qcqp_solve"],
                "vmap256_per_step_us": bm["vmap256_per_step_us"]})
    if "closed_loop" in bm:
        out["closed_loop_learned"] = bm["closed_loop"]
    out["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
