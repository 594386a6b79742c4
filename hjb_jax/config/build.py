"""``build(cfg)``: a valid ``TrainConfig`` turned into library objects, once.

Everything after this point takes the objects; nothing downstream re-reads the
config. The builders of the parts (``build_shape``, ``build_env``,
``build_model``, ``build_rule``) are public for callers that need one part.
"""

from __future__ import annotations

import math
from dataclasses import astuple
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.checks import ConfigError
from hjb_jax.config.schema import ElementConfig, TrainConfig
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics
from hjb_jax.element.env import EnvParams
from hjb_jax.element.robots import RelativeDynamics, Robot, SingleIntegrator, robot_from_name
from hjb_jax.learn.rules import Task, UpdateRule, first_order, maximal_subsolution, subsolution_distill
from hjb_jax.models.base import ValueModel
from hjb_jax.models.bspline import BSplineModel, Warp, grid_for, grid_on_axes
from hjb_jax.models.gp import GPModel, disc_base_points
from hjb_jax.models.mlp import MLPModel
from hjb_jax.reference.choice import Reference, choose_reference


class Built(NamedTuple):
    """The objects of one run.

    Attributes:
        shape: the element set ``S``.
        env: the exploration task (``u_bound = env.explore_u_max``).
        task: what the update rule sees: cost and discount.
        model: the untrained model (``None`` for the PPO baselines, which build their own).
        rule: the update rule (``None`` for the PPO baselines).
        reference: the reference the primitive is measured against, or ``None``.
        u_max: the deployment input bound.
        role: ``goal`` | ``obstacle`` | ``element`` (library metadata).
        eval_radius: radius of the evaluation disc.
        reversal: ``(angle, speed)`` when ``model.reversal`` is on (the rule reads folded transitions
            and the trained model becomes a ``ReversalModel``), else None.
    """

    shape: geometry.Shape
    env: EnvParams
    task: Task
    model: ValueModel | None
    rule: UpdateRule | None
    reference: Reference | None
    u_max: float
    role: str
    eval_radius: float
    reversal: tuple[int, int] | None = None


def build(cfg: TrainConfig) -> Built:
    """The objects of a validated config (``hjb_jax.config.validate``)."""
    shape = build_shape(cfg.element)
    env = build_env(cfg, shape)
    task = Task(env.cost, jnp.float32(cfg.discount))
    baseline = cfg.trainer.rule in ("ppo", "sb3_ppo")
    ref = None if cfg.reference == "none" else choose_reference(shape, cfg.element.velocity, env.cost,
                                                                  cfg.discount, cfg.reference, robot=env.robot,
                                                                  speed_max=cfg.env.speed_max)
    return Built(shape=shape, env=env, task=task, model=None if baseline else build_model(cfg),
                 rule=None if baseline else build_rule(cfg), reference=ref, u_max=float(cfg.u_max),
                 role=cfg.element.role, eval_radius=float(cfg.env.eval_radius), reversal=_reversal(cfg))


def build_shape(e: ElementConfig) -> geometry.Shape:
    """The element's shape; a bad polygon raises ``ConfigError`` naming ``element.*``."""
    try:
        if e.kind == "random_polygon":
            return geometry.random_polygon(e.polygon_seed, n_vertices=e.n_vertices, radius=e.radius,
                                           prefix="element.")
        if e.kind == "rectangle":
            return geometry.make_shape("rectangle", width=e.width, height=e.height, prefix="element.")
        if e.kind == "circle":
            return geometry.make_shape("circle", radius=e.radius, prefix="element.")
        return geometry.make_shape("polygon", vertices=e.vertices, prefix="element.")
    except ValueError as err:
        raise ConfigError(str(err)) from None


def build_robot(cfg: TrainConfig) -> Robot:
    """The robot of ``cfg.robot`` (``ConfigError`` naming ``robot`` or ``robot.r_omega``)."""
    return robot_from_name(cfg.robot.name, r_omega=cfg.robot.r_omega)


