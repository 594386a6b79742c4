"""Exact and grid reference solutions of the element task (MATH.md section 4).

Setting throughout: ``R = I``, ``u_c = 0``, running cost ``C = 1/2 |u|^2 + q``
with constant ``q > 0``, relative dynamics ``xdot = u - v`` (the element moves
at constant velocity ``v``; static: ``v = 0``), discount ``lambda >= 0``,
``V = 0`` on the element set ``S``, unconstrained input. The HJB equation
(Eq. (4) of MATH.md with ``u* = -grad V``) reads

    q - v . grad V - 1/2 |grad V|^2 - lambda V = 0   outside S.

Functions take points ``x`` of shape ``(N, 2)`` in the element frame and return
``(V, u)`` with shapes ``(N,)`` and ``(N, 2)``; all are pure JAX and jittable
(the shape is a pytree argument; ``q``, ``discount`` and ``velocity`` may be
traced). Points inside ``S`` get ``V = 0`` and ``u = 0``.

- :func:`exact_static`: Eq. (8), any shape, any ``lambda >= 0``.
- :func:`exact_moving`: Eq. (9), ``lambda = 0``, any ``v``.
- :func:`semi_analytic`: any ``v`` and ``lambda`` (Pontryagin; 1-D search in the arrival time).
- :func:`grid_solve`: semi-Lagrangian value iteration on a grid, a method
  independent of the three formulas, used to cross-check them.
"""

from __future__ import annotations

from collections.abc import Callable
from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from hjb_jax.geometry import Circle, Polygon, Rectangle, Shape

__all__ = [
    "GridSolution",
    "evaluation_grid",
    "exact_moving",
    "exact_static",
    "grid_solve",
    "metrics",
    "reference",
    "semi_analytic",
]


def _f(x: ArrayLike) -> Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


def _norm(v: Array) -> Array:
    sq = jnp.sum(v * v, axis=-1)
    pos = sq > 0
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def _bisect_min(dfun: Callable[[Array], Array], lo: Array, hi: Array, iters: int) -> Array:
    """Minimiser of a function on ``[lo, hi]`` from the sign of its derivative
    ``dfun`` (bisection, elementwise over arrays of brackets). Used instead of
    golden-section search on the function values, whose float32 precision
    stalls at about sqrt(eps) of the bracket; the derivative resolves the
    minimiser to full precision. Returns ``lo`` (``hi``) if the derivative is
    positive (negative) throughout."""

    def body(_, ab):
        a, b = ab
        m = 0.5 * (a + b)
        up = dfun(m) > 0
        return jnp.where(up, a, m), jnp.where(up, m, b)

    a, b = jax.lax.fori_loop(0, iters, body, (lo, hi))
    return 0.5 * (a + b)


# ----------------------------------------------------------------------------
# Eq. (8): static element
# ----------------------------------------------------------------------------


def exact_static(
    shape: Shape,
    q: Float[ArrayLike, ""],
    discount: Float[ArrayLike, ""],
    x: Float[ArrayLike, "N 2"],
) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
    """Eq. (8) of MATH.md: ``V = sqrt(2q) d - lambda d^2 / 2`` for
    ``d <= sqrt(2q) / lambda``, ``V = q / lambda`` beyond (``lambda > 0``), and
    ``u* = -(sqrt(2q) - lambda d) grad d`` (zero in the capped region).

    Exact for any shape, convex or not (``d`` is the exact Euclidean distance);
    at points where the closest boundary point is not unique ``grad d`` is one
    of the one-sided gradients. ``x``: (N, 2); returns V (N,), u (N, 2).
    """
    x, q, lam = _f(x), _f(q), _f(discount)
    r = jnp.sqrt(2.0 * q)
    d = shape.distance(x)
    n = shape.grad_distance(x)
    lam_safe = jnp.where(lam > 0, lam, 1.0)
    capped = (lam > 0) & (lam * d >= r)
    outside = d > 0
    value = jnp.where(capped, q / lam_safe, r * d - 0.5 * lam * d * d)
    speed = jnp.where(capped, 0.0, r - lam * d)
    return jnp.where(outside, value, 0.0), jnp.where(outside[:, None], -speed[:, None] * n, 0.0)


# ----------------------------------------------------------------------------
# Eq. (9): moving element, lambda = 0
# ----------------------------------------------------------------------------


def _edges(shape: Shape) -> tuple[Array, Array]:
    poly = shape.as_polygon() if isinstance(shape, Rectangle) else shape
    assert isinstance(poly, Polygon)
    a = poly.vertices
    return a, jnp.roll(a, -1, axis=0)


