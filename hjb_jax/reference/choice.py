"""Which reference a trained primitive is measured against: one rule for every learner."""

from __future__ import annotations

from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array

from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import Shape
from hjb_jax.element.robots import Robot, SingleIntegrator
from hjb_jax.reference.exact import evaluation_grid, reference

N_EXTRA = 16  # headings, or relative velocities, per evaluation position of a robot with d > 2


class Reference(NamedTuple):
    """A reference solution ``fn: x (N, n) -> (V (N,), u (N, m))`` and its method's name.

    ``robot`` is ``None`` for the single integrator's 2-D references; for any other robot the
    states are its relative states and ``u`` its own inputs."""

    name: str
    fn: Callable[[Array], tuple[Array, Array]]
    robot: Robot | None = None
    speed_max: float = 1.5

    def on_grid(self, shape: Shape, radius: float, spacing: float = 0.1):
        """``(states (N, n), V_ref (N,), u_ref (N, m))`` on the evaluation disc outside the element:
        the 2-D lattice of ``spacing``, and for a robot with more coordinates each position with
        :data:`N_EXTRA` headings (evenly spaced, half a step off the axes) or relative velocities (a
        fixed spiral filling the ball ``|w| <= speed_max``)."""
        grid = evaluation_states(shape, radius, spacing, self.robot, self.speed_max)
        V, u = self.fn(grid)
        return grid, V, u


def evaluation_headings(n: int = N_EXTRA) -> np.ndarray:
    """``n`` evenly spaced headings, ``-pi + 2 pi (k + 1/2) / n``: half a step off the axes.

    A heading perpendicular to an axis-aligned face is a tie of the forward and the reverse option,
    where u* is not unique (MATH.md section 8: reversing is allowed) and any reference's policy
    there is an arbitrary pick. On the headings ``-pi + 2 pi k / 16`` the grid reference at 32 and
    at 64 heading nodes agreed to a policy cosine of only 0.938 (static 4x2 rectangle); half a step
    off, 0.982 (random headings: 0.985)."""
    return -np.pi + 2 * np.pi * (np.arange(n) + 0.5) / n


def evaluation_states(shape: Shape, radius: float, spacing: float = 0.1, robot: Robot | None = None,
                      speed_max: float = 1.5) -> Array:
    """The evaluation states of :meth:`Reference.on_grid`, (N, n). Not jittable."""
    pos = np.asarray(evaluation_grid(shape, radius, spacing=spacing))
    if robot is None or robot.state_dim == 2:
        return jnp.asarray(pos)
    extra = robot.periodic[2:]
    k = np.arange(N_EXTRA)
    if all(extra):
        rest = np.stack([evaluation_headings()] * len(extra), -1)
    elif len(extra) == 2 and not any(extra):  # a relative velocity: a sunflower spiral in the ball
        r = speed_max * np.sqrt((k + 0.5) / N_EXTRA)
        a = k * np.pi * (3 - np.sqrt(5))
        rest = np.stack([r * np.cos(a), r * np.sin(a)], -1)
    else:
        raise ValueError(f"evaluation_states: no evaluation set for the coordinates {robot.periodic} of "
                         f"robot {robot.name!r}")
    states = np.concatenate([np.c_[pos, np.broadcast_to(e, (len(pos), len(e)))] for e in rest])
    return jnp.asarray(states, jnp.float32)


def choose_reference(shape: Shape, velocity, cost: Cost, discount, method: str = "auto",
                     robot: Robot | None = None, speed_max: float = 1.5) -> Reference | None:
    """The reference for an element task, or ``None`` where none applies.

    The exact and grid references of MATH.md section 4 solve the standard cost
    (``R = I``, ``u_c = 0``) with ``q > 0``; any other cost, or ``method="none"``,
    has none. ``method`` is ``auto`` (the exact closed form where one exists) or
    any method of :func:`hjb_jax.reference.exact.reference`.

    For a robot other than the single integrator the reference is the d-dimensional grid
    solver (``hjb_jax.reference.grid_nd``, method ``grid_nd``) for the robot's own cost
    (``R`` the robot's, ``u_c = 0``, ``q > 0``); ``method`` must then be ``auto`` or ``grid``.
    """
    if robot is not None and not isinstance(robot, SingleIntegrator):
        return _robot_reference(shape, velocity, cost, discount, method, robot, speed_max)
    if method == "none" or not cost.is_standard or float(cost.q) <= 0:
        return None
    fn, name = reference(shape, np.asarray(velocity, float), float(cost.q), float(discount), method=method)
    return Reference(name, fn)


def _robot_reference(shape, velocity, cost, discount, method, robot, speed_max):
    from hjb_jax.reference.grid_nd import default_axes, grid_solve_nd

    standard = bool(jnp.allclose(cost.R, robot.R) and jnp.allclose(cost.u_c, 0.0))
    if method == "none" or not standard or float(cost.q) <= 0:
        return None
    if method not in ("auto", "grid"):
        raise ValueError(f"reference={method} has no {robot.name} solver (auto or grid: the d-D grid)")
    # The 4-D grid at the 3-D one's spacing would hold 475,000 nodes (5 GB of landing stencils):
    # 41 positions and 11 speeds per axis keep it at 203,000 (2 GB).
    extra = dict(n=41, n_speed=11) if robot.state_dim > 3 else {}
    axes = default_axes(robot, speed_max=float(speed_max), **extra)
    sol = grid_solve_nd(robot, shape, np.asarray(velocity, np.float32), float(cost.q), float(discount), axes=axes)
    if not bool(sol.converged):
        import warnings

        warnings.warn(f"the {robot.name} grid reference did not converge (residual {float(sol.residual):.2e}): "
                      "its figures are approximate", stacklevel=3)
    return Reference("grid_nd", lambda x: (sol.value(x), sol.policy(x)), robot, float(speed_max))
