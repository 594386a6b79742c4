"""The stored residual of the Eq. (11) row (``hjb_jax.learn.row_residual``) and the composer's
``row_residual=true``.

The reference is the point mass's known dynamics (``xdot = u - v``, ``g = I``): the true ``Vdot(u) =
grad V . (u - v)`` against the composer's own row (``composer.cbf_row``), for pairs whose residual
is known in closed form. The learner's side reads transitions only."""

from __future__ import annotations

import json

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.compose import ElementSpec
from hjb_jax.compose.composer import cbf_row, compose_step, make_composer
from hjb_jax.element import env as envlib
from hjb_jax.element.cost import Cost
from hjb_jax.element.dynamics import ElementDynamics
from hjb_jax.element.shapes import Circle
from hjb_jax.learn.row_residual import fit_on_basis, fit_row_residual, transition_residual
from hjb_jax.models.base import ValueModel
from hjb_jax.models.bspline import BSplineModel
from hjb_jax.primitive.core import Primitive, load_primitive, save_primitive

Q, LAM, ALPHA = 0.5, 0.1, 1.2


class ScaledDistance(ValueModel):
    """``V = alpha (|x| - 1)`` outside the unit disc, with ``u* = -grad V + delta(x)``: greedy for
    ``delta = 0``. Its HJB residual (static point mass, ``R = I``) is, at the greedy input,
    ``r0 = q - alpha^2 / 2 - lambda V`` (negative everywhere for ``alpha > 1``), and in general
    ``r(x, u) = r0 + |delta|^2 / 2 + delta . (u - u*)`` (MATH.md section 5; derived in
    ``hjb_jax.learn.row_residual``)."""

    alpha: float
    tilt: float = 0.0

    def value1(self, x):
        return self.alpha * (jnp.linalg.norm(x) - 1.0)

    def delta1(self, x):
        return self.tilt * jnp.array([-x[1], x[0]]) / jnp.linalg.norm(x)  # turned along the level set

    def policy1(self, x):
        return -jax.grad(self.value1)(x) + self.delta1(x)


def _env(velocity=(0.0, 0.0)):
    return envlib.EnvParams(Circle(1.0), dynamics=ElementDynamics(velocity), cost=Cost(Q), dt=0.1,
                            domain_radius=5.0, u_bound=2.0, u_center=jnp.asarray(velocity, jnp.float32))


def _transitions(env, n_envs=400, n_steps=50, seed=0):
    return envlib.flatten(envlib.rollout_explore(env, jax.random.PRNGKey(seed), n_envs, n_steps))


def _prim(model, velocity=(0.0, 0.0), field=None):
    return Primitive(model=model, shape=Circle(1.0), velocity=jnp.asarray(velocity, jnp.float32), cost=Cost(Q),
                     discount=jnp.float32(LAM), domain_radius=jnp.float32(5.0), u_max=jnp.float32(1.0),
                     kind="obstacle", row_residual=field)


@pytest.mark.parametrize("tilt,velocity", [(0.0, (0.0, 0.0)), (0.3, (0.0, 0.0)), (0.3, (0.8, 0.0))])
def test_the_residual_is_the_rows_error_in_vdot(tilt, velocity):
    """On every transition, ``r(x, u)`` equals the true ``Vdot(u) = grad V . (u - v)`` less the
    composer's row prediction ``b - a . u`` (``cbf_row`` at ``c = 0``): for a greedy pair and for
    a turned policy, on a static and a moving element."""
    model = ScaledDistance(ALPHA, tilt)
    env = _env(velocity)
    tr = _transitions(env, 100, 20)
    r = np.asarray(transition_residual(model, tr, env.cost, LAM))
    V, us = model.value_policy(tr.x)
    a, b, _ = cbf_row(V, us, _prim(model, velocity), jnp.zeros_like(V), 1.0, 0.0)
    predicted = np.asarray(b - jnp.sum(a * tr.u, -1))
    true = np.asarray(jnp.sum(model.grad_value(tr.x) * (tr.u - jnp.asarray(velocity)), -1))
    ok = np.asarray(V) > 1e-3  # the row floors V at v_floor
    np.testing.assert_allclose(r[ok], (true - predicted)[ok], atol=2e-5)
    # and the closed form (the cross term vanishes for the greedy pair)
    d = np.asarray(jax.vmap(model.delta1)(tr.x))
    u_star = np.asarray(us)
    closed = (Q - ALPHA**2 / 2 - LAM * np.asarray(V) - np.asarray(model.grad_value(tr.x)) @ np.asarray(velocity)
              + 0.5 * np.sum(d * d, -1) + np.sum(d * (np.asarray(tr.u) - u_star), -1))
    np.testing.assert_allclose(r[ok], closed[ok], atol=2e-5)


