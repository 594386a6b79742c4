"""Range checks of a ``TrainConfig``: one clear line per failure, warnings for odd but legal input."""

from __future__ import annotations

import warnings

import numpy as np

from hjb_jax.checks import ConfigError, check_all_finite, check_finite, check_int_at_least, check_nonneg, check_positive
from hjb_jax.config.build import build_shape, u_star_disc
from hjb_jax.config.schema import RULES, PPOConfig, TrainConfig
from hjb_jax.element.robots import robot_from_name


def validate(cfg: TrainConfig) -> TrainConfig:
    """Range checks with one clear line per failure; warnings for odd but legal input."""
    check_all_finite(cfg)
    robot = robot_from_name(cfg.robot.name, r_omega=cfg.robot.r_omega)  # names robot / robot.r_omega
    e = cfg.element
    if e.kind not in ("rectangle", "circle", "polygon", "random_polygon"):
        raise ConfigError(f"element.kind must be rectangle, circle, polygon or random_polygon "
                          f"(got {e.kind!r})")
    if e.kind == "rectangle":
        check_positive("element.width", e.width)
        check_positive("element.height", e.height)
    if e.kind == "circle":
        check_positive("element.radius", e.radius)
    if e.kind == "random_polygon":
        check_int_at_least("element.n_vertices", e.n_vertices, 3)
        check_positive("element.radius", e.radius)
    if e.role not in ("goal", "obstacle", "element"):
        raise ConfigError(f"element.role must be goal, obstacle or element (got {e.role!r})")
    if e.kind == "polygon":  # < 3 vertices, shape (K, 2), zero area, self-intersection
        build_shape(e)
    try:
        vel = np.asarray(e.velocity, dtype=float) if e.velocity is not None else None
    except (TypeError, ValueError):
        vel = None
    if vel is None or vel.shape != (2,):
        raise ConfigError(f"element.velocity must be [vx, vy] (got {e.velocity!r})")
    for i, v in enumerate(vel):
        check_finite(f"element.velocity[{i}]", v)
    check_nonneg("cost.q", cfg.cost.q)
    check_positive("cost.r", cfg.cost.r)
    if float(cfg.cost.q) == 0.0:
        warnings.warn("cost.q = 0 is the degenerate published cost: V = 0 is optimal "
                      "(MATH.md section 1)", stacklevel=2)
    check_nonneg("discount", cfg.discount)
    check_positive("u_max", cfg.u_max)
    ev = cfg.env
    check_positive("env.dt", ev.dt)
    check_int_at_least("env.max_steps", ev.max_steps, 1)
    check_positive("env.domain_radius", ev.domain_radius)
    check_positive("env.eval_radius", ev.eval_radius)
    if ev.eval_radius > ev.domain_radius:
        raise ConfigError(f"env.eval_radius must be <= env.domain_radius ({ev.domain_radius}) "
                          f"(got {ev.eval_radius})")
    check_positive("env.explore_u_max", ev.explore_u_max)
    if ev.explore not in ("disc", "u_star"):
        raise ConfigError(f"env.explore must be disc or u_star (got {ev.explore!r})")
    if not float(check_finite("env.explore_margin", ev.explore_margin)) >= 1.0:
        raise ConfigError(f"env.explore_margin must be >= 1: the disc must hold every u* (got {ev.explore_margin})")
    check_nonneg("env.near_band", ev.near_band)
    if not 0.0 <= check_finite("env.near_fraction", ev.near_fraction) <= 1.0:
        raise ConfigError(f"env.near_fraction must be in [0, 1] (got {ev.near_fraction})")
    speed = float(np.linalg.norm(vel))
    if speed >= cfg.u_max:
        warnings.warn(f"element speed {speed:g} >= u_max {cfg.u_max:g}: the agent cannot outrun "
                      "this element", stacklevel=2)
    radius, centre = u_star_disc(cfg)
    need = float(np.hypot(*centre)) + radius
    if ev.explore == "disc" and ev.explore_u_max < need:
        warnings.warn(f"env.explore_u_max = {ev.explore_u_max:g} does not cover |u*| up to {need:.3g} "
                      "(|v| + sqrt(|v|^2 + 2q/r)): V will be overestimated where |u*| is larger "
                      "(MATH.md section 2)", stacklevel=2)
    m = cfg.model
    if m.type not in ("gp", "bspline", "mlp", "ppo"):
        raise ConfigError(f"model.type must be gp, bspline, mlp or ppo (got {m.type!r})")
    if m.knot_spacing is not None:
        check_positive("model.knot_spacing", m.knot_spacing)
    check_positive("model.transitions_per_weight", m.transitions_per_weight)
    if m.degree not in (2, 3):
        raise ConfigError(f"model.degree must be 2 or 3 (got {m.degree!r})")
    check_positive("model.heading_spacing", m.heading_spacing)
    check_positive("model.speed_spacing", m.speed_spacing)
    if m.reversal:
        _check_reversal(cfg, robot)
    check_positive("env.speed_max", ev.speed_max)
    if ev.start not in ("uniform", "uncertainty"):
        raise ConfigError(f"env.start must be uniform or uncertainty (got {ev.start!r})")
    check_int_at_least("env.start_rounds", ev.start_rounds, 2)
    check_int_at_least("env.start_pool", ev.start_pool, 1)
    check_nonneg("env.start_power", ev.start_power)
    if not 0.0 <= check_finite("env.start_uniform", ev.start_uniform) <= 1.0:
        raise ConfigError(f"env.start_uniform must be in [0, 1] (got {ev.start_uniform})")
    if robot.state_dim > 2 and m.type == "gp":
        raise ConfigError(f"model.type=gp is the dense GP, 2-D only: robot={cfg.robot.name} has a "
                          f"{robot.state_dim}-D state (use model=bspline, the sparse critic)")
    if robot.state_dim > 2 and m.type == "mlp":  # model.type=ppo takes any robot's state (baselines.task)
        raise ConfigError(f"model.type={m.type} takes a 2-D state today: robot={cfg.robot.name} has a "
                          f"{robot.state_dim}-D state (use model=bspline)")
    check_nonneg("model.smoothness", m.smoothness)
    if not float(check_finite("model.refine", m.refine)) >= 1.0:
        raise ConfigError(f"model.refine must be >= 1 (1: no refinement; got {m.refine})")
    if not float(check_finite("model.speed_refine", m.speed_refine)) >= 1.0:
        raise ConfigError(f"model.speed_refine must be >= 1 (1: no refinement; got {m.speed_refine})")
    if m.speed_refine > 1.0:
        if m.type != "bspline":
            raise ConfigError(f"model.speed_refine refines a B-spline grid: model.type={m.type} has none (use 1)")
        if all(robot.periodic[2:]):  # no axis past the position, or headings only
            raise ConfigError(f"model.speed_refine refines relative-velocity axes: robot={cfg.robot.name} has none "
                              "(use 1)")
        hw = float(check_positive("model.speed_refine_halfwidth", m.speed_refine_halfwidth))
        if not hw < cfg.env.speed_max:
            raise ConfigError(f"model.speed_refine_halfwidth must lie in (0, env.speed_max = {cfg.env.speed_max}) "
                              f"(got {hw})")
    check_nonneg("model.refine_margin", m.refine_margin)
    check_positive("model.refine_width", m.refine_width)
    check_positive("model.spacing", m.spacing)
    check_positive("model.lengthscale", m.lengthscale)
    check_positive("model.jitter", m.jitter)
    check_nonneg("model.base_margin", m.base_margin)
    check_int_at_least("model.width", m.width, 1)
    check_int_at_least("model.depth", m.depth, 1)
    t = cfg.trainer
    if t.rule not in RULES:
        raise ConfigError(f"trainer.rule must be one of {', '.join(RULES)} (got {t.rule!r})")
    if t.rule == "distill" and m.type != "mlp":
        raise ConfigError(f"trainer.rule=distill fits an MLP: it needs model=mlp (got model.type={m.type!r})")
    if (t.rule in ("ppo", "sb3_ppo")) != (m.type == "ppo"):
        raise ConfigError(f"model.type = ppo goes with trainer.rule = ppo or sb3_ppo (got model.type "
                          f"{m.type!r}, trainer.rule {t.rule!r}): run hjb-train trainer=ppo "
                          "(brax PPO) or trainer=sb3_ppo, which set model.type=ppo")
    if t.rule in ("ppo", "sb3_ppo"):
        validate_ppo(t.ppo, sb3=t.rule == "sb3_ppo")
    for k in ("epochs", "n_envs", "n_steps", "chunk"):
        check_int_at_least(f"trainer.{k}", getattr(t, k), 1)
    s, d, f = t.subsolution, t.distill, t.first_order
    for k in ("qp_iters", "n_positivity", "max_contacts", "working_rounds"):
        check_int_at_least(f"trainer.subsolution.{k}", getattr(s, k), 1)
    check_int_at_least("trainer.subsolution.working_set", s.working_set, 0)
    check_int_at_least("trainer.subsolution.actor_iters", s.actor_iters, 0)
    check_nonneg("trainer.subsolution.ridge", s.ridge)
    check_positive("trainer.subsolution.qp_dual_start", s.qp_dual_start)
    po = t.posterior
    check_int_at_least("trainer.posterior.max_lag", po.max_lag, 1)
    for k in ("noise_cell", "outside_ramp"):
        check_positive(f"trainer.posterior.{k}", getattr(po, k))
    check_nonneg("trainer.posterior.noise_shrink", po.noise_shrink)
    check_int_at_least("trainer.posterior.error_starts", po.error_starts, 100)
    for k in ("error_horizon", "error_scale"):
        check_positive(f"trainer.posterior.{k}", getattr(po, k))
    if po.error_unreached not in ("skip", "bound"):
        raise ConfigError(f"trainer.posterior.error_unreached must be skip or bound (got {po.error_unreached!r})")
    if not (isinstance(po.error_dt, (int, float)) and 0 < po.error_dt <= 0.1):
        raise ConfigError(f"trainer.posterior.error_dt must be in (0, 0.1] seconds (got {po.error_dt!r})")
    if not (isinstance(po.error_spacing, (int, float)) and 0.1 <= po.error_spacing <= 2.0):
        raise ConfigError(f"trainer.posterior.error_spacing must be in [0.1, 2] metres (got {po.error_spacing!r})")
    rr = t.row_residual
    if not (isinstance(rr.spacing, (int, float)) and 0.05 <= rr.spacing <= 2.0):
        raise ConfigError(f"trainer.row_residual.spacing must be in [0.05, 2] metres (got {rr.spacing!r})")
    check_positive("trainer.row_residual.ridge", rr.ridge)
    for k in ("fit_steps", "fit_batch"):
        check_int_at_least(f"trainer.distill.{k}", getattr(d, k), 1)
    check_positive("trainer.distill.lr", d.lr)
    if d.teacher not in ("gp", "bspline"):
        raise ConfigError(f"trainer.distill.teacher must be gp or bspline (got {d.teacher!r})")
    check_nonneg("trainer.distill.w_grad", d.w_grad)
    for k in ("lr", "lr_end"):
        check_positive(f"trainer.first_order.{k}", getattr(f, k))
    for k in ("w_residual", "w_actor_residual", "w_contact", "w_subsolution", "w_positivity", "push_start",
              "push_end"):
        check_nonneg(f"trainer.first_order.{k}", getattr(f, k))
    if ev.start == "uncertainty":
        _check_guided(cfg, robot)
    if t.keep_memory or cfg.resume_from is not None:
        _check_continual(cfg)
    check_int_at_least("checkpoint_every", cfg.checkpoint_every, 0)
    if cfg.reference not in ("auto", "grid", "none"):
        raise ConfigError(f"reference must be auto, grid or none (got {cfg.reference!r})")
    return cfg


