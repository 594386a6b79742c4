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

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.rows import as_rows


def cast_floats(tree, dtype):
    """``tree`` with every floating-point array cast to ``dtype`` (ints, bools and static leaves
    kept): the float64 solves (``subsolution``, ``posterior``, ``continual``) cast their inputs
    with it, inside their compiled program where they can (eagerly it dispatches once per leaf)."""
    return jax.tree.map(lambda a: a.astype(dtype) if eqx.is_inexact_array(a) else a, tree)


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
        iterations: predictor-corrector iterations taken (stops early at ``tol``); summed over
            the rounds of :func:`solve_qp_working_set`.
        rounds: working-set rounds (1 for :func:`solve_qp`).
    """

    z: Float[Array, " n"]
    y: Float[Array, " M"]
    gap: Float[Array, ""]
    primal_residual: Float[Array, ""]
    dual_residual: Float[Array, ""]
    converged: Bool[Array, ""]
    iterations: jax.Array
    rounds: jax.Array = 1


def newton_shift(H, P, n: int, reg: float, reg_cap: float):
    """The diagonal shift added to the Newton matrix ``H = P + A^T W A`` before its Cholesky factor.

    ``reg * trace(H) / n`` keeps the factor well conditioned as the weights ``W = y / s`` of the
    binding rows grow toward the end of the path, but it grows with them (as ``1 / mu``) while the
    directions that no binding row constrains see only ``P``: a shift above ``P``'s scale shrinks the
    Newton step there, and the dual residual stops falling. That stalled the maximal-subsolution QP
    of a 10,000-transition batch at a relative dual residual of 1.4e-4 whatever the iteration budget
    (tolerance 1e-7; the shift reached 1e9 times ``trace(P) / n`` while the gap fell to 1e-30), and
    biased the solution it stopped at (|z| 42.7 against 45.1 converged). So the shift is capped at
    ``reg_cap * trace(P) / n`` (when ``P`` has a positive trace; otherwise uncapped).
    """
    shift = reg * trace(H) / n
    scale = trace(P) / n
    return jnp.where(scale > 0, jnp.minimum(shift, reg_cap * scale), shift)


def _max_step(v, dv):
    """Largest a in (0, 1] with v + a dv >= 0 (v > 0)."""
    ratio = jnp.where(dv < 0, -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, initial=jnp.inf))


def solve_qp(P: Float[Array, "n n"], c: Float[Array, " n"], A,
             b: Float[Array, " M"], iters: int = 40, tol: float = 1e-5,
             reg: float = 1e-9, dual_start: float = 1.0, reg_cap: float = 1e-4) -> IPMResult:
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
        dual_start: every multiplier's starting value (the slacks start at ``max(b, 1)``). The
            maximal-subsolution QP's multipliers are small (they sum the rows to the mean feature
            vector): on the B-spline critic 1e-3 took 15 iterations where 1.0 took 20 to 22, to the
            same V (rectangle and car, 400,000 rows); the dense GP's took 19 either way.
        reg_cap: the shift's cap relative to ``trace(P) / n`` (:func:`newton_shift`).
    """
    A = as_rows(A)
    if isinstance(P, BlockTridiag) != (A.band is not None):
        raise ValueError("solve_qp: P must be a BlockTridiag exactly when the rows are on a grid stencil "
                         f"(got P {type(P).__name__}, rows band {A.band})")
    n, M = c.shape[0], b.shape[0]
    dt = c.dtype
    z = jnp.zeros(n, dt)
    s = jnp.maximum(b - A.matvec(z), 1.0)
    y = jnp.full(M, dual_start, dt)

    # The loop carries ``A z`` and ``A^T y`` (updated by the step's own ``A dz`` and one product
    # ``A^T (y_new - y)``): three row passes ``A^T`` and two ``A`` per iteration instead of four each
    # (each pass costs O(M k); they were half of an iteration at 400,000 rows).
    def newton(z, s, y, Az, Aty):
        rd = P @ z + c + Aty
        rp = Az + s - b
        w = y / s
        H = P + A.normal(w)  # P must share the rows' storage (dense, or blocks of their band)
        H = add_identity(H, newton_shift(H, P, n, reg, reg_cap))
        solve_H = spd_solver(H)

        def solve(rc):
            rhs = -rd - A.rmatvec(w * rp - rc / s)
            dz = solve_H(rhs)
            Adz = A.matvec(dz)
            ds = -rp - Adz
            dy = -(rc + y * ds) / s
            return dz, ds, dy, Adz

        return solve

    def body(carry):
        z, s, y, Az, Aty = carry
        mu = jnp.dot(s, y) / M
        solve = newton(z, s, y, Az, Aty)
        _, ds_a, dy_a, _ = solve(s * y)
        a_aff = jnp.minimum(_max_step(s, ds_a), _max_step(y, dy_a))
        mu_aff = jnp.dot(s + a_aff * ds_a, y + a_aff * dy_a) / M
        sigma = (mu_aff / jnp.maximum(mu, 1e-30)) ** 3
        dz, ds, dy, Adz = solve(s * y + ds_a * dy_a - sigma * mu)
        a = 0.99 * jnp.minimum(_max_step(s, ds), _max_step(y, dy))
        y_new = jnp.maximum(y + a * dy, 1e-30)
        new = (z + a * dz, jnp.maximum(s + a * ds, 1e-30), y_new, Az + a * Adz, Aty + A.rmatvec(y_new - y))
        # A failed factorisation (round-off at the end of the path) keeps the last iterate.
        bad = ~(jnp.all(jnp.isfinite(new[0])) & jnp.all(jnp.isfinite(new[2])))
        return jax.tree.map(lambda o, n_: jnp.where(bad, o, n_), carry, new)

    def dual_residual(z, aty):
        return jnp.max(jnp.abs(P @ z + c + aty)) / (1.0 + jnp.max(jnp.abs(c)) + jnp.max(jnp.abs(aty)))

    def small(z, s, y, Az, Aty):
        pres = jnp.max(jnp.abs(Az + s - b), initial=0.0) / (1 + jnp.max(jnp.abs(b), initial=0.0))
        dres = dual_residual(z, Aty)
        # Stop once primal feasible with the gap closed. The dual residual need only be within
        # the ``converged`` bound (1e2 tol): on hard data it stalls near 3e-5 while the gap
        # keeps shrinking, and the 28 further iterations that a 1e-5 target cost on one seed
        # changed V by nothing (V rel. RMSE 0.0620 at 22 and at 50 iterations).
        return (pres < tol) & (dres < 1e2 * tol) & (jnp.dot(s, y) / max(M, 1) < 0.1 * tol)

    def cond(carry):
        k, *rest = carry
        return (k < iters) & ~small(*rest)

    def step(carry):
        k, *rest = carry
        return (k + 1,) + body(tuple(rest))

    n_it, z, s, y, _, _ = jax.lax.while_loop(cond, step, (jnp.asarray(0), z, s, y, A.matvec(z), A.rmatvec(y)))
    pres = jnp.max(jnp.maximum(A.matvec(z) - b, 0.0), initial=0.0)  # afresh, not the carried products
    dres = dual_residual(z, A.rmatvec(y))
    gap = jnp.dot(s, y) / max(M, 1)
    ok = ((pres <= tol * (1 + jnp.max(jnp.abs(b), initial=0.0)))
          & (dres <= 1e2 * tol) & (gap <= tol))
    return IPMResult(z=z, y=y, gap=gap, primal_residual=pres, dual_residual=dres, converged=ok,
                     iterations=n_it, rounds=jnp.asarray(1))


