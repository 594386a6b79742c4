"""Policy evaluation by simulation (``hjb_jax.learn.policy_eval``) against the closed forms of
MATH.md section 4: the exact policy's simulated cost is Eq. (8) / (9), so the gap ``V - V^pi`` of the
exact primitive vanishes; a wrong value shows in the gap; a worse policy pays more (``V^pi >= V*``)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics
from hjb_jax.element.env import EnvParams, uniform_ball
from hjb_jax.element.geometry import Rectangle
from hjb_jax.learn.policy_eval import evaluation_params, value_gap
from hjb_jax.primitive.exact import exact_primitive

SHAPE = Rectangle(4.0, 2.0)


def _starts(n=300, seed=0):
    x = np.asarray(uniform_ball(jax.random.PRNGKey(seed), 4.5, (4 * n,)))
    return jnp.asarray(x[np.asarray(SHAPE.sdf(jnp.asarray(x))) > 0.05][:n])


def _params(velocity, dt=0.02):
    env = EnvParams(SHAPE, dynamics=ElementDynamics(velocity), cost=Cost(0.5), dt=0.1, domain_radius=5.5,
                    u_bound=3.0, u_center=velocity)
    return evaluation_params(env, dt=dt)


# The car's V has a kink (two optimal contact points) that the policy, held for a step, crosses
# back and forth: a first-order extra cost there (measured max |gap| 1.0% of max V at dt 0.02,
# 0.25% at 0.005), so it is simulated at the finer step. Static: 1e-6 of max V at 0.02.
@pytest.mark.parametrize("velocity,discount,dt", [((0.0, 0.0), 0.1, 0.02), ((0.0, 0.0), 0.0, 0.02),
                                                  ((0.8, 0.0), 0.0, 0.005)])
def test_the_exact_policy_pays_the_exact_value(velocity, discount, dt):
    prim = exact_primitive(SHAPE, velocity, q=0.5, discount=discount)
    x = _starts()
    steps = int(16 / dt)
    gap, J, reached = jax.jit(lambda m, p, s: value_gap(m, p, s, steps, discount))(prim.model, _params(velocity, dt), x)
    gap, J, reached = map(np.asarray, (gap, J, reached))
    V = np.asarray(prim.model.value(x))
    assert reached.all()
    assert np.max(np.abs(gap)) <= 4e-3 * np.max(V), (np.max(np.abs(gap)), np.max(V))


def test_the_gap_sees_a_wrong_value_and_a_worse_policy_pays_more():
    prim = exact_primitive(SHAPE, (0.0, 0.0), q=0.5, discount=0.1)
    x = _starts(seed=1)
    params = _params((0.0, 0.0))

    class Lifted:  # V raised by a bump, u* kept: the gap is the bump
        def value(self, s):
            return prim.model.value(s) + 0.3 * jnp.exp(-jnp.sum((s - jnp.array([3.0, 1.0])) ** 2, -1))

        def policy(self, s):
            return prim.model.policy(s)

    gap, _, reached = value_gap(Lifted(), params, x, 800, 0.1)
    bump = 0.3 * np.exp(-np.sum((np.asarray(x) - [3.0, 1.0]) ** 2, -1))
    np.testing.assert_allclose(np.asarray(gap), bump, atol=3e-3 * float(np.max(prim.model.value(x))))
    assert bool(np.all(reached))

    class Turned:  # u* turned by 25 degrees: reaches the element later, pays more
        def value(self, s):
            return prim.model.value(s)

        def policy(self, s):
            c, n = np.cos(0.44), np.sin(0.44)
            u = prim.model.policy(s)
            return jnp.stack([c * u[:, 0] - n * u[:, 1], n * u[:, 0] + c * u[:, 1]], -1)

    gap, J, reached = map(np.asarray, value_gap(Turned(), params, x, 2000, 0.1))
    V = np.asarray(prim.model.value(x))
    ok = reached
    assert ok.mean() > 0.9
    assert np.all(J[ok] >= V[ok] - 3e-3 * V.max())  # V^pi >= V* for any policy
    assert np.median(-gap[ok]) > 0.02 * V.max()      # and this one is clearly worse


def test_fit_field_recovers_a_smooth_field_and_equals_the_dense_solve():
    """``fit_field`` (sparse design matrix) against the dense normal equations on the same basis, and
    against the function it samples; bad input is refused naming what is wrong."""
    from hjb_jax.learn.policy_eval import fit_field

    x = np.asarray(uniform_ball(jax.random.PRNGKey(3), 4.5, (20000,)))
    f = lambda p: np.sin(p[:, 0]) + 0.5 * p[:, 1]  # noqa: E731
    field = fit_field(x, f(x), 5.0, 0.5)
    held = np.asarray(uniform_ball(jax.random.PRNGKey(4), 4.0, (2000,)))
    assert np.max(np.abs(np.asarray(field.value(jnp.asarray(held))) - f(held))) < 0.02
    F = np.asarray(field.critic_features(jnp.asarray(x)), np.float64)
    G = F.T @ F
    w = np.linalg.solve(G + 1e-3 * np.trace(G) / G.shape[0] * np.eye(G.shape[0]), F.T @ f(x))
    # the Gram blocks are summed in float32 (hjb_jax.learn.row_residual._normal_equations): measured
    # 1.5e-4 of max |w| against this float64 solve
    np.testing.assert_allclose(np.asarray(field.w_v), w, atol=1e-3 * np.abs(w).max())
    with pytest.raises(ValueError, match="one value per point"):
        fit_field(x, f(x)[:-1], 5.0, 0.5)
    with pytest.raises(ValueError, match="finite"):
        fit_field(x, np.full(len(x), np.nan), 5.0, 0.5)


def test_error_field_recovers_a_known_lift_and_refuses_a_policy_that_never_arrives():
    """``error_field`` (what ``trainer.posterior.error_field`` stores): with the exact u* and V lifted by
    a known bump, the fitted field of ``|V - V^pi|`` is the bump (its peak 0.3 at (3, 1), 0 far from
    it; measured 0.300 and 0.233 at (3, 1) and (2.6, 1.3) against 0.300 and 0.234, c = 1.04, with
    2,000 starts on a 0.5 m basis); where the policy stalls, it fits the lower bound ``J - V`` of
    the gap that its unfinished rollouts give (``unreached="skip"`` leaves them out);
    with a policy that never reaches
    the element, no field is built and the reason is given."""
    from hjb_jax.learn.policy_eval import error_field

    prim = exact_primitive(SHAPE, (0.0, 0.0), q=0.5, discount=0.1)
    env = EnvParams(SHAPE, cost=Cost(0.5), domain_radius=5.5)

    class Lifted:
        def value(self, s):
            return prim.model.value(s) + 0.3 * jnp.exp(-jnp.sum((s - jnp.array([3.0, 1.0])) ** 2, -1))

        def policy(self, s):
            return prim.model.policy(s)

    field, c, stats = error_field(Lifted(), env, 0.1, jax.random.PRNGKey(0), 2000, 0.02, 16.0, 0.5)
    assert stats["reached"] == stats["starts"] == 2000 and 0.5 < c < 2.0
    e = np.asarray(field.value(jnp.asarray([[3.0, 1.0], [2.6, 1.3], [-3.0, -1.5], [0.0, -4.0]])))
    assert 0.27 < e[0] < 0.33 and 0.21 < e[1] < 0.26, e
    assert np.all(np.abs(e[2:]) < 0.01), e

    class Away:  # walks away from the element: leaves the disc, never reaches it
        def value(self, s):
            return prim.model.value(s)

        def policy(self, s):
            return s / jnp.linalg.norm(s, axis=-1, keepdims=True)

    field, c, stats = error_field(Away(), env, 0.1, jax.random.PRNGKey(0), 200, 0.05, 4.0, 0.5)
    assert field is None and np.isnan(c) and stats["reached"] == 0 and "0 of 200" in stats["why"]

    class Stalls:  # the exact u* where x > 0, standing still where x < 0: never arrives from there
        def value(self, s):
            return prim.model.value(s)

        def policy(self, s):
            return jnp.where(s[:, :1] > 0, prim.model.policy(s), 0.0)

    # standing still for 8 s pays J = q (1 - e^(-0.8)) / lambda = 2.75 <= V^pi, so the field holds the
    # lower bound J - V where the policy stalls and about 0 where it works (measured 0.952 and 1.110
    # against 0.953 and 1.113, and 0.0003 and 0.007; 1,000 of 2,000 reached)
    field, c, stats = error_field(Stalls(), env, 0.1, jax.random.PRNGKey(1), 2000, 0.05, 8.0, 0.5)
    assert 0.3 < stats["reached"] / stats["starts"] < 0.7
    pts = jnp.asarray([[-4.0, 0.0], [-3.0, 2.5], [4.0, 0.0], [3.0, -2.5]])
    e, V = np.asarray(field.value(pts)), np.asarray(prim.model.value(pts))
    bound = 0.5 * (1 - np.exp(-0.8)) / 0.1 - V
    assert np.all(np.abs(e[:2] - bound[:2]) < 0.05 * bound[:2]), (e, bound)
    assert np.all(np.abs(e[2:]) < 0.02), e
    # "skip" leaves the unfinished rollouts out: the field then misses where the policy stalls
    skip, _, _ = error_field(Stalls(), env, 0.1, jax.random.PRNGKey(1), 2000, 0.05, 8.0, 0.5, unreached="skip")
    assert np.all(np.asarray(skip.value(pts))[:2] < 0.5 * bound[:2])
    with pytest.raises(ValueError, match="unreached must be"):
        error_field(Stalls(), env, 0.1, jax.random.PRNGKey(1), 200, 0.05, 8.0, 0.5, unreached="zero")
