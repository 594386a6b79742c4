"""Batched training benchmark: B elements in one vmapped call vs B sequential runs.

    python experiments/bench_batch.py [--model gp|mlp] [--B 8] [--vary width|speed] [--json FILE]

Both sides run the full pipeline (train, evaluate against the exact reference,
save the primitive; figures off) on the same B configs, in this one process:
the sequential side calls ``hjb_jax.runs.pipeline.run`` B times (as a Python loop
over configs would; the first call compiles the training program, the others reuse
it), the batched side calls
``hjb_jax.runs.pipeline.run_batch`` once. Elements: 4x2-family rectangles whose width
(``--vary width``: 2.0 .. 5.5) or +x speed (``--vary speed``: 0 .. 0.7) varies,
discount 0 for speeds and 0.1 for widths, the default trainer of the model.
Prints one markdown table and the ratio; ``--json`` writes the numbers.
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import sys
import tempfile
import time
from pathlib import Path

import numpy as np


def configs(model: str, B: int, vary: str, budget: float):
    from hjb_jax import config as C

    out = []
    for b in range(B):
        cfg = C.TrainConfig()
        if model == "mlp":
            # the dense-GP teacher at the GP's budget (DistillSettings' default), as in the README's row
            cfg.model.type, cfg.trainer.rule, cfg.trainer.name = "mlp", "distill", "mlp"
        if vary == "width":
            cfg.element.width = float(np.linspace(2.0, 5.5, B)[b])
            cfg.discount = 0.1
        else:
            cfg.element.velocity = [float(np.linspace(0.0, 0.7, B)[b]), 0.0]
            cfg.discount = 0.0
        if budget != 1.0:
            if cfg.trainer.rule == "maximal_subsolution":
                cfg.trainer.n_envs = max(1, int(cfg.trainer.n_envs * budget))
            else:
                cfg.trainer.epochs = max(cfg.trainer.chunk, int(cfg.trainer.epochs * budget)
                                         // cfg.trainer.chunk * cfg.trainer.chunk)
        cfg.progress = cfg.figures = False
        out.append(cfg)
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", choices=("gp", "mlp"), default="gp")
    ap.add_argument("--B", type=int, default=8)
    ap.add_argument("--vary", choices=("width", "speed"), default="width")
    ap.add_argument("--budget", type=float, default=1.0, help="fraction of the default trainer's budget")
    ap.add_argument("--method", choices=("auto", "vmap", "map"), default="auto")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    import jax

    from hjb_jax.runs.pipeline import run, run_batch

    cfgs = configs(a.model, a.B, a.vary, a.budget)
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        t0 = time.perf_counter()
        seq = [run(copy.deepcopy(c), tmp / f"seq{i}") for i, c in enumerate(cfgs)]
        t_seq = time.perf_counter() - t0
        t0 = time.perf_counter()
        bat = run_batch([copy.deepcopy(c) for c in cfgs], [tmp / f"bat{i}" for i in range(a.B)],
                        batch_method=a.method)
        t_bat = time.perf_counter() - t0
    def col(ms, k):
        return f"{np.mean([m.get(k, np.nan) for m in ms]):.3f}"

    res = {"model": a.model, "B": a.B, "method": bat[0]["batch_method"], "vary": a.vary, "budget": a.budget,
           "sequential_seconds": t_seq, "batched_seconds": t_bat, "speedup": t_seq / t_bat,
           "sequential": seq, "batched": bat,
           "machine": f"{platform.processor() or platform.machine()}, jax {jax.__version__}, "
                      f"{jax.devices()[0].device_kind}"}
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    print(f"\n{a.B} {a.model.upper()} elements ({a.vary} varies, budget x{a.budget}), {res['machine']}\n")
    print("| mode | wall s | mean V rel. RMSE | mean policy cosine |")
    print("|---|---|---|---|")
    print(f"| {a.B} sequential `run` | {t_seq:.1f} | {col(seq, 'value_rel_rmse')} | {col(seq, 'policy_cosine')} |")
    print(f"| one `run_batch` ({res['method']}) | {t_bat:.1f} | {col(bat, 'value_rel_rmse')} | "
          f"{col(bat, 'policy_cosine')} |")
    print(f"\nspeedup {t_seq / t_bat:.2f}x")
    return 0


if __name__ == "__main__":
    sys.exit(main())
