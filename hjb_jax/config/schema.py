"""The run configuration as typed dataclasses: what ``hjb-train`` reads, and nothing else.

Hydra (in ``hjb_jax.cli``) uses these dataclasses as structured-config schemas,
so an unknown key or a wrong type fails at once; ``hjb_jax.config.validate``
then checks the ranges and ``hjb_jax.config.build`` turns a valid config into
library objects, once. Each update rule owns its settings dataclass
(``hjb_jax.learn.rules``); ``TrainerConfig`` nests one per rule, so every
default lives in one place. Nothing here imports Hydra: config is data,
objects are code.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field, fields, is_dataclass
from typing import Any, Optional

from hjb_jax.checks import ConfigError
from hjb_jax.learn.posterior import PosteriorSettings
from hjb_jax.learn.row_residual import RowResidualSettings
from hjb_jax.learn.rules import DistillSettings, FirstOrderSettings, SubsolutionSettings

RULES = ("maximal_subsolution", "distill", "adam", "sgd", "ppo", "sb3_ppo")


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
class RobotConfig:
    """The agent (MATH.md section 8; ``hjb_jax.element.robots``): ``robot=<name>`` in ``hjb-train``."""

    name: str = "single_integrator"  # single_integrator | unicycle | double_integrator
    r_omega: float = 0.1  # unicycle: turning cost weight, C = 1/2 (v^2 + r_omega omega^2) + q (> 0)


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
    explore_u_max: float = 3.0  # explore=disc: inputs uniform in |u| <= this (may exceed u_max: must cover u*)
    # explore=u_star: inputs uniform in the disc that holds every u* of the element, centred on its
    # velocity v with radius explore_margin * sqrt(2 q / r + |v|^2) (hjb_jax.config.build.explore_disc)
    explore: str = "disc"
    explore_margin: float = 2.0  # 1.5 left the car's V = 0.3 level set 0.056 off on seed 3 (2.0: 0.024)
    near_fraction: float = 0.3
    near_band: float = 1.0
    speed_max: float = 1.5  # double integrator: relative speeds |w| <= this (starts, domain, evaluation)
    # start=uncertainty: the budget in start_rounds rounds; each later round starts 1 - start_uniform of
    # its episodes where the posterior's sigma_V is largest (hjb_jax.learn.guided; B-spline or GP, 2-D)
    start: str = "uniform"  # uniform | uncertainty
    start_rounds: int = 4
    start_pool: int = 8  # candidate starts per guided episode
    start_power: float = 2.0  # P(start) proportional to sigma_V ** start_power
    start_uniform: float = 0.25  # share of a guided round's episodes that keep the uniform draw


@dataclass
class ModelConfig:
    type: str = "gp"  # gp | bspline | mlp (ppo: the PPO baselines' export)
    spacing: float = 0.5  # GP base-point grid spacing
    # bspline: node spacing (m) of the B-spline grid in position. null (the default): from the budget,
    # the finest of 0.2 x 1.05^k with at least transitions_per_weight transitions per critic weight
    # (config.build.knot_spacing); a number: that spacing, whatever the budget.
    knot_spacing: Optional[float] = None
    transitions_per_weight: float = 45.0  # bspline, knot_spacing=null: keeps 0.2 at 400,000 (52-69 per weight)
    smoothness: float = 0.05  # bspline: weight of the mean squared second derivative of V in the critic QP
    refine: float = 2.0  # bspline: the grid is this many times finer near the element (coordinate warp; 1: off)
    refine_margin: float = 0.8  # bspline: the refined box is the element's bounding box grown by this (m)
    refine_width: float = 0.3  # bspline: width of the warp's smooth transition (m)
    degree: int = 3  # bspline: 3 (cubic, 4^d weights per point) or 2 (quadratic, 3^d: the 3-D and 4-D default)
    heading_spacing: float = 0.8  # bspline: node spacing of a periodic axis (the unicycle's heading, rad)
    speed_spacing: float = 0.5  # bspline: node spacing of a relative-velocity axis (m/s)
    # bspline, a robot with relative-velocity axes (the double integrator): those axes this many times
    # finer on |w_k| <= speed_refine_halfwidth (the same warp as model.refine; 1: off). Near the element
    # V is steepest there: at rest it grows as the square root of the distance.
    speed_refine: float = 1.0
    speed_refine_halfwidth: float = 0.6  # m/s
    # A robot that drives either way (Robot.reversal: the unicycle): learn the forward branch W from
    # folded transitions and keep V = min(W(x), W(x with the heading turned by pi)), so the ridge where
    # forward and reverse tie stays sharp (hjb_jax.models.reversal). Any model type.
    reversal: bool = False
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
    """How the model is fitted: the budget, the rule, and each rule's own settings.

    ``rule``: maximal_subsolution (``subsolution``) | distill (``subsolution`` for
    the kernel-basis solve, then ``distill``) | adam, sgd (``first_order``) |
    ppo, sb3_ppo (``ppo``). Settings of the rules not chosen are ignored. ``posterior``: the error
    bars built after a maximal-subsolution fit (``hjb_jax.learn.posterior``). ``row_residual``: the
    field of the Eq. (11) row's residual stored for ``hjb-compose row_residual=true``
    (``hjb_jax.learn.row_residual``). ``keep_memory``: also
    write the fit's :class:`hjb_jax.learn.continual.Memory` next to the primitive (``memory/`` and
    ``memory.json``; 118.6 MB at the default B-spline budget), which ``resume_from`` merges new data
    into (maximal_subsolution, model=bspline or gp, subsolution.actor=linear, one epoch, uniform starts).
    """

    name: str = "default"
    rule: str = "maximal_subsolution"
    epochs: int = 1
    n_envs: int = 800
    n_steps: int = 50
    chunk: int = 50
    subsolution: SubsolutionSettings = field(default_factory=SubsolutionSettings)
    distill: DistillSettings = field(default_factory=DistillSettings)
    first_order: FirstOrderSettings = field(default_factory=FirstOrderSettings)
    ppo: PPOConfig = field(default_factory=PPOConfig)
    posterior: PosteriorSettings = field(default_factory=PosteriorSettings)
    row_residual: RowResidualSettings = field(default_factory=RowResidualSettings)
    keep_memory: bool = False


@dataclass
class TrainConfig:
    element: ElementConfig = field(default_factory=ElementConfig)
    robot: RobotConfig = field(default_factory=RobotConfig)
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
    # continual learning: merge this run's batch into the primitive (and its memory, written with
    # trainer.keep_memory=true) in this directory; the result is the maximal subsolution on the union
    resume_from: Optional[str] = None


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


def set_path(cfg, key: str, value, sep: str = ".") -> None:
    """Set the field at dotted ``key`` (``"trainer.subsolution.ridge"``) of a config in place.

    An unknown key raises ``ConfigError`` naming it and the allowed fields there.
    """
    obj, *path, last = [cfg, *key.split(sep)]
    done = []
    for name in [*path, last]:
        if not is_dataclass(obj):
            raise ConfigError(f"unknown config key '{key}' ({'.'.join(done)} is a value, not a group)")
        allowed = [f.name for f in fields(obj)]
        if name not in allowed:
            raise ConfigError(f"unknown config key '{'.'.join([*done, name])}' (allowed: {', '.join(allowed)})")
        if name == last and len(done) == len(path):
            setattr(obj, name, value)
            return
        done.append(name)
        obj = getattr(obj, name)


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
