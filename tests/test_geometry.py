"""Shapes against brute-force NumPy, validation messages, pytree behaviour."""

import json
import re

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from matplotlib.path import Path

from hjb_jax.element.geometry import (
    Circle,
    Polygon,
    Rectangle,
    make_shape,
    random_polygon,
    shape_from_dict,
    shape_to_dict,
)

L_SHAPE = [[0, 0], [2, 0], [2, 1], [1, 1], [1, 2], [0, 2]]
U_SHAPE = [[-2, -1.5], [2, -1.5], [2, 1.5], [1, 1.5], [1, -0.5], [-1, -0.5], [-1, 1.5], [-2, 1.5]]


@eqx.filter_jit
def _query(shape, x):
    """All queries in one compiled call (eager op-by-op dispatch is slow)."""
    return {
        "sdf": shape.sdf(x),
        "distance": shape.distance(x),
        "contains": shape.contains(x),
        "closest": shape.closest_point(x),
        "grad": shape.grad_distance(x),
        "autograd": jax.vmap(jax.grad(shape.sdf))(x),
    }


def _dense_boundary(vertices: np.ndarray, per_unit: int = 2000) -> np.ndarray:
    """Points every 1/per_unit along the closed polyline (brute force)."""
    out = []
    for a, b in zip(vertices, np.roll(vertices, -1, axis=0), strict=True):
        m = max(2, int(np.linalg.norm(b - a) * per_unit))
        t = np.linspace(0.0, 1.0, m, endpoint=False)[:, None]
        out.append(a + t * (b - a))
    return np.concatenate(out)


def _brute_sdf(boundary: np.ndarray, inside: np.ndarray, x: np.ndarray) -> np.ndarray:
    d = np.min(np.linalg.norm(x[:, None, :] - boundary[None], axis=-1), axis=1)
    return np.where(inside, -d, d)


def _cases():
    rng = np.random.default_rng(0)
    x = rng.uniform(-4.0, 4.0, size=(400, 2))
    th = np.linspace(0.0, 2 * np.pi, 20000, endpoint=False)
    circle = (Circle(1.5), 1.5 * np.stack([np.cos(th), np.sin(th)], axis=-1))
    circle_inside = np.linalg.norm(x, axis=1) < 1.5
    rect = Rectangle(4.0, 2.0)
    rect_v = np.asarray(rect.vertices())
    rect_inside = (np.abs(x[:, 0]) < 2.0) & (np.abs(x[:, 1]) < 1.0)
    cases = [
        ("circle", circle[0], circle[1], circle_inside),
        ("rectangle", rect, _dense_boundary(rect_v), rect_inside),
    ]
    for name, verts in [
        ("L", np.array(L_SHAPE, float)),
        ("U", np.array(U_SHAPE, float)),
        ("random", np.asarray(random_polygon(3, n_vertices=9, spikiness=0.6).vertices)),
    ]:
        inside = Path(verts).contains_points(x)  # independent crossing test
        cases.append((name, make_shape("polygon", vertices=verts), _dense_boundary(verts), inside))
    return x, cases


@pytest.mark.parametrize("index", range(5))
def test_sdf_matches_brute_force(index):
    x, cases = _cases()
    name, shape, boundary, inside = cases[index]
    ref = _brute_sdf(boundary, inside, x)
    out = _query(shape, jnp.asarray(x, jnp.float32))
    # Sampling at 1/2000 along the boundary: brute force overestimates |sdf| by < 3e-4.
    np.testing.assert_allclose(out["sdf"], ref, atol=1e-3, err_msg=name)
    np.testing.assert_array_equal(out["contains"], inside)
    np.testing.assert_allclose(out["distance"], np.maximum(ref, 0.0), atol=1e-3)
    # The closest point is on the boundary, at distance |sdf|.
    c = np.asarray(out["closest"])
    np.testing.assert_allclose(np.abs(_query(shape, c)["sdf"]), 0.0, atol=1e-5)
    np.testing.assert_allclose(np.linalg.norm(x - c, axis=1), np.abs(ref), atol=1e-3)


