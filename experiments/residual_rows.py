"""Diagnostic: Eq. (11) rows corrected by the learned pair's own HJB residual, in the dense crossing.

    python experiments/residual_rows.py --goal GOAL_DIR --car CAR_DIR [--mode transitions|model|none]
        [--seeds 0 1 2] [--episodes 200] [--spacing 0.3] [--transitions 400000] [OVERRIDES ...]

Eq. (11) predicts ``Vdot(u)`` of each obstacle primitive model-free, through the HJB equality
``C(u*) + grad V . (f + g u*) - lambda V = 0``. For a learned pair ``(V, u*)`` that equality has a
residual ``r(x)``, and the true ``Vdot(u)`` is the row's prediction plus ``r`` (plus a cross term,
small when ``u*`` is the critic's greedy input). Where ``r < 0`` the row over-predicts ``Vdot`` and
``h`` can drift below 0 with no row violated: the learned primitives' grazing collisions in the
dense crossing (docs/composition.md). This script tightens every car row by the negative part,
``b <- b + min(r, 0)``, and runs the dense crossing:

- ``--mode transitions`` (model-free): ``r_i = A_critic(x_i, u_i) - 1/2 |u_i - u*(x_i)|^2`` on
  ``--transitions`` exploration transitions of the car's own task (the quadratic advantage; only
  ``x``, ``u``, the observed ``xdot`` and the cost), its negative part fitted by ridge least
  squares on a cubic B-spline of spacing ``--spacing``, read at the agent's relative state;
- ``--mode model``: ``r(x) = C(u*) + grad V . (u* - v) - lambda V`` at the agent's relative
  state, with ``g = I``, ``f = -v`` (known for the point mass only: a check of the mechanism);
- ``--mode none``: the rows as they are.

It patches ``hjb_jax.compose.composer.cbf_row`` and the car's model class in this process (the
correction travels as a third column of the car's ``u*``); it is a measurement, not a setting.
Single-integrator car primitives with ``R = I`` only.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

import numpy as np

DENSE = ["scenario.lane_y=[3,7,11]", "scenario.lane_direction=[1,-1,1]", "scenario.cars_per_lane=5",
         "scenario.car_gap=6.5", "scenario.goal=[0,14]", "V_min=0.3", "figures=false"]


def residual_field(car, n_transitions: int, spacing: float, seed: int = 777):
    """``x (N, 2) -> min(field, 0) (N,)``: the negative part of the quadratic-advantage residual on
    ``n_transitions`` exploration transitions of the car's task, ridge-fitted on a B-spline."""
    import jax
    import jax.numpy as jnp

    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config
    from hjb_jax.element import env as envlib
    from hjb_jax.learn.policy_eval import fit_field
    from hjb_jax.runs.batches import exploration

    v = [float(a) for a in np.asarray(car.velocity)]
    cfg = train_config(["element=car", f"element.velocity=[{v[0]},{v[1]}]", f"discount={float(car.discount)}",
                        f"cost.q={float(car.cost.q)}"])[0]
    built = C.build(C.validate(cfg))
    n_envs = max(1, n_transitions // int(cfg.trainer.n_steps))
    tr = envlib.flatten(exploration(built.env, jax.random.PRNGKey(seed), n_envs, int(cfg.trainer.n_steps)))
    m = car.model
    adv = tr.cost + jnp.sum(m.grad_value(tr.x) * tr.xdot, -1) - float(car.discount) * m.value(tr.x)
    r = np.asarray(adv - 0.5 * jnp.sum((tr.u - m.policy(tr.x)) ** 2, -1))
    field = fit_field(np.asarray(tr.x), np.minimum(r, 0.0), float(car.domain_radius) + 0.1, spacing)
    print(f"  {len(r):,} transitions: r < -0.05 on {np.mean(r < -0.05):.3f}, median r {np.median(r):.4f}", flush=True)
    return lambda x: jnp.minimum(field.value(x), 0.0)


def model_residual(car):
    """``x -> min(r(x), 0)`` with ``g = I``, ``f = -v`` (the point mass's dynamics; a check)."""
    import jax.numpy as jnp

    v, q, lam = jnp.asarray(car.velocity), float(car.cost.q), float(car.discount)
    m = car.model

    def r(x):
        u = m.policy(x)
        return jnp.minimum(0.5 * jnp.sum(u * u, -1) + q + jnp.sum(m.grad_value(x) * (u - v), -1) - lam * m.value(x),
                           0.0)

    return r


def install(correction) -> None:
    """Patch the composer's row and the car loader so that each car row's ``b`` gains ``correction(x)``."""
    import equinox as eqx
    import jax.numpy as jnp

    import hjb_jax.compose.composer as CM
    import hjb_jax.runs.compose as RC

    def corrected(model_cls):
        class Corrected(model_cls):
            def value_policy(self, x):
                V, u = model_cls.value_policy(self, x)
                return V, jnp.concatenate([u, correction(x)[:, None]], -1)
        return Corrected

    def swap(m):
        new = object.__new__(corrected(type(m)))
        for f in dataclasses.fields(type(m)):
            object.__setattr__(new, f.name, getattr(m, f.name))
        return new

    row0 = CM.cbf_row

    def row(V, u_star, prim, c, p, V_min, v_floor=1e-6, sign=1):
        if u_star.shape[-1] == 3:
            a, b, h = row0(V, u_star[:, :2], prim, c, p, V_min, v_floor, sign)
            return a, b + u_star[:, 2], h
        return row0(V, u_star, prim, c, p, V_min, v_floor, sign)

    CM.cbf_row = row
    load0 = RC._learned_primitives

    def load(cfg):
        goal, car = load0(cfg)
        return goal, eqx.tree_at(lambda p: p.model, car, swap(car.model))

    RC._learned_primitives = load


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goal", required=True)
    ap.add_argument("--car", required=True)
    ap.add_argument("--mode", choices=("transitions", "model", "none"), default="transitions")
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--spacing", type=float, default=0.3)
    ap.add_argument("--transitions", type=int, default=400_000)
    ap.add_argument("overrides", nargs="*", help="extra hjb-compose overrides (e.g. deadlock=tangent)")
    a = ap.parse_args(argv)
    if a.episodes < 1 or a.transitions < 1000 or not 0.1 <= a.spacing <= 2.0:
        ap.error("--episodes >= 1, --transitions >= 1000 and --spacing in [0.1, 2] are required")
    from hjb_jax.cli.compose import compose_config
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.runs.compose import run_compose

    car = load_primitive(a.car)
    if car.robot.state_dim != 2 or not np.allclose(np.asarray(car.cost.R), np.eye(2)):
        ap.error(f"{a.car}: a single-integrator car primitive with R = I is needed")
    if a.mode != "none":
        install(residual_field(car, a.transitions, a.spacing) if a.mode == "transitions" else model_residual(car))
    rows = []
    for seed in a.seeds:
        cfg, d = compose_config(DENSE + [f"episodes={a.episodes}", f"goal={a.goal}", f"obstacle={a.car}",
                                         f"seed={seed}", f"out_dir=outputs/residual_rows/{a.mode}-s{seed}",
                                         *a.overrides])
        m = run_compose(cfg, resolved=d)
        row = {"mode": a.mode, "seed": seed, **{k: m[k] for k in (
            "success_rate", "collision_rate", "timeout_rate", "cbf_violation_rate", "min_clearance")}}
        rows.append(row)
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
