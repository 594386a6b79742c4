"""Typed run configuration (plain dataclasses) and builders of library objects.

Hydra (in ``hjb_jax.cli``) uses these dataclasses as structured-config schemas,
so an unknown key or a wrong type fails at once; ``validate`` then checks the
ranges and raises ``ConfigError`` with one line naming the field and the
allowed range. Nothing here imports Hydra: config is data, objects are code.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any, Optional

import jax
import jax.numpy as jnp
import numpy as np


class ConfigError(ValueError):
    """A configuration value is out of range; the message names the field."""


@dataclass
class ElementConfig:
    """The element: its shape and its constant velocity (in its own frame)."""

    kind: str = "rectangle"  # rectangle | circle | polygon | random_polygon
    width: float = 4.0
    height: float = 2.0
    radius: float = 1.0
    vertices: Optional[list] = None
    n_vertices: int = 8
    polygon_seed: int = 0
    velocity: list = field(default_factory=lambda: [0.0, 0.0])
    role: str = "element"  # goal | obstacle | element (metadata for libraries)


@dataclass
class CostConfig:
    """Eq. (2) with R = r I, u_c = 0 and constant q_c = q."""

    q: float = 0.5
    r: float = 1.0


@dataclass
class EnvConfig:
    """Simulator and exploration settings."""

    dt: float = 0.1
    max_steps: int = 100
    domain_radius: float = 5.5  # training disc; the primitive is trusted inside it
    eval_radius: float = 5.0  # evaluation disc (inside the training disc)
    explore_u_max: float = 3.0  # exploration inputs may exceed u_max: they must cover u*
    near_fraction: float = 0.3
    near_band: float = 1.0


@dataclass
class ModelConfig:
    type: str = "gp"  # gp | mlp
    spacing: float = 0.5  # GP base-point grid spacing
    base_margin: float = 1.0  # GP base points cover domain_radius + base_margin
    lengthscale: float = 0.75
    jitter: float = 1e-2  # GP Gram-matrix jitter s2: keeps (K + s2 I)^{-1} small enough for float32
    width: int = 64  # MLP
    depth: int = 2


@dataclass
class PPOConfig:
    """brax PPO (``trainer.rule = ppo``, ``hjb_jax.baselines.ppo``) and SB3 PPO (``sb3_ppo``).

    ``discounting = None`` picks ``exp(-discount * env.dt)`` for ``discount > 0``
    and 0.99 for ``discount = 0``. ``exit_penalty = None`` picks the default of
    ``hjb_jax.baselines.task.default_exit_penalty``. ``action_bound = None``
    bounds actions by ``u_max``; a larger bound (e.g. ``env.explore_u_max``) lets
    PPO represent ``|u*| > u_max`` (behind a moving element), as the HJB learner
    does. ``num_timesteps`` rounds up to whole brax epochs. Field names follow
    brax's ``ppo.train`` arguments.
    """

    num_timesteps: int = 1_000_000
    num_envs: int = 256
    batch_size: int = 256
    num_minibatches: int = 8
    unroll_length: int = 10
    num_updates_per_batch: int = 4
    learning_rate: float = 1e-3
    entropy_cost: float = 1e-3
    discounting: Optional[float] = None
    gae_lambda: float = 0.95
    clipping_epsilon: float = 0.2
    reward_scaling: float = 1.0
    normalize_observations: bool = True
    policy_hidden: list = field(default_factory=lambda: [64, 64])
    value_hidden: list = field(default_factory=lambda: [64, 64])
    activation: str = "swish"  # swish | tanh | relu (sb3_ppo: tanh | relu)
    num_evals: int = 10
    exit_penalty: Optional[float] = None
    action_bound: Optional[float] = None


@dataclass
class TrainerConfig:
    """How the model is fitted. ``rule``: maximal_subsolution | adam | sgd | ppo | sb3_ppo."""

    name: str = "default"
    rule: str = "maximal_subsolution"
    epochs: int = 1
    n_envs: int = 800
    n_steps: int = 50
    chunk: int = 50
    # maximal_subsolution
    ridge: float = 1e-3
    qp_iters: int = 50
    actor_iters: int = 8
    n_positivity: int = 2000
    max_contacts: int = 2000
    # polish: after a first-order run, one maximal-subsolution solve in the heads
    polish: bool = False
    polish_n_envs: int = 800
    polish_n_steps: int = 50
    # distill (MLP default): maximal subsolution in the GP basis of ``model``'s GP fields, then Adam
    fit_steps: int = 3000
    fit_batch: int = 4096
    w_grad: float = 1.0
    # first-order rules
    lr: float = 1e-3
    lr_end: float = 1e-4
    w_residual: float = 1.0
    w_actor_residual: float = 0.0
    w_contact: float = 10.0
    w_subsolution: float = 0.0
    w_positivity: float = 0.0
    push_start: float = 0.0
    push_end: float = 0.0
    ppo: PPOConfig = field(default_factory=PPOConfig)


@dataclass
class TrainConfig:
    element: ElementConfig = field(default_factory=ElementConfig)
    cost: CostConfig = field(default_factory=CostConfig)
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    discount: float = 0.1
    u_max: float = 1.0
    seed: int = 0
    out_dir: str = "outputs/train"
    progress: bool = True
    figures: bool = True
    reference: str = "auto"  # auto | grid | none
    resume: bool = False  # continue from out_dir/train_state if a checkpoint is there
    checkpoint_every: int = 500  # epochs between train-state checkpoints (0: none); also at the end


def from_dict(cls, d: dict[str, Any], prefix: str = ""):
    """Build dataclass ``cls`` from a nested dict; unknown keys raise ``ConfigError``."""
    if d is None:
        return cls()
    known = {f.name: f for f in fields(cls)}
    kwargs = {}
    for k, v in d.items():
        if k not in known:
            raise ConfigError(f"unknown config key '{prefix}{k}' (allowed: {', '.join(known)})")
        sub = getattr(cls(), k)
        kwargs[k] = from_dict(type(sub), v, f"{prefix}{k}.") if is_dataclass(sub) else v
    return cls(**kwargs)


def to_dict(cfg) -> dict[str, Any]:
    return asdict(cfg)


def diff(a: Any, b: Any, ignore: frozenset[str] | set[str] = frozenset(),
         prefix: str = "") -> list[tuple[str, Any, Any]]:
    """The dotted keys where two config dicts differ, each with both values, sorted.

    ``ignore`` names dotted keys (``"trainer.chunk"``) to skip. A key missing on one
    side counts as ``None`` there.
    """
    if isinstance(a, dict) and isinstance(b, dict):
        out: list[tuple[str, Any, Any]] = []
        for k in sorted(set(a) | set(b)):
            if f"{prefix}{k}" not in ignore:
                out += diff(a.get(k), b.get(k), ignore, f"{prefix}{k}.")
        return out
    return [] if a == b else [(prefix[:-1], a, b)]


def check_finite(name, v):
    """``float(v)``, or ``ConfigError`` naming ``name`` when it is not a finite number."""
    try:
        fv = float(v)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} must be a number (got {v!r})") from None
    if not math.isfinite(fv):
        raise ConfigError(f"{name} must be finite (got {v})")
    return fv


def check_positive(name, v):
    """``ConfigError`` naming ``name`` unless ``v`` is a finite number > 0."""
    if check_finite(name, v) <= 0:
        raise ConfigError(f"{name} must be > 0 (got {v})")


def check_nonneg(name, v):
    """``ConfigError`` naming ``name`` unless ``v`` is a finite number >= 0."""
    if check_finite(name, v) < 0:
        raise ConfigError(f"{name} must be >= 0 (got {v})")


def check_int_at_least(name, v, lo):
    """``ConfigError`` naming ``name`` unless ``v`` is an integer (not a bool) >= ``lo``."""
    if not isinstance(v, (int, np.integer)) or isinstance(v, bool) or v < lo:
        raise ConfigError(f"{name} must be an integer >= {lo} (got {v!r})")


def _nonfinite_anywhere(cfg, prefix: str = "") -> None:
    """Issue 8: NaN or inf anywhere in a config is an error, even in a field the chosen
    kind does not read (e.g. ``element.width`` of a circle): it is almost surely a typo
    or a broken sweep. Walks nested dataclasses and lists of numbers."""
    for f in fields(cfg):
        v = getattr(cfg, f.name)
        name = f"{prefix}{f.name}"
        if is_dataclass(v):
            _nonfinite_anywhere(v, f"{name}.")
            continue
        if v is None or isinstance(v, str):
            continue
        try:
            a = np.asarray(v, dtype=float)
        except (TypeError, ValueError):
            continue  # strings, ragged lists: the field's own check reports them
        if not np.all(np.isfinite(a)):
            raise ConfigError(f"{name} must be finite (got {v})")


def validate(cfg: TrainConfig) -> TrainConfig:
    """Range checks with one clear line per failure; warnings for odd but legal input."""
    _nonfinite_anywhere(cfg)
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
    check_nonneg("env.near_band", ev.near_band)
    if not 0.0 <= check_finite("env.near_fraction", ev.near_fraction) <= 1.0:
        raise ConfigError(f"env.near_fraction must be in [0, 1] (got {ev.near_fraction})")
    speed = float(np.linalg.norm(vel))
    if speed >= cfg.u_max:
        warnings.warn(f"element speed {speed:g} >= u_max {cfg.u_max:g}: the agent cannot outrun "
                      "this element", stacklevel=2)
    need = speed + math.sqrt(speed**2 + 2 * float(cfg.cost.q))
    if ev.explore_u_max < need:
        warnings.warn(f"env.explore_u_max = {ev.explore_u_max:g} does not cover |u*| up to {need:.3g} "
                      "(|v| + sqrt(|v|^2 + 2q)): V will be overestimated where |u*| is larger "
                      "(MATH.md section 2)", stacklevel=2)
    m = cfg.model
    if m.type not in ("gp", "mlp", "ppo"):
        raise ConfigError(f"model.type must be gp, mlp or ppo (got {m.type!r})")
    check_positive("model.spacing", m.spacing)
    check_positive("model.lengthscale", m.lengthscale)
    check_positive("model.jitter", m.jitter)
    check_nonneg("model.base_margin", m.base_margin)
    check_int_at_least("model.width", m.width, 1)
    check_int_at_least("model.depth", m.depth, 1)
    t = cfg.trainer
    if t.rule not in ("maximal_subsolution", "distill", "adam", "sgd", "ppo", "sb3_ppo"):
        raise ConfigError(f"trainer.rule must be maximal_subsolution, distill, adam, sgd, ppo or sb3_ppo "
                          f"(got {t.rule!r})")
    if t.rule == "distill" and m.type != "mlp":
        raise ConfigError(f"trainer.rule=distill fits an MLP: it needs model=mlp (got model.type={m.type!r})")
    if (t.rule in ("ppo", "sb3_ppo")) != (m.type == "ppo"):
        raise ConfigError(f"model.type = ppo goes with trainer.rule = ppo or sb3_ppo (got model.type "
                          f"{m.type!r}, trainer.rule {t.rule!r}): run hjb-train trainer=ppo "
                          "(brax PPO) or trainer=sb3_ppo, which set model.type=ppo")
    if t.rule in ("ppo", "sb3_ppo"):
        validate_ppo(t.ppo, sb3=t.rule == "sb3_ppo")
    for k in ("epochs", "n_envs", "n_steps", "chunk", "qp_iters", "n_positivity", "max_contacts",
              "polish_n_envs", "polish_n_steps", "fit_steps", "fit_batch"):
        check_int_at_least(f"trainer.{k}", getattr(t, k), 1)
    check_int_at_least("trainer.actor_iters", t.actor_iters, 0)
    for k in ("lr", "lr_end"):
        check_positive(f"trainer.{k}", getattr(t, k))
    for k in ("ridge", "w_grad", "w_residual", "w_actor_residual", "w_contact", "w_subsolution", "w_positivity",
              "push_start", "push_end"):
        check_nonneg(f"trainer.{k}", getattr(t, k))
    check_int_at_least("checkpoint_every", cfg.checkpoint_every, 0)
    if cfg.reference not in ("auto", "grid", "none"):
        raise ConfigError(f"reference must be auto, grid or none (got {cfg.reference!r})")
    return cfg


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


# ----------------------------------------------------------------------------- builders
def build_shape(e: ElementConfig):
    from hjb_jax.element import geometry

    if e.kind == "random_polygon":
        return geometry.random_polygon(e.polygon_seed, n_vertices=e.n_vertices, radius=e.radius)
    try:
        if e.kind == "rectangle":
            return geometry.make_shape("rectangle", width=e.width, height=e.height)
        if e.kind == "circle":
            return geometry.make_shape("circle", radius=e.radius)
        return geometry.make_shape("polygon", vertices=e.vertices)
    except ValueError as err:
        raise ConfigError(str(err)) from None


def build_env(cfg: TrainConfig, shape=None, exploring: bool = True):
    from hjb_jax.element.cost import Cost
    from hjb_jax.element.dynamics import ElementDynamics
    from hjb_jax.element.env import EnvParams

    shape = build_shape(cfg.element) if shape is None else shape
    ev = cfg.env
    br = float(shape.bounding_radius())
    if br >= ev.domain_radius:
        raise ConfigError(f"env.domain_radius ({ev.domain_radius}) must exceed the element's "
                          f"bounding radius ({br:.3g})")
    return EnvParams(shape, ElementDynamics(cfg.element.velocity),
                     Cost(cfg.cost.q, cfg.cost.r * np.eye(2)), dt=ev.dt,
                     domain_radius=ev.domain_radius,
                     u_bound=ev.explore_u_max if exploring else cfg.u_max,
                     max_steps=ev.max_steps, near_fraction=ev.near_fraction, near_band=ev.near_band)


def build_model(cfg: TrainConfig, key=None):
    from hjb_jax.models.gp import GPModel, disc_base_points
    from hjb_jax.models.mlp import MLPModel

    m = cfg.model
    if m.type == "gp":
        base = disc_base_points(cfg.env.domain_radius + m.base_margin, m.spacing)
        return GPModel(base, m.lengthscale, jitter=m.jitter)
    key = jax.random.PRNGKey(cfg.seed + 7919) if key is None else key
    q = float(cfg.cost.q)
    scale = math.sqrt(2 * q) * cfg.env.domain_radius if q > 0 else 1.0
    return MLPModel(key, m.width, m.depth, input_scale=cfg.env.domain_radius, value_scale=scale)


def build_polish_rule(cfg: TrainConfig):
    """The maximal-subsolution rule (used as the default GP rule and as the polish step)."""
    from hjb_jax.learn.rules import maximal_subsolution

    t = cfg.trainer
    return maximal_subsolution(reg=t.ridge, qp_iters=t.qp_iters, actor_iters=t.actor_iters,
                               n_positivity=t.n_positivity, max_contacts=t.max_contacts)


def build_rule(cfg: TrainConfig):
    import optax

    from hjb_jax.learn.hjb import LossWeights
    from hjb_jax.learn.rules import first_order, maximal_subsolution

    t = cfg.trainer
    if t.rule == "maximal_subsolution":
        return maximal_subsolution(reg=t.ridge, qp_iters=t.qp_iters, actor_iters=t.actor_iters,
                                   n_positivity=t.n_positivity, max_contacts=t.max_contacts)
    if t.rule == "distill":
        from hjb_jax.models.gp import GPModel, disc_base_points
        from hjb_jax.learn.rules import subsolution_distill

        m = cfg.model
        aux = GPModel(disc_base_points(cfg.env.domain_radius + m.base_margin, m.spacing), m.lengthscale,
                      jitter=m.jitter)
        return subsolution_distill(aux, reg=t.ridge, qp_iters=t.qp_iters, actor_iters=t.actor_iters,
                                   n_positivity=t.n_positivity, max_contacts=t.max_contacts,
                                   fit_steps=t.fit_steps, fit_batch=t.fit_batch, lr=t.lr, w_grad=t.w_grad,
                                   seed=cfg.seed)
    sched = optax.cosine_decay_schedule(t.lr, t.epochs, alpha=t.lr_end / t.lr)
    tx = optax.adam(sched) if t.rule == "adam" else optax.sgd(sched, momentum=0.9)
    E = float(t.epochs)

    def weights(epoch):
        frac = jnp.clip(epoch / E, 0.0, 1.0)
        push = t.push_start * (t.push_end / t.push_start) ** frac if t.push_start > 0 else 0.0
        return LossWeights(residual=t.w_residual, actor_residual=t.w_actor_residual, contact=t.w_contact,
                           subsolution=t.w_subsolution,
                           positivity=t.w_positivity, push=push)

    return first_order(tx, weights)
