"""A speed family: one element shape at a range of speeds, as a single obstacle primitive
(issue 17, item 2: a crowd has many speeds).

A :class:`SpeedFamily` is ``K`` primitives of one shape, cost and robot, trained moving along
their own ``+x`` at speeds ``s_1 < ... < s_K``. An element moving at speed ``s`` along its
heading is evaluated by the stated rule

    V(x; s)  = sum_k w_k(s) V_k(x),      u*(x; s) = sum_k w_k(s) u*_k(x),

with ``w_k`` the piecewise-linear hat functions on the trained speeds (``w_k(s_k) = 1``; so
``V(x; s_k) = V_k(x)`` exactly, and between two trained speeds the value is the linear
interpolation of its two neighbours). A speed outside ``[s_1, s_K]`` is refused where the scene
is built (:meth:`SpeedFamily.check_speed`); inside a jitted step it is clamped to the range.
Eq. (9) is smooth in the speed, so the interpolation error falls as the square of the speed
spacing; ``tests/test_field.py`` measures it against the exact moving V at speeds between the
trained ones.

An *exact* family (:func:`exact_family`) has one member whose model is the closed form of
MATH.md section 4 (:class:`hjb_jax.primitive.exact.ExactModel`); it is evaluated at each
element's own speed with Eq. (9) itself, no interpolation (``controller=exact``).

Every member is evaluated on every element of the family each step (``K`` model calls on the
stacked relative states): the cost grows with ``K`` and not with the number of elements.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from hjb_jax.element.robots import robot_to_dict
from hjb_jax.element.shape_io import shape_to_dict
from hjb_jax.primitive.core import Primitive
from hjb_jax.reference import exact as ref

__all__ = ["SpeedFamily", "exact_family", "speed_family"]


class SpeedFamily(eqx.Module):
    """Primitives of one shape at trained speeds ``speeds`` (K,), evaluated at any speed between.

    Attributes:
        members: ``K`` primitives (same shape, cost, discount, robot, u_max), member ``k``
            trained moving at ``(speeds[k], 0)`` in its frame; one member for an exact family.
        speeds: (K,) increasing trained speeds (exact family: ``[s_lo, s_hi]``, the range it serves).
        exact: static; the single member's model is an ``ExactModel`` evaluated at each speed.
    """

    members: tuple[Primitive, ...]
    speeds: Float[Array, " K"]
    exact: bool = eqx.field(static=True, default=False)

    # --- what the composer reads from an obstacle primitive
    @property
    def shape(self):
        return self.members[0].shape

    @property
    def cost(self):
        return self.members[0].cost

    @property
    def discount(self):
        return self.members[0].discount

    @property
    def robot(self):
        return self.members[0].robot

    @property
    def u_max(self):
        return self.members[0].u_max

    @property
    def domain_radius(self):
        """() the smallest trusted disc of the members."""
        r = self.members[0].domain_radius
        for m in self.members[1:]:
            r = jnp.minimum(r, m.domain_radius)
        return r

    @property
    def speed_range(self) -> tuple[float, float]:
        s = np.asarray(self.speeds, float)
        return float(s[0]), float(s[-1])

    def check_speed(self, speed: float, name: str = "element") -> None:
        """Raise ``ValueError`` if ``speed`` lies outside the trained range (a 1e-6 tolerance)."""
        lo, hi = self.speed_range
        if not (math.isfinite(speed) and lo - 1e-6 <= speed <= hi + 1e-6):
            raise ValueError(f"{name}: speed {speed:g} lies outside the speed family's trained range "
                             f"[{lo:g}, {hi:g}]: train a primitive at that speed, or keep speeds in range")

    def weights(self, speed: Float[Array, " N"]) -> Float[Array, "K N"]:
        """(K, N) hat-function weights of each member at ``speed`` (N,) (clamped to the range)."""
        K = self.speeds.shape[0]
        eye = jnp.eye(K, dtype=jnp.float32)
        return jax.vmap(lambda e: jnp.interp(speed, self.speeds, e))(eye)

    def value_policy(self, x: Float[Array, "N 2"], speed: Float[Array, " N"]
                     ) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
        """``V (N,)`` and ``u* (N, 2)`` (element frame) at relative states ``x`` (N, n) of elements
        moving at ``speed`` (N,) along their headings."""
        if self.exact:
            m = self.members[0].model
            lo, hi = self.speeds[0], self.speeds[-1]
            s = jnp.clip(speed, lo, hi)

            def one(xi, si):
                V, u = ref.exact_moving(m.shape, jnp.stack([si, jnp.zeros_like(si)]), m.q, xi[None])
                return V[0], u[0]

            return jax.vmap(one)(x, s)
        w = self.weights(speed)
        V, U = 0.0, 0.0
        for k, mem in enumerate(self.members):
            Vk, Uk = mem.model.value_policy(x)
            V = V + w[k] * Vk
            U = U + w[k][:, None] * Uk
        return V, U

    def row_correction(self, x: Float[Array, "N n"], speed: Float[Array, " N"]) -> Float[Array, " N"]:
        """(N,) <= 0: the members' stored row corrections (``Primitive.row_correction``, what
        ``row_residual=true`` adds to a row) with the value's hat weights at ``speed``. It carries
        each member's learned residual, not the interpolation's own (second order in the speed
        spacing; ``tests/test_field.py`` measures the interpolated V against Eq. (9))."""
        w = self.weights(speed)
        out = jnp.zeros(x.shape[0], jnp.float32)
        for k, mem in enumerate(self.members):
            out = out + w[k] * mem.row_correction(x)
        return out

    def prepared(self) -> SpeedFamily:
        """Members in the form fastest to evaluate every step (``ValueModel.prepared``)."""
        return eqx.tree_at(lambda f: f.members, self,
                           tuple(eqx.tree_at(lambda t: t.model, m, m.model.prepared()) for m in self.members))


def _summary(p: Primitive) -> str:
    """What members of one family must share, as a comparable string."""
    import json

    d = {"shape": shape_to_dict(p.shape), "robot": robot_to_dict(p.robot),
         "q": float(p.cost.q), "R": np.asarray(p.cost.R, float).round(6).tolist(),
         "u_c": np.asarray(p.cost.u_c, float).round(6).tolist(), "discount": round(float(p.discount), 6),
         "u_max": round(float(p.u_max), 6)}
    return json.dumps(d, sort_keys=True, default=lambda o: np.asarray(o, float).round(6).tolist())


def speed_family(members: Sequence[Primitive], name: str = "family") -> SpeedFamily:
    """A :class:`SpeedFamily` of trained primitives (any order; sorted by speed). Not jittable.

    Raises:
        ValueError: no member; a member not moving along its own ``+x`` (``velocity = (s, 0)``,
            ``s > 0``); two members at one speed; members of different shapes, robots, costs,
            discounts or ``u_max`` (each error names the member by its index).
    """
    members = list(members)
    if not members:
        raise ValueError(f"{name}: a speed family needs at least one primitive")
    speeds = []
    for i, p in enumerate(members):
        if not isinstance(p, Primitive):
            raise ValueError(f"{name}[{i}]: not a hjb_jax Primitive (got {type(p).__name__})")
        v = np.asarray(p.velocity, float)
        if not (abs(v[1]) <= 1e-6 and v[0] > 0):
            raise ValueError(f"{name}[{i}]: a speed family's primitives move along their own +x "
                             f"(velocity [s, 0], s > 0); got velocity {v.tolist()}")
        speeds.append(float(v[0]))
    ref0 = _summary(members[0])
    for i, p in enumerate(members[1:], 1):
        if _summary(p) != ref0:
            raise ValueError(f"{name}[{i}]: its shape, robot, cost, discount or u_max differs from "
                             f"{name}[0]'s; a speed family is one element at several speeds")
    order = np.argsort(speeds)
    s = np.asarray(speeds)[order]
    if np.any(np.diff(s) <= 1e-6):
        raise ValueError(f"{name}: two primitives were trained at the same speed (speeds {s.tolist()})")
    return SpeedFamily(members=tuple(members[i] for i in order), speeds=jnp.asarray(s, jnp.float32))


def exact_family(shape, speed_range: tuple[float, float], q: float = 0.5, *, domain_radius: float = 5.5,
                 u_max: float = 1.0) -> SpeedFamily:
    """The exact family of ``shape`` (Eq. (9) at each element's own speed) over ``speed_range``."""
    from hjb_jax.primitive.exact import exact_primitive

    lo, hi = (float(v) for v in speed_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 < lo <= hi):
        raise ValueError(f"speed_range must be 0 < lo <= hi (got {list(speed_range)})")
    prim = exact_primitive(shape, velocity=(hi, 0.0), q=q, kind="obstacle", domain_radius=domain_radius,
                           u_max=u_max, method="exact_moving")
    return SpeedFamily(members=(prim,), speeds=jnp.asarray([lo, hi], jnp.float32), exact=True)
