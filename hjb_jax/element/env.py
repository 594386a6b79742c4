"""A pure functional element environment: ``reset`` / ``step`` over a state pytree.

One element (a goal or an obstacle) sits at the origin of its frame; the agent's
state ``x`` is its relative state for the robot of ``params.dynamics`` (MATH.md
sections 1 and 8): the relative position (2,) for the single integrator, with the
relative heading for the unicycle (3,) or the relative velocity for the double
integrator (4,). An episode is

- *terminated* when the relative *position* enters the element set ``S`` (contact / reach),
- *truncated* at ``max_steps``, when the position leaves the training disc, or when a
  non-periodic coordinate past the position (a relative velocity) leaves the ball
  ``|x[2:]| <= speed_max``.

Every function is pure and jittable and vmaps over thousands of episodes (and
over element parameters: sizes, speeds, costs are traced fields). The learner
sees only the ``Transition`` records: ``(x, u, xdot_est)`` with ``xdot_est``
estimated from consecutive states, plus the termination flags.
"""

from __future__ import annotations

from typing import NamedTuple

import equinox as eqx
import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics, clip_norm
from hjb_jax.element.robots import RelativeDynamics, Robot, SingleIntegrator


class EnvParams(eqx.Module):
    """Everything that defines one element task.

    Attributes:
        shape: the element set ``S`` (a ``hjb_jax.element.geometry`` shape).
        dynamics: relative dynamics: ``ElementDynamics`` (the single integrator) or a
            ``hjb_jax.element.robots.RelativeDynamics`` (any robot and the element motion).
        cost: running cost, Eq. (2).
        dt: time step of the simulator.
        domain_radius: radius of the training disc around the element.
        u_bound: input bound of this environment (the exploration bound during
            training, ``u_max`` at deployment): inputs lie in ``|u - u_center| <= u_bound``.
        u_center: (m,) centre of that input disc (zero at deployment; the element's velocity
            for ``env.explore=u_star`` exploration, where every ``u*`` lies). The disc is
            Euclidean for a robot with ``R = I`` and the ball ``(u - c)^T R (u - c) <= u_bound^2``
            otherwise (the unicycle's turning is cheap, so its turn rates range wider).
        speed_max: () radius of the ball of the non-periodic coordinates past the position
            (the double integrator's relative velocity): starts are uniform in it, and an
            episode that leaves it is truncated. Unused by robots without such coordinates.
        near_fraction: fraction of episodes started in the band
            ``0 < d(x) < near_band`` around the element (the rest start uniformly
            in the disc). Contacts are what fix ``V = 0`` on ``S``; starting some
            episodes near the element makes them frequent. This is a choice of the
            simulator's start distribution, not information given to the learner.
        near_band: width of that band.
        max_steps: step limit of an episode (static: it shapes no array, but it
            is a program constant).
    """

    shape: eqx.Module
    dynamics: ElementDynamics
    cost: Cost
    dt: Float[Array, ""]
    domain_radius: Float[Array, ""]
    u_bound: Float[Array, ""]
    u_center: Float[Array, " m"]
    near_fraction: Float[Array, ""]
    near_band: Float[Array, ""]
    speed_max: Float[Array, ""]
    max_steps: int = eqx.field(static=True)

    def __init__(self, shape, dynamics=None, cost=None, dt=0.1, domain_radius=5.5, u_bound=1.0,
                 max_steps=100, near_fraction=0.0, near_band=1.0, u_center=(0.0, 0.0), speed_max=1.5):
        self.shape = shape
        self.dynamics = ElementDynamics() if dynamics is None else dynamics
        self.cost = Cost() if cost is None else cost
        self.dt = jnp.asarray(dt, jnp.float32)
        self.domain_radius = jnp.asarray(domain_radius, jnp.float32)
        self.u_bound = jnp.asarray(u_bound, jnp.float32)
        self.u_center = jnp.asarray(u_center, jnp.float32)
        self.near_fraction = jnp.asarray(near_fraction, jnp.float32)
        self.near_band = jnp.asarray(near_band, jnp.float32)
        self.speed_max = jnp.asarray(speed_max, jnp.float32)
        self.max_steps = int(max_steps)

    @property
    def robot(self) -> Robot:
        """The robot whose relative state ``x`` is (the single integrator for ``ElementDynamics``)."""
        return self.dynamics.robot if isinstance(self.dynamics, RelativeDynamics) else SingleIntegrator()

    @property
    def state_dim(self) -> int:
        return int(self.robot.state_dim)


