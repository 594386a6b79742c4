"""Robots in the element task and the learner (issue 15): the d-dimensional env, the periodic and
quadratic B-spline basis, the linear actor fit, the robot config, and small training runs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax.checks import ConfigError
from hjb_jax.element import env as envlib
from hjb_jax.element import geometry
from hjb_jax.element.cost import Cost
from hjb_jax.element.env import Transition
from hjb_jax.element.robots import DoubleIntegrator, RelativeDynamics, Unicycle
from hjb_jax.learn.rules import Task
from hjb_jax.learn.subsolution import actor_linear
from hjb_jax.models.bspline import BSplineModel

PI = np.pi


def _env(robot, velocity=(0.0, 0.0), u_bound=2.0, **kw):
    return envlib.EnvParams(geometry.Rectangle(4.0, 2.0), RelativeDynamics(robot, velocity), Cost(0.5, robot.R),
                            u_bound=u_bound, near_fraction=0.3, **kw)


# --------------------------------------------------------------------------- the env in d dimensions


def test_unicycle_env_transitions_are_in_its_state_space():
    rob = Unicycle(0.1)
    p = _env(rob, (0.8, 0.0))
    tr = envlib.flatten(jax.jit(lambda k: envlib.rollout_explore(p, k, 64, 60))(jax.random.PRNGKey(0)))
    x, xn, u = np.asarray(tr.x), np.asarray(tr.x_next), np.asarray(tr.u)
    assert x.shape[1] == 3 and u.shape[1] == 2
    assert np.all(x[:, 2] >= -PI) and np.all(x[:, 2] < PI)  # headings wrapped
    # inputs in the R-ball (u - c)^T R (u - c) <= u_bound^2, not the Euclidean disc
    quad = u[:, 0] ** 2 + 0.1 * u[:, 1] ** 2
    assert np.max(quad) <= 4.0 * (1 + 1e-5) and np.max(np.abs(u[:, 1])) > 2.5
    # xdot: the wrapped displacement over the step (a heading crossing -pi/pi gives a small xdot)
    live = ~np.asarray(tr.terminated)
    step = np.asarray(tr.xdot)[live] * 0.1
    assert np.max(np.abs(step[:, 2])) <= 0.1 * np.max(np.abs(u[:, 1])) + 1e-4
    # contact in position only: terminal states lie on the rectangle's boundary, any heading
    term = np.asarray(tr.terminated)
    assert term.sum() > 0
    d = np.asarray(p.shape.sdf(jnp.asarray(xn[term, :2])))
    assert np.all(np.abs(d) < 1e-3)
    assert np.ptp(xn[term, 2]) > 1.0


def test_double_integrator_env_truncates_when_the_relative_speed_leaves_its_ball():
    rob = DoubleIntegrator()
    p = _env(rob, speed_max=1.0)
    s0 = envlib.EnvState(x=jnp.asarray([3.0, 3.0, 0.95, 0.0]), t=jnp.int32(0), key=jax.random.PRNGKey(0))
    _, tr = envlib.step(p, s0, jnp.asarray([1.0, 0.0]))  # accelerates past |w| = 1
    assert bool(tr.truncated) and not bool(tr.terminated)
    starts = jax.vmap(envlib.reset, (None, 0))(p, jax.random.split(jax.random.PRNGKey(1), 2000)).x
    w = np.linalg.norm(np.asarray(starts)[:, 2:], axis=1)
    assert w.max() <= 1.0 + 1e-6 and w.mean() > 0.5  # uniform in the ball: mean radius 2/3


# --------------------------------------------------------------------------- the basis


def _beta2(r):
    """The centred quadratic B-spline from its textbook piecewise form."""
    a = np.abs(r)
    return np.where(a < 0.5, 0.75 - a**2, np.where(a < 1.5, 0.5 * (1.5 - a) ** 2, 0.0))


def test_quadratic_basis_matches_brute_force():
    m = BSplineModel.on_axes([(-1.5, 1.5), (-1.0, 1.0), (-0.5, 1.0)], [0.5, 0.4, 0.3], (False,) * 3, degree=2)
    rng = np.random.default_rng(0)
    w = rng.normal(size=m.n_basis)
    mw = BSplineModel(m.lo, m.spacing, m.shape, w_v=w, degree=2)
    x = np.c_[rng.uniform(-1.5, 1.5, 100), rng.uniform(-1, 1, 100), rng.uniform(-0.5, 1.0, 100)]
    lo, h = np.asarray(m.lo, np.float64), np.asarray(m.spacing, np.float64)
    axes = [lo[k] + h[k] * (np.arange(s) + 0.5) for k, s in enumerate(m.shape)]  # quadratic nodes sit mid-cell
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    B = np.prod(_beta2((x[:, None, :] - nodes[None]) / h), -1)
    np.testing.assert_allclose(np.asarray(mw.value(jnp.asarray(x, jnp.float32))), B @ w, atol=5e-5)
    idx, Bl = m.local_features(jnp.asarray(x, jnp.float32))
    assert idx.shape == (100, 27)
    g = np.asarray(mw.grad_value(jnp.asarray(x, jnp.float32)))
    gj = np.asarray(jax.vmap(jax.grad(mw.value1))(jnp.asarray(x, jnp.float32)))
    np.testing.assert_allclose(g, gj, atol=1e-4)


def test_periodic_axis_ties_make_v_periodic():
    m = BSplineModel.on_axes([(-2.0, 2.0), (-2.0, 2.0), (-PI, PI)], [0.5, 0.5, 0.8], (False, False, True), degree=2)
    P = m.period[2]
    assert P == 8 and m.shape[2] == P + 2
    rng = np.random.default_rng(1)
    w = rng.normal(size=m.shape)
    tied = w.copy()
    tied[..., P:] = tied[..., :2]  # the last two heading nodes repeat the first two one period on
    pos = rng.uniform(-1.5, 1.5, (50, 2))
    eps = 1e-4
    a = jnp.asarray(np.c_[pos, np.full(50, PI - eps)], jnp.float32)
    b = jnp.asarray(np.c_[pos, np.full(50, -PI + eps)], jnp.float32)
    for weights, periodic in ((tied, True), (w, False)):
        mm = BSplineModel(m.lo, m.spacing, m.shape, w_v=weights.reshape(-1), period=m.period, degree=2)
        gap = float(jnp.max(jnp.abs(mm.value(a) - mm.value(b))))
        assert (gap < 1e-3) == periodic, gap
    # the QP penalty's tie term vanishes on tied weights and not on others
    with jax.enable_x64(True):
        mm = BSplineModel(m.lo, m.spacing, m.shape, period=m.period, degree=2, tie=1e4)
        H = np.asarray(mm.qp_penalty(1.0, 0.0).dense()) - np.eye(mm.n_basis)  # the tie term alone
    assert abs(tied.reshape(-1) @ H @ tied.reshape(-1)) < 1e-6 * (w.reshape(-1) @ H @ w.reshape(-1))
    with pytest.raises(ValueError, match="last axis"):
        BSplineModel.on_axes([(-PI, PI), (-2.0, 2.0)], [0.8, 0.5], (True, False))


# --------------------------------------------------------------------------- the linear actor fit


@pytest.mark.parametrize("cg", [0, 200])
def test_linear_actor_recovers_a_known_policy(cg):
    """A_critic = 1/2 |u - u*(x)|_R^2 + c(x) exactly, u* and c affine (a B-spline holds them exactly):
    the one-solve fit returns u*, directly and by conjugate gradients."""
    R = jnp.diag(jnp.asarray([1.0, 0.1]))
    m = BSplineModel.on_axes([(-2.0, 2.0), (-2.0, 2.0)], [0.5, 0.5], (False, False), degree=2)
    rng = np.random.default_rng(2)
    model = m.with_heads(critic_head=jnp.asarray(rng.normal(size=m.n_basis), jnp.float32) * 0.1)
    N = 6000
    x = jnp.asarray(rng.uniform(-1.9, 1.9, (N, 2)), jnp.float32)
    u = jnp.asarray(rng.normal(size=(N, 2)) * [1.0, 3.0], jnp.float32)
    xdot = jnp.asarray(rng.normal(size=(N, 2)), jnp.float32)
    us = jnp.stack([0.3 * x[:, 0] - 0.2, -0.5 * x[:, 1] + 0.1 * x[:, 0]], 1)
    c = 0.2 + 0.05 * x[:, 0]
    du = u - us
    a_target = 0.5 * jnp.einsum("ni,ij,nj->n", du, R, du) + c
    lam = 0.1
    cost = a_target - jnp.sum(model.grad_value(x) * xdot, -1) + lam * model.value(x)
    tr = Transition(x=x, u=u, xdot=xdot, x_next=x, cost=cost, terminated=jnp.zeros(N, bool),
                    truncated=jnp.zeros(N, bool))
    task = Task(Cost(0.5, R), jnp.float32(lam))
    mu_u, rms = jax.jit(lambda m, t: actor_linear(m, t, task, cg, damping=1e-6))(model, tr)
    fitted = model.with_heads(actor_head=mu_u).policy(x)
    err = jnp.abs(fitted - us)
    assert float(jnp.mean(err)) < 1e-4 and float(jnp.max(err)) < 1e-2  # float32 solve; the worst at the rim
    assert float(rms) < 1e-3
    # c(x) is free: on data whose minimum over u is zero (c = 1/2 u*^T R u*, a critic with no HJB
    # residual) the same fit returns the same policy
    c0 = 0.5 * jnp.einsum("ni,ij,nj->n", us, R, us)
    mu0, _ = jax.jit(lambda m, t: actor_linear(m, t, task, cg, damping=1e-6))(model, tr._replace(cost=cost - c + c0))
    assert float(jnp.mean(jnp.abs(model.with_heads(actor_head=mu0).policy(x) - us))) < 1e-4


# --------------------------------------------------------------------------- the config


def test_exploration_disc_grows_with_the_element_speed_only_for_velocity_inputs():
    """A constant element velocity leaves the double integrator's relative dynamics unchanged (f at
    any state, with and without it), so its moving element explores the static disc; the
    unicycle, whose speed must keep pace with the element, gets the disc grown by |v|."""
    import math

    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config
    from hjb_jax.element.robots import SingleIntegrator

    rng = np.random.default_rng(0)
    x = jnp.asarray(rng.normal(size=(8, 4)), jnp.float32)
    di = DoubleIntegrator()
    f0 = jax.vmap(lambda s: di.f(s, jnp.zeros(2)))(x)
    f1 = jax.vmap(lambda s: di.f(s, jnp.asarray([0.8, -0.3])))(x)
    np.testing.assert_array_equal(np.asarray(f0), np.asarray(f1))
    assert not DoubleIntegrator.velocity_input and Unicycle.velocity_input and SingleIntegrator.velocity_input
    radius = {}
    for robot in ("double_integrator", "unicycle"):
        for elem in ("rectangle", "car"):
            cfg, _ = train_config([f"robot={robot}", f"element={elem}", "discount=0"])
            env = C.build_env(C.validate(cfg))
            assert not np.asarray(env.u_center).any()
            radius[robot, elem] = (float(env.u_bound), cfg.env.explore_margin)
    (r_static, m), (r_car, _) = radius["double_integrator", "rectangle"], radius["double_integrator", "car"]
    assert r_static == pytest.approx(m * 1.0) and r_car == pytest.approx(m * 1.0)  # sqrt(2 q / r) = 1
    (u_static, m), (u_car, _) = radius["unicycle", "rectangle"], radius["unicycle", "car"]
    assert u_static == pytest.approx(m * 1.0) and u_car == pytest.approx(m * (math.sqrt(1 + 0.64) + 0.8), rel=1e-6)
    # the disc a config must cover (config.validate's explore_u_max warning) reads the same rule
    from hjb_jax.config.build import u_star_disc

    assert u_star_disc(C.validate(train_config(["robot=double_integrator", "element=car"])[0]))[1] == (0.0, 0.0)


def test_robot_config_composes_and_bad_robots_are_refused():
    from hjb_jax import config as C
    from hjb_jax.cli.train import train_config

    cfg, d = train_config(["robot=unicycle", "reference=none"])
    assert cfg.robot.name == "unicycle" and cfg.model.type == "bspline" and cfg.model.degree == 2
    assert d["out_dir"].endswith("rectangle-bspline-unicycle-s0")
    b = C.build(C.validate(cfg))
    assert b.model.d == 3 and b.model.period == (0, 0, 16)  # heading nodes every 2 pi / 16
    np.testing.assert_allclose(np.asarray(b.env.cost.R), np.diag([1.0, 0.1]))
    assert train_config([])[1]["out_dir"] == "outputs/train/rectangle-bspline-s0"  # the point mass: no robot tag
    for over, msg in ((["robot.name=tank"], "robot must be one of"),
                      (["robot=unicycle", "robot.r_omega=0"], "robot.r_omega must be > 0"),
                      (["robot=unicycle", "model=gp"], "dense GP, 2-D only"),
                      (["robot=double_integrator", "model=mlp"], "model.type=mlp takes a 2-D state"),
                      (["env.speed_max=0"], "env.speed_max")):
        cfg, _ = train_config(over)
        with pytest.raises(ConfigError, match=msg):
            C.validate(cfg)


# --------------------------------------------------------------------------- small training runs

# The double integrator's shipped grid is refined near the element (conf/train/robot/
# double_integrator.yaml), which needs its 600,000 transitions: on 25,000 a grid refined in
# position and velocity pointed its acceleration at the element with a mean cosine of only 0.67.
# The CI-sized runs keep the plain grid and the smoothness they were measured with.
UNREFINED_DI = ["model.refine=1", "model.speed_refine=1", "model.smoothness=0.05"]


@pytest.mark.slow
@pytest.mark.parametrize("robot, over, bar", [
    # measured (seed 0, 2-core CPU) against the d-D grid reference: unicycle (100k transitions, 8
    # heading nodes) V rel. RMSE 0.049, cosine 0.807, below the heading-blind 0.088 (with 50k:
    # 0.134, above it); double integrator (50k, position nodes every 1 m) 0.176, cosine 0.906
    ("unicycle", ["trainer.n_envs=2000", "model.heading_spacing=0.8"], (0.06, 0.77)),
    ("double_integrator", ["trainer.n_envs=1000", "model.knot_spacing=1.0", *UNREFINED_DI], (0.25, 0.85)),
])
def test_small_robot_run_meets_its_bar_and_round_trips(tmp_path, robot, over, bar):
    """hjb-train robot=... end to end, CI-sized: metrics.json against the robot's grid reference, a
    primitive that reloads as the same robot and gives the run's own figures again, figures drawn."""
    from hjb_jax import load_primitive
    from hjb_jax.cli.train import train_config
    from hjb_jax.reference.choice import choose_reference
    from hjb_jax.runs.pipeline import _robot_metrics, run

    cfg, d = train_config([f"robot={robot}", "progress=false", "trainer.posterior.enabled=false", *over])
    m = run(cfg, tmp_path, resolved=d)
    assert m["reference"] == "grid_nd" and m["robot"] == robot and m["qp_converged"] == 1.0
    assert m["value_rel_rmse"] <= bar[0], m
    assert m["policy_cosine"] >= bar[1], m
    if robot == "unicycle":
        assert m["value_rel_rmse"] < m["heading_blind_rel_rmse"] < 0.15  # the heading is learned
    prim = load_primitive(tmp_path)
    assert prim.robot.name == robot and prim.model.d == prim.robot.state_dim
    assert (tmp_path / "value.png").is_file() and (tmp_path / "policy.png").is_file()
    ref = choose_reference(prim.shape, prim.velocity, prim.cost, prim.discount, robot=prim.robot)
    again = _robot_metrics(prim, ref, 5.0)
    assert again["value_rel_rmse"] == pytest.approx(m["value_rel_rmse"], rel=1e-3)