def build_env(cfg: TrainConfig, shape=None, exploring: bool = True) -> EnvParams:
    """The element task; ``exploring=False`` bounds inputs by ``u_max`` instead of ``env.explore_u_max``.

    The single integrator keeps ``ElementDynamics`` (every figure of the 2-D primitives is
    unchanged); any other robot is bound to the element's velocity by ``RelativeDynamics``, and
    its cost weight is ``cost.r`` times the robot's ``R``."""
    shape = build_shape(cfg.element) if shape is None else shape
    ev = cfg.env
    br = float(shape.bounding_radius())
    if br >= ev.domain_radius:
        raise ConfigError(f"env.domain_radius ({ev.domain_radius}) must exceed the element's "
                          f"bounding radius ({br:.3g})")
    bound, center = explore_disc(cfg) if exploring else (cfg.u_max, (0.0, 0.0))
    robot = build_robot(cfg)
    if isinstance(robot, SingleIntegrator):
        dyn, R = ElementDynamics(cfg.element.velocity), np.eye(2)
    else:
        dyn, R = RelativeDynamics(robot, cfg.element.velocity), np.asarray(robot.R)
    return EnvParams(shape, dyn, Cost(cfg.cost.q, cfg.cost.r * R), dt=ev.dt,
                     domain_radius=ev.domain_radius, u_bound=bound, u_center=center,
                     max_steps=ev.max_steps, near_fraction=ev.near_fraction, near_band=ev.near_band,
                     speed_max=ev.speed_max)


def u_star_disc(cfg: TrainConfig) -> tuple[float, tuple[float, float]]:
    """``(radius, centre)`` of the disc that holds every optimal input of the element's task:
    ``|u* - v| <= sqrt(2 q / r + |v|^2)`` around the element's velocity ``v`` (Eq. (8)/(9),
    MATH.md section 4; tested against both, tight to 10%).

    ``v`` is the element's velocity as it shifts ``u*``: 0 for a robot whose input does not set its
    velocity (``Robot.velocity_input`` False, the double integrator's acceleration), since a constant
    element velocity then leaves the relative dynamics, and so ``u*``, unchanged."""
    v = np.asarray(cfg.element.velocity, np.float64)
    if not build_robot(cfg).velocity_input:
        v = np.zeros(2)
    return math.sqrt(2 * cfg.cost.q / cfg.cost.r + float(v @ v)), (float(v[0]), float(v[1]))


def explore_disc(cfg: TrainConfig) -> tuple[float, tuple[float, float]]:
    """``(radius, centre)`` of the exploration input disc.

    ``env.explore=disc``: ``|u| <= env.explore_u_max``. ``env.explore=u_star``: the
    :func:`u_star_disc` grown by ``env.explore_margin``, so that it covers every ``u*`` and wastes
    fewer samples than a wide disc at the origin. Why it matters: the subsolution rows bound the
    Hamiltonian only at the sampled inputs, so ``V`` comes out high by about half the squared
    distance from ``u*`` to its nearest sample; on the static rectangle the disc of radius 1.5
    instead of 3 took V rel. RMSE from 0.022 to 0.003 (same 400,000 transitions). The double
    integrator's car at 0.8, whose disc had grown with the car's speed until 2026-12-25 (4.3 times
    the area), gave 0.169 against 0.086 with the static one (600,000 transitions)."""
    ev = cfg.env
    if ev.explore == "disc":
        return float(ev.explore_u_max), (0.0, 0.0)
    radius, center = u_star_disc(cfg)
    if cfg.robot.name != "single_integrator":
        # In the robot's own (scaled) inputs the element's velocity is no centre: a unicycle
        # cancels it with (v, omega) at any heading. The R-ball at 0 grown by |v| holds the same u*.
        return ev.explore_margin * (radius + math.hypot(*center)), (0.0, 0.0)
    return ev.explore_margin * radius, center


