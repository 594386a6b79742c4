"""The composer (Eq. (11)-(12) of MATH.md), frames, gating, scenarios and the oracle.

Primitives here are *exact* (``hjb_jax.primitive.exact``): a real ``Primitive`` whose
model returns the closed-form V and u* of MATH.md section 4 (Eq. (8) static, Eq. (9) moving), so
that forward invariance of the safe set is a theorem the closed loop must
reproduce, not a property of a fit.
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from types import SimpleNamespace

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import scenarios as S
from hjb_jax.compose import composer as Cm
from hjb_jax.compose.oracle import make_oracle
from hjb_jax.element.cost import Cost
from hjb_jax.element.geometry import Circle, Rectangle
from hjb_jax.models.base import ValueModel
from hjb_jax.primitive.exact import exact_primitive
from hjb_jax.reference import exact as ref

CAR_V = (0.8, 0.0)
step = jax.jit(Cm.compose_step)


class ConstModel(ValueModel):
    """A broken "learned" model: constant V (possibly negative) and u*."""

    V: float
    u: tuple

    def value1(self, x):
        return jnp.asarray(self.V, jnp.float32)

    def policy1(self, x):
        return jnp.asarray(self.u, jnp.float32)


@pytest.fixture(scope="module")
def car():
    return exact_primitive(Rectangle(4.0, 2.0), CAR_V, kind="obstacle")


@pytest.fixture(scope="module")
def goal():
    return exact_primitive(Rectangle(2.0, 2.0), kind="goal")


def goal_spec(goal, at=(0.0, 10.0)):
    return Cm.ElementSpec(goal, position=at, role="goal")


def car_spec(car, at=(0.0, 0.0), direction=1, c=None):
    return Cm.ElementSpec(car, position=at, heading=0.0 if direction == 1 else math.pi,
                          velocity=(direction * 0.8, 0.0), c=c)


# ----------------------------------------------------------------------------- exact primitives
def test_exact_primitive_is_the_reference_and_compiles_once(car, goal):
    """hjb_jax.primitive.exact: V, u* are the MATH.md section 4 formulas picked by ``method``,
    grad V = -u* agrees with jax.grad of V, and composers built from exact primitives of other
    sizes and speeds reuse one compiled ``compose_step``."""
    x = jnp.asarray([[3.0, 0.5], [-4.0, -1.5], [0.5, 2.5], [0.0, 0.0]])  # the last is inside
    assert car.model.method == "exact_moving" and goal.model.method == "exact_static"
    V, u = car.model.value_policy(x)
    Vr, ur = ref.exact_moving(Rectangle(4.0, 2.0), jnp.asarray(CAR_V), 0.5, x)
    np.testing.assert_allclose(V, Vr, rtol=1e-6)
    np.testing.assert_allclose(u, ur, rtol=1e-6, atol=1e-7)
    assert float(V[3]) == 0.0 and np.all(np.asarray(u[3]) == 0.0)
    g = jax.grad(lambda y: jnp.sum(car.value(y)))(x[:3])
    np.testing.assert_allclose(car.grad_value(x[:3]), g, rtol=1e-4, atol=1e-5)
    disc = exact_primitive(Circle(1.0), discount=0.2)  # static with a discount: Eq. (8)
    np.testing.assert_allclose(disc.value(x), ref.exact_static(Circle(1.0), 0.5, 0.2, x)[0], rtol=1e-6)
    both = exact_primitive(Rectangle(1.0, 1.0), (0.5, 0.0), discount=0.1)
    assert both.model.method == "semi_analytic" and float(both.discount) == pytest.approx(0.1)
    with pytest.raises(ValueError, match="discount == 0"):
        exact_primitive(Rectangle(1.0, 1.0), (0.5, 0.0), discount=0.1, method="exact_moving")
    with pytest.raises(ValueError, match="q must be > 0"):
        exact_primitive(Rectangle(1.0, 1.0), q=0.0)

    traces = []

    @jax.jit
    def f(comp, agent, cars):
        traces.append(1)
        return Cm.compose_step(comp, agent, cars)

    for w, speed in ((4.0, 0.8), (2.0, 0.3)):
        other = exact_primitive(Rectangle(w, 1.0), (speed, 0.0), kind="obstacle")
        comp = Cm.make_composer([goal_spec(goal), Cm.ElementSpec(other, velocity=(speed, 0.0))])
        u, info = f(comp, jnp.asarray([0.0, -2.5]), jnp.zeros((1, 2)))
        assert bool(info.active[0]) and np.isfinite(np.asarray(u)).all()
    assert len(traces) == 1


# ----------------------------------------------------------------------------- Eq. (10)-(11)
def test_eq11_row_is_the_cbf_condition_general_R_uc():
    """b - a.u = (c/p) h V^{1-p} + Vdot(u) for every u, with Vdot = grad V . (f + u) and
    (V, u*) satisfying the HJB (Eq. (4)-(5)) for a general R and u_c (by hand)."""
    rng = np.random.default_rng(0)
    A = rng.normal(size=(2, 2))
    R = A @ A.T + 0.5 * np.eye(2)
    u_c, gradV, f = rng.normal(size=2), rng.normal(size=2), rng.normal(size=2)
    q, lam, c, p, V_min = 0.7, 0.3, 1.7, 0.6, 0.2
    u_star = u_c - np.linalg.solve(R, gradV)  # Eq. (5) with g = I
    C = 0.5 * (u_star - u_c) @ R @ (u_star - u_c) + q
    # the HJB min_u A = 0 fixes V = (C + grad V . (f + u*)) / lambda; pick f so that V = 2
    f = f - (f @ gradV) * gradV / (gradV @ gradV)
    f = f + gradV * (2.0 * lam - C - gradV @ u_star) / (gradV @ gradV)
    V = (C + gradV @ (f + u_star)) / lam
    assert V == pytest.approx(2.0)
    prim = SimpleNamespace(cost=Cost(q, R, u_c), discount=jnp.float32(lam))
    a, b, h = Cm.cbf_row(jnp.asarray([V], jnp.float32), jnp.asarray([u_star], jnp.float32), prim,
                         jnp.float32(c), p, V_min)
    assert float(h[0]) == pytest.approx(V**p - V_min, rel=1e-5)
    for u in rng.normal(size=(5, 2)):
        lhs = float(b[0] - a[0] @ u)
        want = (c / p) * (V**p - V_min) * V ** (1 - p) + gradV @ (f + u)
        assert lhs == pytest.approx(want, rel=1e-4, abs=1e-4)


def _chase(composer, agent0, dt=0.01, steps=300):
    """Closed loop against one car at the origin driving +x at 0.8 (true motion)."""
    v = jnp.asarray(CAR_V)

    def body(pos, k):
        car_pos = (k * dt * v)[None]
        u, info = Cm.compose_step(composer, pos, car_pos)
        row = info.G[0] @ u - info.rhs[0]
        return pos + dt * u, (info.V[0], row / jnp.maximum(jnp.linalg.norm(info.G[0]), 1e-9),
                              info.feasible, info.active[0])

    _, out = jax.lax.scan(body, jnp.asarray(agent0, jnp.float32), jnp.arange(steps))
    return [np.asarray(o) for o in out]


@pytest.mark.parametrize("p", [1.0, 0.5])
def test_corrected_sign_keeps_V_above_V_min(car, goal, p):
    """Agent ahead of an oncoming car, goal behind the car: the goal pulls the agent into
    the car. With exact V, the corrected Eq. (11) holds at every step and V never drops
    below the safe level V_min^{1/p}; the constraint does bind."""
    V_min = 0.5**p  # safe set V >= 0.5
    comp = Cm.make_composer([goal_spec(goal, (-20.0, 0.3)), car_spec(car)], p=p, c=1.0, V_min=V_min,
                            domain_margin=0.0, pullback=0.9)
    V, row, feas, active = _chase(comp, (4.5, 0.3))
    assert active.all() and feas.all()
    assert row.max() <= 1e-4
    assert V.min() >= 0.5 - 5e-3
    assert V.min() <= 0.5 + 0.05  # it was pushed to the boundary of the safe set


def test_paper_sign_violates(car, goal):
    """The same chase with the paper's printed minus sign lets V fall well below V_min
    (ahead of a moving car 1/2 |u*|^2 - q < 0, so the misprint loosens the constraint)."""
    comp = Cm.make_composer([goal_spec(goal, (-20.0, 0.3)), car_spec(car)], p=1.0, c=1.0,
                            V_min=0.5, domain_margin=0.0, pullback=0.9, sign=-1)
    V, *_ = _chase(comp, (4.5, 0.3))
    assert V.min() < 0.5 - 0.2


# ----------------------------------------------------------------------------- frames, gating
def test_rotated_by_pi_is_the_mirrored_state(car, goal):
    pj, agent = jnp.asarray([2.0, 3.0]), jnp.asarray([5.0, 3.5])
    comp = Cm.make_composer([goal_spec(goal), car_spec(car, tuple(pj.tolist()), direction=-1)],
                            V_min=0.0, domain_margin=0.0)
    _, info = step(comp, agent, pj[None])
    xm = -(agent - pj)[None]  # Rot(pi)^T d = -d
    V, us = car.value(xm), car.policy(xm)
    np.testing.assert_allclose(info.V, V, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(info.G[0], -us[0], rtol=1e-5, atol=1e-5)  # Rot(pi) u*
    _, b, _ = Cm.cbf_row(V, us, car, jnp.ones(1), 1.0, 0.0)
    np.testing.assert_allclose(info.rhs, b, rtol=1e-5, atol=1e-5)


def test_general_heading_and_physical_direction(car, goal):
    th = 0.7
    c, s = math.cos(th), math.sin(th)
    pj, d = np.array([1.0, -2.0]), np.array([1.5, 2.0])
    spec = Cm.ElementSpec(car, position=pj, heading=th, velocity=(0.8 * c, 0.8 * s))
    comp = Cm.make_composer([goal_spec(goal), spec])
    _, info = step(comp, jnp.asarray(pj + d), jnp.asarray(pj)[None])
    x = np.array([[c * d[0] + s * d[1], -s * d[0] + c * d[1]]])
    np.testing.assert_allclose(info.V, car.value(jnp.asarray(x, jnp.float32)), rtol=1e-5)
    # A +x primitive standing for a car driving -x: V is smaller ahead of it (its -x side).
    comp = Cm.make_composer([goal_spec(goal), car_spec(car, direction=-1)])
    V_ahead = step(comp, jnp.asarray([-3.5, 0.0]), jnp.zeros((1, 2)))[1].V[0]
    V_behind = step(comp, jnp.asarray([3.5, 0.0]), jnp.zeros((1, 2)))[1].V[0]
    assert float(V_ahead) < 0.5 * float(V_behind)


def test_domain_gating(car, goal):
    comp = Cm.make_composer([goal_spec(goal), car_spec(car)], domain_margin=1.0, V_min=0.5)
    far = jnp.asarray([0.0, 5.0])  # |x| = 5.0 > 5.5 - 1.0
    u, info = step(comp, far, jnp.zeros((1, 2)))
    assert not bool(info.active[0])
    assert np.all(np.asarray(info.G) == 0) and float(info.rhs[0]) == 1.0 and float(info.V[0]) == 0
    np.testing.assert_allclose(u, info.u_goal, atol=1e-6)  # unconstrained: u = u_g (|u_g| = 1)
    comp0 = Cm.make_composer([goal_spec(goal), car_spec(car)], domain_margin=0.0, V_min=0.5)
    assert bool(step(comp0, far, jnp.zeros((1, 2)))[1].active[0])
    near = jnp.asarray([0.0, 1.5])
    assert bool(step(comp, near, jnp.zeros((1, 2)))[1].active[0])


def test_goal_pull_back_any_distance(goal):
    """The goal primitive is read on its domain along the same ray: from 8 m or 80 m away
    u_g points at the goal with the primitive's speed sqrt(2q) = 1."""
    for dist in (8.0, 80.0):
        comp = Cm.make_composer([goal_spec(goal, (0.0, dist))], pullback=0.9)
        u, info = step(comp, jnp.zeros(2), jnp.zeros((0, 2)))
        np.testing.assert_allclose(info.u_goal, [0.0, 1.0], atol=1e-5)
        np.testing.assert_allclose(u, [0.0, 1.0], atol=1e-5)


