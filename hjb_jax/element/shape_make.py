"""Validated shapes from concrete numbers: ``make_shape`` (configs, CLIs) and ``random_polygon``.

Not jittable (they inspect values); the shapes they return are. Every error
names the field as ``prefix + field``, where the caller gives the prefix
(``"element."`` for a training config).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from hjb_jax.element.shapes import Circle, Polygon, Rectangle, Shape

# ----------------------------------------------------------------------------
# Validation (concrete values only)
# ----------------------------------------------------------------------------

_KINDS = ("circle", "rectangle", "polygon")
_FIELDS = {"circle": ("radius",), "rectangle": ("width", "height"), "polygon": ("vertices",)}


def _positive_scalar(name: str, value: Any, prefix: str = "") -> float:
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{prefix}{name} must be a number (got {value!r})") from e
    if arr.shape != ():
        raise ValueError(f"{prefix}{name} must be a scalar (got shape {arr.shape})")
    val = float(arr)
    if not math.isfinite(val):
        raise ValueError(f"{prefix}{name} must be finite (got {val})")
    if val <= 0.0:
        raise ValueError(f"{prefix}{name} must be > 0 (got {val})")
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


def _check_vertices(value: Any, prefix: str = "") -> np.ndarray:
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError) as e:
        raise ValueError(f"{prefix}vertices must be a numeric array (got {value!r})") from e
    if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3:
        raise ValueError(f"{prefix}vertices must have shape (K, 2) with K >= 3 (got {v.shape})")
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{prefix}vertices must be finite (got NaN or inf)")
    k = v.shape[0]
    scale = float(np.max(np.ptp(v, axis=0)))
    if scale == 0.0:
        raise ValueError(f"{prefix}vertices has zero area (all vertices coincide)")
    eps = 1e-9 * scale
    w = np.roll(v, -1, axis=0)
    edge_len = np.linalg.norm(w - v, axis=1)
    for i in range(k):
        if edge_len[i] <= eps:
            raise ValueError(
                f"{prefix}vertices has a zero-length edge (edge {i}: vertices {i} and "
                f"{(i + 1) % k} coincide)"
            )
    # Non-adjacent edges must not touch (before the area test: a symmetric
    # bow-tie has zero signed area but is better reported as self-intersecting).
    for i in range(k):
        for j in range(i + 2, k):
            if i == 0 and j == k - 1:
                continue
            if _segments_intersect(v[i], w[i], v[j], w[j], eps):
                raise ValueError(f"{prefix}vertices self-intersect (edges {i} and {j})")
    area = 0.5 * float(np.sum(v[:, 0] * w[:, 1] - w[:, 0] * v[:, 1]))
    if abs(area) <= 1e-9 * scale * scale:
        raise ValueError(f"{prefix}vertices has zero area (got signed area {area})")
    # Adjacent edges share one vertex; they meet elsewhere only if they are
    # collinear and fold back onto each other.
    for i in range(k):
        j = (i + 1) % k
        e1, e2 = v[i] - v[j], w[j] - v[j]
        cross = float(e1[0] * e2[1] - e1[1] * e2[0])
        if abs(cross) <= 1e-9 * scale * scale and float(np.dot(e1, e2)) > 0:
            raise ValueError(f"{prefix}vertices self-intersect (edges {min(i, j)} and {max(i, j)})")
    return v


def make_shape(
    kind: str,
    *,
    width: Any = None,
    height: Any = None,
    radius: Any = None,
    vertices: Any = None,
    prefix: str = "",
) -> Shape:
    """Build a validated shape from concrete numbers (configs, CLIs).

    ``kind`` is one of ``"circle"`` (needs ``radius``), ``"rectangle"``
    (``width``, ``height``) or ``"polygon"`` (``vertices``, (K, 2), K >= 3,
    simple, non-zero area; any orientation). Fields that the kind does not use
    must be ``None``. Raises ``ValueError`` naming the offending field, written
    ``prefix + field`` (``prefix="element."`` for a config's ``element.width``).
    Not jittable (it inspects values); the returned shape is.
    """
    if kind not in _KINDS:
        raise ValueError(
            f"{prefix}kind must be one of {', '.join(map(repr, _KINDS))} (got {kind!r})"
        )
    given = {"width": width, "height": height, "radius": radius, "vertices": vertices}
    for name, value in given.items():
        needed = name in _FIELDS[kind]
        if needed and value is None:
            raise ValueError(f"{prefix}{name} is required for kind {kind!r}")
        if not needed and value is not None:
            raise ValueError(f"{prefix}{name} is not used by kind {kind!r} (got {value!r})")
    if kind == "circle":
        return Circle(_positive_scalar("radius", radius, prefix))
    if kind == "rectangle":
        return Rectangle(_positive_scalar("width", width, prefix), _positive_scalar("height", height, prefix))
    return Polygon(_check_vertices(vertices, prefix))


def random_polygon(
    seed: int,
    n_vertices: int = 8,
    radius: float = 2.0,
    irregularity: float = 0.4,
    spikiness: float = 0.4,
    prefix: str = "",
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
        raise ValueError(f"{prefix}n_vertices must be >= 3 (got {n_vertices})")
    if not 0.0 <= irregularity < 1.0:
        raise ValueError(f"irregularity must be in [0, 1) (got {irregularity})")
    if not 0.0 <= spikiness < 1.0:
        raise ValueError(f"spikiness must be in [0, 1) (got {spikiness})")
    _positive_scalar("radius", radius, prefix)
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