def _gp(cfg: TrainConfig) -> GPModel:
    m = cfg.model
    return GPModel(disc_base_points(cfg.env.domain_radius + m.base_margin, m.spacing), m.lengthscale,
                   jitter=m.jitter)


def _state_axes(cfg: TrainConfig, robot: Robot, position_spacing: float) -> tuple[list, list]:
    """``(bounds, spacings)`` of a B-spline on the robot's state: the training box in position at
    ``position_spacing``, then a heading (periodic, ``model.heading_spacing``) or a relative
    velocity (``env.speed_max``, ``model.speed_spacing``) per further axis."""
    r, m = float(cfg.env.domain_radius), cfg.model
    bounds, spacings = [(-r, r), (-r, r)], [position_spacing] * 2
    for per in robot.periodic[2:]:
        bounds.append((-math.pi, math.pi) if per else (-cfg.env.speed_max, cfg.env.speed_max))
        spacings.append(m.heading_spacing if per else m.speed_spacing)
    return bounds, spacings


_FAR = 1e4  # an axis whose refined interval lies this far out is not warped (psi is the identity on the grid)


def _warp(cfg: TrainConfig, robot: Robot) -> Warp | None:
    """The warp of ``model.refine`` and ``model.speed_refine`` (None when both are 1: off).

    Position: the box around the element (its boundary's extent, grown by ``model.refine_margin``)
    refined ``model.refine`` times. A relative-velocity axis (a non-periodic axis past the position):
    ``|w_k| <= model.speed_refine_halfwidth`` refined ``model.speed_refine`` times. Every other axis
    (a heading) is left as it is."""
    m, d = cfg.model, int(robot.state_dim)
    speed = m.speed_refine > 1.0 and d > 2
    if m.refine <= 1.0 and not speed:
        return None
    if m.refine > 1.0:
        # the outline's vertices in numpy (sampling boundary_points eagerly cost 2 s of small compiles)
        pts = build_shape(cfg.element).outline()
        lo, hi = pts.min(0) - m.refine_margin, pts.max(0) + m.refine_margin
    else:
        lo, hi = np.full(2, _FAR), np.full(2, _FAR + 1)
    ratio = [max(m.refine, 1.0)] * 2
    if d > 2:
        periodic = robot.periodic[2:]
        hw = float(m.speed_refine_halfwidth)
        lo = np.r_[lo, [(_FAR if p or not speed else -hw) for p in periodic]]
        hi = np.r_[hi, [(_FAR + 1 if p or not speed else hw) for p in periodic]]
        ratio += [1.0 if p or not speed else float(m.speed_refine) for p in periodic]
    # one ratio when every axis shares it (the form of the primitives written before speed_refine)
    return Warp(lo, hi, m.refine_width, ratio[0] if len(set(ratio)) == 1 else tuple(ratio))


def fit_transitions(cfg: TrainConfig) -> int:
    """The transitions a fit reads: for ``trainer.rule`` maximal_subsolution or distill one epoch's
    batch (``trainer.n_envs x trainer.n_steps``: each epoch's fit reads only its own batch); for a
    first-order rule every epoch's batch."""
    t = cfg.trainer
    one_shot = t.rule in ("maximal_subsolution", "distill")
    return int(t.n_envs) * int(t.n_steps) * (1 if one_shot else int(t.epochs))


# The budget rule of knot_spacing: its finest spacing (the default grid), its step and its cap (a
# fraction of the domain radius).
FINEST_KNOT_SPACING, _SPACING_STEP, _SPACING_CAP = 0.2, 1.05, 0.5


