"""Trajectory optimisation (hjb_jax.reference.trajopt), the second reference of issue 15, against
exact answers and against the grid solver (the first reference): Eq. (8) for the single
integrator, the 1-D Pontryagin solution for the double integrator at rest facing a side, the
coarse 3-D and 4-D grids for the unicycle and the double integrator, and feasible hand-made
plans as upper bounds. A 4 x 2 rectangle and q = 0.5 throughout; one compilation per robot."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.element.geometry import Rectangle
from hjb_jax.element.robots import DoubleIntegrator, Unicycle, robot_from_name, wrap_angle
from hjb_jax.reference.exact import exact_static
from hjb_jax.reference.grid_nd import default_axes, grid_solve_nd, polar_controls
from hjb_jax.reference.trajopt import trajopt_solve, trajopt_values

Q = 0.5
RECT = Rectangle(4.0, 2.0)


def _positions(seed, n, radius, lo, hi=np.inf):
    """``n`` positions in the disc of ``radius`` with ``lo < sdf < hi``, (n, 2)."""
    rng, out = np.random.default_rng(seed), []
    while len(out) < n:
        p = rng.uniform(-radius, radius, 2)
        d = float(RECT.sdf(jnp.asarray(p, jnp.float32)))
        if np.linalg.norm(p) <= radius and lo < d < hi:
            out.append(p)
    return np.array(out)


def _run_factor(lam, t):
    return t if lam == 0 else (1.0 - np.exp(-lam * t)) / lam


def _di_at_rest(d, q=Q):
    """Double integrator from rest to a set at distance ``d``, no discount (Pontryagin, free
    final time and speed): ``V = (4 q / 3) sqrt(3 d / sqrt(2 q))``, reached straight in."""
    return 4.0 * q / 3.0 * np.sqrt(3.0 * d / np.sqrt(2.0 * q))


@pytest.mark.parametrize("lam", [0.1, 0.0])
def test_single_integrator_matches_eq8(lam):
    """30 starts in the disc of radius 5 (sdf > 0.1). Measured: V within 4e-5 (relative) of
    Eq. (8) at every start, u0 at cosine >= 0.99999 with u*, its norm within 1.2 % (lambda =
    0.1: the ZOH input is u* averaged over the first step, while the optimal speed
    sqrt(2q) - lambda d changes along the path) and 0.1 % (lambda = 0)."""
    robot = robot_from_name("single_integrator")
    x = jnp.asarray(_positions(0, 30, 5.0, 0.1), jnp.float32)
    sol = trajopt_solve(robot, RECT, jnp.zeros(2), Q, lam, x)
    assert bool(np.all(sol.converged)) and bool(np.all(sol.arrived))
    V_ref, u_ref = (np.asarray(a) for a in exact_static(RECT, Q, lam, x))
    V, u = np.asarray(sol.value), np.asarray(sol.u0)
    rel = V / V_ref - 1.0
    assert np.max(np.abs(rel)) <= 1e-3, (rel.min(), rel.max())
    cos = np.sum(u * u_ref, 1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(u_ref, axis=1))
    assert cos.min() >= 0.9999, cos.min()
    ratio = np.linalg.norm(u, axis=1) / np.linalg.norm(u_ref, axis=1) - 1.0
    assert np.max(np.abs(ratio)) <= 0.03, ratio
    # The tuple face gives the same numbers (and reuses the compiled program).
    V2, u2 = trajopt_values(robot, RECT, jnp.zeros(2), Q, lam, x)
    np.testing.assert_allclose(np.asarray(V2), V, rtol=1e-6)
    np.testing.assert_allclose(np.asarray(u2), u, rtol=1e-6, atol=1e-7)


@pytest.fixture(scope="module")
def unicycle():
    """20 starts in the disc of radius 4 with sdf > 0.6 (two cells of the coarse grid), random
    headings; r_omega = 0.1, discount 0.1."""
    robot = Unicycle(0.1)
    rng = np.random.default_rng(1)
    p = _positions(1, 20, 4.0, 0.6)
    x = jnp.asarray(np.concatenate([p, rng.uniform(-np.pi, np.pi, (20, 1))], 1), jnp.float32)
    sol = trajopt_solve(robot, RECT, jnp.zeros(2), Q, 0.1, x)
    return robot, x, sol


def test_unicycle_agrees_with_the_grid(unicycle):
    """The two references of issue 15 against each other. Grid: 35^2 positions (h = 0.32), 24
    headings. Measured: trajopt V below the grid's at all 20 starts, by 0.5 % to 9.9 %,
    relative RMSE 0.035, scaled-policy cosine 0.991. The gap is the grid's first-order error:
    on a 53^2 x 36 grid it shrank from RMSE 0.036 to 0.024 on a similar sample (too slow for
    this file). Trajopt never undercuts the single integrator's Eq. (8), a lower bound
    (C >= 1/2 |pdot|^2 + q): measured 0.006 % above it at the closest."""
    robot, x, sol = unicycle
    assert bool(np.all(sol.converged)) and bool(np.all(sol.arrived))
    grid = grid_solve_nd(robot, RECT, jnp.zeros(2), Q, 0.1, axes=default_axes(robot, extent=5.5, n=35, n_theta=24))
    assert bool(grid.converged)
    V, Vg = np.asarray(sol.value), np.asarray(grid.value(x))
    rel = V / Vg - 1.0
    rmse = np.sqrt(np.mean((V - Vg) ** 2) / np.mean(Vg**2))
    assert rmse <= 0.06 and rel.min() >= -0.16 and rel.max() <= 0.05, (rmse, rel.min(), rel.max())
    scale = np.array([1.0, np.sqrt(0.1)])
    w, wg = np.asarray(sol.u0) * scale, np.asarray(grid.policy(x)) * scale
    cos = np.sum(w * wg, 1) / (np.linalg.norm(w, axis=1) * np.linalg.norm(wg, axis=1))
    assert np.mean(cos) >= 0.98, np.mean(cos)
    V_si = np.asarray(exact_static(RECT, Q, 0.1, x[:, :2])[0])
    assert np.all(V >= V_si * (1.0 - 1e-4)), np.min(V / V_si)


def test_unicycle_is_below_turn_then_drive(unicycle):
    """Upper bound: turning in place towards the nearest point of S (forwards or reversing,
    whichever turn is shorter) at omega = sqrt(2q / r_omega), then driving straight in at
    v = sqrt(2q), is feasible, so its cost bounds V. Measured: trajopt is 0.8 % to 16 % below."""
    robot, x, sol = unicycle
    x = np.asarray(x)
    r, lam = 0.1, 0.1
    p = jnp.asarray(x[:, :2])
    d = np.asarray(RECT.sdf(p))
    e = np.asarray(RECT.closest_point(p)) - x[:, :2]
    heading = np.arctan2(e[:, 1], e[:, 0])
    a = np.minimum(np.abs(np.asarray(wrap_angle(heading - x[:, 2]))),
                   np.abs(np.asarray(wrap_angle(heading + np.pi - x[:, 2]))))
    t1, t2 = a / np.sqrt(2 * Q / r), d / np.sqrt(2 * Q)
    upper = 2 * Q * _run_factor(lam, t1) + np.exp(-lam * t1) * 2 * Q * _run_factor(lam, t2)
    V = np.asarray(sol.value)
    assert np.all(V <= upper * (1.0 + 1e-5)), np.max(V / upper)
    assert np.mean(V / upper) <= 0.97  # the optimum turns and drives at once


@pytest.fixture(scope="module")
def double_integrator():
    """12 starts at rest: six facing the middle of a side (their optimum is the 1-D one), six
    random with 0.6 < sdf < 1.5 within radius 3.5."""
    face = np.array([[0.3, 2.5], [-1.0, 1.8], [1.2, 3.0], [3.0, 0.2], [-3.5, -0.5], [0.0, -2.2]])
    p = np.concatenate([face, _positions(2, 6, 3.5, 0.6, 1.5)])
    return DoubleIntegrator(), jnp.asarray(np.concatenate([p, np.zeros((12, 2))], 1), jnp.float32)


def test_double_integrator_at_rest_matches_1d(double_integrator):
    """No discount. Facing a side: the 1-D Pontryagin value, measured within 4e-5 (relative).
    Every start: at least the 1-D value at distance sdf (S lies outside the ball of that radius,
    whose optimum is radial; measured 4e-5 above it at the closest), and below constant
    acceleration sqrt(2q) straight to the nearest point (feasible), cost (a^2/2 + q) sqrt(2 d / a)."""
    robot, x = double_integrator
    sol = trajopt_solve(robot, RECT, jnp.zeros(2), Q, 0.0, x)
    assert bool(np.all(sol.converged)) and bool(np.all(sol.arrived))
    V = np.asarray(sol.value)
    d = np.asarray(RECT.sdf(x[:, :2]))
    lower = _di_at_rest(d)
    np.testing.assert_allclose(V[:6], lower[:6], rtol=1e-3)
    assert np.all(V >= lower * (1.0 - 1e-4)), np.min(V / lower)
    a = np.sqrt(2 * Q)
    assert np.all(V <= (0.5 * a**2 + Q) * np.sqrt(2 * d / a))
    # u0 points at the side it faces, with |a(0)| = sqrt(2 q) (the 1-D solution).
    u = np.asarray(sol.u0[:6])
    n = np.asarray(RECT.closest_point(x[:6, :2])) - np.asarray(x[:6, :2])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    assert np.min(np.sum(u * n, 1) / np.linalg.norm(u, axis=1)) >= 0.999
    np.testing.assert_allclose(np.linalg.norm(u, axis=1), np.sqrt(2 * Q), rtol=0.05)


def test_double_integrator_agrees_with_the_grid(double_integrator):
    """Discount 0.1 against the coarse 4-D grid (21^2 positions on [-4, 4]^2, h = 0.4; 11^2
    relative velocities up to 1.5). Measured: trajopt below the grid by 1.3 % to 8.5 %,
    relative RMSE 0.035, policy cosine 0.996; the grid overestimates by as much against the
    exact 1-D solution (tests/test_grid_nd.py: +1.8 % to +9.9 %)."""
    robot, x = double_integrator
    sol = trajopt_solve(robot, RECT, jnp.zeros(2), Q, 0.1, x)
    assert bool(np.all(sol.converged)) and bool(np.all(sol.arrived))
    axes = default_axes(robot, extent=4.0, n=21, speed_max=1.5, n_speed=11)
    controls = polar_controls(robot, 2.0, n_directions=16, n_magnitudes=4, smallest=0.15)
    grid = grid_solve_nd(robot, RECT, jnp.zeros(2), Q, 0.1, axes=axes, controls=controls)
    assert bool(grid.converged)
    V, Vg = np.asarray(sol.value), np.asarray(grid.value(x))
    rel = V / Vg - 1.0
    rmse = np.sqrt(np.mean((V - Vg) ** 2) / np.mean(Vg**2))
    assert rmse <= 0.08 and rel.min() >= -0.12 and rel.max() <= 0.02, (rmse, rel.min(), rel.max())
    u, ug = np.asarray(sol.u0), np.asarray(grid.policy(x))
    cos = np.sum(u * ug, 1) / (np.linalg.norm(u, axis=1) * np.linalg.norm(ug, axis=1))
    assert np.mean(cos) >= 0.98, np.mean(cos)
    # Discounting only lowers the cost: below the undiscounted 1-D value facing a side.
    d = np.asarray(RECT.sdf(x[:6, :2]))
    assert np.all(V[:6] <= _di_at_rest(d))


def test_starts_of_the_wrong_dimension_are_refused():
    with pytest.raises(ValueError, match=r"starts must have shape \(N, 3\)"):
        trajopt_solve(Unicycle(0.1), RECT, jnp.zeros(2), Q, 0.1, jnp.ones((4, 2)))
    with pytest.raises(ValueError, match="starts"):
        trajopt_values(DoubleIntegrator(), RECT, jnp.zeros(2), Q, 0.1, jnp.ones(4))
    with pytest.raises(ValueError, match="velocity"):
        trajopt_solve(DoubleIntegrator(), RECT, jnp.zeros(3), Q, 0.1, jnp.ones((1, 4)))
