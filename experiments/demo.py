"""``make demo``: train a goal and a car primitive, then cross a street with them.

1. Trains (in-process, ``hjb_jax.runs.pipeline.run``) a 2x2 static goal primitive and a
   4x2 car primitive driving +x at 0.8 (``element=goal`` and ``element=car``), both with
   hjb-train's defaults (the sparse B-spline critic, trainer/bspline.yaml) at
   ``discount = 0``, into ``demo_out/goal`` and ``demo_out/car`` (skipped when a
   primitive is already there; ``--retrain`` forces it). ``--model gp`` trains the
   dense GP instead (its default trainer, 40,000 transitions).
2. Runs ``hjb-compose`` on the two-way street crossing with the learned composer
   (the one car primitive reused for all 8 cars, rotated by pi in the -x lane)
   and with the model-based oracle, on the same ``--episodes`` seeds, into
   ``demo_out/compose-learned`` and ``demo_out/compose-oracle``: metrics.json,
   snapshot PNGs and episode.gif each.
3. Prints a summary and writes ``demo_out/summary.json``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def train(name: str, element: str, out: Path, model: str) -> dict:
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, _ = train_config([f"element={element}", f"model={model}", "discount=0", "progress=false",
                           f"out_dir={out}"])
    t0 = time.perf_counter()
    m = run(cfg, out)
    print(f"[demo] trained {name} in {time.perf_counter() - t0:.0f} s: value_rel_rmse "
          f"{m.get('value_rel_rmse', float('nan')):.3f}, policy_cosine "
          f"{m.get('policy_cosine', float('nan')):.3f} -> {out}", flush=True)
    return m


def compose(controller: str, out: Path, goal: Path, car: Path, episodes: int, seed: int,
            extra: list[str]) -> dict:
    cmd = [sys.executable, "-m", "hjb_jax.cli.compose", f"controller={controller}",
           f"goal={goal}", f"obstacle={car}", f"episodes={episodes}", f"seed={seed}",
           f"out_dir={out}", *extra]
    print("[demo] $", " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False)
    if r.returncode != 0:
        sys.stderr.write(r.stderr)
        raise SystemExit(f"hjb-compose controller={controller} failed (exit {r.returncode})")
    m = json.loads((out / "metrics.json").read_text())
    m["command_seconds"] = time.perf_counter() - t0
    return m


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "demo_out"))
    ap.add_argument("--episodes", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--retrain", action="store_true")
    ap.add_argument("--model", default="bspline", choices=("bspline", "gp"),
                    help="the critic: bspline (hjb-train's default) or gp (the dense GP)")
    ap.add_argument("overrides", nargs="*", help="extra hjb-compose overrides (e.g. p=0.5)")
    a = ap.parse_args(argv)
    out = Path(a.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    prims = {}
    for name in ("goal", "car"):
        d = out / name
        if a.retrain or not (d / "primitive.json").is_file():
            train(name, name, d, a.model)
        else:
            print(f"[demo] reusing {d} (--retrain to train again)", flush=True)
        prims[name] = d
    results = {}
    for ctrl in ("learned", "oracle"):
        results[ctrl] = compose(ctrl, out / f"compose-{ctrl}", prims["goal"], prims["car"],
                                a.episodes, a.seed, a.overrides)
    keys = ("success_rate", "collision_rate", "timeout_rate", "min_clearance", "mean_steps_to_goal",
            "cbf_violation_rate", "infeasible_rate", "solve_us_median")
    summary = {c: {k: r[k] for k in keys} for c, r in results.items()}
    summary["wall_seconds"] = time.perf_counter() - t0
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    print(f"\n[demo] street crossing, {a.episodes} seeds (8 cars, two-way traffic):")
    print(f"{'':10s}" + "".join(f"{k:>20s}" for k in keys))
    for c in ("learned", "oracle"):
        vals = [summary[c][k] for k in keys]
        print(f"{c:10s}" + "".join(f"{v:20.4g}" if isinstance(v, float) else f"{v!s:>20s}"
                                   for v in vals))
    print(f"\n[demo] primitives: {prims['goal']}, {prims['car']} (value.png, policy.png)")
    for c in ("learned", "oracle"):
        print(f"[demo] {c}: {out / f'compose-{c}'} (metrics.json, snapshot_*.png, episode.gif)")
    print(f"[demo] summary: {out / 'summary.json'}  ({summary['wall_seconds']:.0f} s in all)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
