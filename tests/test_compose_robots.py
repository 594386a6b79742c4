"""Composition for any robot (issue 15, item 5; MATH.md sections 5, 6 and 8).

The composer takes the agent's world state, reads each element through ``prim.robot``
(relative state, input frame) and solves Eq. (12) in the robot's input space. With no learned
unicycle primitives, the unicycle's are grid HJB solutions (``hjb_jax.primitive.grid``, a
coarse 3-D grid: a few seconds each), so that Eq. (11) forward invariance is checked against
a value function that is not a fit.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from hjb_jax import scenarios as S
from hjb_jax.compose import composer as Cm
from hjb_jax.compose.frames import rotate, to_element_frame
from hjb_jax.compose.oracle import make_oracle, oracle_step
from hjb_jax.element.geometry import Circle, Rectangle
from hjb_jax.element.robots import DoubleIntegrator, SingleIntegrator, Unicycle
from hjb_jax.models.base import ValueModel
from hjb_jax.primitive.exact import exact_primitive
from hjb_jax.primitive.grid import GridModel, grid_primitive
from hjb_jax.qcqp import exact as qcqp
from hjb_jax.reference.grid_nd import default_axes

step = jax.jit(Cm.compose_step)
R_OMEGA = 0.1


@pytest.fixture(scope="module")
def si():
    car = exact_primitive(Rectangle(4.0, 2.0), (0.8, 0.0), kind="obstacle")
    goal = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    return goal, car


@pytest.fixture(scope="module")
def uni():
    """Unicycle primitives from a coarse grid (h = 0.38, 16 headings): a disc obstacle and a goal square."""
    rob = Unicycle(R_OMEGA)
    axes = default_axes(rob, extent=5.0, n=27, n_theta=16)
    obs = grid_primitive(rob, Circle(1.0), q=0.5, discount=0.1, axes=axes, kind="obstacle")
    goal = grid_primitive(rob, Rectangle(2.0, 2.0), q=0.5, discount=0.1, axes=axes, kind="goal")
    return rob, goal, obs


# ----------------------------------------------------------------------------- single integrator
def test_single_integrator_is_the_planar_composer(si):
    """The SI path is today's planar composer: x_j = Rot^T (p - p_j), u*_j and the Eq. (11) row
    rotated back by Rot(theta_j), the planar QP with |u| <= u_max (no scaling), the goal pulled
    back on its ray, to float32 rounding (a separately jitted program may fuse differently). Street
    episodes (exact primitives, 6 seeds, horizon 250) take exactly the number of steps they took
    before robots existed (recorded at 2469a74, where the composer's outputs on these and on random
    GP scenes were also bit-for-bit those of this code)."""
    goal, car = si
    heads = [0.0, math.pi, 0.6]
    specs = [Cm.ElementSpec(goal, position=(0.5, 9.0), role="goal")] + [
        Cm.ElementSpec(car, heading=th, velocity=(0.8 * math.cos(th), 0.8 * math.sin(th))) for th in heads]
    comp = Cm.make_composer(specs, p=0.7, V_min=0.4, domain_margin=0.5, pullback=0.8)
    assert not comp.scaled and isinstance(comp.robot, SingleIntegrator)
    pos = jnp.asarray([[1.0, 0.5], [-1.5, 2.0], [2.5, -1.0]], jnp.float32)
    th = jnp.asarray(heads, jnp.float32)

    @jax.jit
    def planar(agent):
        x = to_element_frame(agent, pos, th)
        V, us = car.model.value_policy(x)
        a, b, h = Cm.cbf_row(V, us, car, jnp.ones(3), comp.p, comp.groups[0].V_min)
        a = rotate(th, a)
        ok = jnp.isfinite(a[:, 0]) & jnp.isfinite(a[:, 1]) & jnp.isfinite(b)
        act = (jnp.sqrt(x[:, 0] * x[:, 0] + x[:, 1] * x[:, 1]) <= car.domain_radius - comp.domain_margin) & ok
        G, rhs = jnp.where(act[:, None], a, 0.0), jnp.where(act, b, 1.0)
        from hjb_jax.compose.frames import pull_back
        xg = pull_back(to_element_frame(agent, comp.goal_position, comp.goal_heading), 0.8 * goal.domain_radius)
        ug = rotate(comp.goal_heading, goal.model.value_policy(xg[None])[1][0])
        return qcqp.solve(ug, G, rhs, comp.u_max).u, G, rhs, ug

    for agent in ([0.2, 0.4], [1.5, 1.0], [-2.0, 0.0], [0.0, -3.0]):
        a = jnp.asarray(agent, jnp.float32)
        u, info = step(comp, a, pos)
        u0, G0, rhs0, ug0 = planar(a)
        for got, want in ((u, u0), (info.G, G0), (info.rhs, rhs0), (info.u_goal, ug0)):
            np.testing.assert_allclose(got, want, rtol=1e-6, atol=1e-6)

    scene = S.street_scene(S.StreetCrossing(horizon=250))
    assert scene.start.shape == (2,)
    keys = jax.random.split(jax.random.PRNGKey(0), 6)
    comp = Cm.make_composer(S.element_specs(scene, goal, car), p=1.0, c=1.0, V_min=0.5)
    ep = S.rollout_batch(scene, comp, keys)
    assert np.asarray(ep.steps).tolist() == [151, 96, 114, 126, 115, 94]
    ep = S.rollout_batch(scene, make_oracle(scene, c=1.0), keys)
    assert np.asarray(ep.steps).tolist() == [149, 97, 95, 145, 116, 95]


# ----------------------------------------------------------------------------- errors
def test_mismatched_robots_and_state_dims_are_refused(si):
    goal, car = si
    uni_car = eqx.tree_at(lambda t: t.robot, car, Unicycle(R_OMEGA), is_leaf=lambda x: x is None)
    with pytest.raises(ValueError, match=r"robot: element 'car 1' has a primitive trained for robot 'unicycle'"):
        Cm.make_composer([Cm.ElementSpec(goal, position=(0.0, 9.0), role="goal"),
                          Cm.ElementSpec(uni_car, velocity=(0.8, 0.0), name="car 1")])
    uni_goal = eqx.tree_at(lambda t: t.robot, goal, Unicycle(0.2))
    with pytest.raises(ValueError, match=r"robot:.*r_omega 0.1.*r_omega 0.2"):  # same robot, other R
        Cm.make_composer([Cm.ElementSpec(uni_goal, role="goal"), Cm.ElementSpec(uni_car, velocity=(0.8, 0.0))])
    comp = Cm.make_composer([Cm.ElementSpec(goal, position=(0.0, 9.0), role="goal"),
                             Cm.ElementSpec(car, velocity=(0.8, 0.0))])
    with pytest.raises(ValueError, match=r"agent_state: robot 'single_integrator' has a world state of shape \(2,\)"):
        Cm.compose_step(comp, jnp.zeros(3), jnp.zeros((1, 2)))
    comp_u = Cm.make_composer([Cm.ElementSpec(uni_goal, role="goal")])
    with pytest.raises(ValueError, match=r"agent_state: robot 'unicycle' has a world state of shape \(3,\)"):
        Cm.compose_step(comp_u, jnp.zeros(2), jnp.zeros((0, 2)))
    scene = S.street_scene(S.StreetCrossing(cars_per_lane=1, car_gap=20.0), DoubleIntegrator())
    with pytest.raises(ValueError, match=r"agent_state: robot 'double_integrator'.*\(4,\)"):
        oracle_step(make_oracle(scene), jnp.zeros(2), scene.base_positions)


# ----------------------------------------------------------------------------- unicycle, grid V
def test_grid_model_is_the_grid_solution(uni):
    """GridModel reads the grid: V, grad V and u* = -R^{-1} g^T grad V (Eq. (5)) at (N, 3) states."""
    rob, _, obs = uni
    assert isinstance(obs.model, GridModel) and obs.robot is rob
    np.testing.assert_allclose(np.asarray(obs.cost.R), np.diag([1.0, R_OMEGA]), rtol=1e-6)
    x = jnp.asarray([[3.0, 0.0, math.pi], [0.0, 2.5, -0.5], [-2.0, -2.0, 2.0]], jnp.float32)
    V, u = obs.model.value_policy(x)
    sol = obs.model.solution
    np.testing.assert_array_equal(V, sol.value(x))
    gv = obs.model.grad_value(x)
    for i in range(3):
        want = -np.linalg.solve(np.diag([1.0, R_OMEGA]), np.asarray(rob.g(x[i])).T @ np.asarray(gv[i]))
        np.testing.assert_allclose(u[i], want, rtol=1e-4, atol=1e-5)
    assert float(u[0, 0]) > 0.5  # facing the disc from x = 3 (heading pi): drive forward


def test_unicycle_rows_and_R_weighted_projection(uni):
    """The rows come from the unicycle's relative state (identity input frame), and u solves
    Eq. (12) in the R metric: no u in the ellipse u^T R u <= u_max^2 satisfying the rows is
    closer to u_g in (u - u_g)^T R (u - u_g) (brute force over 400,000 inputs)."""
    rob, goal, obs = uni
    comp = Cm.make_composer([Cm.ElementSpec(goal, position=(8.0, 0.3), role="goal"),
                             Cm.ElementSpec(obs, position=(3.0, 0.0), heading=0.9)], V_min=0.8, domain_margin=0.3)
    assert comp.scaled
    s = jnp.asarray([1.2, 0.4, 0.3], jnp.float32)
    u, info = step(comp, s, jnp.asarray([[3.0, 0.0]]))
    x = rob.relative_state(s, jnp.asarray([3.0, 0.0]), 0.9, jnp.zeros(2))
    np.testing.assert_allclose(float(x[2]), 0.3 - 0.9, atol=1e-6)
    V, us = obs.model.value_policy(x[None])
    np.testing.assert_allclose(info.V, V, rtol=1e-6)
    R = np.diag([1.0, R_OMEGA])
    np.testing.assert_allclose(info.G[0], R @ np.asarray(us[0]), rtol=1e-5, atol=1e-6)  # (u* - u_c)^T R
    assert bool(info.active[0]) and bool(info.feasible)
    u, G, rhs, ug = (np.asarray(a, float) for a in (u, info.G, info.rhs, info.u_goal))
    assert u @ R @ u <= 1.0 + 1e-5
    assert G[0] @ u <= rhs[0] + 1e-5
    assert not G[0] @ ug <= rhs[0]  # the row binds
    rng = np.random.default_rng(0)
    w = rng.uniform(-1, 1, (400_000, 2))
    w = w[np.sum(w * w, 1) <= 1.0]
    cand = w / np.sqrt(np.diag(R))  # the ellipse u^T R u <= 1
    cand = cand[cand @ G[0] <= rhs[0]]
    best = np.min(np.einsum("ni,ij,nj->n", cand - ug, R, cand - ug))
    got = (u - ug) @ R @ (u - ug)
    assert got <= best + 1e-4 and got >= best - 2e-2


@pytest.mark.parametrize("heading,all_feasible", [(0.0, True), (0.4, True), (1.2, False)])
def test_unicycle_forward_invariance_with_grid_V(uni, heading, all_feasible):
    """Eq. (11) forward invariance for the unicycle (MATH.md section 8, Eq. (14)): the goal lies
    straight behind a disc, so the goal input alone drives into it. Along the composed closed
    loop (RK4 world dynamics, dt = 0.05) V of the grid primitive stays above V_min (less a
    grid-sized slack: V is interpolated, u* a difference quotient), the constraint binds and the
    agent never touches the disc.

    Started at 1.2 rad the agent ends beside the disc with its heading tangent to it, on the
    kink of V where driving forward and reversing cost the same: there the central-difference
    u* averages the two branches, ``1/2 |u*|_R^2 - q + lambda V`` understates Vdot at u = 0, and the
    row can ask for more than the input bound allows. The QP then flags the step infeasible
    (measured: 43% of the steps) and returns the least-violating input, and V still holds."""
    rob, goal, obs = uni
    V_min = 0.5
    comp = Cm.make_composer([Cm.ElementSpec(goal, position=(8.0, 0.0), role="goal"),
                             Cm.ElementSpec(obs, position=(4.0, 0.0))], V_min=V_min, domain_margin=0.5)
    cars = jnp.asarray([[4.0, 0.0]])

    def body(s, _):
        u, info = Cm.compose_step(comp, s, cars)
        return rob.world_integrate(s, u, 0.05), (info.V[0], info.active[0], info.feasible, s)

    _, (V, active, feas, states) = jax.lax.scan(body, jnp.asarray([0.0, 0.0, heading]), None, length=300)
    V, active, feas, states = (np.asarray(a) for a in (V, active, feas, states))
    assert active.all() and (feas.all() if all_feasible else feas[:100].all())
    assert V.min() >= V_min - 0.02, V.min()
    assert V.min() <= V_min + 0.1  # pushed to the boundary of the safe set
    dist = np.linalg.norm(states[:, :2] - np.array([4.0, 0.0]), axis=1) - 1.0
    assert dist.min() > 0.15
    free = Cm.make_composer([Cm.ElementSpec(goal, position=(8.0, 0.0), role="goal"),
                             Cm.ElementSpec(obs, position=(4.0, 0.0))], V_min=0.0, domain_margin=0.5, c=1e3)

    def body_free(s, _):
        return rob.world_integrate(s, Cm.compose_step(free, s, cars)[0], 0.05), s

    _, path = jax.lax.scan(body_free, jnp.asarray([0.0, 0.0, heading]), None, length=300)
    d_free = np.linalg.norm(np.asarray(path)[:, :2] - np.array([4.0, 0.0]), axis=1) - 1.0
    assert d_free.min() < 0.1  # without the safe level the goal input runs into the disc


# ----------------------------------------------------------------------------- double integrator
class _VelocityModel(ValueModel):
    """A toy DI model: V = |p| + 0.5 w_x (reads the relative velocity), u* = -(w_x, w_y)."""

    def value1(self, x):
        return jnp.sqrt(x[0] ** 2 + x[1] ** 2) + 0.5 * x[2]

    def policy1(self, x):
        return -x[2:4]


def test_double_integrator_relative_state_and_any_motion(si):
    """A DI primitive is read at x_j = (Rot^T (P - p_j), Rot^T (W - v_j)), with the element's
    world velocity from the scene, and its u* returns rotated by Rot(theta_j); since the DI drift
    ignores the element velocity, a primitive trained static may stand for a moving car."""
    goal_si, car_si = si
    di = DoubleIntegrator()
    prim = eqx.tree_at(lambda t: (t.model, t.robot, t.velocity), car_si,
                       (_VelocityModel(), di, jnp.zeros(2)))
    goal = eqx.tree_at(lambda t: (t.model, t.robot), goal_si, (_VelocityModel(), di))
    th, v = 0.8, (0.8 * math.cos(0.8), 0.8 * math.sin(0.8))
    spec = Cm.ElementSpec(prim, position=(1.0, 2.0), heading=th, velocity=v)  # moving, trained static: fine
    comp = Cm.make_composer([Cm.ElementSpec(goal, position=(0.0, 9.0), role="goal"), spec],
                            V_min=0.1, domain_margin=0.0)
    assert not comp.scaled
    s = jnp.asarray([2.0, 1.0, 0.3, -0.4], jnp.float32)
    pos = jnp.asarray([[1.5, 2.5]], jnp.float32)
    u, info = step(comp, s, pos)
    c, sn = math.cos(th), math.sin(th)
    Rt = np.array([[c, sn], [-sn, c]])
    x = np.concatenate([Rt @ (np.asarray(s[:2]) - np.asarray(pos[0])), Rt @ (np.asarray(s[2:]) - np.asarray(v))])
    np.testing.assert_allclose(info.V[0], np.linalg.norm(x[:2]) + 0.5 * x[2], rtol=1e-5)
    np.testing.assert_allclose(info.G[0], Rt.T @ (-x[2:4]), rtol=1e-5, atol=1e-6)
    assert np.all(np.isfinite(np.asarray(u))) and float(jnp.linalg.norm(u)) <= 1.0 + 1e-5
    with pytest.raises(ValueError, match="trained moving"):  # the single integrator's motion is checked
        Cm.ElementSpec(car_si, velocity=(0.0, 0.0))


# ----------------------------------------------------------------------------- street crossing
@pytest.mark.parametrize("name", ["unicycle", "double_integrator"])
def test_street_crossing_oracle_every_robot(name):
    """The model-based oracle (look-ahead barrier for the unicycle, exponential CBF for the double
    integrator) crosses the default street on 4 seeds: all reach the goal, none collides, no
    step is infeasible; the traffic is in the way (the agent takes longer than a straight dash)."""
    rob = Unicycle(R_OMEGA) if name == "unicycle" else DoubleIntegrator()
    cfg = S.StreetCrossing(horizon=250)
    scene = S.street_scene(cfg, rob)
    if name == "unicycle":
        np.testing.assert_allclose(np.asarray(scene.start), [0.0, 0.0, math.pi / 2], atol=1e-6)  # facing the goal
    else:
        np.testing.assert_array_equal(np.asarray(scene.start), np.zeros(4))  # at rest
    orc = make_oracle(scene, c=1.0)
    ep = S.rollout_batch(scene, orc, jax.random.split(jax.random.PRNGKey(0), 4))
    m = S.episode_metrics(ep, np.asarray(orc.c), cfg.dt)
    assert m["collision_rate"] == 0.0 and m["success_rate"] == 1.0, m
    assert m["infeasible_rate"] == 0.0 and m["min_clearance"] > 0.0
    assert m["mean_steps_to_goal"] > 95
    assert np.asarray(ep.agent).shape[-1] == rob.state_dim


def test_start_heading_and_run_compose_for_the_unicycle(tmp_path):
    """scenario.start_heading sets the unicycle's start; hjb-compose runs robot=unicycle with the
    oracle and writes figures; learned primitives of another robot are refused naming robot."""
    from hjb_jax.checks import ConfigError
    from hjb_jax.config.compose import ComposeConfig, RobotConfig
    from hjb_jax.runs.compose import _check_robot
    from hjb_jax.runs.compose import run_compose as run

    scene = S.street_scene(S.StreetCrossing(start_heading=-2.0), Unicycle())
    assert float(scene.start[2]) == pytest.approx(-2.0)
    cfg = ComposeConfig(controller="oracle", episodes=1, out_dir=str(tmp_path), gif_stride=30, timing_calls=10,
                        robot=RobotConfig(name="unicycle", r_omega=0.2))
    cfg.scenario.horizon = 50
    m = run(cfg)
    assert m["robot"] == "unicycle" and m["collision_rate"] == 0.0
    assert {"snapshot_000.png", "snapshot_050.png", "episode.gif"} <= {p.name for p in tmp_path.iterdir()}
    prim = exact_primitive(Rectangle(2.0, 2.0), kind="goal")
    with pytest.raises(ConfigError, match=r"robot=unicycle: the goal primitive was trained for robot=single_int"):
        _check_robot(Unicycle(0.2), {"goal": prim})
