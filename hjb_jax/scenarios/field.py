"""Scenes beyond the street (issue 17): a crowd, a field of clutter and a doorway.

Each scene is a settings dataclass (a Hydra ``scenario=`` option, validated with one clear error
per bad field) and the same world pytree, :class:`Field`: element *classes* (one shape each,
served by one primitive or one speed family), the goal square, the agent's start, and a
*layout* that draws every element's initial position, heading and constant world velocity per
seed (:func:`initial_world`, jittable: the rollout vmaps it over seeds). Elements then move in
straight lines; a static element has velocity 0. The agent is a disc of radius
``agent_radius``; it collides when ``sdf_j <= agent_radius`` for some element.

- :class:`Crowd` (the circle crossing of crowd navigation): ``n_people`` discs start on a circle
  of radius ``arena_radius``, at angles at least ``spawn_gap`` metres from the agent's start
  ``(0, -R)`` and from the goal at ``(0, R)``, and walk across it toward the opposite point
  (a heading perturbed by ``U(-direction_noise, direction_noise)``) at speeds drawn from
  ``U(speed_range)``. The agent must reach the goal square on the far side. People do not
  react (nor avoid each other).
- :class:`Clutter`: ``n_obstacles`` static obstacles of the shapes in ``obstacle_shapes``
  (element ``j`` has shape ``j mod len(obstacle_shapes)``), one per cell of a ``grid`` over
  ``region`` (cells drawn per seed without replacement), jittered inside their cell and turned
  to a random heading. The jitter is the largest that keeps ``passage`` metres between any two
  obstacles (so a path of that width always exists between cells) and keeps every obstacle
  inside ``region``; a layout that cannot keep it is refused.
- :class:`Doorway`: two walls of ``wall_size`` on the line ``y = wall_y`` leave a door of
  ``door_width``; one person walks toward ``-y`` through it (start ``x`` in
  ``U(-person_offset, person_offset)``, ``y`` in ``U(person_start)``, speed in ``U(speed_range)``)
  while the agent crosses the other way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, PRNGKeyArray

from hjb_jax.checks import ConfigError, check_finite, check_nonneg, check_optional_finite, check_pair, check_positive
from hjb_jax.compose.frames import to_element_frame
from hjb_jax.compose.spec import ElementSpec
from hjb_jax.element.geometry import Circle, Rectangle, make_shape
from hjb_jax.element.robots import Robot, SingleIntegrator
from hjb_jax.scenarios.street import start_state

__all__ = ["FIELD_KINDS", "Clutter", "Crowd", "Doorway", "Field", "World", "element_specs", "field_clearance",
           "field_scene",
           "initial_world", "validate_field"]

FIELD_KINDS = ("crowd", "clutter", "doorway")


def _default_shapes():
    return [{"kind": "rectangle", "width": 0.8, "height": 0.4},
            {"kind": "circle", "radius": 0.3},
            {"kind": "polygon", "vertices": [[-0.45, -0.3], [0.45, -0.3], [0.2, 0.35], [-0.3, 0.35]]}]


@dataclass
class Crowd:
    """Circle crossing through a crowd (lengths in metres, times in seconds).

    Attributes:
        n_people: people (discs) in the crowd.
        person_radius: their radius.
        speed_range: [lo, hi]: each person's speed is drawn from U(lo, hi) per seed.
        arena_radius: R; people start on this circle, the agent at (0, -R), the goal at (0, R).
        direction_noise: a person heads to the opposite point of the circle, turned by U(-a, a) rad.
        spawn_gap: least distance from a person's start to the agent's start and to the goal centre.
        goal_size, start_heading, dt, horizon, u_max, agent_radius: as in the street crossing.
    """

    kind: str = "crowd"
    n_people: int = 5
    person_radius: float = 0.3
    speed_range: list = field(default_factory=lambda: [0.4, 0.9])
    arena_radius: float = 4.5
    direction_noise: float = 0.3
    spawn_gap: float = 2.0
    goal_size: list = field(default_factory=lambda: [2.0, 2.0])
    start_heading: float | None = None
    dt: float = 0.1
    horizon: int = 400
    u_max: float = 1.0
    agent_radius: float = 0.1

    @property
    def start(self):
        return [0.0, -float(self.arena_radius)]

    @property
    def goal(self):
        return [0.0, float(self.arena_radius)]


@dataclass
class Clutter:
    """A field of static obstacles between the start and the goal.

    Attributes:
        obstacle_shapes: shapes as ``hjb-train element=`` dicts (``kind: rectangle|circle|polygon``
            and its sizes), in each obstacle's own frame; obstacle ``j`` has shape ``j mod K``.
        n_obstacles: obstacles placed per seed.
        region: [x0, y0, x1, y1], the box the obstacles' cells tile.
        grid: [columns, rows] of cells (at least ``n_obstacles`` cells).
        passage: the least gap between two obstacles, in metres.
        start, goal, goal_size, start_heading, dt, horizon, u_max, agent_radius: as in the street.
    """

    kind: str = "clutter"
    obstacle_shapes: list = field(default_factory=_default_shapes)
    n_obstacles: int = 15
    region: list = field(default_factory=lambda: [-6.0, 1.5, 6.0, 8.5])
    grid: list = field(default_factory=lambda: [6, 3])
    passage: float = 0.8
    start: list = field(default_factory=lambda: [0.0, 0.0])
    goal: list = field(default_factory=lambda: [0.0, 10.0])
    goal_size: list = field(default_factory=lambda: [2.0, 2.0])
    start_heading: float | None = None
    dt: float = 0.1
    horizon: int = 400
    u_max: float = 1.0
    agent_radius: float = 0.1


@dataclass
class Doorway:
    """Two walls with a door, and a person coming the other way through it.

    Attributes:
        wall_size: [width, height] of each wall (its long side along x).
        wall_y: the walls' centre line.
        door_width: the gap between the two walls.
        person_radius: the oncoming person's radius.
        speed_range: [lo, hi] of the person's speed (drawn per seed).
        person_start: [lo, hi] of the person's start y (above the walls; it walks toward -y).
        person_offset: its start x is drawn from U(-person_offset, person_offset).
        start, goal, goal_size, start_heading, dt, horizon, u_max, agent_radius: as in the street.
    """

    kind: str = "doorway"
    wall_size: list = field(default_factory=lambda: [4.0, 0.4])
    wall_y: float = 5.0
    door_width: float = 1.6
    person_radius: float = 0.3
    speed_range: list = field(default_factory=lambda: [0.5, 0.7])
    person_start: list = field(default_factory=lambda: [7.0, 8.5])
    person_offset: float = 0.3
    start: list = field(default_factory=lambda: [0.0, 0.0])
    goal: list = field(default_factory=lambda: [0.0, 10.0])
    goal_size: list = field(default_factory=lambda: [2.0, 2.0])
    start_heading: float | None = None
    dt: float = 0.1
    horizon: int = 400
    u_max: float = 1.0
    agent_radius: float = 0.1


# ----------------------------------------------------------------------------- validation
def _int_at_least(name, v, lo):
    if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < lo:
        raise ConfigError(f"{name} must be an integer >= {lo} (got {v!r})")
    return int(v)


def _range(name, v):
    lo, hi = check_pair(name, v)
    if not (0.0 < lo <= hi):
        raise ConfigError(f"{name} must be [lo, hi] with 0 < lo <= hi (got {list(v)})")
    return lo, hi


def _common(cfg, prefix):
    gw, gh = check_pair(f"{prefix}goal_size", cfg.goal_size)
    check_positive(f"{prefix}goal_size[0]", gw)
    check_positive(f"{prefix}goal_size[1]", gh)
    check_optional_finite(f"{prefix}start_heading", cfg.start_heading)
    check_positive(f"{prefix}dt", cfg.dt)
    _int_at_least(f"{prefix}horizon", cfg.horizon, 1)
    check_positive(f"{prefix}u_max", cfg.u_max)
    r = check_nonneg(f"{prefix}agent_radius", cfg.agent_radius)
    sx, sy = check_pair(f"{prefix}start", cfg.start)
    gx, gy = check_pair(f"{prefix}goal", cfg.goal)
    if abs(sx - gx) <= 0.5 * gw + r and abs(sy - gy) <= 0.5 * gh + r:
        raise ConfigError(f"{prefix}start ({sx:g}, {sy:g}) lies in the goal square: nothing to cross")
    return r


def _shape(name, d):
    if not isinstance(d, dict) and not hasattr(d, "items"):
        raise ConfigError(f"{name} must be a shape dict such as {{kind: circle, radius: 0.3}} (got {d!r})")
    d = dict(d)
    kind = d.pop("kind", None)
    allowed = {"rectangle": ("width", "height"), "circle": ("radius",), "polygon": ("vertices",)}
    if kind not in allowed:
        raise ConfigError(f"{name}.kind must be rectangle, circle or polygon (got {kind!r})")
    extra = set(d) - set(allowed[kind])
    if extra:
        raise ConfigError(f"{name}: unknown key(s) {sorted(extra)} for a {kind} (allowed: {', '.join(allowed[kind])})")
    try:
        return make_shape(kind, prefix=f"{name}.", **{k: d[k] for k in allowed[kind] if k in d})
    except (ValueError, TypeError, KeyError) as e:
        raise ConfigError(f"{name}: {e}") from None


def _reach(shape) -> float:
    """Largest distance from the shape's frame origin to its boundary (its turning radius)."""
    return float(np.max(np.linalg.norm(np.asarray(shape.outline(), float), axis=1)))


