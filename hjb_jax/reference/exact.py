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
- :func:`grid_solve` (in ``hjb_jax.reference.grid``, re-exported here):
  semi-Lagrangian value iteration on a grid, a method independent of the
  three formulas, used to cross-check them.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

from hjb_jax.element.geometry import Circle, Polygon, Rectangle, Shape, sdf_of
from hjb_jax.element.shapes import _float as _f
from hjb_jax.element.shapes import _safe_norm as _norm
from hjb_jax.reference.grid import GridSolution, grid_solve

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
    keep = np.asarray(sdf_of(shape, jnp.asarray(pts, dtype=jnp.result_type(float)))) > margin
    return jnp.asarray(pts[keep], dtype=jnp.result_type(float))


def _cosine(a: Float[Array, "N m"], b: Float[Array, "N m"]) -> Float[Array, " N"]:
    """Row-wise cosine in [-1, 1], 0 where either row is 0. Each row is first scaled by its largest
    entry: a row of size 1e-20 squares to below float32's normal range, which XLA flushes to 0,
    and the plain quotient then gave cosines of 1e4 for a degenerate actor (measured)."""

    def unit(v):
        s = jnp.max(jnp.abs(v), axis=-1, keepdims=True)
        v = v / jnp.where(s > 0, s, 1.0)
        n = _norm(v)[..., None]
        return v / jnp.where(n > 0, n, 1.0)

    return jnp.clip(jnp.sum(unit(a) * unit(b), axis=-1), -1.0, 1.0)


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
    keep = nr >= 1e-6
    count = jnp.maximum(jnp.sum(keep), 1)
    cos = _cosine(u, u_ref)
    err = _norm(u - u_ref) / jnp.maximum(nr, 1e-6)
    return {
        "value_rel_rmse": rel,
        "policy_cosine": jnp.sum(jnp.where(keep, cos, 0.0)) / count,
        "policy_rel_error": jnp.sum(jnp.where(keep, err, 0.0)) / count,
    }


def near_metrics(
    V: Float[ArrayLike, " N"],
    V_ref: Float[ArrayLike, " N"],
    u_ref: Float[ArrayLike, "N 2"],
    dist: Float[ArrayLike, " N"],
    band: float = 1.0,
    level: float = 0.3,
) -> dict[str, Array]:
    """Errors where safety is decided: within ``band`` of the element, and at the level set ``V = level``.

    - ``band_value_rmse``: the absolute RMS error of ``V`` over the points with ``0 < d <= band``.
    - ``level_set_gap``: how far the learned level set ``{V = level}`` strays from the exact one,
      as the largest first-order distance ``|V_ref - level| / |grad V_ref|`` (``|grad V_ref| =
      |u_ref|`` for the standard cost, Eq. (10)) over the points that the two put on opposite
      sides of the level. 0 when no point of the grid is misclassified; the grid's spacing bounds
      how thin a missed sliver can be.

    Args: V, V_ref (N,), u_ref (N, 2), dist (N,) the distance to the element. Jittable.
    """
    V, V_ref, u_ref, dist = _f(V), _f(V_ref), _f(u_ref), _f(dist)
    inb = (dist > 0) & (dist <= band)
    nb = jnp.maximum(jnp.sum(inb), 1)
    rmse = jnp.sqrt(jnp.sum(jnp.where(inb, (V - V_ref) ** 2, 0.0)) / nb)
    wrong = (V > level) != (V_ref > level)
    gap = jnp.where(wrong, jnp.abs(V_ref - level) / jnp.maximum(_norm(u_ref), 1e-6), 0.0)
    return {"band_value_rmse": rmse, "level_set_gap": jnp.max(gap, initial=0.0), "band_points": jnp.sum(inb)}