def test_non_convex_polygon_exact_values():
    shape = make_shape("polygon", vertices=U_SHAPE)
    x = jnp.array([[0.0, 1.0], [0.0, 0.0], [0.0, -1.0], [-1.5, 0.0], [3.0, 2.5], [0.0, -0.5]])
    # In the U's cavity (outside; nearest: an inner wall, then the cavity floor),
    # inside the bottom bar, inside an arm, outside beyond a corner, on the boundary.
    np.testing.assert_allclose(
        shape.sdf(x), [1.0, 0.5, -0.5, -0.5, np.hypot(1.0, 1.0), 0.0], atol=1e-6
    )
    np.testing.assert_allclose(shape.closest_point(x[1:2]), [[0.0, -0.5]], atol=1e-6)
    np.testing.assert_allclose(jnp.abs(shape.closest_point(x[:1])), [[1.0, 1.0]], atol=1e-6)


def test_batch_dims_broadcast():
    shape = make_shape("polygon", vertices=L_SHAPE)
    x = jnp.asarray(np.random.default_rng(1).normal(size=(3, 5, 2)))
    assert shape.sdf(x).shape == (3, 5)
    assert shape.closest_point(x).shape == (3, 5, 2)
    assert shape.grad_distance(x).shape == (3, 5, 2)
    np.testing.assert_allclose(shape.sdf(x).reshape(-1), shape.sdf(x.reshape(-1, 2)), atol=1e-7)


def test_polygon_orientation_normalised():
    ccw = Polygon(jnp.asarray(L_SHAPE, jnp.float32))
    cw = Polygon(jnp.asarray(L_SHAPE[::-1], jnp.float32))
    assert float(ccw.area()) == pytest.approx(3.0)
    assert float(cw.area()) == pytest.approx(3.0)
    x = jnp.asarray(np.random.default_rng(2).uniform(-1, 3, (50, 2)), jnp.float32)
    np.testing.assert_allclose(cw.sdf(x), ccw.sdf(x), atol=1e-6)
    np.testing.assert_allclose(cw.grad_distance(x), ccw.grad_distance(x), atol=1e-6)


def test_vmap_over_rectangles_equals_loop_and_jit_does_not_recompile():
    widths = jnp.array([1.0, 2.0, 4.0, 0.5])
    heights = jnp.array([3.0, 1.0, 2.0, 0.5])
    rects = jax.vmap(Rectangle)(widths, heights)
    x = jnp.asarray(np.random.default_rng(3).uniform(-3, 3, (64, 2)), jnp.float32)
    batched = eqx.filter_vmap(lambda r: r.sdf(x))(rects)
    looped = jnp.stack([Rectangle(w, h).sdf(x) for w, h in zip(widths, heights, strict=True)])
    np.testing.assert_allclose(batched, looped, atol=1e-7)
    np.testing.assert_allclose(rects.width, widths)

    traces = []

    @jax.jit
    def f(r, x):
        traces.append(1)
        return r.grad_distance(x)

    f(Rectangle(1.0, 2.0), x)
    f(Rectangle(3.0, 0.5), x)
    assert len(traces) == 1