def test_fit_row_residual_recovers_the_closed_form_from_transitions():
    """The greedy pair's residual ``r0(x) < 0`` read back from the fitted field at states away from
    the transitions, to 1% of its range; its figures are those of the data."""
    model = ScaledDistance(ALPHA)
    env = _env()
    tr = _transitions(env)
    field, stats = fit_row_residual(model, tr, env.cost, LAM, BSplineModel.on_disc(5.0, 0.3, m=1))
    x = np.asarray(envlib.uniform_ball(jax.random.PRNGKey(9), 4.0, (3000,)))
    x = x[np.linalg.norm(x, axis=1) > 1.3]
    r0 = Q - ALPHA**2 / 2 - LAM * ALPHA * (np.linalg.norm(x, axis=1) - 1.0)
    got = np.asarray(_prim(model, field=field).row_correction(jnp.asarray(x)))
    assert np.max(np.abs(got - r0)) < 0.01 * np.ptp(r0) + 2e-3
    assert stats["row_residual_below_0.05"] == 1.0 and stats["row_residual_transitions"] == 20_000
    assert stats["row_residual_median"] < -0.22
    # the exact pair (alpha = sqrt(2 q) = 1, lambda = 0): no correction to speak of
    exact = ScaledDistance(1.0)
    f0, s0 = fit_row_residual(exact, tr, env.cost, 0.0, BSplineModel.on_disc(5.0, 0.3, m=1))
    assert abs(s0["row_residual_median"]) < 1e-5
    assert np.max(np.abs(np.asarray(_prim(exact, field=f0).row_correction(jnp.asarray(x))))) < 1e-4


def test_fit_on_basis_equals_the_dense_solve_in_3d_with_a_periodic_axis():
    """The cell-by-cell normal equations against the dense ones on the same basis (a unicycle-like
    state with a periodic heading), and points left out by ``keep``; bad input is refused."""
    basis = BSplineModel.on_axes([(-3, 3), (-3, 3), (-np.pi, np.pi)], [0.6, 0.6, 0.8], (False, False, True), m=1)
    key = jax.random.PRNGKey(1)
    x = np.asarray(jax.random.uniform(key, (6000, 3), minval=jnp.array([-2.8, -2.8, -np.pi]),
                                      maxval=jnp.array([2.8, 2.8, np.pi])))
    y = np.sin(x[:, 0]) * np.cos(x[:, 2]) + 0.3 * x[:, 1]
    field = fit_on_basis(basis, x, y)
    F = np.asarray(field.critic_features(jnp.asarray(x)), np.float64)
    G = F.T @ F
    w = np.linalg.solve(G + 1e-3 * np.trace(G) / G.shape[0] * np.eye(G.shape[0]), F.T @ y)
    np.testing.assert_allclose(np.asarray(field.w_v), w, atol=1e-3 * np.abs(w).max())  # float32 Gram blocks
    with pytest.raises(ValueError, match=r"x must be \(N, 3\)"):
        fit_on_basis(basis, x[:, :2], y)
    with pytest.raises(ValueError, match="ridge must be > 0"):
        fit_on_basis(basis, x, y, ridge=0.0)


