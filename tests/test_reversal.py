"""The reversal symmetry of a robot that drives either way (hjb_jax.models.reversal): folded
transitions are transitions of the same robot, V = min(W, W o S) and its u*, the primitive file,
the config's checks, and a small unicycle run."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.checks import ConfigError
from hjb_jax.element import env as envlib
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.robots import DoubleIntegrator, RelativeDynamics, SingleIntegrator, Unicycle
from hjb_jax.models.bspline import BSplineModel
from hjb_jax.models.reversal import ReversalModel, fold_transitions, reverse_input, reverse_state

PI = np.pi


def test_only_the_unicycle_declares_a_reversal():
    assert Unicycle(0.1).reversal == (2, 0)
    assert SingleIntegrator().reversal is None and DoubleIntegrator().reversal is None


def test_reverse_state_turns_the_heading_by_pi_and_wraps():
    x = jnp.asarray([[1.0, 2.0, 0.0], [1.0, 2.0, 3.0], [-1.0, 0.5, -3.0], [0.0, 0.0, -PI]])
    y = np.asarray(reverse_state(x, 2))
    assert np.allclose(y[:, :2], np.asarray(x[:, :2]))
    assert np.all(y[:, 2] >= -PI) and np.all(y[:, 2] < PI)
    # turned by pi modulo 2 pi, and twice is the identity (modulo 2 pi)
    assert np.allclose(np.cos(y[:, 2]), -np.cos(np.asarray(x[:, 2])), atol=1e-6)
    assert np.allclose(np.sin(y[:, 2]), -np.sin(np.asarray(x[:, 2])), atol=1e-6)
    z = np.asarray(reverse_state(jnp.asarray(y), 2))
    assert np.allclose(np.exp(1j * z[:, 2]), np.exp(1j * np.asarray(x[:, 2])), atol=1e-6)
    assert np.allclose(np.asarray(reverse_input(jnp.asarray([[0.7, -0.2]]), 0)), [[-0.7, -0.2]])


@pytest.mark.parametrize("velocity", [(0.0, 0.0), (0.8, 0.0)])
def test_folded_transitions_are_transitions_of_the_same_robot(velocity):
    """The claim the fold rests on, checked by the simulator: from ``S x`` at ``S_u u`` the robot
    reaches ``S x_next`` (RK4 of the robot's own f and g, not the fold's algebra)."""
    rob = Unicycle(0.1)
    p = envlib.EnvParams(geometry.Rectangle(4.0, 2.0), RelativeDynamics(rob, velocity), Cost(0.5, rob.R),
                         u_bound=2.0, near_fraction=0.3)
    tr = envlib.flatten(jax.jit(lambda k: envlib.rollout_explore(p, k, 32, 40))(jax.random.PRNGKey(3)))
    keep = ~np.asarray(tr.terminated | tr.truncated)
    ft = fold_transitions(tr, 2, 0)
    u, fu = np.asarray(tr.u), np.asarray(ft.u)
    back = u[:, 0] < 0
    assert 0.3 < back.mean() < 0.7  # exploration reverses about half the time
    assert np.all(fu[:, 0] >= 0)  # every folded row drives forward
    assert np.allclose(fu[back], u[back] * [-1.0, 1.0]) and np.array_equal(fu[~back], u[~back])
    assert np.array_equal(np.asarray(ft.xdot), np.asarray(tr.xdot))
    assert np.array_equal(np.asarray(ft.cost), np.asarray(tr.cost))
    dyn = RelativeDynamics(rob, velocity)
    step = jax.vmap(lambda x, uu: dyn.integrate(x, uu, p.dt))
    nxt = np.asarray(step(ft.x, ft.u))
    d = np.asarray(rob.displacement(jnp.asarray(nxt), ft.x_next))
    assert np.abs(d[keep]).max() < 1e-4
    # the unfolded rows with v < 0 do not satisfy the folded equation (the check can fail)
    wrong = np.asarray(step(tr.x, ft.u))
    assert np.abs(np.asarray(rob.displacement(jnp.asarray(wrong), tr.x_next))[keep & back]).max() > 1e-2


def _random_bspline(key):
    m = BSplineModel.on_axes([(-5.0, 5.0), (-5.0, 5.0), (-PI, PI)], [1.0, 1.0, 2 * PI / 8], [False, False, True],
                             m=2, degree=2)
    k1, k2 = jax.random.split(key)
    return m.with_heads(jax.random.normal(k1, m.critic_weights().shape),
                        jax.random.normal(k2, m.actor_weights().shape))


def test_reversal_model_is_the_smaller_branch_and_symmetric():
    W = _random_bspline(jax.random.PRNGKey(0))
    M = ReversalModel(W, 2, 0)
    x = jax.random.uniform(jax.random.PRNGKey(1), (400, 3), minval=jnp.asarray([-4, -4, -PI]),
                           maxval=jnp.asarray([4, 4, PI]))
    xr = reverse_state(x, 2)
    V, u = M.value_policy(x)
    Vf, Vb = np.asarray(W.value(x)), np.asarray(W.value(xr))
    assert np.allclose(np.asarray(V), np.minimum(Vf, Vb), atol=1e-6)
    assert np.allclose(np.asarray(M.value(x)), np.asarray(V), atol=1e-6)
    # V(S x) = V(x), and u*(S x) = S_u u*(x) where the branches do not tie
    V2, u2 = M.value_policy(xr)
    assert np.allclose(np.asarray(V2), np.asarray(V), atol=1e-5)
    apart = np.abs(Vf - Vb) > 1e-3
    assert apart.mean() > 0.95
    assert np.allclose(np.asarray(u2)[apart], (np.asarray(u) * [-1.0, 1.0])[apart], atol=1e-5)
    back = Vb < Vf
    assert 0.2 < back.mean() < 0.8
    assert np.allclose(np.asarray(u)[~back], np.asarray(W.policy(x))[~back], atol=1e-6)
    # grad V: the smaller branch's, equal to jax.grad of value1 and to central differences
    g = np.asarray(M.grad_value(x))
    assert np.allclose(g, np.asarray(jax.vmap(jax.grad(M.value1))(x)), atol=1e-4)
    h = 1e-3
    for k in range(3):
        e = jnp.zeros(3).at[k].set(h)
        fd = (np.asarray(M.value(x + e), np.float64) - np.asarray(M.value(x - e), np.float64)) / (2 * h)
        ok = apart & (np.abs(Vf - Vb) > 0.05)  # away from the ridge, where V is smooth
        assert np.allclose(fd[ok], g[ok, k], atol=2e-2)
    P = M.prepared()
    assert np.allclose(np.asarray(P.value_policy(x)[0]), np.asarray(V), atol=1e-5)


def test_reversal_primitive_round_trips(tmp_path):
    from hjb_jax import load_primitive
    from hjb_jax.primitive.core import Primitive, save_primitive

    rob = Unicycle(0.1)
    M = ReversalModel(_random_bspline(jax.random.PRNGKey(2)), 2, 0)
    prim = Primitive(model=M, shape=geometry.Rectangle(4.0, 2.0), velocity=jnp.zeros(2), cost=Cost(0.5, rob.R),
                     discount=jnp.float32(0.1), domain_radius=jnp.float32(5.0), u_max=jnp.float32(1.0),
                     kind="obstacle", robot=rob)
    save_primitive(tmp_path, prim)
    back = load_primitive(tmp_path)
    assert isinstance(back.model, ReversalModel) and (back.model.angle, back.model.speed) == (2, 0)
    x = jnp.asarray([[2.0, 0.5, 0.3], [-3.0, 1.0, 3.1], [0.0, -2.5, -3.1]])
    assert np.allclose(np.asarray(back.value(x)), np.asarray(prim.value(x)), atol=1e-6)
    assert np.allclose(np.asarray(back.policy(x)), np.asarray(prim.policy(x)), atol=1e-6)
    from hjb_jax.primitive.library import scan

    entries, _ = scan(tmp_path)
    assert [e["model"] for e in entries] == ["bspline+reversal"]  # hjb-library list names both


@pytest.mark.parametrize("over, msg", [
    (["model.reversal=true"], "model.reversal=true needs a robot that drives either way"),
    (["robot=double_integrator", "model.reversal=true"], "robot=double_integrator does not"),
    (["robot=unicycle", "model.reversal=true", "trainer.keep_memory=true"], "model.reversal=true needs a run"),
])
def test_reversal_config_is_refused_where_it_cannot_hold(over, msg):
    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config

    cfg, _ = train_config(["reference=none", *over])
    with pytest.raises(ConfigError, match=msg):
        C.validate(cfg)


@pytest.mark.parametrize("velocity, discount", [((0.0, 0.0), 0.1), ((0.8, 0.0), 0.0)])
def test_grid_value_is_the_smaller_of_the_forward_branch_and_its_reversal(velocity, discount):
    """What the reversal model assumes, checked by the grid solver (an independent method): the
    unicycle's V with reversing allowed equals ``min(W(x), W(S x))``, where ``W`` is the grid value
    with forward inputs only (``v >= 0``). 4x2 rectangle, coarse grid (33 x 33 x 24). Measured:
    relative RMSE 0.003 (static, discount 0.1) and 0.003 (car at 0.8, no discount) over 2,000
    random states, where ``W`` alone is 0.20 and 0.25 off."""
    from hjb_jax.reference.grid_nd import default_axes, grid_solve_nd, polar_controls

    rob, shape = Unicycle(0.1), geometry.Rectangle(4.0, 2.0)
    axes = default_axes(rob, extent=4.5, n=33, n_theta=24)
    vel = np.asarray(velocity, np.float32)
    full = polar_controls(rob, 2.0 * float(np.sqrt(vel @ vel + 1.0)))
    fwd = full[np.asarray(full[:, 0]) >= -1e-6]  # the forward half, with turning in place
    assert 0 < fwd.shape[0] < full.shape[0]
    V = grid_solve_nd(rob, shape, jnp.asarray(vel), 0.5, discount, axes=axes, controls=full)
    W = grid_solve_nd(rob, shape, jnp.asarray(vel), 0.5, discount, axes=axes, controls=fwd)
    assert bool(V.converged) and bool(W.converged)
    rng = np.random.default_rng(0)
    x = jnp.asarray(np.c_[rng.uniform(-3.5, 3.5, (2000, 2)), rng.uniform(-PI, PI, 2000)], jnp.float32)
    keep = np.asarray(shape.distance(x[:, :2])) > 0.2
    v, w, wr = (np.asarray(f)[keep] for f in (V.value(x), W.value(x), W.value(reverse_state(x, 2))))
    scale = np.sqrt(np.mean(v**2))
    assert np.sqrt(np.mean((np.minimum(w, wr) - v) ** 2)) / scale <= 0.01
    assert np.sqrt(np.mean((w - v) ** 2)) / scale >= 0.1  # the forward branch alone is not V
    assert np.min(np.minimum(w, wr) - v) >= -0.01 * scale  # forward-only paths never beat V


def test_composer_keeps_both_branch_rows_of_a_reversal_primitive():
    """Near the ridge of ``V = min(W, W o S)`` the composer keeps an Eq. (11) row for each branch, so
    the input it returns satisfies both (one row alone lets the agent slide across the ridge into
    the other branch). The report stays one row per obstacle: the smaller branch's."""
    from hjb_jax.compose import composer as Cm
    from hjb_jax.primitive.grid import GridModel, grid_primitive
    from hjb_jax.reference.grid_nd import default_axes, polar_controls

    rob = Unicycle(0.1)
    axes = default_axes(rob, extent=5.0, n=27, n_theta=16)
    full = polar_controls(rob, 2.0)
    goal = grid_primitive(rob, geometry.Rectangle(2.0, 2.0), q=0.5, discount=0.1, axes=axes, kind="goal")
    obs = grid_primitive(rob, geometry.Circle(1.0), q=0.5, discount=0.1, axes=axes, kind="obstacle",
                         controls=full[np.asarray(full[:, 0]) >= -1e-6])
    obs = eqx.tree_at(lambda p: p.model, obs, ReversalModel(obs.model, 2, 0))
    assert isinstance(obs.model.forward, GridModel)
    from hjb_jax.qcqp import exact as qcqp

    step = jax.jit(Cm.compose_step)
    pos = jnp.asarray([[3.0, 0.0]])
    w = np.sqrt([1.0, 0.1])  # R^(1/2): the composer solves in w = R^(1/2) u
    # below the disc, side-on to it, the goal beyond it: forward and reverse nearly tie. V_min just below
    # V makes both rows tight; measured, the smaller branch's row alone leaves the other violated by
    # 0.18 to 0.30 at these states
    for dx, th in [(-0.6, -0.2), (0.6, 0.2), (0.6, -2.9)]:
        s = jnp.asarray([3.0 + dx, -1.9, th], jnp.float32)
        x = rob.relative_state(s, pos[0], 0.0, jnp.zeros(2))[None]
        V, ua, Vo, uo = (np.asarray(a) for a in obs.model.branches(x))
        assert 0 <= Vo[0] - V[0] < 0.3  # near the ridge
        v_min = float(V[0]) - 0.05
        comp = Cm.make_composer([Cm.ElementSpec(goal, position=(3.0, 5.0), role="goal"),
                                 Cm.ElementSpec(obs, position=(3.0, 0.0))], V_min=v_min, domain_margin=0.3)
        u, info = step(comp, s, pos)
        assert info.V.shape == (1,) and info.G.shape == (1, 2) and bool(info.feasible)
        np.testing.assert_allclose(np.asarray(info.V), V, rtol=1e-6)
        # the QP reads J + 1 rows: the obstacle's smaller branch, then its other branch (Eq. (11) of each)
        V_all, _, act, G, rhs, *_ = Cm._group_rows(comp, s, pos)
        assert V_all.shape == (2,) and bool(act[0]) and bool(act[1])
        np.testing.assert_allclose(np.asarray(V_all), [V[0], Vo[0]], rtol=1e-6)
        for k, (v, uk) in enumerate(((V, ua), (Vo, uo))):
            a, b, _ = Cm.cbf_row(jnp.asarray(v), jnp.asarray(uk), obs, jnp.ones(1), 1.0, v_min)
            np.testing.assert_allclose(np.asarray(G[k]), np.asarray(a)[0], rtol=1e-5, atol=1e-6)
            np.testing.assert_allclose(float(rhs[k]), float(np.asarray(b)[0]), rtol=1e-5, atol=1e-6)
        G, rhs, uu = np.asarray(G, float), np.asarray(rhs, float), np.asarray(u, float)
        assert np.all(G @ uu <= rhs + 1e-5)  # both rows hold
        alone = qcqp.solve(jnp.asarray(np.asarray(info.u_goal) * w), jnp.asarray(G[:1] / w), jnp.asarray(rhs[:1]), 1.0)
        u1 = np.asarray(alone.u, float) / w
        assert G[1] @ u1 - rhs[1] > 0.1  # the smaller branch's row alone breaks the other one
        assert abs(G[1] @ uu - rhs[1]) < 1e-4  # which binds in the composer's answer


