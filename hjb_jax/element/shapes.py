"""Element shapes: circles, rectangles and simple polygons as JAX pytrees.

Every shape is an ``eqx.Module`` whose sizes are float array fields, so shapes
can be traced, jitted and vmapped (``eqx.filter_vmap`` over a batch of
rectangles of different sizes, say). All query methods accept points ``x`` of
shape ``(..., 2)`` in the element's own frame and broadcast over the leading
dimensions. Distances are exact Euclidean distances (MATH.md section 4 uses
``d(x)``), including for non-convex polygons.

The constructors do not validate anything, so they work on traced values.
``hjb_jax.element.shape_make.make_shape`` validates concrete numbers and is the
entry point for configs; ``hjb_jax.element.shape_io`` gives the JSON form saved
beside checkpoints.
"""

from __future__ import annotations

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = ["AbstractShape", "Circle", "Polygon", "Rectangle", "Shape"]

_OUTLINE_SIDES = 128


def _float(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _safe_norm(v: Float[Array, "... 2"]) -> Float[Array, " ..."]:
    """|v| with a finite (zero) gradient at v = 0."""
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _normalize(v: Float[Array, "... 2"], fallback: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
    """v / |v|, or ``fallback`` where |v| is (numerically) zero."""
    n = _safe_norm(v)
    ok = n > 1e-12
    return jnp.where(ok[..., None], v / jnp.where(ok, n, 1.0)[..., None], fallback)


class AbstractShape(eqx.Module):
    """Common interface. Subclasses implement ``sdf``, ``closest_point``,
    ``_boundary_normal``, ``bounding_radius``, ``boundary_points`` and ``outline``."""

    def sdf(self, x: Float[ArrayLike, "... 2"]) -> Float[Array, " ..."]:
        raise NotImplementedError

    def closest_point(self, x: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
        raise NotImplementedError

    def _boundary_normal(self, x: Float[Array, "... 2"]) -> Float[Array, "... 2"]:
        """Outward unit normal of the boundary piece nearest to ``x`` (fallback
        direction for points on the boundary, where x - closest_point = 0)."""
        raise NotImplementedError

    def bounding_radius(self) -> Float[Array, ""]:
        raise NotImplementedError

    def boundary_points(self, n: int) -> Float[Array, "n 2"]:
        raise NotImplementedError

    def outline(self) -> np.ndarray:
        raise NotImplementedError

    def distance(self, x: Float[ArrayLike, "... 2"]) -> Float[Array, " ..."]:
        """Euclidean distance to the set: ``max(sdf, 0)``; shape ``(...,)``."""
        return jnp.maximum(self.sdf(x), 0.0)

    def contains(self, x: Float[ArrayLike, "... 2"]) -> Bool[Array, " ..."]:
        """``sdf(x) <= 0`` (the boundary belongs to the set); shape ``(...,)``."""
        return self.sdf(x) <= 0.0

    def grad_distance(self, x: Float[ArrayLike, "... 2"]) -> Float[Array, "... 2"]:
        """Unit gradient of the sdf, shape ``(..., 2)``.

        Outside: ``(x - c) / |x - c|`` with ``c`` the closest boundary point, the
        gradient of ``d``. Inside: ``(c - x) / |c - x|``, the outward direction.
        On the boundary (or wherever the difference vanishes) the outward normal
        of the nearest boundary piece. Never NaN.
        """
        x = _float(x)
        c = self.closest_point(x)
        sign = jnp.where(self.sdf(x) < 0.0, -1.0, 1.0)[..., None]
        return _normalize(sign * (x - c), self._boundary_normal(x))


class Circle(AbstractShape):
    """Disc of radius ``radius`` centred at the origin."""

    radius: Float[Array, ""]

    def __init__(self, radius: Float[ArrayLike, ""]):
        self.radius = _float(radius)

    def sdf(self, x):
        return _safe_norm(_float(x)) - self.radius

    def _boundary_normal(self, x):
        x = _float(x)
        return _normalize(x, jnp.broadcast_to(jnp.array([1.0, 0.0], x.dtype), x.shape))

    def closest_point(self, x):
        return self.radius * self._boundary_normal(x)

    def bounding_radius(self):
        return self.radius

    def boundary_points(self, n: int):
        th = 2.0 * jnp.pi * jnp.arange(n) / n
        return self.radius * jnp.stack([jnp.cos(th), jnp.sin(th)], axis=-1)

    def outline(self) -> np.ndarray:
        """The boundary as a 128-gon, numpy ``(128, 2)`` (open: last != first)."""
        return np.asarray(self.boundary_points(_OUTLINE_SIDES))


class Rectangle(AbstractShape):
    """Axis-aligned rectangle centred at the origin; stores half extents."""

    half_extents: Float[Array, " 2"]

    def __init__(self, width: Float[ArrayLike, ""], height: Float[ArrayLike, ""]):
        self.half_extents = 0.5 * jnp.stack([_float(width), _float(height)], axis=-1)

    @property
    def width(self) -> Float[Array, ""]:
        return 2.0 * self.half_extents[..., 0]

    @property
    def height(self) -> Float[Array, ""]:
        return 2.0 * self.half_extents[..., 1]

    def vertices(self) -> Float[Array, "4 2"]:
        """Corners, counter-clockwise from (-w/2, -h/2)."""
        hx, hy = self.half_extents[0], self.half_extents[1]
        return jnp.stack(
            [jnp.stack([-hx, -hy]), jnp.stack([hx, -hy]), jnp.stack([hx, hy]), jnp.stack([-hx, hy])]
        )

    def as_polygon(self) -> Polygon:
        return Polygon(self.vertices())

    def sdf(self, x):
        x = _float(x)
        qd = jnp.abs(x) - self.half_extents
        outside = _safe_norm(jnp.maximum(qd, 0.0))
        inside = jnp.minimum(jnp.max(qd, axis=-1), 0.0)
        return outside + inside

    def _inside_side(self, x):
        """For each point: 0 if the nearest side is vertical (|x| = hx), else 1."""
        gap = self.half_extents - jnp.abs(x)
        return gap[..., 0] <= gap[..., 1]

    def _sign(self, x):
        return jnp.where(x >= 0.0, 1.0, -1.0)

    def closest_point(self, x):
        x = _float(x)
        h = self.half_extents
        clipped = jnp.clip(x, -h, h)
        sgn = self._sign(x)
        vertical = self._inside_side(x)
        inner = jnp.where(
            vertical[..., None],
            jnp.stack([sgn[..., 0] * h[0], x[..., 1]], axis=-1),
            jnp.stack([x[..., 0], sgn[..., 1] * h[1]], axis=-1),
        )
        inside = jnp.all(jnp.abs(x) <= h, axis=-1)
        return jnp.where(inside[..., None], inner, clipped)

    def _boundary_normal(self, x):
        x = _float(x)
        sgn = self._sign(x)
        vertical = self._inside_side(x)
        zero = jnp.zeros_like(sgn[..., 0])
        return jnp.where(
            vertical[..., None],
            jnp.stack([sgn[..., 0], zero], axis=-1),
            jnp.stack([zero, sgn[..., 1]], axis=-1),
        )

    def bounding_radius(self):
        return _safe_norm(self.half_extents)

    def boundary_points(self, n: int):
        return self.as_polygon().boundary_points(n)

    def outline(self) -> np.ndarray:
        """The four corners, numpy ``(4, 2)``, counter-clockwise (open)."""
        return np.asarray(self.vertices())


def _signed_area(v: Float[Array, "K 2"]) -> Float[Array, ""]:
    w = jnp.roll(v, -1, axis=0)
    return 0.5 * jnp.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1])


class Polygon(AbstractShape):
    """Simple polygon (convex or not) with vertices ``(K, 2)``.

    The constructor reorders the vertices counter-clockwise (a traced
    ``jnp.where``, so it works under jit/vmap). It does not check simplicity:
    use :func:`make_shape` for that.
    """

    vertices: Float[Array, "K 2"]

    def __init__(self, vertices: Float[ArrayLike, "K 2"]):
        v = _float(vertices)
        self.vertices = jnp.where(_signed_area(v) < 0.0, v[::-1], v)

    def _edges(self):
        a = self.vertices
        b = jnp.roll(a, -1, axis=0)
        return a, b

    def _edge_closest(self, x):
        """Closest point on every edge: returns (points (...,K,2), squared dists (...,K))."""
        a, b = self._edges()
        d = b - a
        dd = jnp.sum(d * d, axis=-1)
        p = x[..., None, :] - a
        t = jnp.clip(jnp.sum(p * d, axis=-1) / jnp.where(dd > 0, dd, 1.0), 0.0, 1.0)
        c = a + t[..., None] * d
        r = x[..., None, :] - c
        return c, jnp.sum(r * r, axis=-1)

    def _inside(self, x):
        """Crossing-number (even-odd) test, shape (...,)."""
        a, b = self._edges()
        px, py = x[..., 0:1], x[..., 1:2]
        ax, ay, bx, by = a[:, 0], a[:, 1], b[:, 0], b[:, 1]
        straddle = (ay > py) != (by > py)
        dy = by - ay
        xint = ax + (py - ay) * (bx - ax) / jnp.where(dy != 0, dy, 1.0)
        crosses = straddle & (px < xint)
        return (jnp.sum(crosses, axis=-1) % 2) == 1

    def sdf(self, x):
        x = _float(x)
        _, d2 = self._edge_closest(x)
        m = jnp.min(d2, axis=-1)
        pos = m > 0
        dist = jnp.where(pos, jnp.sqrt(jnp.where(pos, m, 1.0)), 0.0)
        return jnp.where(self._inside(x), -dist, dist)

    def closest_point(self, x):
        x = _float(x)
        c, d2 = self._edge_closest(x)
        k = jnp.argmin(d2, axis=-1)
        return jnp.take_along_axis(c, k[..., None, None], axis=-2)[..., 0, :]

    def _boundary_normal(self, x):
        x = _float(x)
        a, b = self._edges()
        d = b - a
        # CCW order: the outward normal of edge a -> b is (dy, -dx) / |d|.
        n = jnp.stack([d[:, 1], -d[:, 0]], axis=-1)
        n = n / jnp.maximum(_safe_norm(n), 1e-30)[:, None]
        _, d2 = self._edge_closest(x)
        return n[jnp.argmin(d2, axis=-1)]

    def bounding_radius(self):
        return jnp.max(_safe_norm(self.vertices))

    def area(self) -> Float[Array, ""]:
        """Signed area; positive once the constructor has made the order CCW."""
        return _signed_area(self.vertices)

    def boundary_points(self, n: int):
        """``n`` points at equal arc-length spacing, starting at vertex 0."""
        a, b = self._edges()
        lengths = _safe_norm(b - a)
        cum = jnp.concatenate([jnp.zeros(1, lengths.dtype), jnp.cumsum(lengths)])
        s = cum[-1] * jnp.arange(n) / n
        k = jnp.clip(jnp.searchsorted(cum, s, side="right") - 1, 0, lengths.shape[0] - 1)
        t = (s - cum[k]) / jnp.where(lengths[k] > 0, lengths[k], 1.0)
        return a[k] + t[:, None] * (b[k] - a[k])

    def outline(self) -> np.ndarray:
        """The vertices, numpy ``(K, 2)``, counter-clockwise (open)."""
        return np.asarray(self.vertices)


Shape = Circle | Rectangle | Polygon
"""Any element shape."""


@eqx.filter_jit
def sdf_of(shape: Shape, pts: Float[ArrayLike, "N 2"]) -> Float[Array, " N"]:
    """``shape.sdf(pts)`` as one compiled program, for callers outside a jit (evaluation grids,
    figures): run eagerly, the shape's small operations compile and dispatch one by one."""
    return shape.sdf(pts)
