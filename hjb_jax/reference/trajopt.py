"""Trajectory optimisation of the cost to reach: a reference for V and u* independent of the grid.

For each start state ``x0`` this minimises the cost of Eq. (2) of MATH.md for one element,

    J = int_0^T e^{-lambda t} (1/2 u^T R u + q) dt,   T = first time position(x(t)) is in S,

over the robot's inputs, with the relative dynamics of Eq. (13) (MATH.md section 8) for an
element moving at ``velocity`` in its own frame. The optimum over all input histories is
``V(x0)`` and its first input is ``u*(x0)``. The solver sees the robot through its simulator
only (``integrate``, ``position``, ``running_cost``, ``R`` and the input scaling), and never
calls the grid solver or the closed forms of ``hjb_jax.reference.exact``.

Method (single shooting, free final time by time scaling):

- Decision variables: ``K`` zero-order-hold inputs in the scaled coordinates ``w = R^{1/2} u``
  (so that a cheap, large turn rate is as easy to move as a speed) and ``s = log T``. The step
  is ``dt = T / K``: the arrival time varies continuously, which a fixed grid of times with a
  first-contact index could not give a gradient for. On a ZOH step the discounted running cost
  is exact, ``C(u_k) e^{-lambda t_k} (1 - e^{-lambda dt}) / lambda``.
- Arrival: the terminal constraint ``sdf(position(x_K)) <= 0`` by an augmented Lagrangian
  (``n_outer`` rounds, multiplier update ``y <- max(0, y + mu c)``). Requiring contact *at*
  ``T`` rather than at the first contact is no relaxation: a path that touches ``S`` earlier
  costs at least as much as its prefix, so the optimum ends at its first contact (and the
  reported value is the cost up to the first contact anyway, below). A soft-min over time of
  the cost at contact was the alternative; it needs a temperature and is biased by it, where
  the time scaling is exact. The first round holds ``T`` at its guess (see ``_optimise``).
- Inner solver: L-BFGS with a fixed-shape line search (``_lbfgs``). optax's L-BFGS with its
  zoom line search reached the same answers but took twice as long to compile; Adam was too
  slow to reach the 1e-4 relative accuracy a reference needs.
- Multi-start (``_guesses``): two-phase plans, one per direction of a polar set in ``w`` plus
  an "aim" input (the ``w`` that decreases the sdf fastest over a short probe step): the
  direction for a time ``tau``, then the aim from where that ends. For the unicycle this is
  "turn first (either way), then drive in (forwards or reversing)"; ``tau = 0`` is "head
  straight in". Constant-input guesses alone left the unicycle in curved local optima up to
  17 % above the grid. The best feasible restart wins.
- Reported value: the cost of the best rollout up to its first contact (``sdf <= 0`` at a
  sample, the entering step cut at the linear-interpolated crossing), so ``V`` is the cost
  of a trajectory that was actually simulated: an upper bound on the optimum over ZOH inputs.
  The augmented Lagrangian leaves the end point a few 1e-4 outside ``S`` (its float32
  resolution); the same inputs run up to 3 % longer close the gap (``_arrival``). With
  ``lambda > 0`` never arriving (``u = 0``) costs ``q / lambda``; ``V`` is the smaller of the
  two, as in Eq. (8). ``u0`` is the best rollout's first input (``0`` when never arriving wins),
  the average of ``u*`` over the first step.

Errors: the ZOH discretisation (``O(dt^2)`` in the cost for a smooth optimum; none for the
single integrator without discount, whose optimum is a constant input) and local optima that
no restart reaches. tests/test_trajopt.py states the measured figures.

Layer 2: imports no other hjb_jax module (the robot and the shape, from ``element``, come in
as arguments).
"""

from __future__ import annotations

from functools import partial
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float

__all__ = ["TrajoptSolution", "trajopt_solve", "trajopt_values"]


class TrajoptSolution(NamedTuple):
    """The best trajectory per start (from :func:`trajopt_solve`).

    Attributes:
        value: (N,) the cost to reach (or ``q / lambda`` where never arriving is cheaper).
        u0: (N, m) the first input of the best trajectory: ``u*`` at the start.
        arrived: (N,) whether the best trajectory reaches ``S``.
        converged: (N,) whether ``value`` is the cost of a feasible plan (arrived, or
            ``lambda > 0``, where never arriving is a plan); False means no restart arrived
            without discount, and ``value`` is ``inf``.
        arrival_time: (N,) first-contact time of the best trajectory (``inf`` if none).
        inputs: (N, K, m) the best ZOH input sequence; dt: (N,) its step.
        restart_values: (N, M) the first-contact cost of every restart (``inf`` if it missed).
    """

    value: Float[Array, " N"]
    u0: Float[Array, "N m"]
    arrived: Bool[Array, " N"]
    converged: Bool[Array, " N"]
    arrival_time: Float[Array, " N"]
    inputs: Float[Array, "N K m"]
    dt: Float[Array, " N"]
    restart_values: Float[Array, "N M"]


