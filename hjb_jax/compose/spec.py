"""The description of one scene element (a primitive, its pose and world velocity), checked once."""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax.numpy as jnp
import numpy as np

from hjb_jax.checks import check_pair
from hjb_jax.compose.family import SpeedFamily
from hjb_jax.element.robots import SingleIntegrator
from hjb_jax.models.base import ValueModel
from hjb_jax.primitive.core import Primitive

__all__ = ["ElementSpec"]


def _drift_reads_velocity(robot) -> bool:
    """Whether ``robot.f(x, v_elem)`` depends on the element's velocity (checked on two states)."""
    if type(robot) is SingleIntegrator:  # f = -v_elem (the common case, without the eager evaluations)
        return True
    rng = np.random.default_rng(0)
    for _ in range(2):
        x = jnp.asarray(rng.normal(size=int(robot.state_dim)), jnp.float32)
        f0 = np.asarray(robot.f(x, jnp.zeros(2, jnp.float32)))
        f1 = np.asarray(robot.f(x, jnp.asarray([0.7, -0.4], jnp.float32)))
        if not np.array_equal(f0, f1):
            return True
    return False


@dataclass(frozen=True)
class ElementSpec:
    """One element of a scene; validated on construction (plain Python, not a pytree).

    Attributes:
        primitive: the trained element (its frame, motion, cost and domain), or a
            :class:`hjb_jax.compose.family.SpeedFamily` (one shape at a range of speeds: the
            element's velocity, seen in its frame, must be ``(s, 0)`` with ``s`` in the family's
            trained range).
        position: (2,) world position ``p_j`` (initial position, for moving elements).
        heading: ``theta_j`` in radians: the primitive's frame in the world.
        velocity: (2,) constant world-frame velocity. It must equal
            ``Rot(theta_j) primitive.velocity`` within ``tol`` (a primitive is used
            only with the motion it was trained on, MATH.md section 6), unless the
            primitive's robot has a drift that does not read the element's velocity (the
            double integrator: static and moving elements are one task in its relative
            coordinates, MATH.md section 8); the velocity then only enters its relative state.
        role: ``"goal"`` or ``"obstacle"``.
        c: optional CBF rate of this obstacle (overrides the composer's ``c``).
        name: label used in error messages.
        tol: velocity tolerance, absolute plus relative to the speed.
        speed: set on construction for a speed family: the element's speed along its heading.
    """

    primitive: Primitive
    position: tuple = (0.0, 0.0)
    heading: float = 0.0
    velocity: tuple = (0.0, 0.0)
    role: str = "obstacle"
    c: float | None = None
    name: str = ""
    tol: float = 1e-3
    speed: float | None = field(default=None, init=False)

    def __post_init__(self):
        label = self.name or self.role
        if self.role not in ("goal", "obstacle"):
            raise ValueError(f"element '{label}': role must be 'goal' or 'obstacle' (got {self.role!r})")
        if isinstance(self.primitive, SpeedFamily):
            self._check_family(label)
            return
        for f in ("velocity", "value", "policy", "domain_radius", "cost", "discount"):
            if not hasattr(self.primitive, f):
                raise ValueError(f"element '{label}': primitive must be a hjb_jax Primitive "
                                 f"(missing {f!r}; got {type(self.primitive).__name__})")
        if not isinstance(self.primitive.model, ValueModel):
            raise ValueError(f"element '{label}': the primitive's model must implement hjb_jax.models.ValueModel "
                             f"(value, policy, value_policy, prepared; got {type(self.primitive.model).__name__})")
        pos, vel, th = self._pose(label)
        object.__setattr__(self, "position", tuple(pos.tolist()))
        object.__setattr__(self, "velocity", tuple(vel.tolist()))
        object.__setattr__(self, "heading", th)
        if not _drift_reads_velocity(getattr(self.primitive, "robot", SingleIntegrator())):
            return
        trained = np.round(np.asarray(self.primitive.velocity, dtype=float), 6)
        c, s = math.cos(th), math.sin(th)
        local = np.array([c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1]])  # Rot^T v
        err = float(np.linalg.norm(local - trained))
        if err > self.tol * (1.0 + float(np.linalg.norm(trained))):
            hint = ""
            sp_w, sp_t = float(np.linalg.norm(vel)), float(np.linalg.norm(trained))
            if sp_t > 0 and abs(sp_w - sp_t) <= self.tol * (1.0 + sp_t):
                want = math.atan2(vel[1], vel[0]) - math.atan2(trained[1], trained[0])
                want = want % (2 * math.pi)
                want = want - 2 * math.pi if want > math.pi + 1e-9 else want
                hint = f"; heading={want:.6g} would match"
            elif sp_t != sp_w:
                hint = f"; speeds differ ({sp_w:g} vs {sp_t:g}): train a primitive for this motion"
            raise ValueError(
                f"element '{label}': world velocity {vel.tolist()} seen in the element frame "
                f"(heading {th:g} rad) is {(np.round(local, 6) + 0.0).tolist()}, but its primitive was "
                f"trained moving at {trained.tolist()}{hint}")

    def _pose(self, label: str) -> tuple[np.ndarray, np.ndarray, float]:
        """The checked position (2,), velocity (2,) and heading; ``c`` checked too."""
        pos = np.asarray(check_pair(f"element '{label}': position", self.position))
        vel = np.asarray(check_pair(f"element '{label}': velocity", self.velocity))
        th = float(self.heading)
        if not math.isfinite(th):
            raise ValueError(f"element '{label}': heading must be finite (got {self.heading!r})")
        if self.c is not None and not (math.isfinite(float(self.c)) and float(self.c) > 0):
            raise ValueError(f"element '{label}': c must be > 0 (got {self.c!r})")
        return pos, vel, th

    def _check_family(self, label: str) -> None:
        if self.role != "obstacle":
            raise ValueError(f"element '{label}': a speed family is an obstacle (got role {self.role!r})")
        pos, vel, th = self._pose(label)
        c, s = math.cos(th), math.sin(th)
        along, across = c * vel[0] + s * vel[1], -s * vel[0] + c * vel[1]
        if abs(across) > self.tol * (1.0 + abs(along)):
            raise ValueError(f"element '{label}': a speed family's element moves along its heading; velocity "
                             f"{vel.tolist()} has {across:.4g} across heading {th:g} rad")
        self.primitive.check_speed(float(along), name=f"element '{label}'")
        object.__setattr__(self, "position", tuple(pos.tolist()))
        object.__setattr__(self, "velocity", tuple(vel.tolist()))
        object.__setattr__(self, "heading", th)
        object.__setattr__(self, "speed", float(along))