def test_a_stored_field_round_trips_and_old_primitives_load_without_one(tmp_path):
    model = ScaledDistance(ALPHA)
    field = fit_on_basis(BSplineModel.on_disc(5.0, 0.5, m=1), np.array([[2.0, 0.0], [0.0, 3.0], [-2.5, -1.0]]),
                         np.array([-0.2, -0.1, -0.3]))
    from hjb_jax.models.gp import GPModel

    gp = GPModel(np.asarray(envlib.uniform_ball(jax.random.PRNGKey(0), 4.0, (30,))), 1.0,
                 kinv=np.eye(30, dtype=np.float32))
    prim = eqx.tree_at(lambda p: p.model, _prim(model, field=field), gp)
    save_primitive(tmp_path / "p", prim)
    back = load_primitive(tmp_path / "p")
    x = jnp.asarray([[2.0, 0.0], [0.0, 3.0], [1.0, 1.5], [6.0, 0.0]])
    np.testing.assert_allclose(np.asarray(back.row_correction(x)), np.asarray(prim.row_correction(x)), atol=1e-6)
    assert float(back.row_correction(x)[-1]) == 0.0  # outside the training disc: no data, no correction
    assert np.all(np.asarray(back.row_correction(x)) <= 0.0)
    meta = json.loads((tmp_path / "p" / "primitive.json").read_text())
    meta.pop("row_residual")  # a primitive written before the field existed
    (tmp_path / "p" / "primitive.json").write_text(json.dumps(meta))
    old = load_primitive(tmp_path / "p")
    assert old.row_residual is None
    with pytest.raises(ValueError, match="no row residual"):
        old.row_correction(x)


def _scene(prim, goal, row_residual):
    specs = [ElementSpec(goal, role="goal", position=(0.0, 9.0)),
             ElementSpec(prim, position=(0.0, 3.0)), ElementSpec(prim, position=(1.5, 2.0), heading=0.7)]
    return make_composer(specs, V_min=0.3, row_residual=row_residual)


def test_composer_adds_the_correction_to_each_active_row_and_refuses_what_it_cannot_read():
    """``row_residual=true``: each active obstacle row's offset gains exactly ``min(field, 0)`` at
    the agent's relative state, the rows otherwise unchanged; false is today's composer."""
    from hjb_jax.compose.composer import relative_states
    from hjb_jax.primitive.exact import exact_primitive

    goal = exact_primitive(Circle(1.0), q=Q, discount=0.0, kind="goal")
    model = ScaledDistance(ALPHA)
    env = _env()
    field, _ = fit_row_residual(model, _transitions(env, 200, 20), env.cost, LAM,
                                BSplineModel.on_disc(5.0, 0.3, m=1))
    prim = _prim(model, field=field)
    on, off = _scene(prim, goal, True), _scene(prim, goal, False)
    assert off == make_composer([ElementSpec(goal, role="goal", position=(0.0, 9.0)),
                                 ElementSpec(prim, position=(0.0, 3.0)),
                                 ElementSpec(prim, position=(1.5, 2.0), heading=0.7)], V_min=0.3)
    agent, pos = jnp.asarray([0.2, 0.5]), jnp.asarray([[0.0, 3.0], [1.5, 2.0]])
    _, i_on = compose_step(on, agent, pos)
    _, i_off = compose_step(off, agent, pos)
    x = relative_states(on.robot, agent, pos, on.headings, jnp.zeros((2, 2)))
    corr = np.asarray(prim.row_correction(x))
    assert np.all(np.asarray(i_on.active)) and np.all(corr < -0.1)
    np.testing.assert_allclose(np.asarray(i_on.rhs), np.asarray(i_off.rhs) + corr, atol=1e-6)
    np.testing.assert_array_equal(np.asarray(i_on.G), np.asarray(i_off.G))
    bare = _prim(model)
    with pytest.raises(ValueError, match="stored row residual"):
        _scene(bare, goal, True)
    _scene(bare, goal, False)  # fine without the field when it is off


def test_a_disabled_field_is_not_fitted_and_the_configs_check_it(small_cfg):
    """(The default training run stores one: tests/test_bspline.py, the small B-spline run.)"""
    from hjb_jax import config as C
    from hjb_jax.config.compose import ComposeConfig, validate_compose
    from hjb_jax.runs.pipeline import _row_residual

    off = small_cfg(**{"trainer.row_residual.enabled": False})
    info: dict = {}
    assert _row_residual(off, C.build(off), ScaledDistance(ALPHA), None, info) == (None, None) and info == {}
    with pytest.raises(C.ConfigError, match=r"trainer.row_residual.spacing must be in \[0.05, 2\]"):
        C.validate(small_cfg(**{"trainer.row_residual.spacing": 0.0}))
    with pytest.raises(C.ConfigError, match="trainer.row_residual.ridge"):
        C.validate(small_cfg(**{"trainer.row_residual.ridge": -1.0}))
    with pytest.raises(C.ConfigError, match="row_residual=true reads the learned"):
        validate_compose(ComposeConfig(controller="exact", row_residual=True))


