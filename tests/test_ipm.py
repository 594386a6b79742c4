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


def test_ipm_flags_a_budget_that_is_too_small():
    P, c, A, b = _problem(0)
    with jax.enable_x64(True):
        r = solve_qp(jnp.asarray(P), jnp.asarray(c), jnp.asarray(A), jnp.asarray(b), iters=2)
    assert not bool(r.converged)
    assert np.all(np.isfinite(np.asarray(r.z)))
