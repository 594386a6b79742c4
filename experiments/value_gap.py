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
"""

from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def measure(directory: str, dt: float) -> dict:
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
                    domain_radius=prim.domain_radius)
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
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("primitives", nargs="+")
    ap.add_argument("--dt", type=float, default=0.01, help="simulation step of the policy evaluation (s)")
    ap.add_argument("--json", help="write the figures here")
    a = ap.parse_args(argv)
    if not 0 < a.dt <= 0.1:
        ap.error(f"--dt must lie in (0, 0.1], got {a.dt}")
    rows = [measure(d, a.dt) for d in a.primitives]
    keys = ["value_rel_rmse", "policy_value_rel_rmse", "suboptimality_median", "suboptimality_max",
            "gap_spearman", "sigma_spearman", "coverage_1_gap", "coverage_2_gap",
            "coverage_1_sigma", "coverage_2_sigma", "coverage_1_both", "coverage_2_both", "not_reached"]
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
