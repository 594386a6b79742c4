"""One training run from a ``TrainConfig``: train, evaluate, save, draw.

This is what ``hjb-train`` does after Hydra has composed the config; it is a
plain function so that tests and scripts can call it in-process.
"""

from __future__ import annotations

import json
import shutil
import time
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax import config as C
from hjb_jax.element import env as envlib
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.learn.diagnostics import hjb_residual
from hjb_jax.learn.train import TrainingDiverged, init_state, resolve_batch_method, stack, train, unstack
from hjb_jax.models.bspline import BSplineModel
from hjb_jax.models.reversal import ReversalModel
from hjb_jax.primitive.core import Primitive, save_primitive
from hjb_jax.reference.choice import Reference
from hjb_jax.reference.exact import metrics as reference_metrics
from hjb_jax.reference.exact import near_metrics
from hjb_jax.runs.batches import exploration, last_epoch_batch
from hjb_jax.runs.checkpoint import latest_meta, load_train_state, save_train_state


def evaluate_primitive(prim: Primitive, env_params, reference: Reference | None, eval_radius: float,
                       key, held=None) -> dict:
    """Errors against ``reference`` (when there is one) and the held-out HJB residual.

    Args:
        prim: the trained primitive.
        env_params: the exploration task (for the held-out transitions).
        reference: from ``hjb_jax.reference.choice.choose_reference`` (``None``: no reference).
        eval_radius: radius of the evaluation disc (outside the element).
        key: PRNG key of the held-out transitions (64 x 64 of them, drawn here).
        held: flat held-out transitions (N, ...) to read the residual on instead: the
            pipeline passes the posterior's held-out batch, which it has drawn already, so that
            no second exploration program compiles (measured 8.6 s of a tiny run on one core).
    """
    out: dict = {}
    if reference is not None and reference.robot is not None:
        out.update(_robot_metrics(prim, reference, eval_radius))
    elif reference is not None:
        grid, Vr, ur = reference.on_grid(prim.shape, eval_radius)
        m = _grid_metrics(prim.model, prim.shape, grid, Vr, ur)
        out.update({k: float(v) for k, v in m.items()})
        if prim.posterior is not None:
            out.update({k: float(v) for k, v in _calibration(prim, grid, Vr, ur).items()})
        out["reference"] = reference.name
        out["eval_points"] = int(grid.shape[0])
        out["band_points"] = int(out["band_points"])
    else:
        out["reference"] = "none"
    if held is None:
        held = envlib.flatten(exploration(env_params, key, 64, 64))
    out["hjb_residual"] = float(_residual(prim.model, held, prim.cost, prim.discount))
    return out


# One compiled program each (run eagerly, the evaluation compiled ~150 small programs: 9 s of a 37 s run).
@eqx.filter_jit
def _grid_metrics(model, shape, grid, Vr, ur):
    V, u = model.value_policy(grid)
    dist = shape.distance(grid)
    out = dict(reference_metrics(V, u, Vr, ur))
    out.update(near_metrics(V, Vr, ur, dist))
    out["value_min"] = jnp.min(V)
    out["value_max_deficit"] = jnp.max(Vr - V) / jnp.max(Vr)  # the largest undershoot, relative to max V
    return out


@eqx.filter_jit
def _calibration(prim, grid, Vr, ur):
    """How well ``sigma_V`` and ``sigma_u`` describe the errors against the reference: coverage of
    ``|err| <= k sigma`` for k = 1, 2, 3 and the Spearman rank correlation of sigma with |err|."""
    from hjb_jax.learn.posterior import calibration

    V, u = prim.model.value_policy(grid)
    return calibration(jnp.abs(V - Vr), prim.value_std(grid), jnp.abs(u - ur), prim.policy_std(grid))