def _run_factor(lam, t):
    """``int_0^t e^{-lam s} ds`` (``t`` at ``lam = 0``)."""
    positive = lam > 0
    lam_safe = jnp.where(positive, lam, 1.0)
    return jnp.where(positive, -jnp.expm1(-lam * t) / lam_safe, t)


def _rollout(robot, velocity, x0, u, dt):
    """States (K + 1, n) under the ZOH inputs ``u`` (K, m) with step ``dt``."""
    def step(x, uk):
        y = robot.integrate(x, uk, velocity, dt)
        return y, y

    _, xs = jax.lax.scan(step, x0, u)
    return jnp.concatenate([x0[None], xs])


def _step_costs(robot, q, lam, u, dt):
    """Discounted cost of each ZOH step, (K,): ``C(u_k) e^{-lam k dt} int_0^dt e^{-lam s} ds``."""
    k = jnp.arange(u.shape[0], dtype=dt.dtype)
    c = jax.vmap(lambda uk: robot.running_cost(uk, q))(u)
    return c * jnp.exp(-lam * k * dt) * _run_factor(lam, dt)


def _first_contact_cost(robot, shape, velocity, q, lam, x0, u, dt):
    """Cost up to the first contact (``sdf <= 0`` at a sample), the entering step cut at the
    linear-interpolated crossing of ``sdf = 0``; (cost, time), both ``inf`` when the rollout
    never gets there."""
    xs = _rollout(robot, velocity, x0, u, dt)
    s = shape.sdf(jax.vmap(robot.position)(xs))  # (K + 1,)
    costs = _step_costs(robot, q, lam, u, dt)
    hit = s[1:] <= 0.0
    k = jnp.argmax(hit)  # the first step whose end is in S
    arrived = jnp.any(hit)
    frac = jnp.clip(s[k] / jnp.maximum(s[k] - s[k + 1], 1e-12), 0.0, 1.0)
    before = jnp.sum(jnp.where(jnp.arange(u.shape[0]) < k, costs, 0.0))
    partial_cost = robot.running_cost(u[k], q) * jnp.exp(-lam * k * dt) * _run_factor(lam, frac * dt)
    return jnp.where(arrived, before + partial_cost, jnp.inf), jnp.where(arrived, (k + frac) * dt, jnp.inf)


# Stretches of the optimised step tried, shortest first, when its rollout stops a hair short of S.
_STRETCH = np.array([0.0, 1e-5, 3e-5, 1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2])


def _arrival(robot, shape, velocity, q, lam, x0, u, dt):
    """First-contact (cost, time, dt) of the inputs ``u`` at the shortest step ``dt (1 + e)``,
    ``e`` in ``_STRETCH``, whose rollout touches S: the augmented Lagrangian leaves the end
    point a few 1e-4 outside S (the float32 resolution of its penalty), and running the same
    inputs a little longer closes that gap at a cost of the same order, where cutting the
    cost at ``sdf = residual`` would undercount it."""
    dts = dt * (1.0 + jnp.asarray(_STRETCH, dt.dtype))
    cost, time = jax.vmap(lambda d: _first_contact_cost(robot, shape, velocity, q, lam, x0, u, d))(dts)
    i = jnp.argmax(jnp.isfinite(cost))
    return cost[i], time[i], dts[i]


# Candidate durations of the first phase of a guess, as fractions of ``horizon``.
_PHASE = np.array([0.0, 0.005, 0.01, 0.02, 0.035, 0.05, 0.075, 0.1, 0.15, 0.25])


