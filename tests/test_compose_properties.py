"""Property tests (hypothesis) for the composer, Eq. (11)-(12) of MATH.md.

Primitives are GP models with *random* weights (no training): the properties
below must hold for any model, learned well or not. Shapes are fixed so that one
jitted, vmapped ``compose_step`` serves every example: ``J_MAX`` obstacles in two
groups (two primitives), the scene's obstacle count ``n`` being set by parking the
other ``J_MAX - n`` far outside every trusted disc (they are then inactive).
Everything that varies (weights, lengthscale, domain, headings, poses, c, p,
V_min, u_max) is a traced leaf of the ``Composer`` pytree.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from hjb_jax.compose import composer as Cm
from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import make_shape
from hjb_jax.models.gp import GPModel, disc_base_points
from hjb_jax.primitive.core import Primitive

J_MAX = 20
N_AGENTS = 48
BASE = disc_base_points(4.0, 1.0)  # fixed base points (shape); weights are random
U_TOL = 1e-5  # |u| <= u_max (1 + U_TOL)

batched_step = jax.jit(jax.vmap(Cm.compose_step, in_axes=(None, 0, 0, 0)))


def random_primitive(rng, velocity, scale_v, scale_u, kind):
    n = BASE.shape[0]
    model = GPModel(BASE, lengthscale=rng.uniform(0.3, 2.0),
                    mu_v=scale_v * rng.normal(size=n), mu_u=scale_u * rng.normal(size=(n, 2)))
    return Primitive(model=model, shape=make_shape("rectangle", width=2.0, height=1.0),
                     velocity=jnp.asarray(velocity, jnp.float32),
                     cost=Cost(float(rng.uniform(0.0, 2.0))), discount=jnp.float32(rng.uniform(0.0, 0.5)),
                     domain_radius=jnp.float32(rng.uniform(2.0, 6.0)), u_max=jnp.float32(1.0), kind=kind)


def random_scene(seed, n_obs, scale_v, scale_u):
    """A composer for ``n_obs`` nearby obstacles (of J_MAX), and batches of agent, obstacle and
    goal positions: agents uniformly near, at an obstacle's centre, and very far away."""
    rng = np.random.default_rng(seed)
    speeds = rng.uniform(0.0, 3.0, 2)
    prims = [random_primitive(rng, (s, 0.0), scale_v, scale_u, "obstacle") for s in speeds]
    goal = random_primitive(rng, (0.0, 0.0), scale_v, scale_u, "goal")
    heads = rng.uniform(-math.pi, math.pi, J_MAX)
    specs = [Cm.ElementSpec(goal, position=(0.0, 10.0), role="goal")]
    for j in range(J_MAX):
        prim, th = prims[j * 2 // J_MAX], heads[j]
        v = float(prim.velocity[0]) * np.array([math.cos(th), math.sin(th)])
        specs.append(Cm.ElementSpec(prim, heading=th, velocity=v, c=float(rng.uniform(0.05, 10.0))))
    comp = Cm.make_composer(specs, p=float(rng.uniform(0.05, 1.0)), V_min=float(rng.uniform(0.0, 3.0)),
                            u_max=float(10.0 ** rng.uniform(-1, 1)), domain_margin=float(rng.uniform(0, 1.5)),
                            pullback=float(rng.uniform(0.05, 1.0)))
    B = N_AGENTS
    pos = rng.uniform(-6.0, 6.0, (B, J_MAX, 2))
    pos[:, n_obs:] = 1e4 + rng.uniform(0, 100, (B, J_MAX - n_obs, 2))  # parked: inactive
    agents = rng.uniform(-8.0, 8.0, (B, 2))
    if n_obs:
        k = rng.integers(0, n_obs, B // 4)
        agents[: B // 4] = pos[np.arange(B // 4), k]  # exactly at an obstacle's centre (inside it)
    agents[B // 4: B // 4 + 4] = [[1e6, -1e6], [-3e4, 2e4], [1e-30, 0.0], [0.0, 0.0]]  # far outside
    goals = rng.uniform(-1e3, 1e3, (B, 2))
    return comp, (jnp.asarray(agents, jnp.float32), jnp.asarray(pos, jnp.float32), jnp.asarray(goals, jnp.float32))


@settings(max_examples=20, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.integers(0, 2**31 - 1), st.integers(0, J_MAX), st.sampled_from([1e-3, 1.0, 10.0, 1e4]),
       st.sampled_from([1e-3, 1.0, 10.0, 1e3]))
def test_composer_bounded_and_finite(seed, n_obs, scale_v, scale_u):
    """For random weights (V of either sign, up to 1e4; |u*| up to 1e3), random scenes with
    0..20 nearby obstacles and agents inside, near and 1e6 m away: |u| <= u_max, and no
    output of the step (u or any ComposeInfo field) is NaN or inf."""
    comp, (agents, pos, goals) = random_scene(seed, n_obs, scale_v, scale_u)
    u, info = batched_step(comp, agents, pos, goals)
    u = np.asarray(u)
    assert np.all(np.isfinite(u))
    assert np.all(np.linalg.norm(u, axis=1) <= float(comp.u_max) * (1 + U_TOL))
    for name, leaf in info._asdict().items():
        assert np.all(np.isfinite(np.asarray(leaf, float))), name
    # parked obstacles are never in the QP
    assert not np.any(np.asarray(info.active)[:, n_obs:])
    # a step flagged feasible satisfies every active row (normalised, within the solver's tolerance)
    G, rhs, feas = np.asarray(info.G, float), np.asarray(info.rhs, float), np.asarray(info.feasible)
    n = np.linalg.norm(G, axis=-1)
    with np.errstate(all="ignore"):
        res = np.where(n > 1e-19, (np.einsum("bjc,bc->bj", G, u) - rhs) / np.where(n > 0, n, 1), -np.inf)
    assert np.all(res.max(axis=1)[feas] <= 1e-4 * float(comp.u_max)), res.max(axis=1)[feas].max()
