"""The d-dimensional grid solver against exact answers: the 2-D single-integrator solutions of
MATH.md section 4, bounds and symmetries of the unicycle's V, and the 1-D optimal-control
solution of the double integrator approaching a disc radially. Coarse grids: a few seconds each."""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.element.geometry import Circle, Rectangle
from hjb_jax.element.robots import DoubleIntegrator, SingleIntegrator, Unicycle
from hjb_jax.reference.exact import evaluation_grid, exact_moving, exact_static, metrics
from hjb_jax.reference.grid_nd import Axis, _interp, default_axes, grid_solve_nd, polar_controls

Q = 0.5


def _m(sol, x, ref):
    V_ref, u_ref = ref
    return {k: float(v) for k, v in metrics(sol.value(x), sol.policy(x), V_ref, u_ref).items()}


def test_single_integrator_static_matches_eq8():
    """Rectangle 4 x 2, discount 0.1, h = 0.25: measured V rel. RMSE 0.015, cosine 0.999,
    policy rel. error 0.029 against Eq. (8)."""
    robot, shape = SingleIntegrator(), Rectangle(4.0, 2.0)
    sol = grid_solve_nd(robot, shape, jnp.zeros(2), Q, 0.1, axes=default_axes(robot, extent=6.5, n=53))
    assert bool(sol.converged)
    x = evaluation_grid(shape, 5.0, 0.25)
    m = _m(sol, x, exact_static(shape, Q, 0.1, x))
    assert m["value_rel_rmse"] <= 0.025 and m["policy_cosine"] >= 0.995 and m["policy_rel_error"] <= 0.05, m


def test_single_integrator_moving_matches_eq9():
    """Element moving at 0.8 along +x, no discount, inputs centred on the drift-cancelling
    u = v: measured V rel. RMSE 0.018, cosine 0.998, policy rel. error 0.041 against Eq. (9)."""
    robot, shape, v = SingleIntegrator(), Rectangle(4.0, 2.0), jnp.array([0.8, 0.0])
    controls = polar_controls(robot, 2.0 * np.sqrt(0.64 + 2 * Q), center=v)
    sol = grid_solve_nd(robot, shape, v, Q, 0.0, axes=default_axes(robot, extent=6.5, n=53), controls=controls)
    assert bool(sol.converged)
    x = evaluation_grid(shape, 5.0, 0.25)
    m = _m(sol, x, exact_moving(shape, v, Q, x))
    assert m["value_rel_rmse"] <= 0.03 and m["policy_cosine"] >= 0.995 and m["policy_rel_error"] <= 0.07, m


@pytest.fixture(scope="module")
def unicycle_solution():
    robot = Unicycle(0.1)
    sol = grid_solve_nd(robot, Circle(1.0), jnp.zeros(2), Q, 0.0,
                        axes=default_axes(robot, extent=4.0, n=33, n_theta=24))
    return robot, sol


def test_unicycle_is_bracketed_by_the_single_integrator(unicycle_solution):
    """Static disc of radius 1, no discount. ``C >= 1/2 |pdot|^2 + q``, so the unicycle never beats
    the single integrator, ``V >= sqrt(2q) d``; facing the disc or away from it (reversing) it
    drives straight in, ``V = sqrt(2q) d``; turning in place by the angle ``a`` to the radial
    line (cost ``sqrt(2 q r_omega) a``) and then driving in bounds V above. Measured on the
    grid: radial excess <= 0.04 (relative), at most 0.06 above the upper bound; the mean excess
    over the heading-blind value at random headings is about 18 % this close to the disc."""
    robot, sol = unicycle_solution
    assert bool(sol.converged)
    rng = np.random.default_rng(0)
    r, phi = rng.uniform(1.3, 3.0, 300), rng.uniform(-np.pi, np.pi, 300)
    p = np.stack([r * np.cos(phi), r * np.sin(phi)], -1)
    v_si = r - 1.0  # sqrt(2q) d with q = 1/2

    def V(theta):
        return np.asarray(sol.value(jnp.asarray(np.concatenate([p, theta[:, None]], -1), jnp.float32)))

    for radial in (phi + np.pi, phi):  # facing the disc, facing away
        excess = V(radial) / v_si - 1.0
        assert excess.min() >= -0.01 and excess.max() <= 0.05, (excess.min(), excess.max())
    theta = rng.uniform(-np.pi, np.pi, 300)
    a = np.abs((theta - phi + np.pi / 2) % np.pi - np.pi / 2)  # turn to the nearer radial heading
    upper = v_si + np.sqrt(2 * Q * float(robot.r_omega)) * a
    got = V(theta)
    assert np.all(got >= v_si - 0.01), np.min(got - v_si)
    assert np.all(got <= upper + 0.1), np.max(got - upper)
    assert np.mean(got / v_si - 1.0) >= 0.05  # the heading matters: not the heading-blind value
    # Reversing is free: V(p, theta) = V(p, theta + pi), and theta is periodic.
    np.testing.assert_allclose(V(theta + np.pi), got, atol=1e-4)
    np.testing.assert_allclose(V(theta + 2 * np.pi), got, atol=1e-4)


