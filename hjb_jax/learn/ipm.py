"""A dense primal-dual interior-point solver for small convex QPs, in pure JAX.

    minimise  1/2 z^T P z + c^T z    subject to   A z <= b,

with ``P`` symmetric positive definite (n, n), ``A`` (M, n), ``b`` (M,). It is the
engine of the maximal-subsolution critic fit (``hjb_jax.learn.rules``): n is the
number of GP base points (hundreds), M the number of sampled transitions (tens of
thousands), so each iteration is dominated by forming ``A^T W A`` (M n^2 flops)
and one Cholesky factorisation (n^3 / 3). Products with ``A^T`` are written
``y @ A``: XLA's CPU backend runs ``A.T @ y`` as a strided GEMV about 9x slower
(measured 112 ms against 12 ms at M = 44,000, n = 529, float64), which made up
half of each iteration.

Algorithm: Mehrotra predictor-corrector on the slack form ``A z + s = b``,
``s, y >= 0``, with an iteration budget under ``lax.while_loop`` (early exit at tolerance) (one trace,
no host round trips) and a convergence flag. The start ``z = 0`` need not be
feasible: the method is an infeasible-start path-following one.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.rows import as_rows


def spd_solver(H):
    """``rhs -> H^{-1} rhs`` for a dense SPD array or a :class:`BlockTridiag` (one Cholesky)."""
    if isinstance(H, BlockTridiag):
        return H.cholesky().solve
    L = jnp.linalg.cholesky(H)
    return lambda rhs: jax.scipy.linalg.cho_solve((L, True), rhs)


def add_identity(H, c):
    """``H + c I`` for a dense array or a :class:`BlockTridiag`."""
    return H.add_identity(c) if isinstance(H, BlockTridiag) else H + c * jnp.eye(H.shape[0], dtype=H.dtype)


def trace(H):
    return H.trace() if isinstance(H, BlockTridiag) else jnp.trace(H)


class IPMResult(NamedTuple):
    """Solution and diagnostics.

    Attributes:
        z: (n,) primal solution.
        y: (M,) constraint multipliers (>= 0).
        gap: final mean complementarity ``s^T y / M``.
        primal_residual: ``max(A z - b, 0)`` infinity norm.
        dual_residual: infinity norm of ``P z + c + A^T y``, relative to ``1 + |c| + |A^T y|``.
        converged: both residuals and the gap below tolerance.
        iterations: predictor-corrector iterations taken (stops early at ``tol``).
    """

    z: Float[Array, " n"]
    y: Float[Array, " M"]
    gap: Float[Array, ""]
    primal_residual: Float[Array, ""]
    dual_residual: Float[Array, ""]
    converged: Bool[Array, ""]
    iterations: jax.Array


def _max_step(v, dv):
    """Largest a in (0, 1] with v + a dv >= 0 (v > 0)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


