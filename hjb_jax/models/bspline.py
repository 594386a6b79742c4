"""A tensor-product cubic B-spline critic and actor: a basis with local support (MATH.md section 9).

    V(x) = sum_j B_j(x) w_V[j],     u*(x) = sum_j B_j(x) W_u[j],

with ``B_j(x) = prod_k b((x_k - c_jk) / h)`` the uniform cubic B-spline of
spacing ``h`` centred on the grid node ``c_j``, for any state dimension ``d``.
At a point only ``4^d`` of the ``B_j`` are non-zero (16 in 2-D, 64 in 3-D), so a
constraint row of the maximal-subsolution QP touches ``4^d`` weights: the rows
are :class:`hjb_jax.models.rows.SparseRows` and the QP's Newton matrix costs
``O(M 16^d)`` to form instead of ``O(M n^2)``. ``V`` is C^2, and ``grad V`` is
the exact derivative of the basis (``jax.grad`` of ``value1`` gives the same).

The grid covers the box ``[lo, lo + (shape - 3) h]^d`` on which every point has
its four nodes per axis; a point outside it is read on the polynomial piece of
the nearest cell (extrapolation), so a primitive is trusted only inside its
training domain, as for the GP.

**Local refinement by a coordinate warp.** Near the element the value function
has its kinks: the cone at each convex corner, the concave kink behind a moving
car. A smooth basis rounds a kink over about one spacing, and the maximal
subsolution then carries that undershoot outward along every characteristic that
passes the corner (measured: the whole corner sector of the static rectangle sat
0.1 to 0.19 low at spacing 0.3). The basis may therefore be laid in warped
coordinates ``xi_k = psi_k(x_k)``, ``B_j(x) = prod_k b((psi_k(x_k) - c_jk) / h)``,
with the density

    psi_k'(x) = 1 + (r - 1) [sigma((x - a_k) / w) - sigma((x - b_k) / w)],

(``sigma`` the logistic function, ``psi_k`` its closed-form integral with
softplus): the grid is ``r`` times finer on ``[a_k, b_k]`` (a box around the
element) and unchanged far from it, and ``psi`` is smooth, so ``V`` stays C^2 and
the rows keep their ``4^d`` stencil. ``r = 1`` is the plain grid.

**Axes of their own.** Each axis has its own spacing ``h_k`` (a position in metres, a
heading in radians, a relative velocity in m/s). A **periodic** axis (a heading on
``[-pi, pi)``) holds ``P + 3`` nodes at spacing ``2 pi / P``: the grid of a plain axis over
one period, whose last three nodes repeat the first three one period on. The QP penalty
ties each such pair (``tie`` times the ridge scale, :meth:`BSplineModel.qp_penalty`), so
the fitted ``V`` is periodic to the penalty's precision while every row keeps its fixed
``4^d`` stencil (wrapped node indices would break the stencil and the band). The tie
couples nodes ``P`` apart along the axis: within the band when the periodic axis is the
last (fastest) one, which the constructor checks.
"""

from __future__ import annotations

import itertools
from typing import ClassVar

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int

from hjb_jax.models.banded import BlockTridiag
from hjb_jax.models.base import LinearHeads, ValueModel
from hjb_jax.models.rows import SparseRows


def _pieces(t: Float[Array, "..."], degree: int):
    """The ``degree + 1`` uniform B-spline pieces (degree 2 or 3) at ``t`` in [0, 1) and their derivatives."""
    if degree == 2:
        b = jnp.stack([0.5 * (1 - t) ** 2, 0.5 + t - t * t, 0.5 * t * t], -1)
        db = jnp.stack([t - 1, 1 - 2 * t, t], -1)
        return b, db
    return _cubic(t)


def _cubic(t: Float[Array, "..."]) -> tuple[Float[Array, "... 4"], Float[Array, "... 4"]]:
    """The four uniform cubic B-spline pieces at local coordinate ``t`` in [0, 1), and their derivatives."""
    t2, t3 = t * t, t * t * t
    b = jnp.stack([(1 - t) ** 3, 3 * t3 - 6 * t2 + 4, -3 * t3 + 3 * t2 + 3 * t + 1, t3], -1) / 6.0
    db = jnp.stack([-3 * (1 - t) ** 2, 9 * t2 - 12 * t, -9 * t2 + 6 * t + 3, 3 * t2], -1) / 6.0
    return b, db