def solve_qp_working_set(P, c: Float[Array, " n"], A, b: Float[Array, " M"], size: int, rounds: int = 8,
                         iters: int = 40, tol: float = 1e-5, reg: float = 1e-9,
                         priority: Float[Array, " M"] | None = None, dual_start: float = 1.0,
                         reg_cap: float = 1e-4) -> IPMResult:
    """The QP of :func:`solve_qp` by constraint generation on a working set of ``size`` rows.

    Few of the rows bind at the solution (the maximal-subsolution QP of a 400,000-transition
    batch: about 6,000 multipliers above 1e-3 of the largest), so each round solves the QP on
    ``size`` rows only, then evaluates every row at its solution (one product with ``A``) and
    keeps for the next round the ``size`` rows that score highest: the working rows whose
    multiplier is active, then the violated rows by violation, then the rows nearest to
    binding. It stops when no row is violated by more than the interior-point tolerance, or
    after ``rounds`` rounds (``converged`` is false then). A solution that satisfies every row
    and the optimality conditions on its working set is optimal for the whole QP (the
    multipliers of the other rows are zero), so the answer is the full solve's, to tolerance.

    Args:
        P, c, A, b, iters, tol, reg, dual_start, reg_cap: as :func:`solve_qp` (``iters`` per round).
        size: working-set rows (static). ``size >= M`` solves the whole QP at once.
        rounds: most rounds (static).
        priority: (M,) score of the rows for the first working set (highest first); default
            ``-b`` (rows tight at ``z = 0`` first).

    Returns:
        :class:`IPMResult` over all ``M`` rows: ``y`` is zero off the final working set,
        ``primal_residual`` is the largest violation over every row, ``iterations`` the sum
        over rounds, ``rounds`` the rounds taken.
    """
    A = as_rows(A)
    M = b.shape[0]
    if size >= M:
        return solve_qp(P, c, A, b, iters=iters, tol=tol, reg=reg, reg_cap=reg_cap)
    # Unit rows: a violation is a distance in z. Absolute, not relative to |b|_inf as inside
    # solve_qp: one row of tiny norm has a huge b, and a relative bound let the other rows
    # stay violated by 1e-2 (V 0.6% off the full solve's on the static rectangle).
    bound = tol

    def solve(idx):
        return solve_qp(P, c, A.take(idx), b[idx], iters=iters, tol=tol, reg=reg, dual_start=dual_start,
                        reg_cap=reg_cap)

    def cond(carry):
        r, _, _, v, _ = carry
        return (r == 0) | ((r < rounds) & (jnp.max(v) > bound))

    def body(carry):  # one interior-point solve in the program, whatever the rounds
        r, _, prev, _, pr = carry
        idx = jax.lax.top_k(pr, size)[1]
        res = solve(idx)
        res = res._replace(iterations=res.iterations + prev.iterations)
        v = A.matvec(res.z) - b  # > 0: violated; <= 0: minus the slack
        active = res.y > 1e-3 * jnp.max(res.y)
        return r + 1, idx, res, v, v.at[idx].add(jnp.where(active, 1.0 + jnp.abs(v[idx]), 0.0))

    idx0 = jnp.zeros(size, jnp.int32)
    res0 = jax.eval_shape(solve, idx0)
    res0 = jax.tree.map(lambda a: jnp.zeros(a.shape, a.dtype), res0)
    pr0 = -b if priority is None else priority
    r, idx, res, v, _ = jax.lax.while_loop(cond, body, (jnp.asarray(0), idx0, res0, b * 0, pr0))
    pres = jnp.maximum(jnp.max(v), 0.0)
    return res._replace(y=jnp.zeros(M, res.y.dtype).at[idx].set(res.y), primal_residual=pres,
                        converged=res.converged & (pres <= bound), rounds=r)
