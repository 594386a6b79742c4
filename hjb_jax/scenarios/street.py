"""The street crossing with two-way traffic: its settings, the world pytree and the traffic.

A :class:`Scene` is a pytree of the true world: car geometry, poses and
constant velocities, the goal, the agent (a disc of radius ``agent_radius``, with the
dynamics of ``scene.robot``: the single integrator by default, or the unicycle or the
double integrator of ``hjb_jax.element.robots``; input bound ``u^T R u <= u_max^2``).
The simulator moves the cars with their true velocities; a controller only ever sees
the agent's world state and the cars' current positions (as a sensor would give them),
through

    controller.step(agent_state (n,), car_positions (J, 2)) -> (u (m,), ComposeInfo)

which both :class:`hjb_jax.compose.composer.Composer` (learned, model-free) and
:class:`hjb_jax.compose.oracle.Oracle` (model-based) implement
(``hjb_jax.scenarios.rollout`` runs them, ``hjb_jax.scenarios.metrics`` scores them).

Street crossing (defaults, after the paper's figure): the agent starts at
(0, 0), the 2x2 goal square is centred at (0, 10) across the street, and 4x2
cars drive at 0.8 in two lanes centred at y = 3 (towards +x) and y = 7
(towards -x): the lanes cover y in [2, 4] and [6, 8], with a 2 m median
between them. Each lane holds ``cars_per_lane`` cars
``car_gap`` apart on a street of length ``cars_per_lane * car_gap`` that wraps
around (x in [-L/2, L/2)), so traffic is continuous; each seed draws a phase
per lane and a jitter per car.

The agent's start state: the unicycle starts facing ``start_heading`` (default: facing the
goal), the double integrator starts at rest.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, PRNGKeyArray

from hjb_jax.checks import ConfigError, check_nonneg, check_optional_finite, check_pair, check_positive
from hjb_jax.compose.frames import to_element_frame
from hjb_jax.compose.spec import ElementSpec
from hjb_jax.element.geometry import Rectangle
from hjb_jax.element.robots import Robot, SingleIntegrator

__all__ = ["COLLISION", "RUNNING", "SUCCESS", "Scene", "StreetCrossing", "car_positions", "clearance",
           "element_specs", "initial_cars", "start_state", "street_scene", "validate_street_crossing"]

RUNNING, SUCCESS, COLLISION = 0, 1, 2


@dataclass
class StreetCrossing:
    """Street crossing with two-way traffic (all lengths in metres, times in seconds).

    Attributes:
        kind: ``street`` (``hjb-compose``'s scenario kinds: this one and those of
            :mod:`hjb_jax.scenarios.field`).
        lane_y: lane centre lines (y), one per lane.
        lane_direction: +1 (cars drive towards +x) or -1, one per lane.
        car_speed: car speed.
        cars_per_lane: cars in each lane.
        car_gap: distance between consecutive car centres in a lane; the street
            wraps around at length ``cars_per_lane * car_gap``.
        car_jitter: each car is shifted along its lane by U(-car_jitter, car_jitter)
            per seed (on top of a U(0, car_gap) phase per lane).
        car_size: [width (along the lane), height].
        start: agent start position.
        start_heading: the unicycle's starting heading in radians; ``None`` (default): facing
            the goal. Only the unicycle reads it (the double integrator starts at rest).
        goal: goal square centre.
        goal_size: [width, height] of the goal square.
        dt: control and simulation step.
        horizon: steps before a timeout.
        u_max: agent speed bound.
        agent_radius: the agent is a disc; it collides when ``car.sdf <= agent_radius``.
    """

    kind: str = "street"
    lane_y: list = field(default_factory=lambda: [3.0, 7.0])
    lane_direction: list = field(default_factory=lambda: [1, -1])
    car_speed: float = 0.8
    cars_per_lane: int = 4
    car_gap: float = 10.0
    car_jitter: float = 1.0
    car_size: list = field(default_factory=lambda: [4.0, 2.0])
    start: list = field(default_factory=lambda: [0.0, 0.0])
    start_heading: float | None = None
    goal: list = field(default_factory=lambda: [0.0, 10.0])
    goal_size: list = field(default_factory=lambda: [2.0, 2.0])
    dt: float = 0.1
    horizon: int = 300
    u_max: float = 1.0
    agent_radius: float = 0.1


def validate_street_crossing(cfg: StreetCrossing, prefix: str = "scenario.") -> StreetCrossing:
    """Range checks; raises ``ConfigError`` with one line naming the field."""
    if cfg.kind != "street":
        raise ConfigError(f"{prefix}kind must be street for a StreetCrossing (got {cfg.kind!r})")
    lanes = list(cfg.lane_y) if cfg.lane_y is not None else []
    dirs = list(cfg.lane_direction) if cfg.lane_direction is not None else []
    if len(lanes) == 0:
        raise ConfigError(f"{prefix}lane_y must list at least one lane")
    if len(dirs) != len(lanes):
        raise ConfigError(f"{prefix}lane_direction must have one entry per lane ({len(lanes)}); "
                          f"got {dirs}")
    for i, d in enumerate(dirs):
        if d not in (1, -1):
            raise ConfigError(f"{prefix}lane_direction[{i}] must be +1 or -1 (got {d!r})")
    for i, y in enumerate(lanes):
        try:
            ok = math.isfinite(float(y))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise ConfigError(f"{prefix}lane_y[{i}] must be a finite number (got {y!r})")
    check_positive(f"{prefix}car_speed", cfg.car_speed)
    if not isinstance(cfg.cars_per_lane, (int, np.integer)) or cfg.cars_per_lane < 1:
        raise ConfigError(f"{prefix}cars_per_lane must be an integer >= 1 (got {cfg.cars_per_lane!r})")
    if not isinstance(cfg.horizon, (int, np.integer)) or cfg.horizon < 1:
        raise ConfigError(f"{prefix}horizon must be an integer >= 1 (got {cfg.horizon!r})")
    w, hgt = check_pair(f"{prefix}car_size", cfg.car_size)
    check_positive(f"{prefix}car_size[0]", w)
    check_positive(f"{prefix}car_size[1]", hgt)
    gw, gh = check_pair(f"{prefix}goal_size", cfg.goal_size)
    check_positive(f"{prefix}goal_size[0]", gw)
    check_positive(f"{prefix}goal_size[1]", gh)
    check_pair(f"{prefix}start", cfg.start)
    check_optional_finite(f"{prefix}start_heading", cfg.start_heading)
    check_pair(f"{prefix}goal", cfg.goal)
    gap = check_positive(f"{prefix}car_gap", cfg.car_gap)
    jit = check_nonneg(f"{prefix}car_jitter", cfg.car_jitter)
    if gap - 2 * jit <= w:
        raise ConfigError(f"{prefix}car_gap ({gap:g}) must exceed car_size[0] + 2 car_jitter "
                          f"({w + 2 * jit:g}) so that cars in a lane never overlap")
    dt = check_positive(f"{prefix}dt", cfg.dt)
    check_positive(f"{prefix}u_max", cfg.u_max)
    r = check_nonneg(f"{prefix}agent_radius", cfg.agent_radius)
    # Cars sweep their whole lane band (the street wraps), so a start or a goal square that reaches
    # into a band would be hit, or would be reached only inside traffic.
    half = 0.5 * hgt
    sx, sy = (float(v) for v in cfg.start)
    gx, gy = (float(v) for v in cfg.goal)
    for i, y in enumerate(lanes):
        lo, hi = float(y) - half, float(y) + half
        if lo - r < sy < hi + r:
            raise ConfigError(f"{prefix}start ({sx:g}, {sy:g}) lies in lane {i}'s band (y in [{lo:g}, {hi:g}], "
                              f"grown by agent_radius {r:g}): a car would drive through the agent at the start")
        if lo < gy + 0.5 * gh and gy - 0.5 * gh < hi:
            raise ConfigError(f"{prefix}goal square (y in [{gy - 0.5 * gh:g}, {gy + 0.5 * gh:g}]) overlaps lane {i}'s "
                              f"band (y in [{lo:g}, {hi:g}]): the goal would lie inside traffic")
    if abs(sx - gx) <= 0.5 * gw + r and abs(sy - gy) <= 0.5 * gh + r:
        raise ConfigError(f"{prefix}start ({sx:g}, {sy:g}) lies in the goal square: nothing to cross")
    if dt * (float(cfg.u_max) + float(cfg.car_speed)) > 0.5 * min(w, hgt):
        raise ConfigError(f"{prefix}dt ({dt:g}) is too coarse: agent and car could pass through "
                          "each other within one step")
    return cfg


class Scene(eqx.Module):
    """The true world of a street crossing (a pytree; numbers traced, sizes static).

    Attributes:
        car_shape: the car rectangle (car frame: x along its motion).
        goal_shape: the goal rectangle.
        goal_position: (2,).
        start: (n,) the agent's start world state (``robot.state_dim``).
        headings: (J,) car headings (0 for +x, pi for -x).
        velocities: (J, 2) true world velocities.
        base_positions: (J, 2) car positions before the per-seed phase and jitter.
        lane: (J,) lane index of each car.
        direction: (J,) +1 / -1 per car.
        street_length: () wrap-around length L (cars live in x in [-L/2, L/2)).
        car_gap, car_jitter, dt, u_max, agent_radius: () scalars.
        robot: the agent's robot (``hjb_jax.element.robots``; a pytree, its numbers traced).
        n_lanes, horizon: static ints.
    """

    car_shape: Rectangle
    goal_shape: Rectangle
    goal_position: Float[Array, " 2"]
    start: Float[Array, " n"]
    headings: Float[Array, " J"]
    velocities: Float[Array, "J 2"]
    base_positions: Float[Array, "J 2"]
    lane: Int[Array, " J"]
    direction: Float[Array, " J"]
    street_length: Float[Array, ""]
    car_gap: Float[Array, ""]
    car_jitter: Float[Array, ""]
    dt: Float[Array, ""]
    u_max: Float[Array, ""]
    agent_radius: Float[Array, ""]
    n_lanes: int = eqx.field(static=True)
    horizon: int = eqx.field(static=True)
    robot: Robot = eqx.field(default_factory=SingleIntegrator)

    @property
    def n_cars(self) -> int:
        return self.headings.shape[0]


def start_state(cfg: StreetCrossing, robot: Robot) -> np.ndarray:
    """The agent's start world state for ``robot``, (robot.state_dim,): the start position, then
    the heading (``cfg.start_heading``, default facing the goal) for the unicycle, or zero
    velocity for the double integrator (any other coordinate starts at 0)."""
    p = np.asarray(cfg.start, float)
    rest = np.zeros(int(robot.state_dim) - 2)
    periodic = [i - 2 for i, per in enumerate(robot.periodic) if i >= 2 and per]
    if periodic:
        g = np.asarray(cfg.goal, float)
        th = math.atan2(g[1] - p[1], g[0] - p[0]) if cfg.start_heading is None else float(cfg.start_heading)
        rest[periodic[0]] = math.remainder(th, 2 * math.pi)
    return np.concatenate([p, rest])


def street_scene(cfg: StreetCrossing, robot: Robot | None = None) -> Scene:
    """Build the :class:`Scene` of a validated :class:`StreetCrossing` (not jittable) for
    ``robot`` (default the single integrator)."""
    validate_street_crossing(cfg)
    robot = SingleIntegrator() if robot is None else robot
    if not isinstance(robot, Robot):
        raise ConfigError(f"robot must be an hjb_jax.element.robots.Robot (got {type(robot).__name__})")
    n, L = int(cfg.cars_per_lane), float(cfg.cars_per_lane) * float(cfg.car_gap)
    heads, vels, base, lane, dirs = [], [], [], [], []
    for i, (y, d) in enumerate(zip(cfg.lane_y, cfg.lane_direction)):
        for k in range(n):
            heads.append(0.0 if d == 1 else math.pi)
            vels.append([d * float(cfg.car_speed), 0.0])
            base.append([-0.5 * L + (k + 0.5) * float(cfg.car_gap), float(y)])
            lane.append(i)
            dirs.append(float(d))
    f32 = jnp.float32
    return Scene(
        car_shape=Rectangle(*cfg.car_size), goal_shape=Rectangle(*cfg.goal_size),
        goal_position=jnp.asarray(cfg.goal, f32), start=jnp.asarray(start_state(cfg, robot), f32),
        headings=jnp.asarray(heads, f32), velocities=jnp.asarray(vels, f32),
        base_positions=jnp.asarray(base, f32), lane=jnp.asarray(lane, jnp.int32),
        direction=jnp.asarray(dirs, f32), street_length=f32(L), car_gap=f32(cfg.car_gap),
        car_jitter=f32(cfg.car_jitter), dt=f32(cfg.dt), u_max=f32(cfg.u_max),
        agent_radius=f32(cfg.agent_radius), n_lanes=len(cfg.lane_y), horizon=int(cfg.horizon), robot=robot)


def element_specs(scene: Scene, goal_primitive, car_primitive) -> list[ElementSpec]:
    """The scene as composer elements: the goal, then every car (the same car primitive,
    heading pi in the lanes driving -x). Raises ``ValueError`` if a primitive's
    trained motion does not match the car's (see :class:`ElementSpec`)."""
    specs = [ElementSpec(goal_primitive, position=np.asarray(scene.goal_position), heading=0.0,
                         velocity=(0.0, 0.0), role="goal", name="goal")]
    pos = np.asarray(scene.base_positions)
    for j in range(scene.n_cars):
        specs.append(ElementSpec(car_primitive, position=pos[j], heading=float(scene.headings[j]),
                                 velocity=np.asarray(scene.velocities[j]), role="obstacle",
                                 name=f"car {j} (lane {int(scene.lane[j])})"))
    return specs