def solve_qp(P: Float[Array, "n n"], c: Float[Array, " n"], A,
             b: Float[Array, " M"], iters: int = 40, tol: float = 1e-5,
             reg: float = 1e-9) -> IPMResult:
    """Solve the QP above (see module docstring). Pure, jittable, vmappable.

    Args:
        P: (n, n) SPD Hessian, dense or a :class:`~hjb_jax.models.banded.BlockTridiag`
            in blocks of the rows' ``band`` (``SparseRows`` on a grid stencil): the Newton matrix
            is ``P + A.normal(w)``, formed and factored in that storage.  c: (n,) linear term.
        A: (M, n) constraint rows: an array, or a ``DenseRows`` / ``SparseRows``
            (``hjb_jax.models.rows``; the products then cost what the rows cost). Scale
            them to unit norm for conditioning.
        b: (M,) right-hand sides.
        iters: most predictor-corrector iterations (the loop stops early once the primal
            residual is below ``tol``, the mean gap below ``0.1 tol`` and the dual residual
            below ``1e2 tol``).
        tol: convergence tolerance, relative to ``1 + |b|_inf`` / ``1 + |c|_inf``.
        reg: diagonal regularisation of the Newton matrix, relative to its trace.
            Keep it tiny in float64: 1e-5 stalled the dual residual at 1e-3 on the
            moving car (V rel. RMSE 0.097 instead of 0.05); 1e-9 converges in ~20
            iterations.
    """
    A = as_rows(A)
    if isinstance(P, BlockTridiag) != (A.band is not None):
        raise ValueError("solve_qp: P must be a BlockTridiag exactly when the rows are on a grid stencil "
                         f"(got P {type(P).__name__}, rows band {A.band})")
    n, M = c.shape[0], b.shape[0]
    dt = c.dtype
    z = jnp.zeros(n, dt)
    s = jnp.maximum(b - A.matvec(z), 1.0)
    y = jnp.ones(M, dt)

    def newton(z, s, y, rc):
        rd = P @ z + c + A.rmatvec(y)
        rp = A.matvec(z) + s - b
        w = y / s
        H = P + A.normal(w)  # P must share the rows' storage (dense, or blocks of their band)
        H = add_identity(H, reg * trace(H) / n)
        solve_H = spd_solver(H)

        def solve(rc):
            rhs = -rd - A.rmatvec(w * rp - rc / s)
            dz = solve_H(rhs)
            ds = -rp - A.matvec(dz)
            dy = -(rc + y * ds) / s
            return dz, ds, dy

        return solve

    def body(_, carry):
        z, s, y = carry
        mu = jnp.dot(s, y) / M
        solve = newton(z, s, y, None)
        dz_a, ds_a, dy_a = solve(s * y)
        a_aff = jnp.minimum(_max_step(s, ds_a), _max_step(y, dy_a))
        mu_aff = jnp.dot(s + a_aff * ds_a, y + a_aff * dy_a) / M
        sigma = (mu_aff / jnp.maximum(mu, 1e-30)) ** 3
        dz, ds, dy = solve(s * y + ds_a * dy_a - sigma * mu)
        a = 0.99 * jnp.minimum(_max_step(s, ds), _max_step(y, dy))
        new = (z + a * dz, jnp.maximum(s + a * ds, 1e-30), jnp.maximum(y + a * dy, 1e-30))
        # A failed factorisation (round-off at the end of the path) keeps the last iterate.
        bad = ~(jnp.all(jnp.isfinite(new[0])) & jnp.all(jnp.isfinite(new[2])))
        return jax.tree.map(lambda o, n_: jnp.where(bad, o, n_), (z, s, y), new)

    def dual_residual(z, y):
        aty = A.rmatvec(y)
        return jnp.max(jnp.abs(P @ z + c + aty)) / (1.0 + jnp.max(jnp.abs(c)) + jnp.max(jnp.abs(aty)))

    def small(z, s, y):
        pres = jnp.max(jnp.abs(A.matvec(z) + s - b), initial=0.0) / (1 + jnp.max(jnp.abs(b), initial=0.0))
        dres = dual_residual(z, y)
        # Stop once primal feasible with the gap closed. The dual residual need only be within
        # the ``converged`` bound (1e2 tol): on hard data it stalls near 3e-5 while the gap
        # keeps shrinking, and the 28 further iterations that a 1e-5 target cost on one seed
        # changed V by nothing (V rel. RMSE 0.0620 at 22 and at 50 iterations).
        return (pres < tol) & (dres < 1e2 * tol) & (jnp.dot(s, y) / max(M, 1) < 0.1 * tol)

    def cond(carry):
        k, z, s, y = carry
        return (k < iters) & ~small(z, s, y)

    def step(carry):
        k, z, s, y = carry
        return (k + 1,) + body(k, (z, s, y))

    n_it, z, s, y = jax.lax.while_loop(cond, step, (jnp.asarray(0), z, s, y))
    pres = jnp.max(jnp.maximum(A.matvec(z) - b, 0.0), initial=0.0)
    dres = dual_residual(z, y)
    gap = jnp.dot(s, y) / max(M, 1)
    ok = ((pres <= tol * (1 + jnp.max(jnp.abs(b), initial=0.0)))
          & (dres <= 1e2 * tol) & (gap <= tol))
    return IPMResult(z=z, y=y, gap=gap, primal_residual=pres, dual_residual=dres, converged=ok,
                     iterations=n_it)
