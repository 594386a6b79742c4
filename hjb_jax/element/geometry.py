"""Element shapes: circles, rectangles and simple polygons as JAX pytrees.

Every shape is an ``eqx.Module`` whose sizes are float array fields, so shapes
can be traced, jitted and vmapped (``eqx.filter_vmap`` over a batch of
rectangles of different sizes, say). All query methods accept points ``x`` of
shape ``(..., 2)`` in the element's own frame and broadcast over the leading
dimensions. Distances are exact Euclidean distances (MATH.md section 4 uses
``d(x)``), including for non-convex polygons.

The constructors do not validate anything, so they work on traced values.
:func:`make_shape` validates concrete numbers and is the entry point for
configs; :func:`shape_to_dict` / :func:`shape_from_dict` give the JSON form
saved beside checkpoints.
"""

from __future__ import annotations

import math
from typing import Any

import equinox as eqx
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = [
    "AbstractShape",
    "Circle",
    "Polygon",
    "Rectangle",
    "Shape",
    "make_shape",
    "random_polygon",
    "shape_from_dict",
    "shape_to_dict",
]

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

    @classmethod
    def ccw(cls, vertices: Float[ArrayLike, "K 2"]) -> Polygon:
        """Alias of the constructor, named for what it does to the order."""
        return cls(vertices)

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

    def perimeter(self) -> Float[Array, ""]:
        a, b = self._edges()
        return jnp.sum(_safe_norm(b - a))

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


# ----------------------------------------------------------------------------
# Validation (concrete values only)
# ----------------------------------------------------------------------------

_KINDS = ("circle", "rectangle", "polygon")
_FIELDS = {"circle": ("radius",), "rectangle": ("width", "height"), "polygon": ("vertices",)}


def _positive_scalar(name: str, value: Any) -> float:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"element.{name} must be a number (got {value!r})") from e
    if arr.shape != ():
        raise ValueError(f"element.{name} must be a scalar (got shape {arr.shape})")
    val = float(arr)
    if not math.isfinite(val):
        raise ValueError(f"element.{name} must be finite (got {val})")
    if val <= 0.0:
        raise ValueError(f"element.{name} must be > 0 (got {val})")
    return val


def _cross(o, a, b) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def _segments_intersect(p1, p2, p3, p4, eps: float) -> bool:
    """Closed segments [p1,p2] and [p3,p4] share a point (with tolerance eps)."""

    def on_segment(p, q, r) -> bool:  # r collinear with p,q: is it within the box?
        return (
            min(p[0], q[0]) - eps <= r[0] <= max(p[0], q[0]) + eps
            and min(p[1], q[1]) - eps <= r[1] <= max(p[1], q[1]) + eps
        )

    d1, d2 = _cross(p3, p4, p1), _cross(p3, p4, p2)
    d3, d4 = _cross(p1, p2, p3), _cross(p1, p2, p4)
    tol = eps * max(1.0, float(np.max(np.abs([p1, p2, p3, p4]))))
    if ((d1 > tol and d2 < -tol) or (d1 < -tol and d2 > tol)) and (
        (d3 > tol and d4 < -tol) or (d3 < -tol and d4 > tol)
    ):
        return True
    return (
        (abs(d1) <= tol and on_segment(p3, p4, p1))
        or (abs(d2) <= tol and on_segment(p3, p4, p2))
        or (abs(d3) <= tol and on_segment(p1, p2, p3))
        or (abs(d4) <= tol and on_segment(p1, p2, p4))
    )


def _check_vertices(value: Any) -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"element.vertices must be a numeric array (got {value!r})") from e
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise ValueError(f"element.vertices must have shape (K, 2) with K >= 3 (got {v.shape})")
    if not np.all(np.isfinite(v)):
        raise ValueError("element.vertices must be finite (got NaN or inf)")
    k = v.shape[0]
    scale = float(np.max(np.ptp(v, axis=0)))
    if scale == 0.0:
        raise ValueError("element.vertices has zero area (all vertices coincide)")
    eps = 1e-9 * scale
    w = np.roll(v, -1, axis=0)
    edge_len = np.linalg.norm(w - v, axis=1)
    for i in range(k):
        if edge_len[i] <= eps:
            raise ValueError(
                f"element.vertices has a zero-length edge (edge {i}: vertices {i} and "
                f"{(i + 1) % k} coincide)"
            )
    # Non-adjacent edges must not touch (before the area test: a symmetric
    # bow-tie has zero signed area but is better reported as self-intersecting).
    for i in range(k):
        for j in range(i + 2, k):
            if i == 0 and j == k - 1:
                continue
            if _segments_intersect(v[i], w[i], v[j], w[j], eps):
                raise ValueError(f"element.vertices self-intersect (edges {i} and {j})")
    area = 0.5 * float(np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]))
    if abs(area) <= 1e-9 * scale * scale:
        raise ValueError(f"element.vertices has zero area (got signed area {area})")
    # Adjacent edges share one vertex; they meet elsewhere only if they are
    # collinear and fold back onto each other.
    for i in range(k):
        j = (i + 1) % k
        e1, e2 = v[i] - v[j], w[j] - v[j]
        cross = float(e1[0] * e2[1] - e1[1] * e2[0])
        if abs(cross) <= 1e-9 * scale * scale and float(np.dot(e1, e2)) > 0:
            raise ValueError(f"element.vertices self-intersect (edges {min(i, j)} and {max(i, j)})")
    return v


