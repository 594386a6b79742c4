"""The HJB residual of a learned pair ``(V, u*)``, stored as a field that corrects Eq. (11).

The composer predicts each obstacle's ``Vdot(u)`` model-free through the HJB equality at ``u*``
(Eq. (11), MATH.md section 5): ``grad V . g = -(u* - u_c)^T R`` and
``grad V . (f + g u*) = lambda V - C(u*)``. For a learned pair the equality holds only up to the
residual, and for any input ``u`` the row's error is exactly

    Vdot(u) - Vdot_row(u)  =  A_critic(x, u) - 1/2 (u - u*)^T R (u - u*)  =:  r(x, u),

with ``A_critic = C(x, u) + grad V . xdot - lambda V`` (Eq. (6)): the quadratic terms of the cost
cancel (expand ``C(u) - C(u*)`` around ``u*``), so ``r`` is affine in ``u`` and, where ``u*`` is
the greedy input of ``V``, it does not depend on ``u`` at all. It is read from transitions
``(x, u, xdot, C)`` only: nothing about ``f`` or ``g``.

Where ``r < 0`` the row over-predicts ``Vdot``, and ``h`` can fall below 0 with no row violated:
the learned primitives' grazing collisions in the dense crossing (docs/composition.md, measured
median ``r`` of -0.046 within 0.2 m of the car, 2026-12-24). Adding ``min(r, 0)`` to the row's
offset (``hjb-compose row_residual=true``) makes the row at least as tight as the true one wherever
the field is right, and never looser than Eq. (11).

:func:`fit_row_residual` fits the negative part of ``r`` on held-out transitions (not those the
critic was fitted on: the maximal subsolution holds ``A_critic >= 0`` on its own data and lifts
``V`` between them, which only fresh transitions see) by ridge least squares on a cubic B-spline
(:func:`fit_on_basis`).
"""

from __future__ import annotations

from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.element.cost import Cost
from hjb_jax.element.env import Transition
from hjb_jax.learn.hjb import advantages
from hjb_jax.models.bspline import BSplineModel


@dataclass
class RowResidualSettings:
    """``trainer.row_residual``: the stored field of the row's residual (read by
    ``hjb-compose row_residual=true``).

    Attributes:
        enabled: fit it after training, on as many held-out transitions as the training budget
            (those of the posterior when it is built), and store it in the primitive.
        spacing: node spacing in metres of its cubic B-spline over the relative position,
            refined near the element as the critic is (``model.refine``); past 2-D never finer
            than ``model.knot_spacing``, and the other axes of a robot's state keep the model's
            ``heading_spacing`` and ``speed_spacing`` (``hjb_jax.config.build.build_residual_basis``).
            0.3 was measured in the dense crossing (2026-12-24).
        ridge: relative ridge of :func:`fit_on_basis`.
    """

    enabled: bool = True
    spacing: float = 0.3
    ridge: float = 1e-3


@eqx.filter_jit
def transition_residual(model, tr: Transition, cost: Cost, discount) -> Float[Array, " N"]:
    """``r_i = A_critic(x_i, u_i) - 1/2 (u_i - u*(x_i))^T R (u_i - u*(x_i))`` on flat transitions
    (leaves (N, ...)): (N,). Zero for the exact pair (up to the finite-difference ``xdot``)."""
    adv = advantages(model, tr, cost, discount)
    return adv.critic - adv.actor


MAX_BLOCK_BYTES = 1 << 30  # the cell blocks of _normal_equations: n 16^d float32


def block_bytes(basis: BSplineModel) -> int:
    """Bytes of the cell blocks that :func:`fit_on_basis` sums for ``basis``: ``n 16^d`` float32
    (3 MB for the default 2-D field of 3,068 weights; 0.19 GB for the unicycle's 3-D one of 11,875;
    4.2 GB for the double integrator's 4-D one of 15,876, over :data:`MAX_BLOCK_BYTES`)."""
    return int(basis.n_basis) * (4 ** basis.d) ** 2 * 4


