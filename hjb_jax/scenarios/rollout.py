"""Closed-loop episodes of a controller in a scene: one ``lax.scan`` over time, vmapped over seeds."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from hjb_jax.element.robots import Robot, SingleIntegrator
from hjb_jax.scenarios.field import Field, World, field_clearance, initial_world
from hjb_jax.scenarios.street import COLLISION, RUNNING, SUCCESS, Scene, car_positions, clearance, initial_cars

__all__ = ["Episode", "Noise", "advance", "oriented", "rollout", "rollout_batch"]


class Noise(eqx.Module):
    """Sensing and actuation noise of a closed loop (issue 17, item 4); all zero: none is drawn.

    Attributes (static floats, standard deviations of independent Gaussians, redrawn every step):
        position: metres, added to each observed element position (the controller's input only;
            collisions are scored on the true positions).
        velocity: m/s, added to each observed element velocity (where the controller reads
            velocities: a speed family's speeds, the double integrator's relative state).
        actuation: input units, added to the input the agent applies (not to the one reported).
    """

    position: float = eqx.field(static=True, default=0.0)
    velocity: float = eqx.field(static=True, default=0.0)
    actuation: float = eqx.field(static=True, default=0.0)

    @property
    def any(self) -> bool:
        return bool(self.position or self.velocity or self.actuation)


class Episode(NamedTuple):
    """One closed-loop episode (leading axis: seeds, under :func:`rollout_batch`).

    Attributes:
        agent: (T+1, n) agent world states (``scene.robot.state_dim``: positions for the single
            integrator, ``(x, y, theta)`` for the unicycle, ``(x, y, vx, vy)`` for the double
            integrator; frozen after termination).
        cars: (T+1, J, 2) true element positions (the street's cars, or a field scene's elements).
        u: (T, m) inputs in the robot's input (0 after termination).
        h: (T, J) the controller's own safety values ``h_j`` at step k.
        active: (T, J) the controller's active obstacles at step k.
        feasible: (T,) QP feasibility at step k.
        clearance: (T+1,) ``min_j sdf_j - agent_radius``.
        alive: (T,) bool, step k was taken (the episode had not ended before it).
        deadlock: (T,) bool, the composer's deadlock rule fired at step k.
        risk_scale: (T,) the share of the risk tightening the composer kept at step k
            (``ComposeInfo.risk_scale``: 1 at ``risk.kappa = 0`` and for the oracle).
        status: () 0 timeout, 1 success, 2 collision.
        steps: () steps taken until termination (T on timeout).
    """

    agent: Float[Array, "T1 n"]
    cars: Float[Array, "T1 J 2"]
    u: Float[Array, "T m"]
    h: Float[Array, "T J"]
    active: Bool[Array, "T J"]
    feasible: Bool[Array, " T"]
    clearance: Float[Array, " T1"]
    alive: Bool[Array, " T"]
    status: Int[Array, ""]
    steps: Int[Array, ""]
    deadlock: Bool[Array, " T"] | None = None
    risk_scale: Float[Array, " T"] | None = None


def advance(robot: Robot, state: Float[Array, " n"], u: Float[Array, " m"], dt) -> Float[Array, " n"]:
    """The agent's world state after one zero-order-hold step: ``robot.world_integrate`` (RK4),
    or for the single integrator the exact ``state + dt u`` (RK4 is exact there too, but
    rounds differently; this keeps its episodes those of the planar simulator)."""
    if type(robot) is SingleIntegrator:
        return state + dt * u
    return robot.world_integrate(state, u, dt)


def _simulate(scene, controller, cars0, world_at, clearance_at, noise: Noise | None = None, key=None,
              world: World | None = None) -> Episode:
    """The closed loop shared by every scene: ``lax.scan`` over ``scene.horizon`` steps.

    ``cars0`` (J, 2) are the elements' positions at t = 0, ``world_at(t)`` their true positions
    (J, 2) at time ``t`` and
    ``clearance_at(agent_pos, positions)`` the agent's gap to the nearest element. With ``noise``
    (and ``key``), each step's observation and applied input are perturbed (:class:`Noise`);
    ``world`` gives the velocities that velocity noise perturbs."""
    dt = scene.dt
    robot = scene.robot
    noisy = noise is not None and noise.any

    def body(carry, k):
        state, status, steps = carry
        t = k.astype(jnp.float32) * dt
        cars = world_at(t)
        ctrl, seen = controller, cars
        if noisy:
            kp, kv, ka = jax.random.split(jax.random.fold_in(key, k), 3)
            if noise.position:
                seen = cars + noise.position * jax.random.normal(kp, cars.shape)
            if noise.velocity:
                vel = world.velocities + noise.velocity * jax.random.normal(kv, world.velocities.shape)
                ctrl = controller.with_motion(world.headings, vel)
        u, info = ctrl.step(state, seen)
        running = status == RUNNING
        u = jnp.where(running, u, 0.0)
        applied = u
        if noisy and noise.actuation:
            applied = u + noise.actuation * jax.random.normal(ka, u.shape)
        new_state = jnp.where(running, advance(robot, state, applied, dt), state)
        new_pos = robot.position(new_state)
        cars_next = world_at(t + dt)
        clear = clearance_at(new_pos, cars_next)
        reached = scene.goal_shape.sdf(new_pos - scene.goal_position) <= 0.0
        outcome = jnp.where(clear <= 0.0, COLLISION, jnp.where(reached, SUCCESS, RUNNING))
        new_status = jnp.where(running, outcome, status)
        steps = jnp.where(running, k + 1, steps)
        rec = (new_state, cars_next, u, info.h, info.active, info.feasible, clear, running,
               jnp.asarray(info.deadlock, bool) & running,
               jnp.asarray(info.risk_scale, jnp.float32))
        return (new_state, new_status, steps), rec

    init = (scene.start, jnp.int32(RUNNING), jnp.int32(0))
    (_, status, steps), rec = jax.lax.scan(body, init, jnp.arange(scene.horizon))
    pos, cars, u, h, active, feas, clear, alive, dead, risk = rec
    return Episode(
        agent=jnp.concatenate([scene.start[None], pos]),
        cars=jnp.concatenate([cars0[None], cars]),
        u=u, h=h, active=active, feasible=feas,
        clearance=jnp.concatenate([clearance_at(robot.position(scene.start), cars0)[None], clear]),
        alive=alive, status=status, steps=steps, deadlock=dead, risk_scale=risk)


def oriented(controller, world: World):
    """The controller for one seed's element motions (:meth:`Composer.with_motion`); a controller
    without that method (one that reads no headings) is returned as it is."""
    with_motion = getattr(controller, "with_motion", None)
    return controller if with_motion is None else with_motion(world.headings, world.velocities)


def rollout(scene: Scene | Field, controller, key: PRNGKeyArray, noise: Noise | None = None) -> Episode:
    """One episode: ``lax.scan`` over ``scene.horizon`` steps. Pure; jit/vmap it.

    The controller sees the agent's world state and the elements' current positions only.
    The agent moves by its robot's true world dynamics (:func:`advance`, zero-order hold);
    a collision or reaching the goal square (agent centre inside) ends the episode, a
    collision taking precedence when both happen in the same step.

    A street :class:`Scene` draws the cars' phases per seed (they wrap around the street); a
    :class:`hjb_jax.scenarios.field.Field` draws each element's start, heading and velocity per
    seed (:func:`initial_world`), and the controller is turned to those headings first
    (:func:`oriented`); its elements then move in straight lines.

    ``noise`` (:class:`Noise`) perturbs what the controller sees and what the agent applies,
    from a key folded out of ``key`` (the scene's draw is the same with and without noise).
    """
    nkey = jax.random.fold_in(key, 0x5EED)
    if isinstance(scene, Field):
        world = initial_world(scene, key)
        return _simulate(scene, oriented(controller, world), world.positions,
                         lambda t: world.positions + t * world.velocities,
                         lambda p, e: field_clearance(scene, p, e, world.headings), noise, nkey, world)
    cars0 = initial_cars(scene, key)
    world = World(cars0, scene.headings, scene.velocities)
    return _simulate(scene, controller, cars0, lambda t: car_positions(scene, cars0, t),
                     lambda p, e: clearance(scene, p, e), noise, nkey, world)


@eqx.filter_jit
def rollout_batch(scene: Scene | Field, controller, keys: PRNGKeyArray, noise: Noise | None = None) -> Episode:
    """:func:`rollout` vmapped over a batch of keys (one per seed); jitted."""
    return jax.vmap(lambda k: rollout(scene, controller, k, noise))(keys)


# ----------------------------------------------------------------------------- metrics
