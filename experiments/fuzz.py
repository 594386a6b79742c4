"""Closed-loop fuzz of the composed controller (issue 8): random scenes, batched rollouts.

    python experiments/fuzz.py [--n 1000] [--primitives DIR] [--max-obstacles 12]
                               [--horizon 300] [--seed 0] [--chunk 250] [--out FILE]

Each scene draws a goal (a 2x2 square 8-14 m from the start, in any direction), a
number of obstacles ``n`` in ``0..max_obstacles``, and for each obstacle a pose
(anywhere in a box 4 m around the start-goal segment, any heading), a size and a
constant speed along its heading in ``[0, 1.2]`` (so some outrun the agent,
``u_max = 1``). Obstacles that would start within 1 m of the agent or on the goal
are parked far away, where no trusted disc reaches (so they are inactive), which
keeps every array shape fixed: one jitted, vmapped ``lax.scan`` over time per chunk.

Controller: the learned composer of :mod:`hjb_jax.compose.composer` (default parameters).
With ``--primitives DIR`` (holding ``goal/`` and ``obstacle/`` written by hjb-train)
every obstacle uses the trained car primitive, so its size and speed are those the
primitive was trained with (poses, headings and counts stay random). Without it
every obstacle gets an *exact* primitive (:mod:`hjb_jax.primitive.exact`: the
closed-form V, u* of MATH.md Eq. (9) for its own size and speed; a traced pytree,
so 1,000 different scenes share one compile).

Counts (JSON to ``--out`` and a printed table): steps with any NaN/inf in ``u`` or
in the composer's ``ComposeInfo`` (must be 0), steps with ``|u| > u_max``, CBF
violations (the discrete condition of :func:`hjb_jax.scenarios.street.cbf_violations`),
infeasible QP steps, and episode outcomes (collision / success / timeout).
Exit status 1 if any step had a NaN/inf or |u| > u_max.

Measured (2-core CPU, shared; ``--n 1000``, defaults, seed 0), about 25 s each:

    primitives       NaN  |u|>u_max  CBF viol. (at feasible)  infeasible     collisions (all feasible)
    exact            0    0          1438 (0)    1.20%        2163 (1.78%)   12 (0)
    trained GP [1]   0    0          4124 (3309) 2.27%        1100 (0.60%)   12 (0)

[1] hjb-train element=goal / element=car at the default budget (V rel. RMSE 0.055 and
0.052). With exact primitives the CBF condition held at every step whose QP was
feasible, and every collision followed an infeasible step.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.compose import composer as Cm
from hjb_jax.compose.frames import to_element_frame
from hjb_jax.element.geometry import Rectangle
from hjb_jax.primitive.core import load_primitive
from hjb_jax.primitive.exact import exact_primitive
from hjb_jax.scenarios.metrics import cbf_violations

U_MAX, DT, AGENT_RADIUS, C_CBF = 1.0, 0.1, 0.1, 1.0
PARK = 1e4  # parked obstacles sit this far away (inactive: outside every trusted disc)
U_TOL = 1e-5


def exact(width, height, speed, kind="obstacle"):
    """An exact primitive (Eq. (9), lambda = 0) whose size and speed stay live leaves:
    ``method="exact_moving"`` even at speed 0, so ``composers`` can set them per scene."""
    return exact_primitive(Rectangle(width, height), (speed, 0.0), q=0.5, discount=0.0, domain_radius=5.5,
                           u_max=U_MAX, kind=kind, method="exact_moving")


# ----------------------------------------------------------------------------- scenes
def draw_scenes(n: int, J: int, seed: int, fixed: tuple | None = None) -> dict[str, np.ndarray]:
    """NumPy arrays, leading axis the scene. ``fixed = (width, height, speed)`` pins the
    obstacle size and speed (a trained primitive's)."""
    rng = np.random.default_rng(seed)
    start = rng.uniform(-2.0, 2.0, (n, 2))
    phi = rng.uniform(-math.pi, math.pi, n)
    goal = start + rng.uniform(8.0, 14.0, n)[:, None] * np.stack([np.cos(phi), np.sin(phi)], 1)
    count = rng.integers(0, J + 1, n)
    lo = np.minimum(start, goal) - 4.0
    hi = np.maximum(start, goal) + 4.0
    pos = lo[:, None] + (hi - lo)[:, None] * rng.uniform(size=(n, J, 2))
    heading = rng.uniform(-math.pi, math.pi, (n, J))
    if fixed is None:
        size = np.stack([rng.uniform(0.5, 4.0, (n, J)), rng.uniform(0.5, 2.0, (n, J))], -1)
        speed = rng.uniform(0.0, 1.2, (n, J))
    else:
        size = np.broadcast_to(np.asarray(fixed[:2], float), (n, J, 2)).copy()
        speed = np.full((n, J), float(fixed[2]))
    # rectangle sdf of the start and of the goal centre in each obstacle frame
    def sdf(p):
        d = p[:, None, :] - pos
        c, s = np.cos(heading), np.sin(heading)
        x = np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], -1)
        qd = np.abs(x) - 0.5 * size
        return np.linalg.norm(np.maximum(qd, 0.0), axis=-1) + np.minimum(qd.max(-1), 0.0)

    used = (np.arange(J)[None] < count[:, None]) & (sdf(start) > 1.0) & (sdf(goal) > 1.5)
    park = PARK + 50.0 * np.stack([np.arange(J), np.zeros(J)], -1)
    pos = np.where(used[..., None], pos, park[None])
    vel = speed[..., None] * np.stack([np.cos(heading), np.sin(heading)], -1)
    return {"start": start, "goal": goal, "pos": pos, "heading": heading, "size": size, "speed": speed,
            "vel": vel, "used": used}