def _robot_metrics(prim: Primitive, reference: Reference, eval_radius: float) -> dict:
    """The errors of a primitive for a robot with d > 2 against its grid reference.

    The evaluation states are each position of the 2-D evaluation lattice (spacing 0.1) with 16
    headings or relative velocities (``Reference.on_grid``). The policy cosine is taken in the
    scaled inputs ``R^(1/2) u``, where the composer works. The unicycle's figures come with
    ``heading_blind_rel_rmse``: the single integrator's exact V at the same position against the
    same reference (turning is cheap, so this is already close, and the bar sits below it)."""
    from hjb_jax.element.robots import Unicycle
    from hjb_jax.reference.choice import choose_reference

    grid, Vr, ur = reference.on_grid(prim.shape, eval_radius)
    L = jnp.linalg.cholesky(prim.robot.R).T
    m = _scaled_metrics(prim.model, grid, Vr, ur, prim.shape.distance(grid[:, :2]), L)
    out = {k: float(v) for k, v in m.items()}
    out.update({"reference": reference.name, "eval_points": int(grid.shape[0]), "band_points": int(out["band_points"]),
                "robot": prim.robot.name, "state_dim": int(prim.robot.state_dim)})
    if isinstance(prim.robot, Unicycle):
        si = choose_reference(prim.shape, prim.velocity, Cost(prim.cost.q), prim.discount)
        if si is not None:
            Vb, _ = si.fn(grid[:, :2])
            out["heading_blind_rel_rmse"] = float(jnp.sqrt(jnp.mean((Vb - Vr) ** 2)) / jnp.sqrt(jnp.mean(Vr**2)))
    return out


@eqx.filter_jit
def _scaled_metrics(model, grid, Vr, ur, dist, L):
    V, u = model.value_policy(grid)
    out = dict(reference_metrics(V, u @ L.T, Vr, ur @ L.T))
    near = near_metrics(V, Vr, ur, dist)
    # the level-set gap reads |grad V_ref| as |u_ref|, true for the point mass's standard cost only
    out.update(band_value_rmse=near["band_value_rmse"], band_points=near["band_points"])
    out["value_min"] = jnp.min(V)
    out["value_max_deficit"] = jnp.max(Vr - V) / jnp.max(Vr)
    return out


@eqx.filter_jit
def _residual(model, held, cost, discount):
    """The Eq. (6) residual on flat held-out transitions (``hjb_jax.learn.diagnostics.hjb_residual``)."""
    return hjb_residual(model, held, cost, discount)


class _History:
    """``history.jsonl``: one JSON line per epoch, appended after every chunk (survives a crash).

    A resumed run keeps the lines of the epochs before its checkpoint and drops
    any written after it by the interrupted run.
    """

    def __init__(self, path: Path, start: int):
        self.path = path
        kept: list[str] = []
        if start > 0 and path.is_file():
            for line in path.read_text().splitlines():
                try:
                    if json.loads(line)["epoch"] < start:
                        kept.append(line)
                except (json.JSONDecodeError, KeyError, TypeError):
                    break  # a line torn by the kill: drop it and the rest
        path.write_text("".join(k + "\n" for k in kept))
        self.last = json.loads(kept[-1]) if kept else {}

    def append(self, end_epoch: int, infos: dict) -> None:
        n = len(next(iter(infos.values())))
        with open(self.path, "a") as f:
            for i in range(n):
                row = {"epoch": end_epoch - n + i}
                row.update({k: float(np.asarray(v[i]).ravel()[0]) for k, v in infos.items()
                            if np.asarray(v[i]).size == 1})
                f.write(json.dumps(row) + "\n")
                self.last = row


def _initial_state(cfg: C.TrainConfig, out: Path, model, rule, resolved: dict):
    """The fresh ``TrainState``, or with ``resume=true`` the checkpoint in ``out`` (and its seconds)."""
    import warnings

    fresh = init_state(model, rule)
    if cfg.resume:
        if latest_meta(out) is None:
            warnings.warn(f"resume=true but {out / 'train_state'} holds no checkpoint: starting at epoch 0",
                          stacklevel=3)
            return fresh, 0.0
        state, meta = load_train_state(out, fresh, config=resolved)
        print(f"resuming {out} at epoch {meta['epoch']} of {cfg.trainer.epochs}", flush=True)
        return state, float(meta.get("seconds", 0.0))
    shutil.rmtree(out / "train_state", ignore_errors=True)  # a fresh run: no stale checkpoint
    return fresh, 0.0


def _diverged(e: TrainingDiverged, kept: str) -> TrainingDiverged:
    err = TrainingDiverged(e.epoch, e.terms)
    err.args = (f"{err.args[0]}; {kept}",)
    return err