def _gauge_argmin_edges(a, b, x, v, s):
    """argmin over the polygon boundary of F(y - x) = s |y - x| + v.(y - x).

    On edge ``y = a + t (b - a)`` write ``sigma`` for the signed coordinate of
    ``y - x`` along the edge direction ``e`` and ``h`` for its (fixed) normal
    offset. Then ``F = s sqrt(sigma^2 + h^2) + c sigma + const`` with
    ``c = v.e``, ``|c| <= |v| < s``: strictly convex, minimised at
    ``sigma* = -c h / sqrt(s^2 - c^2)``; clipping ``t`` to ``[0, 1]`` gives the
    exact minimiser on the segment. Returns ``w* = y* - x``, shape (N, 2).
    """
    d = b - a  # (K, 2)
    length = _norm(d)
    e = d / jnp.maximum(length, 1e-30)[:, None]
    p = a[None] - x[:, None]  # (N, K, 2)
    p_par = jnp.sum(p * e, axis=-1)
    h = jnp.abs(p[..., 0] * e[:, 1] - p[..., 1] * e[:, 0])
    c = e @ v  # (K,)
    sigma = -c * h / jnp.sqrt(s * s - c * c)
    t = jnp.clip((sigma - p_par) / jnp.maximum(length, 1e-30), 0.0, 1.0)
    w = p + t[..., None] * d
    cost = s * _norm(w) + w @ v
    k = jnp.argmin(cost, axis=-1)
    return jnp.take_along_axis(w, k[:, None, None], axis=1)[:, 0]


def _gauge_argmin_circle(radius, x, v, s, n_angles=720, iters=40):
    """Same for a circle: dense angle sampling, then bisection on the sign of
    ``dF/dtheta = (s w_hat + v) . r (-sin, cos)`` in the bracket of the best
    sample. Returns ``w* = y* - x``, shape (N, 2)."""
    th = 2.0 * jnp.pi * jnp.arange(n_angles) / n_angles

    def point(theta):
        return radius * jnp.stack([jnp.cos(theta), jnp.sin(theta)], axis=-1)

    def cost(theta):  # theta (N, M) -> (N, M)
        w = point(theta) - x[:, None]
        return s * _norm(w) + w @ v

    def dcost(theta):  # theta (N,) -> (N,)
        w = point(theta) - x
        grad_y = s * w / jnp.maximum(_norm(w), 1e-30)[:, None] + v
        tangent = radius * jnp.stack([-jnp.sin(theta), jnp.cos(theta)], axis=-1)
        return jnp.sum(grad_y * tangent, axis=-1)

    k = jnp.argmin(cost(jnp.broadcast_to(th, (x.shape[0], n_angles))), axis=-1)
    step = 2.0 * jnp.pi / n_angles
    best = _bisect_min(dcost, th[k] - step, th[k] + step, iters)
    return point(best) - x


def exact_moving(
    shape: Shape,
    velocity: Float[ArrayLike, " 2"],
    q: Float[ArrayLike, ""],
    x: Float[ArrayLike, "N 2"],
) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
    """Eq. (9) of MATH.md (``lambda = 0``): ``V(x) = min_{y in S} F(y - x)``,
    ``F(w) = s |w| + v.w``, ``s = sqrt(|v|^2 + 2q)``, ``u* = s w_hat + v``.

    ``F`` is positive and positively homogeneous, so for ``x`` outside ``S``
    the minimum lies on the boundary. Polygons and rectangles: exact
    per-edge minimiser (closed form, see ``_gauge_argmin_edges``). Circles:
    720 angle samples plus bisection on the derivative. Agrees with
    :func:`exact_static` at ``v = 0``. ``x``: (N, 2); returns V (N,), u (N, 2).
    """
    x, v, q = _f(x), _f(velocity), _f(q)
    s = jnp.sqrt(v @ v + 2.0 * q)
    if isinstance(shape, Circle):
        w = _gauge_argmin_circle(shape.radius, x, v, s)
    else:
        w = _gauge_argmin_edges(*_edges(shape), x, v, s)
    wn = _norm(w)
    value = s * wn + w @ v
    u = s * w / jnp.maximum(wn, 1e-30)[:, None] + v
    outside = shape.sdf(x) > 0
    return jnp.where(outside, value, 0.0), jnp.where(outside[:, None], u, 0.0)


# ----------------------------------------------------------------------------
# Pontryagin / arrival-time search: any v, any lambda
# ----------------------------------------------------------------------------