def _dist_box(p, box, half=(0.0, 0.0)):
    """Distance from point ``p`` (or a box of half sizes ``half`` around it) to ``box`` [x0, y0, x1, y1]."""
    dx = max(box[0] - p[0], 0.0, p[0] - box[2]) - half[0]
    dy = max(box[1] - p[1], 0.0, p[1] - box[3]) - half[1]
    return math.hypot(max(dx, 0.0), max(dy, 0.0)) if (dx > 0 or dy > 0) else min(dx, dy)


def validate_field(cfg, prefix: str = "scenario."):
    """Range checks of a :class:`Crowd`, :class:`Clutter` or :class:`Doorway`; one ``ConfigError``
    line naming the field. Returns ``cfg``."""
    if isinstance(cfg, Crowd):
        _validate_crowd(cfg, prefix)
    elif isinstance(cfg, Clutter):
        _validate_clutter(cfg, prefix)
    elif isinstance(cfg, Doorway):
        _validate_doorway(cfg, prefix)
    else:
        raise ConfigError(f"{prefix}kind must be one of {', '.join(FIELD_KINDS)} (got {type(cfg).__name__})")
    return cfg


def _validate_crowd(cfg: Crowd, p: str):
    _int_at_least(f"{p}n_people", cfg.n_people, 1)
    rp = check_positive(f"{p}person_radius", cfg.person_radius)
    lo, hi = _range(f"{p}speed_range", cfg.speed_range)
    R = check_positive(f"{p}arena_radius", cfg.arena_radius)
    check_nonneg(f"{p}direction_noise", cfg.direction_noise)
    if float(cfg.direction_noise) >= 0.5 * math.pi:
        raise ConfigError(f"{p}direction_noise must be < pi/2 so that people cross the arena "
                          f"(got {cfg.direction_noise})")
    gap = check_positive(f"{p}spawn_gap", cfg.spawn_gap)
    r = _common(cfg, p)
    gw, gh = (float(v) for v in cfg.goal_size)
    need = rp + r + 0.5 * math.hypot(gw, gh)
    if gap <= need:
        raise ConfigError(f"{p}spawn_gap ({gap:g} m) must exceed person_radius + agent_radius + half the goal "
                          f"square's diagonal ({need:.3g} m): a person would start on the agent or in the goal")
    if gap >= math.sqrt(2.0) * R:
        raise ConfigError(f"{p}spawn_gap ({gap:g} m) must be < sqrt(2) arena_radius ({math.sqrt(2) * R:.3g} m): "
                          "no spawn point would be left on the circle")
    if cfg.dt * (cfg.u_max + hi) > rp:
        raise ConfigError(f"{p}dt ({cfg.dt:g}) is too coarse: the agent and a person could pass through each "
                          "other within one step")