class EnvState(NamedTuple):
    """State of one episode: relative state (n,), step count, RNG key."""

    x: Float[Array, " n"]
    t: Int[Array, ""]
    key: PRNGKeyArray


class Transition(NamedTuple):
    """One observed transition (what the learner may read).

    Attributes:
        x: (n,) state before the step.
        u: (m,) applied (clipped) input.
        xdot: (n,) finite-difference estimate ``(x_next - x) / dt`` (periodic differences
            wrapped, ``robot.displacement``).
        x_next: (n,) state after the step.
        cost: running cost ``C(x, u)`` (the learner knows its own cost).
        terminated: the step entered ``S``.
        truncated: step limit reached or the disc was left.
    """

    x: Float[Array, " n"]
    u: Float[Array, " m"]
    xdot: Float[Array, " n"]
    x_next: Float[Array, " n"]
    cost: Float[Array, ""]
    terminated: Bool[Array, ""]
    truncated: Bool[Array, ""]


# Random draws are made in float32 whatever the x64 mode (``_F32``), then promoted by
# the arithmetic with the parameters: a run whose pytrees were cast to float64 sees
# the same samples as the float32 run (jax.random's float64 stream is a different
# one), so float32-vs-float64 comparisons measure rounding, not sampling.
_F32 = jnp.float32


def uniform_ball(key: PRNGKeyArray, radius, shape=()) -> Float[Array, "... 2"]:
    """Points uniform in the disc ``|p| <= radius``: shape ``shape + (2,)`` (exploration inputs, start states)."""
    k1, k2 = jax.random.split(key)
    r = radius * jnp.sqrt(jax.random.uniform(k1, shape, _F32))
    th = jax.random.uniform(k2, shape, _F32, maxval=2 * jnp.pi)
    return jnp.stack([r * jnp.cos(th), r * jnp.sin(th)], -1)


def sample_state(params: EnvParams, key: PRNGKeyArray, n_tries: int = 16, max_rounds: int = 8) -> Float[Array, " n"]:
    """A start state in the training domain, its position outside ``S`` (rejection sampling).

    The position is uniform in the disc with probability ``1 - near_fraction``, else uniform
    in the band ``0 < d < near_band`` intersected with the disc. Past the position, a periodic
    coordinate (a heading) is uniform on ``[-pi, pi)`` and the others (a relative velocity)
    uniform in the ball ``|x[2:]| <= speed_max``.

    Candidates come ``n_tries`` at a time, uniform in the training disc, or for a band start in
    the smaller disc of radius ``min(bounding radius + near_band, domain_radius)`` that holds the
    band (the same uniform law on the band, accepted about half the time for the 4x2 rectangle
    instead of a sixth); a round with no candidate accepted draws again, up to ``max_rounds``
    rounds. Exact rejection sampling: only past the last round (probability below 1e-20 for the
    default elements) does it take the last candidate outside ``S`` that it saw.
    """
    k_near, k_loop = jax.random.split(key)
    near = jax.random.uniform(k_near, (), _F32) < params.near_fraction
    radius = jnp.where(near, jnp.minimum(params.shape.bounding_radius() + params.near_band, params.domain_radius),
                       params.domain_radius)

    def draw(k):
        cand = uniform_ball(k, radius, (n_tries,))
        d = params.shape.sdf(cand)
        ok = (d > 0.0) & (~near | (d < params.near_band))
        return cand, ok, d > 0.0

    def cond(c):
        r, _, _, done, _ = c
        return (r < max_rounds) & ~done

    def body(c):
        r, k, pos, _, fallback = c
        k, sub = jax.random.split(k)
        cand, ok, outside = draw(sub)
        hit = jnp.any(ok)
        pos = jnp.where(hit, cand[jnp.argmax(ok)], pos)
        fallback = jnp.where(jnp.any(outside), cand[jnp.argmax(outside)], fallback)
        return r + 1, k, pos, hit, fallback

    zero = jnp.zeros(2, _F32)
    _, _, pos, hit, fallback = jax.lax.while_loop(cond, body, (jnp.asarray(0), k_loop, zero, jnp.asarray(False), zero))
    pos = jnp.where(hit, pos, fallback)
    robot = params.robot
    if robot.state_dim == 2:
        return pos
    return jnp.concatenate([pos, _sample_rest(robot, params.speed_max, jax.random.fold_in(key, 1))])