def _guesses(robot, shape, velocity, q, x0, unscale, *, horizon, steps, n_directions):
    """Initial (w, log T) for every restart: (M, K, m) and (M,), M = n_directions + 1.

    Each guess has two phases: a constant scaled input ``w_a`` (one per direction of a polar
    set, plus the aim below) for a time ``tau``, then the aim input recomputed where phase one
    ends, until the rollout comes closest to S. The aim is the ``w`` of norm ``speed`` that
    decreases the sdf fastest over a short probe step. For the unicycle, phase one with a
    turning input is "turn first, then drive"; ``tau = 0`` is "head straight in". Per
    direction, ``tau`` from ``_PHASE`` minimises the plan's running cost plus
    ``speed * sdf`` left at its closest approach (the single integrator's cost per length).
    """
    m = robot.input_dim
    speed = jnp.sqrt(jnp.sum(velocity**2) + 2.0 * q)
    a = 2 * np.pi * np.arange(n_directions) / n_directions
    dirs = np.stack([np.cos(a), np.sin(a)], -1) if m == 2 else np.concatenate([np.eye(m), -np.eye(m)])
    dirs = jnp.asarray(dirs[:n_directions], jnp.float32)
    probe = 0.25 * horizon / steps + 0.25
    dt_g = horizon / steps
    n1 = 8  # RK4 substeps of phase one

    def aim(x):
        g = jax.grad(lambda w: shape.sdf(robot.position(robot.integrate(x, w @ unscale, velocity, probe))))(
            jnp.zeros(m, jnp.float32))
        return -speed * g / jnp.maximum(jnp.linalg.norm(g), 1e-12)

    def plan(w_a, tau):
        """Score, phase-two aim and total time of the two-phase plan."""
        u_a = w_a @ unscale
        x1 = _rollout(robot, velocity, x0, jnp.broadcast_to(u_a, (n1, m)), tau / n1)[-1]
        w_b = aim(x1)
        u_b = w_b @ unscale
        xs = _rollout(robot, velocity, x1, jnp.broadcast_to(u_b, (steps, m)), jnp.float32(dt_g))
        sd = shape.sdf(jax.vmap(robot.position)(xs))
        k = jnp.argmin(sd)
        t2 = k * dt_g
        score = (robot.running_cost(u_a, q) * tau + robot.running_cost(u_b, q) * t2
                 + speed * jnp.maximum(sd[k], 0.0))
        return score, w_b, tau + t2

    taus = jnp.asarray(_PHASE * horizon, jnp.float32)
    w_a = jnp.concatenate([speed * dirs, aim(x0)[None]])  # (M, m)
    score, w_b, T = jax.vmap(lambda w: jax.vmap(lambda t: plan(w, t))(taus))(w_a)  # (M, L), ...
    best = jnp.argmin(score, axis=1)
    pick = jnp.arange(w_a.shape[0])
    tau, w_b, T = taus[best], w_b[pick, best], T[pick, best]
    # A plan that gets nowhere still starts at the time a straight run would take.
    T = jnp.maximum(T, jnp.maximum(shape.sdf(robot.position(x0)) / speed, dt_g))
    t_k = (jnp.arange(steps) + 0.5)[None, :] * (T / steps)[:, None]  # (M, K) step midpoints
    w = jnp.where((t_k < tau[:, None])[..., None], w_a[:, None, :], w_b[:, None, :])
    return w, jnp.log(T)


_STEPS = 2.0 ** -np.arange(10)  # the line search's trial steps, 1 down to 1/512


