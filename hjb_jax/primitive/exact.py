"""An *exact* primitive: a :class:`Primitive` whose V and u* are the reference solutions.

The composer's guarantees (forward invariance of the safe set, MATH.md section 5)
are theorems for the true value function. Tests and the closed-loop fuzz
(``experiments/fuzz.py``) therefore run the composer on primitives whose model is
the closed form of MATH.md section 4 instead of a fit:

    prim = exact_primitive(Rectangle(4.0, 2.0), velocity=(0.8, 0.0), kind="obstacle")
    V, u = prim.model.value_policy(x)      # x (N, 2) -> (N,), (N, 2)

Setting of those formulas: ``R = I``, ``u_c = 0``, constant ``q > 0``, relative
dynamics ``xdot = u - v``; then ``u* = -grad V`` (Eq. (5)).

:class:`ExactModel` is an ``eqx.Module`` whose shape, velocity, q and discount
are traced leaves, so a batch of scenes with different sizes and speeds shares
one compiled program (``eqx.filter_jit`` / ``jax.vmap`` over the
:class:`hjb_jax.compose.composer.Composer` pytree). The formula is chosen by the
static field ``method``.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import Shape
from hjb_jax.models.base import ValueModel
from hjb_jax.primitive.core import Primitive
from hjb_jax.reference import exact as ref

__all__ = ["METHODS", "ExactModel", "exact_primitive"]

METHODS = ("exact_static", "exact_moving", "semi_analytic")


class ExactModel(ValueModel):
    """V and u* of MATH.md section 4 in the element frame, jittable (a ``ValueModel``).

    Attributes:
        shape: element set ``S`` (a pytree: its sizes are traced).
        velocity: (2,) element velocity ``v``.
        q: () running cost, > 0.
        discount: () lambda >= 0.
        method: static; ``"exact_static"`` (Eq. (8): ignores ``velocity``, any
            lambda), ``"exact_moving"`` (Eq. (9): any ``v``, ignores ``discount``,
            i.e. lambda = 0) or ``"semi_analytic"`` (any ``v`` and lambda; a 1-D
            search per point: measured 20x slower than Eq. (9) on 256 points, 2-core
            CPU). See :mod:`hjb_jax.reference.exact`.
    """

    shape: Shape
    velocity: Float[Array, " 2"]
    q: Float[Array, ""]
    discount: Float[Array, ""]
    method: str = eqx.field(static=True, default="exact_moving")

    def value_policy(self, x: Float[Array, "N 2"]) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
        """``(V (N,), u* (N, 2))`` at points ``x`` (N, 2); ``V = 0``, ``u* = 0`` inside ``S``."""
        if self.method == "exact_static":
            return ref.exact_static(self.shape, self.q, self.discount, x)
        if self.method == "exact_moving":
            return ref.exact_moving(self.shape, self.velocity, self.q, x)
        return ref.semi_analytic(self.shape, self.velocity, self.q, self.discount, x)

    def value(self, x: Float[Array, "N 2"]) -> Float[Array, " N"]:
        """V: (N, 2) -> (N,)."""
        return self.value_policy(x)[0]

    def policy(self, x: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
        """u*: (N, 2) -> (N, 2)."""
        return self.value_policy(x)[1]

    def grad_value(self, x: Float[Array, "N 2"]) -> Float[Array, "N 2"]:
        """grad V = -u* (Eq. (5) with ``R = I``, ``u_c = 0``): (N, 2) -> (N, 2). Where V has
        a kink (equidistant points) this is one of the one-sided gradients."""
        return -self.policy(x)

    def value1(self, x: Float[Array, " 2"]) -> Float[Array, ""]:
        """V at one point: (2,) -> ()."""
        return self.value(x[None])[0]

    def policy1(self, x: Float[Array, " 2"]) -> Float[Array, " 2"]:
        """u* at one point: (2,) -> (2,)."""
        return self.policy(x[None])[0]


def exact_primitive(
    shape: Shape,
    velocity: Float[ArrayLike, " 2"] = (0.0, 0.0),
    q: float = 0.5,
    discount: float = 0.0,
    *,
    domain_radius: float = 5.5,
    u_max: float = 1.0,
    kind: str = "element",
    method: str = "auto",
) -> Primitive:
    """A :class:`Primitive` for ``shape`` moving at ``velocity`` whose model is :class:`ExactModel`.

    Args:
        shape: the element set (``Rectangle``, ``Circle`` or ``Polygon``).
        velocity: (2,) element velocity in its own frame.
        q: running cost, > 0 (``Cost(q)``: ``R = I``, ``u_c = 0``).
        discount: lambda >= 0.
        domain_radius: the trusted disc (the composer gates obstacles on it).
        u_max: deployment input bound.
        kind: ``"goal"``, ``"obstacle"`` or ``"element"``.
        method: ``"auto"`` picks as :func:`hjb_jax.reference.exact.reference` does:
            ``"exact_static"`` if ``velocity == 0``, else ``"exact_moving"`` if
            ``discount == 0``, else ``"semi_analytic"``. Name ``"exact_moving"``
            to keep the velocity a live leaf at ``v = 0`` (e.g. to set speeds per
            scene with ``eqx.tree_at`` afterwards, as ``experiments/fuzz.py`` does).

    Returns:
        The primitive (all numbers float32 arrays; not jitted itself: it reads
        ``velocity`` and ``discount`` to pick the method).

    Raises:
        ValueError: ``q <= 0``, ``discount < 0``, an unknown ``method``, or a method
            whose formula does not hold for the given velocity or discount.
    """
    v = np.asarray(velocity, dtype=float)
    if v.shape != (2,) or not np.all(np.isfinite(v)):
        raise ValueError(f"velocity must be a finite pair (got {velocity!r})")
    if not (np.isfinite(q) and q > 0):
        raise ValueError(f"q must be > 0 (got {q!r})")
    if not (np.isfinite(discount) and discount >= 0):
        raise ValueError(f"discount must be >= 0 (got {discount!r})")
    if method == "auto":
        method = "exact_static" if not np.any(v) else "exact_moving" if discount == 0 else "semi_analytic"
    if method not in METHODS:
        raise ValueError(f"method must be 'auto' or one of {', '.join(METHODS)} (got {method!r})")
    if method == "exact_static" and np.any(v):
        raise ValueError(f"method='exact_static' (Eq. (8)) needs velocity == 0 (got {v.tolist()})")
    if method == "exact_moving" and discount != 0:
        raise ValueError(f"method='exact_moving' (Eq. (9)) needs discount == 0 (got {discount})")
    f32 = jnp.float32
    vel = jnp.asarray(v, f32)
    model = ExactModel(shape, vel, f32(q), f32(discount), method=method)
    return Primitive(model=model, shape=shape, velocity=vel, cost=Cost(q), discount=f32(discount),
                     domain_radius=f32(domain_radius), u_max=f32(u_max), kind=kind)

