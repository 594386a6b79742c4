"""A *grid* primitive: a :class:`Primitive` whose V and u* are a d-dimensional grid HJB solution.

For the robots of ``hjb_jax.element.robots`` beyond the single integrator no closed form
exists (MATH.md section 8), so the composer's tests and the closed loop for the unicycle and
the double integrator run on primitives whose model is the semi-Lagrangian reference of
``hjb_jax.reference.grid_nd`` instead of a fit:

    prim = grid_primitive(Unicycle(0.1), Circle(1.0), q=0.5, discount=0.1,
                          axes=default_axes(Unicycle(0.1), extent=5.0, n=27, n_theta=16))
    V, u = prim.model.value_policy(x)      # x (N, 3) -> (N,), (N, 2), element frame

:class:`GridModel` is a ``ValueModel`` over the robot's relative state: ``V`` by multilinear
interpolation of the grid values, ``grad V`` by interpolating the grid's central
differences, ``u* = -R^{-1} g^T grad V`` (Eq. (5)). Its arrays are traced leaves (a second
grid of the same axes does not recompile); the axes are static. It is a reference, not a
learned model: nothing trains it (``trainable`` selects no leaf).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import Shape
from hjb_jax.element.robots import Robot
from hjb_jax.models.base import ValueModel
from hjb_jax.primitive.core import Primitive
from hjb_jax.reference.grid_nd import Axis, GridNDSolution, grid_solve_nd

__all__ = ["GridModel", "grid_primitive"]


class GridModel(ValueModel):
    """V and u* of a :class:`~hjb_jax.reference.grid_nd.GridNDSolution` (a ``ValueModel``).

    Attributes:
        solution: the solved grid (values, gradient field, robot, shape, axes).
    """

    solution: GridNDSolution

    @property
    def state_dim(self) -> int:
        return len(self.solution.axes)

    def value_policy(self, x: Float[Array, "N d"]) -> tuple[Float[Array, " N"], Float[Array, "N m"]]:
        """``(V (N,), u* (N, m))`` at relative states ``x`` (N, d); 0 where the position is in ``S``."""
        return self.solution.value(x), self.solution.policy(x)

    def value(self, x: Float[Array, "N d"]) -> Float[Array, " N"]:
        """V: (N, d) -> (N,)."""
        return self.solution.value(x)

    def policy(self, x: Float[Array, "N d"]) -> Float[Array, "N m"]:
        """u*: (N, d) -> (N, m), in the element frame."""
        return self.solution.policy(x)

    def grad_value(self, x: Float[Array, "N d"]) -> Float[Array, "N d"]:
        """The interpolated central-difference ``grad V``: (N, d) -> (N, d)."""
        return self.solution.gradient(x)

    def value1(self, x: Float[Array, " d"]) -> Float[Array, ""]:
        return self.value(x[None])[0]

    def policy1(self, x: Float[Array, " d"]) -> Float[Array, " m"]:
        return self.policy(x[None])[0]

    def trainable(self):
        """Nothing: a reference is not trained."""
        return jax.tree.map(lambda _: False, self)


def grid_primitive(robot: Robot, shape: Shape, velocity: Float[ArrayLike, " 2"] = (0.0, 0.0), q: float = 0.5,
                   discount: float = 0.1, *, axes: tuple[Axis, ...] | None = None, domain_radius: float | None = None,
                   u_max: float = 1.0, kind: str = "element", **solve_options) -> Primitive:
    """Solve the element HJB for ``robot`` on a grid and wrap it as a :class:`Primitive`.

    Args:
        robot: the robot (its ``R`` is the cost's input weight: ``C = 1/2 u^T R u + q``).
        shape: the element set ``S``.
        velocity: (2,) element velocity in its own frame.
        q: running cost, > 0; discount: lambda >= 0 (> 0 keeps V finite off reachable nodes).
        axes: the grid (default ``grid_nd.default_axes(robot)``: fine, slow; pass a coarse one).
        domain_radius: the trusted disc; default the grid's position half-extent minus one cell
            (interpolation clamps to the edge beyond it).
        u_max: deployment input bound.
        kind: ``"goal"``, ``"obstacle"`` or ``"element"``.
        **solve_options: passed to :func:`~hjb_jax.reference.grid_nd.grid_solve_nd`.

    Raises:
        ValueError: ``q <= 0`` or ``discount < 0``, or the grid solve did not converge.
    """
    if not (np.isfinite(q) and q > 0):
        raise ValueError(f"q must be > 0 (got {q!r})")
    if not (np.isfinite(discount) and discount >= 0):
        raise ValueError(f"discount must be >= 0 (got {discount!r})")
    f32 = jnp.float32
    vel = jnp.asarray(velocity, f32)
    sol = grid_solve_nd(robot, shape, vel, q, discount, axes=axes, **solve_options)
    if not bool(sol.converged):
        raise ValueError(f"grid_primitive: the grid solve did not converge (residual {float(sol.residual):.3g} "
                         f"after {int(sol.iterations)} sweeps)")
    if domain_radius is None:
        a0, a1 = sol.axes[0], sol.axes[1]
        domain_radius = min(-a0.lo, a0.hi, -a1.lo, a1.hi) - max(a0.spacing, a1.spacing)
    m = int(robot.input_dim)
    cost = Cost(q, R=np.asarray(robot.R), m=m)
    return Primitive(model=GridModel(sol), shape=shape, velocity=vel, cost=cost, discount=f32(discount),
                     domain_radius=f32(domain_radius), u_max=f32(u_max), kind=kind, robot=robot)