def _lbfgs(fun, z0, *, iters, memory=8):
    """Minimise ``fun`` (d,) -> () from ``z0`` (d,) by L-BFGS, ``iters`` iterations; (d,).

    Fixed-shape on purpose: the line search tries the steps ``_STEPS`` at once (one vmapped
    call) and takes the longest that satisfies Armijo's condition, else the best that
    decreases ``fun``, else none. Under ``vmap`` this compiles to one ``scan``; optax's zoom
    line search (nested while loops) gave the same answers and took about twice as long to
    compile."""
    d = z0.shape[0]
    vg = jax.value_and_grad(fun)
    alphas = jnp.asarray(_STEPS, z0.dtype)

    def direction(g, S, Y, rho, k):
        idx = (k - 1 - jnp.arange(memory)) % memory  # newest first
        valid = jnp.arange(memory) < jnp.minimum(k, memory)

        def back(qv, j):
            i = idx[j]
            a = jnp.where(valid[j], rho[i] * (S[i] @ qv), 0.0)
            return qv - a * Y[i], a

        qv, a = jax.lax.scan(back, g, jnp.arange(memory))
        i0 = idx[0]
        gamma = jnp.where(k > 0, (S[i0] @ Y[i0]) / jnp.maximum(Y[i0] @ Y[i0], 1e-30), 1.0)
        r = gamma * qv

        def fwd(r, j):
            i = idx[j]
            b = rho[i] * (Y[i] @ r)
            return r + jnp.where(valid[j], a[j] - b, 0.0) * S[i], None

        r, _ = jax.lax.scan(fwd, r, jnp.arange(memory)[::-1])
        p = -r
        return jnp.where(p @ g < 0, p, -g)

    def step(carry, _):
        z, f, g, S, Y, rho, k = carry
        p = direction(g, S, Y, rho, k)
        trial = jax.vmap(lambda a: fun(z + a * p))(alphas)
        trial = jnp.where(jnp.isfinite(trial), trial, jnp.inf)
        armijo = trial <= f + 1e-4 * alphas * (p @ g)
        a = jnp.where(jnp.any(armijo), alphas[jnp.argmax(armijo)],
                      jnp.where(jnp.min(trial) < f, alphas[jnp.argmin(trial)], 0.0))
        z1 = z + a * p
        f1, g1 = vg(z1)
        s_, y_ = z1 - z, g1 - g
        sy = s_ @ y_
        keep = sy > 1e-10
        i = k % memory
        S = jnp.where(keep, S.at[i].set(s_), S)
        Y = jnp.where(keep, Y.at[i].set(y_), Y)
        rho = jnp.where(keep, rho.at[i].set(1.0 / jnp.where(keep, sy, 1.0)), rho)
        return (z1, f1, g1, S, Y, rho, k + keep.astype(k.dtype)), None

    f0, g0 = vg(z0)
    zeros = jnp.zeros((memory, d), z0.dtype)
    init = (z0, f0, g0, zeros, zeros, jnp.zeros(memory, z0.dtype), jnp.int32(0))
    return jax.lax.scan(step, init, None, length=iters)[0][0]


def _optimise(robot, shape, velocity, q, lam, x0, w0, s0, unscale, *, horizon, n_inner, n_outer, mu):
    """One restart: augmented-Lagrangian rounds of L-BFGS on ``z = (w (K, m), s = log T)``,
    flattened; returns the inputs (K, m) and the step ``dt``."""
    steps, m = w0.shape
    s_lo, s_hi = jnp.log(1e-3), jnp.log(2.0 * horizon)

    def unpack(z):
        w = z[:-1].reshape(steps, m)
        T = jnp.exp(jnp.clip(z[-1], s_lo, s_hi))
        return w @ unscale, T / steps

    def parts(z):
        u, dt = unpack(z)
        J = jnp.sum(_step_costs(robot, q, lam, u, dt))
        xs = _rollout(robot, velocity, x0, u, dt)
        return J, shape.sdf(robot.position(xs[-1]))

    def round_(carry, r):
        z, y = carry

        def lagrangian(z):
            # The first round holds T at its guess: a guess that leads away from S would
            # otherwise shrink T towards 0, where the inputs no longer move the end point.
            z = z.at[-1].set(jnp.where(r == 0, jax.lax.stop_gradient(z[-1]), z[-1]))
            J, c = parts(z)
            return J + 0.5 / mu * (jnp.maximum(0.0, y + mu * c) ** 2 - y**2)

        z = _lbfgs(lagrangian, z, iters=n_inner)
        _, c = parts(z)
        return (z, jnp.maximum(0.0, y + mu * c)), None

    z0 = jnp.concatenate([w0.reshape(-1), s0[None]])
    (z, _), _ = jax.lax.scan(round_, (z0, jnp.zeros((), z0.dtype)), jnp.arange(n_outer))
    z = jnp.where(jnp.all(jnp.isfinite(z)), z, z0)
    return unpack(z)