def test_tiny_unicycle_run_with_the_reversal(tmp_path):
    """hjb-train robot=unicycle model.reversal=true end to end, CI-sized (25k transitions, the coarse
    grid of test_robot_learning's tiny run, whose plain model measured 0.217 / 0.597 there: worse
    than the heading-blind 0.088). Measured with the reversal: V rel. RMSE 0.083, cosine 0.850;
    the bars are 0.12 and 0.78. The primitive reloads as the same min of two branches."""
    from hjb_jax import load_primitive
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["robot=unicycle", "progress=false", "figures=false", "trainer.n_envs=500",
                           "model.knot_spacing=0.7", "model.heading_spacing=0.8", "trainer.posterior.enabled=false",
                           "trainer.row_residual.enabled=false", "model.reversal=true"])
    m = run(cfg, tmp_path, resolved=d)
    assert m["reference"] == "grid_nd" and m["qp_converged"] == 1.0
    assert m["value_rel_rmse"] <= 0.12 and m["policy_cosine"] >= 0.78, m  # the plain model: 0.217 / 0.597
    prim = load_primitive(tmp_path)
    assert isinstance(prim.model, ReversalModel) and prim.model.d == 3
    x = jnp.asarray([[2.0, 0.5, 0.3], [-3.0, 1.0, 3.1], [0.0, -2.5, -3.1]])
    np.testing.assert_allclose(np.asarray(prim.value(x)), np.asarray(prim.value(reverse_state(x, 2))), atol=1e-5)