def test_unicycle_policy_drives_straight_in_when_facing_the_disc(unicycle_solution):
    robot, sol = unicycle_solution
    rng = np.random.default_rng(1)
    r, phi = rng.uniform(1.5, 3.0, 100), rng.uniform(-np.pi, np.pi, 100)
    x = np.stack([r * np.cos(phi), r * np.sin(phi), phi + np.pi], -1)  # heading at the centre
    u = np.asarray(sol.policy(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(u[:, 0], 1.0, atol=0.1)  # v* = sqrt(2q)
    assert np.mean(np.abs(u[:, 1])) <= 0.2, np.mean(np.abs(u[:, 1]))  # omega* = 0


def _di_1d(d, c0, q=Q):
    """Double integrator, distance ``d`` to a target reached at any speed, speed ``c0`` towards it,
    cost 1/2 a^2 + q, no discount. Pontryagin with a free final speed and time gives
    ``a(t) = alpha (T - t)`` with ``alpha c0 + alpha^2 T^2 / 2 = q`` and
    ``d = c0 T + alpha T^3 / 3``; ``V = alpha^2 T^3 / 6 + q T``, ``a(0) = alpha T``.
    At rest: ``V = (4 q / 3) sqrt(3 d / sqrt(2 q))``."""
    def alpha(T):
        return (-c0 + np.sqrt(c0**2 + 2 * q * T**2)) / T**2

    lo, hi = 1e-6, 100.0
    for _ in range(100):
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if c0 * mid + alpha(mid) * mid**3 / 3 < d else (lo, mid)
    T = 0.5 * (lo + hi)
    return alpha(T) ** 2 * T**3 / 6 + q * T, alpha(T) * T


def test_di_1d_reference_at_rest():
    V, a0 = _di_1d(1.5, 0.0)
    assert V == pytest.approx(4 * Q / 3 * np.sqrt(3 * 1.5 / np.sqrt(2 * Q)), rel=1e-6)
    assert a0 == pytest.approx(np.sqrt(2 * Q), rel=1e-6)


def test_double_integrator_matches_the_radial_1d_solution():
    """4-D grid (21^2 positions, h = 0.3; 11^2 relative velocities up to 1.5) on a static disc:
    radial starts (distance 0.4-1.5, radial speed -0.5 to 1 towards the disc) against the 1-D
    solution, which is the 2-D optimum by symmetry. Measured: V rel. RMSE 0.050, pointwise
    +1.8 % to +9.9 % (the grid overestimates), policy cosine with the radial direction 0.9999,
    its magnitude within 6 % on average."""
    robot, shape = DoubleIntegrator(), Circle(1.0)
    axes = default_axes(robot, extent=3.0, n=21, speed_max=1.5, n_speed=11)
    controls = polar_controls(robot, 2.0, n_directions=16, n_magnitudes=4, smallest=0.15)
    sol = grid_solve_nd(robot, shape, jnp.zeros(2), Q, 0.0, axes=axes, controls=controls)
    assert bool(sol.converged)
    rng = np.random.default_rng(0)
    d, c0, phi = rng.uniform(0.4, 1.5, 150), rng.uniform(-0.5, 1.0, 150), rng.uniform(-np.pi, np.pi, 150)
    e = np.stack([np.cos(phi), np.sin(phi)], -1)
    x = jnp.asarray(np.concatenate([(1 + d)[:, None] * e, -c0[:, None] * e], -1), jnp.float32)
    ref = np.array([_di_1d(a, b) for a, b in zip(d, c0)])
    V = np.asarray(sol.value(x))
    rel = V / ref[:, 0] - 1.0
    rmse = np.sqrt(np.mean((V - ref[:, 0]) ** 2) / np.mean(ref[:, 0] ** 2))
    assert rmse <= 0.08 and rel.min() >= -0.03 and rel.max() <= 0.15, (rmse, rel.min(), rel.max())
    u = np.asarray(sol.policy(x))
    norm = np.linalg.norm(u, axis=-1)
    assert np.mean(np.sum(u * -e, -1) / norm) >= 0.99
    assert np.mean(np.abs(norm / ref[:, 1] - 1.0)) <= 0.12


def test_periodic_interpolation_wraps():
    axes = (Axis(-1.0, 1.0, 5, False), Axis(-np.pi, np.pi, 16, True))
    nodes = np.meshgrid(axes[0].nodes(), axes[1].nodes(), indexing="ij")
    field = jnp.asarray((nodes[0] + np.cos(nodes[1])).reshape(-1), jnp.float32)
    pts = jnp.asarray([[0.5, np.pi - 0.01], [0.5, -np.pi + 0.01], [0.5, np.pi - 0.01 + 2 * np.pi],
                       [3.0, 0.0]], jnp.float32)
    got = np.asarray(_interp(axes, field, pts))
    np.testing.assert_allclose(got[:3], 0.5 - 1.0, atol=0.01)  # cos is about -1 on both sides of pi
    np.testing.assert_allclose(got[3], 1.0 + 1.0, atol=1e-5)  # clamped on the non-periodic axis


def test_axes_must_match_the_state():
    with pytest.raises(ValueError, match="axes must have one entry per state coordinate"):
        grid_solve_nd(Unicycle(), Circle(1.0), jnp.zeros(2), Q, 0.0, axes=default_axes(SingleIntegrator()))


def test_unicycle_evaluation_headings_avoid_the_forward_reverse_ties():
    """The unicycle's metric is well posed on ``evaluation_states``. Facing along an axis-aligned
    face of the rectangle, a heading perpendicular to the face is a tie of driving forward and
    reversing: u* is not unique there, and a reference's policy is an arbitrary pick. The
    evaluation headings sit half a step off the axes, so two heading resolutions of the same
    solver (24 and 48 nodes, static 4x2 rectangle, discount 0.1) agree there as on random
    headings, and clearly better than on headings through the ties. Measured: cosine 0.975 on
    the evaluation headings, 0.989 on random ones, 0.951 on the node headings -pi + 2 pi k / 16."""
    from hjb_jax.reference.choice import N_EXTRA, evaluation_states

    robot, shape = Unicycle(0.1), Rectangle(4.0, 2.0)
    sols = [grid_solve_nd(robot, shape, jnp.zeros(2), Q, 0.1, axes=default_axes(robot, extent=4.5, n=37, n_theta=nt))
            for nt in (24, 48)]
    X = np.asarray(evaluation_states(shape, 3.5, 0.25, robot))
    pos = X[: len(X) // N_EXTRA, :2]  # heading-major: every position at one heading, then the next
    assert np.allclose(X[:: len(pos), 2], -np.pi + 2 * np.pi * (np.arange(N_EXTRA) + 0.5) / N_EXTRA, atol=1e-6)
    on_nodes = np.c_[np.repeat(pos, N_EXTRA, 0), np.tile(-np.pi + 2 * np.pi * np.arange(N_EXTRA) / N_EXTRA, len(pos))]
    rand = np.c_[np.repeat(pos, N_EXTRA, 0), np.random.default_rng(0).uniform(-np.pi, np.pi, len(X))]
    L = np.sqrt(np.asarray(robot.R))

    def cos(x):
        a, b = (np.asarray(s.policy(jnp.asarray(x))) @ L for s in sols)
        norms = np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1)
        return float(np.mean(np.sum(a * b, 1) / np.maximum(norms, 1e-30)))

    c_eval, c_rand, c_nodes = cos(X), cos(rand), cos(on_nodes)
    assert c_eval >= 0.96 and abs(c_eval - c_rand) <= 0.02, (c_eval, c_rand)
    assert c_nodes <= c_eval - 0.02, (c_nodes, c_eval)