def run(cfg: C.TrainConfig, out_dir: str | Path | None = None, resolved: dict | None = None) -> dict:
    """Train one primitive and write ``metrics.json``, the primitive and figures to ``out_dir``."""
    t_start = time.perf_counter()
    C.validate(cfg)
    out = Path(out_dir or cfg.out_dir)
    out.mkdir(parents=True, exist_ok=True)
    built = C.build(cfg)
    resolved = resolved if resolved is not None else C.to_dict(cfg)
    if built.rule is None:  # the RL baselines (MATH.md section 7)
        from hjb_jax.baselines import train_baseline

        if cfg.resume:
            raise C.ConfigError(f"resume=true is not available for trainer.rule={cfg.trainer.rule} (the PPO "
                                "baselines train in one call of their library, without train-state checkpoints)")
        model, hist = train_baseline(cfg, built, progress=cfg.progress)
        rows = {k: v for k, v in hist.items() if isinstance(v, np.ndarray) and v.ndim == 1}
        if rows:  # one line per PPO evaluation point
            _History(out / "history.jsonl", 0).append(len(next(iter(rows.values()))), rows)
        return _finish(cfg, built, out, model, hist, resolved, t_start)
    t = cfg.trainer
    n_base = getattr(built.model, "n_base", None)
    if t.rule == "maximal_subsolution" and n_base and t.n_envs * t.n_steps < 20 * n_base:
        import warnings

        warnings.warn(f"{t.n_envs * t.n_steps} transitions for {n_base} GP base points: below 20 per "
                      "base point the fit is unreliable (measured: 2,000 transitions gave V rel. RMSE 6.6, "
                      "20,000 gave 0.04)", stacklevel=2)
    if cfg.env.start == "uncertainty":
        return _run_guided(cfg, built, out, resolved, t_start)
    if cfg.resume_from is not None:  # continual learning (hjb_jax.runs.continual)
        from hjb_jax.runs.continual import MERGED_POSTERIOR, merge_run

        model, hist, extra, memory, seeds = merge_run(cfg, built, out)
        _History(out / "history.jsonl", 0).append(1, {k: v for k, v in hist.items() if isinstance(v, np.ndarray)})
        return _finish(cfg, built, out, model, hist, resolved, t_start, skip_posterior=MERGED_POSTERIOR, extra=extra,
                       memory=memory, memory_seeds=seeds)
    state, prev_seconds = _initial_state(cfg, out, built.model, built.rule, resolved)
    start = int(state.epoch)
    log = _History(out / "history.jsonl", start)
    last_ckpt = [start]

    def on_chunk(st, infos):
        log.append(int(st.epoch), infos)
        e = int(st.epoch)
        if cfg.checkpoint_every and (e - last_ckpt[0] >= cfg.checkpoint_every or e == t.epochs):
            save_train_state(out, st, config=resolved, seconds=prev_seconds + time.perf_counter() - t_start)
            last_ckpt[0] = e

    try:
        model, hist = train(built.env, built.model, built.rule, built.task, epochs=t.epochs, n_envs=t.n_envs,
                            n_steps=t.n_steps, seed=cfg.seed, chunk=t.chunk, progress=cfg.progress,
                            state=state, on_chunk=on_chunk)
    except TrainingDiverged as e:
        meta = latest_meta(out)
        kept = (f"the last good checkpoint ({meta['epoch']} epochs done) is kept in {out / 'train_state'}"
                if meta else "no checkpoint had been written yet")
        raise _diverged(e, kept) from None
    hist["train_seconds"] += prev_seconds
    hist["env_steps"] = t.epochs * t.n_envs * t.n_steps
    if "loss" not in hist:  # resumed a finished run: nothing left to train
        hist["loss"] = np.asarray([log.last.get("loss", float("nan"))])
    memory = None
    if t.keep_memory:  # the summary that resume_from merges into (hjb_jax.runs.continual)
        from hjb_jax.runs.continual import memory_of_run

        memory = memory_of_run(cfg, built, model)
    return _finish(cfg, built, out, model, hist, resolved, t_start, memory=memory, memory_seeds=[cfg.seed])


