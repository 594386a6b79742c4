"""The interior-point QP behind the critic fit, against piqp (an independent solver)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import piqp

from hjb_jax.learn.ipm import solve_qp


def _problem(seed, n=20, M=150):
    rng = np.random.default_rng(seed)
    A = rng.normal(size=(M, n))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = rng.uniform(0.2, 1.5, M)
    b[:5] = 0.0  # some rows active at the start point z = 0
    c = -rng.uniform(0.1, 1.0, n)
    P = np.diag(rng.uniform(1e-3, 1e-1, n))
    return P, c, A, b


def _piqp(P, c, A, b):
    solver = piqp.DenseSolver()
    solver.settings.eps_abs = 1e-10
    solver.settings.eps_rel = 1e-10
    solver.setup(P=np.asfortranarray(P), c=c, G=np.asfortranarray(A), h_u=b)
    status = solver.solve()
    assert status == piqp.PIQP_SOLVED, status
    return np.array(solver.result.x)


def test_ipm_matches_piqp_and_reports_convergence():
    for seed in range(4):
        P, c, A, b = _problem(seed)
        with jax.enable_x64(True):
            r = jax.jit(solve_qp)(jnp.asarray(P), jnp.asarray(c), jnp.asarray(A), jnp.asarray(b))
        ref = _piqp(P, c, A, b)
        assert bool(r.converged)
        z = np.asarray(r.z)
        f = lambda v: 0.5 * v @ P @ v + c @ v  # noqa: E731
        # the objective is flat (P ~ 1e-2): compare values tightly, points loosely
        assert f(z) <= f(ref) + 1e-5 * (1 + abs(f(ref))), (f(z), f(ref))  # the IPM stops at tol 1e-5
        np.testing.assert_allclose(z, ref, atol=5e-3 * max(1.0, np.abs(ref).max()))  # measured 1.1e-3
        assert float(np.max(A @ np.asarray(r.z) - b)) <= 1e-7
        assert int(r.iterations) < 50


def test_the_starting_multipliers_change_the_path_not_the_optimum():
    """``dual_start`` (the B-spline default's 1e-3, and 1e-2) reaches piqp's optimum as the
    default 1.0 does: the start moves the central path's first iterates only."""
    for seed in range(3):
        P, c, A, b = _problem(seed)
        ref = _piqp(P, c, A, b)
        f = lambda v: 0.5 * v @ P @ v + c @ v  # noqa: E731
        for y0 in (1e-3, 1e-2):
            with jax.enable_x64(True):
                r = jax.jit(solve_qp, static_argnames="dual_start")(
                    jnp.asarray(P), jnp.asarray(c), jnp.asarray(A), jnp.asarray(b), dual_start=y0)
            assert bool(r.converged), (seed, y0)
            z = np.asarray(r.z)
            assert f(z) <= f(ref) + 1e-5 * (1 + abs(f(ref))), (seed, y0, f(z), f(ref))
            np.testing.assert_allclose(z, ref, atol=5e-3 * max(1.0, np.abs(ref).max()))
            assert float(np.max(A @ z - b)) <= 1e-7


def test_ipm_flags_a_budget_that_is_too_small():
    P, c, A, b = _problem(0)
    with jax.enable_x64(True):
        r = solve_qp(jnp.asarray(P), jnp.asarray(c), jnp.asarray(A), jnp.asarray(b), iters=2)
    assert not bool(r.converged)
    assert np.all(np.isfinite(np.asarray(r.z)))


def test_working_set_solve_equals_the_full_solve():
    """Constraint generation on a working set of 60 of 600 rows reaches the full QP's solution
    (strictly convex: one optimum), takes more than one round, and flags a round cap too small."""
    from hjb_jax.learn.ipm import solve_qp_working_set

    rng = np.random.default_rng(7)
    n, M = 12, 600
    A = rng.normal(size=(M, n))
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = rng.uniform(0.5, 3.0, M)
    c = -rng.uniform(0.5, 1.0, n)
    P = np.diag(rng.uniform(0.05, 0.2, n))
    args = tuple(jnp.asarray(a) for a in (P, c, A, b))
    with jax.enable_x64(True):
        args = tuple(jnp.asarray(a, jnp.float64) for a in (P, c, A, b))
        full = jax.jit(solve_qp)(*args, tol=1e-8)
        ws = jax.jit(lambda *a: solve_qp_working_set(*a, size=60, rounds=10, tol=1e-8))(*args)
        capped = jax.jit(lambda *a: solve_qp_working_set(*a, size=60, rounds=1, tol=1e-8))(*args)
        whole = jax.jit(lambda *a: solve_qp_working_set(*a, size=M, tol=1e-8))(*args)
    ref = _piqp(P, c, A, b)
    assert bool(full.converged) and bool(ws.converged)
    assert int(ws.rounds) >= 2, int(ws.rounds)  # the first working set alone is not enough
    np.testing.assert_allclose(np.asarray(ws.z), ref, atol=1e-5 * max(1.0, np.abs(ref).max()))
    np.testing.assert_allclose(np.asarray(ws.z), np.asarray(full.z), atol=1e-5 * max(1.0, np.abs(ref).max()))
    assert float(np.max(A @ np.asarray(ws.z) - b)) <= 1e-7  # every row, not only the working set
    assert int(np.sum(np.asarray(ws.y) > 0)) <= 60  # multipliers only on the final working set
    assert not bool(capped.converged) and float(capped.primal_residual) > 1e-6
    np.testing.assert_allclose(np.asarray(whole.z), np.asarray(full.z), rtol=0, atol=1e-12)