def composers(sc: dict, J: int, prims: tuple | None):
    """One Composer pytree with a leading scene axis on every leaf that varies."""
    n = sc["start"].shape[0]
    if prims is None:
        goal = exact(2.0, 2.0, 0.0, kind="goal")
        obstacles = [exact(1.0, 1.0, 0.0) for _ in range(J)]  # one group each
    else:
        goal, car = prims
        obstacles = [car] * J  # one group, evaluated batched
    specs = [Cm.ElementSpec(goal, position=(0.0, 0.0), role="goal")]
    for j in range(J):
        specs.append(Cm.ElementSpec(obstacles[j], heading=0.0,
                                    velocity=tuple(np.asarray(obstacles[j].velocity, float)), c=C_CBF))
    template = Cm.make_composer(specs, u_max=U_MAX)
    f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    batched = jax.tree.map(lambda a: jnp.broadcast_to(a, (n, *a.shape)) if eqx.is_array(a) else a, template)
    batched = eqx.tree_at(lambda c: c.goal_position, batched, f32(sc["goal"]))
    if prims is None:
        for j, g in enumerate(batched.groups):
            (k,) = g.index
            vel = f32(np.stack([sc["speed"][:, k], 0 * sc["speed"][:, k]], -1))
            batched = eqx.tree_at(
                lambda c, j=j: (c.groups[j].heading, c.groups[j].primitive.model.shape.half_extents,
                                c.groups[j].primitive.shape.half_extents, c.groups[j].primitive.model.velocity,
                                c.groups[j].primitive.velocity),
                batched, (f32(sc["heading"][:, k:k + 1]), f32(0.5 * sc["size"][:, k]),
                          f32(0.5 * sc["size"][:, k]), vel, vel))
    else:
        (g,) = batched.groups
        batched = eqx.tree_at(lambda c: c.groups[0].heading, batched, f32(sc["heading"][:, list(g.index)]))
    return batched


# ----------------------------------------------------------------------------- rollouts
def _sdf_rect(x, half):
    qd = jnp.abs(x) - half
    return jnp.linalg.norm(jnp.maximum(qd, 0.0), axis=-1) + jnp.minimum(jnp.max(qd, -1), 0.0)


