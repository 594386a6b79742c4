"""GP and B-spline scaling: fit time (and, for the B-spline, peak memory) against model size.

    python experiments/bench_scaling.py [--parts gp bspline] [--quick]
        [--ns 128 256 512 1024] [--transitions 5000] [--repeats 5]
        [--spacings 0.3 0.2 0.1 0.08] [--bspline-transitions 200000] [--bspline-repeats 3]

GP: a *training step* is one update of the default rule (the maximal-subsolution
critic QP, float64 interior point, plus the Levenberg-Marquardt actor) on a
fixed batch of ``--transitions`` exploration transitions of the static 4x2
rectangle; *prediction* is ``value`` and ``policy`` on 10,000 points. The base
points are a square grid on the radius-6.5 disc with the spacing that gives
about ``n`` points. Each time is the median of ``--repeats`` calls after a
compile call.

B-spline (``model=bspline``): one maximal-subsolution fit (``subsolution_fit``:
critic QP plus actor) of ``BSplineModel.on_disc(5.5, h, smoothness=0.05)`` for each
knot spacing ``h`` of ``--spacings``, on the same ``--bspline-transitions``
exploration transitions of the default static rectangle. Each size runs in its own
child process, so that its peak resident memory (``ru_maxrss`` at the end of the
child) is its own and no compile cache carries over; the fit time is the median of
``--bspline-repeats`` calls after a warm-up call, whose extra time is reported as
compile time.

Every fitted exponent is the least-squares slope of log(quantity) on log(n).
``--quick`` gives smoke-test sizes for whatever is not set explicitly.
"""

from __future__ import annotations

import argparse
import json
import math
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

FULL = {"ns": [128, 256, 512, 1024], "transitions": 5000, "repeats": 5,
        "spacings": [0.3, 0.2, 0.1, 0.08], "bspline_transitions": 200_000, "bspline_repeats": 3}
QUICK = {"ns": [128, 256], "transitions": 5000, "repeats": 2,
         "spacings": [0.5, 0.4], "bspline_transitions": 20_000, "bspline_repeats": 1}
ROW_TAG = "BSPLINE_ROW "  # prefix of the one stdout line in which a child reports its size
BSPLINE_SMOOTHNESS = 0.05


def _call_times(f, args, repeats, log=None):
    """Seconds of ``1 + repeats`` calls of ``f(*args)`` (the first includes the compile) and the last output.

    ``log``: a label; each call's time then goes to stderr as it ends (a long run that is cut off
    still leaves its times).
    """
    import jax

    ts, out = [], None
    for i in range(1 + repeats):
        t0 = time.perf_counter()
        out = jax.block_until_ready(f(*args))
        ts.append(time.perf_counter() - t0)
        if log:
            print(f"[{log}] call {i} ({'compile + fit' if i == 0 else 'fit'}): {ts[-1]:.1f} s",
                  file=sys.stderr, flush=True)
    return ts, out


def _median_time(f, args, repeats):
    """Median seconds of ``repeats`` calls of ``f(*args)`` after one compile call."""
    return float(np.median(_call_times(f, args, repeats)[0][1:]))


def _exponent(ns, ys) -> float | None:
    """Least-squares slope of log(y) on log(n); None with fewer than two sizes."""
    if len(ns) < 2:
        return None
    return float(np.polyfit(np.log(ns), np.log(ys), 1)[0])


def gp_scaling(ns, transitions, repeats) -> dict:
    """GP training-step and prediction times for about ``n`` base points each (see the module docstring)."""
    import equinox as eqx
    import jax
    import jax.numpy as jnp

    from hjb_jax import config as C
    from hjb_jax.element import env as envlib
    from hjb_jax.learn.rules import Task
    from hjb_jax.models.gp import GPModel, disc_base_points

    cfg = C.TrainConfig()
    env = C.build_env(cfg)
    rule = C.build_rule(cfg)
    task = Task(env.cost, jnp.float32(cfg.discount))
    n_envs = max(1, transitions // cfg.trainer.n_steps)
    tr = envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(0), n_envs, cfg.trainer.n_steps))
    pts = jax.random.uniform(jax.random.PRNGKey(1), (10_000, 2), minval=-5.0, maxval=5.0)
    radius = cfg.env.domain_radius + cfg.model.base_margin
    rows = []
    for n in ns:
        spacing = math.sqrt(math.pi * radius**2 / n)
        base = disc_base_points(radius, spacing)
        model = GPModel(base, cfg.model.lengthscale, jitter=cfg.model.jitter)
        step = eqx.filter_jit(lambda m, tr: rule.update(m, (), tr, task, 0)[0])
        pred = eqx.filter_jit(lambda m, x: (m.value(x), m.policy(x)))
        t_step = _median_time(step, (model, tr), repeats)
        t_pred = _median_time(pred, (model, pts), repeats)
        rows.append({"n_base": int(model.n_base), "step_seconds": t_step, "predict_seconds": t_pred})
        print(f"n={model.n_base}: step {t_step:.3f} s, predict {t_pred * 1e3:.2f} ms", flush=True)
    ln = [r["n_base"] for r in rows]
    return {"rows": rows, "step_exponent": _exponent(ln, [r["step_seconds"] for r in rows]),
            "predict_exponent": _exponent(ln, [r["predict_seconds"] for r in rows]),
            "transitions": int(tr.x.shape[0])}