def _validate_clutter(cfg: Clutter, p: str):
    shapes = cfg.obstacle_shapes
    if not isinstance(shapes, (list, tuple)) or len(shapes) == 0:
        raise ConfigError(f"{p}obstacle_shapes must list at least one shape (got {shapes!r})")
    built = [_shape(f"{p}obstacle_shapes[{i}]", d) for i, d in enumerate(shapes)]
    n = _int_at_least(f"{p}n_obstacles", cfg.n_obstacles, 1)
    if not isinstance(cfg.region, (list, tuple)) or len(cfg.region) != 4:
        raise ConfigError(f"{p}region must be [x0, y0, x1, y1] (got {cfg.region!r})")
    x0, y0, x1, y1 = (float(v) for v in cfg.region)
    if not all(math.isfinite(v) for v in (x0, y0, x1, y1)) or x1 <= x0 or y1 <= y0:
        raise ConfigError(f"{p}region must be [x0, y0, x1, y1] with x0 < x1 and y0 < y1 (got {list(cfg.region)})")
    if not isinstance(cfg.grid, (list, tuple)) or len(cfg.grid) != 2:
        raise ConfigError(f"{p}grid must be [columns, rows] (got {cfg.grid!r})")
    cols = _int_at_least(f"{p}grid[0]", cfg.grid[0], 1)
    rows = _int_at_least(f"{p}grid[1]", cfg.grid[1], 1)
    if cols * rows < n:
        raise ConfigError(f"{p}grid {cols}x{rows} has {cols * rows} cells, fewer than n_obstacles ({n})")
    gap = check_nonneg(f"{p}passage", cfg.passage)
    r = _common(cfg, p)
    reach = max(_reach(s) for s in built)
    cw, ch = (x1 - x0) / cols, (y1 - y0) / rows
    if min(cw, ch) < 2 * reach + gap:
        raise ConfigError(f"{p}grid: cells of {cw:.3g} x {ch:.3g} m cannot hold obstacles of reach {reach:.3g} m "
                          f"with passage {gap:g} m between them (need {2 * reach + gap:.3g} m): use fewer "
                          "cells, a larger region, smaller shapes or a smaller passage")
    # every obstacle stays inside its cell (jitter = half the cell - reach - passage/2), so inside region
    box = [x0, y0, x1, y1]
    if _dist_box([float(v) for v in cfg.start], box) <= r:
        raise ConfigError(f"{p}start {list(cfg.start)} lies within agent_radius of the obstacles' region "
                          f"{list(cfg.region)}: an obstacle could be placed on the agent")
    half = [0.5 * float(v) for v in cfg.goal_size]
    if _dist_box([float(v) for v in cfg.goal], box, half) <= 0.0:
        raise ConfigError(f"{p}goal square overlaps the obstacles' region {list(cfg.region)}: an obstacle could "
                          "cover the goal")
    if cfg.dt * cfg.u_max > 0.5 * min(min(_min_size(s) for s in built), 1.0):
        raise ConfigError(f"{p}dt ({cfg.dt:g}) is too coarse for the smallest obstacle")


