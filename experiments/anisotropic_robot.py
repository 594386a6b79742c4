"""A user-defined robot trained with no change to the learner (issue 15, item 1).

The robot is a point with anisotropic actuation, ``pdot = g u`` with ``g = diag(1, 0.3)``: it moves
a third as fast sideways (y) for the same effort. It is a small ``eqx.Module`` subclass of
``hjb_jax.element.robots.Robot``; the env runs it through ``RelativeDynamics``, the learner reads
its transitions only (it never sees ``g``), and both references of ``hjb_jax.reference`` (the d-D
grid and trajectory optimisation) solve its HJB through its simulator. The script trains the
sparse critic on the static 4x2 rectangle and prints the errors against the grid reference, the
two references against each other at sampled states, and the learned V beside the point mass's
(which this robot cannot match: sideways is expensive).

    .venv/bin/python experiments/anisotropic_robot.py [--seed 0] [--n-envs 8000] [--out DIR]

Writes ``metrics.json`` and ``value.png`` into ``--out`` (default ``outputs/anisotropic``).
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import ClassVar

import jax.numpy as jnp
import numpy as np

from hjb_jax.element import env as envlib
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.robots import RelativeDynamics, Robot, rotate
from hjb_jax.learn.rules import SubsolutionSettings, Task, maximal_subsolution
from hjb_jax.learn.train import train
from hjb_jax.models.bspline import BSplineModel
from hjb_jax.reference.exact import evaluation_grid, metrics
from hjb_jax.reference.grid_nd import grid_solve_nd
from hjb_jax.reference.trajopt import trajopt_values


class Anisotropic(Robot):
    """``pdot = diag(1, gy) u`` in the robot's frame, which is the element's frame here (the
    element never turns, and this robot has no heading of its own: its actuation axes are the
    world's). Relative state ``x = P - p`` in R^2, ``f = -v_elem``, ``g = diag(1, gy)``, ``R = I``."""

    name: ClassVar[str] = "anisotropic"
    state_dim: ClassVar[int] = 2
    input_dim: ClassVar[int] = 2
    periodic: ClassVar[tuple[bool, ...]] = (False, False)
    gy: float = 0.3

    def f(self, x, v_elem):
        return -jnp.broadcast_to(jnp.asarray(v_elem, x.dtype), x.shape)

    def g(self, x):
        return jnp.diag(jnp.asarray([1.0, self.gy], x.dtype))

    def relative_state(self, world_state, elem_pos, elem_heading, elem_vel_world):
        return rotate(-jnp.asarray(elem_heading), jnp.asarray(world_state) - jnp.asarray(elem_pos))

    def world_xdot(self, world_state, u):
        return jnp.asarray(u, world_state.dtype) * jnp.asarray([1.0, self.gy], world_state.dtype)


def main(argv=None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--n-envs", type=int, default=8000)
    ap.add_argument("--out", default="outputs/anisotropic")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)

    robot, shape, q, discount = Anisotropic(), geometry.Rectangle(4.0, 2.0), 0.5, 0.1
    # exploration inputs in the disc that holds every u* (|u*| <= sqrt(2 q) for a static element)
    params = envlib.EnvParams(shape, RelativeDynamics(robot, (0.0, 0.0)), Cost(q), u_bound=2.0 * np.sqrt(2 * q),
                              near_fraction=0.3, domain_radius=5.5)
    model = BSplineModel.on_disc(5.5, 0.2, smoothness=0.05)
    rule = maximal_subsolution(SubsolutionSettings(max_contacts=24000, n_positivity=4000))
    t0 = time.perf_counter()
    model, hist = train(params, model, rule, Task(params.cost, jnp.float32(discount)), epochs=1,
                        n_envs=args.n_envs, n_steps=50, seed=args.seed, progress=True)
    seconds = time.perf_counter() - t0

    ref = grid_solve_nd(robot, shape, (0.0, 0.0), q, discount)
    grid = evaluation_grid(shape, 5.0, spacing=0.1)
    V, u = model.value_policy(grid)
    m = {k: float(v) for k, v in metrics(V, u, ref.value(grid), ref.policy(grid)).items()}
    m.update(train_seconds=seconds, env_steps=args.n_envs * 50, reference="grid_nd")

    # the two references at sampled states (independent methods)
    rng = np.random.default_rng(args.seed)
    starts = np.asarray(grid)[rng.choice(grid.shape[0], 24, replace=False)]
    Vt, _ = trajopt_values(robot, shape, (0.0, 0.0), q, discount, jnp.asarray(starts, jnp.float32))
    Vg = ref.value(jnp.asarray(starts, jnp.float32))
    m["references_rel_rmse"] = float(jnp.sqrt(jnp.mean((Vt - Vg) ** 2)) / jnp.sqrt(jnp.mean(Vg**2)))
    # the point mass's exact V: what this robot is not
    from hjb_jax.reference.choice import choose_reference

    Vsi, _ = choose_reference(shape, (0.0, 0.0), Cost(q), discount).fn(grid)
    m["point_mass_rel_rmse"] = float(jnp.sqrt(jnp.mean((Vsi - ref.value(grid)) ** 2))
                                     / jnp.sqrt(jnp.mean(ref.value(grid) ** 2)))
    (out / "metrics.json").write_text(json.dumps(m, indent=2))

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    g = np.linspace(-5, 5, 121, dtype=np.float32)
    X, Y = np.meshgrid(g, g)
    P = jnp.asarray(np.stack([X.ravel(), Y.ravel()], -1))
    mask = (np.linalg.norm(np.asarray(P), axis=1) > 5) | (np.asarray(shape.sdf(P)) <= 0)
    fig, axs = plt.subplots(1, 2, figsize=(11, 5))
    for ax, vals, title in ((axs[0], model.value(P), "learned V, g = diag(1, 0.3)"),
                            (axs[1], ref.value(P), "grid reference")):
        Z = np.ma.array(np.asarray(vals).reshape(X.shape), mask=mask.reshape(X.shape))
        cs = ax.contourf(X, Y, Z, levels=20, cmap="viridis")
        o = np.asarray(shape.outline())
        ax.fill(o[:, 0], o[:, 1], color="0.3")
        ax.set_aspect("equal")
        ax.set_title(title)
        fig.colorbar(cs, ax=ax)
    fig.tight_layout()
    fig.savefig(out / "value.png", dpi=110)
    plt.close(fig)
    print(json.dumps(m, indent=2))
    return m


if __name__ == "__main__":
    main()
