"""Symmetric block-tridiagonal matrices and their Cholesky factor, in pure JAX.

The Gram matrix ``A^T W A`` of a local basis on a tensor grid is banded: a row of
a cubic B-spline touches the ``4^d`` nodes of one cell, whose C-order column
indices span ``w = 3 (s_1 ... s_{d-1} + ... + s_{d-1} + 1)`` (the stencil's
width), so entry ``(r, c)`` is zero once ``|r - c| > w``. Cut the ``n`` columns
into ``nb`` blocks of ``b >= w`` and the matrix is block tridiagonal:

    H = [[D_0, S_0^T,           ],
         [S_0, D_1,   S_1^T,    ],
         [     S_1,   D_2,  ... ]],

stored as ``D`` (nb, b, b) and ``S`` (nb - 1, b, b), ``2 n b`` numbers instead of
``n^2``. Its Cholesky factor has the same pattern and costs ``nb`` dense
``b^3`` steps (a ``lax.scan``), ``O(n b^2)`` instead of ``O(n^3 / 3)``: at the
2-D grid of spacing 0.2 on the disc of radius 5.5 (``n = 3,364``, ``b = 177``)
that is 19 blocks of 177 against one 3,364 matrix. The last block is padded with
the identity, which changes no solution.
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int


def block_count(n: int, b: int) -> int:
    """Number of blocks of size ``b`` that cover ``n`` columns."""
    if b < 1 or n < 1:
        raise ValueError(f"block_count: need n >= 1 and b >= 1 (got n={n}, b={b})")
    return -(-n // b)


class BlockTridiag(eqx.Module):
    """A symmetric block-tridiagonal (n, n) matrix (see the module docstring).

    Attributes:
        diag: (nb, b, b) diagonal blocks (the padding past ``n`` is the identity).
        sub: (nb - 1, b, b) sub-diagonal blocks, ``sub[i] = H[block i + 1, block i]``.
        n: static size of the matrix.
    """

    diag: Float[Array, "nb b b"]
    sub: Float[Array, "nbm1 b b"]
    n: int = eqx.field(static=True)

    @property
    def b(self) -> int:
        return self.diag.shape[-1]

    @property
    def nb(self) -> int:
        return self.diag.shape[0]

    @staticmethod
    def zeros(n: int, b: int, dtype=jnp.float32) -> BlockTridiag:
        """The zero matrix of size ``n`` in blocks of ``b`` (identity on the padding)."""
        nb = block_count(n, b)
        pad = (jnp.arange(nb * b) >= n).astype(dtype).reshape(nb, b)
        diag = pad[:, :, None] * jnp.eye(b, dtype=dtype)[None]
        return BlockTridiag(diag, jnp.zeros((max(nb - 1, 0), b, b), dtype), n)

    @staticmethod
    def scatter(n: int, b: int, rows: Int[Array, "P k"], vals: Float[Array, "P k k"]) -> BlockTridiag:
        """``sum_p sum_{i,j} vals[p, i, j] e_{rows[p, i]} e_{rows[p, j]}^T``: the Gram of ``P``
        local row groups. Every group's columns must lie within ``b`` of each other (checked
        by the caller: the stencil's width); indices ``>= n`` are dropped."""
        out = BlockTridiag.zeros(n, b, vals.dtype)
        r = rows[:, :, None]
        c = rows[:, None, :]
        r, c = jnp.broadcast_to(r, vals.shape), jnp.broadcast_to(c, vals.shape)
        ok = (r < n) & (c < n)
        br, bc = r // b, c // b
        on_diag = ok & (br == bc)
        below = ok & (br == bc + 1)
        nb = out.nb
        drop = nb  # an out-of-range block index: mode="drop" discards it
        diag = out.diag.at[jnp.where(on_diag, br, drop), r % b, c % b].add(vals, mode="drop")
        sub = out.sub.at[jnp.where(below, bc, drop), r % b, c % b].add(vals, mode="drop")
        return BlockTridiag(diag, sub, n)

    @staticmethod
    def scatter_cells(n: int, b: int, offsets, tri: Float[Array, "P t"]) -> BlockTridiag:
        """The Gram of ``P`` cells on a stencil: cell ``p``'s columns are ``p + offsets`` (``k``
        static offsets within ``b`` of each other) and ``tri[p]`` holds its ``k x k`` block on and
        above the diagonal, in ``np.triu_indices(k)`` order. Columns ``>= n`` are dropped.

        What :meth:`scatter` gives for the full blocks, but each product lands once, in the upper
        triangle of a diagonal block or in a sub-diagonal block (one flat scatter of ``P k (k + 1) / 2``
        numbers), and the diagonal blocks are mirrored after: measured 1.8 -> 0.45 s at ``n = 4,225``,
        ``k = 81`` (the 4-D double integrator's Newton matrix, float64, one core), where the full
        ``(P, k, k)`` blocks and their two scatters were most of each interior-point iteration."""
        o = np.asarray(offsets, np.int64)
        iu, ju = np.triu_indices(o.size)
        if tri.shape[-1] != iu.size:
            raise ValueError(f"scatter_cells: {tri.shape[-1]} values per cell for {o.size} offsets "
                             f"(need {iu.size})")
        lo_o, hi_o = np.minimum(o[iu], o[ju]), np.maximum(o[iu], o[ju])
        nb = block_count(n, b)
        nd, total = nb * b * b, (2 * nb - 1) * b * b
        p = jnp.arange(tri.shape[0], dtype=jnp.int32)[:, None]
        r, c = p + jnp.asarray(lo_o, jnp.int32), p + jnp.asarray(hi_o, jnp.int32)  # r <= c, c - r <= b
        br, bc = r // b, c // b
        at_diag = br * (b * b) + (r % b) * b + c % b  # diag[br, r, c]: the upper triangle
        at_sub = nd + br * (b * b) + (c % b) * b + r % b  # sub[br] = H[block br + 1, block br]
        flat_idx = jnp.where((c < n) & (r >= 0), jnp.where(br == bc, at_diag, at_sub), total)
        flat = jnp.zeros(total, tri.dtype).at[flat_idx.reshape(-1)].add(tri.reshape(-1), mode="drop")
        U = flat[:nd].reshape(nb, b, b)
        diag = BlockTridiag.zeros(n, b, tri.dtype).diag + U + jnp.swapaxes(U, 1, 2) - U * jnp.eye(b, dtype=tri.dtype)
        return BlockTridiag(diag, flat[nd:].reshape(nb - 1, b, b), n)

    @staticmethod
    def from_dense(H: Float[Array, "n n"], b: int) -> BlockTridiag:
        """The block-tridiagonal part of a dense symmetric matrix (for tests and small problems)."""
        n = H.shape[0]
        nb = block_count(n, b)
        Hp = jnp.eye(nb * b, dtype=H.dtype).at[:n, :n].set(H)
        blocks = Hp.reshape(nb, b, nb, b).transpose(0, 2, 1, 3)  # (nb, nb, b, b)
        i = jnp.arange(nb)
        return BlockTridiag(blocks[i, i], blocks[i[1:], i[:-1]], n)

    def dense(self) -> Float[Array, "n n"]:
        nb, b = self.nb, self.b
        H = jnp.zeros((nb, nb, b, b), self.diag.dtype)
        i = jnp.arange(nb)
        H = H.at[i, i].set(self.diag)
        if nb > 1:
            H = H.at[i[1:], i[:-1]].set(self.sub).at[i[:-1], i[1:]].set(jnp.swapaxes(self.sub, 1, 2))
        return H.transpose(0, 2, 1, 3).reshape(nb * b, nb * b)[: self.n, : self.n]

    def _pad(self, z: Float[Array, " n"]) -> Float[Array, "nb b"]:
        return jnp.zeros(self.nb * self.b, z.dtype).at[: self.n].set(z).reshape(self.nb, self.b)

    def matvec(self, z: Float[Array, " n"]) -> Float[Array, " n"]:
        zb = self._pad(z)
        y = jnp.einsum("kij,kj->ki", self.diag, zb)
        if self.nb > 1:
            y = y.at[1:].add(jnp.einsum("kij,kj->ki", self.sub, zb[:-1]))
            y = y.at[:-1].add(jnp.einsum("kji,kj->ki", self.sub, zb[1:]))
        return y.reshape(-1)[: self.n]

    def __matmul__(self, z):
        return self.matvec(z)

    def __add__(self, other: BlockTridiag) -> BlockTridiag:
        if not isinstance(other, BlockTridiag) or other.diag.shape != self.diag.shape or other.n != self.n:
            raise TypeError("BlockTridiag + : both terms need the same size and blocks")
        pad = self._padding_mask()  # keep the padding at the identity, not 2 I
        return BlockTridiag(self.diag + other.diag - pad, self.sub + other.sub, self.n)

    def scale(self, c) -> BlockTridiag:
        pad = self._padding_mask()
        return BlockTridiag(c * (self.diag - pad) + pad, c * self.sub, self.n)

    def _padding_mask(self) -> Float[Array, "nb b b"]:
        nb, b = self.nb, self.b
        p = (jnp.arange(nb * b) >= self.n).astype(self.diag.dtype).reshape(nb, b)
        return p[:, :, None] * jnp.eye(b, dtype=self.diag.dtype)[None]

    def add_identity(self, c) -> BlockTridiag:
        """``H + c I`` (on the ``n`` true columns)."""
        nb, b = self.nb, self.b
        live = (jnp.arange(nb * b) < self.n).astype(self.diag.dtype).reshape(nb, b)
        return BlockTridiag(self.diag + c * live[:, :, None] * jnp.eye(b, dtype=self.diag.dtype)[None],
                            self.sub, self.n)

    def trace(self) -> Float[Array, ""]:
        nb, b = self.nb, self.b
        live = (jnp.arange(nb * b) < self.n).reshape(nb, b)
        return jnp.sum(jnp.where(live, jnp.diagonal(self.diag, axis1=1, axis2=2), 0.0))

    def entries(self, r: Int[Array, "..."], c: Int[Array, "..."]) -> Float[Array, "..."]:
        """``H[r, c]`` for index arrays of one shape, each pair in the same or neighbouring blocks
        (the only entries this storage holds; others read as 0). Indices must be ``< n``."""
        b = self.b
        br, bc = r // b, c // b
        lo, hi = jnp.minimum(br, bc), jnp.maximum(br, bc)
        d = self.diag[br, r % b, c % b]
        if self.nb == 1:
            return d
        # sub[k] = H[block k + 1, block k]: the row index lies in the lower block
        rr, cc = jnp.where(br > bc, r, c), jnp.where(br > bc, c, r)
        s = self.sub[jnp.clip(lo, 0, self.nb - 2), rr % b, cc % b]
        return jnp.where(br == bc, d, jnp.where(hi - lo == 1, s, 0.0))

    def cholesky(self) -> BlockTridiagCholesky:
        """``H = L L^T`` with ``L`` block lower bidiagonal: ``nb`` dense steps of ``b^3``."""

        b = self.b
        dt = self.diag.dtype
        if self.nb == 1:
            return BlockTridiagCholesky(jnp.linalg.cholesky(self.diag), jnp.zeros((0, b, b), dt), self.n)

        def body(carry, blocks):
            C_prev = carry  # L[i, i-1]
            D, S_next = blocks  # H[i, i], H[i+1, i]
            Lii = jnp.linalg.cholesky(D - C_prev @ C_prev.T)
            # L[i+1, i] = H[i+1, i] L_ii^{-T}
            C_next = jax.scipy.linalg.solve_triangular(Lii, S_next.T, lower=True).T
            return C_next, (Lii, C_next)

        C_last, (Ld, Ls) = jax.lax.scan(body, jnp.zeros((b, b), dt), (self.diag[:-1], self.sub))
        L_end = jnp.linalg.cholesky(self.diag[-1] - C_last @ C_last.T)
        return BlockTridiagCholesky(jnp.concatenate([Ld, L_end[None]]), Ls, self.n)


