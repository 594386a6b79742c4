"""``make reproduce``: rebuild every figure of the paper into ``experiments/report/``.

    python experiments/reproduce.py [--full | --quick] [--out experiments/report] [--episodes 100]

It runs the public commands (``hjb-train``, ``hjb-compose``) as a user would,
each in its own process, then writes ``report/README.md`` (markdown with the
PNGs, each captioned with its command, budget and measured error against the
exact reference) and ``report/report.json`` with every number. Figures:

1. the training set-up (domain, exploration starts, GP base points);
2. the static 4x2 rectangle (discount 0.1): HJB-GP and PPO, V contours and u*;
3. a random polygon (seed 0, 8 vertices): HJB-GP;
4. the rectangle moving at 0.8 along +x (discount 0): HJB-GP and PPO;
5. the street crossing with two-way traffic: snapshots with the GP and the
   PPO primitives composed by the same QCQP (and the oracle for reference).

Budgets: the default is each learner's default config (under 30 minutes on a
2-core CPU); ``--full`` is the paper's budget (GP: the paper's protocol, Adam
for 20,000 epochs of 16 x 100 steps; PPO: 10x the default timesteps);
``--quick`` is a smoke test with tiny budgets (figures, not results).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

BUDGETS = {
    "quick": {"gp": ["trainer.n_envs=100", "trainer.n_steps=20"],
              "ppo": ["trainer.ppo.num_timesteps=20000"]},
    "default": {"gp": [], "ppo": []},
    "full": {"gp": ["trainer=paper"], "ppo": ["trainer.ppo.num_timesteps=20000000"]},
}

# name -> (title, element overrides, learner)
RUNS = {
    "static-gp": ("Static 4x2 rectangle, HJB-GP", ["element=rectangle", "discount=0.1"], "gp"),
    "static-ppo": ("Static 4x2 rectangle, PPO (brax)", ["element=rectangle", "discount=0.1"], "ppo"),
    "polygon-gp": ("Random polygon (seed 0, 8 vertices), HJB-GP", ["element=random_polygon", "discount=0.1"], "gp"),
    "moving-gp": ("4x2 rectangle moving at 0.8 along +x, HJB-GP", ["element=car", "discount=0"], "gp"),
    "moving-ppo": ("4x2 rectangle moving at 0.8 along +x, PPO (brax)", ["element=car", "discount=0"], "ppo"),
    "goal-gp": ("2x2 goal, HJB-GP (for the street crossing)", ["element=goal", "discount=0"], "gp"),
    "goal-ppo": ("2x2 goal, PPO (for the street crossing)", ["element=goal", "discount=0"], "ppo"),
}


def _run(cmd: list[str], log: Path) -> float:
    print("[reproduce] $", " ".join(cmd[2:]), flush=True)
    t0 = time.perf_counter()
    with open(log, "w") as f:
        r = subprocess.run(cmd, cwd=ROOT, stdout=f, stderr=subprocess.STDOUT, text=True, check=False)
    if r.returncode != 0:
        sys.stderr.write(log.read_text()[-3000:])
        raise SystemExit(f"[reproduce] failed (exit {r.returncode}): {' '.join(cmd[2:])}; log: {log}")
    return time.perf_counter() - t0


def train(name: str, out: Path, budget: str) -> dict:
    title, over, learner = RUNS[name]
    d = out / "runs" / name
    extra = (["trainer=ppo"] if learner == "ppo" else ["model=gp"]) + BUDGETS[budget][learner]
    cmd = [sys.executable, "-m", "hjb_jax.cli.train", *over, *extra, "progress=false", f"out_dir={d}"]
    wall = _run(cmd, out / "logs" / f"{name}.log")
    m = json.loads((d / "metrics.json").read_text())
    return {"name": name, "title": title, "command": "hjb-train " + " ".join(over + extra), "dir": d,
            "wall": wall, "metrics": m}


def compose(name: str, goal: Path | None, car: Path | None, out: Path, episodes: int, controller="learned"):
    d = out / "runs" / name
    args = [f"controller={controller}", f"episodes={episodes}", "seed=0", f"out_dir={d}", "gif=false"]
    if controller == "learned":
        args += [f"goal={goal}", f"obstacle={car}"]
    cmd = [sys.executable, "-m", "hjb_jax.cli.compose", *args]
    wall = _run(cmd, out / "logs" / f"{name}.log")
    return {"name": name, "command": "hjb-compose " + " ".join(a for a in args if not a.startswith("out_dir")),
            "dir": d, "wall": wall, "metrics": json.loads((d / "metrics.json").read_text())}


def _fmt(m: dict, k: str, f: str = ".3f") -> str:
    v = m.get(k)
    return format(v, f) if isinstance(v, (int, float)) else "n/a"


def _caption(r: dict) -> str:
    m = r["metrics"]
    return (f"`{r['command']}`: {m.get('env_steps', 0):,} env steps, {_fmt(m, 'train_seconds', '.0f')} s training, "
            f"{r['wall']:.0f} s wall. Against `{m.get('reference', 'none')}`: V rel. RMSE {_fmt(m, 'value_rel_rmse')}, "
            f"mean policy cosine {_fmt(m, 'policy_cosine')}.")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    g = ap.add_mutually_exclusive_group()
    g.add_argument("--full", action="store_true", help="the paper's budget (hours on a CPU)")
    g.add_argument("--quick", action="store_true", help="tiny budgets: a smoke test of the pipeline")
    ap.add_argument("--out", default=str(ROOT / "experiments" / "report"))
    ap.add_argument("--episodes", type=int, default=100)
    a = ap.parse_args(argv)
    budget = "full" if a.full else "quick" if a.quick else "default"
    out = Path(a.out).absolute()
    if out.exists():
        shutil.rmtree(out)
    (out / "logs").mkdir(parents=True)
    (out / "fig").mkdir()
    t0 = time.perf_counter()
    runs = {name: train(name, out, budget) for name in RUNS}
    episodes = min(a.episodes, 4) if a.quick else a.episodes
    comp = {
        "street-gp": compose("street-gp", runs["goal-gp"]["dir"], runs["moving-gp"]["dir"], out, episodes),
        "street-ppo": compose("street-ppo", runs["goal-ppo"]["dir"], runs["moving-ppo"]["dir"], out, episodes),
        "street-oracle": compose("street-oracle", None, None, out, episodes, controller="oracle"),
    }

    def fig(src: Path, name: str) -> str:
        shutil.copy(src, out / "fig" / name)
        return f"fig/{name}"

    lines = [f"# hjb_jax: the paper's figures, reproduced ({budget} budget)", "",
             f"Generated by `python experiments/reproduce.py{' --' + budget if budget != 'default' else ''}` "
             f"in {time.perf_counter() - t0:.0f} s. Every number below was measured in this run; "
             "`report.json` holds them all, `logs/` every command's output.", ""]
    lines += ["## 1. Training set-up", "",
              f"![setup]({fig(runs['static-gp']['dir'] / 'setup.png', 'setup.png')})", "",
              "Training disc, exploration start states and the GP base points of the static rectangle run.", ""]
    sec = 2
    for heading, names in (("Static 4x2 rectangle", ("static-gp", "static-ppo")),
                           ("Random polygon", ("polygon-gp",)),
                           ("Moving rectangle (0.8 along +x)", ("moving-gp", "moving-ppo")),
                           ("Street-crossing primitives: the goal", ("goal-gp", "goal-ppo"))):
        lines += [f"## {sec}. {heading}", ""]
        for n in names:
            r = runs[n]
            v = fig(r["dir"] / "value.png", f"{n}-value.png")
            p = fig(r["dir"] / "policy.png", f"{n}-policy.png")
            lines += [f"### {r['title']}", "", f"![V]({v}) ![u*]({p})", "", _caption(r), ""]
        sec += 1
    lines += [f"## {sec}. Street crossing (8 cars, two-way traffic, {episodes} seeds)", "",
              "| controller | success | collision | timeout | min clearance | CBF violations | infeasible steps |",
              "|---|---|---|---|---|---|---|"]
    for n, c in comp.items():
        m = c["metrics"]
        lines.append(f"| {n.split('-')[1]} | {_fmt(m, 'success_rate', '.2f')} | {_fmt(m, 'collision_rate', '.2f')} | "
                     f"{_fmt(m, 'timeout_rate', '.2f')} | {_fmt(m, 'min_clearance')} | "
                     f"{_fmt(m, 'cbf_violation_rate', '.4f')} | {_fmt(m, 'infeasible_rate', '.4f')} |")
    lines.append("")
    for n in ("street-gp", "street-ppo"):
        c = comp[n]
        snaps = sorted(c["dir"].glob("snapshot_*.png"))
        imgs = " ".join(f"![{s.stem}]({fig(s, f'{n}-{s.name}')})" for s in snaps)
        lines += [f"### {n.split('-')[1].upper()} primitives", "", imgs, "", f"`{c['command']}`", ""]
    (out / "README.md").write_text("\n".join(lines) + "\n")
    dump = {k: {kk: (str(vv) if isinstance(vv, Path) else vv) for kk, vv in v.items()}
            for k, v in {**runs, **comp}.items()}
    (out / "report.json").write_text(json.dumps({"budget": budget, "runs": dump}, indent=2))
    print(f"[reproduce] wrote {out / 'README.md'} ({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
