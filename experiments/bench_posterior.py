"""What the posterior (issue 16) costs: at training, and per composer step with risk rows on.

    python experiments/bench_posterior.py [--quick] [--json PATH]

In one process:
- for the static rectangle and the car at 0.8 (the default B-spline trainer, or a CI-sized one
  with ``--quick``): ``hjb-train``'s training time (compile included) and the posterior's time
  from the same run (``posterior_seconds`` plus ``error_field_seconds``, the simulated gap field's
  rollouts and fit: compile included, the cost a single run pays; the held-out draw, which a run
  without the posterior makes too, apart as ``held_out_seconds``), then the posterior again on the
  same data (compiled, the held-out draw included: the cost in a sweep of same-sized elements, or
  with ``HJB_JAX_CACHE``); each as a ratio to the training time;
- the same posterior time over the training run less its own compile (``compile_seconds``): both
  compiled, the cost in a sweep;
- the jitted composer step with 8 car obstacles of that car primitive, ``risk.kappa = 0`` against
  ``risk.mode=margin`` and ``chance`` at ``kappa = 2``, and ``row_residual=true`` (the stored field
  of the row's residual, one more basis evaluation per row): medians of interleaved rounds, ratios
  to ``kappa = 0`` (issue 16's bar for the risk rows: <= 1.5x).
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np


def _train(over: list[str], out: Path):
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(over + ["progress=false", "figures=false"])
    m = run(cfg, out, resolved=d)
    return cfg, m


def _posterior_again(cfg, out: Path) -> float:
    """The posterior of the saved primitive on its run's data, timed after the run compiled it."""
    from hjb_jax import config as C
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.runs.pipeline import _posterior

    built, model = C.build(cfg), load_primitive(out).model
    t0 = time.perf_counter()
    post, _ = _posterior(cfg, built, model, {})
    jax.block_until_ready(post)
    return time.perf_counter() - t0


def _step_ratios(car_dir: Path, rounds: int, calls: int) -> dict:
    from hjb_jax.compose import composer as Cm
    from hjb_jax.element.geometry import Rectangle
    from hjb_jax.primitive.core import load_primitive
    from hjb_jax.primitive.exact import exact_primitive

    car = load_primitive(car_dir)
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    pos = np.asarray([[2.5 * j - 9.0, 2.0 * (j % 3) - 2.0] for j in range(8)], np.float32)

    def scene(**kw):
        specs = [Cm.ElementSpec(goal, position=(0.0, 10.0), role="goal")]
        specs += [Cm.ElementSpec(car, position=tuple(p), velocity=(0.8, 0.0)) for p in pos]
        return Cm.make_composer(specs, **kw)

    step = jax.jit(Cm.compose_step)
    comps = {"kappa0": scene(), "margin": scene(risk_kappa=2.0), "chance": scene(risk_kappa=2.0, risk_mode="chance"),
             "row_residual": scene(row_residual=True)}
    s, P = jnp.asarray([0.3, -1.5]), jnp.asarray(pos * 0.5)
    for c in comps.values():
        jax.block_until_ready(step(c, s, P))
    t = {k: [] for k in comps}
    for _ in range(rounds):
        for k, c in comps.items():
            t0 = time.perf_counter()
            for _ in range(calls):
                u, _ = step(c, s, P)
            jax.block_until_ready(u)
            t[k].append((time.perf_counter() - t0) / calls * 1e6)
    med = {k: float(np.median(v)) for k, v in t.items()}
    return {"step_us": med, "ratio": {k: v / med["kappa0"] for k, v in med.items()}, "obstacles": len(pos)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="CI-sized training (knot spacing 0.5, 40,000 transitions)")
    ap.add_argument("--json", default=None)
    a = ap.parse_args(argv)
    small = ["model.knot_spacing=0.5", "model.refine=1", "trainer=default"] if a.quick else []
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for name, over in (("rectangle", []), ("car", ["element=car"])):
            out = Path(tmp) / name
            cfg, m = _train(over + small, out)
            warm = _posterior_again(cfg, out)
            # the Laplace part and the error field (trainer.posterior.error_field) together: the whole posterior
            cold = m["posterior_seconds"] + m.get("error_field_seconds", 0.0)
            rows.append({"element": name, "train_seconds": m["train_seconds"],
                         "posterior_seconds": cold, "error_field_seconds": m.get("error_field_seconds", 0.0),
                         # the held-out draw, apart: the row residual and the evaluation read it too
                         "held_out_seconds": m.get("held_out_seconds", float("nan")),
                         "posterior_warm_seconds": warm,
                         "ratio_cold": cold / m["train_seconds"],
                         "ratio_warm": warm / m["train_seconds"],
                         # both compiled: the training run less its own compile (metrics' compile_seconds)
                         "train_compiled_seconds": m["train_seconds"] - m["compile_seconds"],
                         "ratio_compiled": warm / (m["train_seconds"] - m["compile_seconds"]),
                         "value_rel_rmse": m["value_rel_rmse"],
                         "value_coverage_1": m["value_coverage_1"], "value_coverage_2": m["value_coverage_2"],
                         "value_std_spearman": m["value_std_spearman"]})
            print(json.dumps(rows[-1]), flush=True)
        step = _step_ratios(Path(tmp) / "car", rounds=5 if a.quick else 9, calls=200 if a.quick else 500)
    res = {"training": rows, "compose": step, "quick": a.quick}
    print(json.dumps(step), flush=True)
    if a.json:
        Path(a.json).write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