def rollout(comp, start, goal, p0, vel, heading, half, horizon: int):
    """One episode; ``lax.scan`` over ``horizon`` steps. Pure."""

    def clearance(pos, cars):
        return jnp.min(_sdf_rect(to_element_frame(pos, cars, heading), half), initial=jnp.inf) - AGENT_RADIUS

    def body(carry, k):
        pos, status = carry
        t = k.astype(jnp.float32) * DT
        cars = p0 + t * vel
        u, info = Cm.compose_step(comp, pos, cars, goal)
        finite = jnp.all(jnp.isfinite(u))
        for leaf in jax.tree.leaves(info):
            finite = finite & jnp.all(jnp.isfinite(leaf.astype(jnp.float32)))
        running = status == 0
        new_pos = pos + DT * jnp.where(running & jnp.all(jnp.isfinite(u)), u, 0.0)
        clear = clearance(new_pos, p0 + (t + DT) * vel)
        reached = jnp.all(jnp.abs(new_pos - goal) <= 1.0)
        outcome = jnp.where(clear <= 0.0, 2, jnp.where(reached, 1, 0))
        rec = (jnp.linalg.norm(u), info.h, info.active, info.feasible, finite, running)
        return (new_pos, jnp.where(running, outcome, status)), rec

    (_, status), rec = jax.lax.scan(body, (start, jnp.int32(0)), jnp.arange(horizon))
    return status, rec


@eqx.filter_jit
def rollout_batch(comp, start, goal, p0, vel, heading, half, horizon: int):
    return jax.vmap(rollout, in_axes=(0, 0, 0, 0, 0, 0, 0, None))(comp, start, goal, p0, vel, heading, half,
                                                                  horizon)


def fuzz(n: int = 1000, max_obstacles: int = 12, horizon: int = 300, seed: int = 0, chunk: int = 250,
         primitives: str | None = None, cbf_tol: float = 1e-2) -> dict:
    """Run ``n`` random scenes; returns the counts (see the module docstring)."""
    J = max_obstacles
    prims, fixed = None, None
    if primitives:
        d = Path(primitives)
        prims = (load_primitive(d / "goal"), load_primitive(d / "obstacle"))
        car = prims[1]
        if not hasattr(car.shape, "half_extents"):
            raise SystemExit("error: --primitives: the obstacle primitive must be a rectangle")
        w, h = (2 * np.asarray(car.shape.half_extents)).tolist()
        fixed = (w, h, float(np.linalg.norm(np.asarray(car.velocity))))
    sc = draw_scenes(n, J, seed, fixed)
    chunk = min(chunk, n)
    tot: dict[str, float] = {k: 0 for k in ("steps", "nan_steps", "u_bound_violations", "cbf_violations",
                                            "cbf_pairs", "cbf_violations_feasible", "infeasible_steps",
                                            "collisions", "successes",
                                            "timeouts", "collisions_all_feasible")}
    t0 = time.perf_counter()
    compile_s = None
    for s0 in range(0, n, chunk):
        idx = np.arange(s0, s0 + chunk) % n  # the last chunk wraps (same shapes: no recompile)
        keep = np.arange(s0, s0 + chunk) < n
        part = {k: v[idx] for k, v in sc.items()}
        comp = composers(part, J, prims)
        f32 = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
        t1 = time.perf_counter()
        status, rec = jax.block_until_ready(rollout_batch(
            comp, f32(part["start"]), f32(part["goal"]), f32(part["pos"]), f32(part["vel"]),
            f32(part["heading"]), f32(0.5 * part["size"]), horizon))
        if compile_s is None:
            compile_s = time.perf_counter() - t1
        status = np.asarray(status)[keep]
        unorm, h, active, feas, finite, alive = (np.asarray(a)[keep] for a in rec)
        ep = SimpleNamespace(h=h, active=active, alive=alive)
        viol = cbf_violations(ep, np.full(J, C_CBF), DT, cbf_tol)
        tot["steps"] += int(alive.sum())
        tot["nan_steps"] += int((~finite & alive).sum())
        tot["u_bound_violations"] += int(((unorm > U_MAX * (1 + U_TOL)) & alive).sum())
        tot["cbf_violations"] += int(viol.sum())
        tot["cbf_violations_feasible"] += int((viol & feas[:, :-1]).sum())  # the QP at step k was feasible
        tot["cbf_pairs"] += int(alive[:, 1:].sum())
        tot["infeasible_steps"] += int((~feas & alive).sum())
        tot["collisions"] += int((status == 2).sum())
        tot["successes"] += int((status == 1).sum())
        tot["timeouts"] += int((status == 0).sum())
        tot["collisions_all_feasible"] += int(((status == 2) & np.all(feas | ~alive, axis=1)).sum())
    wall = time.perf_counter() - t0
    out = {"scenes": n, "max_obstacles": J, "horizon": horizon, "seed": seed,
           "primitives": primitives or "exact (MATH.md Eq. (9))",
           "obstacles_mean": float(sc["used"].sum(1).mean()),
           "obstacles_max": int(sc["used"].sum(1).max()), **tot,
           "cbf_violation_rate": tot["cbf_violations"] / max(tot["cbf_pairs"], 1),
           "infeasible_rate": tot["infeasible_steps"] / max(tot["steps"], 1),
           "collision_rate": tot["collisions"] / n, "success_rate": tot["successes"] / n,
           "cbf_tol": cbf_tol, "wall_seconds": wall, "first_chunk_seconds_incl_compile": compile_s,
           "device": str(jax.devices()[0])}
    return out


