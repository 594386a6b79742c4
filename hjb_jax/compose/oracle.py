"""The model-based CLF-CBF QP oracle of MATH.md section 7, for every shipped robot.

It knows what the learned composer does not: the robot's true ``f`` and ``g``, the true car
geometry and the true car velocities. Per car ``j`` (pose ``p_j``, heading ``theta_j``, world
velocity ``v_j``) the barrier is built on the true signed distance ``sdf`` of the car inflated
by ``margin`` (the agent's radius plus a safety margin), at
``x_j = Rot(theta_j)^T (p - p_j)``, with ``n_j = Rot(theta_j) grad sdf(x_j)``. The QP is
Eq. (12) in the robot's input space, ``min (u - u_nom)^T R (u - u_nom)`` s.t. one CBF row per
car and ``u^T R u <= u_max^2``, solved in the scaled input ``w = R^{1/2} u`` by the same
:func:`hjb_jax.qcqp.exact.solve`. The barrier differs by robot, because the relative degree
of ``sdf(P)`` does:

* **Single integrator** (``Pdot = u``): ``h_j = sdf(x_j) - margin`` has relative degree one,
  ``hdot_j = n_j^T (u - v_j)``, so ``hdot_j + c h_j >= 0`` is the row
  ``-n_j^T u <= c h_j - n_j^T v_j``. The nominal input (the goal CLF's minimiser for
  ``V_goal = |p - p_goal|``) is ``u_max`` towards the goal centre.

* **Unicycle** (``Pdot = v (cos Theta, sin Theta)``, ``Thetadot = omega``): a barrier on
  ``P`` itself has ``hdot = v n^T (cos, sin) - n^T v_j``, in which ``omega`` never appears,
  so the QP could only brake or reverse, never steer away; and where the heading is
  tangent to the car it cannot act at all. So the barrier is put on the **look-ahead point**
  ``P_l = P + l (cos Theta, sin Theta)`` (the near-identity diffeomorphism of the
  Robotarium's unicycle barriers): ``P_l_dot = J(Theta) u`` with
  ``J = [[cos, -l sin], [sin, l cos]]`` invertible for ``l > 0``, so the barrier
  ``h_j = sdf(x_l,j) - margin - l`` (the car inflated by ``l`` as well: ``|P - P_l| = l``,
  so ``h_j >= 0`` keeps ``sdf(P) >= margin``) has relative degree one in both inputs, and
  the row is ``-(J^T n_j)^T u <= c h_j - n_j^T v_j``. With ``l = sqrt(r_omega)`` (the
  default) ``J R^{-1/2}`` is the rotation ``Rot(Theta)``: the look-ahead point moves like a
  single integrator driven by the scaled input ``w`` with ``|P_l_dot| = |w| <= u_max``, and
  the oracle is exactly the single integrator's on ``P_l``. The nominal input drives ``P_l``
  towards the goal at ``u_max`` (``u_nom = J^{-1} u_max e_goal``).

* **Double integrator** (``Pdot = W``, ``Wdot = a``): ``h_j = sdf(x_j) - margin`` has
  relative degree two (``a`` first appears in ``hddot``), so a first-order CBF row would not
  contain the input. The oracle uses the exponential / high-order CBF (Nguyen and Sreenath
  2016; Xiao and Belta 2019) ``psi_j = hdot_j + c h_j >= 0`` with ``psi_j_dot + c psi_j >= 0``:

      hdot_j  = n_j^T r_j,    r_j = W - v_j  (relative velocity),
      hddot_j = r_j^T H_j r_j + n_j^T a,     H_j the Hessian of the sdf (by ``jax.jvp`` of its gradient),

  i.e. the row ``-n_j^T a <= r_j^T H_j r_j + 2 c hdot_j + c^2 h_j``. ``psi_j`` is what
  ``info.h`` reports (so that the CBF-violation metric, ``h_{k+1} >= (1 - c dt) h_k``, checks
  the condition that the oracle actually imposes); ``psi_j >= 0`` bounds the closing speed
  by ``c h_j``, which builds the braking distance into the barrier. With ``|a| <= u_max``
  the rows can still be infeasible where braking is no longer possible; ``feasible`` says
  so. The nominal input tracks the velocity ``speed`` towards the goal,
  ``a_nom = gain (speed e_goal - W)``.

``info.V`` is the true signed distance of the agent's *position* in every case.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.compose.composer import ComposeInfo
from hjb_jax.compose.frames import rot, rotate, to_element_frame
from hjb_jax.element.robots import DoubleIntegrator, Robot, SingleIntegrator, Unicycle
from hjb_jax.qcqp import exact as qcqp

__all__ = ["Oracle", "make_oracle", "oracle_step"]

_ROBOTS = (SingleIntegrator, Unicycle, DoubleIntegrator)


class Oracle(eqx.Module):
    """Model-based CLF-CBF QP controller (a pytree).

    Attributes:
        shape: the obstacles' shape (one shape, shared; element frame).
        headings: (J,) obstacle headings.
        velocities: (J, 2) true world velocities.
        c: (J,) CBF rates (the double integrator's ``psi`` rate, and ``h``'s in ``psi``).
        margin: () safety margin added to the collision distance (agent radius included).
        goal_position: (2,).
        u_max: () input bound, ``u^T R u <= u_max^2``.
        sensing_radius: () obstacles farther than this (centre distance) are ignored.
        robot: the agent's robot (its true dynamics).
        lookahead: () the unicycle's look-ahead distance ``l`` (None for the others).
        speed: () the double integrator's nominal cruise speed (None for the others).
        gain: () the double integrator's nominal velocity-tracking gain (None for the others).
    """

    shape: eqx.Module
    headings: Float[Array, " J"]
    velocities: Float[Array, "J 2"]
    c: Float[Array, " J"]
    margin: Float[Array, ""]
    goal_position: Float[Array, " 2"]
    u_max: Float[Array, ""]
    sensing_radius: Float[Array, ""]
    robot: Robot = eqx.field(default_factory=SingleIntegrator)
    lookahead: Float[Array, ""] | None = None
    speed: Float[Array, ""] | None = None
    gain: Float[Array, ""] | None = None

    def step(self, agent_state: Float[ArrayLike, " n"], element_positions: Float[ArrayLike, "J 2"]):
        """:func:`oracle_step` as a method (the controller interface of ``scenarios``)."""
        return oracle_step(self, agent_state, element_positions)


def make_oracle(scene, c: float = 1.0, margin: float = 0.05, sensing_radius: float = float("inf"), *,
                lookahead: float | None = None, speed: float = 1.0, gain: float = 1.0) -> Oracle:
    """The oracle for a :class:`hjb_jax.scenarios.street.Scene` and its robot (``scene.robot``);
    ``margin`` is added to the agent radius.

    Args:
        lookahead: the unicycle's look-ahead distance ``l > 0``; default ``sqrt(r_omega)``
            (the look-ahead point then moves at ``|R^{1/2} u|``, see the module docstring).
        speed: the double integrator's nominal cruise speed, > 0.
        gain: the double integrator's velocity-tracking gain (1/s), > 0.

    Raises:
        ValueError: a robot the oracle has no barrier for (a user-defined one), or a bad option.
    """
    f32 = jnp.float32
    J = scene.n_cars
    robot = getattr(scene, "robot", SingleIntegrator())
    if type(robot) not in _ROBOTS:
        raise ValueError(f"robot: the oracle has barriers for {', '.join(r.name for r in _ROBOTS)} "
                         f"(got {robot.name!r})")
    if lookahead is None:
        lookahead = math.sqrt(float(robot.r_omega)) if isinstance(robot, Unicycle) else 0.3
    for name, v in (("lookahead", lookahead), ("speed", speed), ("gain", gain)):
        if not (math.isfinite(float(v)) and float(v) > 0):
            raise ValueError(f"{name} must be > 0 (got {v})")
    return Oracle(shape=scene.car_shape, headings=scene.headings, velocities=scene.velocities,
                  c=jnp.broadcast_to(jnp.asarray(c, f32), (J,)),
                  margin=f32(float(scene.agent_radius) + margin),
                  goal_position=scene.goal_position, u_max=scene.u_max,
                  sensing_radius=f32(sensing_radius), robot=robot,
                  lookahead=f32(lookahead) if isinstance(robot, Unicycle) else None,
                  speed=f32(speed) if isinstance(robot, DoubleIntegrator) else None,
                  gain=f32(gain) if isinstance(robot, DoubleIntegrator) else None)


def _solve_scaled(robot: Robot, u_nom, G, rhs, u_max):
    """Eq. (12) with the robot's ``R``: solved in ``w = R^{1/2} u``, returned in ``u``."""
    if type(robot).R is Robot.R:  # R = I
        return qcqp.solve(u_nom, G, rhs, u_max)
    Gw = jax.vmap(robot.unscale_input)(G)  # R^{-1/2} g: exact for a diagonal R (the unicycle's)
    sol = qcqp.solve(robot.scale_input(u_nom), Gw, rhs, u_max)
    return sol._replace(u=robot.unscale_input(sol.u))


