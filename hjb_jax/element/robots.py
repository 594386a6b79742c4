"""Robots: the agent's input-affine dynamics relative to one element (MATH.md section 8).

A robot has a world state ``s``, an input ``u`` in R^m and dynamics ``sdot = F(s, u)``.
Relative to element ``j`` (pose ``p_j``, heading ``psi_j``, constant world velocity
``v_j``; the element translates and never turns) the agent's state ``x`` in the
element's frame evolves by Eq. (13) of MATH.md,

    xdot = f(x, v_elem) + g(x) u,        v_elem = Rot(-psi_j) v_j,

in the robot's own input ``u`` mapped into the element frame
(:meth:`Robot.input_to_element_frame`). Three robots follow the table of
MATH.md section 8:

| robot              | ``x``                                          | ``u``                     |
|--------------------|------------------------------------------------|---------------------------|
| SingleIntegrator   | ``Rot(-psi)(P - p)`` in R^2                     | velocity, ``Rot(-psi) u_w``|
| Unicycle           | ``(Rot(-psi)(P - p), wrap(Theta - psi))``       | ``(v, omega)``, any frame |
| DoubleIntegrator   | ``(Rot(-psi)(P - p), Rot(-psi)(W - v_j))``      | accel., ``Rot(-psi) a_w`` |

The world state uses the same layout (``(P,)``, ``(P, Theta)``, ``(P, W)``), so the
periodic coordinates and :meth:`Robot.position` are shared by both.

Every method works on a single state (``x`` of shape ``(n,)``) and is pure JAX:
jit it with the robot as an ordinary argument (dimensions are class constants or
static fields, numbers such as ``r_omega`` are traced leaves, so a second
``Unicycle`` with another ``r_omega`` does not recompile) and batch with ``vmap``.
Only the simulator (the env) and the references may read ``f`` and ``g``; the
learner sees transitions only.

A user-defined robot subclasses :class:`Robot`: it sets ``name``, ``state_dim``,
``input_dim`` and ``periodic`` (class constants or static fields) and implements
``f``, ``g``, ``relative_state`` and ``world_xdot``; it overrides ``R`` and the
input-frame maps when they are not ``I`` and the element rotation.

Layer 1: imports only layer 0 (``hjb_jax.checks``).
"""

from __future__ import annotations

import abc
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.checks import ConfigError, check_positive

__all__ = ["ROBOTS", "DoubleIntegrator", "RelativeDynamics", "Robot", "SingleIntegrator", "Unicycle",
           "robot_from_dict", "robot_from_name", "robot_to_dict", "rotate", "wrap_angle"]