def test_tiny_unicycle_run_learns_the_heading(tmp_path):
    """CI-sized (the slow suite runs the 100k version above): 25k transitions on a coarse 3-D grid
    (3,240 weights), against the 3-D grid reference. Measured V rel. RMSE 0.213, cosine 0.657 (at
    this budget no better than the heading-blind 0.088: the end-to-end path is what is checked
    here); the bar is 0.3 and 0.55, and the figures a run writes for a 3-D primitive are drawn."""
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["robot=unicycle", "progress=false", "trainer.n_envs=500", "model.knot_spacing=0.7",
                           "trainer.posterior.enabled=false",
                           "model.heading_spacing=0.8"])
    m = run(cfg, tmp_path, resolved=d)
    assert m["reference"] == "grid_nd" and m["state_dim"] == 3 and m["qp_converged"] == 1.0
    assert m["value_rel_rmse"] <= 0.3 and m["policy_cosine"] >= 0.55, m
    assert (tmp_path / "value.png").is_file()
    # the row residual's field on the 3-D state (position nodes no finer than the critic's)
    from hjb_jax import load_primitive

    prim = load_primitive(tmp_path)
    assert prim.row_residual.d == 3 and m["row_residual_transitions"] == 25_000
    x = jnp.asarray([[2.0, 0.5, 0.3], [-3.0, 1.0, 3.1], [0.0, -2.5, -3.1]])
    assert np.all(np.asarray(prim.row_correction(x)) <= 0.0)