def _min_size(shape) -> float:
    o = np.asarray(shape.outline(), float)
    return float(min(np.ptp(o[:, 0]), np.ptp(o[:, 1])))


def _validate_doorway(cfg: Doorway, p: str):
    w, h = check_pair(f"{p}wall_size", cfg.wall_size)
    check_positive(f"{p}wall_size[0]", w)
    check_positive(f"{p}wall_size[1]", h)
    wy = check_finite(f"{p}wall_y", cfg.wall_y)
    door = check_positive(f"{p}door_width", cfg.door_width)
    rp = check_positive(f"{p}person_radius", cfg.person_radius)
    lo, hi = _range(f"{p}speed_range", cfg.speed_range)
    y0, y1 = check_pair(f"{p}person_start", cfg.person_start)
    off = check_nonneg(f"{p}person_offset", cfg.person_offset)
    r = _common(cfg, p)
    if door <= 2 * rp:
        raise ConfigError(f"{p}door_width ({door:g}) must exceed the person's diameter ({2 * rp:g})")
    if off > 0.5 * door - rp:
        raise ConfigError(f"{p}person_offset ({off:g}) must be <= door_width/2 - person_radius "
                          f"({0.5 * door - rp:g}): the person walks through the door")
    if not (y0 <= y1 and y0 - rp > wy + 0.5 * h):
        raise ConfigError(f"{p}person_start must be [lo, hi] with lo <= hi, above the walls "
                          f"(lo - person_radius > wall_y + wall_size[1]/2 = {wy + 0.5 * h:g}); "
                          f"got {list(cfg.person_start)}")
    sx, sy = (float(v) for v in cfg.start)
    gx, gy = (float(v) for v in cfg.goal)
    gh = 0.5 * float(cfg.goal_size[1])
    if not (sy + r < wy - 0.5 * h and gy - gh > wy + 0.5 * h):
        raise ConfigError(f"{p}start must lie below the walls and the goal square above them (walls cover y in "
                          f"[{wy - 0.5 * h:g}, {wy + 0.5 * h:g}])")
    if cfg.dt * (cfg.u_max + hi) > 0.5 * min(h, 2 * rp):
        raise ConfigError(f"{p}dt ({cfg.dt:g}) is too coarse: the agent could pass through a wall or the person "
                          "within one step")