# ----------------------------------------------------------------------------- robustness
def test_infeasible_scene_reports_and_stays_finite(car, goal):
    """Head-on between two cars 0.5 m from each front with a high V_min: no input keeps
    both safe. The QP says so and returns a finite, bounded u."""
    specs = [goal_spec(goal, (0.0, 10.0)), car_spec(car, (-2.5, 0.0), 1), car_spec(car, (2.5, 0.0), -1)]
    comp = Cm.make_composer(specs, p=0.5, c=1.0, V_min=1.0)
    u, info = step(comp, jnp.zeros(2), jnp.asarray([[-2.5, 0.0], [2.5, 0.0]]))
    assert not bool(info.feasible)
    assert np.all(np.isfinite(u)) and float(jnp.linalg.norm(u)) <= 1.0 + 1e-5
    # Inside a car (exact V = 0) and a model with V < 0: floored, never NaN.
    u, info = step(comp, jnp.asarray([-2.5, 0.2]), jnp.asarray([[-2.5, 0.0], [2.5, 0.0]]))
    assert np.all(np.isfinite(u)) and not bool(info.feasible)
    bad = eqx.tree_at(lambda t: t.model, car, ConstModel(-0.3, (0.5, 0.0)))
    comp = Cm.make_composer([goal_spec(goal), car_spec(bad)], p=0.5, V_min=0.2)
    u, info = step(comp, jnp.asarray([1.0, 1.5]), jnp.zeros((1, 2)))
    for leaf in jax.tree.leaves((u, info)):
        assert np.all(np.isfinite(np.asarray(leaf, float)))


