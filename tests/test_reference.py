"""The references of MATH.md section 4 against each other, against an independent
grid solver, and against the HJB equation itself."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.element.geometry import Circle, Rectangle, make_shape, random_polygon
from hjb_jax.reference.exact import (
    evaluation_grid,
    exact_moving,
    exact_static,
    grid_solve,
    metrics,
    reference,
    semi_analytic,
)

Q = 0.5
CAR = Rectangle(4.0, 2.0)
U_SHAPE = make_shape(
    "polygon",
    vertices=[
        [-2, -1.5],
        [2, -1.5],
        [2, 1.5],
        [1, 1.5],
        [1, -0.5],
        [-1, -0.5],
        [-1, 1.5],
        [-2, 1.5],
    ],
)
SHAPES = {"rectangle": CAR, "circle": Circle(1.5), "U": U_SHAPE, "random": random_polygon(11)}

# Jitted once per shape structure: q, lambda and v are traced arrays, and every
# test uses the same point set, so parametrised cases reuse the compiled code.
static_j = jax.jit(exact_static)
moving_j = jax.jit(exact_moving)
semi_j = jax.jit(semi_analytic)


def _f32(a):
    return jnp.asarray(a, jnp.float32)


def _disc_points(n=600, radius=5.0, seed=0):
    rng = np.random.default_rng(seed)
    r = radius * np.sqrt(rng.uniform(0.0, 1.0, n))
    th = rng.uniform(0.0, 2.0 * np.pi, n)
    return _f32(np.stack([r * np.cos(th), r * np.sin(th)], axis=-1))


X = _disc_points()  # includes points inside the shapes, where every reference gives 0


def _chunked(fn, x, size=600):
    """fn on x in fixed-size chunks (padded), so the compiled code for X is reused."""
    n = x.shape[0]
    pad = (-n) % size
    xp = jnp.concatenate([x, jnp.broadcast_to(x[:1], (pad, 2))])
    outs = [fn(xp[i : i + size]) for i in range(0, n + pad, size)]
    return tuple(jnp.concatenate(parts)[:n] for parts in zip(*outs, strict=True))


@pytest.mark.parametrize("name", list(SHAPES))
def test_exact_moving_at_rest_is_exact_static(name):
    shape = SHAPES[name]
    x = X
    v0, u0 = static_j(shape, _f32(Q), _f32(0.0), x)
    v1, u1 = moving_j(shape, jnp.zeros(2), _f32(Q), x)
    np.testing.assert_allclose(v1, v0, rtol=1e-5, atol=1e-6)
    # Where two boundary points are (nearly) equally close, either is optimal.
    close = np.linalg.norm(np.asarray(u1 - u0), axis=1) < 1e-3
    assert close.mean() > 0.99


@pytest.mark.parametrize("lam", [0.0, 0.1, 0.5, 1.0])
@pytest.mark.parametrize("name", ["rectangle", "U"])
def test_semi_analytic_matches_exact_static(name, lam):
    shape = SHAPES[name]
    x = X
    v0, u0 = static_j(shape, _f32(Q), _f32(lam), x)
    v1, u1 = semi_j(shape, jnp.zeros(2), _f32(Q), _f32(lam), x)
    np.testing.assert_allclose(v1, v0, rtol=1e-5, atol=2e-6)
    # Just short of the cap, f(T) is flat in T and |u*| -> 0: a looser absolute bar.
    np.testing.assert_allclose(u1, u0, atol=5e-4)
    assert float(jnp.median(jnp.linalg.norm(u1 - u0, axis=1))) < 1e-5
    if lam == 1.0:  # the cap region d > sqrt(2q) / lambda = 1 is exercised
        capped = np.asarray(shape.distance(x)) > 1.0 + 1e-4
        assert capped.mean() > 0.4
        np.testing.assert_allclose(np.asarray(v1)[capped], Q / lam, rtol=1e-6)
        np.testing.assert_array_equal(np.asarray(u1)[capped], 0.0)


@pytest.mark.parametrize("velocity", [(0.8, 0.0), (0.0, 0.4), (-0.5, 0.6)])
@pytest.mark.parametrize("name", ["rectangle", "circle", "random"])
def test_semi_analytic_at_zero_discount_matches_exact_moving(name, velocity):
    shape = SHAPES[name]
    x = X
    v = _f32(velocity)
    v0, u0 = moving_j(shape, v, _f32(Q), x)
    v1, u1 = semi_j(shape, v, _f32(Q), _f32(0.0), x)
    np.testing.assert_allclose(v1, v0, rtol=1e-5, atol=5e-6)
    # Points with two minimisers (behind the car, on its axis) may pick either one.
    close = np.linalg.norm(np.asarray(u1 - u0), axis=1) < 1e-3
    assert close.mean() > 0.99


def test_moving_car_ahead_cheaper_than_behind_and_speed_behind():
    x = X.at[:2].set(jnp.array([[3.0, 0.0], [-3.0, 0.0]]))
    v, q = _f32([0.8, 0.0]), _f32(Q)
    s = np.sqrt(0.64 + 2 * Q)
    for lam in (0.1, 0.5):
        val, _ = semi_j(CAR, v, q, _f32(lam), x)
        assert float(val[0]) < float(val[1]), lam
    val, u = moving_j(CAR, v, q, x)
    assert float(val[0]) < float(val[1])
    # Eq. (9): one unit from the car, V = s -/+ 0.8; behind it, u* = (s + |v|) e_x.
    np.testing.assert_allclose(val[:2], [s - 0.8, s + 0.8], rtol=1e-6)
    np.testing.assert_allclose(u[1], [s + 0.8, 0.0], rtol=1e-6, atol=1e-6)
    assert float(jnp.linalg.norm(u[1])) == pytest.approx(2.0806, abs=1e-4)
    _, u_semi = semi_j(CAR, v, q, _f32(0.0), x)
    assert float(jnp.linalg.norm(u_semi[1])) == pytest.approx(2.0806, abs=1e-4)


@jax.jit
def _hjb_residual(shape, v, q, lam, x):
    """Residual of q - v . grad V - 1/2 |grad V|^2 - lambda V with grad V by jax.grad
    of the semi-analytic V, plus that gradient, the returned u* and V."""

    def value1(p):
        return semi_analytic(shape, v, q, lam, p[None])[0][0]

    val, u = semi_analytic(shape, v, q, lam, x)
    g = jax.vmap(jax.grad(value1))(x)
    return q - g @ v - 0.5 * jnp.sum(g * g, axis=1) - lam * val, g, u, val


@jax.jit
def _hjb_residual_exact(shape, v, q, lam, x):
    """The same for the closed forms: Eq. (8) at v = 0, Eq. (9) at lambda = 0."""

    def value1(p):
        p = p[None]
        return jnp.where(
            jnp.any(v != 0),
            exact_moving(shape, v, q, p)[0][0],
            exact_static(shape, q, lam, p)[0][0],
        )

    val = jax.vmap(value1)(x)
    g = jax.vmap(jax.grad(value1))(x)
    return q - g @ v - 0.5 * jnp.sum(g * g, axis=1) - lam * val


@pytest.mark.parametrize(
    ("name", "velocity", "lam"),
    [
        ("rectangle", (0.8, 0.0), 0.1),
        ("rectangle", (0.0, 0.0), 0.3),
        ("rectangle", (0.8, 0.0), 0.0),
        ("U", (0.6, -0.3), 0.1),
        ("U", (0.8, 0.0), 0.0),
    ],
)
def test_reference_satisfies_hjb_pde(name, velocity, lam):
    """q - v . grad V - 1/2 |grad V|^2 - lambda V = 0 outside S with grad V from
    jax.grad, and u* = -grad V: a check that uses neither Eq. (8) nor Eq. (9)."""
    shape = SHAPES[name]
    x = X[:200]
    args = (shape, _f32(velocity), _f32(Q), _f32(lam), x)
    res, g, u, val = _hjb_residual(*args)
    outside = np.asarray(shape.sdf(x)) > 0.01
    assert bool(jnp.all(val[outside] > 0))
    scale = Q + float(jnp.max(jnp.sum(g * g, axis=1)))
    assert float(jnp.max(jnp.abs(res[outside]))) < 1e-4 * scale
    np.testing.assert_allclose(u, -g, atol=1e-4)
    if lam == 0.0 or not np.any(velocity):
        res_exact = _hjb_residual_exact(*args)
        assert float(jnp.max(jnp.abs(res_exact[outside]))) < 1e-4 * scale


# Measured on the evaluation grid (|x| <= 5, spacing 0.1, sdf > 0.05) with the default
# grid (n = 161, extent 6.5, 64 directions, step 2 cells), float32:
#   car v = (0.8, 0), lambda = 0.1 vs semi_analytic: V rel RMSE 0.0052, cosine 0.9996,
#       policy rel error 0.018;
#   static rectangle, lambda = 0.1 vs exact_static: 0.0045, 0.9998, 0.009;
#   static U polygon, lambda = 0.1 vs exact_static: 0.0053, 0.9987, 0.014.
# About 2 s per solve after compilation on the 2-core CPU.
GRID_CASES = [
    ("rectangle", (0.8, 0.0), 0.1, "semi_analytic", (0.007, 0.999, 0.025)),
    ("rectangle", (0.0, 0.0), 0.1, "exact_static", (0.006, 0.999, 0.015)),
    ("U", (0.0, 0.0), 0.1, "exact_static", (0.007, 0.998, 0.02)),
]


_GRID_CACHE = {}


def _grid(name, velocity, lam):
    key = (name, velocity, lam)
    if key not in _GRID_CACHE:
        _GRID_CACHE[key] = grid_solve(SHAPES[name], _f32(velocity), Q, lam)
    return _GRID_CACHE[key]


@pytest.mark.parametrize(("name", "velocity", "lam", "expected_method", "bars"), GRID_CASES)
def test_grid_solver_agrees_with_exact_reference(name, velocity, lam, expected_method, bars):
    shape = SHAPES[name]
    v = _f32(velocity)
    sol = _grid(name, velocity, lam)
    assert bool(sol.converged)
    assert int(sol.iterations) < 200
    x = evaluation_grid(shape)
    assert reference(shape, v, Q, lam)[1] == expected_method
    args = (shape, v, _f32(Q), _f32(lam))
    if expected_method == "exact_static":
        v_ref, u_ref = _chunked(lambda p: static_j(shape, args[2], args[3], p), x)
    else:
        v_ref, u_ref = _chunked(lambda p: semi_j(*args, p), x)
    m = {k: float(val) for k, val in metrics(sol.value(x), sol.policy(x), v_ref, u_ref).items()}
    rmse_bar, cos_bar, rel_bar = bars
    assert m["value_rel_rmse"] <= rmse_bar, m
    assert m["policy_cosine"] >= cos_bar, m
    assert m["policy_rel_error"] <= rel_bar, m


def test_grid_solver_moving_car_features():
    sol = _grid("rectangle", (0.8, 0.0), 0.1)  # the solve above, cached
    x = jnp.array([[3.0, 0.0], [-3.0, 0.0]])
    val = sol.value(x)
    assert float(val[0]) < float(val[1])
    # With lambda = 0.1 the speed behind the car is semi-analytic, close to Eq. (9)'s 2.08.
    _, u_ref = semi_j(CAR, _f32([0.8, 0.0]), _f32(Q), _f32(0.1), X.at[:2].set(x))
    assert float(jnp.linalg.norm(sol.policy(x)[1])) == pytest.approx(
        float(jnp.linalg.norm(u_ref[1])), rel=0.02
    )
    inside = jnp.array([[0.0, 0.0], [1.9, 0.9]])
    np.testing.assert_array_equal(sol.value(inside), 0.0)
    np.testing.assert_array_equal(sol.policy(inside), 0.0)


def test_reference_dispatch():
    x = jnp.array([[3.0, 1.0], [-2.5, -2.0]])
    assert reference(CAR, (0.0, 0.0), Q, 0.3)[1] == "exact_static"
    assert reference(CAR, (0.8, 0.0), Q, 0.0)[1] == "exact_moving"
    assert reference(CAR, (0.8, 0.0), Q, 0.1)[1] == "semi_analytic"
    fn, _name = reference(CAR, (0.0, 0.0), Q, 0.1, method="exact_static")
    val, u = fn(x)
    assert val.shape == (2,) and u.shape == (2, 2)
    with pytest.raises(ValueError, match="method must be one of"):
        reference(CAR, (0.8, 0.0), Q, 0.1, method="magic")
    with pytest.raises(ValueError, match="exact_static needs velocity == 0"):
        reference(CAR, (0.8, 0.0), Q, 0.1, method="exact_static")
    with pytest.raises(ValueError, match="exact_moving needs discount == 0"):
        reference(CAR, (0.8, 0.0), Q, 0.1, method="exact_moving")


def test_evaluation_grid():
    x = np.asarray(evaluation_grid(CAR, radius=5.0, spacing=0.1))
    assert np.all(np.linalg.norm(x, axis=1) <= 5.0 + 1e-6)
    assert np.all(np.asarray(CAR.sdf(x)) > 0.05)
    np.testing.assert_allclose(x / 0.1, np.round(x / 0.1), atol=1e-4)
    # Disc area minus the (slightly inflated) car, in cells of 0.01.
    assert 6800 < len(x) < 7100


def test_metrics_hand_computed():
    V = jnp.array([1.0, 2.0, 4.0])
    V_ref = jnp.array([1.0, 2.0, 2.0])
    u = jnp.array([[1.0, 0.0], [0.0, 2.0], [5.0, 5.0]])
    u_ref = jnp.array([[2.0, 0.0], [0.0, -1.0], [0.0, 0.0]])
    m = metrics(V, u, V_ref, u_ref)
    assert float(m["value_rel_rmse"]) == pytest.approx(np.sqrt(4 / 3) / np.sqrt(9 / 3))
    # The third point has |u_ref| = 0 and is skipped.
    assert float(m["policy_cosine"]) == pytest.approx((1.0 - 1.0) / 2)
    assert float(m["policy_rel_error"]) == pytest.approx((1.0 / 2.0 + 3.0 / 1.0) / 2)


def test_references_jit_without_recompiling():
    traces = []

    @jax.jit
    def f(shape, v, q, x):
        traces.append(1)
        return exact_moving(shape, v, q, x)

    x = jnp.array([[3.0, 1.0], [-2.5, -2.0]])
    a = f(CAR, jnp.array([0.8, 0.0]), 0.5, x)
    b = f(Rectangle(3.0, 1.0), jnp.array([0.0, 0.4]), 0.7, x)
    assert len(traces) == 1
    single = [moving_j(CAR, _f32([0.8, 0.0]), _f32(0.5), X.at[:1].set(p[None]))[0][0] for p in x]
    np.testing.assert_allclose(a[0], single, rtol=1e-6)
    assert not np.allclose(a[0], b[0])
    # semi_analytic traces q, lambda and v too: reusing the module-level jit is free.
    n_before = semi_j._cache_size()
    semi_j(CAR, _f32([0.3, 0.1]), _f32(0.9), _f32(0.05), X)
    semi_j(CAR, _f32([0.0, 0.0]), _f32(0.5), _f32(0.0), X)
    assert semi_j._cache_size() <= n_before + 1


def test_near_metrics_by_hand():
    """Band RMSE over 0 < d <= 1 only, and the level-set gap from the misclassified points."""
    from hjb_jax.reference.exact import near_metrics

    V = jnp.array([0.25, 0.35, 0.9, 5.0])
    V_ref = jnp.array([0.2, 0.28, 1.0, 9.0])  # the second point sits on the wrong side of 0.3
    u_ref = jnp.array([[0.0, 1.0], [0.5, 0.0], [1.0, 0.0], [1.0, 0.0]])
    dist = jnp.array([0.2, 0.3, 0.9, 3.0])  # the last point is outside the band
    m = near_metrics(V, V_ref, u_ref, dist, band=1.0, level=0.3)
    assert float(m["band_value_rmse"]) == pytest.approx(np.sqrt((0.05**2 + 0.07**2 + 0.1**2) / 3), rel=1e-5)
    assert float(m["level_set_gap"]) == pytest.approx(0.02 / 0.5, rel=1e-5)
    assert int(m["band_points"]) == 3
    exact = near_metrics(V_ref, V_ref, u_ref, dist)
    assert float(exact["band_value_rmse"]) == 0.0 and float(exact["level_set_gap"]) == 0.0