class BlockTridiagCholesky(eqx.Module):
    """``L`` of :meth:`BlockTridiag.cholesky`: ``diag`` (nb, b, b) lower triangles, ``sub`` (nb - 1, b, b)."""

    diag: Float[Array, "nb b b"]
    sub: Float[Array, "nbm1 b b"]
    n: int = eqx.field(static=True)

    def solve(self, rhs: Float[Array, " n"]) -> Float[Array, " n"]:
        """``H^{-1} rhs`` by one forward and one backward block sweep."""
        nb, b = self.diag.shape[:2]
        r = jnp.zeros(nb * b, rhs.dtype).at[: self.n].set(rhs).reshape(nb, b)
        tri = jax.scipy.linalg.solve_triangular
        y0 = tri(self.diag[0], r[0], lower=True)
        if nb == 1:
            return tri(self.diag[0], y0, lower=True, trans=1)[: self.n]

        def fwd(y_prev, blk):
            Lii, Ci, ri = blk  # Ci = L[i, i-1]
            y = tri(Lii, ri - Ci @ y_prev, lower=True)
            return y, y

        _, ys = jax.lax.scan(fwd, y0, (self.diag[1:], self.sub, r[1:]))
        y = jnp.concatenate([y0[None], ys])
        xl = tri(self.diag[-1], y[-1], lower=True, trans=1)

        def bwd(x_next, blk):
            Lii, C_next, yi = blk  # C_next = L[i+1, i]
            x = tri(Lii, yi - C_next.T @ x_next, lower=True, trans=1)
            return x, x

        _, xs = jax.lax.scan(bwd, xl, (self.diag[:-1], self.sub, y[:-1]), reverse=True)
        return jnp.concatenate([xs, xl[None]]).reshape(-1)[: self.n]

    def selected_inverse(self) -> BlockTridiag:
        """The block-tridiagonal part of ``H^{-1}`` (its diagonal and first off-diagonal blocks).

        Every entry ``(H^{-1})[r, c]`` with ``r`` and ``c`` in the same or neighbouring blocks, which
        is every pair of columns one grid stencil touches, from one backward sweep of ``nb`` dense
        ``b^3`` steps (Takahashi's recursion). With ``G_i = L[i+1, i] L_ii^{-1}``:

            Sigma[i+1, i] = -Sigma[i+1, i+1] G_i,
            Sigma[i, i]   = (L_ii L_ii^T)^{-1} + G_i^T Sigma[i+1, i+1] G_i,

        starting from ``Sigma[nb-1, nb-1] = (L L^T)^{-1}`` of the last block. ``O(n b^2)`` work and
        ``2 n b`` numbers, where the dense inverse needs ``n^3`` and ``n^2``."""
        nb, b = self.diag.shape[:2]
        eye = jnp.eye(b, dtype=self.diag.dtype)
        tri = jax.scipy.linalg.solve_triangular

        def block_inv(Lii):
            Li = tri(Lii, eye, lower=True)  # L_ii^{-1}
            return Li.T @ Li

        last = block_inv(self.diag[-1])
        if nb == 1:
            return BlockTridiag(last[None], jnp.zeros((0, b, b), self.diag.dtype), self.n)

        def body(S_next, blk):
            Lii, Ci = blk  # Ci = L[i+1, i]
            G = tri(Lii, Ci.T, lower=True, trans=1).T  # C_i L_ii^{-1}: solves L_ii^T G^T = C_i^T
            sub = -S_next @ G
            Sii = block_inv(Lii) + G.T @ S_next @ G
            return Sii, (Sii, sub)

        _, (Sd, Ss) = jax.lax.scan(body, last, (self.diag[:-1], self.sub), reverse=True)
        diag = jnp.concatenate([Sd, last[None]])
        diag = 0.5 * (diag + jnp.swapaxes(diag, 1, 2))
        return BlockTridiag(diag, Ss, self.n)