# ----------------------------------------------------------------------------- the world
class World(NamedTuple):
    """Every element's initial position (J, 2), heading (J,) and constant world velocity (J, 2)."""

    positions: Float[Array, "J 2"]
    headings: Float[Array, " J"]
    velocities: Float[Array, "J 2"]


class CrowdLayout(eqx.Module):
    radius: Float[Array, ""]
    alpha: Float[Array, ""]  # half-width (rad) of the spawn-free arcs around the start and the goal
    noise: Float[Array, ""]
    speed_lo: Float[Array, ""]
    speed_hi: Float[Array, ""]
    n: int = eqx.field(static=True)

    def sample(self, key) -> World:
        k1, k2, k3 = jax.random.split(key, 3)
        L = jnp.pi - 2.0 * self.alpha  # length of each of the two spawn arcs
        u = jax.random.uniform(k1, (self.n,), maxval=2.0 * L)
        phi = jnp.where(u < L, -0.5 * jnp.pi + self.alpha + u, 0.5 * jnp.pi + self.alpha + (u - L))
        psi = phi + jnp.pi + jax.random.uniform(k2, (self.n,), minval=-self.noise, maxval=self.noise)
        s = jax.random.uniform(k3, (self.n,), minval=self.speed_lo, maxval=self.speed_hi)
        pos = self.radius * jnp.stack([jnp.cos(phi), jnp.sin(phi)], -1)
        head = jnp.mod(psi + jnp.pi, 2 * jnp.pi) - jnp.pi
        return World(pos, head, s[:, None] * jnp.stack([jnp.cos(head), jnp.sin(head)], -1))


class ClutterLayout(eqx.Module):
    centres: Float[Array, "C 2"]
    jitter: Float[Array, " 2"]
    n: int = eqx.field(static=True)

    def sample(self, key) -> World:
        k1, k2, k3 = jax.random.split(key, 3)
        cells = jax.random.permutation(k1, self.centres.shape[0])[: self.n]
        shift = jax.random.uniform(k2, (self.n, 2), minval=-1.0, maxval=1.0) * self.jitter
        head = jax.random.uniform(k3, (self.n,), minval=-jnp.pi, maxval=jnp.pi)
        return World(self.centres[cells] + shift, head, jnp.zeros((self.n, 2), jnp.float32))