@partial(jax.jit, static_argnames=("horizon", "steps", "n_directions", "n_inner", "n_outer"))
def _solve(robot, shape, velocity, q, lam, starts, mu, *, horizon, steps, n_directions, n_inner, n_outer):
    # u = w @ unscale: the rows are R^{-1/2} e_i (unscale_input is linear), built once.
    unscale = jax.vmap(robot.unscale_input)(jnp.eye(robot.input_dim, dtype=jnp.float32))

    def one(x0):
        w0, s0 = _guesses(robot, shape, velocity, q, x0, unscale, horizon=horizon, steps=steps,
                          n_directions=n_directions)
        u, dt = jax.vmap(lambda w, s: _optimise(robot, shape, velocity, q, lam, x0, w, s, unscale, horizon=horizon,
                                                n_inner=n_inner, n_outer=n_outer, mu=mu))(w0, s0)
        cost, time, dt = jax.vmap(lambda uu, d: _arrival(robot, shape, velocity, q, lam, x0, uu, d))(u, dt)
        cost = jnp.where(jnp.isfinite(cost), cost, jnp.inf)
        best = jnp.argmin(cost)
        arrive_cost = cost[best]
        never = jnp.where(lam > 0, q / jnp.where(lam > 0, lam, 1.0), jnp.inf)
        arrived = jnp.isfinite(arrive_cost)
        use_arrival = arrived & (arrive_cost <= never)
        value = jnp.where(use_arrival, arrive_cost, never)
        u0 = jnp.where(use_arrival, u[best, 0], jnp.zeros_like(u[best, 0]))
        inside = shape.sdf(robot.position(x0)) <= 0.0
        return TrajoptSolution(
            value=jnp.where(inside, 0.0, value),
            u0=jnp.where(inside, 0.0, u0),
            arrived=arrived | inside,
            converged=jnp.isfinite(value) | inside,
            arrival_time=jnp.where(inside, 0.0, time[best]),
            inputs=u[best],
            dt=dt[best],
            restart_values=cost,
        )

    return jax.vmap(one)(starts)


def trajopt_solve(robot, shape, velocity: Float[ArrayLike, " 2"], q: Float[ArrayLike, ""],
                  discount: Float[ArrayLike, ""], starts: Float[ArrayLike, "N n"], *, horizon: float = 20.0,
                  steps: int = 40, n_directions: int = 8, n_inner: int = 40, n_outer: int = 4,
                  mu: float = 20.0) -> TrajoptSolution:
    """Minimise the cost to reach ``S`` from each start (the method of the module docstring).

    Args:
        robot: any :class:`~hjb_jax.element.robots.Robot`.
        shape: the element set ``S`` (position coordinates; ``shape.sdf``).
        velocity: (2,) the element's velocity in its own frame.
        q: running cost ``> 0``; discount: ``lambda >= 0``.
        starts: (N, n) start states, ``n = robot.state_dim``.
        horizon: longest time the initial guesses look ahead (and half the longest ``T``).
        steps: ``K``, ZOH inputs per trajectory.
        n_directions: restarts whose first phase is a direction of a polar set in
            ``w = R^{1/2} u`` (``+-e_i`` when ``m != 2``); one aim restart is added.
        n_inner, n_outer: L-BFGS iterations per augmented-Lagrangian round, and rounds.
        mu: penalty weight of the augmented Lagrangian.

    Jitted (``horizon``, ``steps``, ``n_directions``, ``n_inner``, ``n_outer`` static; the
    robot, shape and numbers traced), vmapped over starts and restarts. Cost per start: about
    ``(n_directions + 1) n_inner n_outer`` line-searched rollouts of ``K`` RK4 steps.
    """
    n = int(robot.state_dim)
    x = jnp.asarray(starts, jnp.float32)
    if x.ndim != 2 or x.shape[1] != n:
        raise ValueError(f"starts must have shape (N, {n}) for robot {robot.name!r} (got {tuple(x.shape)})")
    v = jnp.asarray(velocity, jnp.float32)
    if v.shape != (2,):
        raise ValueError(f"velocity must have shape (2,) (got {tuple(v.shape)})")
    if not (float(q) > 0.0):
        raise ValueError(f"q must be > 0 (got {q})")
    if not (float(discount) >= 0.0):
        raise ValueError(f"discount must be >= 0 (got {discount})")
    if int(steps) < 1 or int(n_directions) < 1:
        raise ValueError(f"steps and n_directions must be >= 1 (got {steps}, {n_directions})")
    if not (float(horizon) > 0.0):
        raise ValueError(f"horizon must be > 0 (got {horizon})")
    return _solve(robot, shape, v, jnp.float32(q), jnp.float32(discount), x, jnp.float32(mu),
                  horizon=float(horizon), steps=int(steps), n_directions=int(n_directions),
                  n_inner=int(n_inner), n_outer=int(n_outer))


def trajopt_values(robot, shape, velocity: Float[ArrayLike, " 2"], q: Float[ArrayLike, ""],
                   discount: Float[ArrayLike, ""], starts: Float[ArrayLike, "N n"],
                   **kwargs) -> tuple[Float[Array, " N"], Float[Array, "N m"]]:
    """``(V (N,), u0 (N, m))`` from :func:`trajopt_solve` (same arguments); the flags are in
    its :class:`TrajoptSolution`."""
    sol = trajopt_solve(robot, shape, velocity, q, discount, starts, **kwargs)
    return sol.value, sol.u0
