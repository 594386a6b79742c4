"""The dense crossing with and without ``row_residual=true``, over composer seeds: one table.

    python experiments/residual_rows.py --goal GOAL_DIR --car CAR_DIR [--seeds 0 1 2] [--episodes 200]
        [--out outputs/residual_rows] [OVERRIDES ...]

Each obstacle row of Eq. (11) predicts ``Vdot(u)`` through the HJB equality at ``u*``; for a learned
pair that equality has a residual ``r``, and the row's error is exactly ``r(x, u)``
(``hjb_jax.learn.row_residual``). ``row_residual=true`` adds the stored ``min(r, 0)`` (fitted at
training on held-out transitions: model-free) to every car row. This script runs the dense
crossing of docs/composition.md (3 lanes, 5 cars per lane, centre gaps 6.5 m, ``V_min = 0.3``)
for each composer seed, off and on, and prints one JSON row per run and a summary table.

``OVERRIDES`` are more hjb-compose keys for every run (for example ``deadlock=tangent``, or
``scenario=dense_traffic``). The car primitive must store a row residual (``hjb-train`` does by
default: ``trainer.row_residual.enabled``); an older one is refused with the composer's message.
"""

from __future__ import annotations

import argparse
import json
import sys

DENSE = ["scenario.lane_y=[3,7,11]", "scenario.lane_direction=[1,-1,1]", "scenario.cars_per_lane=5",
         "scenario.car_gap=6.5", "scenario.goal=[0,14]", "V_min=0.3", "figures=false", "gif=false"]
KEYS = ("success_rate", "collision_rate", "timeout_rate", "cbf_violation_rate", "min_clearance")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--goal", required=True)
    ap.add_argument("--car", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--episodes", type=int, default=200)
    ap.add_argument("--out", default="outputs/residual_rows")
    ap.add_argument("overrides", nargs="*", help="extra hjb-compose overrides (e.g. deadlock=tangent)")
    a = ap.parse_args(argv)
    if a.episodes < 1:
        ap.error("--episodes must be >= 1")
    from hjb_jax.cli.compose import compose_config
    from hjb_jax.runs.compose import run_compose

    rows = []
    for on in (False, True):
        for seed in a.seeds:
            tag = f"{'on' if on else 'off'}-s{seed}"
            cfg, d = compose_config(DENSE + [f"episodes={a.episodes}", f"goal={a.goal}", f"obstacle={a.car}",
                                             f"seed={seed}", f"out_dir={a.out}/{tag}",
                                             f"row_residual={str(on).lower()}", *a.overrides])
            m = run_compose(cfg, resolved=d)
            rows.append({"row_residual": on, "seed": seed, **{k: m[k] for k in KEYS}})
            print(json.dumps(rows[-1]), flush=True)
    print(f"\n| row_residual | {' | '.join(f'seed {s}' for s in a.seeds)} | collisions (all seeds) |")
    print("|---|" + "---|" * (len(a.seeds) + 1))
    for on in (False, True):
        mine = [r for r in rows if r["row_residual"] == on]
        coll = sum(r["collision_rate"] for r in mine) / len(mine)
        cells = " | ".join(f"{r['success_rate']:.3f}" for r in mine)
        print(f"| {str(on).lower()} | {cells} | {coll:.2%} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