def _check_reversal(cfg: TrainConfig, robot) -> None:
    """``model.reversal=true`` needs a robot that drives either way and a rule that reads transitions."""
    why = None
    if robot.reversal is None:
        why = (f"a robot that drives either way with the same cost (Robot.reversal; the unicycle has it, "
               f"robot={cfg.robot.name} does not)")
    elif cfg.trainer.rule in ("ppo", "sb3_ppo"):
        why = f"an HJB update rule that reads transitions (got trainer.rule={cfg.trainer.rule})"
    elif cfg.env.start != "uniform":
        why = f"env.start=uniform (got {cfg.env.start}: the guided rounds read the unfolded transitions)"
    elif cfg.trainer.keep_memory or cfg.resume_from is not None:
        why = "a run without trainer.keep_memory or resume_from (the continual memory reads unfolded transitions)"
    if why is not None:
        raise ConfigError(f"model.reversal=true needs {why}")


def _check_guided(cfg: TrainConfig, robot) -> None:
    """``env.start=uncertainty`` needs what its posterior needs, and splits one epoch's budget."""
    t = cfg.trainer
    why = None
    if t.rule != "maximal_subsolution" or cfg.model.type not in ("bspline", "gp"):
        why = (f"the posterior of a maximal-subsolution fit (trainer.rule=maximal_subsolution, model=bspline or "
               f"gp; got trainer.rule={t.rule}, model.type={cfg.model.type})")
    elif robot.state_dim > 2:
        why = f"the posterior, built for 2-D states only (robot={cfg.robot.name} has {robot.state_dim})"
    elif t.epochs != 1:
        why = f"one epoch, whose budget it splits into env.start_rounds rounds (got trainer.epochs={t.epochs})"
    elif t.n_envs < cfg.env.start_rounds:
        why = f"at least env.start_rounds={cfg.env.start_rounds} episodes (got trainer.n_envs={t.n_envs})"
    elif cfg.resume:
        why = "a run without train-state checkpoints (resume=true is not available)"
    if why is not None:
        raise ConfigError(f"env.start=uncertainty needs {why}")


