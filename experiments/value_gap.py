"""Does the simulated gap ``V - V^pi`` rank a learned value's error where ``sigma_V`` does not?

    python experiments/value_gap.py PRIMITIVE_DIR [PRIMITIVE_DIR ...] [--dt 0.01] [--json out.json]

For each trained 2-D single-integrator primitive (``hjb-train`` output): the exact reference of its
element on the evaluation grid (the 0.1-spaced disc of radius 5 outside the element, as
``metrics.json`` uses), the gap ``V - V^pi`` of ``hjb_jax.learn.policy_eval`` at every grid point
(the primitive's own u*, simulated at step ``--dt``), and, against ``|V - V_exact|``:

- what the policy pays over the optimum, ``V^pi - V_exact`` (median and max, in units of max V),
  and ``V^pi``'s relative RMSE as an estimate of ``V_exact`` (beside V's own);
- the Spearman rank correlation of ``|gap|`` and, when the primitive has a posterior, of ``sigma_V``;
- the coverage of ``|V - V_exact| <= k s`` for k = 1, 2 with ``s = |gap|``, ``s = sigma_V`` and
  ``s = sqrt(sigma_V^2 + gap^2)``.

Points from which the policy does not reach the element in ``16 / dt`` steps are left out (counted).

``--field N`` also asks whether a *stored* field of the gap could do the same, as ``value_std``
would need (one basis evaluation per query, no rollout): ``|gap|`` at ``N`` fresh start states
(the simulator's start law, 30% within 1 m of the element) is fitted by ridge least squares on a
cubic B-spline of spacing ``--field-spacing``, and that field, evaluated on the grid, is compared
with the error: its Spearman correlation, and its coverage at k = 1, 2 after one scale ``c`` read
off the fitting states alone (the 68% quantile of ``|gap| / field`` there; no exact solution). The
``--json`` record also holds the field's coverage curve (which one factor ``beta`` over it would cover k = 1 and 2) and,
for a primitive with a posterior, ``sqrt((beta c field)^2 + J Sigma J^T)`` at ``beta = 1.5``: what
``trainer.posterior.error_field`` stores (``hjb_jax.learn.policy_eval.error_field``).
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def gap_field(prim, env, params, steps: int, n: int, spacing: float, seed: int = 123):
    """``(field, c)``: ``x (N, 2) -> field (N,)`` (clipped at 0), the ridge fit of ``|gap|`` at ``n``
    fresh starts on a B-spline of ``spacing``, and its scale ``c``
    (:func:`hjb_jax.learn.policy_eval.error_field`, what ``trainer.posterior.error_field`` stores)."""
    import jax
    import jax.numpy as jnp

    from hjb_jax.learn.policy_eval import error_field

    dt = float(params.dt)
    fitted, c, stats = error_field(prim.model, env, float(prim.discount), jax.random.PRNGKey(seed), n, dt,
                                   steps * dt, spacing)
    if fitted is None:
        raise SystemExit(f"--field: {stats['why']}")

    def field(x):
        return np.maximum(np.asarray(fitted.value(jnp.asarray(x, jnp.float32)), np.float64), 0.0)

    return field, c


def measure(directory: str, dt: float, field_n: int = 0, field_spacing: float = 0.3, beta: float = 1.5) -> dict:
    import jax
    from scipy.stats import spearmanr

    from hjb_jax.element.cost import Cost
    from hjb_jax.element.dynamics import ElementDynamics
    from hjb_jax.element.env import EnvParams
    from hjb_jax.learn.policy_eval import evaluation_params, value_gap
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.reference.choice import choose_reference

    prim = load_primitive(directory)
    if prim.robot.state_dim != 2:
        raise SystemExit(f"{directory}: value_gap.py handles 2-D single-integrator primitives only")
    ref = choose_reference(prim.shape, prim.velocity, Cost(prim.cost.q), prim.discount)
    grid, Vr, _ = ref.on_grid(prim.shape, 5.0)
    env = EnvParams(prim.shape, dynamics=ElementDynamics(prim.velocity), cost=Cost(prim.cost.q),
                    domain_radius=prim.domain_radius, near_fraction=0.3, near_band=1.0)
    params = evaluation_params(env, dt=dt)
    steps = int(round(16.0 / dt))
    gap, J, reached = jax.jit(lambda m, p, x: value_gap(m, p, x, steps, prim.discount))(prim.model, params, grid)
    V = np.asarray(prim.model.value(grid))
    gap, J, ok, Vr = np.asarray(gap), np.asarray(J), np.asarray(reached), np.asarray(Vr)
    err = np.abs(V - Vr)
    out = {"primitive": directory, "points": int(len(Vr)), "not_reached": int((~ok).sum()),
           "value_rel_rmse": float(np.sqrt(np.mean((V - Vr) ** 2)) / np.sqrt(np.mean(Vr ** 2))),
           "gap_spearman": float(spearmanr(np.abs(gap[ok]), err[ok]).correlation),
           "signed_gap_spearman": float(spearmanr(gap[ok], (V - Vr)[ok]).correlation),
           # what the learned policy pays over the optimum, in units of max V*
           "suboptimality_median": float(np.median(J[ok] - Vr[ok]) / Vr.max()),
           "suboptimality_max": float(np.max(J[ok] - Vr[ok]) / Vr.max()),
           # V^pi itself as an estimate of V* (the rel. RMSE that V has above)
           "policy_value_rel_rmse": float(np.sqrt(np.mean((J[ok] - Vr[ok]) ** 2)) / np.sqrt(np.mean(Vr[ok] ** 2)))}
    scales = {"gap": np.abs(gap[ok])}
    if prim.posterior is not None:
        sigma = np.asarray(prim.value_std(grid))[ok]
        out["sigma_spearman"] = float(spearmanr(sigma, err[ok]).correlation)
        scales.update({"sigma": sigma, "both": np.sqrt(sigma ** 2 + gap[ok] ** 2)})
    for name, s in scales.items():
        for k in (1, 2):
            out[f"coverage_{k}_{name}"] = float(np.mean(err[ok] <= k * s))
    if field_n:
        field, c = gap_field(prim, env, params, steps, field_n, field_spacing)
        s = c * field(grid)
        out.update({"field_spearman": float(spearmanr(s, err).correlation), "field_scale": c,
                    "field_coverage_1": float(np.mean(err <= s)), "field_coverage_2": float(np.mean(err <= 2 * s))})
        # the coverage of b * s at k = 1 and 2 is this curve at b and 2 b: which one scale would do
        out["field_coverage_curve"] = {f"{k:g}": float(np.mean(err <= k * s)) for k in (1.25, 1.5, 2.5, 3, 4)}
        if prim.posterior is not None:  # beta x the field beside the posterior's Laplace term (no branch gap)
            from hjb_jax.learn.posterior import _quad

            post = prim.posterior
            xin, _ = post._inside(grid)
            lap = np.maximum(np.asarray(_quad(post.critic, prim.model.critic_rows(xin))), 0.0)
            sl = np.sqrt((beta * s) ** 2 + lap)
            out.update({"beta": beta, "laplace_median": float(np.median(np.sqrt(lap))),
                        "field_median": float(np.median(beta * s)),
                        "beta_laplace_spearman": float(spearmanr(sl, err).correlation),
                        **{f"beta_laplace_coverage_{k}": float(np.mean(err <= k * sl)) for k in (1, 2, 3)}})
            # the field beside the posterior's own std, in quadrature
            sb = np.sqrt(np.asarray(prim.value_std(grid)) ** 2 + s ** 2)
            out.update({"field_sigma_spearman": float(spearmanr(sb, err).correlation),
                        **{f"field_sigma_coverage_{k}": float(np.mean(err <= k * sb)) for k in (1, 2, 3)}})
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("primitives", nargs="+")
    ap.add_argument("--dt", type=float, default=0.01, help="simulation step of the policy evaluation (s)")
    ap.add_argument("--field", type=int, default=0, metavar="N",
                    help="also fit a stored field of |gap| from N rollouts at fresh starts (0: no)")
    ap.add_argument("--field-spacing", type=float, default=0.3, help="that field's B-spline spacing")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args(argv)
    if not 0 < a.dt <= 0.1:
        ap.error(f"--dt must lie in (0, 0.1], got {a.dt}")
    if a.field < 0 or not 0.1 <= a.field_spacing <= 2.0:
        ap.error(f"--field must be >= 0 and --field-spacing in [0.1, 2] (got {a.field}, {a.field_spacing})")
    rows = [measure(d, a.dt, a.field, a.field_spacing) for d in a.primitives]
    keys = ["value_rel_rmse", "policy_value_rel_rmse", "suboptimality_median", "suboptimality_max",
            "gap_spearman", "sigma_spearman", "coverage_1_gap", "coverage_2_gap",
            "coverage_1_sigma", "coverage_2_sigma", "coverage_1_both", "coverage_2_both", "not_reached",
            "field_spearman", "field_scale", "field_coverage_1", "field_coverage_2", "field_sigma_spearman",
            "field_sigma_coverage_1", "field_sigma_coverage_2", "field_sigma_coverage_3"]
    print("| primitive | " + " | ".join(keys) + " |")
    print("|---" * (len(keys) + 1) + "|")
    for r in rows:
        print(f"| {r['primitive']} | " + " | ".join(f"{r[k]:.3g}" if k in r else "" for k in keys) + " |")
    if a.json:
        with open(a.json, "w") as f:
            json.dump(rows, f, indent=1)
    return 0


if __name__ == "__main__":
    sys.exit(main())