def _time_grid(m: int, g0: float = 1e-4) -> np.ndarray:
    """``m`` increasing fractions in (0, 1], log-spaced near 0 and linear near 1.

    Equal steps in ``u(g) = log(1 + g / g0) + c g`` with ``c = log(1 + 1 / g0)``
    (half the "budget" for each part), so the spacing varies smoothly: a plain
    union of a geometric and a linear grid has near-duplicate pairs, which
    float32 rounding of ``f`` can turn into a wrong bracket."""
    c = np.log1p(1.0 / g0)
    table = np.concatenate([[0.0], np.geomspace(1e-9, 1.0, 20000)])
    u_tab = (np.log1p(table / g0) + c * table) / (2.0 * c)
    return np.interp(np.linspace(0.0, 1.0, m + 1)[1:], u_tab, table)


def semi_analytic(
    shape: Shape,
    velocity: Float[ArrayLike, " 2"],
    q: Float[ArrayLike, ""],
    discount: Float[ArrayLike, ""],
    x: Float[ArrayLike, "N 2"],
    *,
    n_times: int = 2048,
    refine_iters: int = 48,
    batch_size: int = 256,
) -> tuple[Float[Array, " N"], Float[Array, "N 2"]]:
    """Exact value for any ``v`` and ``lambda >= 0`` by a search over the arrival time.

    Derivation. Fix the arrival time ``T`` and the arrival point ``y`` in
    ``S``. With ``xdot = u - v`` the constraint is ``int_0^T u dt = D``,
    ``D = y - x + v T = y - (x - v T)``. Minimising
    ``int_0^T e^{-lambda t} 1/2 |u|^2 dt`` under it (Pontryagin: the costate
    is constant because neither the drift nor the cost depends on the state)
    gives ``u(t) = e^{lambda t} c`` with ``c = D / E(T)``,
    ``E(T) = int_0^T e^{lambda t} dt = (e^{lambda T} - 1) / lambda``, and
    control cost ``|D|^2 / (2 E(T))``. The time cost is
    ``int_0^T e^{-lambda t} q dt = q (1 - e^{-lambda T}) / lambda``
    (``E = T`` and ``q T`` at ``lambda = 0``). Minimising over ``y`` in ``S``
    replaces ``|D|`` by ``d_S(x - v T)``, so

        V(x) = min( inf_{T > 0} f(T),  q / lambda ),
        f(T) = d_S(x - v T)^2 / (2 E(T)) + q (1 - e^{-lambda T}) / lambda,

    where ``q / lambda`` (``lambda > 0`` only) is the cost of never arriving
    (``u = 0`` forever). The optimal input is
    ``u*(x) = c = (y* - (x - v T*)) / E(T*)``, ``y*`` the closest point of
    ``S`` to ``x - v T*``; ``u* = 0`` where the cap is active. Checks:
    ``lambda = 0, v = 0`` gives ``min_T d^2 / (2T) + q T = sqrt(2q) d``;
    ``lambda = 0`` gives Eq. (9) after minimising over ``T`` first; ``v = 0``
    gives Eq. (8) (substitute ``z = e^{-lambda T}``).

    Search range. Every ``T`` gives an upper bound ``U = f(T)``; a coarse
    geometric pass (64 times around ``d_S(x) / s``) gives the smallest such
    ``U``. Since ``f(T) >= q (1 - e^{-lambda T}) / lambda`` (``>= q T`` at
    ``lambda = 0``), every ``T > T_max`` with
    ``T_max = -log(1 - lambda U / q) / lambda`` (``U / q`` at ``lambda = 0``)
    is worse than ``U``: the minimiser lies in ``(0, T_max]``. For
    ``lambda > 0`` the ratio ``lambda U / q`` is capped at ``1 - 1e-6``, which
    changes ``V`` by at most ``1e-6 q / lambda``. Then ``n_times`` values in
    ``(0, T_max]`` (spacing growing geometrically from about ``1e-6 T_max``
    up to ``0.1 T_max``, uniform above; see ``_time_grid``) and a refinement
    between the second neighbours of the best one: bisection on the sign of
    ``df/dT`` (``jax.grad``), which, unlike golden-section search on ``f``,
    is not limited to sqrt(eps) precision in float32. ``f`` is not unimodal
    in general (non-convex shapes, drift), hence the dense grid first.

    Gradients: the minimiser ``T*`` is computed under ``stop_gradient``, so
    ``jax.grad`` of ``V`` is the partial derivative at fixed ``T*`` (the
    envelope theorem); it equals ``-u*``.

    ``x``: (N, 2); returns V (N,), u (N, 2). Points are processed in batches
    of ``batch_size`` (``lax.map``) to bound memory.
    """
    x, v, q, lam = _f(x), _f(velocity), _f(q), _f(discount)
    s = jnp.sqrt(v @ v + 2.0 * q)
    pos = lam > 0
    lam_safe = jnp.where(pos, lam, 1.0)
    grid = jnp.asarray(_time_grid(n_times), x.dtype)
    coarse = jnp.asarray(np.geomspace(0.1, 300.0, 64), x.dtype)

    def e_of(t):
        return jnp.where(pos, jnp.expm1(lam * t) / lam_safe, t)

    def time_cost(t):
        return jnp.where(pos, -jnp.expm1(-lam * t) / lam_safe, t) * q

    def f(t, xi):  # t (M,), xi (2,) -> (M,)
        d = shape.distance(xi - t[:, None] * v)
        return d * d / (2.0 * e_of(t)) + time_cost(t)

    def search(xi):  # -> T* (scalar)
        tau0 = jnp.maximum(shape.distance(xi), 1e-3) / s
        upper = jnp.min(f(tau0 * coarse, xi))
        ratio = jnp.minimum(lam * upper / q, 1.0 - 1e-6)
        t_max = jnp.where(pos, -jnp.log1p(-ratio) / lam_safe, upper / q)
        ts = t_max * grid
        k = jnp.argmin(f(ts, xi))
        lo = jnp.where(k > 1, ts[jnp.maximum(k - 2, 0)], 0.0)
        hi = ts[jnp.minimum(k + 2, n_times - 1)]
        df = jax.grad(lambda t: f(t[None], xi)[0])
        return _bisect_min(df, lo, hi, refine_iters)

    t_star = jax.lax.stop_gradient(
        jax.lax.map(search, jax.lax.stop_gradient(x), batch_size=batch_size)
    )
    z = x - t_star[:, None] * v
    d = shape.distance(z)
    et = e_of(t_star)
    value = d * d / (2.0 * et) + time_cost(t_star)
    u = -(d / et)[:, None] * shape.grad_distance(z)
    capped = pos & (value >= q / lam_safe)
    value = jnp.where(capped, q / lam_safe, value)
    u = jnp.where(capped[:, None], 0.0, u)
    outside = shape.sdf(x) > 0
    return jnp.where(outside, value, 0.0), jnp.where(outside[:, None], u, 0.0)


