"""``make compare``: HJB primitives (GP, MLP) against PPO on the same element tasks.

1. Trains, from scratch and in-process (``hjb_jax.runs.pipeline.run`` on configs
   composed from ``hjb_jax/conf/train/`` exactly as ``hjb-train`` would), three primitives per
   case:

   - ``static``: the 4x2 rectangle, ``discount = 0.1`` (reference Eq. (8));
   - ``moving``: the 4x2 car at ``[0.8, 0]``, ``discount = 0`` (reference Eq. (9));

   with ``hjb-gp`` (default trainer), ``hjb-mlp`` (``model=mlp``) and ``ppo``
   (``trainer=ppo``: brax PPO, ``hjb_jax/conf/train/trainer/ppo.yaml``, actions bounded by
   ``u_max = 1``); on the moving case also ``ppo-u3`` (actions bounded by 3, as the
   HJB learner's exploration: ``|u*|`` of Eq. (9) reaches 2.08 behind the car);
   ``--sb3`` adds SB3 PPO.
2. Reports V relative RMSE, policy cosine and vector error against the exact
   references, env steps, training time, and the wall time to a mean policy
   cosine of 0.95. For PPO that is the first brax evaluation point (every
   ``num_timesteps / 20`` steps) whose exported policy reaches it, timed from the
   ``train()`` call, compilation included. The HJB trainers have no intermediate
   checkpoints: their time is the whole training time when the final policy
   reaches 0.95 and "not reached" otherwise.
3. Draws V contours and the u* field of the reference and of each method side by
   side (``static.png``, ``moving.png``).
4. Trains a 2x2 goal (``element=goal discount=0``) with PPO and with the GP and
   runs ``hjb-compose`` on the street crossing with the PPO goal + PPO car, the GP
   goal + GP car, and the oracle, on the same seeds.
5. Writes ``report.md`` (the tables, hardware, budgets, seeds) and ``results.json``.

Everything goes under ``experiments/out/compare/`` (``--out``), regenerated on
each run. ``--quick`` is a smoke test with tiny budgets (numbers meaningless).
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

CASES = {
    "static": ["element=rectangle", "discount=0.1"],
    "moving": ["element=car", "discount=0"],
}
METHODS = {
    "hjb-gp": ["model=gp"],
    # the dense-GP teacher at the GP's budget, as the README's table measured it (trainer/mlp.yaml's
    # default teacher is the B-spline critic now)
    "hjb-mlp": ["model=mlp", "trainer.distill.teacher=gp", "trainer.n_envs=800", "env.explore=disc",
                "trainer.subsolution.actor=lm", "trainer.subsolution.qp_dual_start=1.0",
                "trainer.subsolution.max_contacts=2000", "trainer.subsolution.n_positivity=2000"],
    "ppo": ["trainer=ppo", "trainer.ppo.num_evals=20"],
    # actions bounded by 3 (env.explore_u_max) instead of u_max = 1: |u*| reaches 2.08 behind the car
    "ppo-u3": ["trainer=ppo", "trainer.ppo.num_evals=20", "trainer.ppo.action_bound=3.0"],
    "sb3-ppo": ["trainer=sb3_ppo"],
}
QUICK = {
    "hjb-gp": ["trainer.n_envs=100", "trainer.n_steps=20"],
    "hjb-mlp": ["trainer.epochs=20"],
    "ppo": ["trainer.ppo.num_timesteps=20000", "trainer.ppo.num_envs=64", "trainer.ppo.batch_size=64",
            "trainer.ppo.num_minibatches=4", "trainer.ppo.num_evals=3"],
    "sb3-ppo": ["trainer.ppo.num_timesteps=4096", "trainer.ppo.num_evals=2"],
}
QUICK["ppo-u3"] = QUICK["ppo"]
ONLY = {"ppo-u3": ("moving",)}  # methods run on some cases only


def compose_cfg(overrides: list[str]):
    """A ``TrainConfig`` composed from the shipped configs like ``hjb-train OVERRIDES``, plus the resolved dict."""
    from hjb_jax.cli.train import train_config

    return train_config(overrides)


def train(overrides: list[str], out: Path) -> dict:
    from hjb_jax.runs.pipeline import run

    cfg, d = compose_cfg(overrides + [f"out_dir={out}"])
    print(f"[compare] hjb-train {' '.join(overrides)}", flush=True)
    m = run(cfg, out, resolved=d)
    hist = [json.loads(s) for s in (out / "history.jsonl").read_text().splitlines()]
    m["time_to_cos95"] = None
    if "policy_cosine" in hist[0]:  # the PPO trainers record checkpoints
        hit = [h for h in hist if (h.get("policy_cosine") or 0) >= 0.95]
        if hit:
            m["time_to_cos95"] = {"seconds": hit[0]["walltime"], "env_steps": int(hit[0]["step"])}
    elif m.get("policy_cosine", 0) >= 0.95:
        m["time_to_cos95"] = {"seconds": m["train_seconds"], "env_steps": m["env_steps"], "final_only": True}
    print(f"[compare]   V rel. RMSE {m.get('value_rel_rmse', float('nan')):.3f}, policy cosine "
          f"{m.get('policy_cosine', float('nan')):.3f}, {m['env_steps']:,d} env steps, "
          f"{m['train_seconds']:.0f} s training", flush=True)
    return m


class _Ref:
    """The exact reference as a duck-typed primitive, for ``hjb_jax.plotting.primitive``."""

    def __init__(self, prim, discount):
        from hjb_jax.reference import exact as ref

        self.shape, self.velocity = prim.shape, prim.velocity
        self._fn, _ = ref.reference(prim.shape, np.asarray(prim.velocity), float(prim.cost.q), discount)

    def value(self, x):
        return self._fn(x)[0]

    def policy(self, x):
        return self._fn(x)[1]


def figure(case: str, dirs: dict[str, Path], discount: float, out: Path) -> Path:
    from hjb_jax import load_primitive
    from hjb_jax.plotting.primitive import _plt, policy_field, value_contours

    plt = _plt()
    prims = {name: load_primitive(d) for name, d in dirs.items()}
    any_prim = next(iter(prims.values()))
    panels = {"exact": _Ref(any_prim, discount), **prims}
    fig, axes = plt.subplots(2, len(panels), figsize=(3.6 * len(panels), 7.2), squeeze=False)
    for j, (name, p) in enumerate(panels.items()):
        cs = value_contours(axes[0, j], p, title=f"{name}: V")
        fig.colorbar(cs, ax=axes[0, j], shrink=0.8)
        policy_field(axes[1, j], p, title=f"{name}: u*")
    fig.suptitle(f"{case}: V and u* (evaluation disc radius 5)")
    fig.tight_layout()
    path = out / f"{case}.png"
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def compose(controller: str, out: Path, goal: Path, car: Path, episodes: int, seed: int) -> dict:
    cmd = [sys.executable, "-m", "hjb_jax.cli.compose", f"controller={controller}", f"goal={goal}",
           f"obstacle={car}", f"episodes={episodes}", f"seed={seed}", f"out_dir={out}", "gif=false"]
    print("[compare] $ hjb-compose", " ".join(cmd[3:]), flush=True)
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, check=False, env=env)
    if r.returncode != 0:
        sys.stderr.write(r.stderr[-4000:])
        raise SystemExit(f"hjb-compose controller={controller} failed (exit {r.returncode})")
    return json.loads((out / "metrics.json").read_text())


def hardware() -> str:
    import jax

    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_qcqp import machine

    m = machine()
    return f"{m['cpu']}, {m['cores']} cores, jax {jax.__version__} on {jax.devices()[0].platform}"


def _f(v, fmt=".3f"):
    return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, fmt)


def report(res: dict, a, methods: list[str], hw: str, wall: float) -> str:
    lines = [f"# HJB primitives vs PPO{' (QUICK smoke test: numbers meaningless)' if a.quick else ''}", "",
             f"Hardware: {hw}. Seed {a.seed}. Generated by `python experiments/compare_ppo.py"
             f"{' --quick' if a.quick else ''}{' --sb3' if a.sb3 else ''}` in {wall:.0f} s.", "",
             "Budgets: the shipped configs (`hjb_jax/conf/train/trainer/default.yaml` for hjb-gp, "
             "`hjb_jax/conf/train/trainer/mlp.yaml`"
             " for hjb-mlp, `hjb_jax/conf/train/trainer/ppo.yaml` for ppo with 20 evaluation points"
             f"{', `hjb_jax/conf/train/trainer/sb3_ppo.yaml` for sb3-ppo' if a.sb3 else ''})"
             f"{', overridden by the --quick budgets' if a.quick else ''}. Errors on the grid of spacing 0.1"
             " in the disc of radius 5, outside the element, against Eq. (8) (static) and Eq. (9) (moving)."
             " Time to cosine 0.95: PPO's first evaluation point at or above it, timed from `train()`"
             " (compilation included); for the HJB trainers the whole training time if the final policy"
             " reaches it (no intermediate checkpoints).", "",
             "| case | method | V rel. RMSE | policy cosine | policy vector error | env steps | training s |"
             " time to cosine 0.95 |",
             "|---|---|---|---|---|---|---|---|"]
    for case in CASES:
        for m in res["train"][case]:
            r = res["train"][case][m]
            t = r["time_to_cos95"]
            ts = ("not reached" if t is None else
                  f"{t['seconds']:.0f} s ({t['env_steps']:,d} steps){' (final)' if t.get('final_only') else ''}")
            lines.append(f"| {case} | {m} | {_f(r.get('value_rel_rmse'))} | {_f(r.get('policy_cosine'))} | "
                         f"{_f(r.get('policy_rel_error'))} | {r['env_steps']:,d} | {r['train_seconds']:.0f} | {ts} |")
    lines += ["", "Street crossing (`hjb_jax/conf/compose/scenario/street_crossing.yaml`, 8 cars at 0.8 in two lanes), "
              f"{a.episodes} seeds from seed {a.seed}; goal primitives from `element=goal discount=0`, "
              "the car primitive is the `moving` one above (ppo unless named); default composer settings"
              " (`u_max = 1`).", "",
              "| controller | goal + car primitives | success | collision | timeout | min clearance |"
              " CBF violation rate | infeasible |", "|---|---|---|---|---|---|---|---|"]
    for name, r in res["compose"].items():
        lines.append(f"| {'oracle' if name == 'oracle' else 'learned'} | {name} | {_f(r['success_rate'], '.2f')} | "
                     f"{_f(r['collision_rate'], '.2f')} | {_f(r['timeout_rate'], '.2f')} | "
                     f"{_f(r.get('min_clearance'), '.2f')} | {_f(r.get('cbf_violation_rate'))} | "
                     f"{_f(r.get('infeasible_rate'))} |")
    lines += ["", "Goal primitives: " + ", ".join(
        f"{k} V rel. RMSE {_f(v.get('value_rel_rmse'))}, cosine {_f(v.get('policy_cosine'))}"
        for k, v in res["goal"].items()), "", "Figures: `static.png`, `moving.png`.", ""]
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "experiments" / "out" / "compare"))
    ap.add_argument("--quick", action="store_true", help="tiny budgets: a smoke test")
    ap.add_argument("--sb3", action="store_true", help="also SB3 PPO (needs the [sb3] extra; slow)")
    ap.add_argument("--episodes", type=int, default=None, help="street-crossing seeds (default 100, quick 3)")
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args(argv)
    a.episodes = a.episodes or (3 if a.quick else 100)
    out = Path(a.out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    methods = [m for m in METHODS if m != "sb3-ppo" or a.sb3]
    common = ["progress=false", "figures=false", f"seed={a.seed}"]
    extra = lambda m: common + (QUICK[m] if a.quick else [])  # noqa: E731
    res: dict = {"train": {}, "goal": {}, "compose": {}}
    dirs: dict = {}
    for case, over in CASES.items():
        res["train"][case], dirs[case] = {}, {}
        for m in methods:
            if case not in ONLY.get(m, (case,)):
                continue
            d = out / case / m
            res["train"][case][m] = train(over + METHODS[m] + extra(m), d)
            dirs[case][m] = d
        figure(case, dirs[case], 0.1 if case == "static" else 0.0, out)
    goals = {}
    for m in ("ppo", "hjb-gp"):
        goals[m] = out / "goal" / m
        res["goal"][m] = train(["element=goal", "discount=0"] + METHODS[m] + extra(m), goals[m])
    runs = {"ppo": ("learned", "ppo", "ppo"), "ppo + ppo-u3 car": ("learned", "ppo", "ppo-u3"),
            "hjb-gp": ("learned", "hjb-gp", "hjb-gp"), "oracle": ("oracle", "hjb-gp", "hjb-gp")}
    for name, (ctrl, g, car) in runs.items():
        res["compose"][name] = compose(ctrl, out / "street" / name.replace(" + ", "_").replace(" ", "_"),
                                       goals[g], dirs["moving"][car], a.episodes, a.seed)
    wall = time.perf_counter() - t0
    hw = hardware()
    res.update(hardware=hw, wall_seconds=wall, quick=a.quick, seed=a.seed, episodes=a.episodes)
    (out / "results.json").write_text(json.dumps(res, indent=2, default=str))
    text = report(res, a, methods, hw, wall)
    (out / "report.md").write_text(text)
    print("\n" + text)
    print(f"[compare] wrote {out} (report.md, results.json, static.png, moving.png)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