@pytest.mark.parametrize(
    "shape",
    [Circle(1.5), Rectangle(4.0, 2.0), make_shape("polygon", vertices=U_SHAPE)],
    ids=["circle", "rectangle", "U"],
)
def test_grad_distance_unit_finite_and_matches_autodiff(shape):
    rng = np.random.default_rng(4)
    x = jnp.asarray(rng.uniform(-4, 4, (300, 2)), jnp.float32)
    special = jnp.concatenate([shape.boundary_points(40), jnp.zeros((1, 2)), shape.outline()[:4]])
    for pts in (x, special):
        g = _query(shape, pts)["grad"]
        assert bool(jnp.all(jnp.isfinite(g)))
        np.testing.assert_allclose(jnp.linalg.norm(g, axis=-1), 1.0, atol=1e-5)
    # Away from the boundary and the medial axis, it is the gradient of the sdf.
    out = _query(shape, x)
    g = out["grad"]
    agree = jnp.sum(out["autograd"] * g, axis=-1) > 1.0 - 1e-4
    assert float(jnp.mean(agree)) > 0.97
    # Outside points: the direction from the closest point.
    outside = out["sdf"] > 0.05
    c = out["closest"]
    expect = (x - c) / jnp.linalg.norm(x - c, axis=-1, keepdims=True)
    np.testing.assert_allclose(g[outside], expect[outside], atol=1e-5)


def test_bounding_radius_boundary_points_outline():
    shapes = [Circle(1.5), Rectangle(4.0, 2.0), make_shape("polygon", vertices=L_SHAPE)]
    for shape, radius in zip(shapes, [1.5, np.hypot(2, 1), np.hypot(2, 1)], strict=True):
        assert float(shape.bounding_radius()) == pytest.approx(radius, rel=1e-6)
        pts = shape.boundary_points(200)
        assert pts.shape == (200, 2)
        np.testing.assert_allclose(shape.sdf(pts), 0.0, atol=1e-5)
        gaps = np.linalg.norm(np.diff(np.asarray(pts), axis=0), axis=1)
        assert gaps.max() / np.median(gaps) < 1.01  # equal arc length (corners cut chords)
        assert float(jnp.max(jnp.linalg.norm(pts, axis=1))) <= radius + 1e-5
    assert shapes[0].outline().shape == (128, 2)
    assert isinstance(shapes[1].outline(), np.ndarray)
    assert shapes[1].outline().shape == (4, 2)
    assert shapes[2].outline().shape == (6, 2)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        (
            {"kind": "polygon", "vertices": [[0, 0], [1, 0]]},
            r"element\.vertices must have shape \(K, 2\) with K >= 3 \(got \(2, 2\)\)",
        ),
        ({"kind": "polygon", "vertices": np.zeros((3, 3))}, r"element\.vertices must have shape"),
        (
            {"kind": "polygon", "vertices": [[0, 0], [1, 1], [2, 2]]},
            r"element\.vertices has zero area",
        ),
        (
            {"kind": "polygon", "vertices": [[0, 0], [1, 1], [1, 0], [0, 1]]},
            r"element\.vertices self-intersect \(edges 0 and 2\)",
        ),
        (
            {"kind": "polygon", "vertices": [[0, 0], [1, 0], [1, 1], [np.nan, 1]]},
            r"element\.vertices must be finite",
        ),
        (
            {"kind": "polygon", "vertices": [[0, 0], [1, 0], [1, 0], [0, 1]]},
            r"element\.vertices has a zero-length edge",
        ),
        (
            {"kind": "polygon", "vertices": [[0, 0], [2, 0], [1, 0], [1, 1]]},
            r"element\.vertices self-intersect",
        ),
        (
            {"kind": "rectangle", "width": -1.0, "height": 1.0},
            r"element\.width must be > 0 \(got -1\.0\)",
        ),
        ({"kind": "rectangle", "width": 1.0, "height": 0.0}, r"element\.height must be > 0"),
        (
            {"kind": "rectangle", "width": 1.0, "height": float("inf")},
            r"element\.height must be finite",
        ),
        ({"kind": "circle", "radius": float("nan")}, r"element\.radius must be finite"),
        ({"kind": "circle", "radius": [1.0, 2.0]}, r"element\.radius must be a scalar"),
        ({"kind": "circle", "radius": "big"}, r"element\.radius must be a number"),
        ({"kind": "circle"}, r"element\.radius is required"),
        (
            {"kind": "circle", "radius": 1.0, "width": 2.0},
            r"element\.width is not used by kind 'circle'",
        ),
        ({"kind": "triangle"}, r"element\.kind must be one of 'circle', 'rectangle', 'polygon'"),
    ],
)
def test_make_shape_validation(kwargs, match):
    """Each message names the field as prefix + field: the caller's prefix, none by default."""
    with pytest.raises(ValueError, match=match):
        make_shape(**kwargs, prefix="element.")
    with pytest.raises(ValueError, match="^" + match.replace(r"element\.", re.escape("scene.obstacles[2]."))):
        make_shape(**kwargs, prefix="scene.obstacles[2].")
    with pytest.raises(ValueError, match="^" + match.replace(r"element\.", "")):
        make_shape(**kwargs)