def _barrier(oracle: Oracle, point, pos):
    """sdf at ``point`` (2,) for every car, the world normals and the element-frame states."""
    x = to_element_frame(point, pos, oracle.headings)
    d = oracle.shape.sdf(x)
    n = jnp.einsum("nij,nj->ni", rot(oracle.headings), oracle.shape.grad_distance(x))
    return x, d, n


def oracle_step(oracle: Oracle, agent_state, element_positions):
    """One oracle step; same outputs as :func:`hjb_jax.compose.composer.compose_step` (with
    ``info.V`` the true signed distances of the agent's position). Pure: jit and vmap it.

    ``agent_state`` is the robot's world state, (robot.state_dim,)."""
    robot = oracle.robot
    s = jnp.asarray(agent_state, jnp.float32)
    if s.shape != (int(robot.state_dim),):
        raise ValueError(f"agent_state: robot {robot.name!r} has a world state of shape "
                         f"({robot.state_dim},) (got shape {s.shape})")
    pos = jnp.asarray(element_positions, jnp.float32)
    if isinstance(robot, Unicycle):
        return _unicycle_step(oracle, s, pos)
    if isinstance(robot, DoubleIntegrator):
        return _double_integrator_step(oracle, s, pos)
    return _single_integrator_step(oracle, s, pos)