@eqx.filter_jit
def _normal_equations(basis: BSplineModel, x: Float[Array, "N d"], y: Float[Array, " N"], keep=None):
    """The pieces of ``F^T F`` and ``F^T y`` for the design matrix ``F`` of ``basis`` at ``x``, cell by
    cell: every point of one grid cell touches the same ``K = 4^d`` columns, so the Gram matrix is a
    sum of ``K x K`` blocks, one per cell (keyed by its first column).

    ``keep`` (N,) bool: the points to fit (default all). Returns ``blocks (n, K, K)``, ``cols (n, K)``
    (the columns of cell ``c``; rows of empty cells are 0), ``count (n,)`` points per cell and
    ``rhs (n,)``, ``F^T y``."""
    idx, B = basis.local_features(x)
    if keep is not None:
        B, y = jnp.where(keep[:, None], B, 0.0), jnp.where(keep, y, 0.0)
    n = basis.n_basis
    cell = idx[:, 0]
    cols = jnp.zeros((n, idx.shape[1]), idx.dtype).at[cell].set(idx)  # equal rows within a cell
    count = jax.ops.segment_sum(jnp.ones_like(y) if keep is None else keep.astype(y.dtype), cell, n)
    rhs = jnp.zeros(n, y.dtype).at[idx.ravel()].add((B * y[:, None]).ravel())
    if B.shape[1] < 64:  # 2-D: one scatter of the outer products compiles and runs faster
        blocks = jax.ops.segment_sum(B[:, :, None] * B[:, None, :], cell, n)
    else:
        blocks = _cell_blocks(B, cell, n)
    return blocks, cols, count, rhs


def _cell_blocks(B: Float[Array, "N K"], cell, n: int, slot: int = 64) -> Float[Array, "n K K"]:
    """``sum_{i in cell c} B_i B_i^T`` for each of ``n`` cells, by batched matrix products: the points,
    sorted by cell, fill slots of ``slot`` points each (a cell takes ``ceil(count / slot)`` slots,
    zero-padded), each slot's ``K x K`` product is one small matmul, and the slots are summed into
    their cells. For ``K = 64`` (3-D) a scatter of every point's outer product took 4.4 s at
    200,000 points, the slots 1.9 s (one core); for ``K = 16`` (2-D) the scatter is faster: the
    whole fit took 2.2 s cold and 0.65 s warm at 400,000 points against 3.2 s and 0.7 s."""
    N, K = B.shape
    order = jnp.argsort(cell)
    cs = cell[order]
    count = jnp.zeros(n, jnp.int32).at[cell].add(1)
    first = jnp.cumsum(count) - count
    rank = jnp.arange(N, dtype=jnp.int32) - first[cs]
    per_cell = (count + slot - 1) // slot
    offset = jnp.cumsum(per_cell) - per_cell
    n_slots = N // slot + n  # sum_c ceil(count_c / slot) <= N / slot + n
    where = offset[cs] + rank // slot
    Bs = jnp.zeros((n_slots, slot, K), B.dtype).at[where, rank % slot].set(B[order])
    slot_cell = jnp.zeros(n_slots, jnp.int32).at[where].set(cs)
    return jax.ops.segment_sum(jnp.einsum("spk,spl->skl", Bs, Bs), slot_cell, n)


def _solve_normal_equations(blocks, cols, count, rhs, ridge: float, rtol: float = 1e-10) -> np.ndarray:
    """``(F^T F + ridge * mean diag * I)^{-1} F^T y`` from :func:`_normal_equations`' pieces: the Gram
    matrix assembled sparse (float64 on the host) and solved by conjugate gradients with a Jacobi
    preconditioner to relative residual ``rtol``. A sparse LU took 17 s on the unicycle's 3-D
    field (11,875 weights, fill-in) where CG took 1.8 s (668 iterations, 3e-8 of max |w| from the
    LU's solution); 2-D, 0.025 s (187 iterations). Raises ``RuntimeError`` when CG stops short."""
    import scipy.sparse as sp
    import scipy.sparse.linalg as spla

    keep = np.asarray(count) > 0
    blocks, cols = np.asarray(blocks, np.float64)[keep], np.asarray(cols)[keep]
    n, K = rhs.shape[0], cols.shape[1]
    G = sp.coo_matrix((blocks.ravel(), (np.repeat(cols, K, axis=1).ravel(), np.tile(cols, (1, K)).ravel())),
                      shape=(n, n)).tocsr()  # duplicates (cells sharing columns) are summed
    A = (G + ridge * max(float(G.diagonal().mean()), 1e-30) * sp.identity(n, format="csr")).tocsr()
    b = np.asarray(rhs, np.float64)
    maxiter = 20 * n
    w, info = spla.cg(A, b, rtol=rtol, maxiter=maxiter, M=sp.diags(1.0 / A.diagonal()))
    if info != 0:
        raise RuntimeError(f"the field's normal equations ({n:,} weights) did not converge in {maxiter:,} "
                           f"conjugate-gradient iterations (relative residual "
                           f"{np.linalg.norm(A @ w - b) / max(np.linalg.norm(b), 1e-300):.1e}, tolerance {rtol:g})")
    return w


