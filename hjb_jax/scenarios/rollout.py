"""Closed-loop episodes of a controller in a scene: one ``lax.scan`` over time, vmapped over seeds."""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from hjb_jax.element.robots import Robot, SingleIntegrator
from hjb_jax.scenarios.street import COLLISION, RUNNING, SUCCESS, Scene, car_positions, clearance, initial_cars

__all__ = ["Episode", "advance", "rollout", "rollout_batch"]


class Episode(NamedTuple):
    """One closed-loop episode (leading axis: seeds, under :func:`rollout_batch`).

    Attributes:
        agent: (T+1, n) agent world states (``scene.robot.state_dim``: positions for the single
            integrator, ``(x, y, theta)`` for the unicycle, ``(x, y, vx, vy)`` for the double
            integrator; frozen after termination).
        cars: (T+1, J, 2) true car positions.
        u: (T, m) inputs in the robot's input (0 after termination).
        h: (T, J) the controller's own safety values ``h_j`` at step k.
        active: (T, J) the controller's active obstacles at step k.
        feasible: (T,) QP feasibility at step k.
        clearance: (T+1,) ``min_j sdf_j - agent_radius``.
        alive: (T,) bool, step k was taken (the episode had not ended before it).
        deadlock: (T,) bool, the composer's deadlock rule fired at step k.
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


def advance(robot: Robot, state: Float[Array, " n"], u: Float[Array, " m"], dt) -> Float[Array, " n"]:
    """The agent's world state after one zero-order-hold step: ``robot.world_integrate`` (RK4),
    or for the single integrator the exact ``state + dt u`` (RK4 is exact there too, but
    rounds differently; this keeps its episodes those of the planar simulator)."""
    if type(robot) is SingleIntegrator:
        return state + dt * u
    return robot.world_integrate(state, u, dt)


def rollout(scene: Scene, controller, key: PRNGKeyArray) -> Episode:
    """One episode: ``lax.scan`` over ``scene.horizon`` steps. Pure; jit/vmap it.

    The controller sees the agent's world state and the cars' current positions only.
    The agent moves by its robot's true world dynamics (:func:`advance`, zero-order hold);
    a collision or reaching the goal square (agent centre inside) ends the episode, a
    collision taking precedence when both happen in the same step.
    """
    cars0 = initial_cars(scene, key)
    dt = scene.dt
    robot = scene.robot

    def body(carry, k):
        state, status, steps = carry
        t = k.astype(jnp.float32) * dt
        cars = car_positions(scene, cars0, t)
        u, info = controller.step(state, cars)
        running = status == RUNNING
        u = jnp.where(running, u, 0.0)
        new_state = jnp.where(running, advance(robot, state, u, dt), state)
        new_pos = robot.position(new_state)
        cars_next = car_positions(scene, cars0, t + dt)
        clear = clearance(scene, new_pos, cars_next)
        reached = scene.goal_shape.sdf(new_pos - scene.goal_position) <= 0.0
        outcome = jnp.where(clear <= 0.0, COLLISION, jnp.where(reached, SUCCESS, RUNNING))
        new_status = jnp.where(running, outcome, status)
        steps = jnp.where(running, k + 1, steps)
        rec = (new_state, cars_next, u, info.h, info.active, info.feasible, clear, running,
               jnp.asarray(info.deadlock, bool) & running)
        return (new_state, new_status, steps), rec

    init = (scene.start, jnp.int32(RUNNING), jnp.int32(0))
    (_, status, steps), rec = jax.lax.scan(body, init, jnp.arange(scene.horizon))
    pos, cars, u, h, active, feas, clear, alive, dead = rec
    return Episode(
        agent=jnp.concatenate([scene.start[None], pos]),
        cars=jnp.concatenate([cars0[None], cars]),
        u=u, h=h, active=active, feasible=feas,
        clearance=jnp.concatenate([clearance(scene, robot.position(scene.start), cars0)[None], clear]),
        alive=alive, status=status, steps=steps, deadlock=dead)


@eqx.filter_jit
def rollout_batch(scene: Scene, controller, keys: PRNGKeyArray) -> Episode:
    """:func:`rollout` vmapped over a batch of keys (one per seed); jitted."""
    return jax.vmap(lambda k: rollout(scene, controller, k))(keys)


# ----------------------------------------------------------------------------- metrics
