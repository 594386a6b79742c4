"""The model-based CLF-CBF QP oracle of MATH.md section 7.

It knows what the learned composer does not: the true car geometry and the
true car velocities. Per car ``j`` (pose ``p_j``, heading ``theta_j``, world
velocity ``v_j``) the barrier is the true signed distance minus a margin,

    h_j = sdf(x_j) - margin,       x_j = Rot(theta_j)^T (p_agent - p_j),
    hdot_j = n_j^T (u - v_j),      n_j = Rot(theta_j) grad sdf(x_j),

so ``hdot_j + c h_j >= 0`` is the row ``-n_j^T u <= c h_j - n_j^T v_j``. The
nominal input (the goal CLF's minimiser for ``V_goal = |p - p_goal|``) is
``u_max`` towards the goal centre. The QP is Eq. (12), solved by the same
:func:`hjb_jax.qcqp.exact.solve`.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.compose.composer import ComposeInfo
from hjb_jax.compose.frames import rot, to_element_frame
from hjb_jax.qcqp import exact as qcqp

__all__ = ["Oracle", "make_oracle", "oracle_step"]


class Oracle(eqx.Module):
    """Model-based CLF-CBF QP controller (a pytree).

    Attributes:
        shape: the obstacles' shape (one shape, shared; element frame).
        headings: (J,) obstacle headings.
        velocities: (J, 2) true world velocities.
        c: (J,) CBF rates.
        margin: () safety margin added to the collision distance (agent radius included).
        goal_position: (2,).
        u_max: () input bound.
        sensing_radius: () obstacles farther than this (centre distance) are ignored.
    """

    shape: eqx.Module
    headings: Float[Array, " J"]
    velocities: Float[Array, "J 2"]
    c: Float[Array, " J"]
    margin: Float[Array, ""]
    goal_position: Float[Array, " 2"]
    u_max: Float[Array, ""]
    sensing_radius: Float[Array, ""]

    def step(self, agent_pos: Float[ArrayLike, " 2"], element_positions: Float[ArrayLike, "J 2"]):
        """:func:`oracle_step` as a method (the controller interface of ``scenarios``)."""
        return oracle_step(self, agent_pos, element_positions)


def make_oracle(scene, c: float = 1.0, margin: float = 0.05,
                sensing_radius: float = float("inf")) -> Oracle:
    """The oracle for a :class:`hjb_jax.scenarios.street.Scene`; ``margin`` is added to the agent radius."""
    f32 = jnp.float32
    J = scene.n_cars
    return Oracle(shape=scene.car_shape, headings=scene.headings, velocities=scene.velocities,
                  c=jnp.broadcast_to(jnp.asarray(c, f32), (J,)),
                  margin=f32(float(scene.agent_radius) + margin),
                  goal_position=scene.goal_position, u_max=scene.u_max,
                  sensing_radius=f32(sensing_radius))


def oracle_step(oracle: Oracle, agent_pos, element_positions):
    """One oracle step; same outputs as :func:`hjb_jax.compose.composer.compose_step` (with
    ``info.V`` the true signed distances). Pure: jit and vmap it."""
    agent_pos = jnp.asarray(agent_pos, jnp.float32)
    pos = jnp.asarray(element_positions, jnp.float32)
    x = to_element_frame(agent_pos, pos, oracle.headings)
    d = oracle.shape.sdf(x)
    n = jnp.einsum("nij,nj->ni", rot(oracle.headings), oracle.shape.grad_distance(x))
    h = d - oracle.margin
    active = jnp.linalg.norm(x, axis=-1) <= oracle.sensing_radius
    G = jnp.where(active[:, None], -n, 0.0)
    rhs = jnp.where(active, oracle.c * h - jnp.sum(n * oracle.velocities, -1), 1.0)
    to_goal = oracle.goal_position - agent_pos
    dist = jnp.linalg.norm(to_goal)
    u_nom = oracle.u_max * to_goal / jnp.maximum(dist, 1e-9)
    sol = qcqp.solve(u_nom, G, rhs, oracle.u_max)
    # As in compose_step (issue 8): a NaN/inf position makes every row inactive (the
    # distance test fails), so flag the step instead of reporting it feasible.
    inputs_ok = jnp.all(jnp.isfinite(agent_pos)) & jnp.all(jnp.isfinite(pos))
    info = ComposeInfo(V=d, h=jnp.where(active, h, 0.0), active=active, G=G, rhs=rhs,
                       u_goal=u_nom, feasible=sol.feasible & inputs_ok, violation=sol.violation)
    return sol.u, info