# ----------------------------------------------------------------------------
# Grid solver: semi-Lagrangian value iteration
# ----------------------------------------------------------------------------


class GridSolution(eqx.Module):
    """A solved grid (from :func:`grid_solve`). ``values[i, j]`` and
    ``controls[i, j]`` live at node ``(-extent + i h, -extent + j h)``,
    ``h = 2 extent / (n - 1)``.

    ``controls`` is ``-grad V`` by central differences where that is reliable
    and the argmin control of the Bellman update elsewhere (next to ``S``,
    the outer edge and kinks of V); see ``grid_solve``. ``converged`` says
    whether the sup-norm change of the last sweep fell below the tolerance
    before ``max_iter``; ``residual`` is that change, ``iterations`` the
    number of sweeps.
    """

    values: Float[Array, "n n"]
    controls: Float[Array, "n n 2"]
    extent: Float[Array, ""]
    shape: Shape
    iterations: Int[Array, ""]
    converged: Bool[Array, ""]
    residual: Float[Array, ""]

    def _interp(self, field: Array, x: Array) -> Array:
        n = self.values.shape[0]
        h = 2.0 * self.extent / (n - 1)
        g = jnp.clip((_f(x) + self.extent) / h, 0.0, n - 1.0)
        i0 = jnp.clip(jnp.floor(g).astype(jnp.int32), 0, n - 2)
        fr = g - i0
        fx, fy = fr[:, 0], fr[:, 1]
        ix, iy = i0[:, 0], i0[:, 1]
        if field.ndim == 3:
            fx, fy = fx[:, None], fy[:, None]
        return (
            (1 - fx) * (1 - fy) * field[ix, iy]
            + fx * (1 - fy) * field[ix + 1, iy]
            + (1 - fx) * fy * field[ix, iy + 1]
            + fx * fy * field[ix + 1, iy + 1]
        )

    def value(self, x: Float[ArrayLike, "N 2"]) -> Float[Array, " N"]:
        """Bilinear interpolation of V, (N, 2) -> (N,); 0 inside the element,
        clamped to the grid outside it."""
        return jnp.where(self.shape.contains(x), 0.0, self._interp(self.values, x))

    def policy(self, x: Float[ArrayLike, "N 2"]) -> Float[Array, "N 2"]:
        """Bilinear interpolation of the control field, (N, 2) -> (N, 2); 0
        inside the element."""
        return jnp.where(self.shape.contains(x)[:, None], 0.0, self._interp(self.controls, x))


