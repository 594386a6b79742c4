"""Learner time-to-quality on the static 4x2 rectangle (``cost.q=0.5``, ``discount=0.1``).

    python experiments/bench_learners.py [--learners gp,paper,mlp,ppo,sb3] [--repeats 5] [--cap 60]

For each learner: the wall-clock time until the mean policy cosine reaches 0.95
*and* the V relative RMSE reaches 0.05, against Eq. (8) on the 0.1-spacing
grid of the radius-5 disc outside the element. Compilation is timed on its own
and excluded; so is the time spent evaluating (the clock stops while the
evaluation hook runs). Iterative learners are evaluated after every chunk of
epochs (HJB) or every evaluation point (PPO) and stopped at the targets or at
``--cap`` seconds of training. A learner that reaches the targets is repeated
``--repeats`` times (seeds 0..) and the median is reported; one that does not
is reported as "not reached" with its best figures from one capped run.

Learners:
- ``gp``: HJB-GP, default trainer (one maximal-subsolution epoch: a single
  point on the curve, so its time is the whole training run). Its budget is the
  smallest of 10k, 20k and 40k transitions whose seed-0 run reaches each target
  (cosine alone; both), and the repeats run at that budget;
- ``bspline``: HJB with the cubic B-spline critic (``model=bspline``, sparse QP rows),
  one-shot like ``gp``; its budgets are 10k, 20k, 40k, 100k, 200k and 400k transitions (its default);
- ``paper``: HJB-GP with the paper's protocol (Adam on Eq. (6));
- ``mlp``: HJB-MLP, its default trainer at its default budget;
- ``ppo``: brax PPO (``trainer=ppo``) through the brax face of the element env;
- ``sb3``: Stable-Baselines3 PPO, when the ``[sb3]`` extra is installed.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import numpy as np

COS, RMSE = 0.95, 0.05


class _Stop(Exception):
    pass


def _cfg(learner: str, seed: int):
    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config

    over = {"gp": ["model=gp"], "bspline": ["model=bspline"], "paper": ["trainer=paper"], "mlp": ["model=mlp"],
            "ppo": ["trainer=ppo"], "sb3": ["trainer=sb3_ppo"]}[learner]
    cfg, _ = train_config(over + [f"seed={seed}", "discount=0.1", "progress=false", "figures=false"])
    if learner == "ppo":
        cfg.trainer.ppo.num_evals = 25  # the resolution of its trace
    if learner == "sb3":  # SB3 steps one jitted env call at a time (~2k steps/s): a shorter budget
        cfg.trainer.ppo.num_timesteps, cfg.trainer.ppo.num_evals = 40_000, 4
    return C.validate(cfg)


def _evaluator(cfg):
    import equinox as eqx
    import jax.numpy as jnp

    from hjb_jax import config as C
    from hjb_jax.reference import exact as ref
    from hjb_jax.reference.exact import metrics as compare

    shape = C.build_shape(cfg.element)
    fn, _ = ref.reference(shape, np.zeros(2), cfg.cost.q, cfg.discount)
    grid = ref.evaluation_grid(shape, cfg.env.eval_radius, spacing=0.1)
    Vr, ur = fn(grid)
    grid = jnp.asarray(grid)

    @eqx.filter_jit
    def ev(model):
        m = compare(model.value(grid), model.policy(grid), Vr, ur)
        return m["value_rel_rmse"], m["policy_cosine"]

    return lambda model: tuple(float(v) for v in ev(model))


def run_hjb(learner: str, seed: int, cap: float, n_envs: int | None = None) -> dict:
    """One run of an HJB learner with the evaluation hook; returns its trace and times.

    ``n_envs`` overrides the trainer's episodes per epoch (the budget of the one-shot trainers).
    """
    import jax.numpy as jnp

    from hjb_jax import config as C
    from hjb_jax.learn.rules import Task
    from hjb_jax.learn.train import train

    cfg = _cfg(learner, seed)
    if n_envs is not None:
        cfg.trainer.n_envs = n_envs
    env = C.build_env(cfg)
    model = C.build_model(cfg)
    ev = _evaluator(cfg)
    ev(model)  # compile the evaluator outside the clock
    t = cfg.trainer
    trace, clock = [], {"start": None, "paused": 0.0, "compile": float("nan")}

    def compiled(seconds):
        clock["compile"], clock["start"] = seconds, time.perf_counter()

    def hook(state, infos):
        now = time.perf_counter()
        el = now - clock["start"] - clock["paused"]
        rmse, cos = ev(state.model)
        trace.append({"seconds": el, "env_steps": int(state.epoch) * t.n_envs * t.n_steps, "rmse": rmse,
                      "cos": cos})
        clock["paused"] += time.perf_counter() - now
        if (cos >= COS and rmse <= RMSE) or el >= cap:
            raise _Stop

    try:
        train(env, model, C.build_rule(cfg), Task(env.cost, jnp.float32(cfg.discount)), epochs=t.epochs,
              n_envs=t.n_envs, n_steps=t.n_steps, seed=seed, chunk=t.chunk, progress=False, on_chunk=hook,
              on_compiled=compiled)
    except _Stop:
        pass
    return {"trace": trace, "compile_seconds": clock["compile"]}


def run_ppo(learner: str, seed: int, cap: float) -> dict:
    """brax PPO (``ppo``) or SB3 PPO (``sb3``) at its default budget; the trace is its evaluation points.

    Their clocks include compilation (brax compiles inside ``ppo.train``; the time of
    each evaluation point runs from the ``train`` call), so ``compile_seconds`` is NaN.
    """
    from hjb_jax import config as C
    from hjb_jax.baselines import train_baseline

    cfg = _cfg(learner, seed)
    _, hist = train_baseline(cfg, C.build(cfg), progress=False)
    trace = [{"seconds": float(w), "env_steps": int(st), "rmse": float(r), "cos": float(c)}
             for w, st, r, c in zip(hist["walltime"], hist["step"], hist["value_rel_rmse"], hist["policy_cosine"])]
    return {"trace": trace, "compile_seconds": float("nan")}


def reached(trace: list[dict], both: bool = True) -> dict | None:
    for p in trace:
        if p["cos"] >= COS and (p["rmse"] <= RMSE or not both):
            return p
    return None


# Budgets (episodes of 50 steps) tried in turn for the one-shot trainers, smallest first, by the same rule
# for both: 10k, 20k, 40k transitions for the GP (its default is 40k), and 10k, 20k, 40k, 100k, 200k, 400k
# for the B-spline (its default is 400k).
BUDGETS = {"gp": (200, 400, 800), "bspline": (200, 400, 800, 2000, 4000, 8000)}


def one_shot_budgets(learner: str, cap: float) -> dict[str, tuple[int, dict]]:
    """For ``cos`` and ``both``: the smallest budget whose seed-0 run reaches that target
    (else the largest), with that run."""
    found: dict[str, tuple[int, dict]] = {}
    for n in BUDGETS[learner]:
        r = run_hjb(learner, 0, cap, n_envs=n)
        p = r["trace"][-1]
        print(f"  {learner} budget {n * 50:,} transitions: rmse {p['rmse']:.3f}, cos {p['cos']:.3f}, "
              f"{p['seconds']:.1f} s", flush=True)
        if "cos" not in found and reached(r["trace"], both=False):
            found["cos"] = (n, r)
        if reached(r["trace"]):
            found["both"] = (n, r)
            break
    last = (n, r)
    return {"cos": found.get("cos", last), "both": found.get("both", last)}


def _summary(runs: list[dict], key: str, tag: str) -> dict:
    """Medians over the runs: the time and steps over those that reached the target, the
    final V rel. RMSE and cosine over all; ``reached`` = the count that reached it."""
    hits = [r[key] for r in runs if r[key]]
    finals = [r["trace"][-1] for r in runs]
    out = {f"{tag}reached": len(hits), f"{tag}rmse": float(np.median([p["rmse"] for p in finals])),
           f"{tag}cos": float(np.median([p["cos"] for p in finals]))}
    if hits:
        out.update({f"{tag}seconds": float(np.median([h["seconds"] for h in hits])),
                    f"{tag}env_steps": int(np.median([h["env_steps"] for h in hits]))})
    else:
        out.update({f"{tag}seconds": finals[-1]["seconds"], f"{tag}env_steps": finals[-1]["env_steps"]})
    return out


def _repeat(runner, learner: str, repeats: int, cap: float, first: dict | None, label: str) -> list[dict]:
    runs = []
    for seed in range(repeats):
        r = first if (seed == 0 and first is not None) else runner(learner, seed, cap)
        r["hit"], r["hit_cos"] = reached(r["trace"]), reached(r["trace"], both=False)
        runs.append(r)
        best = max(r["trace"], key=lambda p: p["cos"])
        print(f"  {learner}{label} seed {seed}: cos 0.95 " + (f"at {r['hit_cos']['seconds']:.1f} s"
                                                            if r["hit_cos"] else "not reached")
              + "; both targets " + (f"at {r['hit']['seconds']:.1f} s, {r['hit']['env_steps']:,} steps"
                                     if r["hit"] else f"not reached (best cos {best['cos']:.3f}, rmse "
                                     f"{best['rmse']:.3f})"), flush=True)
        if r["hit_cos"] is None and seed == 0:
            break  # a learner that misses the cosine target on its first run is not repeated
    return runs


def bench(learner: str, repeats: int, cap: float) -> dict:
    out: dict = {"learner": learner}
    if learner in BUDGETS:
        b = one_shot_budgets(learner, cap)
        for tag, key, what in (("", "hit", "both"), ("cos_", "hit_cos", "cos")):
            n, first = b[what]
            runs = (_repeat(lambda lr, seed, cap, n=n: run_hjb(lr, seed, cap, n_envs=n), learner, repeats, cap,
                            first, f" ({n * 50:,} transitions)")
                    if what == "both" or b["cos"][0] != b["both"][0] else out["_runs"])
            out["_runs"] = runs
            out.update(_summary(runs, key, tag))
            out[f"{tag}budget_transitions"] = n * 50
    else:
        runner = {"paper": run_hjb, "mlp": run_hjb, "ppo": run_ppo, "sb3": run_ppo}[learner]
        runs = _repeat(runner, learner, repeats, cap, None, "")
        out["_runs"] = runs
        out.update(_summary(runs, "hit_cos", "cos_"))
        out.update(_summary(runs, "hit", ""))
    runs = out.pop("_runs")
    out["runs"] = len(runs)
    # the first run's compile: the repeats reuse its program (one rule per setting, whatever the seed)
    out["compile_seconds"] = float(np.nanmax([r["compile_seconds"] for r in runs])) if any(
        np.isfinite(r["compile_seconds"]) for r in runs) else float("nan")
    return out


def table(results: list[dict], cap: float) -> str:
    gp = next((r for r in results if r["learner"] == "gp"), None)
    lines = ["| learner | runs | time to cos 0.95 (s) | env steps | time to cos 0.95 & rmse 0.05 (s) | "
             "final V rel. RMSE | final cosine | compile s | GP speedup (cos 0.95) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in results:
        n = r["runs"]
        tc = (f"{r['cos_seconds']:.1f} ({r['cos_reached']}/{n} reached)" if r["cos_reached"]
              else f"not reached in {r['cos_seconds']:.0f}")
        tb = f"{r['seconds']:.1f} ({r['reached']}/{n} reached)" if r["reached"] else "not reached"
        ratio = (f"{r['cos_seconds'] / gp['cos_seconds']:.2g}x" if gp and gp["cos_reached"] and r is not gp
                 and r["cos_reached"] else "-")
        lines.append(f"| {r['learner']} | {n} | {tc} | {r['cos_env_steps']:,} | {tb} | {r['rmse']:.3f} | "
                     f"{r['cos']:.3f} | {r['compile_seconds']:.1f} | {ratio} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--learners", default="gp,paper,mlp")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--cap", type=float, default=60.0, help="training seconds before an iterative run stops")
    ap.add_argument("--json", default="experiments/out/bench_learners.json")
    a = ap.parse_args(argv)
    import jax

    results = []
    for learner in a.learners.split(","):
        print(f"{learner}:", flush=True)
        results.append(bench(learner, a.repeats, a.cap))
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps({"machine": f"{platform.processor() or platform.machine()}, jax {jax.__version__}",
                               "results": results}, indent=2))
    print("\n" + table(results, a.cap))
    return 0


if __name__ == "__main__":
    sys.exit(main())
