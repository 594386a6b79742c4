"""The discrete-time RL version of the element task, shared by the brax and gymnasium faces.

See ``hjb_jax.baselines.brax_env`` for the reward and termination rules (MATH.md
section 7). No brax import here: the gymnasium face needs only this module.

For any robot (MATH.md section 8) the RL state is the robot's relative state ``x`` (d,), the
observation is :func:`observation` of it (an angle as ``(cos, sin)``), the action ``a`` in
``[-1, 1]^2`` becomes an input in the robot's input ball (:func:`action_to_input`), and the
reward is minus ``dt`` times the running cost with the robot's ``R``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float

from hjb_jax.element import env as envlib
from hjb_jax.element.dynamics import clip_norm
from hjb_jax.element.robots import DoubleIntegrator, Robot, Unicycle
from hjb_jax.models.ppo import observation_layout, observe


def default_exit_penalty(params: envlib.EnvParams, discount: float = 0.0) -> float:
    """An upper bound of the cost to go from the training domain (a feasible plan's cost).

    Single integrator: ``(s + |v|) 2 R`` with ``s = sqrt(|v|^2 + 2q)`` the optimal relative
    speed of Eq. (9): ``F(w) = s|w| + v.w <= (s + |v|)|w|`` with ``|w| <= 2R`` for targets in
    the disc of radius ``R``.

    Unicycle: turn in place first (at most ``pi``, at the cheapest rate
    ``omega = sqrt(2q / r_turn)`` within the input ball; ``r_turn = R[1, 1]``), then the single
    integrator's bound from the point the element's motion carried it to.

    Double integrator (relative speeds up to ``speed_max = S``): brake to rest, accelerate to
    ``S`` toward the element and coast; each speed change of ``S`` at the cheapest acceleration
    ``a = min(sqrt(2q), u_max)`` costs ``(a^2/2 + q) S / a`` and covers ``S^2 / (2a)``.

    With ``lambda > 0`` each is capped at ``q / lambda``, the cost of never arriving (Eq. (8)).
    Assumes ``u_c = 0`` and constant ``q``.
    """
    v = float(np.linalg.norm(np.asarray(params.dynamics.velocity)))
    q = float(params.cost.q)
    radius = float(params.domain_radius)
    robot = params.robot
    s = np.sqrt(v**2 + 2 * q)
    bound = (s + v) * 2 * radius
    if isinstance(robot, Unicycle):
        r_turn = float(np.asarray(params.cost.R)[1, 1])
        w_max = float(params.u_bound) / math.sqrt(float(np.asarray(robot.R)[1, 1]))
        omega = min(math.sqrt(2 * q / r_turn), w_max) if q > 0 else w_max
        t_turn = math.pi / omega
        bound = (0.5 * r_turn * omega**2 + q) * t_turn + (s + v) * (2 * radius + v * t_turn)
    elif isinstance(robot, DoubleIntegrator):
        S = float(params.speed_max)
        a = min(math.sqrt(2 * q), float(params.u_bound)) if q > 0 else float(params.u_bound)
        change = (0.5 * a**2 + q) * S / a
        bound = 2 * change + q * (2 * radius + S**2 / (2 * a)) / S
    if discount > 0 and q > 0:
        bound = min(bound, q / discount)
    return float(bound)


def input_map(robot: Robot) -> Float[Array, "2 2"]:
    """``M`` (2, 2): the input is ``u = M w`` for ``w`` in the disc ``|w| <= u_max``. ``I`` for a robot
    with ``R = I`` (decided per class, as the env's input clip does); else ``L^{-T}`` with
    ``R = L L^T`` (``robot.unscale_input``), so that ``u^T R u = |w|^2``. Jittable (``R`` may be traced)."""
    if envlib._euclidean(robot):
        return jnp.eye(2, dtype=jnp.float32)
    return jax.vmap(robot.unscale_input, out_axes=1)(jnp.eye(2, dtype=jnp.float32))


def action_to_input(a: Float[Array, "... 2"], u_max, robot: Robot | None = None) -> Float[Array, "... 2"]:
    """``[-1, 1]^2 -> the input ball``: scale the box by ``u_max``, project onto the disc, and map it
    into the robot's inputs (``u^T R u <= u_max^2``; :func:`input_map`). ``robot=None``: ``R = I``."""
    w = clip_norm(u_max * jnp.clip(a, -1.0, 1.0), u_max)
    if robot is None or envlib._euclidean(robot):
        return w
    return w @ input_map(robot).T


def observation_spec(robot: Robot) -> tuple[np.ndarray, np.ndarray]:
    """``(source, kind)`` of the observation of ``robot``'s state (``hjb_jax.models.ppo.observation_layout``)."""
    return observation_layout(robot.periodic)


def observation(params: envlib.EnvParams, x: Float[Array, "... d"]) -> Float[Array, "... k"]:
    """What the agent observes of the state ``x``: the state itself, an angle as ``(cos, sin)``.

    Why encode the unicycle's heading: the wrapped angle jumps from ``pi`` to ``-pi`` where the
    value and the policy do not, so a network fed the angle must learn the same function at both
    ends of its input interval from separate samples; ``(cos, sin)`` is continuous on the circle
    and makes ``V_phi`` and the policy periodic by construction. The exported ``PPOModel``
    applies the same map to the state it is given (``obs_source``, ``obs_kind``)."""
    robot = params.robot
    if not any(robot.periodic):
        return x
    source, kind = observation_spec(robot)
    return observe(x, jnp.asarray(source), jnp.asarray(kind))


def _outside(params: envlib.EnvParams, x: Float[Array, " d"]) -> Float[Array, ""]:
    """True when ``x`` lies outside the training domain: its position outside the disc, or its
    non-periodic coordinates past the position (a relative velocity) outside ``speed_max``."""
    robot = params.robot
    out = jnp.linalg.norm(robot.position(x)) > params.domain_radius
    rest = [i for i, per in enumerate(robot.periodic) if i >= 2 and not per]
    if rest:
        out = out | (jnp.linalg.norm(x[jnp.asarray(rest)]) > params.speed_max)
    return out


def env_step(params: envlib.EnvParams, x: Float[Array, " d"], a: Float[Array, " 2"], exit_penalty):
    """One RL step from the state ``x``: ``(x_next, reward, terminated, left, transition)``.

    ``terminated``: the position touched ``S``; ``left``: the step left the training domain (the
    position left the disc, or the double integrator's relative speed left ``speed_max``: the
    element env's truncation short of the step limit). Both end the episode; the step limit is
    not tested here.
    """
    u = action_to_input(a, params.u_bound, params.robot)
    st = envlib.EnvState(x=x, t=jnp.zeros((), jnp.int32), key=jax.random.PRNGKey(0))
    nxt, tr = envlib.step(params, st, u)
    left = (~tr.terminated) & _outside(params, nxt.x)
    reward = -params.dt * tr.cost - jnp.where(left, exit_penalty, 0.0)
    return nxt.x, reward, tr.terminated, left, tr
