"""Throughput of the jitted, vmapped QCQP (Eq. (12) of MATH.md) against PIQP.

One process measures, for M = 1, 8, 32 rows (m = 2):

* ``jax``: ``jax.jit(jax.vmap(hjb_jax.qcqp.solve))`` over N problems; compile
  time (trace + XLA compile) reported separately; run time is the median of
  ``--repeats`` calls, each ended by ``block_until_ready``.
* ``piqp``: ``solve_piqp`` of ``tests/piqp_reference.py`` (same semantics, ball replaced by an
  inscribed ``--n-poly``-gon, phase-1 LP when infeasible) called problem by
  problem on ``--n-piqp`` problems; the rate is extrapolated.
* ``piqp_update``: the fastest way to drive PIQP here, one DenseSolver set up
  once per M and ``update``d per problem (one QP, no infeasibility handling):
  an upper bound on PIQP's per-problem rate.
* ``jax_single``: the jitted solve called problem by problem from Python
  (dispatch-bound), for the composer's one-problem-per-step use.

Usage: python experiments/bench_qcqp.py [--out experiments/out/bench_qcqp.json]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.qcqp import solve

# The PIQP reference solver is test code (tests/piqp_reference.py), not library code: the
# library has one QCQP solver. Put the repository root on the path to import it from tests/.
sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from tests.piqp_reference import polygon_rows, solve_piqp  # noqa: E402


def machine() -> dict:
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import piqp

    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "affinity": len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else None,
        "loadavg_1min": os.getloadavg()[0] if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "jax": jax.__version__,
        "jax_devices": [str(d) for d in jax.devices()],
        "piqp": getattr(piqp, "__version__", "unknown"),
    }


def problems(rng: np.random.Generator, n: int, M: int):
    """CBF-like instances: u_max = 1, |u_ref| up to ~3, rows of random scale
    with offsets mostly >= 0, so that some are infeasible. float32 arrays
    r (n, 2), G (n, M, 2), h (n, M), R (n,)."""
    r = rng.normal(size=(n, 2)) * 1.5
    G = rng.normal(size=(n, M, 2)) * 10.0 ** rng.uniform(-1, 1, (n, M, 1))
    h = np.linalg.norm(G, axis=-1) * rng.uniform(-0.2, 1.0, (n, M))
    R = np.ones(n)
    return tuple(x.astype(np.float32) for x in (r, G, h, R))


def bench_jax(args_np, repeats: int) -> dict:
    f = jax.jit(jax.vmap(solve))
    args = tuple(jnp.asarray(x) for x in args_np)
    t0 = time.perf_counter()
    compiled = f.lower(*args).compile()
    compile_s = time.perf_counter() - t0
    out = jax.block_until_ready(compiled(*args))  # warm-up
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(compiled(*args))
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {
        "compile_s": compile_s,
        "run_s_median": med,
        "run_s_all": times,
        "rate": len(args_np[0]) / med,
        "feasible_frac": float(np.mean(out.feasible)),
        "out": out,
    }


def bench_jax_single(args_np, n: int) -> dict:
    f = jax.jit(solve)
    rows = [tuple(jnp.asarray(x[k]) for x in args_np) for k in range(n)]
    jax.block_until_ready(f(*rows[0]))
    t0 = time.perf_counter()
    for a in rows:
        jax.block_until_ready(f(*a))
    dt = time.perf_counter() - t0
    return {"n": n, "seconds": dt, "rate": n / dt}


def bench_piqp(args_np, n: int, n_poly: int, repeats: int) -> dict:
    r, G, h, R = args_np
    times, us = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        sols = [solve_piqp(r[k], G[k], h[k], R[k], n_poly=n_poly) for k in range(n)]
        times.append(time.perf_counter() - t0)
        us = np.stack([s.u for s in sols])
    med = statistics.median(times)
    return {
        "n": n,
        "seconds_median": med,
        "seconds_all": times,
        "rate": n / med,
        "u": us,
        "feasible": np.array([bool(s.feasible) for s in sols]),
    }


def bench_piqp_update(args_np, n: int, n_poly: int, repeats: int) -> dict:
    import piqp

    r, G, h, R = (x.astype(np.float64) for x in args_np)
    Pa, Pb = polygon_rows(1.0, n_poly)
    M = G.shape[1]

    def rows(k):
        a = G[k] / np.linalg.norm(G[k], axis=1, keepdims=True)
        b = h[k] / np.linalg.norm(G[k], axis=1)
        return np.asfortranarray(np.vstack([a, Pa])), np.concatenate([b, Pb * R[k]])

    solver = piqp.DenseSolver()
    solver.settings.verbose = False
    Gq, hq = rows(0)
    solver.setup(P=np.asfortranarray(2 * np.eye(2)), c=-2 * r[0], G=Gq, h_u=hq)
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for k in range(n):
            Gq, hq = rows(k)
            solver.update(c=-2 * r[k], G=Gq, h_u=hq)
            solver.solve()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    return {"n": n, "M": M, "seconds_median": med, "rate": n / med}


def main(argv=None) -> dict:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", default="experiments/out/bench_qcqp.json")
    p.add_argument("--n", type=int, default=10_000, help="problems per jax batch")
    p.add_argument("--n-piqp", type=int, default=500, help="problems solved by piqp")
    p.add_argument("--n-single", type=int, default=500, help="single jitted calls (M=8 only)")
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--piqp-repeats", type=int, default=3)
    p.add_argument("--Ms", type=int, nargs="+", default=[1, 8, 32])
    p.add_argument("--n-poly", type=int, default=64)
    p.add_argument("--seed", type=int, default=0)
    args = p.parse_args(argv)

    info = machine()
    print(
        f"CPU: {info['cpu']} | cores: {info['cores']} (affinity {info['affinity']}) | "
        f"load(1 min): {info['loadavg_1min']} | jax {info['jax']} on {info['jax_devices']} | "
        f"piqp {info['piqp']}"
    )
    rng = np.random.default_rng(args.seed)
    results = []
    for M in args.Ms:
        data = problems(rng, args.n, M)
        jx = bench_jax(data, args.repeats)
        pq = bench_piqp(data, args.n_piqp, args.n_poly, args.piqp_repeats)
        pu = bench_piqp_update(data, args.n_piqp, args.n_poly, args.piqp_repeats)
        sub = jx.pop("out")
        both = np.asarray(sub.feasible[: args.n_piqp]) & pq.pop("feasible")
        diff = np.linalg.norm(np.asarray(sub.u[: args.n_piqp]) - pq.pop("u"), axis=1)
        row = {
            "M": M,
            "jax": jx,
            "piqp": pq,
            "piqp_update": pu,
            "ratio_vs_piqp": jx["rate"] / pq["rate"],
            "ratio_vs_piqp_update": jx["rate"] / pu["rate"],
            "max_abs_u_diff_vs_piqp_feasible": float(diff[both].max(initial=0.0)),
            "polygon_gap_bound": float(1 - np.cos(np.pi / args.n_poly)),
        }
        if M == 8 and args.n_single:
            row["jax_single"] = bench_jax_single(data, args.n_single)
        results.append(row)
        print(f"M={M}: done (jax {jx['rate']:.3g}/s, piqp {pq['rate']:.3g}/s)", flush=True)

    header = (
        "| M | jax compile (s) | jax problems/s | piqp problems/s | ratio "
        "| piqp update() problems/s | ratio | max |du| vs piqp |"
    )
    lines = [
        header,
        "|---|---|---|---|---|---|---|---|",
    ]
    for row in results:
        lines.append(
            f"| {row['M']} | {row['jax']['compile_s']:.2f} | {row['jax']['rate']:,.0f} | "
            f"{row['piqp']['rate']:,.0f} | {row['ratio_vs_piqp']:.1f}x | "
            f"{row['piqp_update']['rate']:,.0f} | {row['ratio_vs_piqp_update']:.1f}x | "
            f"{row['max_abs_u_diff_vs_piqp_feasible']:.1e} |"
        )
    table = "\n".join(lines)
    print()
    print(
        f"N = {args.n} problems per jax batch (median of {args.repeats}); piqp on "
        f"{args.n_piqp} problems (median of {args.piqp_repeats}), n_poly = {args.n_poly}; float32 jax, "
        f"float64 piqp"
    )
    print(table)
    for row in results:
        if "jax_single" in row:
            print(
                f"\njitted solve called one problem at a time (M={row['M']}): "
                f"{row['jax_single']['rate']:,.0f} problems/s"
            )

    report = {"machine": info, "args": vars(args), "results": results, "table": table}
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(report, indent=2))
    print(f"\nwrote {out}")
    return report


if __name__ == "__main__":
    main()