# ----------------------------------------------------------------------------- world motion
def _wrap(x, L):
    return jnp.mod(x + 0.5 * L, L) - 0.5 * L


def initial_cars(scene: Scene, key: PRNGKeyArray) -> Float[Array, "J 2"]:
    """Car positions at t = 0 for one seed: a U(0, gap) phase per lane and a
    U(-jitter, jitter) shift per car, along each car's direction; (J, 2)."""
    k1, k2 = jax.random.split(key)
    phase = jax.random.uniform(k1, (scene.n_lanes,), minval=0.0, maxval=scene.car_gap)
    jit = jax.random.uniform(k2, (scene.n_cars,), minval=-scene.car_jitter, maxval=scene.car_jitter)
    shift = scene.direction * (phase[scene.lane] + jit)
    x = _wrap(scene.base_positions[:, 0] + shift, scene.street_length)
    return scene.base_positions.at[:, 0].set(x)


def car_positions(scene: Scene, cars0: Float[Array, "J 2"], t) -> Float[Array, "J 2"]:
    """True car positions at time ``t``: constant velocities, wrapped along x; (J, 2)."""
    p = cars0 + t * scene.velocities
    return p.at[:, 0].set(_wrap(p[:, 0], scene.street_length))


def clearance(scene: Scene, agent_pos: Float[Array, " 2"], cars: Float[Array, "J 2"]) -> Float[Array, ""]:
    """Gap between the agent's disc (centre ``agent_pos``, (2,): the position of its world
    state) and the nearest car, ``min_j sdf_j - agent_radius`` (<= 0: collision)."""
    x = to_element_frame(agent_pos, cars, scene.headings)
    return jnp.min(scene.car_shape.sdf(x)) - scene.agent_radius


# ----------------------------------------------------------------------------- rollouts