class DoorwayLayout(eqx.Module):
    walls: Float[Array, "2 2"]
    offset: Float[Array, ""]
    start_y: Float[Array, " 2"]
    speed_lo: Float[Array, ""]
    speed_hi: Float[Array, ""]

    def sample(self, key) -> World:
        k1, k2, k3 = jax.random.split(key, 3)
        x = jax.random.uniform(k1, (), minval=-self.offset, maxval=self.offset)
        y = jax.random.uniform(k2, (), minval=self.start_y[0], maxval=self.start_y[1])
        s = jax.random.uniform(k3, (), minval=self.speed_lo, maxval=self.speed_hi)
        pos = jnp.concatenate([self.walls, jnp.stack([x, y])[None]])
        head = jnp.asarray([0.0, 0.0, -0.5 * jnp.pi], jnp.float32)
        vel = jnp.asarray([[0.0, 0.0], [0.0, 0.0], [0.0, -1.0]], jnp.float32) * jnp.asarray([1.0, 1.0, s])[:, None]
        return World(pos, head, vel)


class Field(eqx.Module):
    """The true world of a crowd, clutter or doorway scene (a pytree; numbers traced, sizes static).

    Attributes:
        shapes: one shape per element class (its own frame).
        classes: static element indices of each class (``J`` elements in all).
        class_names: static names (``person``, ``obstacle 0``, ``wall``, ...).
        moving: static, per class: its elements move (a speed family serves them).
        goal_shape, goal_position (2,), start (n,): the goal square and the agent's start state.
        layout: draws each seed's :class:`World`.
        dt, u_max, agent_radius: () scalars.
        name: static scene kind (``crowd``, ``clutter`` or ``doorway``).
        horizon: static steps before a timeout.
        robot: the agent's robot.
    """

    shapes: tuple
    goal_shape: Rectangle
    goal_position: Float[Array, " 2"]
    start: Float[Array, " n"]
    layout: eqx.Module
    dt: Float[Array, ""]
    u_max: Float[Array, ""]
    agent_radius: Float[Array, ""]
    classes: tuple = eqx.field(static=True)
    class_names: tuple = eqx.field(static=True)
    moving: tuple = eqx.field(static=True)
    name: str = eqx.field(static=True)
    horizon: int = eqx.field(static=True)
    robot: Robot = eqx.field(default_factory=SingleIntegrator)

    @property
    def n_cars(self) -> int:
        """J, the number of elements (the street's name for it, shared by the rollout and metrics)."""
        return sum(len(c) for c in self.classes)

    @property
    def owner(self) -> tuple[int, ...]:
        """(J,) static: the class of each element."""
        out = [0] * self.n_cars
        for k, idx in enumerate(self.classes):
            for j in idx:
                out[j] = k
        return tuple(out)


def element_specs(scene: Field, goal_primitive, class_primitives, world: World) -> list[ElementSpec]:
    """The scene as composer elements: the goal, then every element with its class's primitive
    (or speed family) at ``world``'s pose and velocity (one seed's; the rollout turns the composer
    to each seed's own, ``Composer.with_motion``). Raises ``ValueError`` where a primitive cannot
    serve an element's motion (see :class:`ElementSpec`)."""
    P, H, V = (np.asarray(a) for a in world)
    specs = [ElementSpec(goal_primitive, position=np.asarray(scene.goal_position), role="goal", name="goal")]
    for j, k in enumerate(scene.owner):
        specs.append(ElementSpec(class_primitives[k], position=P[j], heading=float(H[j]), velocity=V[j],
                                 role="obstacle", name=f"{scene.class_names[k]} {j}"))
    return specs


