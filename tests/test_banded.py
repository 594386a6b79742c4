"""The block-tridiagonal Gram storage and Cholesky solve against dense NumPy algebra."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.models.banded import BlockTridiag, block_count
from hjb_jax.models.bspline import BSplineModel


def _banded_spd(n: int, w: int, rng) -> np.ndarray:
    """A random SPD matrix with entries only for |r - c| <= w (diagonally dominant)."""
    H = rng.normal(size=(n, n))
    H = H + H.T
    H[np.abs(np.subtract.outer(np.arange(n), np.arange(n))) > w] = 0.0
    return H + (np.abs(H).sum(1).max() + 1.0) * np.eye(n)


@pytest.mark.parametrize("n,b", [(10, 3), (37, 5), (5, 8), (64, 8), (9, 9)])
def test_round_trip_matvec_and_solve_equal_dense(n, b):
    rng = np.random.default_rng(n * 100 + b)
    H = _banded_spd(n, min(b, n - 1), rng)
    z = rng.normal(size=n)
    with jax.enable_x64(True):
        T = BlockTridiag.from_dense(jnp.asarray(H), b)
        assert T.nb == block_count(n, b)
        np.testing.assert_allclose(np.asarray(T.dense()), H, atol=0)
        np.testing.assert_allclose(np.asarray(T @ jnp.asarray(z)), H @ z, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(float(T.trace()), np.trace(H), rtol=1e-12)
        x = T.add_identity(2.0).cholesky().solve(jnp.asarray(z))
        np.testing.assert_allclose(np.asarray(x), np.linalg.solve(H + 2 * np.eye(n), z), rtol=1e-10, atol=1e-12)
        S = (T + T.scale(0.5)).dense()
        np.testing.assert_allclose(np.asarray(S), 1.5 * H, rtol=1e-12)  # the padding stays out of sums


def test_scatter_equals_the_dense_gram():
    rng = np.random.default_rng(3)
    n, b, P, k = 41, 6, 80, 4
    starts = rng.integers(0, n - b, P)
    rows = np.stack([s + np.sort(rng.choice(b + 1, k, replace=False)) for s in starts])
    a = rng.normal(size=(P, k))
    vals = a[:, :, None] * a[:, None, :]
    G = np.zeros((n, n))
    for p in range(P):
        G[np.ix_(rows[p], rows[p])] += vals[p]
    with jax.enable_x64(True):
        T = BlockTridiag.scatter(n, b, jnp.asarray(rows), jnp.asarray(vals))
        np.testing.assert_allclose(np.asarray(T.dense()), G, atol=1e-12)


@pytest.mark.parametrize("n,b", [(41, 6), (41, 9), (6, 6)])
def test_scatter_cells_equals_scatter_of_the_full_blocks(n, b):
    """The triangle-only scatter of per-cell blocks gives what the full blocks' scatter gives (offsets
    in any order; cells whose columns run past n dropped; one block or several)."""
    rng = np.random.default_rng(n + b)
    offsets = (3, 0, 5, 1, 6)[: min(5, b)]  # unsorted, span <= b
    k = len(offsets)
    a = rng.normal(size=(n, k))
    full = a[:, :, None] * a[:, None, :] + np.diag(rng.uniform(1, 2, k))[None]
    iu, ju = np.triu_indices(k)
    cols = np.arange(n)[:, None] + np.asarray(offsets)[None]
    with jax.enable_x64(True):
        T = BlockTridiag.scatter_cells(n, b, offsets, jnp.asarray(full[:, iu, ju]))
        ref = BlockTridiag.scatter(n, b, jnp.asarray(cols), jnp.asarray(full))
        np.testing.assert_allclose(np.asarray(T.diag), np.asarray(ref.diag), atol=1e-12)
        np.testing.assert_allclose(np.asarray(T.sub), np.asarray(ref.sub), atol=1e-12)


def test_bspline_gram_banded_equals_dense_gram_and_is_not_trivial():
    m = BSplineModel.on_disc(1.5, 0.5)
    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.uniform(-1.5, 1.5, (300, 2)), jnp.float32)
    w = jnp.asarray(rng.uniform(0.1, 2.0, 300), jnp.float32)
    rows = m.critic_rows(x)
    G = np.asarray(rows.gram(w))
    Gb = np.asarray(rows.gram_banded(w).dense())
    np.testing.assert_allclose(Gb, G, rtol=1e-5, atol=1e-5 * np.abs(G).max())
    assert rows.band == m.band and m.band < m.n_basis - 1  # a real band, narrower than the matrix
    with pytest.raises(ValueError, match="stencil width"):
        rows.gram_banded(w, m.band - 1)
    # the actor's interleaved rows (two inputs) have a band of their own
    g = jnp.asarray(rng.normal(size=(300, 2)), jnp.float32)
    out = rows.outer(g)
    np.testing.assert_allclose(np.asarray(out.gram_banded(w).dense()), np.asarray(out.gram(w)),
                               rtol=1e-5, atol=1e-5 * float(jnp.abs(out.gram(w)).max()))


def test_solve_qp_refuses_a_penalty_in_the_wrong_storage():
    from hjb_jax.learn.ipm import solve_qp

    m = BSplineModel.on_disc(1.5, 0.5)
    x = jnp.asarray(np.random.default_rng(1).uniform(-1.5, 1.5, (50, 2)), jnp.float32)
    rows = m.critic_rows(x)
    c, b = jnp.zeros(m.n_basis), jnp.ones(50)
    with pytest.raises(ValueError, match="BlockTridiag exactly when"):
        solve_qp(jnp.eye(m.n_basis), c, rows, b)  # dense P, stencil rows
    with pytest.raises(ValueError, match="BlockTridiag exactly when"):
        solve_qp(m.qp_penalty(1.0, 1.0), c, rows.dense(), b)  # banded P, dense rows