def test_a_speed_family_row_gains_its_members_corrections_at_the_elements_speed():
    """A crowd's person is a speed family: each row's offset gains the members' corrections with the
    value's hat weights at that element's speed (0.6 between members at 0.4 and 0.9: 0.6 / 0.4)."""
    from hjb_jax.compose.composer import relative_states
    from hjb_jax.compose.family import speed_family
    from hjb_jax.primitive.exact import exact_primitive

    goal = exact_primitive(Circle(1.0), q=Q, discount=0.0, kind="goal")
    members = []
    for s, a in ((0.4, ALPHA), (0.9, 1.4)):
        model = ScaledDistance(a)
        env = _env((s, 0.0))
        field, _ = fit_row_residual(model, _transitions(env, 200, 20), env.cost, LAM,
                                    BSplineModel.on_disc(5.0, 0.3, m=1))
        members.append(_prim(model, (s, 0.0), field))
    fam = speed_family(members, "person")
    specs = [ElementSpec(goal, role="goal", position=(0.0, 9.0)),
             ElementSpec(fam, position=(0.0, 3.0), velocity=(0.6, 0.0)),
             ElementSpec(fam, position=(1.5, 2.0), velocity=(0.9, 0.0))]
    on, off = (make_composer(specs, V_min=0.3, row_residual=f) for f in (True, False))
    agent, pos = jnp.asarray([0.2, 0.5]), jnp.asarray([[0.0, 3.0], [1.5, 2.0]])
    (_, i_on), (_, i_off) = compose_step(on, agent, pos), compose_step(off, agent, pos)
    x = relative_states(on.robot, agent, pos, on.headings, jnp.zeros((2, 2)))
    c0, c1 = (np.asarray(m.row_correction(x)) for m in members)
    want = np.array([0.6 * c0[0] + 0.4 * c1[0], c1[1]])
    assert np.all(np.asarray(i_on.active)) and np.all(want <= 0.0) and want.min() < -0.1
    np.testing.assert_allclose(np.asarray(i_on.rhs), np.asarray(i_off.rhs) + want, atol=1e-5)
    with pytest.raises(ValueError, match="speed family member 1: row_residual=true needs"):
        make_composer([specs[0], ElementSpec(speed_family([members[0], _prim(ScaledDistance(1.4), (0.9, 0.0))]),
                                                          position=(0.0, 3.0), velocity=(0.6, 0.0))],
                      row_residual=True)


@pytest.mark.slow
def test_dense_crossing_with_default_primitives_has_no_collision_with_row_residual(tmp_path):
    """End to end, the default budget (``make demo``'s goal and car, seed 0): in the dense crossing
    of docs/composition.md (3 lanes, 2.5 m gaps, ``V_min = 0.3``, ``deadlock=tangent``, 200
    episodes, seed set 1) the learned composer collides without the correction (measured 1.5%) and
    not with it (measured 0, success 0.94 against 0.965 for the exact primitives)."""
    from hjb_jax.cli.compose import compose_config
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.compose import run_compose
    from hjb_jax.runs.pipeline import run

    for name in ("goal", "car"):
        cfg, d = train_config([f"element={name}", "discount=0", "seed=0", "progress=false", "figures=false"])
        run(cfg, tmp_path / name, resolved=d)
    dense = ["scenario.lane_y=[3,7,11]", "scenario.lane_direction=[1,-1,1]", "scenario.cars_per_lane=5",
             "scenario.car_gap=6.5", "scenario.goal=[0,14]", "V_min=0.3", "deadlock=tangent", "figures=false",
             "gif=false", "episodes=200", "seed=1", f"goal={tmp_path / 'goal'}", f"obstacle={tmp_path / 'car'}"]
    out = {}
    for on in (False, True):
        cfg, d = compose_config(dense + [f"row_residual={str(on).lower()}", f"out_dir={tmp_path / str(on)}"])
        out[on] = run_compose(cfg, resolved=d)
    assert out[False]["collision_rate"] > 0.0, out[False]
    assert out[True]["collision_rate"] == 0.0 and out[True]["success_rate"] >= 0.9, out[True]