def wrap_angle(a: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """Angles wrapped into ``[-pi, pi)``, same shape (``pi`` maps to ``-pi``)."""
    a = jnp.asarray(a)
    two_pi = 2.0 * np.pi
    w = jnp.mod(a + np.pi, two_pi) - np.pi
    # In float32 ``mod`` can round up to 2 pi for a tiny negative argument.
    return jnp.where(w >= np.pi, w - two_pi, w)


def rotate(angle: Float[ArrayLike, "..."], v: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
    """``Rot(angle) v``, broadcast over leading axes ((2,) for one angle and one 2-vector).

    Written out as multiply-adds, not a matrix product: on CPU each batched ``(n, 2, 2) x (n, 2)``
    product is its own XLA kernel, while this fuses with its neighbours (the composer's step
    latency is set by its kernel count)."""
    v = jnp.asarray(v)
    angle = jnp.asarray(angle, v.dtype)
    c, s = jnp.cos(angle), jnp.sin(angle)
    return jnp.stack([c * v[..., 0] - s * v[..., 1], s * v[..., 0] + c * v[..., 1]], -1)


class Robot(eqx.Module):
    """The robot interface (MATH.md section 8). Subclasses give the dimensions,
    ``f``, ``g``, the relative state and the world dynamics; the rest follows.

    Attributes:
        name: the name ``robot_from_name`` knows it by.
        state_dim: ``n``, the dimension of the (relative and world) state.
        input_dim: ``m``, the dimension of the input.
        periodic: ``n`` flags, True for an angle on ``S^1`` (wrapped to ``[-pi, pi)``).
        reversal: ``(angle_index, speed_index)`` for a robot that drives either way with the same
            cost: turning state coordinate ``angle_index`` by pi and negating input ``speed_index``
            leaves ``f``, ``g u`` and the cost unchanged (``hjb_jax.models.reversal``; the
            unicycle's ``(2, 0)``), or None.
        velocity_input: whether the element's velocity shifts the optimal inputs: True where the
            input sets the robot's velocity (to keep pace with a moving element it must match
            the element's), False where it sets a higher derivative (the double integrator's
            acceleration: a constant element velocity leaves its relative dynamics unchanged).
            The exploration disc grows with the element's speed only when True.
    """

    reversal: ClassVar[tuple[int, int] | None] = None
    velocity_input: ClassVar[bool] = True
    name: eqx.AbstractVar[str]
    state_dim: eqx.AbstractVar[int]
    input_dim: eqx.AbstractVar[int]
    periodic: eqx.AbstractVar[tuple[bool, ...]]

    # -- what a robot must say -------------------------------------------------

    @abc.abstractmethod
    def f(self, x: Float[Array, " n"], v_elem: Float[ArrayLike, " 2"]) -> Float[Array, " n"]:
        """Drift of Eq. (13) in the element frame, (n,); ``v_elem`` (2,) is the
        element's velocity in its own frame."""

    @abc.abstractmethod
    def g(self, x: Float[Array, " n"]) -> Float[Array, "n m"]:
        """Input matrix of Eq. (13), (n, m)."""

    @abc.abstractmethod
    def relative_state(self, world_state: Float[ArrayLike, " n"], elem_pos: Float[ArrayLike, " 2"],
                       elem_heading: Float[ArrayLike, ""],
                       elem_vel_world: Float[ArrayLike, " 2"]) -> Float[Array, " n"]:
        """The agent's state in the frame of an element with position ``elem_pos`` (2,),
        heading ``elem_heading`` () and world velocity ``elem_vel_world`` (2,): (n,)."""

    @abc.abstractmethod
    def world_xdot(self, world_state: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        """World-frame dynamics ``sdot = F(s, u)`` with ``u`` in the robot's input frame, (n,)."""

    # -- defaults a robot may override -----------------------------------------

    @property
    def R(self) -> Float[Array, "m m"]:
        """Input cost weight of ``C = 1/2 u^T R u + q``: ``I`` unless overridden."""
        return jnp.eye(self.input_dim)

    def input_to_element_frame(self, u: Float[ArrayLike, " m"],
                               elem_heading: Float[ArrayLike, ""]) -> Float[Array, " m"]:
        """The robot's input expressed in the element frame: ``Rot(-psi) u``, (m,)."""
        return rotate(-jnp.asarray(elem_heading), u)

    def input_from_element_frame(self, u_elem: Float[ArrayLike, " m"],
                                 elem_heading: Float[ArrayLike, ""]) -> Float[Array, " m"]:
        """Inverse of :meth:`input_to_element_frame`: ``Rot(psi) u_elem``, (m,). This is how
        an element's ``u*_j`` returns to the robot (MATH.md section 6)."""
        return rotate(elem_heading, u_elem)

    def position(self, x: Float[Array, " n"]) -> Float[Array, " 2"]:
        """The relative position (2,) that decides contact: contact is in position only."""
        return x[:2]

    # -- derived ---------------------------------------------------------------

    def element_velocity(self, elem_heading: Float[ArrayLike, ""],
                         elem_vel_world: Float[ArrayLike, " 2"]) -> Float[Array, " 2"]:
        """``v_elem = Rot(-psi) v_j``: the element's velocity in its own frame, (2,)."""
        return rotate(-jnp.asarray(elem_heading), elem_vel_world)

    def xdot(self, x: Float[Array, " n"], u: Float[Array, " m"],
             v_elem: Float[ArrayLike, " 2"]) -> Float[Array, " n"]:
        """Eq. (13): ``f(x, v_elem) + g(x) u``, (n,)."""
        return self.f(x, v_elem) + jnp.einsum("ij,j->i", self.g(x), u)

    def integrate(self, x: Float[Array, " n"], u: Float[Array, " m"], v_elem: Float[ArrayLike, " 2"],
                  dt) -> Float[Array, " n"]:
        """One zero-order-hold step of Eq. (13) by classical RK4, periodic coordinates
        wrapped afterwards, (n,). Exact for the single and double integrators."""
        return self.wrap(_rk4(lambda y: self.xdot(y, u, v_elem), x, dt))

    def world_integrate(self, world_state: Float[Array, " n"], u: Float[Array, " m"], dt) -> Float[Array, " n"]:
        """One zero-order-hold RK4 step of the world dynamics, wrapped, (n,)."""
        return self.wrap(_rk4(lambda y: self.world_xdot(y, u), world_state, dt))

    def wrap(self, x: Float[Array, "... n"]) -> Float[Array, "... n"]:
        """``x`` with its periodic coordinates wrapped to ``[-pi, pi)``; ``x`` itself when
        there are none."""
        if not any(self.periodic):
            return x
        mask = jnp.asarray(self.periodic)
        return jnp.where(mask, wrap_angle(x), x)

    def displacement(self, x_to: Float[Array, "... n"], x_from: Float[Array, "... n"]) -> Float[Array, "... n"]:
        """``x_to - x_from`` with periodic differences wrapped to ``[-pi, pi)``: the step
        a finite-difference ``xdot`` estimate must use, same shape."""
        return self.wrap(x_to - x_from)

    def u_star(self, grad_V: Float[Array, " n"], x: Float[Array, " n"]) -> Float[Array, " m"]:
        """Optimal input of Eq. (5) with ``u_c = 0``: ``-R^{-1} g(x)^T grad V``, (m,)."""
        return -jnp.linalg.solve(self.R, self.g(x).T @ grad_V)

    def running_cost(self, u: Float[Array, " m"], q: Float[ArrayLike, ""]) -> Float[Array, ""]:
        """``C = 1/2 u^T R u + q`` (Eq. (2), ``u_c = 0``), ()."""
        return 0.5 * u @ self.R @ u + q

    def scale_input(self, u: Float[Array, " m"]) -> Float[Array, " m"]:
        """``w = L^T u`` with ``R = L L^T`` (Cholesky; ``R^{1/2} u`` for a diagonal ``R``), so
        ``|w|^2 = u^T R u``: the coordinates the composer works in, (m,)."""
        return jnp.linalg.cholesky(self.R).T @ u

    def unscale_input(self, w: Float[Array, " m"]) -> Float[Array, " m"]:
        """Inverse of :meth:`scale_input`, (m,)."""
        return jax.scipy.linalg.solve_triangular(jnp.linalg.cholesky(self.R).T, w, lower=False)

    def clip_input(self, u: Float[Array, " m"], u_max: Float[ArrayLike, ""]) -> Float[Array, " m"]:
        """``u`` scaled onto the deployment bound ``u^T R u <= u_max^2``, (m,); NaN-free at 0."""
        n = jnp.sqrt(jnp.maximum(u @ self.R @ u, 0.0))
        return u * jnp.minimum(1.0, u_max / jnp.maximum(n, 1e-12))


def _rk4(fun, x, dt):
    """Classical RK4 step of ``xdot = fun(x)`` (the operation order of ``ElementDynamics``)."""
    k1 = fun(x)
    k2 = fun(x + 0.5 * dt * k1)
    k3 = fun(x + 0.5 * dt * k2)
    k4 = fun(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


class SingleIntegrator(Robot):
    """``Pdot = u``; relative state ``x = Rot(-psi)(P - p)`` in R^2, ``f = -v_elem``, ``g = I``,
    ``R = I``. Identical to ``hjb_jax.element.dynamics.ElementDynamics``."""

    name: ClassVar[str] = "single_integrator"
    state_dim: ClassVar[int] = 2
    input_dim: ClassVar[int] = 2
    periodic: ClassVar[tuple[bool, ...]] = (False, False)

    def f(self, x, v_elem):
        return jnp.broadcast_to(-jnp.asarray(v_elem, x.dtype), x.shape)

    def g(self, x):
        return jnp.eye(2, dtype=x.dtype)

    def relative_state(self, world_state, elem_pos, elem_heading, elem_vel_world):
        d = jnp.asarray(world_state) - jnp.asarray(elem_pos)
        return rotate(-jnp.asarray(elem_heading), d)

    def world_xdot(self, world_state, u):
        return jnp.asarray(u, world_state.dtype)


class Unicycle(Robot):
    """``Pdot = v (cos Theta, sin Theta)``, ``Thetadot = omega``; input ``(v, omega)``, the same
    in every frame (reversing, ``v < 0``, is allowed).

    Relative state ``x = (Rot(-psi)(P - p), wrap(Theta - psi))`` in R^2 x S^1 and

        pdot = v (cos th, sin th) - v_elem,    thdot = omega,

    i.e. ``f = (-v_elem, 0)``, ``g = [[cos th, 0], [sin th, 0], [0, 1]]``,
    ``R = diag(1, r_omega)``: ``C = 1/2 (v^2 + r_omega omega^2) + q``.

    Attributes:
        r_omega: () turning cost weight, > 0 (traced: vmappable).
    """

    name: ClassVar[str] = "unicycle"
    state_dim: ClassVar[int] = 3
    input_dim: ClassVar[int] = 2
    periodic: ClassVar[tuple[bool, ...]] = (False, False, True)
    reversal: ClassVar[tuple[int, int] | None] = (2, 0)  # (p, theta + pi) at -v moves as (p, theta) at v
    r_omega: Float[Array, ""]

    def __init__(self, r_omega: Float[ArrayLike, ""] = 0.1):
        if not isinstance(r_omega, jax.core.Tracer):
            a = np.asarray(r_omega, dtype=float)
            if a.ndim == 0:
                check_positive("robot.r_omega", r_omega)
            elif not (np.all(np.isfinite(a)) and np.all(a > 0)):
                raise ConfigError(f"robot.r_omega must be > 0 (got {a.tolist()})")
        self.r_omega = jnp.asarray(r_omega, jnp.float32)

    @property
    def R(self):
        one = jnp.ones_like(self.r_omega)
        return jnp.diag(jnp.stack([one, self.r_omega]))

    def f(self, x, v_elem):
        return jnp.concatenate([-jnp.asarray(v_elem, x.dtype), jnp.zeros(1, x.dtype)])

    def g(self, x):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        z, o = jnp.zeros_like(c), jnp.ones_like(c)
        return jnp.stack([jnp.stack([c, z]), jnp.stack([s, z]), jnp.stack([z, o])])

    def relative_state(self, world_state, elem_pos, elem_heading, elem_vel_world):
        s = jnp.asarray(world_state)
        psi = jnp.asarray(elem_heading, s.dtype)
        p = rotate(-psi, s[:2] - jnp.asarray(elem_pos, s.dtype))
        return jnp.concatenate([p, wrap_angle(s[2:3] - psi)])

    def world_xdot(self, world_state, u):
        th = world_state[2]
        return jnp.stack([u[0] * jnp.cos(th), u[0] * jnp.sin(th), u[1]]).astype(world_state.dtype)

    def input_to_element_frame(self, u, elem_heading):
        return jnp.asarray(u)

    def input_from_element_frame(self, u_elem, elem_heading):
        return jnp.asarray(u_elem)


class DoubleIntegrator(Robot):
    """``Pdot = W``, ``Wdot = a``; input the acceleration. Relative state
    ``x = (p, w) = (Rot(-psi)(P - p_j), Rot(-psi)(W - v_j))`` in R^4 and

        pdot = w,    wdot = a_elem = Rot(-psi) a,

    i.e. ``f = (w, 0)``, ``g = [[0], [I]]``, ``R = I``. The element's velocity does
    not enter ``f``: it only shifts which relative velocities occur.
    """

    name: ClassVar[str] = "double_integrator"
    velocity_input: ClassVar[bool] = False  # the input is an acceleration
    state_dim: ClassVar[int] = 4
    input_dim: ClassVar[int] = 2
    periodic: ClassVar[tuple[bool, ...]] = (False, False, False, False)

    def f(self, x, v_elem):
        return jnp.concatenate([x[2:4], jnp.zeros(2, x.dtype)])

    def g(self, x):
        return jnp.concatenate([jnp.zeros((2, 2), x.dtype), jnp.eye(2, dtype=x.dtype)])

    def relative_state(self, world_state, elem_pos, elem_heading, elem_vel_world):
        s = jnp.asarray(world_state)
        psi = jnp.asarray(elem_heading, s.dtype)
        p = rotate(-psi, s[:2] - jnp.asarray(elem_pos, s.dtype))
        w = rotate(-psi, s[2:4] - jnp.asarray(elem_vel_world, s.dtype))
        return jnp.concatenate([p, w])

    def world_xdot(self, world_state, u):
        return jnp.concatenate([world_state[2:4], jnp.asarray(u, world_state.dtype)])


class RelativeDynamics(eqx.Module):
    """A robot bound to one element velocity, with the interface of
    ``ElementDynamics``: ``f(x)``, ``g(x)``, ``xdot(x, u)``, ``integrate(x, u, dt)``
    on single states (the simulator's view of one element task).

    Attributes:
        robot: the robot.
        velocity: (2,) element velocity in its own frame.
    """

    robot: Robot
    velocity: Float[Array, " 2"]

    def __init__(self, robot: Robot, velocity=(0.0, 0.0)):
        self.robot = robot
        self.velocity = jnp.asarray(velocity, jnp.float32)

    def f(self, x: Float[Array, " n"]) -> Float[Array, " n"]:
        return self.robot.f(x, self.velocity)

    def g(self, x: Float[Array, " n"]) -> Float[Array, "n m"]:
        return self.robot.g(x)

    def xdot(self, x: Float[Array, " n"], u: Float[Array, " m"]) -> Float[Array, " n"]:
        return self.robot.xdot(x, u, self.velocity)

    def integrate(self, x: Float[Array, " n"], u: Float[Array, " m"], dt) -> Float[Array, " n"]:
        return self.robot.integrate(x, u, self.velocity, dt)


ROBOTS: dict[str, type[Robot]] = {
    "single_integrator": SingleIntegrator,
    "unicycle": Unicycle,
    "double_integrator": DoubleIntegrator,
}
_OPTIONS = {"r_omega": 0.1}  # robot.<option>: default; only the robots that take it use it


def robot_from_name(name: str, **options) -> Robot:
    """The robot called ``name`` (``single_integrator``, ``unicycle``, ``double_integrator``).

    Options (``robot.<option>`` in a config): ``r_omega`` (> 0, default 0.1), the
    unicycle's turning cost. An option is checked whichever robot is named (a shared
    config group may always carry it) and used by the robots that take it.
    Raises ``ConfigError`` (a ``ValueError``) naming the field.
    """
    if name not in ROBOTS:
        raise ConfigError(f"robot must be one of {', '.join(ROBOTS)} (got {name!r})")
    unknown = sorted(set(options) - set(_OPTIONS))
    if unknown:
        raise ConfigError(f"robot.{unknown[0]} is not a robot option (options: {', '.join(_OPTIONS)})")
    r_omega = check_positive("robot.r_omega", options.get("r_omega", _OPTIONS["r_omega"]))
    if name == "unicycle":
        return Unicycle(r_omega)
    return ROBOTS[name]()


def robot_to_dict(robot: Robot) -> dict:
    """JSON description of ``robot``: ``{"name": ..., "options": {...}}`` (a primitive stores it).
    A user-defined robot is described by its ``name`` and no options."""
    opts = {}
    if isinstance(robot, Unicycle):
        opts["r_omega"] = float(np.asarray(robot.r_omega))
    return {"name": str(robot.name), "state_dim": int(robot.state_dim), "options": opts}


def robot_from_dict(d: dict | None, robot: Robot | None = None) -> Robot:
    """The robot of :func:`robot_to_dict`'s ``d`` (``None``: a primitive written before robots
    existed, the single integrator). ``robot``, when given, is used instead and must carry the
    same name and state dimension (a user-defined robot is passed this way).
    Raises ``ConfigError`` naming the field."""
    d = {"name": "single_integrator", "state_dim": 2, "options": {}} if d is None else d
    if robot is not None:
        if robot.name != d.get("name") or int(robot.state_dim) != int(d.get("state_dim", robot.state_dim)):
            raise ConfigError(f"robot: the primitive was trained for robot {d.get('name')!r} "
                              f"(state_dim {d.get('state_dim')}); the robot given is {robot.name!r} "
                              f"(state_dim {robot.state_dim})")
        return robot
    if d.get("name") not in ROBOTS:
        raise ConfigError(f"robot: the primitive was trained for robot {d.get('name')!r}, which is not one of "
                          f"{', '.join(ROBOTS)}; pass that robot (an hjb_jax.element.robots.Robot) to load it")
    return robot_from_name(d["name"], **d.get("options", {}))