def print_gp(res: dict, repeats: int) -> None:
    """The GP part as a markdown table."""
    print(f"\nGP scaling ({res['transitions']:,} transitions per step; 10,000 prediction points; "
          f"median of {repeats})\n")
    print("| base points | training step s | prediction ms |")
    print("|---|---|---|")
    for r in res["rows"]:
        print(f"| {r['n_base']} | {r['step_seconds']:.3f} | {r['predict_seconds'] * 1e3:.2f} |")
    print(f"\nfitted exponent: training step n^{res['step_exponent']:.2f}, "
          f"prediction n^{res['predict_exponent']:.2f}")


def _peak_rss_mib() -> float:
    """This process's peak resident set so far, MiB (Linux reports ``ru_maxrss`` in KiB)."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bspline_problem(transitions: int):
    """The default static rectangle under ``model=bspline``: (task, flattened exploration transitions, radius)."""
    import jax

    from hjb_jax.cli.train import train_config
    from hjb_jax.config import build
    from hjb_jax.element import env as envlib

    cfg, _ = train_config(["model=bspline"])
    b = build(cfg)
    n_steps = cfg.trainer.n_steps
    tr = envlib.flatten(envlib.rollout_explore(b.env, jax.random.PRNGKey(0), max(1, transitions // n_steps),
                                               n_steps))
    jax.block_until_ready(tr)
    return b.task, tr, float(b.env.domain_radius)


def bspline_fit_once(spacing: float, transitions: int, repeats: int) -> dict:
    """Child-process body: time one B-spline fit at knot ``spacing`` and read this process's peak RSS."""
    import equinox as eqx

    from hjb_jax.learn.rules import SubsolutionSettings
    from hjb_jax.learn.subsolution import subsolution_fit
    from hjb_jax.models.bspline import BSplineModel

    task, tr, radius = bspline_problem(transitions)
    base_rss = _peak_rss_mib()
    model = BSplineModel.on_disc(radius, spacing, smoothness=BSPLINE_SMOOTHNESS)
    s = SubsolutionSettings(n_positivity=4000, max_contacts=12000)
    fit = eqx.filter_jit(lambda m, t: subsolution_fit(m, t, task, s))
    ts, (_, info) = _call_times(fit, (model, tr), repeats, log=f"B-spline h={spacing} n={model.n_basis}")
    seconds = float(np.median(ts[1:]))
    return {"spacing": spacing, "n": model.n_basis, "transitions": int(tr.x.shape[0]), "seconds": seconds,
            "compile_seconds": max(0.0, ts[0] - seconds), "call_seconds": ts,
            "qp_iterations": int(info["qp_iterations"]),
            "qp_converged": bool(float(info["qp_converged"]) > 0.5), "repeats": repeats,
            "base_rss_mib": base_rss, "peak_rss_mib": _peak_rss_mib()}


def _n_basis(spacing: float) -> int:
    """Weights of the spacing-``spacing`` grid on the radius-5.5 disc (no JAX work: for failed sizes)."""
    from hjb_jax.models.bspline import BSplineModel

    return BSplineModel.on_disc(5.5, spacing).n_basis


def bspline_size(spacing: float, transitions: int, repeats: int) -> dict:
    """Run :func:`bspline_fit_once` in a fresh child process; its row, or an ``error`` row if it failed."""
    cmd = [sys.executable, str(Path(__file__).resolve()), "--child-spacing", repr(spacing),
           "--bspline-transitions", str(transitions), "--bspline-repeats", str(repeats)]
    p = subprocess.run(cmd, stdout=subprocess.PIPE, text=True)
    for line in p.stdout.splitlines():
        if line.startswith(ROW_TAG):
            return json.loads(line[len(ROW_TAG):])
    rc = p.returncode
    why = f"exit {rc}" if rc >= 0 else f"killed by {signal.Signals(-rc).name}"
    why += " (out of memory?)" if rc == -signal.SIGKILL else ""
    return {"spacing": spacing, "n": _n_basis(spacing), "error": why}


