"""The Eq. (6) loss against hand-computed values, and branch selection."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics
from hjb_jax.element.env import EnvParams, Transition, flatten, rollout_explore
from hjb_jax.learn.diagnostics import branch_report
from hjb_jax.learn.hjb import LossWeights, advantages, hjb_loss
from hjb_jax.models.base import ValueModel


class Quadratic(ValueModel):
    """V = a |x|^2 + b . x, u* = K x: everything by hand."""

    a: jax.Array
    b: jax.Array
    K: jax.Array

    def value1(self, x):
        return self.a * jnp.dot(x, x) + jnp.dot(self.b, x)

    def policy1(self, x):
        return self.K @ x


class FromFn(ValueModel):
    """Wrap (V, u) functions of one point as a model."""

    vf: object
    uf: object

    def value1(self, x):
        return self.vf(x)

    def policy1(self, x):
        return self.uf(x)


def _tr(x, u, xdot, x_next, cost, term):
    f = lambda a: jnp.asarray(a, jnp.float32)  # noqa: E731
    return Transition(x=f(x), u=f(u), xdot=f(xdot), x_next=f(x_next), cost=f(cost),
                      terminated=jnp.asarray(term), truncated=jnp.zeros(len(term), bool))


def test_loss_terms_match_hand_computation():
    m = Quadratic(a=jnp.float32(0.3), b=jnp.array([0.1, -0.2]), K=jnp.array([[0.5, 0.0], [0.2, -1.0]]))
    R = np.array([[2.0, 0.5], [0.5, 1.0]])
    cost = Cost(q=0.5, R=R, u_c=[0.1, 0.0])
    x = np.array([[1.0, 2.0], [-0.5, 0.3], [0.0, 1.0]])
    u = np.array([[0.3, -0.4], [1.0, 0.0], [0.0, 0.5]])
    xdot = u - np.array([0.2, 0.0])
    x_next = x + 0.1 * xdot
    C = np.array([0.5 * (ui - [0.1, 0]) @ R @ (ui - [0.1, 0]) + 0.5 for ui in u])
    term = np.array([False, True, False])
    tr = _tr(x, u, xdot, x_next, C, term)
    lam = 0.1
    adv = advantages(m, tr, cost, lam)
    # by hand
    V = 0.3 * np.sum(x**2, 1) + x @ np.array([0.1, -0.2])
    gV = 0.6 * x + np.array([0.1, -0.2])
    us = x @ np.array([[0.5, 0.0], [0.2, -1.0]]).T
    a_c = C + np.sum(gV * xdot, 1) - lam * V
    a_a = np.array([0.5 * (u[i] - us[i]) @ R @ (u[i] - us[i]) for i in range(3)])
    np.testing.assert_allclose(adv.critic, a_c, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(adv.actor, a_a, rtol=1e-5, atol=1e-6)
    w = LossWeights(residual=1.0, contact=10.0, subsolution=2.0, positivity=3.0, push=0.5)
    total, terms = hjb_loss(m, tr, cost, lam, w)
    Vn = 0.3 * np.sum(x_next**2, 1) + x_next @ np.array([0.1, -0.2])
    expect = {
        "residual": 0.5 * np.mean((a_a - a_c) ** 2),
        "contact": 0.5 * Vn[1] ** 2,
        "subsolution": 0.5 * np.mean(np.maximum(-a_c, 0) ** 2),
        "positivity": 0.5 * np.mean(np.maximum(-V, 0) ** 2),
        "push": -np.mean(V),
    }
    for k, v in expect.items():
        np.testing.assert_allclose(terms[k], v, rtol=1e-5, atol=1e-7, err_msg=k)
    np.testing.assert_allclose(
        total, expect["residual"] + 10 * expect["contact"] + 2 * expect["subsolution"]
        + 3 * expect["positivity"] + 0.5 * expect["push"], rtol=1e-5)


def _static_task():
    shape = geometry.make_shape("rectangle", width=4.0, height=2.0)
    p = EnvParams(shape, ElementDynamics((0.0, 0.0)), Cost(0.5), dt=0.1, domain_radius=5.5,
                  u_bound=3.0, max_steps=100, near_fraction=0.3)
    tr = flatten(rollout_explore(p, jax.random.PRNGKey(0), 200, 20))
    return shape, p, tr


def test_wrong_branches_have_small_residual_but_are_caught():
    """MATH.md section 2: the negative branch and a phantom target satisfy Eq. (6)
    almost everywhere (small residual), but the branch report flags them; the exact
    value function passes."""
    shape, p, tr = _static_task()
    s = jnp.sqrt(2 * 0.5)
    d = lambda x: jnp.maximum(shape.sdf(x), 0.0)  # noqa: E731
    exact = FromFn(lambda x: s * d(x), lambda x: -s * jax.grad(lambda y: shape.sdf(y))(x))
    negative = FromFn(lambda x: -s * d(x), lambda x: s * jax.grad(lambda y: shape.sdf(y))(x))
    phantom_pt = jnp.array([0.0, 3.5])

    def vph(x):
        return s * jnp.minimum(d(x), jnp.linalg.norm(x - phantom_pt) + 1e-9)

    phantom = FromFn(vph, lambda x: -jax.grad(vph)(x))
    reports = {name: branch_report(m, tr, p.cost, 0.0, p, jax.random.PRNGKey(1), n_starts=256,
                                   horizon=300)
               for name, m in [("exact", exact), ("negative", negative), ("phantom", phantom)]}
    # Least squares cannot tell them apart:
    for r in reports.values():
        assert float(r.residual_rms) < 0.1
    ex = reports["exact"]
    assert float(ex.min_value) >= 0.0 and abs(float(ex.rollout_gap)) < 0.05
    # ... the report can:
    assert float(reports["negative"].min_value) < -0.5
    assert float(reports["negative"].rollout_gap) > 1.0
    assert float(reports["phantom"].rollout_gap) > 0.3