def _stencil(n: int, pad: int, offsets: np.ndarray, dtype) -> tuple[Array, Array]:
    """Bilinear stencils for sampling an ``(n + 2 pad)^2`` edge-padded field at
    every node plus ``offsets[k]`` (in cells): flat indices ``(4, K, n, n)``
    and weights ``(4, K, 1, 1)``. Built with jnp inside the jitted solver
    (as NumPy constants they would bloat the program and its compile time)."""
    fl = np.floor(offsets)
    fr = offsets - fl
    fl = jnp.asarray(fl, jnp.int32)
    ii = jnp.arange(n, dtype=jnp.int32)[None, :, None]
    jj = jnp.arange(n, dtype=jnp.int32)[None, None, :]
    m = n + 2 * pad
    idx, wts = [], []
    for a in (0, 1):
        for b in (0, 1):
            row = pad + fl[:, 0, None, None] + a + ii
            col = pad + fl[:, 1, None, None] + b + jj
            idx.append(row * m + col)
            wx = fr[:, 0] if a else 1.0 - fr[:, 0]
            wy = fr[:, 1] if b else 1.0 - fr[:, 1]
            wts.append((wx * wy)[:, None, None])
    return jnp.stack(idx), jnp.asarray(np.stack(wts), dtype)


@partial(jax.jit, static_argnames=("n", "n_directions", "n_speeds", "step_cells", "max_iter"))
def _grid_solve(shape, v, q, lam, extent, tol, *, n, n_directions, n_speeds, step_cells, max_iter):
    dtype = v.dtype
    h = 2.0 * extent / (n - 1)
    g = -extent + h * jnp.arange(n, dtype=dtype)
    nodes = jnp.stack(jnp.meshgrid(g, g, indexing="ij"), axis=-1)  # (n, n, 2)
    inside = shape.sdf(nodes) <= 0.0
    theta = 2.0 * np.pi * np.arange(n_directions) / n_directions
    dirs_np = np.stack([np.cos(theta), np.sin(theta)], axis=-1)  # (K, 2)
    pad = int(np.ceil(step_cells)) + 1
    idx, wts = _stencil(n, pad, step_cells * dirs_np, dtype)
    dirs = jnp.asarray(dirs_np, dtype)
    length = step_cells * h  # physical length of one step

    vv = v @ v
    s = jnp.sqrt(vv + 2.0 * q)
    pos = lam > 0
    lam_safe = jnp.where(pos, lam, 1.0)
    ev = (dirs @ v)[:, None, None]  # (K, 1, 1): e . v

    def discount_factors(tau):  # -> (int_0^tau e^{-lam t} dt, e^{-lam tau})
        return jnp.where(pos, -jnp.expm1(-lam * tau) / lam_safe, tau), jnp.exp(-lam * tau)

    def cost_rate(rho):  # C(u) for u = rho e + v, broadcast against ev
        return 0.5 * rho * rho + rho * ev + 0.5 * vv + q

    # Discrete relative speeds: the step cost is affine in the landing value,
    # c = A + B V', with constants A (S, K, 1, 1) and B (S, 1, 1, 1).
    speeds = s * jnp.asarray(np.geomspace(0.2, 1.2, n_speeds), dtype)[:, None, None, None]
    run_d, disc_d = discount_factors(length / speeds)
    coef_a, coef_b = cost_rate(speeds) * run_d, disc_d
    rho_floor = 0.05 * s

    # Steps whose segment enters S: sphere-trace it once per direction, keep
    # the distance t at which it hits, and price stopping there (best speed).
    hit_speeds = jnp.concatenate([speeds[:, 0], s[None, None, None]])[:, None]  # (S+1, 1, 1, 1)

    def trace(e):  # (2,) -> travelled distance (n, n) and hit mask (n, n)
        def body(_, t):
            step = jnp.maximum(shape.sdf(nodes + t[..., None] * e), 0.0)
            return jnp.minimum(t + step, 2.0 * length)

        t = jax.lax.fori_loop(0, 24, body, jnp.zeros((n, n), dtype))
        hit = (t <= length) & (shape.sdf(nodes + t[..., None] * e) <= 1e-4 * h) & ~inside
        return t, hit

    t_hit, hit = jax.lax.map(trace, dirs)  # (K, n, n) each
    hit_costs = cost_rate(hit_speeds) * discount_factors(t_hit / hit_speeds)[0]  # (S+1, K, n, n)
    hit_j = jnp.argmin(hit_costs, axis=0)
    hit_cost = jnp.where(hit, jnp.min(hit_costs, axis=0), jnp.inf)
    hit_rho = hit_speeds.reshape(-1)[hit_j]  # (K, n, n)

    def step_costs(vals):
        """Candidate costs (S + 1, K, n, n): the discrete speeds and the locally
        optimal speed rho* = sqrt(|v|^2 + 2q - 2 lam V') (first order in tau),
        with the hit cost where the step enters S; and rho* (K, n, n)."""
        flat = jnp.pad(vals, pad, mode="edge").ravel()
        ve = jnp.sum(wts * flat[idx], axis=0)  # (K, n, n): V at the landing points
        rho_star = jnp.sqrt(jnp.maximum(vv + 2.0 * q - 2.0 * lam * ve, rho_floor**2))
        run_s, disc_s = discount_factors(length / rho_star)
        c_star = cost_rate(rho_star) * run_s + disc_s * ve
        c = jnp.concatenate([coef_a + coef_b * ve[None], c_star[None]])
        return jnp.where(hit[None], hit_cost[None], c), rho_star

    def bellman(vals):
        best = jnp.min(step_costs(vals)[0], axis=(0, 1))
        return jnp.where(inside, 0.0, best)

    def argmin_policy(vals):
        """Control of the Bellman update, (n, n, 2): ``u = rho e + v`` with the
        argmin direction refined by a parabola through the best costs of it
        and its two neighbours (removing most of the 360/K-degree
        quantisation), and the argmin speed of the best direction."""
        c, rho_star = step_costs(vals)
        rho = jnp.concatenate(
            [jnp.broadcast_to(speeds, (n_speeds, n_directions, n, n)), rho_star[None]]
        )
        rho = jnp.where(hit[None], hit_rho[None], rho)
        per_dir = jnp.min(c, axis=0)  # (K, n, n)
        k = jnp.argmin(per_dir, axis=0)  # (n, n)
        j = jnp.argmin(jnp.take_along_axis(c, k[None, None], axis=1)[:, 0], axis=0)
        rho_best = jnp.take_along_axis(
            jnp.take_along_axis(rho, k[None, None], axis=1)[:, 0], j[None], axis=0
        )[0]
        c0 = jnp.take_along_axis(per_dir, k[None], axis=0)[0]
        cm = jnp.take_along_axis(per_dir, ((k - 1) % n_directions)[None], axis=0)[0]
        cp = jnp.take_along_axis(per_dir, ((k + 1) % n_directions)[None], axis=0)[0]
        curv = cm - 2.0 * c0 + cp
        shift = jnp.where(curv > 0, 0.5 * (cm - cp) / jnp.where(curv > 0, curv, 1.0), 0.0)
        ang = (k + jnp.clip(shift, -0.5, 0.5)) * (2.0 * np.pi / n_directions)
        e_best = jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)
        return rho_best[..., None] * e_best + v

    def policy(vals):
        """``u* = -grad V`` (Eq. (5), g = R = I) by central differences, except
        at nodes whose 3x3 neighbourhood touches S or the outer edge, and at
        kinks of V (where the difference quotient averages the two sides and
        so differs from the argmin control by more than 10 %): there the
        argmin control is used. The argmin control is the best *constant*
        input over a whole step; with discounting the optimal input grows
        along the path, so it overestimates the speed by about lambda tau / 2,
        while the difference quotient has no such bias."""
        grad = jnp.stack(
            [
                (vals[2:, 1:-1] - vals[:-2, 1:-1]) / (2.0 * h),
                (vals[1:-1, 2:] - vals[1:-1, :-2]) / (2.0 * h),
            ],
            axis=-1,
        )
        grad = jnp.pad(grad, ((1, 1), (1, 1), (0, 0)))
        near = jax.lax.reduce_window(inside, False, jax.lax.bitwise_or, (3, 3), (1, 1), "SAME")
        edge = jnp.zeros((n, n), bool).at[1:-1, 1:-1].set(True)
        ua = argmin_policy(vals)
        agree = _norm(-grad - ua) <= 0.1 * _norm(ua) + 1e-3 * s
        use_grad = edge & ~near & agree
        u = jnp.where(use_grad[..., None], -grad, ua)
        return jnp.where(inside[..., None], 0.0, u)

    # Start from a supersolution and iterate V <- min(V, T V): monotone decrease.
    # lam > 0: q / lam (never arriving). lam = 0: (s + |v|) times a length larger
    # than any path on the grid, i.e. the cost of a straight path at speed s.
    big = (s + jnp.sqrt(vv)) * (4.0 * extent + 2.0 * shape.bounding_radius()) + 1.0
    scale = jnp.where(pos, q / lam_safe, big)
    v0 = jnp.where(inside, 0.0, scale)

    def cond(state):
        _, it, delta = state
        return (it < max_iter) & (delta > tol * scale)

    def body(state):
        vals, it, _ = state
        new = jnp.minimum(vals, bellman(vals))
        return new, it + 1, jnp.max(jnp.abs(new - vals))

    vals, it, delta = jax.lax.while_loop(
        cond, body, (v0, jnp.int32(0), jnp.asarray(jnp.inf, dtype))
    )
    return GridSolution(
        values=vals,
        controls=policy(vals),
        extent=jnp.asarray(extent, dtype),
        shape=shape,
        iterations=it,
        converged=delta <= tol * scale,
        residual=delta,
    )