def test_rows_match_the_matrix_forms_for_interleaved_groups(car, goal):
    """compose_step writes the frame rotations and Eq. (11) out as multiply-adds, evaluates each
    primitive once on its stacked obstacles and puts the rows back in element order. Against the
    matrix forms (x = Rot^T d, a = Rot (u* - u_c)^T R, u*^T R u*), obstacle by obstacle in float64,
    with two primitives interleaved (groups (0, 2, 3), gathered, and (1, 4)), general headings, a
    non-identity R and u_c, a discount and p < 1: the same V, h, G, rhs, active and u_g to float32
    rounding, and u is the QP's answer on those rows."""
    from hjb_jax.compose.frames import rot
    from hjb_jax.qcqp import solve

    cost = Cost(q=0.4, R=[[1.5, 0.2], [0.2, 0.8]], u_c=[0.1, -0.2])
    car_a = eqx.tree_at(lambda t: (t.cost, t.discount), car, (cost, jnp.float32(0.1)))
    car_b = exact_primitive(Rectangle(3.0, 1.5), CAR_V, kind="obstacle", domain_radius=4.0)
    heads = [0.3, math.pi, -1.2, 2.0, 0.0]
    prims = [car_a, car_b, car_a, car_a, car_b]
    cs = [1.0, 2.0, 0.5, 1.5, 3.0]
    specs = [goal_spec(goal, (1.0, 9.0))] + [
        Cm.ElementSpec(pr, heading=th, velocity=(0.8 * math.cos(th), 0.8 * math.sin(th)), c=c)
        for pr, th, c in zip(prims, heads, cs)]
    p, V_min, margin = 0.7, 0.4, 0.5
    comp = Cm.make_composer(specs, p=p, V_min=V_min, domain_margin=margin, pullback=0.8)
    assert [g.index for g in comp.groups] == [(0, 2, 3), (1, 4)]
    pos = np.array([[1.0, 0.5], [-1.5, 2.0], [2.5, -1.0], [0.5, 3.5], [-0.5, -4.5]], np.float32)
    n_active = []
    for agent in ([0.2, 0.4], [1.5, 1.0], [-2.0, 0.0]):
        agent = np.asarray(agent, np.float32)
        u, info = step(comp, jnp.asarray(agent), jnp.asarray(pos))
        for j, (pr, th, c) in enumerate(zip(prims, heads, cs)):
            Rj = np.asarray(rot(th), float)
            x = Rj.T @ (agent - pos[j]).astype(float)
            V = float(pr.value(jnp.asarray(x[None], jnp.float32))[0])
            us = np.asarray(pr.policy(jnp.asarray(x[None], jnp.float32))[0], float)
            R, uc, q = (np.asarray(v, float) for v in (pr.cost.R, pr.cost.u_c, pr.cost.q))
            Vc = max(V, 1e-6)
            h = Vc**p - V_min
            a = Rj @ ((us - uc) @ R)
            b = (c / p) * h * Vc ** (1 - p) + 0.5 * us @ R @ us - 0.5 * uc @ R @ uc - q \
                + float(pr.discount) * Vc
            active = np.linalg.norm(x) <= float(pr.domain_radius) - margin
            assert bool(info.active[j]) == active, j
            np.testing.assert_allclose(info.V[j], V if active else 0.0, rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(info.h[j], h if active else 0.0, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(info.G[j], a if active else 0.0, rtol=1e-5, atol=1e-5)
            np.testing.assert_allclose(info.rhs[j], b if active else 1.0, rtol=1e-5, atol=1e-5)
        n_active.append(int(np.sum(info.active)))
        xg = agent - np.asarray([1.0, 9.0])  # the agent in the goal's frame (heading 0)
        xg = xg * min(1.0, 0.8 * 5.5 / np.linalg.norm(xg))
        ug = np.asarray(goal.policy(jnp.asarray(xg[None], jnp.float32))[0])
        np.testing.assert_allclose(info.u_goal, ug, rtol=1e-5, atol=1e-6)
        np.testing.assert_allclose(u, solve(info.u_goal, info.G, info.rhs, comp.u_max).u, atol=1e-6)
    assert min(n_active) < 5 and max(n_active) > 1, n_active  # gating is exercised


def test_vmap_over_scenes_equals_loop(car, goal):
    scene = S.street_scene(S.StreetCrossing(cars_per_lane=1, car_gap=20.0))
    comp = Cm.make_composer(S.element_specs(scene, goal, car), p=0.7, c=1.5, V_min=0.4)
    keys = jax.random.split(jax.random.PRNGKey(3), 5)
    cars = jax.vmap(lambda k: S.initial_cars(scene, k))(keys)
    agents = jax.random.uniform(keys[0], (5, 2), minval=-2.0, maxval=6.0)
    goals = jax.random.uniform(keys[1], (5, 2), minval=5.0, maxval=12.0)
    ub, ib = jax.jit(jax.vmap(Cm.compose_step, in_axes=(None, 0, 0, 0)))(comp, agents, cars, goals)
    for i in range(5):
        u, info = step(comp, agents[i], cars[i], goals[i])
        np.testing.assert_allclose(ub[i], u, rtol=1e-5, atol=1e-6)
        for a, b in zip(jax.tree.leaves(info), jax.tree.leaves(ib)):
            np.testing.assert_allclose(np.asarray(b[i], float), np.asarray(a, float), rtol=1e-5,
                                       atol=1e-5)


def test_prepared_gp_equals_the_model():
    """The composer's form of a GP (``GPModel.prepared``: K^{-1} mu formed once) gives the
    GPModel's V and u* to float32 rounding, and the composer uses it."""
    from hjb_jax.models.gp import GPModel, disc_base_points

    base = disc_base_points(6.5, 0.5)
    b = jnp.asarray(base)
    r = jnp.linalg.norm(b, axis=1)  # smooth means, like a trained distance-like V
    m = GPModel(base, 0.75, mu_v=r + 0.3 * jnp.sin(b[:, 0]),
                mu_u=-b / jnp.maximum(r, 0.5)[:, None] + 0.2 * jnp.cos(b[:, ::-1]))
    x = jax.random.uniform(jax.random.PRNGKey(0), (64, 2), minval=-6.0, maxval=6.0)
    prepared = m.prepared()
    assert type(prepared).__name__ == "GPWeights"
    V, u = prepared.value_policy(x)
    scale = float(jnp.max(jnp.abs(m.value(x))))
    np.testing.assert_allclose(V, m.value(x), atol=1e-5 * scale)
    np.testing.assert_allclose(u, m.policy(x), atol=1e-5 * float(jnp.max(jnp.abs(m.policy(x)))))
    # The rows of Eq. (11) come from the kernel weights, not from a second GP evaluator.
    vr, ur = jax.vmap(jax.grad(lambda xi: prepared.value1(xi)))(x), jax.vmap(jax.grad(m.value1))(x)
    np.testing.assert_allclose(vr, ur, atol=1e-4 * float(jnp.max(jnp.abs(ur))))


# ----------------------------------------------------------------------------- validation
def test_mismatched_motion_is_refused(car, goal):
    with pytest.raises(ValueError, match=r"trained moving at \[0.8, 0.0\].*heading=3.14159"):
        Cm.ElementSpec(car, velocity=(-0.8, 0.0), heading=0.0)
    Cm.ElementSpec(car, velocity=(-0.8, 0.0), heading=math.pi)  # the opposite lane: fine
    with pytest.raises(ValueError, match="speeds differ"):
        Cm.ElementSpec(car, velocity=(1.2, 0.0))
    with pytest.raises(ValueError, match="trained moving"):
        Cm.ElementSpec(car, velocity=(0.0, 0.0))  # a parked car is another element
    with pytest.raises(ValueError, match="trained moving"):
        Cm.ElementSpec(goal, velocity=(0.0, 0.5), role="goal")
    with pytest.raises(ValueError, match="exactly one goal"):
        Cm.make_composer([car_spec(car)])
    with pytest.raises(ValueError, match="p must be"):
        Cm.make_composer([goal_spec(goal), car_spec(car)], p=1.5)
    with pytest.raises(ValueError, match="one value per obstacle"):
        Cm.make_composer([goal_spec(goal), car_spec(car)], c=[1.0, 2.0])
    scene = S.street_scene(S.StreetCrossing(car_speed=0.5))
    with pytest.raises(ValueError, match="speeds differ"):
        S.element_specs(scene, goal, car)


# ----------------------------------------------------------------------------- scenarios
def test_cbf_violation_metric_by_hand():
    h = np.array([[[1.0], [0.95], [0.80], [0.7]]])  # c dt = 0.1: bounds 0.9, 0.855, 0.72
    ep = S.Episode(agent=np.zeros((1, 5, 2)), cars=np.zeros((1, 5, 1, 2)), u=np.zeros((1, 4, 2)),
                   h=h, active=np.ones((1, 4, 1), bool), feasible=np.array([[1, 1, 0, 1]], bool),
                   clearance=np.array([[1.0, 0.5, 0.3, 0.4, 0.2]]), alive=np.ones((1, 4), bool),
                   status=np.array([1]), steps=np.array([4]))
    m = S.episode_metrics(ep, c=np.array([1.0]), dt=0.1, cbf_tol=0.01)
    assert m["cbf_violation_rate"] == pytest.approx(2 / 3)  # steps 1 and 2 fail
    assert m["infeasible_rate"] == pytest.approx(0.25)
    assert m["min_clearance"] == pytest.approx(0.2) and m["success_rate"] == 1.0
    assert m["mean_steps_to_goal"] == 4.0
    assert "risk_relaxed_rate" not in m  # an episode without the record
    # the risk rows' relaxation (ComposeInfo.risk_scale): counted over the steps taken only
    ep2 = ep._replace(alive=np.array([[1, 1, 1, 0]], bool), risk_scale=np.array([[1.0, 0.5, 0.0, 0.25]]))
    m2 = S.episode_metrics(ep2, c=np.array([1.0]), dt=0.1, cbf_tol=0.01)
    assert m2["risk_relaxed_rate"] == pytest.approx(2 / 3) and m2["risk_scale_mean"] == pytest.approx(0.5)
    assert m2["risk_relaxed_episodes"] == 1


def test_street_crossing_oracle_and_exact_composer(car, goal):
    """Both controllers on the default street crossing: every episode reaches the goal
    without collision; the traffic really is in the way (the agent waits)."""
    cfg = S.StreetCrossing(horizon=250)
    scene = S.street_scene(cfg)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    orc = make_oracle(scene, c=1.0)
    ep = S.rollout_batch(scene, orc, keys)
    m = S.episode_metrics(ep, np.asarray(orc.c), cfg.dt)
    assert m["collision_rate"] == 0.0 and m["success_rate"] == 1.0
    comp = Cm.make_composer(S.element_specs(scene, goal, car), p=1.0, c=1.0, V_min=0.5)
    ep = S.rollout_batch(scene, comp, keys)
    m = S.episode_metrics(ep, np.asarray(comp.c), cfg.dt)
    assert m["collision_rate"] == 0.0 and m["success_rate"] == 1.0
    assert m["min_clearance"] > 0.1
    assert m["risk_relaxed_rate"] == 0.0 and m["risk_scale_mean"] == 1.0  # kappa = 0: nothing to relax
    assert m["mean_steps_to_goal"] > 105  # a straight 9 m dash would take 90 steps
    # the true car motion is simulated: cars move at 0.8 and wrap at L = 40
    d = np.asarray(ep.cars[0, 10] - ep.cars[0, 0])
    np.testing.assert_allclose(np.abs(np.where(np.abs(d[:, 0]) > 20, 40 - np.abs(d[:, 0]),
                                               d[:, 0])), 0.8, atol=1e-4)


def test_scenario_config_errors():
    from hjb_jax.checks import ConfigError

    with pytest.raises(ConfigError, match="lane_direction"):
        S.street_scene(S.StreetCrossing(lane_direction=[1]))
    with pytest.raises(ConfigError, match="car_gap"):
        S.street_scene(S.StreetCrossing(car_gap=4.5))
    # issue 17's scene checks: a start inside traffic, a goal inside traffic or at the start, a negative size
    with pytest.raises(ConfigError, match=r"scenario.start \(0, 3.5\) lies in lane 0's band"):
        S.street_scene(S.StreetCrossing(start=[0.0, 3.5]))
    with pytest.raises(ConfigError, match="goal square .* overlaps lane 1's band"):
        S.street_scene(S.StreetCrossing(goal=[0.0, 8.5]))
    with pytest.raises(ConfigError, match="lies in the goal square"):
        S.street_scene(S.StreetCrossing(goal=[0.0, 0.5]))
    with pytest.raises(ConfigError, match=r"car_size\[1\] must be > 0"):
        S.street_scene(S.StreetCrossing(car_size=[4.0, -2.0]))


def test_cli_one_line_errors(tmp_path):
    cmd = [sys.executable, "-m", "hjb_jax.cli.compose", f"out_dir={tmp_path}"]
    for extra, msg in ((["controller=learned"], "needs goal=DIR"),
                       (["controller=oracle", "bogus=1"], "bogus"),
                       (["controller=oracle", "scenario.car_gap=3"], "car_gap"),
                       (["goal=/nonexistent", "obstacle=/nonexistent"], "not a primitive")):
        r = subprocess.run(cmd + extra, capture_output=True, text=True, timeout=120, check=False)
        err = [ln for ln in r.stderr.splitlines() if ln.strip() and "INFO" not in ln]
        assert r.returncode == 2, r.stderr
        assert len(err) == 1 and err[0].startswith("error:") and msg in err[0], r.stderr


def test_cli_run_writes_metrics_and_figures(tmp_path):
    from hjb_jax.config.compose import ComposeConfig
    from hjb_jax.runs.compose import run_compose as run

    cfg = ComposeConfig(controller="oracle", episodes=2, out_dir=str(tmp_path), gif_stride=20,
                        timing_calls=20)
    cfg.scenario.horizon = 60
    m = run(cfg)
    saved = json.loads((tmp_path / "metrics.json").read_text())
    for k in ("episodes", "success_rate", "collision_rate", "timeout_rate", "min_clearance",
              "mean_steps_to_goal", "cbf_violation_rate", "infeasible_rate", "solve_us_median"):
        assert k in saved
    assert saved["episodes"] == 2 and m["solve_us_median"] > 0
    names = {p.name for p in tmp_path.iterdir()}
    assert {"snapshot_000.png", "snapshot_050.png", "snapshot_060.png", "episode.gif"} <= names


def test_exact_controller_runs_the_composer_on_exact_primitives(tmp_path):
    """controller=exact needs no primitive directories, reaches the goal on the paper's street, and
    its car primitive is Eq. (9) at the scene's speed (a wrong speed would be a different V)."""
    from hjb_jax.checks import ConfigError
    from hjb_jax.config.compose import ComposeConfig, validate_compose
    from hjb_jax.reference.exact import exact_moving
    from hjb_jax.runs.compose import _exact_primitives
    from hjb_jax.runs.compose import run_compose as run

    cfg = ComposeConfig(controller="exact", episodes=4, out_dir=str(tmp_path), figures=False, gif=False,
                        timing_calls=20)
    cfg.scenario.car_speed = 0.6
    _, car = _exact_primitives(cfg)
    x = jnp.asarray([[0.0, -2.5], [-3.5, 0.5], [3.0, 2.0]], jnp.float32)
    V_ref, _ = exact_moving(Rectangle(4.0, 2.0), jnp.asarray([0.6, 0.0]), 0.5, x)
    np.testing.assert_allclose(np.asarray(car.value(x)), np.asarray(V_ref), rtol=1e-5)
    m = run(cfg)
    assert m["controller"] == "exact" and m["collision_rate"] == 0.0 and m["success_rate"] >= 0.75
    with pytest.raises(ConfigError, match="exact_q"):
        validate_compose(ComposeConfig(controller="exact", exact_q=0.0))


@pytest.mark.parametrize("r", [0.2, 0.5])
def test_clearance_level_is_the_exact_value_on_the_offset_curve(r):
    """A clearance in metres becomes each primitive's own level (issue 17, item 6). Static
    elements at discount 0 have ``V = sqrt(2 q) d`` (Eq. (8), independent of the sampling), so
    the level is ``sqrt(2 q) r``. For the car at 0.8 (Eq. (9)) the level is the largest V at
    distance r (behind the car): brute force on a 0.01 m lattice sandwiches it between the largest
    V just inside and just outside the curve, and no state nearer than r to the car is safe
    (V < level on the lattice)."""
    from hjb_jax.element.geometry import Polygon
    from hjb_jax.element.shapes import sdf_of

    q = 0.5
    for shape in (Rectangle(4.0, 2.0), Circle(1.0), Polygon([[0, 0], [2, 0], [2, 2], [1, 1], [0, 2]])):
        level = Cm.clearance_level(exact_primitive(shape, (0.0, 0.0), q, 0.0), r)
        assert abs(level - math.sqrt(2 * q) * r) <= 2e-3 * r, (type(shape).__name__, level)
    car = exact_primitive(Rectangle(4.0, 2.0), (0.8, 0.0), q, 0.0)
    level = Cm.clearance_level(car, r)
    g = np.stack(np.meshgrid(np.arange(-3.0, 3.0, 0.01), np.arange(-2.0, 2.0, 0.01)), -1).reshape(-1, 2)
    d = np.asarray(sdf_of(car.shape, jnp.asarray(g, jnp.float32)))
    V = np.asarray(car.value(jnp.asarray(g, jnp.float32)))
    below, above = (d >= r - 0.005) & (d <= r), (d >= r) & (d <= r + 0.005)  # bands around the curve
    assert V[below].max() <= level * (1 + 1e-3) and level <= V[above].max() * (1 + 1e-3), \
        (V[below].max(), level, V[above].max())
    assert level > 1.5 * math.sqrt(2 * q) * r  # behind the moving car V is larger than static
    inner = (d > 0) & (d < r - 0.005)
    assert np.all(V[inner] < level), V[inner].max()


def test_clearance_keeps_the_distance_in_closed_loop_and_is_validated(tmp_path):
    """hjb-compose clearance=0.3 (controller=exact, 16 seeds of the paper's street): every step
    keeps the agent's centre at least 0.3 m from every car (min_clearance, the gap between the
    agent's disc and a car, >= 0.3 - agent_radius), and metrics.json records the level the car
    primitive got. Bad input: a clearance within the agent's radius, one for the oracle, one
    beyond the primitive's trusted disc, and a double-integrator primitive, each refused by name."""
    from hjb_jax.checks import ConfigError
    from hjb_jax.config.compose import ComposeConfig, validate_compose
    from hjb_jax.element.robots import DoubleIntegrator
    from hjb_jax.runs.compose import run_compose as run

    cfg = ComposeConfig(controller="exact", episodes=16, out_dir=str(tmp_path), figures=False, gif=False,
                        timing_calls=20, clearance=0.3)
    m = run(cfg)
    assert m["collision_rate"] == 0.0 and m["min_clearance"] >= 0.3 - cfg.scenario.agent_radius - 1e-3, m
    assert m["clearance"] == 0.3 and len(m["V_min_per_primitive"]) == 1 and m["V_min_per_primitive"][0] > 0.3
    with pytest.raises(ConfigError, match="clearance .* must exceed scenario.agent_radius"):
        validate_compose(ComposeConfig(controller="exact", clearance=0.05))
    with pytest.raises(ConfigError, match="oracle_margin"):
        validate_compose(ComposeConfig(controller="oracle", clearance=0.3))
    car = exact_primitive(Rectangle(4.0, 2.0), (0.8, 0.0), 0.5, 0.0)
    with pytest.raises(ValueError, match="outside its trusted disc"):
        Cm.clearance_level(car, 3.0)
    di = eqx.tree_at(lambda p: p.robot, car, DoubleIntegrator(), is_leaf=lambda x: x is None)
    with pytest.raises(ValueError, match="give V_min instead"):
        Cm.clearance_level(di, 0.3)


def _shipped_compose_config(overrides: list[str]):
    """``ComposeConfig`` composed from the shipped yamls exactly as ``hjb-compose OVERRIDES`` builds it."""
    from hjb_jax.cli.compose import compose_config

    return compose_config(overrides)[0]


def test_dense_traffic_scene_sets_its_own_composer_settings():
    """``scenario=dense_traffic`` (2 m gaps) sets its own composer settings, ``clearance=0.2`` (0.1 m
    from the agent's disc) and ``deadlock=tangent``, while the paper's street keeps ``V_min=0.6``,
    no clearance and no rule; the command line still wins."""
    street = _shipped_compose_config([])
    assert street.clearance is None and street.V_min == 0.6 and street.deadlock == "none"
    cfg = _shipped_compose_config(["scenario=dense_traffic"])
    assert cfg.clearance == 0.2 and cfg.deadlock == "tangent"
    assert cfg.scenario.car_gap == 6.0 and cfg.scenario.cars_per_lane == 6
    assert _shipped_compose_config(["scenario=dense_traffic", "clearance=null", "V_min=0.6"]).clearance is None


@pytest.mark.slow
def test_dense_traffic_crosses_with_exact_primitives_at_its_clearance(tmp_path):
    """The shipped dense traffic with exact primitives (Eq. (9)), 32 seeds: 0 collisions, the disc
    never nearer than 0.1 m to a car, and at least 30 reach the goal (measured 0.998 over 500
    seeds; at ``V_min=0.6`` the agent waited for wider gaps and 0.898 did). About 80 s."""
    from hjb_jax.runs.compose import run_compose as run

    cfg = _shipped_compose_config(["scenario=dense_traffic", "controller=exact", "episodes=32", "figures=false",
                                   "gif=false", "timing_calls=20", f"out_dir={tmp_path}"])
    m = run(cfg)
    assert m["collision_rate"] == 0.0 and m["min_clearance"] >= 0.1 - 1e-3, m
    assert m["success_rate"] >= 30 / 32, m


def test_symmetric_head_on_deadlock_is_resolved_by_the_tangent_rule():
    """A static disc exactly between the start and the goal (exact primitives, Eq. (8)): the goal
    term points through the disc's centre, so the CLF-CBF QP has an equilibrium on the safe set's
    boundary and the agent stops there (MATH.md section 11). ``deadlock=tangent`` detects it
    (a binding row of a static element, no progress) and turns the goal term along the row's
    boundary (counter-clockwise on the exact tie): the agent goes round and reaches the goal,
    never closer to the disc than the safe set allows. Without the rule it stops at (0, 3.7),
    6.3 m from the goal."""
    from hjb_jax.compose.spec import ElementSpec

    goal = exact_primitive(Rectangle(2.0, 2.0), (0.0, 0.0), 0.5, 0.0, kind="goal")
    disc = exact_primitive(Circle(1.0), (0.0, 0.0), 0.5, 0.0, kind="obstacle")
    specs = [ElementSpec(goal, position=(0.0, 10.0), role="goal"),
             ElementSpec(disc, position=(0.0, 5.0), role="obstacle", name="disc")]
    dt, steps = 0.1, 300

    def run(rule):
        comp = Cm.make_composer(specs, V_min=0.3, deadlock=rule)
        pos = jnp.asarray([[0.0, 5.0]], jnp.float32)

        def body(x, _):
            u, info = Cm.compose_step(comp, x, pos)
            return x + dt * u, (x, info.deadlock)

        x, (xs, fired) = jax.lax.scan(body, jnp.zeros(2, jnp.float32), None, length=steps)
        return np.asarray(x), np.asarray(xs), np.asarray(fired)

    x0, xs0, fired0 = run("none")
    assert not fired0.any()
    assert np.linalg.norm(x0 - [0.0, 10.0]) > 4.0 and abs(float(x0[0])) < 1e-3, x0  # stuck on the axis
    x1, xs1, fired1 = run("tangent")
    assert fired1.any()
    assert np.max(np.abs(x1 - [0.0, 10.0])) <= 1.0, x1  # inside the 2x2 goal square
    gap = np.linalg.norm(xs1 - [0.0, 5.0], axis=1) - 1.0
    assert gap.min() >= 0.3 - 0.02, gap.min()  # V = sqrt(2q) d >= V_min = 0.3 held (d >= 0.3)
    with pytest.raises(ValueError, match="deadlock must be none or tangent"):
        Cm.make_composer(specs, deadlock="wiggle")
    # a scene without obstacles has no row to bind: the rule is a no-op (it once failed on an empty argmin)
    lone = Cm.make_composer(specs[:1], deadlock="tangent")
    u, info = Cm.compose_step(lone, jnp.zeros(2, jnp.float32), jnp.zeros((0, 2), jnp.float32))
    np.testing.assert_allclose(np.asarray(u), np.asarray(info.u_goal), atol=1e-6)
    assert not bool(info.deadlock) and float(u[1]) > 0.9