def _grid_size(cfg: TrainConfig, robot: Robot, warp: Warp | None, spacing: float) -> int:
    """Critic weights of the B-spline that :func:`_bspline` builds at position spacing ``spacing``,
    from the grid's node counts alone (building the model costs ~70 ms per new shape; this ~0.04 ms).
    Mirrors ``_bspline``'s two layouts; ``tests/test_knot_budget.py`` checks both against built models."""
    m = cfg.model
    d = int(robot.state_dim)
    if d == 2 and m.degree == 3:
        return int(np.prod(grid_for(cfg.env.domain_radius, spacing, 2, warp)[1]))
    bounds, spacings = _state_axes(cfg, robot, spacing)
    return int(np.prod(grid_on_axes(bounds, spacings, robot.periodic, warp, m.degree)[2]))


def knot_spacing(cfg: TrainConfig) -> float:
    """The B-spline critic's position knot spacing (m) for this run.

    ``model.knot_spacing`` when it is set. When it is null (the default) the spacing follows the
    budget: the finest of ``0.2 x 1.05^k`` (rounded to 1e-3, capped at half the domain radius) whose
    grid has at least ``model.transitions_per_weight`` transitions per critic weight, counted over
    what one fit reads (:func:`fit_transitions`). With fewer the maximal subsolution lifts V between
    the data: on the static rectangle at 20,000 transitions (seeds 0-2) spacing 0.2 gave V rel. RMSE
    0.23-0.32 and spacing 0.8 gave 0.037-0.047, in a third of the time (2026-12-24,
    docs/learner.md). At the default 400,000 transitions every shipped element keeps 0.2 (52-69 per
    weight). The heading and speed axes keep their own spacings."""
    m = cfg.model
    if m.knot_spacing is not None:
        return float(m.knot_spacing)
    k = float(m.transitions_per_weight)
    robot = build_robot(cfg)
    warp = _warp(cfg, robot)
    n, cap = fit_transitions(cfg), _SPACING_CAP * float(cfg.env.domain_radius)
    s, step = FINEST_KNOT_SPACING, 0
    while (short := n < k * _grid_size(cfg, robot, warp, s)) and s < cap:
        step += 1
        s = min(round(FINEST_KNOT_SPACING * _SPACING_STEP ** step, 3), cap)
    if short:
        import warnings

        warnings.warn(f"{n:,} transitions: even at knot spacing {s:g} (half the domain radius) the B-spline "
                      f"has fewer than model.transitions_per_weight={k:g} per weight; V will be lifted "
                      "between the data (more transitions, or a smaller env.domain_radius)", stacklevel=2)
    return s


def _bspline(cfg: TrainConfig) -> BSplineModel:
    """The untrained B-spline of ``cfg.model``'s B-spline fields, on the robot's state axes, at the
    position spacing of :func:`knot_spacing`."""
    m = cfg.model
    robot = build_robot(cfg)
    d = int(robot.state_dim)
    warp = _warp(cfg, robot)
    h = knot_spacing(cfg)
    if d == 2 and m.degree == 3:
        return BSplineModel.on_disc(cfg.env.domain_radius, h, smoothness=m.smoothness, warp=warp)
    bounds, spacings = _state_axes(cfg, robot, h)
    return BSplineModel.on_axes(bounds, spacings, robot.periodic, smoothness=m.smoothness, warp=warp,
                                degree=m.degree)


def build_residual_basis(cfg: TrainConfig) -> BSplineModel:
    """The untrained cubic B-spline (one head) of the stored row residual
    (``trainer.row_residual``, :func:`hjb_jax.learn.row_residual.fit_row_residual`): the disc of
    the training domain at ``trainer.row_residual.spacing`` for a 2-D state; past 2-D, at the
    coarser of that and the critic's :func:`knot_spacing` in position, and the critic's own heading and
    speed axes (``model.heading_spacing``, ``model.speed_spacing``; a heading is periodic). It
    shares the critic's refinement near the element (``model.refine``, for any model type): the
    residual's negative dip lies within a few tenths of a metre of the element's corners, and at a
    uniform 0.3 m the fit flattened it
    (dense crossing, deadlock=tangent, car seed 0: a 0.6 mm graze in 600 episodes and minimum
    clearances of 0.4 mm; refined, none and 38 mm or more, 2026-12-24)."""
    rr = cfg.trainer.row_residual
    robot = build_robot(cfg)
    d = int(robot.state_dim)
    warp = _warp(cfg, robot)
    if d == 2:
        return BSplineModel.on_disc(float(cfg.env.domain_radius), rr.spacing, m=1, warp=warp)
    # past 2-D never finer than the critic itself (its grid is what the robot's data cover)
    bounds, spacings = _state_axes(cfg, robot, max(rr.spacing, knot_spacing(cfg)))
    return BSplineModel.on_axes(bounds, spacings, robot.periodic, m=1, warp=warp)