def test_make_shape_accepts_valid_inputs():
    assert isinstance(make_shape("circle", radius=1), Circle)
    r = make_shape("rectangle", width=4, height=2)
    assert float(r.width) == 4.0 and float(r.height) == 2.0
    p = make_shape("polygon", vertices=np.array(L_SHAPE[::-1], float))  # clockwise is fine
    assert float(p.area()) == pytest.approx(3.0)


def _segments_cross(p1, p2, p3, p4):
    """Independent check: solve p1 + s (p2 - p1) = p3 + t (p4 - p3)."""
    m = np.array([p2 - p1, p3 - p4]).T
    if abs(np.linalg.det(m)) < 1e-12:
        return False
    s, t = np.linalg.solve(m, p3 - p1)
    return 0.0 <= s <= 1.0 and 0.0 <= t <= 1.0


def test_random_polygon_simple_deterministic_and_nonconvex():
    a = random_polygon(7, n_vertices=10, radius=2.0, spikiness=0.6)
    b = random_polygon(7, n_vertices=10, radius=2.0, spikiness=0.6)
    c = random_polygon(8, n_vertices=10, radius=2.0, spikiness=0.6)
    np.testing.assert_array_equal(np.asarray(a.vertices), np.asarray(b.vertices))
    assert not np.allclose(np.asarray(a.vertices), np.asarray(c.vertices))
    n_nonconvex = 0
    for seed in range(10):
        p = random_polygon(seed, n_vertices=9, radius=2.0, spikiness=0.6)
        v = np.asarray(p.vertices, float)
        assert v.shape == (9, 2)
        r = np.linalg.norm(v, axis=1)
        assert np.all((r >= 2.0 * 0.4 - 1e-5) & (r <= 2.0 * 1.6 + 1e-5))
        k = len(v)
        for i in range(k):
            for j in range(i + 2, k):
                if i == 0 and j == k - 1:
                    continue
                assert not _segments_cross(v[i], v[(i + 1) % k], v[j], v[(j + 1) % k]), seed
        w = np.roll(v, -1, axis=0) - v
        turns = w[:, 0] * np.roll(w, -1, axis=0)[:, 1] - w[:, 1] * np.roll(w, -1, axis=0)[:, 0]
        n_nonconvex += int(np.any(turns < 0))
        assert float(p.area()) > 0
    assert n_nonconvex >= 5


def test_shape_dict_round_trip():
    for shape in [Circle(1.5), Rectangle(4.0, 2.0), make_shape("polygon", vertices=U_SHAPE)]:
        d = json.loads(json.dumps(shape_to_dict(shape)))
        back = shape_from_dict(d)
        assert type(back) is type(shape)
        x = jnp.asarray(np.random.default_rng(5).uniform(-3, 3, (40, 2)), jnp.float32)
        np.testing.assert_allclose(back.sdf(x), shape.sdf(x), atol=1e-6)
    with pytest.raises(ValueError, match="^kind is required"):
        shape_from_dict({"radius": 1.0})
    with pytest.raises(ValueError, match=r"^primitive\.json shape\.radius must be > 0"):
        shape_from_dict({"kind": "circle", "radius": -1.0}, prefix="primitive.json shape.")
    with pytest.raises(ValueError, match="unknown field"):
        shape_from_dict({"kind": "circle", "radius": 1.0, "colour": "red"})