def _check_continual(cfg: TrainConfig) -> None:
    """``trainer.keep_memory`` and ``resume_from`` need a fit that ``hjb_jax.learn.continual`` can
    summarise: one maximal-subsolution batch fit of a fixed basis with the linear actor."""
    t = cfg.trainer
    key = "resume_from" if cfg.resume_from is not None else "trainer.keep_memory=true"
    why = None
    if t.rule != "maximal_subsolution":
        why = f"trainer.rule=maximal_subsolution (got {t.rule})"
    elif cfg.model.type not in ("bspline", "gp"):
        why = (f"model=bspline or gp, a fixed basis (got model.type={cfg.model.type}: its QP is whitened by "
               "the data's own SVD, which a memory cannot carry)")
    elif t.subsolution.actor != "linear":
        why = (f"trainer.subsolution.actor=linear (got {t.subsolution.actor!r}: the Levenberg-Marquardt actor "
               "has no finite summary)")
    elif t.epochs != 1:
        why = (f"trainer.epochs=1 (got {t.epochs}): the memory summarises one batch fit, and each epoch's "
               "fit reads only that epoch's batch")
    elif cfg.env.start != "uniform":
        why = (f"env.start=uniform (got {cfg.env.start}: the guided run's fit reads the union of its rounds; "
               "not supported)")
    elif cfg.resume_from is not None and cfg.resume:
        why = "resume=false (resume=true continues an interrupted run in out_dir; resume_from merges a new batch)"
    elif cfg.resume_from is not None and not str(cfg.resume_from).strip():
        why = "a primitive directory (got an empty string)"
    if why is not None:
        raise ConfigError(f"{key} needs {why}")