def make_shape(
    kind: str,
    *,
    width: Any = None,
    height: Any = None,
    radius: Any = None,
    vertices: Any = None,
) -> Shape:
    """Build a validated shape from concrete numbers (configs, CLIs).

    ``kind`` is one of ``"circle"`` (needs ``radius``), ``"rectangle"``
    (``width``, ``height``) or ``"polygon"`` (``vertices``, (K, 2), K >= 3,
    simple, non-zero area; any orientation). Fields that the kind does not use
    must be ``None``. Raises ``ValueError`` naming the offending field.
    Not jittable (it inspects values); the returned shape is.
    """
    if kind not in _KINDS:
        raise ValueError(
            f"element.kind must be one of {', '.join(map(repr, _KINDS))} (got {kind!r})"
        )
    given = {"width": width, "height": height, "radius": radius, "vertices": vertices}
    for name, value in given.items():
        needed = name in _FIELDS[kind]
        if needed and value is None:
            raise ValueError(f"element.{name} is required for kind {kind!r}")
        if not needed and value is not None:
            raise ValueError(f"element.{name} is not used by kind {kind!r} (got {value!r})")
    if kind == "circle":
        return Circle(_positive_scalar("radius", radius))
    if kind == "rectangle":
        return Rectangle(_positive_scalar("width", width), _positive_scalar("height", height))
    return Polygon(_check_vertices(vertices))


def random_polygon(
    seed: int,
    n_vertices: int = 8,
    radius: float = 2.0,
    irregularity: float = 0.4,
    spikiness: float = 0.4,
) -> Polygon:
    """A random simple polygon, star-shaped around the origin, from ``seed``.

    Vertex ``i`` sits at angle ``theta_i`` and distance ``r_i`` from the origin.
    The angular steps are ``2 pi / n`` each scaled by ``1 + irregularity * U(-1, 1)``
    (then renormalised to a full turn), and ``r_i = radius * (1 + spikiness *
    U(-1, 1))``, so every vertex lies within ``radius * (1 +- spikiness)``.
    Large ``spikiness`` gives non-convex shapes. Deterministic in ``seed``
    (NumPy ``default_rng``); validated by :func:`make_shape` (redrawn from the
    same generator in the rare case of a degenerate draw).
    """
    if int(n_vertices) < 3:
        raise ValueError(f"n_vertices must be >= 3 (got {n_vertices})")
    if not 0.0 <= irregularity < 1.0:
        raise ValueError(f"irregularity must be in [0, 1) (got {irregularity})")
    if not 0.0 <= spikiness < 1.0:
        raise ValueError(f"spikiness must be in [0, 1) (got {spikiness})")
    _positive_scalar("radius", radius)
    rng = np.random.default_rng(seed)
    n = int(n_vertices)
    last_error: ValueError | None = None
    for _ in range(100):
        steps = 1.0 + irregularity * rng.uniform(-1.0, 1.0, n)
        steps = 2.0 * np.pi * steps / steps.sum()
        theta = rng.uniform(0.0, 2.0 * np.pi) + np.concatenate([[0.0], np.cumsum(steps)[:-1]])
        r = radius * (1.0 + spikiness * rng.uniform(-1.0, 1.0, n))
        verts = np.stack([r * np.cos(theta), r * np.sin(theta)], axis=-1)
        try:
            shape = make_shape("polygon", vertices=verts)
        except ValueError as e:  # pragma: no cover - rare degenerate draw
            last_error = e
            continue
        assert isinstance(shape, Polygon)
        return shape
    raise ValueError(f"could not draw a simple polygon: {last_error}")  # pragma: no cover


# ----------------------------------------------------------------------------
# Serialisation
# ----------------------------------------------------------------------------


def shape_to_dict(shape: Shape) -> dict:
    """JSON-serialisable description ``{"kind": ..., <fields>}`` of one shape
    (not a batch). Inverse of :func:`shape_from_dict`."""
    if isinstance(shape, Circle):
        return {"kind": "circle", "radius": float(shape.radius)}
    if isinstance(shape, Rectangle):
        return {"kind": "rectangle", "width": float(shape.width), "height": float(shape.height)}
    if isinstance(shape, Polygon):
        v = np.asarray(shape.vertices, dtype=float)
        return {"kind": "polygon", "vertices": [[float(a), float(b)] for a, b in v]}
    raise TypeError(f"not a shape: {type(shape).__name__}")


def shape_from_dict(d: dict) -> Shape:
    """Validated shape from :func:`shape_to_dict`'s output (or a config dict)."""
    d = dict(d)
    if "kind" not in d:
        raise ValueError("element.kind is required")
    kind = d.pop("kind")
    unknown = set(d) - {"width", "height", "radius", "vertices"}
    if unknown:
        raise ValueError(f"element has unknown field(s) {sorted(unknown)}")
    return make_shape(kind, **d)
