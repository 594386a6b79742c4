"""The interior-point QP behind the critic fit, against piqp (an independent solver)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import piqp
import pytest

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


def _free_directions_problem(seed, n=100, M=3000, k=4, n_free=10):
    """A nearly-LP QP shaped like the maximal-subsolution one: sparse unit rows (``k`` of ``n``
    columns each), a linear term that pushes every weight up, and ``n_free`` columns that no row
    can bound (their entries are all <= 0), so only ``P`` holds them."""
    rng = np.random.default_rng(seed)
    A = np.zeros((M, n))
    for i in range(M):
        A[i, rng.choice(n, k, replace=False)] = rng.normal(size=k)
    A[:, :n_free] = -np.abs(A[:, :n_free])
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    b = rng.uniform(0.0, 1.0, M)
    return 5e-3 * np.eye(n), -rng.uniform(0.1, 1.0, n), A, b


def test_the_newton_shift_is_capped_at_the_scale_of_P():
    """``newton_shift``: ``reg trace(H) / n`` while the rows' weights are small, at most
    ``reg_cap trace(P) / n`` once they grow (as ``1 / mu`` near the end of the path), uncapped for a
    ``P`` of zero trace; a block-tridiagonal ``P`` counts its live entries only (not the padding)."""
    from hjb_jax.learn.ipm import newton_shift
    from hjb_jax.models.banded import BlockTridiag

    n = 10
    P = 1e-2 * jnp.eye(n)
    small, big = P + 1e-3 * jnp.eye(n), P + 1e12 * jnp.eye(n)
    assert float(newton_shift(small, P, n, 1e-9, 1e-4)) == pytest.approx(1e-9 * 1.1e-2)
    assert float(newton_shift(big, P, n, 1e-9, 1e-4)) == pytest.approx(1e-4 * 1e-2)
    assert float(newton_shift(big, 0 * P, n, 1e-9, 1e-4)) == pytest.approx(1e-9 * 1e12, rel=1e-6)
    Pb = BlockTridiag.zeros(n, 4).add_identity(1e-2)  # 12 slots, 10 live
    assert float(newton_shift(Pb.add_identity(1e12), Pb, n, 1e-9, 1e-4)) == pytest.approx(1e-6)


def test_the_dual_residual_converges_where_only_P_holds_some_weights():
    """The shift relative to ``trace(H)`` grew past ``P`` near the end of the path and left the
    dual residual of the unbounded-by-rows directions where it was (the maximal-subsolution QP of a
    10,000-transition batch stalled at 1.4e-4 at tolerance 1e-7). Capped, it falls to 5e-11 to
    1.4e-10 on these three problems (measured); uncapped it stops at 5e-8 to 1.9e-7, 860 to 3,500
    times higher, converged by the 1e2 tol bound but biased."""
    old_residuals, new_residuals = [], []
    for seed in range(3):
        P, c, A, b = _free_directions_problem(seed)
        ref = _piqp(P, c, A, b)
        with jax.enable_x64(True):
            args = tuple(jnp.asarray(a, jnp.float64) for a in (P, c, A, b))
            r = jax.jit(lambda *a: solve_qp(*a, iters=80, tol=1e-7))(*args)
            old = jax.jit(lambda *a: solve_qp(*a, iters=80, tol=1e-7, reg_cap=np.inf))(*args)
        assert bool(r.converged) and float(r.dual_residual) < 1e-8, (seed, float(r.dual_residual))
        # the test has power: uncapped, the residual stays far above
        assert float(old.dual_residual) > 100 * float(r.dual_residual), (seed, float(old.dual_residual))
        old_residuals.append(float(old.dual_residual))
        new_residuals.append(float(r.dual_residual))
        np.testing.assert_allclose(np.asarray(r.z), ref, atol=2e-5 * np.abs(ref).max())
    print("dual residuals, capped and uncapped:", new_residuals, old_residuals)