def bspline_scaling(spacings, transitions, repeats) -> dict:
    """One child per spacing; the rows and the fitted exponents of fit time and peak RSS against n."""
    rows = []
    for h in spacings:
        r = bspline_size(h, transitions, repeats)
        rows.append(r)
        if "error" in r:
            print(f"B-spline h={h} n={r['n']}: FAILED, {r['error']}", flush=True)
        else:
            print(f"B-spline h={h} n={r['n']}: fit {r['seconds']:.2f} s (compile {r['compile_seconds']:.1f} s), "
                  f"QP {r['qp_iterations']} it, converged {r['qp_converged']}, "
                  f"peak RSS {r['peak_rss_mib']:,.0f} MiB; calls "
                  f"{' / '.join(f'{t:.1f}' for t in r['call_seconds'])} s", flush=True)
    ok = [r for r in rows if "error" not in r]
    ns = [r["n"] for r in ok]
    return {"rows": rows, "transitions": transitions, "repeats": repeats, "smoothness": BSPLINE_SMOOTHNESS,
            "seconds_exponent": _exponent(ns, [r["seconds"] for r in ok]),
            "rss_exponent": _exponent(ns, [r["peak_rss_mib"] for r in ok])}


def _timed_calls(repeats: int) -> str:
    """How a time was taken, in words."""
    return "one timed fit" if repeats == 1 else f"median of {repeats} fits"


def print_bspline(res: dict) -> None:
    """The B-spline part as a markdown table."""
    print(f"\nB-spline scaling ({res['transitions']:,} transitions per fit; {_timed_calls(res['repeats'])} "
          "after a warm-up call; one process per size)\n")
    print("| spacing | weights n | fit s | compile s | QP iterations | converged | peak RSS MiB |")
    print("|---|---|---|---|---|---|---|")
    for r in res["rows"]:
        if "error" in r:
            print(f"| {r['spacing']} | {r['n']:,} | {r['error']} | | | | |")
        else:
            print(f"| {r['spacing']} | {r['n']:,} | {r['seconds']:.2f} | {r['compile_seconds']:.1f} | "
                  f"{r['qp_iterations']} | {r['qp_converged']} | {r['peak_rss_mib']:,.0f} |")
    k_t, k_m = res["seconds_exponent"], res["rss_exponent"]
    if k_t is not None:
        print(f"\nfitted exponent: fit n^{k_t:.2f}, peak RSS n^{k_m:.2f}")


def parse(argv=None) -> argparse.Namespace:
    """Arguments; those left unset take the ``--quick`` or the full defaults."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--parts", nargs="+", choices=["gp", "bspline"], default=["gp", "bspline"])
    ap.add_argument("--quick", action="store_true", help="smoke-test sizes for every size left unset")
    ap.add_argument("--ns", type=int, nargs="+")
    ap.add_argument("--transitions", type=int)
    ap.add_argument("--repeats", type=int)
    ap.add_argument("--spacings", type=float, nargs="+")
    ap.add_argument("--bspline-transitions", type=int)
    ap.add_argument("--bspline-repeats", type=int)
    ap.add_argument("--json", default="experiments/out/bench_scaling.json")
    ap.add_argument("--child-spacing", type=float, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    for k, v in (QUICK if a.quick else FULL).items():
        if getattr(a, k) is None:
            setattr(a, k, v)
    return a


def main(argv=None) -> int:
    a = parse(argv)
    if a.child_spacing is not None:
        row = bspline_fit_once(a.child_spacing, a.bspline_transitions, a.bspline_repeats)
        print(ROW_TAG + json.dumps(row), flush=True)
        return 0
    import jax

    res: dict = {"jax": jax.__version__}
    if "gp" in a.parts:
        res.update(gp_scaling(a.ns, a.transitions, a.repeats))
    if "bspline" in a.parts:
        res["bspline"] = bspline_scaling(a.spacings, a.bspline_transitions, a.bspline_repeats)
    out = Path(a.json)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=2))
    if "gp" in a.parts:
        print_gp(res, a.repeats)
    if "bspline" in a.parts:
        print_bspline(res["bspline"])
        if res["bspline"]["seconds_exponent"] is None:
            print("[bench_scaling] fewer than two B-spline sizes ran", file=sys.stderr)
            return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