def grid_solve(
    shape: Shape,
    velocity: Float[ArrayLike, " 2"],
    q: Float[ArrayLike, ""],
    discount: Float[ArrayLike, ""],
    *,
    extent: float = 6.5,
    n: int = 161,
    n_directions: int = 64,
    n_speeds: int = 8,
    step_cells: float = 2.0,
    tol: float = 1e-6,
    max_iter: int | None = None,
) -> GridSolution:
    """Semi-Lagrangian value iteration on the square ``[-extent, extent]^2``
    (``n x n`` nodes, spacing ``h = 2 extent / (n - 1)``).

    Scheme: at every node ``x`` outside ``S``,

        V(x) <- min_{e, rho} [ int_0^tau e^{-lambda t} C(u) dt + e^{-lambda tau} V(x + L e) ],

    ``u = rho e + v`` (so the relative velocity is ``rho e``),
    ``tau = L / rho``, ``L = step_cells * h``, with ``V(x + L e)`` by bilinear
    interpolation (one fixed four-point stencil per direction, because the
    displacement does not depend on the speed). Controls: ``n_directions``
    directions ``e`` times ``n_speeds`` relative speeds ``rho`` in
    ``[0.2 s, 1.2 s]``, ``s = sqrt(|v|^2 + 2q)``, plus the locally optimal
    ``rho* = sqrt(|v|^2 + 2q - 2 lambda V(x + L e))`` (the minimiser of the
    step cost to first order in ``tau``); ``|u|`` then reaches
    ``|v| + 1.2 s``, beyond the largest ``|u*| = |v| + s``. A step whose
    segment enters ``S`` (found once by sphere tracing the sdf) stops at the
    hit and costs only the running cost up to it, so ``V = 0`` is imposed on
    ``S`` itself, not just at the nodes inside it. Values are clamped at the
    outer edge; that needs no boundary condition because optimal paths run
    towards ``S``, but keep the evaluation region a few cells inside the grid.

    Iteration: start from a supersolution (``q / lambda``, the cost of never
    arriving, or at ``lambda = 0`` the cost of a straight path longer than
    any on the grid) and sweep ``V <- min(V, T V)`` (Jacobi, monotone
    decreasing) in a ``lax.while_loop`` until the sup-norm change is below
    ``tol`` times that bound. Information moves one step per sweep, hence the
    default ``max_iter = 4 n / step_cells``.

    Policy field: ``u* = -grad V`` (Eq. (5) with ``g = R = I``) by central
    differences, except next to ``S``, at the outer edge and at kinks of V
    (where it differs from the argmin control by more than 10 %); there the
    argmin control, with its direction refined by a parabola through the
    neighbouring directions' costs. The argmin control alone is the best
    *constant* input over a step and, with discounting, overestimates the
    speed by about ``lambda tau / 2`` (the optimal input grows as
    ``e^{lambda t}``), which the difference quotient avoids.

    Independent of the formulas in this module: it uses only the dynamics,
    the cost and the set ``S``. Its error is first order in ``h``. Measured
    in float32 against the exact references on the evaluation grid
    (``|x| <= 5``) with the defaults: V relative RMSE about 0.5 %, policy
    cosine >= 0.998, policy relative error 1-3 %; a solve takes about 2 s
    after a few seconds of compilation on a 2-core CPU (``n = 241`` roughly
    halves the value error for about 4x the time). tests/test_reference.py
    asserts these figures. Jitted; ``n``, ``n_directions``, ``n_speeds``,
    ``step_cells`` and ``max_iter`` are static.
    """
    if max_iter is None:
        max_iter = int(np.ceil(4 * n / step_cells))
    return _grid_solve(
        shape,
        _f(velocity),
        _f(q),
        _f(discount),
        _f(extent),
        _f(tol),
        n=int(n),
        n_directions=int(n_directions),
        n_speeds=int(n_speeds),
        step_cells=float(step_cells),
        max_iter=int(max_iter),
    )