def validate_ppo(p: PPOConfig, sb3: bool = False) -> PPOConfig:
    """Ranges of ``trainer.ppo`` and brax's divisibility constraint."""
    for k in ("num_timesteps", "num_envs", "batch_size", "num_minibatches", "unroll_length",
              "num_updates_per_batch", "num_evals"):
        check_int_at_least(f"trainer.ppo.{k}", getattr(p, k), 1)
    for k in ("learning_rate", "reward_scaling"):
        check_positive(f"trainer.ppo.{k}", getattr(p, k))
    check_nonneg("trainer.ppo.entropy_cost", p.entropy_cost)
    for k in ("gae_lambda", "clipping_epsilon"):
        v = check_finite(f"trainer.ppo.{k}", getattr(p, k))
        if not 0.0 < v <= 1.0:
            raise ConfigError(f"trainer.ppo.{k} must be in (0, 1] (got {v})")
    if p.discounting is not None:
        v = check_finite("trainer.ppo.discounting", p.discounting)
        if not 0.0 < v <= 1.0:
            raise ConfigError(f"trainer.ppo.discounting must be in (0, 1] or null (got {v})")
    if p.exit_penalty is not None:
        check_nonneg("trainer.ppo.exit_penalty", p.exit_penalty)
    if p.action_bound is not None:
        check_positive("trainer.ppo.action_bound", p.action_bound)
    for k in ("policy_hidden", "value_hidden"):
        sizes = getattr(p, k)
        if not isinstance(sizes, (list, tuple)) or not sizes:
            raise ConfigError(f"trainer.ppo.{k} must be a non-empty list of layer widths (got {sizes!r})")
        for i, w in enumerate(sizes):
            check_int_at_least(f"trainer.ppo.{k}[{i}]", w, 1)
    acts = ("tanh", "relu") if sb3 else ("swish", "tanh", "relu")
    if p.activation not in acts:
        raise ConfigError(f"trainer.ppo.activation must be one of {', '.join(acts)} (got {p.activation!r})")
    if not sb3 and (p.batch_size * p.num_minibatches) % p.num_envs != 0:
        raise ConfigError(f"trainer.ppo.batch_size * trainer.ppo.num_minibatches ({p.batch_size} * "
                          f"{p.num_minibatches}) must be divisible by trainer.ppo.num_envs ({p.num_envs}) "
                          "(brax PPO)")
    return p