def _finish(oracle, u_nom, G, rhs, d, h, active, s, pos):
    sol = _solve_scaled(oracle.robot, u_nom, G, rhs, oracle.u_max)
    # As in compose_step (issue 8): a NaN/inf position makes every row inactive (the
    # distance test fails), so flag the step instead of reporting it feasible.
    inputs_ok = jnp.all(jnp.isfinite(s)) & jnp.all(jnp.isfinite(pos))
    info = ComposeInfo(V=d, h=jnp.where(active, h, 0.0), active=active, G=G, rhs=rhs,
                       u_goal=u_nom, feasible=sol.feasible & inputs_ok, violation=sol.violation,
                       deadlock=jnp.zeros((), bool))
    return sol.u, info


def _single_integrator_step(oracle, agent_pos, pos):
    x, d, n = _barrier(oracle, agent_pos, pos)
    h = d - oracle.margin
    active = jnp.linalg.norm(x, axis=-1) <= oracle.sensing_radius
    G = jnp.where(active[:, None], -n, 0.0)
    rhs = jnp.where(active, oracle.c * h - jnp.sum(n * oracle.velocities, -1), 1.0)
    to_goal = oracle.goal_position - agent_pos
    dist = jnp.linalg.norm(to_goal)
    u_nom = oracle.u_max * to_goal / jnp.maximum(dist, 1e-9)
    return _finish(oracle, u_nom, G, rhs, d, h, active, agent_pos, pos)


def _unicycle_step(oracle, s, pos):
    th, ell = s[2], oracle.lookahead
    e = jnp.stack([jnp.cos(th), jnp.sin(th)])
    point = s[:2] + ell * e
    x, d_l, n = _barrier(oracle, point, pos)
    h = d_l - oracle.margin - ell
    active = jnp.linalg.norm(x, axis=-1) <= oracle.sensing_radius
    # P_l_dot = J u, J = [e, l e_perp]: rows J^T n = (n . e, l n . e_perp)
    e_perp = jnp.stack([-e[1], e[0]])
    Jn = jnp.stack([n @ e, ell * (n @ e_perp)], -1)
    G = jnp.where(active[:, None], -Jn, 0.0)
    rhs = jnp.where(active, oracle.c * h - jnp.sum(n * oracle.velocities, -1), 1.0)
    to_goal = oracle.goal_position - point
    p_dot = oracle.u_max * to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-9)
    u_nom = jnp.stack([e @ p_dot, (e_perp @ p_dot) / ell])  # J^{-1} p_dot
    d = oracle.shape.sdf(to_element_frame(s[:2], pos, oracle.headings))
    return _finish(oracle, u_nom, G, rhs, d, h, active, s, pos)


def _double_integrator_step(oracle, s, pos):
    p, w = s[:2], s[2:4]
    x, d, n = _barrier(oracle, p, pos)
    h = d - oracle.margin
    r = w[None] - oracle.velocities  # (J, 2) relative velocity, world
    r_loc = rotate(-oracle.headings, r)
    n_loc, dn_loc = jax.jvp(oracle.shape.grad_distance, (x,), (r_loc,))  # d/dt grad sdf, element frame
    curv = jnp.sum(r_loc * dn_loc, -1)  # r^T H r
    hdot = jnp.sum(n_loc * r_loc, -1)
    c = oracle.c
    psi = hdot + c * h
    active = jnp.linalg.norm(x, axis=-1) <= oracle.sensing_radius
    G = jnp.where(active[:, None], -n, 0.0)
    rhs = jnp.where(active, curv + 2.0 * c * hdot + c * c * h, 1.0)
    to_goal = oracle.goal_position - p
    v_des = oracle.speed * to_goal / jnp.maximum(jnp.linalg.norm(to_goal), 1e-9)
    u_nom = oracle.gain * (v_des - w)
    return _finish(oracle, u_nom, G, rhs, d, psi, active, s, pos)
