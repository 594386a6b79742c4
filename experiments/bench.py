"""``make bench``: every benchmark in one invocation; one markdown table, printed last.

    python experiments/bench.py [--quick] [--skip NAME ...]    (make bench, make bench-quick)
    python experiments/bench.py --update-readme                 (make bench-readme)

Runs, each in its own process (so one's compile cache or threads never help
another) and each measuring its candidate against its baseline in that same
process (ratios are the comparable figures on a shared machine):

- ``bench_learners.py``: time to policy cosine 0.95 and V rel. RMSE 0.05 on the
  static rectangle: HJB-GP (default, paper protocol), HJB-MLP, brax PPO, SB3 PPO
  (when the ``[sb3]`` extra is installed);
- ``bench_env.py``: env steps/s, vmapped element env against gymnasium's vector env;
- ``bench_qcqp.py``: vmapped ``qcqp.solve`` (M = 1, 8, 32) against piqp;
- ``bench_compose.py``: composer step p50/p99 with 8 obstacles, GP and B-spline primitives
  in one process (and again with ``--sync-dispatch``); closed-loop street-crossing
  episodes/s over 100 vmapped seeds;
- ``bench_posterior.py``: the posterior's cost against the training time (compiled once and
  again compiled), and the composer step with risk rows on against ``risk.kappa = 0``;
- ``bench_scaling.py``: GP training step and prediction against base points; B-spline
  fit time and peak memory against weights (one process per size).

Writes ``experiments/out/bench.json`` and ``experiments/out/bench.md`` and nothing else.
``--update-readme`` runs no benchmark: it replaces the README's benchmark section (between
the ``bench:start`` / ``bench:end`` markers) by ``experiments/out/bench.md``, and refuses a
table from ``--quick``.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
OUT = HERE / "out"
ROOT = HERE.parent


def machine() -> dict:
    """CPU, cores, jax and device (the CPU name as ``bench_qcqp.machine`` reads it)."""
    import jax

    sys.path.insert(0, str(HERE))
    from bench_qcqp import machine as qcqp_machine

    m = qcqp_machine()
    return {"cpu": m["cpu"], "cores": m["cores"], "jax": jax.__version__,
            "device": str(jax.devices()[0].device_kind), "python": m["python"]}


def _has_sb3() -> bool:
    try:
        import stable_baselines3  # noqa: F401
    except ImportError:
        return False
    return True


def scripts(quick: bool) -> dict[str, list[str]]:
    learners = "gp,bspline,paper,mlp,ppo" + (",sb3" if _has_sb3() else "")
    q = quick
    return {
        "learners": ["bench_learners.py", "--learners", learners, "--repeats", "1" if q else "5",
                     "--cap", "20" if q else "30", "--json", str(OUT / "bench_learners.json")],
        "env": ["bench_env.py", "--json", str(OUT / "bench_env.json")] + (["--quick"] if q else []),
        "qcqp": ["bench_qcqp.py", "--out", str(OUT / "bench_qcqp.json")]
        + (["--n", "2000", "--n-piqp", "100", "--repeats", "2", "--piqp-repeats", "1"] if q else []),
        "compose": ["bench_compose.py", "--out", str(OUT / "bench_compose.json")] + (["--n", "300"] if q else []),
        "compose_sync": ["bench_compose.py", "--sync-dispatch", "--episodes", "0",
                         "--out", str(OUT / "bench_compose_sync.json")] + (["--n", "300"] if q else []),
        "posterior": ["bench_posterior.py", "--json", str(OUT / "bench_posterior.json")] + (["--quick"] if q else []),
        "scaling": ["bench_scaling.py", "--json", str(OUT / "bench_scaling.json"), "--transitions", "3000"]
        + (["--quick"] if q else []),
    }


RAN: set[str] = set()


def _load(name: str) -> dict | None:
    """The JSON a script wrote in this invocation (None for a skipped or failed one)."""
    if name not in RAN:
        return None
    p = OUT / {"qcqp": "bench_qcqp.json", "compose": "bench_compose.json",
               "compose_sync": "bench_compose_sync.json"}.get(name, f"bench_{name}.json")
    return json.loads(p.read_text()) if p.is_file() else None


def bspline_rows(bs: dict) -> list[str]:
    """The B-spline scaling rows (fit time, peak RSS) from ``bench_scaling.py``'s ``bspline`` entry.

    Sizes whose child process failed, or whose QP did not converge, are named in the fit row.
    """
    ok = [r for r in bs["rows"] if "error" not in r]
    if len(ok) < 2:
        return []
    a, b = ok[0], ok[-1]
    notes = [f"QP not converged at n = {r['n']:,}" for r in ok if not r["qp_converged"]]
    notes += [f"n = {r['n']:,} {r['error']}" for r in bs["rows"] if "error" in r]
    note = f" ({'; '.join(notes)})" if notes else ""
    timed = "one fit after a warm-up" if bs["repeats"] == 1 else f"median of {bs['repeats']} after a warm-up"
    return [f"| B-spline scaling {a['n']:,} -> {b['n']:,} weights ({bs['transitions']:,} rows): fit, "
            f"critic QP + actor ({timed}; compile {a['compile_seconds']:.0f} -> "
            f"{b['compile_seconds']:.0f} s apart){note} | {a['seconds']:.1f} -> {b['seconds']:.1f} s | | "
            f"n^{bs['seconds_exponent']:.2f} | |",
            f"| B-spline scaling: peak RSS of a one-size fit process | {a['peak_rss_mib']:,.0f} -> "
            f"{b['peak_rss_mib']:,.0f} MiB | | n^{bs['rss_exponent']:.2f} | |"]


def compose_model_rows(c: dict, sync: dict | None) -> list[str]:
    """The B-spline composer step against the GP one (same process), and both again with
    synchronous dispatch (``bench_compose.py --sync-dispatch``, a second process)."""
    ms = c.get("models", {})
    L = []
    if "gp" in ms and "bspline" in ms:
        g, b = ms["gp"]["step_const"], ms["bspline"]["step_const"]
        L.append(f"| composer step, {c['n_obstacles']} obstacles, B-spline primitives "
                 f"({ms['bspline']['weights']:,} weights, jitted, p50 / p99) vs GP | {b['p50_us']:.0f} / "
                 f"{b['p99_us']:.0f} us | {g['p50_us']:.0f} / {g['p99_us']:.0f} us | "
                 f"{g['p50_us'] / b['p50_us']:.2f}x | <= 50 / 150 us |")
    sm = (sync or {}).get("models", {})
    if sm:
        cells = " / ".join(f"{k} {v['step_const']['p50_us']:.0f} / {v['step_const']['p99_us']:.0f} us"
                           for k, v in sm.items())
        L.append(f"| composer step, synchronous dispatch (`--sync-dispatch`), p50 / p99 | {cells} | | | |")
    return L


def cos_ratio(r: dict, base: dict | None) -> str:
    """``r``'s time to cosine 0.95 over ``base``'s ("n/a" when the base never reached it; ">" when
    ``r`` did not, its cap then being a lower bound)."""
    if not (base and base["cos_reached"]):
        return "n/a"
    x = r["cos_seconds"] / base["cos_seconds"]
    return f"{'' if r['cos_reached'] else '>'}{x:.2g}x (cos 0.95)"


def table(m: dict, seconds: dict) -> str:
    L = ["| benchmark | hjb_jax | baseline | ratio | goal |", "|---|---|---|---|---|"]
    lr = _load("learners")
    if lr:
        res = {r["learner"]: r for r in lr["results"]}
        gp = res.get("gp")
        names = {"gp": "HJB-GP (model=gp, dense)", "bspline": "HJB-B-spline (the default model, sparse rows)",
                 "paper": "HJB-GP paper protocol", "mlp": "HJB-MLP (default trainer)",
                 "ppo": "brax PPO", "sb3": "SB3 PPO"}

        def t(r):
            n = r["runs"]
            cos = (f"cos 0.95 in {r['cos_seconds']:.1f} s, {r['cos_env_steps']:,} steps ({r['cos_reached']}/{n})"
                   if r["cos_reached"] else f"cos 0.95 not reached in {r['cos_seconds']:.0f} s")
            both = (f"; with rmse 0.05 in {r['seconds']:.1f} s ({r['reached']}/{n})" if r["reached"]
                    else "; rmse 0.05 not reached")
            return cos + both + f"; final rmse {r['rmse']:.3f}, cos {r['cos']:.3f}"

        for k, r in res.items():
            if k == "gp":
                L.append(f"| learner time to quality, {names[k]} (compile {r['compile_seconds']:.0f} s apart) | "
                         f"{t(r)} | | | |")
                continue
            ratio = cos_ratio(r, gp)
            goal = {"ppo": "HJB-GP >= 10x faster", "sb3": "HJB-GP >= 100x faster",
                    "bspline": "<= 0.2x (5x faster than the GP, issue 14)"}.get(k, "")
            L.append(f"| learner time to quality, {names[k]} vs HJB-GP | "
                     f"{gp['cos_seconds']:.1f} s | {t(r)} | {ratio} | {goal} |")
        bs = res.get("bspline")
        for k in ("ppo", "sb3"):  # the PPO baselines against the default learner too (issue 14's bar)
            r = res.get(k)
            if r is None or not (bs and bs["cos_reached"]):
                continue
            L.append(f"| learner time to quality, {names[k]} vs HJB-B-spline (the default) | "
                     f"{bs['cos_seconds']:.1f} s | cos 0.95 in {r['cos_seconds']:.1f} s (above) | {cos_ratio(r, bs)} | "
                     f"{'>= 10x (issue 14)' if k == 'ppo' else ''} |")
    env = _load("env")
    if env:
        L.append(f"| env steps/s: vmapped element env ({env['n_envs']} envs) vs gymnasium "
                 f"{env['gym_kind']} ({env['gym_n_envs']} envs) | {env['jax_steps_per_s']:,.0f} | "
                 f"{env['gym_steps_per_s']:,.0f} | {env['ratio']:.0f}x | >= 50x |")
    q = _load("qcqp")
    if q:
        for row in q["results"]:
            L.append(f"| QCQP problems/s, M = {row['M']}: vmapped `qcqp.solve` vs piqp per problem | "
                     f"{row['jax']['rate']:,.0f} | {row['piqp']['rate']:,.0f} | {row['ratio_vs_piqp']:.1f}x | >= 4x |")
    c = _load("compose")
    if c:
        s = c["step_const"]
        L.append(f"| composer step, {c['n_obstacles']} obstacles (jitted, p50 / p99) | {s['p50_us']:.0f} / "
                 f"{s['p99_us']:.0f} us | oracle {c['oracle_step']['p50_us']:.0f} us | | <= 200 us |")
        L += compose_model_rows(c, _load("compose_sync"))
        for k in ("learned", "oracle"):
            cl = c.get(f"closed_loop_{k}")
            if cl:
                L.append(f"| closed loop, {k}: street-crossing episodes/s ({cl['episodes']} vmapped seeds x "
                         f"{cl['steps_per_episode']} steps) | {cl['episodes_per_s']:,.0f} | | | |")
    po = _load("posterior")
    if po:
        for r in po["training"]:
            L.append(f"| posterior after training, {r['element']} (default trainer): its time vs the training time, "
                     f"compile included / compiled | {r['posterior_seconds']:.1f} / "
                     f"{r['posterior_warm_seconds']:.1f} s "
                     f"| {r['train_seconds']:.1f} s | {r['ratio_cold']:.2f}x / {r['ratio_warm']:.2f}x | <= 0.3x |")
        cs = po["compose"]
        L.append(f"| composer step with risk rows ({cs['obstacles']} obstacles), margin / chance vs kappa = 0 | "
                 f"{cs['step_us']['margin']:.0f} / {cs['step_us']['chance']:.0f} us | "
                 f"{cs['step_us']['kappa0']:.0f} us | "
                 f"{cs['ratio']['margin']:.2f}x / {cs['ratio']['chance']:.2f}x | <= 1.5x |")
        if "row_residual" in cs["step_us"]:  # bench_posterior.json written before the field existed lacks it
            L.append(f"| composer step with `row_residual=true` ({cs['obstacles']} obstacles) vs off | "
                     f"{cs['step_us']['row_residual']:.0f} us | {cs['step_us']['kappa0']:.0f} us | "
                     f"{cs['ratio']['row_residual']:.2f}x | |")
    sc = _load("scaling")
    if sc and sc.get("rows"):
        rows = sc["rows"]
        L.append(f"| GP scaling {rows[0]['n_base']} -> {rows[-1]['n_base']} base points: training step | "
                 f"{rows[0]['step_seconds']:.2f} -> {rows[-1]['step_seconds']:.2f} s | | "
                 f"n^{sc['step_exponent']:.2f} | |")
        L.append(f"| GP scaling: prediction of 10,000 points | {rows[0]['predict_seconds'] * 1e3:.1f} -> "
                 f"{rows[-1]['predict_seconds'] * 1e3:.1f} ms | | n^{sc['predict_exponent']:.2f} | |")
    if sc and sc.get("bspline"):
        L.extend(bspline_rows(sc["bspline"]))
    head = (f"Measured by `make bench` on {m['cpu']}, {m['cores']} cores, jax {m['jax']} ({m['device']}), "
            f"Python {m['python']}; {time.strftime('%Y-%m-%d')}; total {sum(seconds.values()):.0f} s "
            f"({', '.join(f'{k} {v:.0f} s' for k, v in seconds.items())}). Medians of 5 repeats unless stated; "
            "compile time excluded and reported apart.")
    return head + "\n\n" + "\n".join(L)


README_START, README_END = "<!-- bench:start -->", "<!-- bench:end -->"


def update_readme(readme: Path = ROOT / "README.md", out: Path = OUT) -> int:
    """Replace the README's bench:start/bench:end section by ``out/bench.md`` (from ``make bench``)."""
    md_file, meta_file = out / "bench.md", out / "bench.json"
    if not md_file.is_file():
        print(f"[bench] {md_file} not found: run make bench first", file=sys.stderr)
        return 1
    meta = json.loads(meta_file.read_text()) if meta_file.is_file() else {}
    if meta.get("quick") or meta.get("rc"):
        why = "is from --quick (smoke-test sizes)" if meta.get("quick") else "is from a run with a failed benchmark"
        print(f"[bench] {md_file} {why}; not copied: run make bench", file=sys.stderr)
        return 1
    text = readme.read_text()
    if README_START not in text or README_END not in text:
        print(f"[bench] {readme.name} has no {README_START} / {README_END} markers; not updated",
              file=sys.stderr)
        return 1
    md = md_file.read_text().strip()
    head, tail = text[: text.index(README_START) + len(README_START)], text[text.index(README_END):]
    readme.write_text(head + "\n" + md + "\n" + tail)
    print(f"[bench] {readme.name} benchmark section updated from {md_file}", flush=True)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="small sizes: checks the scripts run")
    ap.add_argument("--update-readme", action="store_true",
                    help="run nothing; copy experiments/out/bench.md into README.md's benchmark section")
    ap.add_argument("--skip", nargs="*", default=[])
    a = ap.parse_args(argv)
    if a.update_readme:
        return update_readme()
    OUT.mkdir(parents=True, exist_ok=True)
    m = machine()
    print(f"machine: {m}", flush=True)
    seconds, rc = {}, 0
    for name, cmd in scripts(a.quick).items():
        if name in a.skip:
            continue
        print(f"\n## {name}: {' '.join(cmd)}", flush=True)
        t0 = time.perf_counter()
        r = subprocess.call([sys.executable, str(HERE / cmd[0]), *cmd[1:]], cwd=ROOT)
        seconds[name] = time.perf_counter() - t0
        if r == 0:
            RAN.add(name)
        if r != 0:
            print(f"[bench] {name} failed (exit {r})", flush=True)
            rc |= r
    md = table(m, seconds)
    (OUT / "bench.md").write_text(md + "\n")
    (OUT / "bench.json").write_text(json.dumps({"machine": m, "seconds": seconds, "quick": a.quick, "rc": rc,
                                                **{k: _load(k) for k in scripts(False)}}, indent=2, default=str))
    print("\n" + md)
    print(f"\n[bench] wrote {OUT / 'bench.md'} (make bench-readme copies it into README.md)", flush=True)
    return rc


if __name__ == "__main__":
    sys.exit(main())