# ----------------------------------------------------------------------------
# Dispatch, evaluation points, metrics
# ----------------------------------------------------------------------------


def reference(
    shape: Shape,
    velocity: Float[ArrayLike, " 2"],
    q: float,
    discount: float,
    method: str = "auto",
    **grid_kwargs,
) -> tuple[Callable[[Array], tuple[Array, Array]], str]:
    """The best available reference ``x (N, 2) -> (V (N,), u (N, 2))`` and its name.

    ``method="auto"`` picks, in order: ``"exact_static"`` if ``v == 0`` (Eq. (8),
    closed form, any lambda), ``"exact_moving"`` if ``lambda == 0`` (Eq. (9),
    closed form per edge), otherwise ``"semi_analytic"`` (the only exact option
    with both drift and discount; a 1-D search per point, slower). Also
    accepts any of those names or ``"grid"`` (:func:`grid_solve` with
    ``grid_kwargs``, solved here once). ``velocity`` and ``discount`` must be
    concrete for ``"auto"``. Not jittable itself; the returned callable is jitted.
    """
    v = np.asarray(velocity, dtype=float)
    if method == "auto":
        if not np.any(v):
            method = "exact_static"
        elif float(discount) == 0.0:
            method = "exact_moving"
        else:
            method = "semi_analytic"
    if method == "exact_static":
        if np.any(v):
            raise ValueError(f"exact_static needs velocity == 0 (got {v.tolist()})")
        return jax.jit(lambda x: exact_static(shape, q, discount, x)), method
    if method == "exact_moving":
        if float(discount) != 0.0:
            raise ValueError(f"exact_moving needs discount == 0 (got {discount})")
        return jax.jit(lambda x: exact_moving(shape, v, q, x)), method
    if method == "semi_analytic":
        return jax.jit(lambda x: semi_analytic(shape, v, q, discount, x)), method
    if method == "grid":
        sol = grid_solve(shape, v, q, discount, **grid_kwargs)
        return jax.jit(lambda x: (sol.value(x), sol.policy(x))), method
    raise ValueError(
        "method must be one of 'auto', 'exact_static', 'exact_moving', 'semi_analytic', "
        f"'grid' (got {method!r})"
    )