def _check_basis(basis: BSplineModel, ridge: float) -> None:
    if not (np.isfinite(ridge) and ridge > 0):
        raise ValueError(f"ridge must be > 0 (got {ridge})")
    if block_bytes(basis) > MAX_BLOCK_BYTES:
        raise ValueError(f"a field on {basis.n_basis:,} weights in {basis.d} dimensions needs "
                         f"{block_bytes(basis) / 1e9:.1f} GB of Gram blocks (at most {MAX_BLOCK_BYTES / 1e9:.1f} GB): "
                         "use a coarser basis")


def fit_on_basis(basis: BSplineModel, x: Float[ArrayLike, "N d"], y: Float[ArrayLike, " N"],
                 ridge: float = 1e-3) -> BSplineModel:
    """``basis`` with the critic head that fits ``y`` (N,) at ``x`` (N, d) by ridge least squares.

    The Gram matrix is summed cell by cell in one compiled program (each point touches ``4^d``
    weights; :func:`_normal_equations`) and solved sparse on the host (conjugate gradients):
    400,000 points on 1,600 weights took 0.5 s, where scipy's sparse ``F^T F`` alone took 1.1 s
    (2026-12-24, one core).
    ``ridge`` is relative to the Gram matrix's mean diagonal; a weight no point touches gets 0.
    The returned model's ``value(x)`` reads the field. Memory: :func:`block_bytes`; a basis over
    :data:`MAX_BLOCK_BYTES` is refused.
    """
    _check_basis(basis, ridge)
    x = jnp.asarray(x, jnp.float32)
    y = np.asarray(y)
    if x.ndim != 2 or x.shape[1] != basis.d:
        raise ValueError(f"x must be (N, {basis.d}) for this basis (got {tuple(x.shape)})")
    if y.shape != (x.shape[0],) or not np.all(np.isfinite(y)):
        raise ValueError(f"y must be finite with one value per point (got {y.shape[0] if y.ndim else 0} values "
                         f"for {x.shape[0]} points)")
    return _field(basis, _normal_equations(basis, x, jnp.asarray(y, jnp.float32)), ridge)


def _field(basis: BSplineModel, pieces, ridge: float) -> BSplineModel:
    """``basis`` with the critic head that solves the normal equations of ``pieces``."""
    return basis.with_heads(critic_head=jnp.asarray(_solve_normal_equations(*pieces, ridge), jnp.float32))


@eqx.filter_jit
def _residual_pieces(model, tr: Transition, cost: Cost, discount, basis: BSplineModel):
    """:func:`transition_residual` and the normal equations of its negative part, in one program."""
    r = transition_residual(model, tr, cost, discount)
    ok = jnp.isfinite(r)
    return r, ok, _normal_equations(basis, tr.x, jnp.minimum(jnp.where(ok, r, 0.0), 0.0), ok)


def fit_row_residual(model, tr: Transition, cost: Cost, discount, basis: BSplineModel,
                     ridge: float = 1e-3) -> tuple[BSplineModel, dict]:
    """The field of ``min(r, 0)`` (:func:`transition_residual`) over ``basis``, and its figures.

    Args:
        model: the learned pair (``value``, ``grad_value``, ``policy``).
        tr: flat held-out transitions of the element's task (leaves (N, ...)).
        cost, discount: the task's.
        basis: an untrained ``BSplineModel`` on the robot's state axes
            (``hjb_jax.config.build.build_residual_basis``).
        ridge: relative ridge of :func:`fit_on_basis`.

    Returns:
        ``(field, stats)``: ``field.value(x)`` (N, d) -> (N,) reads the fitted negative part (clip it
        at 0: :meth:`hjb_jax.primitive.core.Primitive.row_correction`); ``stats`` holds the
        median of ``r``, the fraction of transitions with ``r < -0.05`` and the RMS of its
        negative part, over the finite ``r`` (a non-finite ``r`` is left out of the fit).
    """
    _check_basis(basis, ridge)
    r, ok, pieces = _residual_pieces(model, tr, cost, discount, basis)
    r, ok = np.asarray(r, np.float64), np.asarray(ok)
    if not np.any(ok):
        raise ValueError("fit_row_residual: the residual is not finite on any transition (NaN or inf model "
                         "outputs)")
    field = _field(basis, pieces, ridge)
    neg = np.minimum(r[ok], 0.0)
    stats = {"row_residual_median": float(np.median(r[ok])), "row_residual_below_0.05": float(np.mean(r[ok] < -0.05)),
             "row_residual_neg_rms": float(np.sqrt(np.mean(neg**2))), "row_residual_transitions": int(ok.sum())}
    return field, stats