def _run_guided(cfg: C.TrainConfig, built: C.Built, out: Path, resolved: dict, t_start: float) -> dict:
    """``env.start=uncertainty``: one epoch's budget in rounds of uncertainty-guided starts
    (``hjb_jax.learn.guided``); the primitive's posterior then reads the union of the rounds."""
    from hjb_jax.learn.guided import GuidedSettings, train_guided

    t, ev = cfg.trainer, cfg.env
    g = GuidedSettings(rounds=ev.start_rounds, pool=ev.start_pool, power=ev.start_power, uniform=ev.start_uniform)
    model, hist, data = train_guided(built.env, built.model, built.rule, built.task, t.posterior, g,
                                     n_envs=t.n_envs, n_steps=t.n_steps, seed=cfg.seed, progress=cfg.progress)
    rows = {k: v for k, v in hist.items() if isinstance(v, np.ndarray) and v.ndim == 1}
    _History(out / "history.jsonl", 0).append(ev.start_rounds, rows)
    return _finish(cfg, built, out, model, hist, resolved, t_start, data=data)


def make_primitive(built: C.Built, model) -> Primitive:
    """The primitive of a trained ``model`` for the element of ``built``."""
    return Primitive(model=model, shape=built.shape, velocity=built.env.dynamics.velocity, cost=built.task.cost,
                     discount=built.task.discount, domain_radius=built.env.domain_radius,
                     u_max=jnp.float32(built.u_max), kind=built.role, robot=built.env.robot)


def _held_out(cfg: C.TrainConfig, built: C.Built):
    """As many held-out exploration transitions as the training budget, from a key no epoch uses
    (leading shape ``(T, E)``): what the posterior and the row residual read."""
    t = cfg.trainer
    return exploration(built.env, jax.random.PRNGKey(cfg.seed + 20_011), t.n_envs, t.n_steps)


