"""Constraint and feature rows, dense or sparse, behind one small interface.

The maximal-subsolution QP and the actor's Levenberg-Marquardt fit need three
products with a matrix of rows ``A`` (M, n): ``A z``, ``A^T y`` and the weighted
Gram matrix ``A^T diag(w) A``. A dense basis (the GP of Eq. (7), the MLP's heads)
gives :class:`DenseRows`; a basis with local support (``hjb_jax.models.bspline``)
gives :class:`SparseRows`, where row ``i`` holds ``k`` values at ``k`` distinct
columns, so the three products cost ``O(M k)``, ``O(M k)`` and ``O(M k^2)``
instead of ``O(M n)``, ``O(M n)`` and ``O(M n^2)``. Both are pytrees and work
under ``jit`` and ``vmap``.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from hjb_jax.models.banded import BlockTridiag


class DenseRows(eqx.Module):
    """Rows as a dense (M, n) matrix."""

    a: Float[Array, "M n"]

    @property
    def n(self) -> int:
        return self.a.shape[1]

    @property
    def m(self) -> int:
        return self.a.shape[0]

    def matvec(self, z: Float[Array, " n"]) -> Float[Array, " M"]:
        return self.a @ z

    def rmatvec(self, y: Float[Array, " M"]) -> Float[Array, " n"]:
        # ``y @ A``, not ``A.T @ y``: XLA's CPU backend runs the latter as a strided GEMV about
        # 9x slower (measured at M = 44,000, n = 529, float64).
        return y @ self.a

    band = None  # no band structure: the Gram matrix is dense

    def gram(self, w: Float[Array, " M"]) -> Float[Array, "n n"]:
        """``A^T diag(w) A``: (n, n)."""
        return (self.a.T * w) @ self.a

    def normal(self, w: Float[Array, " M"]) -> Float[Array, "n n"]:
        """``A^T diag(w) A`` in the storage a Newton solve should use: here dense."""
        return self.gram(w)

    def scale(self, s: Float[Array, " M"]) -> DenseRows:
        """Row ``i`` times ``s_i``."""
        return DenseRows(self.a * s[:, None])

    def norms(self) -> Float[Array, " M"]:
        return jnp.linalg.norm(self.a, axis=1)

    def dense(self) -> Float[Array, "M n"]:
        return self.a

    def column_counts(self) -> Int[Array, " n"]:
        """How many rows touch each column (a non-zero entry)."""
        return jnp.sum(self.a != 0, axis=0)

    def take(self, i: Int[Array, " K"]) -> DenseRows:
        """Rows ``i`` (an index array or slice)."""
        return DenseRows(self.a[i])

    def matmat(self, Z: Float[Array, "n m"]) -> Float[Array, "M m"]:
        return self.a @ Z

    def outer(self, g: Float[Array, "M m"]) -> DenseRows:
        """Row ``i`` becomes ``A_i kron g_i`` over ``n m`` columns (column ``j m + c``)."""
        M, n = self.a.shape
        return DenseRows((self.a[:, :, None] * g[:, None, :]).reshape(M, n * g.shape[1]))


class SparseRows(eqx.Module):
    """Row ``i`` is ``sum_j val[i, j] e_{idx[i, j]}``: ``k`` distinct columns per row.

    Attributes:
        idx: (M, k) column indices (distinct within a row).
        val: (M, k) values.
        n: static number of columns.
        stencil: static column offsets ``o`` (k,) when every row's columns are
            ``idx[i, 0] - o[0] + o`` (a local basis on a grid: the B-spline's 4^d nodes
            around a cell). The Gram matrix is then summed per cell first, a
            segment sum into (n, k^2) instead of a scatter into (n, n): measured
            2.5x faster at M = 206,000, n = 1,600, k = 16.
    """

    idx: Int[Array, "M k"]
    val: Float[Array, "M k"]
    n: int = eqx.field(static=True)
    stencil: tuple[int, ...] | None = eqx.field(static=True, default=None)
    CHUNK = 4096  # rows per step of the Gram matrix's scan

    @property
    def m(self) -> int:
        return self.idx.shape[0]

    def matvec(self, z: Float[Array, " n"]) -> Float[Array, " M"]:
        return jnp.sum(self.val * z[self.idx], axis=1)

    def rmatvec(self, y: Float[Array, " M"]) -> Float[Array, " n"]:
        return jnp.zeros(self.n, self.val.dtype).at[self.idx].add(self.val * y[:, None])

    def gram(self, w: Float[Array, " M"]) -> Float[Array, "n n"]:
        """``A^T diag(w) A`` as a dense (n, n) matrix, assembled from the M k^2 products."""
        H = jnp.zeros((self.n, self.n), self.val.dtype)
        if self.stencil is None:
            blocks = (w[:, None, None] * self.val[:, :, None]) * self.val[:, None, :]
            return H.at[self.idx[:, :, None], self.idx[:, None, :]].add(blocks)
        cols, cell = self._cell_gram(w)
        return H.at[cols[:, :, None], cols[:, None, :]].add(cell, mode="drop")  # empty cells past the end drop

    @property
    def band(self) -> int | None:
        """Width of the stencil (``max - min`` column offset): the Gram matrix is zero beyond it.
        ``None`` without a stencil."""
        return None if self.stencil is None else max(max(self.stencil) - min(self.stencil), 1)

    def _cell_gram(self, w):
        """Per-cell sums of the rows' ``k x k`` products: ``(cols (n, k), blocks (n, k, k))``,
        :meth:`_cell_tri` mirrored per cell."""
        k = len(self.stencil)
        iu, ju = np.triu_indices(k)
        cell_tri = self._cell_tri(w)
        pos = np.zeros((k, k), np.int32)
        pos[iu, ju] = np.arange(iu.size)
        pos[ju, iu] = np.arange(iu.size)
        cell = cell_tri[:, pos]  # (n, k, k), symmetric
        o = jnp.asarray(self.stencil, self.idx.dtype)
        cols = jnp.arange(self.n, dtype=self.idx.dtype)[:, None] + o[None]
        return cols, cell

    def _cell_tri(self, w):
        """Per-cell sums of the rows' ``k x k`` products on and above the diagonal: (n, k (k + 1) / 2)
        in ``np.triu_indices(k)`` order, cell ``p`` holding the rows whose columns are ``p + stencil``.

        Only those ``k (k + 1) / 2`` products are formed and summed (the sum over ``M`` rows is the
        cost)."""
        k = len(self.stencil)
        o = jnp.asarray(self.stencil, self.idx.dtype)
        iu, ju = np.triu_indices(k)
        base = self.idx[:, 0] - o[0]  # rows of one cell share a base: sum them first
        # In chunks of rows under a scan: the (chunk, k (k + 1) / 2) products stay in cache
        # instead of an (M, 136) float64 array written and read back (3x faster at M = 428,000,
        # n = 6,536, k = 16, measured on this 2-core CPU). Padding rows have zero weight.
        C = min(self.CHUNK, self.m)
        pad = -self.m % C
        wv = jnp.pad(w, (0, pad)).reshape(-1, C)
        vv = jnp.pad(self.val, ((0, pad), (0, 0))).reshape(-1, C, k)
        bv = jnp.pad(base, (0, pad)).reshape(-1, C)

        def add(acc, xs):
            w_c, v_c, b_c = xs
            return acc.at[b_c].add((w_c[:, None] * v_c[:, iu]) * v_c[:, ju]), None

        return jax.lax.scan(add, jnp.zeros((self.n, iu.size), self.val.dtype), (wv, vv, bv))[0]

    def normal(self, w: Float[Array, " M"]) -> BlockTridiag | Float[Array, "n n"]:
        """``A^T diag(w) A`` in the storage a Newton solve should use: block tridiagonal in blocks
        of ``band`` on a grid stencil, dense otherwise."""
        return self.gram(w) if self.stencil is None else self.gram_banded(w)

    def gram_banded(self, w: Float[Array, " M"], b: int | None = None) -> BlockTridiag:
        """``A^T diag(w) A`` as a :class:`~hjb_jax.models.banded.BlockTridiag` in blocks of
        ``b >= band`` (default ``band``): ``2 n b`` numbers instead of ``n^2``. Needs a stencil."""
        if self.stencil is None:
            raise ValueError("SparseRows.gram_banded needs rows on a grid stencil")
        b = self.band if b is None else b
        if b < self.band:
            raise ValueError(f"SparseRows.gram_banded: block size {b} is below the stencil width {self.band}")
        return BlockTridiag.scatter_cells(self.n, b, self.stencil, self._cell_tri(w))

    def scale(self, s: Float[Array, " M"]) -> SparseRows:
        return SparseRows(self.idx, self.val * s[:, None], self.n, self.stencil)

    def norms(self) -> Float[Array, " M"]:
        return jnp.linalg.norm(self.val, axis=1)  # the columns of a row are distinct

    def dense(self) -> Float[Array, "M n"]:
        """The (M, n) matrix (for tests and small problems)."""
        rows = jnp.arange(self.m)[:, None]
        return jnp.zeros((self.m, self.n), self.val.dtype).at[rows, self.idx].add(self.val)

    def column_counts(self) -> Int[Array, " n"]:
        return jnp.zeros(self.n, jnp.int32).at[self.idx].add((self.val != 0).astype(jnp.int32))

    def take(self, i: Int[Array, " K"]) -> SparseRows:
        return SparseRows(self.idx[i], self.val[i], self.n, self.stencil)

    def matmat(self, Z: Float[Array, "n m"]) -> Float[Array, "M m"]:
        return jnp.einsum("ik,ikm->im", self.val, Z[self.idx])

    def outer(self, g: Float[Array, "M m"]) -> SparseRows:
        M, k = self.idx.shape
        m = g.shape[1]
        idx = (self.idx[:, :, None] * m + jnp.arange(m)[None, None, :]).reshape(M, k * m)
        st = None if self.stencil is None else tuple(int(o) * m + c for o in self.stencil for c in range(m))
        return SparseRows(idx, (self.val[:, :, None] * g[:, None, :]).reshape(M, k * m), self.n * m, st)


def concat_rows(parts: list):
    """Stack row blocks of one kind (all dense, or all sparse with the same ``k`` and ``n``)."""
    if all(isinstance(p, DenseRows) for p in parts):
        return DenseRows(jnp.concatenate([p.a for p in parts]))
    if all(isinstance(p, SparseRows) for p in parts):
        ks, ns, sts = {p.idx.shape[1] for p in parts}, {p.n for p in parts}, {p.stencil for p in parts}
        if len(ks) != 1 or len(ns) != 1:
            raise ValueError(f"concat_rows: sparse blocks need one k and one n (got k {ks}, n {ns})")
        return SparseRows(jnp.concatenate([p.idx for p in parts]), jnp.concatenate([p.val for p in parts]), ns.pop(),
                          sts.pop() if len(sts) == 1 else None)
    raise TypeError(f"concat_rows: mixed row kinds {[type(p).__name__ for p in parts]}")


def combine(a, b, ca, cb):
    """``ca a + cb b`` for two row sets over the same columns (dense, or sparse with the same ``idx``:
    a model's feature and directional rows at the same points)."""
    if isinstance(a, DenseRows) and isinstance(b, DenseRows):
        return DenseRows(ca * a.a + cb * b.a)
    if isinstance(a, SparseRows) and isinstance(b, SparseRows):
        return SparseRows(a.idx, ca * a.val + cb * b.val, a.n, a.stencil)
    raise TypeError(f"combine: mixed row kinds {type(a).__name__}, {type(b).__name__}")


def as_rows(a) -> DenseRows | SparseRows:
    """``a`` itself if it is rows already, else a dense (M, n) array wrapped as :class:`DenseRows`."""
    return a if isinstance(a, (DenseRows, SparseRows)) else DenseRows(jnp.asarray(a))