def evaluation_grid(
    shape: Shape, radius: float = 5.0, spacing: float = 0.1, margin: float = 0.05
) -> Float[Array, "N 2"]:
    """Points of the square lattice of ``spacing`` (through the origin) that lie
    in the disc ``|x| <= radius`` and strictly outside the element,
    ``sdf > margin``. Not jittable (the number of points depends on the shape)."""
    m = int(np.floor(radius / spacing + 1e-9))
    g = spacing * np.arange(-m, m + 1)
    pts = np.stack(np.meshgrid(g, g, indexing="ij"), axis=-1).reshape(-1, 2)
    pts = pts[np.linalg.norm(pts, axis=1) <= radius + 1e-9]
    keep = np.asarray(shape.sdf(jnp.asarray(pts, dtype=jnp.result_type(float)))) > margin
    return jnp.asarray(pts[keep], dtype=jnp.result_type(float))


def metrics(
    V: Float[ArrayLike, " N"],
    u: Float[ArrayLike, "N 2"],
    V_ref: Float[ArrayLike, " N"],
    u_ref: Float[ArrayLike, "N 2"],
) -> dict[str, Array]:
    """Errors of ``(V, u)`` against a reference (MATH.md section 4), as 0-d arrays.

    - ``value_rel_rmse = sqrt(mean((V - V_ref)^2)) / sqrt(mean(V_ref^2))``: the
      ratio of the RMS error to the RMS reference value (not a mean of
      pointwise relative errors).
    - ``policy_cosine``: mean cosine between ``u`` and ``u_ref``.
    - ``policy_rel_error``: mean ``|u - u_ref| / max(|u_ref|, 1e-6)``, which
      catches speed as well as direction.

    The policy terms skip points where ``|u_ref| < 1e-6`` (e.g. the capped
    region of Eq. (8)). Jittable.
    """
    V, u, V_ref, u_ref = _f(V), _f(u), _f(V_ref), _f(u_ref)
    rmse = jnp.sqrt(jnp.mean((V - V_ref) ** 2))
    rel = rmse / jnp.maximum(jnp.sqrt(jnp.mean(V_ref**2)), 1e-30)
    nr = _norm(u_ref)
    nu = _norm(u)
    keep = nr >= 1e-6
    count = jnp.maximum(jnp.sum(keep), 1)
    cos = jnp.sum(u * u_ref, axis=-1) / jnp.maximum(nr * nu, 1e-30)
    err = _norm(u - u_ref) / jnp.maximum(nr, 1e-6)
    return {
        "value_rel_rmse": rel,
        "policy_cosine": jnp.sum(jnp.where(keep, cos, 0.0)) / count,
        "policy_rel_error": jnp.sum(jnp.where(keep, err, 0.0)) / count,
    }