def _posterior(cfg: C.TrainConfig, built: C.Built, model, info: dict, data=None):
    """The error bars of a maximal-subsolution fit (``hjb_jax.learn.posterior``) and the held-out
    transitions it read (leading shape ``(T, E)``), or ``(None, None)``.

    The training transitions are those of the last epoch, drawn again from its key (the
    maximal subsolution of that epoch is the trained head); the held-out episodes, as many, come
    from a key no epoch uses. ``data`` (leading shape ``(T, E)``): the training transitions
    instead (``env.start=uncertainty``: every round's). ``info`` receives the timing and the noise
    model's figures: ``posterior_seconds`` (the last epoch's batch drawn again, and the fit) and
    ``held_out_seconds`` apart (the held-out draw, which a run without the posterior makes too)."""
    import warnings

    from hjb_jax.learn.posterior import fit_posterior
    from hjb_jax.learn.subsolution import midpoints
    from hjb_jax.models.base import LinearHeads

    t, ps = cfg.trainer, cfg.trainer.posterior
    if not ps.enabled or t.rule != "maximal_subsolution" or not isinstance(model, LinearHeads):
        return None, None
    if int(built.env.robot.state_dim) > 2:
        warnings.warn(f"trainer.posterior: not built for robot {built.env.robot.name!r} (state dimension "
                      f"{int(built.env.robot.state_dim)}: the banded covariance is built for 2-D states only); "
                      "the primitive has no value_std", stacklevel=3)
        info["posterior"] = "not built (state dimension > 2)"
        return None, None
    # the held-out draw first: the row residual and the evaluation read it too (a run without the
    # posterior draws it all the same), and it compiles the exploration program that the last
    # epoch's batch then reuses
    t0 = time.perf_counter()
    held = jax.block_until_ready(_held_out(cfg, built))
    info["held_out_seconds"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    tr = last_epoch_batch(cfg, built) if data is None else envlib.flatten(data)
    if t.subsolution.midpoint:
        tr = midpoints(tr)
    post = fit_posterior(model, tr, held, built.task, ps, built.env.domain_radius)
    jax.block_until_ready(post)
    info.update({"posterior": "laplace+gap", "posterior_seconds": time.perf_counter() - t0,
                 "posterior_tau": float(post.tau), "posterior_noise_rms": float(post.noise_rms)})
    if ps.error_field:
        post = _error_field(cfg, built, model, post, info)
    return post, held


def _error_field(cfg: C.TrainConfig, built: C.Built, model, post, info: dict):
    """``post`` with the simulated gap field in its ``sigma_V`` (``trainer.posterior.error_field``,
    :func:`hjb_jax.learn.policy_eval.error_field`), or unchanged with a warning when too few
    rollouts reach the element. ``info`` receives its figures and seconds."""
    import warnings

    import equinox as eqx

    from hjb_jax.learn.policy_eval import error_field

    ps = cfg.trainer.posterior
    t0 = time.perf_counter()
    field, c, stats = error_field(model, built.env, float(built.task.discount), jax.random.PRNGKey(cfg.seed + 30_011),
                                  ps.error_starts, ps.error_dt, ps.error_horizon, ps.error_spacing,
                                  unreached=ps.error_unreached)
    info.update({"error_field_seconds": time.perf_counter() - t0, "error_field_starts": stats["starts"],
                 "error_field_reached": stats["reached"], "error_field_gap_rms": stats["gap_rms"]})
    if field is None:
        warnings.warn(f"trainer.posterior.error_field: not built ({stats['why']}); sigma_V keeps the branch gap",
                      stacklevel=4)
        info["error_field"] = f"not built: {stats['why']}"
        return post
    scale = jnp.asarray(ps.error_scale * c, jnp.float32)
    info.update({"posterior": "laplace+gap_field", "error_field_scale": float(scale)})
    return eqx.tree_at(lambda p: (p.error_field, p.error_scale), post, (field, scale),
                       is_leaf=lambda v: v is None)


def _row_residual(cfg: C.TrainConfig, built: C.Built, model, held, info: dict):
    """The stored field of the Eq. (11) row's residual (``trainer.row_residual``,
    :func:`hjb_jax.learn.row_residual.fit_row_residual`) and the held-out transitions it read
    (leading shape ``(T, E)``): the posterior's ``held`` when given, else as many as the training
    budget from the posterior's key (drawn here; ``evaluate_primitive`` then reads them too).
    ``(None, held)`` when disabled, or for the PPO baselines (their ``V`` is not the HJB value of
    this cost: no Eq. (11) row to correct). ``info`` receives the field's figures and seconds."""
    from hjb_jax.config.build import build_residual_basis
    from hjb_jax.learn.row_residual import MAX_BLOCK_BYTES, block_bytes, fit_row_residual

    t = cfg.trainer
    if not t.row_residual.enabled:
        return None, held
    if built.rule is None:
        info["row_residual"] = f"not built (trainer.rule={t.rule}: a PPO value is not the HJB value of this cost)"
        return None, held
    basis = build_residual_basis(cfg)
    if block_bytes(basis) > MAX_BLOCK_BYTES:
        import warnings

        why = (f"not built (state dimension {basis.d}: {basis.n_basis:,} weights need "
               f"{block_bytes(basis) / 1e9:.1f} GB of Gram blocks)")
        warnings.warn(f"trainer.row_residual: {why}; the primitive has no row_residual "
                      "(hjb-compose row_residual=true will refuse it)", stacklevel=3)
        info["row_residual"] = why
        return None, held
    t0 = time.perf_counter()
    if held is None:
        held = _held_out(cfg, built)
    field, stats = fit_row_residual(model, envlib.flatten(held), built.task.cost, built.task.discount,
                                    basis, t.row_residual.ridge)
    info.update(stats, row_residual_seconds=time.perf_counter() - t0)
    return field, held


def _finish(cfg: C.TrainConfig, built: C.Built, out: Path, model, hist: dict, resolved: dict,
            t_start: float, data=None, skip_posterior: str | None = None, extra: dict | None = None,
            memory=None, memory_seeds: list[int] | None = None) -> dict:
    """Evaluate a trained model, save it as a primitive, draw its figures, write metrics.json.

    ``cfg`` supplies the run's own settings only (figures, seed, the labels in metrics.json).
    ``skip_posterior``: build no posterior, and say why in ``metrics["posterior"]``; ``extra``: more
    entries of metrics.json; ``memory``: the fit's ``hjb_jax.learn.continual.Memory`` (of the batches
    of ``memory_seeds``), written next to the primitive (else a stale one is removed).
    """
    from hjb_jax.runs.continual import drop_memory, save_memory

    jax.block_until_ready(model)
    if built.reversal is not None and not isinstance(model, ReversalModel):  # V = min(W, W o S) of the forward branch
        model = ReversalModel(model, *built.reversal)
    prim = make_primitive(built, model)
    post_info, held = {}, None
    if skip_posterior is None:
        post, held = _posterior(cfg, built, model, post_info, data)
    else:
        post = None
        if cfg.trainer.posterior.enabled:
            import warnings

            warnings.warn(f"trainer.posterior: {skip_posterior}; the primitive has no value_std", stacklevel=3)
            post_info["posterior"] = skip_posterior
    if post is not None:
        prim = eqx.tree_at(lambda p: p.posterior, prim, post, is_leaf=lambda v: v is None)
    field, held = _row_residual(cfg, built, model, held, post_info)
    if field is not None:
        prim = eqx.tree_at(lambda p: p.row_residual, prim, field, is_leaf=lambda v: v is None)
    metrics = evaluate_primitive(prim, built.env, built.reference, built.eval_radius,
                                 jax.random.PRNGKey(cfg.seed + 10_007),
                                 held=None if held is None else envlib.flatten(held))
    metrics.update(post_info)
    metrics.update({"train_seconds": float(hist["train_seconds"]), "env_steps": int(hist["env_steps"]),
                    "compile_seconds": float(hist.get("compile_seconds", float("nan"))),
                    "final_loss": float(hist["loss"][-1]), "model": cfg.model.type,
                    "trainer": cfg.trainer.name})
    fwd = model.forward if isinstance(model, ReversalModel) else model
    if isinstance(fwd, BSplineModel):  # the grid the fit used (config.build.knot_spacing: the budget rule)
        metrics.update({"knot_spacing": float(np.ravel(np.asarray(fwd.spacing))[0]),
                        "critic_weights": int(fwd.n_basis)})
    for k in ("qp_converged", "qp_gap", "qp_dual", "qp_primal", "qp_iterations", "qp_rounds", "thin_basis",
              "touched_basis"):
        if k in hist:
            metrics[k] = float(hist[k][-1])
    # A few thin functions sit on the rim of the training disc, where most of their support lies
    # outside it (measured: 30 of 1,600 at knot spacing 0.3 with 200,000 transitions); more than 5%
    # means the data do not cover the basis.
    if metrics.get("thin_basis", 0.0) > 0.05 * metrics.get("touched_basis", float("inf")):
        import warnings

        warnings.warn(f"{int(metrics['thin_basis'])} of {int(metrics['touched_basis'])} basis functions are touched "
                      "by fewer than 10 visited states: the maximal subsolution lifts V there (more transitions, "
                      "or a coarser model.knot_spacing)", stacklevel=3)
    sub = cfg.trainer.subsolution
    if "contacts" in hist and cfg.trainer.rule in ("maximal_subsolution", "distill"):  # the rules with contact rows
        n_contacts = int(np.max(np.asarray(hist["contacts"])))
        metrics["contacts"] = n_contacts
        if n_contacts > sub.max_contacts:
            import warnings

            warnings.warn(f"{n_contacts} contact transitions in an epoch, but trainer.subsolution.max_contacts is "
                          f"{sub.max_contacts}: the QP kept only the first {sub.max_contacts} contact rows (raise "
                          "trainer.subsolution.max_contacts)", stacklevel=3)
    if metrics.get("qp_converged", 1.0) < 1.0:
        import warnings

        warnings.warn(f"the critic QP stopped short of its tolerance (gap {metrics['qp_gap']:.2g}, relative "
                      f"dual residual {metrics.get('qp_dual', float('nan')):.2g}); check the metrics. "
                      "trainer.subsolution.qp_iters (with a working set: working_rounds or working_set) or more "
                      "transitions may help", stacklevel=3)
    metrics.update(extra or {})
    if memory is not None:
        mem_meta = save_memory(out, memory, built, cfg.trainer.subsolution, memory_seeds or [])
        metrics.update(memory_bytes=mem_meta["nbytes"], memory_transitions=mem_meta["transitions"])
    else:
        drop_memory(out)
    save_primitive(out, prim, config=resolved, metrics=metrics)
    if cfg.figures:
        from hjb_jax.plotting import primitive as plotting

        plotting.primitive_figures(prim, out, eval_radius=built.eval_radius)
        ref = built.reference if built.reference is not None and built.reference.robot is None else None
        plotting.uncertainty_figure(prim, out, eval_radius=built.eval_radius, reference=ref)
    metrics["wall_seconds"] = time.perf_counter() - t_start
    (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
    return metrics


# Element keys that may differ inside one batch (everything else must be equal).
BATCH_KEYS = ("width", "height", "radius", "vertices", "velocity", "polygon_seed", "role")


def _check_batch(cfgs: list[C.TrainConfig]) -> None:
    if not cfgs:
        raise C.ConfigError("run_batch needs at least one config")
    ref_d = C.to_dict(cfgs[0])
    for k in BATCH_KEYS:
        ref_d["element"].pop(k)
    for i, cfg in enumerate(cfgs[1:], 1):
        d = C.to_dict(cfg)
        for k in BATCH_KEYS:
            d["element"].pop(k)
        found = C.diff(ref_d, d)
        if found:
            k, a, b = found[0]
            raise C.ConfigError(f"run_batch: config {i} differs from config 0 in {k} ({b!r} against {a!r}); "
                                f"a batch may differ only in element.{{{', '.join(BATCH_KEYS)}}}")
    for i, cfg in enumerate(cfgs):
        if cfg.resume:
            raise C.ConfigError(f"run_batch: config {i} has resume=true; batched runs do not checkpoint "
                                "(train the element alone to resume it)")


def run_batch(cfgs: list[C.TrainConfig], out_dirs: list[str | Path] | None = None,
              batch_method: str = "auto") -> list[dict]:
    """Train B elements in one vmapped program; write one primitive per element.

    The configs may differ only in the element's size, vertices (same count),
    velocity and role (``BATCH_KEYS``); the model type, trainer, cost, discount
    and seed are shared. Element ``b`` sees the same epoch keys as a separate
    ``run(cfgs[b])``, so its result matches that run up to float round-off. Each
    output directory gets what ``run`` writes; ``metrics.json`` also records
    ``batch_size`` and ``batch_train_seconds`` (the wall time of the whole batch;
    ``train_seconds`` is that divided by B).

    ``batch_method`` (``auto`` | ``vmap`` | ``map``) is that of ``hjb_jax.learn.train.train``.

    Returns:
        the B metrics dicts.
    """
    t_start = time.perf_counter()
    cfgs = [C.validate(c) for c in cfgs]
    _check_batch(cfgs)
    outs = [Path(d) for d in (out_dirs or [c.out_dir for c in cfgs])]
    if len(outs) != len(cfgs) or len({o.resolve() for o in outs}) != len(outs):
        raise C.ConfigError(f"run_batch: need {len(cfgs)} distinct output directories (got {len(outs)})")
    builts = [C.build(c) for c in cfgs]
    kinds = {(type(b.shape).__name__, tuple(b.shape.vertices.shape) if isinstance(b.shape, geometry.Polygon) else ())
             for b in builts}
    if len(kinds) != 1:
        raise C.ConfigError(f"run_batch: every element must have the same shape kind and vertex count "
                            f"(got {sorted(kinds)})")
    cfg0, t = cfgs[0], cfgs[0].trainer
    b0 = builts[0]
    B = len(cfgs)
    models, hist = train(stack([b.env for b in builts]), stack([b0.model] * B), b0.rule,
                         stack([b.task for b in builts]), epochs=t.epochs,
                         n_envs=t.n_envs, n_steps=t.n_steps, seed=cfg0.seed, chunk=t.chunk,
                         progress=cfg0.progress, batched=True, batch_method=batch_method)
    jax.block_until_ready(models)
    batch_seconds = hist["train_seconds"]
    results = []
    for b, (cfg, out, built, m) in enumerate(zip(cfgs, outs, builts, unstack(models, B))):
        out.mkdir(parents=True, exist_ok=True)
        shutil.rmtree(out / "train_state", ignore_errors=True)
        h = {k: v[:, b] for k, v in hist.items() if isinstance(v, np.ndarray) and v.ndim == 2}
        h.update(train_seconds=batch_seconds / B, env_steps=t.epochs * t.n_envs * t.n_steps,
                 compile_seconds=hist["compile_seconds"])
        log = _History(out / "history.jsonl", 0)
        log.append(t.epochs, {k: v for k, v in h.items() if isinstance(v, np.ndarray)})
        metrics = _finish(cfg, built, out, m, h, C.to_dict(cfg), t_start)
        metrics.update(batch_size=B, batch_train_seconds=batch_seconds,
                       batch_method=resolve_batch_method(batch_method))
        (out / "metrics.json").write_text(json.dumps(metrics, indent=2))
        results.append(metrics)
    return results
