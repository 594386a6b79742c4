"""Time one jitted composer step and whole closed-loop episodes (Eq. (12) of MATH.md) on the street crossing: p50 / p99.

    python experiments/bench_compose.py [--goal DIR --obstacle DIR] [--cars-per-lane 4] [--n 2000]

With no primitive directories it builds untrained GP primitives of the default
size (529 base points; the timing does not depend on the weights). Reports the
full step (8 obstacles by default: 2 lanes x 4 cars), and its parts: the GP
evaluations of all obstacles and the goal, and ``qcqp.solve`` alone, each as
the median and 99th percentile of ``--n`` calls synchronised with
``block_until_ready`` and interleaved in rounds with the others (this machine is
shared: a burst of load then hits every variant alike), plus the oracle's step
for comparison. Two jit styles:
``args`` (the composer's arrays are jit arguments, as in ``hjb-compose``) and
``const`` (closed over, as a deployed controller would be compiled).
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


def _untrained(kind: str, width: float, height: float, velocity):
    from hjb_jax import config as C
    from hjb_jax.primitive.core import Primitive

    cfg = C.TrainConfig()
    cfg.element.width, cfg.element.height, cfg.element.velocity = width, height, list(velocity)
    model = C.build_model(cfg)
    key = jax.random.PRNGKey(0)
    model = eqx.tree_at(lambda m: (m.mu_v, m.mu_u), model,
                        (jax.random.uniform(key, model.mu_v.shape),
                         jax.random.normal(key, model.mu_u.shape)))
    env = C.build_env(cfg)
    return Primitive(model=model, shape=env.shape, velocity=env.dynamics.velocity, cost=env.cost,
                     discount=jnp.float32(0.0), domain_radius=jnp.float32(cfg.env.domain_radius),
                     u_max=jnp.float32(1.0), kind=kind)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goal")
    ap.add_argument("--obstacle")
    ap.add_argument("--cars-per-lane", type=int, default=4)
    ap.add_argument("--n", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=100, help="closed-loop episodes (vmapped seeds)")
    ap.add_argument("--out", default=None, help="write the numbers as JSON here")
    a = ap.parse_args(argv)

    from hjb_jax import scenarios as S
    from hjb_jax.compose import composer as Cm
    from hjb_jax.compose.oracle import make_oracle
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.qcqp import exact as qcqp

    cfg = S.StreetCrossing(cars_per_lane=a.cars_per_lane)
    scene = S.street_scene(cfg)
    if a.goal and a.obstacle:
        goal, car = load_primitive(a.goal), load_primitive(a.obstacle)
    else:
        goal = _untrained("goal", 2.0, 2.0, (0.0, 0.0))
        car = _untrained("obstacle", 4.0, 2.0, (0.8, 0.0))
    comp = Cm.make_composer(S.element_specs(scene, goal, car), p=1.0, c=1.0, V_min=0.6,
                            domain_margin=1.0, pullback=0.6)
    cars = S.initial_cars(scene, jax.random.PRNGKey(0))
    agent = jnp.asarray([0.3, 1.5], jnp.float32)
    J = scene.n_cars
    out: dict = {"n_obstacles": J, "n_base": int(car.model.n_base), "calls": a.n,
                 "device": str(jax.devices()[0]), "cpu_count": os.cpu_count(),
                 "load_avg_1min": os.getloadavg()[0]}

    dyn, static = eqx.partition(comp, eqx.is_array)
    f_args = jax.jit(lambda d, p, e: Cm.compose_step(eqx.combine(d, static), p, e)[0])
    f_const = jax.jit(lambda p, e: Cm.compose_step(comp, p, e)[0])
    _, info = Cm.compose_step(comp, agent, cars)
    out["active_obstacles"] = int(np.asarray(info.active).sum())
    grp = comp.groups[0]

    def gp_only(d, p, e):
        c = eqx.combine(d, static)
        x = Cm.to_element_frame(p, e, grp.heading)
        return c.groups[0].primitive.model.value_policy(x), c.goal.model.value_policy(p[None])

    f_qp = jax.jit(lambda u, G, h: qcqp.solve(u, G, h, 1.0).u)
    orc = make_oracle(scene, c=1.0)
    od, ost = eqx.partition(orc, eqx.is_array)
    f_or = jax.jit(lambda d, p, e: eqx.combine(d, ost).step(p, e)[0])
    B = 256
    keys = jax.random.split(jax.random.PRNGKey(1), B)
    agents = jax.random.uniform(keys[0], (B, 2), minval=-3.0, maxval=8.0)
    carsB = jax.vmap(lambda k: S.initial_cars(scene, k))(keys)
    f_b = jax.jit(jax.vmap(lambda p, e: Cm.compose_step(comp, p, e)[0]))
    res = _time_all({
        "step_args": (f_args, (dyn, agent, cars)),
        "step_const": (f_const, (agent, cars)),
        "gp_evals": (jax.jit(gp_only), (dyn, agent, cars)),
        "qcqp_solve": (f_qp, (info.u_goal, info.G, info.rhs)),
        "oracle_step": (f_or, (od, agent, cars)),
    }, n=a.n)
    out.update(res)
    tb = _time_all({"vmap256": (f_b, (agents, carsB))}, n=max(a.n // 20, 20))["vmap256"]
    out["vmap256_per_step_us"] = round(tb["p50_us"] / B, 2)
    # Closed loop: whole street-crossing episodes, vmapped over 100 seeds (median of 5 calls).
    ep_keys = jax.random.split(jax.random.PRNGKey(2), a.episodes)
    for name, ctrl in (("learned", comp), ("oracle", orc)):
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
        out[f"closed_loop_{name}"] = {"episodes": a.episodes, "steps_per_episode": int(scene.horizon),
                                      "seconds": med, "episodes_per_s": a.episodes / med,
                                      "steps_per_s": a.episodes * int(scene.horizon) / med,
                                      "compile_seconds": compile_s - med}
    out["load_avg_1min_end"] = os.getloadavg()[0]
    print(json.dumps(out, indent=2))
    if a.out:
        with open(a.out, "w") as f:
            json.dump(out, f, indent=2)
    return out


if __name__ == "__main__":
    main()