def _sample_rest(robot: Robot, speed_max, key) -> Float[Array, " k"]:
    """The coordinates past the position: periodic ones uniform on [-pi, pi), the others
    uniform in the ball of radius ``speed_max``."""
    per = robot.periodic[2:]
    k1, k2, k3 = jax.random.split(key, 3)
    ang = jax.random.uniform(k1, (len(per),), _F32, minval=-jnp.pi, maxval=jnp.pi)
    k = sum(1 for p in per if not p)
    if k == 0:
        return ang
    g = jax.random.normal(k2, (k,), _F32)
    r = speed_max * jax.random.uniform(k3, (), _F32) ** (1.0 / k)
    ball = r * g / jnp.maximum(jnp.linalg.norm(g), 1e-12)
    out, j, i = [], 0, 0
    for p in per:
        if p:
            out.append(ang[i])
        else:
            out.append(ball[j])
            j += 1
        i += 1
    return jnp.stack(out)


def _rest_norm(robot: Robot, x: Float[Array, " n"]) -> Float[Array, ""]:
    """Norm of the non-periodic coordinates past the position (0 when there are none)."""
    keep = [i for i, p in enumerate(robot.periodic) if i >= 2 and not p]
    if not keep:
        return jnp.zeros((), x.dtype)
    return jnp.linalg.norm(x[jnp.asarray(keep)])


def clip_input(params: EnvParams, u: Float[Array, " m"]) -> Float[Array, " m"]:
    """``u`` moved onto the input ball of ``params`` (Euclidean for ``R = I``, else the R-ball)."""
    robot = params.robot
    if _euclidean(robot):
        return params.u_center + clip_norm(u - params.u_center, params.u_bound)
    w = clip_norm(robot.scale_input(u - params.u_center), params.u_bound)
    return params.u_center + robot.unscale_input(w)


def sample_inputs(params: EnvParams, key: PRNGKeyArray, n: int) -> Float[Array, "n m"]:
    """``n`` inputs uniform in the input ball of ``params`` (see ``EnvParams.u_center``)."""
    robot = params.robot
    w = uniform_ball(key, params.u_bound, (n,))
    if _euclidean(robot):
        return params.u_center + w
    return params.u_center + jax.vmap(robot.unscale_input)(w)


def _euclidean(robot: Robot) -> bool:
    """True for the robots whose input weight is ``R = I`` (decided per class, outside jit)."""
    return type(robot).R is Robot.R


def reset(params: EnvParams, key: PRNGKeyArray) -> EnvState:
    """Start an episode at a random state of the training disc, outside ``S``."""
    key, sub = jax.random.split(key)
    return EnvState(x=sample_state(params, sub), t=jnp.zeros((), jnp.int32), key=key)


def step(params: EnvParams, state: EnvState, u: Float[Array, " m"]):
    """Advance one step of ``dt`` under input ``u`` (clipped to the input ball, :func:`clip_input`).

    Returns:
        ``(next_state, transition)``. ``next_state`` has *not* been reset; use
        ``auto_reset`` (or ``step_auto_reset``) to start a new episode on ``done``.
    """
    nxt, tr, _ = step_timed(params, state, u)
    return nxt, tr


def step_timed(params: EnvParams, state: EnvState, u: Float[Array, " m"]):
    """:func:`step`, also returning the fraction ``tau`` in (0, 1] of ``dt`` that the step lasted
    (below 1 only when it ends in contact): ``(next_state, transition, tau)``."""
    robot = params.robot
    u = clip_input(params, u)
    x_next = params.dynamics.integrate(state.x, u, params.dt)
    terminated = params.shape.sdf(robot.position(x_next)) <= 0.0
    # Contact is an event: like an ODE solver with event detection, the simulator
    # ends the step at the first crossing of the boundary (bisection on the
    # fraction of the step), so the terminal state lies on the boundary of S.
    tau = jnp.where(terminated, _contact_fraction(params, state.x, u), 1.0)
    x_next = jnp.where(terminated, params.dynamics.integrate(state.x, u, tau * params.dt), x_next)
    t = state.t + 1
    out = jnp.linalg.norm(robot.position(x_next)) > params.domain_radius
    if robot.state_dim > 2:
        out = out | (_rest_norm(robot, x_next) > params.speed_max)
    truncated = (~terminated) & ((t >= params.max_steps) | out)
    xdot = robot.displacement(x_next, state.x) / (tau * params.dt)
    tr = Transition(x=state.x, u=u, xdot=xdot, x_next=x_next,
                    cost=params.cost(state.x, u), terminated=terminated, truncated=truncated)
    return EnvState(x=x_next, t=t, key=state.key), tr, tau