def test_tiny_double_integrator_run_heads_for_the_element(tmp_path):
    """CI-sized, without the 4-D reference (its solve alone is ~20 s; the slow suite has it): 25k
    transitions on a 1 m grid. At rest, far from the element, the learned acceleration points at it
    (mean cosine with the direction to the nearest boundary point; measured 0.988, bar 0.8), and V
    lies in [0, q / lambda] there (measured 1.45 to 2.26)."""
    from hjb_jax import load_primitive
    from hjb_jax.cli.train import train_config
    from hjb_jax.runs.pipeline import run

    cfg, d = train_config(["robot=double_integrator", "progress=false", "trainer.n_envs=500",
                           "trainer.posterior.enabled=false", *UNREFINED_DI,
                           "model.knot_spacing=1.0", "model.speed_spacing=1.0", "reference=none", "figures=false"])
    with pytest.warns(UserWarning, match="trainer.row_residual: not built"):
        m = run(cfg, tmp_path, resolved=d)
    assert m["reference"] == "none" and m["qp_converged"] == 1.0
    prim = load_primitive(tmp_path)
    assert prim.robot.name == "double_integrator"
    assert prim.row_residual is None and "GB of Gram blocks" in m["row_residual"]  # 4-D: too large
    rng = np.random.default_rng(0)
    ang = rng.uniform(-PI, PI, 200)
    p = np.c_[4.0 * np.cos(ang), 4.0 * np.sin(ang)]
    x = jnp.asarray(np.c_[p, np.zeros((200, 2))], jnp.float32)
    V, a = prim.model.value_policy(x)
    q = jnp.asarray(p, jnp.float32)
    target = prim.shape.closest_point(q) - q
    cos = jnp.sum(a * target, 1) / (jnp.linalg.norm(a, axis=1) * jnp.linalg.norm(target, axis=1))
    assert float(jnp.mean(cos)) >= 0.8
    assert float(jnp.min(V)) >= -0.05 and float(jnp.max(V)) <= 0.5 / 0.1