def field_scene(cfg, robot: Robot | None = None) -> Field:
    """The :class:`Field` of a validated :class:`Crowd`, :class:`Clutter` or :class:`Doorway`
    (not jittable) for ``robot`` (default the single integrator)."""
    validate_field(cfg)
    robot = SingleIntegrator() if robot is None else robot
    if not isinstance(robot, Robot):
        raise ConfigError(f"robot must be an hjb_jax.element.robots.Robot (got {type(robot).__name__})")
    f32 = jnp.float32
    if isinstance(cfg, Crowd):
        R, gap = float(cfg.arena_radius), float(cfg.spawn_gap)
        layout = CrowdLayout(radius=f32(R), alpha=f32(2.0 * math.asin(gap / (2.0 * R))),
                             noise=f32(cfg.direction_noise), speed_lo=f32(cfg.speed_range[0]),
                             speed_hi=f32(cfg.speed_range[1]), n=int(cfg.n_people))
        shapes, classes, names, moving = (Circle(float(cfg.person_radius)),), (tuple(range(cfg.n_people)),), \
            ("person",), (True,)
    elif isinstance(cfg, Clutter):
        shapes = tuple(_shape(f"scenario.obstacle_shapes[{i}]", d) for i, d in enumerate(cfg.obstacle_shapes))
        K, n = len(shapes), int(cfg.n_obstacles)
        classes = tuple(tuple(j for j in range(n) if j % K == k) for k in range(K))
        keep = [k for k in range(K) if classes[k]]
        shapes, classes = tuple(shapes[k] for k in keep), tuple(classes[k] for k in keep)
        names, moving = tuple(f"obstacle {k}" for k in keep), tuple(False for _ in keep)
        x0, y0, x1, y1 = (float(v) for v in cfg.region)
        cols, rows = int(cfg.grid[0]), int(cfg.grid[1])
        cw, ch = (x1 - x0) / cols, (y1 - y0) / rows
        reach = max(_reach(s) for s in shapes)
        cx = x0 + cw * (np.arange(cols) + 0.5)
        cy = y0 + ch * (np.arange(rows) + 0.5)
        centres = np.stack(np.meshgrid(cx, cy), -1).reshape(-1, 2)
        jit = np.array([cw, ch]) * 0.5 - reach - 0.5 * float(cfg.passage)
        layout = ClutterLayout(centres=jnp.asarray(centres, f32), jitter=jnp.asarray(np.maximum(jit, 0.0), f32), n=n)
    else:
        w, h = (float(v) for v in cfg.wall_size)
        dx = 0.5 * float(cfg.door_width) + 0.5 * w
        walls = np.array([[-dx, float(cfg.wall_y)], [dx, float(cfg.wall_y)]])
        layout = DoorwayLayout(walls=jnp.asarray(walls, f32), offset=f32(cfg.person_offset),
                               start_y=jnp.asarray(cfg.person_start, f32), speed_lo=f32(cfg.speed_range[0]),
                               speed_hi=f32(cfg.speed_range[1]))
        shapes, classes = (Rectangle(w, h), Circle(float(cfg.person_radius))), ((0, 1), (2,))
        names, moving = ("wall", "person"), (False, True)
    return Field(shapes=shapes, goal_shape=Rectangle(*cfg.goal_size), goal_position=jnp.asarray(cfg.goal, f32),
                 start=jnp.asarray(start_state(cfg, robot), f32), layout=layout, dt=f32(cfg.dt),
                 u_max=f32(cfg.u_max), agent_radius=f32(cfg.agent_radius), classes=classes, class_names=names,
                 moving=moving, name=str(cfg.kind), horizon=int(cfg.horizon), robot=robot)


def initial_world(scene: Field, key: PRNGKeyArray) -> World:
    """One seed's elements at t = 0 (positions, headings, velocities); jittable."""
    return scene.layout.sample(key)


def field_clearance(scene: Field, agent_pos: Float[Array, " 2"], positions: Float[Array, "J 2"],
                    headings: Float[Array, " J"]) -> Float[Array, ""]:
    """Gap between the agent's disc and the nearest element, ``min_j sdf_j - agent_radius``."""
    gaps = []
    for shape, idx in zip(scene.shapes, scene.classes):
        ix = np.asarray(idx)
        x = to_element_frame(agent_pos, positions[ix], headings[ix])
        gaps.append(jnp.min(shape.sdf(x)))
    return jnp.min(jnp.stack(gaps)) - scene.agent_radius