def table(m: dict) -> str:
    rows = [("scenes", m["scenes"]), ("obstacles per scene (mean / max)", f"{m['obstacles_mean']:.2f} / "
                                      f"{m['obstacles_max']}"),
            ("steps taken", m["steps"]), ("NaN/inf steps (must be 0)", m["nan_steps"]),
            ("|u| > u_max steps", m["u_bound_violations"]),
            ("CBF violations (steps, rate)", f"{m['cbf_violations']} ({m['cbf_violation_rate']:.2%})"),
            ("  of which at a feasible step", m["cbf_violations_feasible"]),
            ("infeasible QP steps (rate)", f"{m['infeasible_steps']} ({m['infeasible_rate']:.2%})"),
            ("collisions (episodes)", m["collisions"]),
            ("  of which every step feasible", m["collisions_all_feasible"]),
            ("successes / timeouts", f"{m['successes']} / {m['timeouts']}"),
            ("wall seconds", f"{m['wall_seconds']:.1f}")]
    w = max(len(k) for k, _ in rows)
    return "\n".join(f"{k:<{w}}  {v}" for k, v in rows)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=1000, help="number of random scenes")
    ap.add_argument("--primitives", default=None, help="directory with goal/ and obstacle/ primitives")
    ap.add_argument("--max-obstacles", type=int, default=12)
    ap.add_argument("--horizon", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--chunk", type=int, default=250, help="scenes per jitted call")
    ap.add_argument("--out", default="experiments/out/fuzz.json")
    a = ap.parse_args(argv)
    for k in ("n", "max_obstacles", "horizon", "chunk"):
        if getattr(a, k) < (0 if k == "max_obstacles" else 1):
            print(f"error: --{k.replace('_', '-')} must be >= {0 if k == 'max_obstacles' else 1} "
                  f"(got {getattr(a, k)})", file=sys.stderr)
            return 2
    m = fuzz(a.n, a.max_obstacles, a.horizon, a.seed, a.chunk, a.primitives)
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    Path(a.out).write_text(json.dumps(m, indent=2))
    print(table(m))
    print(f"wrote {a.out}")
    return 0 if m["nan_steps"] == 0 and m["u_bound_violations"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