def build_model(cfg: TrainConfig, key=None) -> ValueModel:
    """The untrained GP, B-spline or MLP of ``cfg.model``."""
    if cfg.model.type == "gp":
        return _gp(cfg)
    if cfg.model.type == "bspline":
        return _bspline(cfg)
    key = jax.random.PRNGKey(cfg.seed + 7919) if key is None else key
    q = float(cfg.cost.q)
    scale = math.sqrt(2 * q) * cfg.env.domain_radius if q > 0 else 1.0
    return MLPModel(key, cfg.model.width, cfg.model.depth, input_scale=cfg.env.domain_radius, value_scale=scale)


_RULES: dict = {}


def build_rule(cfg: TrainConfig) -> UpdateRule:
    """The update rule of ``cfg.trainer.rule`` with its own settings (not the PPO baselines).

    Equal settings give the same rule object, so that the compiled training program
    (``hjb_jax.learn.train.compiled_program``) is reused across runs in one process
    (a sweep, a batch, a test session).
    """
    t = cfg.trainer
    m = cfg.model
    # Only the distillation rule holds the seed (its MLP fit's batches) and a basis (its teacher): the
    # others are the same rule for every seed, so a seed sweep in one process compiles its training
    # program once.
    key = (t.rule, astuple(t.subsolution), astuple(t.distill), astuple(t.first_order), t.epochs, _reversal(cfg),
           (cfg.seed, repr(m), repr(cfg.element), repr(cfg.robot), cfg.env.domain_radius, cfg.env.speed_max)
           if t.rule == "distill" else None)
    if key not in _RULES:
        if len(_RULES) >= 16:
            _RULES.pop(next(iter(_RULES)))
        _RULES[key] = _new_rule(cfg)
    return _RULES[key]


def _reversal(cfg: TrainConfig) -> tuple[int, int] | None:
    """``(angle, speed)`` of the robot's reversal when ``model.reversal`` is on, else None."""
    return build_robot(cfg).reversal if cfg.model.reversal else None


def _new_rule(cfg: TrainConfig) -> UpdateRule:
    rule = _plain_rule(cfg)
    rev = _reversal(cfg)
    if rev is None:
        return rule
    from functools import partial

    from hjb_jax.learn.rules import folded
    from hjb_jax.models.reversal import fold_transitions

    return folded(rule, partial(fold_transitions, angle=rev[0], speed=rev[1]))


def _plain_rule(cfg: TrainConfig) -> UpdateRule:
    t = cfg.trainer
    if t.rule == "maximal_subsolution":
        return maximal_subsolution(t.subsolution)
    if t.rule == "distill":  # the teacher basis: cfg.model's GP or B-spline fields
        basis = _bspline(cfg) if t.distill.teacher == "bspline" else _gp(cfg)
        return subsolution_distill(basis, t.subsolution, t.distill, seed=cfg.seed)
    if t.rule in ("adam", "sgd"):
        return first_order(t.first_order, t.epochs, optimizer=t.rule)
    raise ConfigError(f"trainer.rule={t.rule} has no update rule here (the PPO baselines train in "
                      "hjb_jax.baselines)")
