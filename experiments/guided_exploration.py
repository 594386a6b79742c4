"""Uncertainty-guided starts against uniform starts at equal transition budgets (issue 16 item 3).

For each budget (``trainer.n_envs`` episodes of 50 steps) and seed, trains the default B-spline
primitive twice in this process, as ``hjb-train`` would: with the simulator's uniform starts and
with ``env.start=uncertainty`` (the same budget in rounds, later rounds started where the
posterior's ``sigma_V`` is largest). Both are scored against the exact reference. Writes
``experiments/out/guided_exploration.{json,md,png}``: per budget the median and worst V relative
RMSE of each, and for each the smallest budget whose median reaches ``--target`` (the issue's
bar: guided needs at most half of uniform's).

    python experiments/guided_exploration.py [--seeds 5] [--budgets 600,1200,2400] [--element rectangle]
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np


def main() -> None:
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=5)
    p.add_argument("--budgets", default="600,1200,2400", help="trainer.n_envs values (x 50 steps each)")
    p.add_argument("--element", default="rectangle")
    p.add_argument("--target", type=float, default=0.05)
    p.add_argument("--extra", default="", help="more overrides, space separated (env.start_power=1 ...)")
    p.add_argument("--out", default=str(Path(__file__).parent / "out" / "guided_exploration"))
    a = p.parse_args()
    envs = [int(v) for v in a.budgets.split(",")]
    base = [f"element={a.element}", "progress=false", "figures=false", "trainer.posterior.enabled=false"]
    if a.element == "car":
        base.append("discount=0")
    modes = {"uniform": [], "uncertainty": ["env.start=uncertainty"]}
    rows = []
    for n in envs:
        for s in range(a.seeds):
            for mode, ov in modes.items():
                cfg, d = train_config(base + ov + a.extra.split() + [f"trainer.n_envs={n}", f"seed={s}"])
                t0 = time.perf_counter()
                with tempfile.TemporaryDirectory() as tmp:
                    m = run(cfg, tmp, resolved=d)
                rows.append({"mode": mode, "transitions": int(m["env_steps"]), "seed": s,
                             "value_rel_rmse": float(m["value_rel_rmse"]), "policy_cosine": float(m["policy_cosine"]),
                             "wall_seconds": time.perf_counter() - t0})
                print(json.dumps(rows[-1]), flush=True)
    summary = {}
    for mode in modes:
        per = {}
        for n in sorted({r["transitions"] for r in rows}):
            v = [r["value_rel_rmse"] for r in rows if r["mode"] == mode and r["transitions"] == n]
            per[n] = {"median": float(np.median(v)), "worst": float(np.max(v))}
        reach = [n for n, v in per.items() if v["median"] <= a.target]
        summary[mode] = {"per_budget": per, "reaches_target_at": min(reach) if reach else None}
    out = Path(a.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.with_suffix(".json").write_text(json.dumps({"element": a.element, "target": a.target, "extra": a.extra,
                                                    "rows": rows, "summary": summary}, indent=1))
    lines = [f"element={a.element}, seeds 0-{a.seeds - 1}, default B-spline trainer, {a.extra or 'no extra overrides'}",
             "", "| transitions | uniform median / worst | guided median / worst |", "|---|---|---|"]
    for n in summary["uniform"]["per_budget"]:
        u, g = summary["uniform"]["per_budget"][n], summary["uncertainty"]["per_budget"][n]
        lines.append(f"| {n:,} | {u['median']:.4f} / {u['worst']:.4f} | {g['median']:.4f} / {g['worst']:.4f} |")
    lines += ["", f"median V rel. RMSE <= {a.target}: uniform at {summary['uniform']['reaches_target_at']}, "
              f"guided at {summary['uncertainty']['reaches_target_at']} transitions"]
    out.with_suffix(".md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    _figure(rows, out.with_suffix(".png"), a)


def _figure(rows, path, a):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5.5, 4))
    for mode, c in (("uniform", "tab:blue"), ("uncertainty", "tab:orange")):
        ns = sorted({r["transitions"] for r in rows if r["mode"] == mode})
        v = [[r["value_rel_rmse"] for r in rows if r["mode"] == mode and r["transitions"] == n] for n in ns]
        ax.plot(ns, [np.median(x) for x in v], "o-", color=c, label=f"{mode} starts (median)")
        ax.fill_between(ns, [np.min(x) for x in v], [np.max(x) for x in v], color=c, alpha=0.2)
    ax.axhline(a.target, color="k", ls=":", lw=1, label=f"target {a.target}")
    ax.set(xscale="log", yscale="log", xlabel="transitions", ylabel="V relative RMSE",
           title=f"{a.element}: starts at equal budgets ({a.seeds} seeds; band: range)")
    ax.title.set_fontsize(9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    main()
