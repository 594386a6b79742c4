"""Property tests (hypothesis): distance >= 0, 0 inside, 1-Lipschitz, for every shape kind."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from hjb_jax.element import geometry

coord = st.floats(-8.0, 8.0, allow_nan=False, allow_infinity=False)
point = st.tuples(coord, coord)


@st.composite
def shapes(draw):
    kind = draw(st.sampled_from(["circle", "rectangle", "polygon"]))
    if kind == "circle":
        return geometry.make_shape("circle", radius=draw(st.floats(0.1, 3.0)))
    if kind == "rectangle":
        return geometry.make_shape("rectangle", width=draw(st.floats(0.1, 5.0)),
                                   height=draw(st.floats(0.1, 5.0)))
    return geometry.random_polygon(draw(st.integers(0, 10_000)), n_vertices=draw(st.integers(3, 10)),
                                   radius=draw(st.floats(0.5, 3.0)))


@settings(max_examples=60, deadline=None)
@given(shapes(), st.lists(point, min_size=2, max_size=16))
def test_distance_nonnegative_zero_inside_and_1_lipschitz(shape, pts):
    x = jnp.asarray(np.array(pts, np.float32))
    d = np.asarray(shape.distance(x))
    sdf = np.asarray(shape.sdf(x))
    assert np.all(d >= 0)
    assert np.all(d[sdf <= 0] == 0)
    np.testing.assert_allclose(d, np.maximum(sdf, 0), atol=1e-6)
    # 1-Lipschitz: |d(a) - d(b)| <= |a - b| (and the same for the signed distance)
    xa, xb = np.asarray(x)[:-1], np.asarray(x)[1:]
    gap = np.linalg.norm(xa - xb, axis=1) + 1e-4
    assert np.all(np.abs(d[:-1] - d[1:]) <= gap)
    assert np.all(np.abs(sdf[:-1] - sdf[1:]) <= gap)
    # contains agrees with the sign, and the closest point lies on the boundary
    assert np.array_equal(np.asarray(shape.contains(x)), sdf <= 0)
    cp = shape.closest_point(x)
    assert np.all(np.abs(np.asarray(shape.sdf(cp))) <= 1e-4)