class Warp(eqx.Module):
    """The per-axis coordinate warp ``psi`` of the module docstring (static numbers).

    Attributes:
        lo, hi: the refined interval ``[a_k, b_k]`` per axis.
        width: the logistic transition width ``w`` (> 0).
        ratio: the refinement ``r >= 1`` inside the interval: one number for every axis, or one
            per axis (``model.speed_refine`` refines a robot's velocities apart from its positions).
    """

    lo: tuple[float, ...] = eqx.field(static=True)
    hi: tuple[float, ...] = eqx.field(static=True)
    width: float = eqx.field(static=True)
    ratio: float | tuple[float, ...] = eqx.field(static=True)

    def __init__(self, lo, hi, width: float = 0.3, ratio: float | tuple[float, ...] = 2.0):
        self.lo = tuple(float(v) for v in np.ravel(lo))
        self.hi = tuple(float(v) for v in np.ravel(hi))
        r = np.ravel(np.asarray(ratio, np.float64))
        self.width = float(width)
        self.ratio = float(r[0]) if r.size == 1 else tuple(float(v) for v in r)
        if len(self.lo) != len(self.hi) or not all(a < b for a, b in zip(self.lo, self.hi)):
            raise ValueError(f"model warp: lo {self.lo} must lie below hi {self.hi}, one pair per axis")
        if r.size not in (1, len(self.lo)):
            raise ValueError(f"model warp: ratio needs one number or one per axis ({len(self.lo)}; got {r.size})")
        if not (self.width > 0 and np.all(r >= 1)):
            raise ValueError(f"model warp: width must be > 0 and every ratio >= 1 (got {self.width}, {self.ratio})")

    def to_dict(self) -> dict:
        ratio = list(self.ratio) if isinstance(self.ratio, tuple) else self.ratio
        return {"lo": list(self.lo), "hi": list(self.hi), "width": self.width, "ratio": ratio}

    def __call__(self, x):
        """``(psi(x), psi'(x))`` elementwise over the last axis (d,)."""
        x = jnp.asarray(x)
        a, b = jnp.asarray(self.lo, x.dtype), jnp.asarray(self.hi, x.dtype)
        w = self.width
        k = self.ratio - 1.0 if isinstance(self.ratio, float) else jnp.asarray(self.ratio, x.dtype) - 1.0
        psi = x + k * w * (jax.nn.softplus((x - a) / w) - jax.nn.softplus((x - b) / w))
        dpsi = 1.0 + k * (jax.nn.sigmoid((x - a) / w) - jax.nn.sigmoid((x - b) / w))
        return psi, dpsi


def grid_on_axes(bounds, spacings, periodic, warp: Warp | None = None, degree: int = 3):
    """Grid origin ``lo`` (d,), per-axis spacing (d,), node counts and periods for the box
    ``bounds`` ((d, 2) intervals) at ``spacings`` (d,).

    A plain axis is laid as :func:`grid_for` lays the cube (in warped coordinates when
    ``warp`` is given); a periodic axis (``periodic[k]``) gets ``P = round((hi - lo) / h)``
    cells (at least 4) of spacing ``(hi - lo) / P`` and ``P + degree`` nodes, period ``P``
    (0 for a plain axis). A plain axis has ``cells + degree`` nodes."""
    b = np.asarray(bounds, np.float64)
    h = np.asarray(spacings, np.float64)
    d = b.shape[0]
    if b.shape != (d, 2) or h.shape != (d,) or len(periodic) != d:
        raise ValueError(f"grid_on_axes: need (d, 2) bounds and d spacings and flags (got {b.shape}, {h.shape}, "
                         f"{len(periodic)})")
    if not (np.all(h > 0) and np.all(b[:, 1] > b[:, 0])):
        raise ValueError(f"model spacing must be > 0 and every interval non-empty (got {h.tolist()}, {b.tolist()})")
    ends = b.T.copy()
    if warp is not None:
        if len(warp.lo) != d:
            raise ValueError(f"model warp has {len(warp.lo)} axes for a {d}-D grid")
        ends = np.asarray(warp(ends)[0], np.float64)
    lo, hs, shape, period = [], [], [], []
    for k in range(d):
        if periodic[k]:
            P = max(4, int(round((b[k, 1] - b[k, 0]) / h[k])))
            hk = (b[k, 1] - b[k, 0]) / P
            lo.append(b[k, 0] - hk)
            hs.append(hk)
            shape.append(P + degree)
            period.append(P)
        else:
            cells = int(np.ceil((ends[1, k] - ends[0, k]) / h[k] - 1e-9))
            lo.append(ends[0, k] - h[k])
            hs.append(h[k])
            shape.append(cells + degree)
            period.append(0)
    return np.asarray(lo, np.float32), np.asarray(hs, np.float32), tuple(shape), tuple(period)


