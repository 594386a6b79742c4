"""Seed sweep of the local-basis learner (model=bspline) against the exact references (issue 14).

Trains one primitive per (case, seed) in this process with the shipped configs, as
``hjb-train`` would, and writes ``experiments/out/sweep_bspline.{json,md}``: per case the
median and worst V relative RMSE, the worst policy cosine, the near-element band RMSE and
level-set gap, the largest deficit, and the training seconds. Slow (about 30 s a run on a
2-core CPU); ``--quick`` runs two seeds of the rectangle.

    python experiments/sweep_bspline.py [--seeds 10] [--model bspline] [--quick]
"""

from __future__ import annotations

import argparse
import json
import tempfile
from pathlib import Path

import numpy as np

CASES = {
    "rectangle": ["element=rectangle", "discount=0.1"],
    "car": ["element=car", "discount=0"],
    "U polygon": ["element=polygon", "discount=0.1"],
    "random polygon": ["element=random_polygon", "discount=0.1"],
}
KEYS = ("value_rel_rmse", "policy_cosine", "band_value_rmse", "level_set_gap", "value_max_deficit",
        "train_seconds", "qp_converged", "thin_basis")


def main() -> None:
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=10)
    p.add_argument("--first", type=int, default=0, help="first seed (seeds first .. first + seeds - 1)")
    p.add_argument("--model", default="bspline")
    p.add_argument("--cases", default=",".join(CASES))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--extra", default="", help="more overrides, space separated (model.knot_spacing=0.25 ...)")
    p.add_argument("--out", default=str(Path(__file__).parent / "out" / "sweep_bspline"))
    a = p.parse_args()
    cases = ["rectangle"] if a.quick else [c.strip() for c in a.cases.split(",")]
    seeds = range(a.first, a.first + (2 if a.quick else a.seeds))
    res: dict = {}
    for case in cases:
        rows = []
        for s in seeds:
            cfg, d = train_config([f"model={a.model}", f"seed={s}", "progress=false", "figures=false"] + a.extra.split()
                                  + CASES[case])
            with tempfile.TemporaryDirectory() as tmp:
                m = run(cfg, tmp, resolved=d)
            rows.append({k: float(m[k]) for k in KEYS if k in m})
            print(case, s, " ".join(f"{k}={v:.4g}" for k, v in rows[-1].items()), flush=True)
        res[case] = rows
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"model": a.model, "cases": res}, indent=1))
    lines = [f"model={a.model}, seeds {seeds[0]}-{seeds[-1]}, shipped configs, this CPU", "",
             "| case | V rel. RMSE median / worst | cosine worst | band RMSE worst | level gap worst "
             "| deficit worst | train s median |", "|---|---|---|---|---|---|---|"]
    for case, rows in res.items():
        col = lambda k: np.asarray([r[k] for r in rows])  # noqa: E731
        lines.append(f"| {case} | {np.median(col('value_rel_rmse')):.3f} / {col('value_rel_rmse').max():.3f} "
                     f"| {col('policy_cosine').min():.3f} | {col('band_value_rmse').max():.3f} "
                     f"| {col('level_set_gap').max():.3f} | {100 * col('value_max_deficit').max():.1f}% "
                     f"| {np.median(col('train_seconds')):.1f} |")
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()