def _contact_fraction(params: EnvParams, x, u, iters: int = 20):
    """Smallest step fraction in (0, 1] whose end point is in S (bisection; S is entered once)."""

    def body(_, lohi):
        lo, hi = lohi
        mid = 0.5 * (lo + hi)
        inside = params.shape.sdf(params.robot.position(params.dynamics.integrate(x, u, mid * params.dt))) <= 0.0
        return jnp.where(inside, lo, mid), jnp.where(inside, mid, hi)

    _, hi = jax.lax.fori_loop(0, iters, body, (jnp.float32(0.0), jnp.float32(1.0)))
    return hi


def step_auto_reset(params: EnvParams, state: EnvState, u: Float[Array, " m"]):
    """``step``, then ``reset`` in place when the episode ended (keeps shapes for ``scan``)."""
    nxt, tr = step(params, state, u)
    key, sub = jax.random.split(nxt.key)
    fresh = reset(params, sub)
    done = tr.terminated | tr.truncated
    out = jax.tree.map(lambda a, b: jnp.where(done, a, b), fresh, nxt._replace(key=key))
    return out._replace(key=key), tr


def rollout_explore(params: EnvParams, key: PRNGKeyArray, n_envs: int, n_steps: int,
                    policy=None, uniform_fraction=1.0, noise=0.3, starts=None) -> Transition:
    """Collect ``n_envs x n_steps`` exploration transitions.

    Each input is, with probability ``uniform_fraction``, uniform in the input ball
    (:func:`sample_inputs`); otherwise ``policy(x) + noise * N(0, I)`` (then
    clipped to the bound). Identity (5) of MATH.md holds for every input, so any
    exploration policy gives valid data; sampling around the current policy makes
    the subsolution constraints bind where it matters. Episodes are vmapped over
    ``n_envs`` and scanned over ``n_steps`` with auto-reset.

    Args:
        policy: ``(N, n) -> (N, m)`` (e.g. a model's ``policy``) or ``None``.
        starts: ``(n_envs, n)`` first states of the episodes (``None``: :func:`reset`'s draw);
            episodes that end restart from :func:`reset` either way. Uncertainty-guided
            exploration (``hjb_jax.learn.guided``) passes the states it picked.

    Returns:
        a ``Transition`` whose leaves have leading shape ``(n_steps, n_envs)``.
    """
    k_reset, k_act = jax.random.split(key)
    states = jax.vmap(reset, (None, 0))(params, jax.random.split(k_reset, n_envs))
    if starts is not None:
        if starts.shape != states.x.shape:
            raise ValueError(f"rollout_explore: starts must have shape {states.x.shape} (n_envs, state dim), "
                             f"got {starts.shape}")
        states = states._replace(x=jnp.asarray(starts, states.x.dtype))

    def body(states, k):
        k1, k2, k3 = jax.random.split(k, 3)
        u = sample_inputs(params, k1, n_envs)
        if policy is not None:
            u_pol = policy(states.x) + noise * jax.random.normal(k2, u.shape, _F32)
            coin = jax.random.uniform(k3, (n_envs, 1), _F32) < uniform_fraction
            u = jnp.where(coin, u, u_pol)
        return jax.vmap(step_auto_reset, (None, 0, 0))(params, states, u)

    _, trs = jax.lax.scan(body, states, jax.random.split(k_act, n_steps))
    return trs


def flatten(tr: Transition) -> Transition:
    """Merge leading axes: leaves become ``(N, ...)``."""
    return jax.tree.map(lambda a: a.reshape((-1,) + a.shape[2:]), tr)