def grid_for(radius: float, spacing: float, d: int = 2, warp: Warp | None = None) -> tuple[np.ndarray, tuple[int, ...]]:
    """Grid origin ``lo`` (d,) and node counts for the cube ``[-radius, radius]^d`` at ``spacing``
    (in the warped coordinates when ``warp`` is given).

    The first node sits one spacing below the cube's image and there are two nodes past its
    far end, so every point of the cube has its four nodes per axis.
    """
    if not (spacing > 0 and radius > 0 and d >= 1):
        raise ValueError(f"model.spacing and the domain radius must be > 0 and d >= 1 (got {spacing}, {radius}, {d})")
    lo, _, shape, _ = grid_on_axes([(-radius, radius)] * d, [spacing] * d, (False,) * d, warp)
    return lo, shape


class BSplineModel(LinearHeads):
    """Cubic B-spline critic and actor on a regular grid (see the module docstring).

    Attributes:
        lo: (d,) position of grid node 0 along each axis.
        spacing: () node spacing ``h``, or (d,) one per axis.
        w_v: (n,) critic weights, ``n = prod(shape)``, nodes in C order.
        w_u: (n, m) actor weights (``m`` inputs).
        shape: static node count per axis.
        warp: static :class:`Warp` of the coordinates, or ``None`` (the plain grid).
        smoothness: static weight of the second-difference penalty in the critic QP: the
            mean squared second derivative of ``V`` against the mean of ``V`` (0: ridge only;
            see :meth:`qp_penalty`).
        period: static nodes per period for each axis (0: not periodic; see the module
            docstring).
        degree: static polynomial degree, 3 (cubic, ``4^d`` weights per point, V in C^2) or 2
            (quadratic, ``3^d``, V in C^1: the Newton matrix of a 3-D grid costs 5x less to form
            and 3x less to factor).
        tie: static weight of the periodic ties in the QP penalty, in units of its ridge scale.
    """

    lo: Float[Array, " d"]
    spacing: Float[Array, "..."]
    w_v: Float[Array, " n"]
    w_u: Float[Array, "n m"]
    shape: tuple[int, ...] = eqx.field(static=True)
    smoothness: float = eqx.field(static=True, default=0.0)
    warp: Warp | None = eqx.field(static=True, default=None)
    period: tuple[int, ...] = eqx.field(static=True, default=())
    tie: float = eqx.field(static=True, default=1e4)
    degree: int = eqx.field(static=True, default=3)
    critic_field: ClassVar[str] = "w_v"
    actor_field: ClassVar[str] = "w_u"

    def __init__(self, lo, spacing, shape, w_v=None, w_u=None, m: int = 2, smoothness: float = 0.0,
                 warp: Warp | None = None, period=None, tie: float = 1e4, degree: int = 3):
        self.lo = jnp.asarray(lo, jnp.float32)
        self.spacing = jnp.asarray(spacing, jnp.float32)
        self.shape = tuple(int(s) for s in shape)
        if int(degree) not in (2, 3):
            raise ValueError(f"BSplineModel: degree must be 2 or 3 (got {degree})")
        self.degree = int(degree)
        if len(self.shape) != self.lo.shape[0] or min(self.shape) < 4:
            raise ValueError(f"BSplineModel: shape {self.shape} must have one entry >= 4 per axis of lo "
                             f"{self.lo.shape}")
        self.smoothness = float(smoothness)
        if warp is not None and len(warp.lo) != len(self.shape):
            raise ValueError(f"BSplineModel: the warp has {len(warp.lo)} axes for a {len(self.shape)}-D grid")
        self.warp = warp
        sp = np.asarray(spacing, np.float64)
        if sp.ndim > 1 or (sp.ndim == 1 and sp.shape[0] != len(self.shape)):
            raise ValueError(f"BSplineModel: spacing must be a number or one per axis (got {sp.tolist()})")
        self.period = tuple(0 for _ in self.shape) if period is None else tuple(int(p) for p in period)
        if len(self.period) != len(self.shape):
            raise ValueError(f"BSplineModel: period {self.period} needs one entry per axis ({len(self.shape)})")
        self.tie = float(tie)
        for k, P in enumerate(self.period):
            if P and (P + self.degree != self.shape[k]):
                raise ValueError(f"BSplineModel: periodic axis {k} of period {P} needs {P + self.degree} nodes "
                                 f"(got {self.shape[k]})")
            if P and P * int(np.prod(self.shape[k + 1:])) > self.band:
                raise ValueError(f"BSplineModel: the periodic axis {k} must be the last axis (its ties "
                                 "must lie within the band of the QP's Newton matrix)")
        n = int(np.prod(self.shape))
        self.w_v = jnp.zeros(n, jnp.float32) if w_v is None else jnp.asarray(w_v, jnp.float32)
        self.w_u = jnp.zeros((n, m), jnp.float32) if w_u is None else jnp.asarray(w_u, jnp.float32)

    @classmethod
    def on_disc(cls, radius: float, spacing: float, d: int = 2, m: int = 2, smoothness: float = 0.0,
                warp: Warp | None = None) -> BSplineModel:
        """Zero weights on the grid that covers ``[-radius, radius]^d`` (see :func:`grid_for`)."""
        lo, shape = grid_for(radius, spacing, d, warp)
        return cls(lo, spacing, shape, m=m, smoothness=smoothness, warp=warp)

    @classmethod
    def on_axes(cls, bounds, spacings, periodic, m: int = 2, smoothness: float = 0.0,
                warp: Warp | None = None, degree: int = 3) -> BSplineModel:
        """Zero weights on the grid of :func:`grid_on_axes`: the box ``bounds`` (d, 2) at
        ``spacings`` (d,), ``periodic`` (d flags)."""
        lo, hs, shape, period = grid_on_axes(bounds, spacings, periodic, warp, degree)
        return cls(lo, hs, shape, m=m, smoothness=smoothness, warp=warp, period=period, degree=degree)

    @property
    def d(self) -> int:
        return len(self.shape)

    @property
    def n_basis(self) -> int:
        return int(np.prod(self.shape))

    # --- the local view: (N, 4^d) node indices, values and directional derivatives
    def _local(self, x: Float[Array, "N d"]):
        d = self.d
        if self.warp is None:
            xi, dxi = x, None
        else:
            xi, dxi = self.warp(x)
        u = (xi - self.lo) / self.spacing  # node coordinates
        K = self.degree + 1
        hi = jnp.asarray([s - self.degree for s in self.shape], u.dtype)
        cell = jnp.clip(jnp.floor(u), 1.0, hi)  # nodes cell-1 .. cell+2 exist
        t = u - cell
        b, db = _pieces(t, self.degree)  # (N, d, K)
        offs = np.asarray(list(itertools.product(range(K), repeat=d)), np.int32)  # (K^d, d)
        strides = np.asarray([int(np.prod(self.shape[k + 1:])) for k in range(d)], np.int32)
        node = cell.astype(jnp.int32)[:, None, :] - 1 + offs[None]  # (N, 4^d, d)
        idx = jnp.sum(node * strides, -1)
        ax = np.arange(d)
        bs = b[:, ax[None, :], offs]  # (N, 4^d, d): b along axis k at offset offs[:, k]
        dbs = db[:, ax[None, :], offs] / self.spacing
        if dxi is not None:  # chain rule through the warp, axis by axis
            dbs = dbs * dxi[:, None, :]
        return idx, bs, dbs

    def local_features(self, x: Float[Array, "N d"]) -> tuple[Int[Array, "N K"], Float[Array, "N K"]]:
        """``(idx, B)``: the ``K = 4^d`` non-zero basis values at each point and their columns."""
        idx, bs, _ = self._local(x)
        return idx, jnp.prod(bs, -1)

    def local_directional(self, x: Float[Array, "N d"], v: Float[Array, "N d"]):
        """``(idx, dB)``: ``grad B_j(x_i) . v_i`` for the same columns as :meth:`local_features`."""
        idx, bs, dbs = self._local(x)
        d = self.d
        out = 0.0
        for k in range(d):  # product rule, one axis differentiated at a time
            f = jnp.prod(jnp.where(np.arange(d) == k, dbs, bs), -1)
            out = out + f * v[:, k:k + 1]
        return idx, out

    # --- ValueModel
    def value_policy(self, x):
        idx, B = self.local_features(x)
        return jnp.sum(B * self.w_v[idx], -1), jnp.einsum("nk,nkm->nm", B, self.w_u[idx])

    def value(self, x):
        idx, B = self.local_features(x)
        return jnp.sum(B * self.w_v[idx], -1)

    def policy(self, x):
        idx, B = self.local_features(x)
        return jnp.einsum("nk,nkm->nm", B, self.w_u[idx])

    def grad_value(self, x):
        """The exact derivative of the basis: (N, d) -> (N, d)."""
        idx, bs, dbs = self._local(x)
        d = self.d
        w = self.w_v[idx]
        cols = [jnp.sum(jnp.prod(jnp.where(np.arange(d) == k, dbs, bs), -1) * w, -1) for k in range(d)]
        return jnp.stack(cols, -1)

    def value1(self, x):
        return self.value(x[None])[0]

    def policy1(self, x):
        return self.policy(x[None])[0]

    def trainable(self):
        spec = ValueModel.trainable(self)
        return eqx.tree_at(lambda m: (m.lo, m.spacing), spec, (False, False))

    # --- LinearHeads: sparse rows
    @property
    def stencil(self) -> tuple[int, ...]:
        """Column offsets of the 4^d nodes of a cell from its first node (C order)."""
        strides = [int(np.prod(self.shape[k + 1:])) for k in range(self.d)]
        return tuple(int(np.dot(o, strides)) for o in itertools.product(range(self.degree + 1), repeat=self.d))

    def critic_rows(self, x):
        idx, B = self.local_features(x)
        return SparseRows(idx, B, self.n_basis, self.stencil)

    def critic_directional_rows(self, x, v):
        idx, dB = self.local_directional(x, v)
        return SparseRows(idx, dB, self.n_basis, self.stencil)

    def actor_rows(self, x):
        return self.critic_rows(x)

    def qp_penalty(self, ridge, weight) -> BlockTridiag:
        """``ridge I + smoothness weight h^-4 sum_k D_k^T D_k``, ``D_k`` the second differences of
        the weight grid along axis ``k`` (a P-spline penalty): it damps the weights that few rows
        constrain. ``D_k w / h^2`` approximates ``d^2 V / dx_k^2`` at the nodes and ``weight`` is
        about ``1 / n``, so the term is ``smoothness`` times the mean squared second derivative
        of ``V`` over the grid, the same function penalty at any spacing. A periodic axis adds
        ``tie ridge (w_a - w_b)^2`` for each node pair one period apart.

        Block tridiagonal in the blocks of the critic rows' Gram matrix (``band``), so the QP's
        Newton matrix is formed and factored in ``O(n band^2)``."""
        n = self.n_basis
        dt = self.w_v.dtype
        P = BlockTridiag.zeros(n, self.band, dt).add_identity(ridge)
        nodes = np.arange(n).reshape(self.shape)
        if self.smoothness > 0:
            rows, axis = [], []
            for k in range(self.d):
                a = np.moveaxis(nodes, k, -1)
                r = np.stack([a[..., :-2], a[..., 1:-1], a[..., 2:]], -1).reshape(-1, 3)
                rows.append(r)
                axis.append(np.full(r.shape[0], k))
            c = np.asarray([1.0, -2.0, 1.0])
            h4 = jnp.broadcast_to(jnp.asarray(self.spacing, dt), (self.d,)) ** 4
            vals = jnp.asarray(np.outer(c, c), dt)[None] / h4[np.concatenate(axis)][:, None, None]
            L = BlockTridiag.scatter(n, self.band, jnp.asarray(np.concatenate(rows)), vals)
            P = P + L.scale(self.smoothness * weight)
        ties = []
        for k, Pk in enumerate(self.period):
            if Pk:
                a = np.moveaxis(nodes, k, -1)
                ties.append(np.stack([a[..., :self.degree], a[..., Pk:Pk + self.degree]], -1).reshape(-1, 2))
        if ties:
            t = np.concatenate(ties)
            c = np.asarray([1.0, -1.0])
            T = BlockTridiag.scatter(n, self.band, jnp.asarray(t),
                                     jnp.asarray(np.broadcast_to(np.outer(c, c), (t.shape[0], 2, 2)), dt))
            P = P + T.scale(self.tie * ridge)
        return P

    @property
    def band(self) -> int:
        """Width of the stencil: the Gram matrix of the rows is zero beyond it (``SparseRows.band``)."""
        return max(self.stencil)

    def critic_features(self, x):
        return self.critic_rows(x).dense()

    def actor_features(self, x):
        return self.critic_features(x)
