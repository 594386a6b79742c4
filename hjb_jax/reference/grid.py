"""The grid HJB solver: semi-Lagrangian value iteration (MATH.md section 4).

A method independent of the closed forms in ``hjb_jax.reference.exact``, used to
cross-check them and as the reference for moving elements with ``discount > 0``
(``reference(..., method="grid")``). Same setting: ``R = I``, ``u_c = 0``,
``C = 1/2 |u|^2 + q``, ``xdot = u - v``, ``V = 0`` on ``S``.
"""

from __future__ import annotations

from functools import partial

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

from hjb_jax.element.geometry import Shape
from hjb_jax.element.shapes import _float as _f
from hjb_jax.element.shapes import _safe_norm as _norm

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


